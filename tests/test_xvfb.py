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


def _wait(what: str, check, timeout: float = 60.0, detail=lambda: ""):
    """Poll ``check`` until it returns something truthy; a guard, not a timing assertion.
    ``detail()`` is added to the failure (e.g. what a subprocess printed)."""
    deadline = time.monotonic() + timeout
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}{detail()}", pytrace=False)
        time.sleep(0.05)


def _output_of(proc: subprocess.Popen) -> str:
    """What ``proc`` printed, after stopping it if it still runs (for a failure message)."""
    if proc.poll() is None:
        proc.kill()
    out, err = proc.communicate()
    text = (out or b"").decode(errors="replace") + (err or b"").decode(errors="replace")
    return f" (the recorder's exit status {proc.returncode}; it printed: {text[-3000:]!r})"


@pytest.fixture
def display(tmp_path):
    """A fresh Xvfb on a free display number; yields ``":N"``."""
    _require_tools()
    fd_file = tmp_path / "display"
    with open(fd_file, "w") as fh:
        xvfb = subprocess.Popen(
            ["Xvfb", "-displayfd", "1", "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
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


def _focus_recorder(display: str, proc: subprocess.Popen) -> str:
    """Wait for the recorder's window, then give it the keyboard; returns its id."""

    def shown():
        if proc.poll() is not None:  # it will not open one now: say why at once
            pytest.fail(f"the recorder stopped before its window opened{_output_of(proc)}")
        return _find_window(display, WINDOW_TITLE)

    window = _wait(f"a window titled {WINDOW_TITLE!r}", shown, detail=lambda: _output_of(proc))
    # No window manager under Xvfb: put the pointer in the window and give it focus, so
    # xdotool's real (XTEST) key events reach it.
    _xdotool(display, "mousemove", "--window", window, "100", "100")
    _xdotool(display, "windowfocus", "--sync", window)
    return window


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


def test_guided_recording_in_a_real_window(tmp_path, display, nopg_process):
    """--guide --policy-drives in a real window: the panel is drawn (screenshot in
    test-artifacts), Enter starts at the proposed state, the policy drives until Right
    takes over, and the file says where."""
    import pygame

    from nopg_cli.fit import FitConfig, run_fit
    from nopg_cli.guide import make_guide
    from nopg_cli.policy import save_policy
    from nopg_cli.record.headless import in_memory
    from nopg_cli.tasks import get_task

    task = get_task("mountaincar")
    pf, _ = run_fit(in_memory(task, "script", 0, 0.25, episodes=1), task,
                    FitConfig(iterations=20, seed=0), progress=False)  # fmt: skip
    policy = save_policy(tmp_path / "p.pt", pf)
    proposed = make_guide(pf, task, seed=0).peek()  # what the recorder, seed 0, proposes
    assert proposed is not None
    out = tmp_path / "guided.npz"
    argv, env = nopg_process("record", "mountaincar", "--episodes", "1", "--noise", "0",
                             "--seed", "0", "--guide", policy, "--policy-drives", "--out", out,
                             DISPLAY=display, SDL_VIDEODRIVER="x11")  # fmt: skip
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        window = _focus_recorder(display, proc)
        time.sleep(0.5)
        ARTIFACTS.mkdir(exist_ok=True)
        shot = ARTIFACTS / "xvfb-record-guided.png"
        subprocess.run(["import", "-display", display, "-window", window, str(shot)],
                       check=True, timeout=30)  # fmt: skip
        _xdotool(display, "key", "Return")  # start where the guide proposes
        time.sleep(1.0)  # the policy drives
        _xdotool(display, "keydown", "Right")  # take over
        time.sleep(0.5)
        _xdotool(display, "keyup", "Right")
        _xdotool(display, "key", "n")
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr.decode()
    d = load_demos(out)
    assert d.metadata["guided_by"] == "p.pt"
    np.testing.assert_allclose(d.observations[0], proposed.state, atol=1e-6)
    (steps,) = d.metadata["policy_steps"]
    assert 1 <= steps < d.n
    assert (d.actions[steps : steps + 3] == 1.0).all()  # Right from the takeover on
    image = pygame.surfarray.array3d(pygame.image.load(str(shot))).swapaxes(0, 1)
    panel = image[:320, 600:920]  # beside the 600-pixel env frame
    ring = (np.abs(panel.astype(int) - [255, 220, 60]).sum(-1) < 30).sum()
    assert ring > 20, "no proposed-start ring on the panel"
