"""A real window: ``nopg record`` under Xvfb, driven by real key presses from xdotool.

CI installs the tools (Debian: xvfb xdotool imagemagick); where they are missing this test
fails and says what to install rather than skipping.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from nopg_cli.demos import load_demos
from nopg_cli.record.keyboard import WINDOW_TITLE

ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
TOOLS = {"Xvfb": "xvfb", "xdotool": "xdotool", "import": "imagemagick"}

pytestmark = pytest.mark.xvfb


def _require_tools() -> None:
    missing = [tool for tool in TOOLS if shutil.which(tool) is None]
    if missing:
        pytest.fail(
            f"the real-window test needs {', '.join(missing)}; install them with "
            f"`apt-get install -y {' '.join(sorted({TOOLS[t] for t in TOOLS}))}`",
            pytrace=False,
        )


def _wait(what: str, check, timeout: float = 60.0):
    """Poll ``check`` until it returns something truthy; a guard, not a timing assertion."""
    deadline = time.monotonic() + timeout
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}", pytrace=False)
        time.sleep(0.05)


@pytest.fixture
def display(tmp_path):
    """A fresh Xvfb on a free display number; yields ``":N"``."""
    _require_tools()
    fd_file = tmp_path / "display"
    with open(fd_file, "w") as fh:
        xvfb = subprocess.Popen(
            ["Xvfb", "-displayfd", "1", "-screen", "0", "800x600x24", "-nolisten", "tcp"],
            stdout=fh,
            stderr=subprocess.DEVNULL,
        )
    try:
        number = _wait("Xvfb to start", lambda: fd_file.read_text().strip(), timeout=30)
        assert xvfb.poll() is None, "Xvfb exited at once"
        yield f":{number}"
    finally:
        xvfb.terminate()
        xvfb.wait(timeout=10)


def _xdotool(display: str, *args: str) -> str:
    out = subprocess.run(
        ["xdotool", *args],
        env={"DISPLAY": display, "PATH": "/usr/bin:/bin:/usr/local/bin"},
        capture_output=True,
        text=True,
        timeout=30,
    )
    return out.stdout.strip() if out.returncode == 0 else ""


def _find_window(display: str, title: str) -> str:
    """The id of a visible window titled ``title``, or "".

    ``xdotool search --name`` misses SDL's windows (their WM_NAME is UTF8_STRING, which this
    xdotool cannot decode), so list the visible windows and compare their names.
    """
    for window in _xdotool(display, "search", "--onlyvisible", "--class", ".").split():
        if _xdotool(display, "getwindowname", window) == title:
            return window
    return ""


def _focus_recorder(display: str, proc: subprocess.Popen) -> None:
    """Wait for the recorder's window, then give it the keyboard."""
    window = _wait(
        f"a window titled {WINDOW_TITLE!r}",
        lambda: proc.poll() is None and _find_window(display, WINDOW_TITLE),
    )
    # No window manager under Xvfb: put the pointer in the window and give it focus, so
    # xdotool's real (XTEST) key events reach it.
    _xdotool(display, "mousemove", "--window", window, "100", "100")
    _xdotool(display, "windowfocus", "--sync", window)


def test_record_in_a_real_window(tmp_path, display, nopg_process):
    out = tmp_path / "xvfb.npz"
    argv, env = nopg_process(
        "record",
        "mountaincar",
        "--episodes",
        "1",
        "--noise",
        "0",
        "--seed",
        "0",
        "--out",
        out,
        DISPLAY=display,
        SDL_VIDEODRIVER="x11",
    )
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        _focus_recorder(display, proc)
        _xdotool(display, "keydown", "Right")
        time.sleep(1.5)  # about 45 steps at the env's 30 fps; the test only needs a few
        ARTIFACTS.mkdir(exist_ok=True)
        shot = ARTIFACTS / "xvfb-record-mountaincar.png"
        subprocess.run(
            ["import", "-display", display, "-window", "root", str(shot)],
            check=True,
            timeout=30,
        )
        _xdotool(display, "keyup", "Right")
        time.sleep(0.3)
        _xdotool(display, "key", "n")
        try:
            stdout, stderr = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail("the recorder did not finish after n: the key never reached it")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr.decode()
    assert f"wrote {out}: 1 episodes" in stdout.decode()
    assert shot.stat().st_size > 1000

    d = load_demos(out)
    assert d.n_episodes == 1 and d.metadata["source"] == "keyboard"
    a = d.actions[:, 0]
    assert set(np.unique(a)) <= {0.0, 1.0}, "noise 0: only coast and push right"
    pushes = np.flatnonzero(a == 1.0)
    assert pushes.size >= 5, f"only {pushes.size} pushes recorded"
    # One hold of Right: the pushes form one run, followed by coasting until n.
    assert np.all(np.diff(pushes) == 1)
    assert a[-1] == 0.0
    # The recorded actions are the ones the env ran: MountainCarContinuous-v0's velocity update
    # is v' = v + 0.0015 a - 0.0025 cos(3 x).
    x, v = d.observations[:, 0], d.observations[:, 1]
    dv = d.next_observations[:, 1] - v + 0.0025 * np.cos(3 * x)
    np.testing.assert_allclose(dv, 0.0015 * a, atol=1e-6)
    assert d.truncated[-1] and not d.terminated.any()  # kept with n, far from the flag


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM", "SIGKILL"])
def test_keyboard_recording_survives_signals(tmp_path, display, nopg_process, sig):
    """One episode kept with n, a second one being driven when the signal comes: the kept
    one is on disk, and what the recorder printed (INT, TERM) is what the file holds."""
    import signal as signals

    out = tmp_path / "sig.npz"
    argv, env = nopg_process("record", "mountaincar", "--episodes", "5", "--seed", "0",
                             "--out", out, DISPLAY=display, SDL_VIDEODRIVER="x11")  # fmt: skip
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        _focus_recorder(display, proc)
        _xdotool(display, "keydown", "Right")
        time.sleep(0.5)
        _xdotool(display, "keyup", "Right")
        _xdotool(display, "key", "n")  # keep the first episode
        _wait("the first episode on disk", out.exists)
        _xdotool(display, "keydown", "Left")  # driving the second one
        time.sleep(0.5)
        proc.send_signal(getattr(signals, sig))
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert b"Traceback" not in stderr, stderr.decode()
    d = load_demos(out)
    assert d.n_episodes == 1  # the kept one; the one being driven was never finished
    if sig == "SIGKILL":
        assert proc.returncode == -signals.SIGKILL
    else:
        assert proc.returncode == 0, stderr.decode()
        assert f"wrote {out}: 1 episodes" in stdout.decode()
    assert not list(tmp_path.glob(".*partial*")) or sig == "SIGKILL"
