"""Faults and hostile input, one test per class of issue 13: nothing lost, nothing crashes.

Each test reproduces a failure the tool had (a lost episode, an overwritten input, a NaN
controller passed, a cut file under a final name, a traceback) and asserts the guarantee the
README's "Guarantees" section states instead.
"""

from __future__ import annotations

import errno
import io
import json
import os
import signal
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from nopg_cli import demos as demos_mod
from nopg_cli.demos import load_demos, save_demos
from nopg_cli.errors import NopgError
from nopg_cli.export import parity_diff
from nopg_cli.files import atomic_target
from nopg_cli.policy import load_policy, save_policy
from tests.conftest import synthetic_demos


def one_line_error(r, *words: str) -> None:
    """Exit 2, exactly one line on stderr, no traceback, naming each of ``words``."""
    assert r.exit_code == 2, (r.exit_code, r.output, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), r.stderr
    for w in words:
        assert str(w) in lines[0], (w, lines[0])


@pytest.fixture(scope="module")
def fitted(tmp_path_factory) -> dict[str, Path]:
    """Two scripted mountaincar episodes and a two-update NOPG-D policy fitted on them."""
    from click.testing import CliRunner

    from nopg_cli.cli import main

    root = tmp_path_factory.mktemp("fitted")
    run = CliRunner().invoke
    demo, policy = root / "demo.npz", root / "policy.pt"
    args = ["record", "mountaincar", "--source", "script", "--episodes", "2", "--seed", "0"]
    assert run(main, [*args, "--out", str(demo)]).exit_code == 0
    r = run(main, ["fit", str(demo), "--out", str(policy), "--iterations", "2", "--quiet"])
    assert r.exit_code == 0, r.output
    return {"demo": demo, "policy": policy}


def copy(src: Path, dst: Path) -> Path:
    dst.write_bytes(src.read_bytes())
    return dst


def digest(path: Path) -> bytes:
    return path.read_bytes()


# -- 1. Ctrl+C during a save never loses the episode, and the count printed is the file's ----


def test_interrupt_inside_the_save_keeps_the_episode(cli, tmp_path, monkeypatch):
    out = tmp_path / "d.npz"
    real = np.savez_compressed
    calls = []

    def interrupted_write(*args, **kwargs):
        calls.append(int(kwargs["episode"][-1]) + 1)  # episodes in this write
        if len(calls) == 2:  # Ctrl+C lands inside the second write
            os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(demos_mod.np, "savez_compressed", interrupted_write)
    r = cli("record", "mountaincar", "--source", "script", "--episodes", "5", "--seed", "1",
            "--out", out)  # fmt: skip
    assert r.exit_code == 0, r.stderr
    assert "interrupted" in r.stderr
    on_disk = load_demos(out).n_episodes
    assert on_disk == calls[1] > calls[0]  # the write Ctrl+C landed in was finished
    assert f"{on_disk} episodes" in r.stdout
    assert not list(tmp_path.glob(".*partial*"))


def test_sigterm_stops_a_recording_like_ctrl_c(tmp_path, nopg_process):
    import subprocess
    import time

    out = tmp_path / "t.npz"
    argv, env = nopg_process("record", "mountaincar", "--source", "script", "--episodes",
                             "1000", "--seed", "2", "--out", out)  # fmt: skip
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120  # a guard against hanging, not a timing assertion
    while not out.exists():
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr.decode()
    saved = load_demos(out).n_episodes
    assert f"wrote {out}: {saved} episodes" in stdout.decode()


# -- 2. --force never replaces the command's own input, however it is spelled ------------


def test_fit_never_overwrites_its_demonstrations(cli, fitted, tmp_path, monkeypatch):
    demo = copy(fitted["demo"], tmp_path / "x.npz")
    before = digest(demo)
    os.link(demo, tmp_path / "hard.npz")
    (tmp_path / "sym.npz").symlink_to(demo)
    monkeypatch.chdir(tmp_path)
    for out in ("x.npz", "./x.npz", str(demo), "hard.npz", "sym.npz"):
        r = cli("fit", "x.npz", "--out", out, "--force", "--iterations", "1", "--quiet")
        one_line_error(r, "input")
        assert digest(demo) == before


def test_eval_never_overwrites_its_policy(cli, fitted, tmp_path):
    policy = copy(fitted["policy"], tmp_path / "p.pt")
    before = digest(policy)
    r = cli("eval", policy, "--rrd", policy, "--force", "--no-rollout")
    one_line_error(r, "input")
    sub = tmp_path / "png"
    sub.mkdir()
    os.link(policy, sub / "value_map.png")
    r = cli("eval", policy, "--png", sub, "--force", "--no-rollout")
    one_line_error(r, "input")
    assert digest(policy) == before


def test_export_never_overwrites_its_policy_by_another_name(cli, fitted, tmp_path):
    policy = copy(fitted["policy"], tmp_path / "p.pt")
    os.link(policy, tmp_path / "alias.pt")
    before = digest(policy)
    r = cli("export", policy, "--out", tmp_path / "alias.pt", "--force")
    one_line_error(r, "input")
    assert digest(policy) == before


# -- 3. a controller that outputs NaN fails the parity check -------------------------------


def test_parity_check_fails_non_finite_output():
    from nopg_cli.policy import make_policy

    obs = np.random.default_rng(0).normal(size=(8, 2))
    net = make_policy("d", obs, np.array([-1.0]), np.array([1.0]), seed=0)
    with torch.no_grad():
        good = net(torch.as_tensor(obs)).numpy()
    assert parity_diff(net, {"batch": good}, obs) == 0.0
    for bad in (np.nan, np.inf):
        got = good.copy()
        got[3, 0] = bad
        assert not parity_diff(net, {"batch": got}, obs) <= 1e-5


# -- 4. recordings and PNGs never appear cut under their final names -----------------------


def test_interrupted_rrd_leaves_no_file(cli, fitted, tmp_path, monkeypatch):
    import nopg_cli.viz as viz

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(viz, "log_history", boom)
    rrd = tmp_path / "out.rrd"
    r = cli("eval", fitted["policy"], "--rrd", rrd, "--episodes", "1", "--horizon", "20")
    assert r.exit_code == 130 and "not written" in r.stderr
    assert not rrd.exists()
    assert not list(tmp_path.glob(".*partial*"))


def test_full_disk_while_drawing_a_png_leaves_no_file(cli, fitted, tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    def full_disk(self, fname, **kwargs):
        Path(fname).write_bytes(b"\x89PNG\r\n")  # the first bytes, then the disk is full
        raise OSError(28, "No space left on device", str(fname))

    monkeypatch.setattr(Figure, "savefig", full_disk)
    png = tmp_path / "png"
    r = cli("eval", fitted["policy"], "--png", png, "--no-rollout")
    one_line_error(r, "No space left")
    assert not list(png.glob("*.png")) and not list(png.glob(".*"))


# -- 5. a late write error never loses a finished fit; an unwritable output fails first ---


def test_unwritable_output_is_refused_before_the_fit(cli, fitted, tmp_path, monkeypatch):
    import nopg_cli.fit as fit_mod

    def never(*a, **k):
        raise AssertionError("the fit ran although its output cannot be written")

    monkeypatch.setattr(fit_mod, "run_fit", never)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    r = cli("fit", fitted["demo"], "--out", blocker / "p.pt", "--quiet")
    one_line_error(r, "file is not a folder")


def test_a_failed_save_keeps_the_fit_under_a_rescue_name(cli, fitted, tmp_path, monkeypatch):
    import nopg_cli.policy as policy_mod

    real, calls = policy_mod.write_serialised, []

    def disk_full_once(path, data):
        calls.append(path)
        if len(calls) == 1:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, data)

    monkeypatch.setattr(policy_mod, "write_serialised", disk_full_once)
    out = tmp_path / "p.pt"
    r = cli("fit", fitted["demo"], "--out", out, "--iterations", "1", "--quiet")
    one_line_error(r, "rescued")
    assert not out.exists()
    rescued = Path(r.stderr.split("saved as ")[1].strip())
    assert rescued.parent == tmp_path and load_policy(rescued).metadata.task == "mountaincar"


def test_non_finite_policy_is_never_saved(tmp_path, fitted):
    pf = load_policy(fitted["policy"])
    with torch.no_grad():
        next(pf.net.parameters())[0, 0] = float("nan")
    with pytest.raises(NopgError, match="NaN or Inf"):
        save_policy(tmp_path / "nan.pt", pf)
    assert not (tmp_path / "nan.pt").exists()


# -- 6. magnitudes the math cannot hold are refused at the boundary ------------------------


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("actions", 1e300, ["'actions'", "beyond"]),
        ("observations", 1e300, ["'observations'", "beyond"]),
        ("actions", 3.0, ["outside", "bounds"]),
    ],
)
def test_extreme_data_are_refused(cli, tmp_path, field, value, words):
    d = synthetic_demos()
    arrays = d.arrays()
    arrays[field] = arrays[field].copy()
    arrays[field][2, 0] = value
    if field == "observations":
        arrays["next_observations"] = arrays["next_observations"].copy()
        arrays["next_observations"][1, 0] = value  # keep the chain intact
    path = tmp_path / "x.npz"
    np.savez(path, **arrays, metadata=np.array(json.dumps(d.metadata)))
    r = cli("fit", path, "--out", tmp_path / "p.pt", "--iterations", "1", "--quiet")
    one_line_error(r, *words)
    assert not (tmp_path / "p.pt").exists()


def test_an_action_outside_the_bounds_names_its_file_among_several(cli, tmp_path):
    """Two files fitted together, the bad action in the second: the error names that file
    and the transition's index in it, not in the merged data."""
    d = synthetic_demos()
    good = tmp_path / "good.npz"
    np.savez(good, **d.arrays(), metadata=np.array(json.dumps(d.metadata)))
    arrays = d.arrays()
    arrays["actions"] = arrays["actions"].copy()
    arrays["actions"][2, 0] = 3.0
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays, metadata=np.array(json.dumps(d.metadata)))
    r = cli("fit", good, bad, "--out", tmp_path / "p.pt", "--iterations", "1", "--quiet")
    one_line_error(r, str(bad), "at transition 2 ", "outside")
    assert str(good) not in r.stderr


@pytest.mark.parametrize("bandwidth", ["1e-300", "1e300"])
def test_extreme_bandwidths_never_crash_or_save_nan(cli, fitted, tmp_path, bandwidth):
    out = tmp_path / "p.pt"
    r = cli("fit", fitted["demo"], "--out", out, "--iterations", "2", "--quiet",
            "--state-bandwidth", bandwidth)  # fmt: skip
    assert r.exit_code in (0, 2), r.stderr
    if r.exit_code == 2:
        one_line_error(r)
        assert not out.exists()
    else:
        load_policy(out)  # finite, loadable


# -- 7. a small file cannot make the loader inflate gigabytes ------------------------------


def test_members_outside_the_schema_are_never_read(tmp_path):
    path = save_demos(tmp_path / "d.npz", synthetic_demos())
    with zipfile.ZipFile(path, "a") as zf:  # a member whose inflation would fail if tried
        info = zipfile.ZipInfo("junk.npy")
        info.compress_type = zipfile.ZIP_STORED
        zf.writestr(info, b"\x93NUMPY" + b"\xff" * 64)
    raw = bytearray(path.read_bytes())
    load_demos(path)  # only the schema's members are read
    assert bytes(raw) == path.read_bytes()


def test_array_headers_that_claim_more_than_the_file_holds(tmp_path):
    path = save_demos(tmp_path / "d.npz", synthetic_demos())
    lying = tmp_path / "lying.npz"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(lying, "w") as dst:
        for name in src.namelist():
            dst.writestr(name, src.read(name))
        info = zipfile.ZipInfo("rewards.npy")  # a later entry of the same name wins
        header = {"descr": "<f8", "fortran_order": False, "shape": (10**12,)}
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, header)
        with pytest.warns(UserWarning, match="Duplicate name"):
            dst.writestr(info, buf.getvalue() + b"\0" * 96)
    with pytest.raises(NopgError, match="claims") as e:
        load_demos(lying)
    assert str(lying) in str(e.value)


def test_oversized_members_are_refused_before_decompressing(tmp_path, monkeypatch):
    path = save_demos(tmp_path / "d.npz", synthetic_demos())
    monkeypatch.setattr(demos_mod, "MAX_MEMBER_BYTES", 100)
    with pytest.raises(NopgError, match="GiB"):
        load_demos(path)


# -- 8. option values the types accept but the code did not --------------------------------


@pytest.mark.parametrize(
    "args",
    [
        ["record", "mountaincar", "--source", "script", "--seed", "-1"],
        ["record", "mountaincar", "--source", "script", "--seed", str(2**70)],
        ["record", "mountaincar", "--source", "script", "--noise", "nan"],
        ["record", "mountaincar", "--source", "script", "--fps", "inf"],
        ["record", "pendulum", "--source", "grid", "--grid", "1000000x1000000x1"],
        ["fit", "DEMO", "--lr", "nan"],
        ["fit", "DEMO", "--kl-delta", "nan"],
        ["fit", "DEMO", "--gamma", "nan"],
        ["fit", "DEMO", "--gamma", "1.5"],
        ["fit", "DEMO", "--seed", "-3"],
        ["fit", "DEMO", "--pessimism", "nan"],
        ["fit", "DEMO", "--state-bandwidth", "nan"],
        ["fit", "DEMO", "--action-factor", "-1"],
        ["eval", "POLICY", "--seed", "-1", "--no-rollout"],
    ],
)
def test_option_values_are_checked(cli, fitted, tmp_path, args):
    args = [str(fitted["demo"]) if a == "DEMO" else a for a in args]
    args = [str(fitted["policy"]) if a == "POLICY" else a for a in args]
    out = ["--out", str(tmp_path / ("o.pt" if args[0] == "fit" else "o.npz"))]
    r = cli(*args, *(out if args[0] != "eval" else []))
    assert r.exit_code == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and r.stderr.strip()
    assert not list(tmp_path.iterdir())


# -- 9. files of the wrong kind say what they are -----------------------------------------


def test_a_policy_given_as_demonstrations(cli, fitted):
    for cmd in (["info"], ["fit"]):
        r = cli(*cmd, fitted["policy"])
        one_line_error(r, fitted["policy"], "policy file")


def test_demonstrations_given_as_a_policy(cli, fitted, tmp_path):
    for cmd in (["eval", "--no-rollout"], ["export", "--out", str(tmp_path / "x.ts.pt")]):
        r = cli(cmd[0], fitted["demo"], *cmd[1:])
        one_line_error(r, fitted["demo"], "demonstration file")


def _edit_policy(src: Path, dst: Path, edit) -> Path:
    blob = torch.load(src, weights_only=True)
    edit(blob)
    torch.save(blob, dst)
    return dst


@pytest.mark.parametrize(
    "what",
    ["nan weight", "obs_dim", "act_dim", "bounds", "nan model", "gamma", "bandwidth"],
)
def test_hand_edited_policies_are_refused_at_load(cli, fitted, tmp_path, what):
    def edit(blob):
        meta = json.loads(blob["metadata"])
        if what == "nan weight":
            blob["state_dict.mean_head.bias"][0] = float("nan")
        elif what == "nan model":
            blob["model.q"][0] = float("nan")
        elif what == "bandwidth":
            blob["model.h_s"][0] = 0.0
        elif what == "obs_dim":
            meta["obs_dim"] = 3
        elif what == "act_dim":
            meta["act_dim"] = 2
        elif what == "bounds":
            meta["action_low"] = [2.0]
        elif what == "gamma":
            meta["gamma"] = 1.5
        blob["metadata"] = json.dumps(meta)

    bad = _edit_policy(fitted["policy"], tmp_path / "bad.pt", edit)
    r = cli("eval", bad, "--no-rollout")
    one_line_error(r, bad, "corrupt policy file")


# -- 10. the small ones ----------------------------------------------------------------------


def test_stale_temporary_files_are_cleaned_up(tmp_path):
    target = tmp_path / "d.npz"
    dead = 2**22 + 12345  # above the default pid_max: no such process
    stale = tmp_path / f".d.npz.partial-{dead}"
    stale.write_bytes(b"half a file")
    with atomic_target(target) as tmp:
        tmp.write_bytes(b"whole")
    assert target.read_bytes() == b"whole" and not stale.exists()


def test_ctrl_c_during_preparation_says_nothing_was_written(cli, fitted, tmp_path, monkeypatch):
    import nopg_cli.fit as fit_mod

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(fit_mod, "prepare", interrupted)
    r = cli("fit", fitted["demo"], "--out", tmp_path / "p.pt", "--quiet")
    assert r.exit_code == 130 and "Aborted" not in r.output + r.stderr
    assert "nothing to save" in r.stderr
    assert not (tmp_path / "p.pt").exists()


def test_the_same_file_twice_is_refused(cli, fitted, tmp_path):
    link = tmp_path / "again.npz"
    link.symlink_to(fitted["demo"])
    r = cli("fit", fitted["demo"], link, "--out", tmp_path / "p.pt")
    one_line_error(r, "given twice")
    r = cli("info", fitted["demo"], fitted["demo"])
    one_line_error(r, "given twice")


def test_one_episode_has_no_interval(cli, fitted):
    r = cli("eval", fitted["policy"], "--episodes", "1", "--horizon", "30")
    assert r.exit_code == 0, r.stderr
    assert "± 0.0" not in r.stdout and "no interval" in r.stdout
