"""SIGINT, SIGTERM and SIGKILL at seeded random moments of every writer, as real processes.

After each: every file under a final name is complete and loads; every episode ``record``
reported as saved is in its file; an interrupted ``fit`` either saved a policy that loads
(signal during the updates) or wrote nothing and said so (during the preparation); SIGINT
and SIGTERM leave no temporary files. The keyboard source's signals are in test_xvfb.py.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from nopg_cli.demos import load_demos
from nopg_cli.policy import load_policy

pytestmark = pytest.mark.slow  # 24 real processes, about two minutes; `make test` runs them

SIGNALS = [signal.SIGINT, signal.SIGTERM, signal.SIGKILL]
RNG = np.random.default_rng(13)  # the moments are random but the same on every run
REPO = Path(__file__).resolve().parent.parent
# Before the interpreter runs nopg_cli.__main__ (about 0.1 s) no handler of ours exists yet;
# a signal there ends Python's startup, which no program can handle.
STARTED = 0.5


def start(nopg_process, *args) -> subprocess.Popen:
    # faulthandler: a child that outlives ``stop``'s guard is sent SIGABRT and prints every
    # thread's Python stack, so a hang says where it is (it changes nothing else).
    argv, env = nopg_process(*args, PYTHONFAULTHANDLER="1")
    return subprocess.Popen(
        argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO
    )


def wait_for(proc: subprocess.Popen, check, what: str, timeout: float = 180.0) -> None:
    """Poll ``check`` while the process runs; a guard against hanging, not a timing test."""
    deadline = time.monotonic() + timeout
    while not check():
        assert proc.poll() is None, f"exited before {what}: {proc.communicate()}"
        if time.monotonic() >= deadline:
            proc.kill()  # not left running to load the machine for the tests after it
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.01)


def stop(proc: subprocess.Popen, sig: int, delay: float, guard: float = 300.0) -> tuple[str, str]:
    time.sleep(delay)
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=guard)
    except subprocess.TimeoutExpired:
        # Killed, not left running: a hung fit would load both cores for the rest of the run
        # (a CI run's next timeout came from one such process).
        proc.send_signal(signal.SIGABRT)
        _, err = proc.communicate(timeout=60)
        pytest.fail(f"running {guard:.0f} s after {signal.Signals(sig).name}; its stacks:\n{err}")
    assert "Traceback" not in err, err
    return out, err


# A signal that lands after the command finished, while the interpreter shuts down (torch's
# exit handlers take a while), meets Python's restored default handlers: the process ends with
# -sig, its work done and its files complete. The tests accept that ending.


def no_partials(folder: Path, sig: int) -> None:
    if sig != signal.SIGKILL:  # SIGKILL's are removed by the next write (test_faults)
        assert not list(folder.glob(".*partial*")), list(folder.iterdir())


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: signal.Signals(s).name)
@pytest.mark.parametrize(
    "source, how",
    [
        ("script", ["mountaincar", "--episodes", "200"]),
        ("random", ["pendulum", "--samples", "200000"]),
        ("grid", ["pendulum", "--grid", "120x120x4"]),
    ],
)
def test_record(tmp_path, nopg_process, source, how, sig):
    out = tmp_path / "d.npz"
    proc = start(nopg_process, "record", how[0], "--source", source, *how[1:], "--seed", "3",
                 "--out", out)  # fmt: skip
    if source != "grid":
        wait_for(proc, out.exists, "the first save")
        delay = RNG.uniform(0.0, 1.5)
    else:  # it writes once, at the end: any moment after the interpreter reached our code
        delay = RNG.uniform(STARTED, 3.0)
    stdout, stderr = stop(proc, sig, float(delay))
    no_partials(tmp_path, sig)
    said = re.search(r"wrote .*: (\d+) episodes", stdout)
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL and said is None
    else:  # 1: stopped before the first episode; 130: before recording began
        assert proc.returncode in (0, 1, 130, -sig), stderr
        if proc.returncode in (0, 1):
            assert (said is not None) == (proc.returncode == 0), stdout
        if proc.returncode == 1:
            assert "nothing recorded" in stderr
        if proc.returncode == 0:  # each run takes seconds past the last moment signalled:
            # a 0 is a stop that saved what it had, never a run the signal did not reach
            # (one landing amid the imports was once recorded and then forgotten)
            assert "interrupted" in stderr, (stdout, stderr)
    if said is not None:
        assert load_demos(out).n_episodes == int(said.group(1)) > 0
    elif out.exists():
        assert load_demos(out).n_episodes > 0  # whole, whatever moment the kill came


@pytest.fixture(scope="module")
def demo(tmp_path_factory, nopg_process) -> Path:
    out = tmp_path_factory.mktemp("sig") / "demo.npz"
    proc = start(nopg_process, "record", "mountaincar", "--source", "script", "--episodes",
                 "2", "--seed", "0", "--out", out)  # fmt: skip
    assert proc.wait(timeout=300) == 0
    return out


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: signal.Signals(s).name)
@pytest.mark.parametrize("phase", ["preparation", "updates"])
def test_fit(tmp_path, nopg_process, demo, phase, sig):
    out = tmp_path / "p.pt"
    proc = start(nopg_process, "fit", demo, "--out", out, "--iterations", "100000")
    if phase == "updates":
        # Read stderr up to the line that says the updates began; then signal in them.
        assert proc.stderr is not None
        for line in proc.stderr:
            if "Ctrl+C now stops and saves" in line:
                break
        else:
            pytest.fail(f"no update began: {proc.communicate()}")
    delay = RNG.uniform(0.0, 1.0) if phase == "updates" else RNG.uniform(STARTED, 4.0)
    stdout, stderr = stop(proc, sig, float(delay))
    no_partials(tmp_path, sig)
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL
        assert not out.exists()  # written only at the end
    elif phase == "updates":
        assert proc.returncode == 0, stderr
        assert "stopped early: interrupted" in stderr
        assert load_policy(out).metadata.stop_reason == "interrupted"
    else:  # the signal may land before or after the first update: each ends cleanly
        assert proc.returncode in (0, 130), stderr
        assert out.exists() == (proc.returncode == 0)
        if out.exists():
            load_policy(out)


@pytest.fixture(scope="module")
def policy(tmp_path_factory, nopg_process, demo) -> Path:
    out = tmp_path_factory.mktemp("sig") / "p.pt"
    proc = start(nopg_process, "fit", demo, "--out", out, "--iterations", "5", "--quiet")
    assert proc.wait(timeout=300) == 0
    return out


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: signal.Signals(s).name)
def test_eval_rrd_and_png(tmp_path, nopg_process, policy, sig):
    rrd, png = tmp_path / "e.rrd", tmp_path / "png"
    proc = start(nopg_process, "eval", policy, "--rrd", rrd, "--png", png)
    stdout, stderr = stop(proc, sig, float(RNG.uniform(STARTED, 8.0)))
    no_partials(tmp_path, sig)
    if png.exists():
        no_partials(png, sig)
    if proc.returncode == 0:
        assert rrd.exists() and len(list(png.glob("*.png"))) >= 2
    if rrd.exists():
        verify = subprocess.run(
            [str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rrd)],
            capture_output=True,
            text=True,
        )
        assert verify.returncode == 0, verify.stderr
    for p in png.glob("*.png") if png.exists() else []:
        from matplotlib.image import imread

        assert imread(p).ndim == 3


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: signal.Signals(s).name)
def test_export(tmp_path, nopg_process, policy, sig):
    out = tmp_path / "p.ts.pt"
    proc = start(nopg_process, "export", policy, "--out", out)
    stdout, stderr = stop(proc, sig, float(RNG.uniform(STARTED, 6.0)))
    no_partials(tmp_path, sig)
    if proc.returncode == 0:
        assert out.exists()
    else:
        assert proc.returncode in (130, -sig), stderr  # -sig: see above no_partials
    if out.exists():
        torch.jit.load(str(out))


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: signal.Signals(s).name)
def test_minari_export(tmp_path, monkeypatch, nopg_process, demo, sig):
    """A dataset under its id is whole (Minari reads it) or absent; a forced replacement
    that is stopped leaves the old dataset in place or the new one, never neither."""
    from nopg_cli.minari_data import load_minari

    root = tmp_path / "minari"
    argv, env = nopg_process("minari", "export", demo, "--id", "sig-v0",
                             MINARI_DATASETS_PATH=str(root))  # fmt: skip
    assert subprocess.run(argv, env=env, cwd=REPO, capture_output=True).returncode == 0
    proc = subprocess.Popen([*argv, "--force"], env=env, cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    stop(proc, sig, float(RNG.uniform(STARTED, 3.0)))
    assert proc.returncode in (0, 130, -sig)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    if sig != signal.SIGKILL:
        assert not list(root.glob(".*")), list(root.iterdir())
    else:  # whatever a kill left, the next export tidies (test_minari) and reads on
        subprocess.run([*argv, "--force"], env=env, cwd=REPO, check=True, capture_output=True)
    assert load_minari("sig-v0").n == load_demos(demo).n  # the dataset is always there


def test_an_exit_after_a_handled_interrupt_keeps_its_status_and_output(tmp_path):
    """After an interrupt, ``python -m nopg_cli`` leaves through ``os._exit`` (see
    ``__main__._exit_now``): the status is the command's and what it printed is flushed."""
    code = (
        "import sys\n"
        "from nopg_cli import interrupts\n"
        "interrupts.RECEIVED.append(15)\n"
        "sys.argv = ['nopg', '--version']\n"
        "from nopg_cli.__main__ import run\n"
        "run()\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "nopg, version" in r.stdout, (r.returncode, r.stdout, r.stderr)
    bad = code.replace("'--version'", "'--no-such-option'")
    r = subprocess.run([sys.executable, "-c", bad], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no such option" in r.stderr.lower(), r.stderr


def test_an_interrupt_that_python_wraps_still_stops_cleanly():
    """A signal that lands in a class body's ``__set_name__`` (a lazy scipy import in ``nopg
    eval`` hit it under SIGTERM) reaches the command as RuntimeError("Error calling
    __set_name__ …") on Python 3.11, caused by the KeyboardInterrupt: still an interrupt,
    exit 130 and one line. Other errors still propagate."""
    import click
    from click.testing import CliRunner

    from nopg_cli.cli import OneLineGroup

    class Interrupted:
        def __set_name__(self, owner, name):
            raise KeyboardInterrupt  # what cli._interrupt raises on SIGINT / SIGTERM

    @click.group(cls=OneLineGroup)
    def group() -> None:
        pass

    @group.command()
    def lands_in_a_class_body() -> None:
        class Owner:  # noqa: F841
            field = Interrupted()

    @group.command()
    def fails() -> None:
        raise RuntimeError("a real bug")

    r = CliRunner().invoke(group, ["lands-in-a-class-body"])
    assert r.exit_code == 130, (r.exit_code, r.output, r.exception)
    assert "interrupted" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(group, ["fails"])
    assert isinstance(r.exception, RuntimeError) and r.exit_code == 1


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: signal.Signals(s).name)
def test_guided_record(tmp_path, nopg_process, policy, sig):
    """record --guide: the guide's rollouts first, then the same atomic saves. (It found
    scipy's KD-tree query threads crashing the exit after Ctrl+C: the guide queries with
    one thread.)"""
    out = tmp_path / "g.npz"
    proc = start(nopg_process, "record", "mountaincar", "--source", "script", "--episodes",
                 "200", "--seed", "3", "--guide", policy, "--out", out)  # fmt: skip
    wait_for(proc, out.exists, "the first save")
    stdout, stderr = stop(proc, sig, float(RNG.uniform(0.0, 1.5)))
    no_partials(tmp_path, sig)
    said = re.search(r"wrote .*: (\d+) episodes", stdout)
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL and said is None
    else:
        assert proc.returncode in (0, -sig), stderr
    demos = load_demos(out)  # whole, whatever moment the signal came
    assert demos.metadata["guided_by"] == policy.name
    if said is not None:
        assert demos.n_episodes == int(said.group(1)) > 0


def test_an_interrupt_whose_exception_was_lost_still_stops_the_fit(cli, demo, tmp_path,
                                                                   monkeypatch):  # fmt: skip
    """A signal whose KeyboardInterrupt some code swallowed (a bare ``except:`` in a lazy
    import) is still on record (``interrupts.RECEIVED``): the fit stops at its next
    checkpoint instead of running all its updates (50 here: without the record the fit
    would finish them and the test fail). Lost during the preparation: nothing is
    saved, exit 130; lost during the updates: the policy so far is saved."""
    import nopg_cli.fit as fit_mod
    from nopg_cli import interrupts

    real_prepare, real_step = fit_mod.prepare, fit_mod.Updater.step

    def lost_in_preparation(*a, **k):
        out = real_prepare(*a, **k)
        interrupts.RECEIVED.append(signal.SIGTERM)  # the handler ran; its exception is gone
        return out

    monkeypatch.setattr(fit_mod, "prepare", lost_in_preparation)
    out = tmp_path / "p.pt"
    r = cli("fit", demo, "--out", out, "--iterations", "50", "--quiet")
    assert r.exit_code == 130 and "nothing to save" in r.stderr and not out.exists(), r.stderr

    steps = []

    def lost_in_updates(self, ev):
        steps.append(1)
        if len(steps) == 3:
            interrupts.RECEIVED.append(signal.SIGINT)
        return real_step(self, ev)

    monkeypatch.setattr(fit_mod, "prepare", real_prepare)
    monkeypatch.setattr(fit_mod.Updater, "step", lost_in_updates)
    r = cli("fit", demo, "--out", out, "--iterations", "50", "--quiet")
    assert r.exit_code == 0 and "stopped early: interrupted" in r.stderr, r.stderr
    assert len(steps) == 3 and load_policy(out).metadata.stop_reason == "interrupted"


def test_an_early_signal_lost_inside_an_import_still_exits_130():
    """``__main__``'s handler before the imports raises SystemExit; if an import swallowed
    it, the record makes the program exit 130 once the imports are done."""
    code = (
        "import sys\n"
        "import nopg_cli.__main__ as m\n"
        "m._EARLY.append(15)\n"
        "sys.argv = ['nopg', '--version']\n"
        "m.run()\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       cwd=REPO)  # fmt: skip
    assert r.returncode == 130 and "version" not in r.stdout, (r.returncode, r.stdout, r.stderr)


def test_a_signal_during_records_imports_stops_the_recording(tmp_path, nopg_process):
    """SIGTERM while ``record`` imports its modules is deferred to the end of the import
    (raised there, it can abort the process) and then raised: the grid (57 600 episodes,
    many seconds) stops early. Once it was recorded and forgotten, and the grid ran on."""
    out = tmp_path / "g.npz"
    argv, env = nopg_process("record", "pendulum", "--source", "grid", "--grid", "120x120x4",
                             "--seed", "3", "--out", out)  # fmt: skip
    code = (
        "import os, signal, sys\n"
        "class SignalOnImport:\n"  # sends SIGTERM from inside the import system
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'nopg_cli.record.headless':\n"
        "            os.kill(os.getpid(), signal.SIGTERM)\n"
        "        return None\n"
        "sys.meta_path.insert(0, SignalOnImport())\n"
        "import nopg_cli.__main__ as m\n"
        f"sys.argv = ['nopg', *{[str(a) for a in argv[3:]]!r}]\n"
        "m.run()\n"
    )
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=600, cwd=REPO)  # fmt: skip
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode in (0, 130) and "interrupted" in r.stderr, (r.returncode, r.stderr)
    if r.returncode == 0:
        said = re.search(r"wrote .*: (\d+) episodes", r.stdout)
        assert said is not None and int(said.group(1)) < 120 * 120 * 4, r.stdout
        assert load_demos(out).n_episodes == int(said.group(1))
    else:
        assert not out.exists()
