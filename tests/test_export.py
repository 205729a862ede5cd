"""``nopg export``: fresh-process parity per format, metadata in the file, the C++ example,
bad input."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import nopg_cli.export as export_mod
from nopg_cli import __version__
from nopg_cli.export import (
    FORMATS,
    PARITY_TOL,
    SUFFIXES,
    DeployedPolicy,
    export_policy,
    parity_observations,
    run_loader,
)
from nopg_cli.policy import PolicyFile, load_policy, make_policy, save_policy
from nopg_cli.policy_metadata import PolicyMetadata

REPO = Path(__file__).resolve().parent.parent
TASK_LOW, TASK_HIGH = np.array([-1.0]), np.array([1.0])  # mountaincar's action bounds


def write_policy(path: Path, variant: str, seed: int = 3) -> Path:
    """A small random mountaincar policy file, made in-process (no fit)."""
    rng = np.random.default_rng(seed)
    obs = np.column_stack([rng.uniform(-1.2, 0.6, 40), rng.uniform(-0.07, 0.07, 40)])
    net = make_policy(variant, obs, TASK_LOW, TASK_HIGH, seed=seed)
    meta = {
        "task": "mountaincar",
        "env_id": "MountainCarContinuous-v0",
        "env_kwargs": {"max_episode_steps": 999},
        "variant": variant,
        "obs_dim": 2,
        "act_dim": 1,
        "action_low": TASK_LOW.tolist(),
        "action_high": TASK_HIGH.tolist(),
        "state_labels": ["position", "velocity"],
        "data_fingerprint": f"test-{variant}-{seed}",
        "package_version": __version__,
    }
    return save_policy(path, PolicyFile(net=net, metadata=PolicyMetadata(**meta), model={}))


@pytest.fixture(scope="module")
def policies(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("policies")
    return {v: write_policy(root / f"mountaincar-{v}.pt", v) for v in ("d", "s")}


def policy_actions(policy: Path, obs: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return (
            load_policy(policy, need_model=False)
            .net(torch.as_tensor(obs, dtype=torch.float64))
            .numpy()
        )


def copy_policy(src: Path, dst_dir: Path) -> Path:
    dst = dst_dir / src.name
    dst.write_bytes(src.read_bytes())
    return dst


def check_metadata(meta: dict, policy: Path, variant: str, fmt: str) -> None:
    assert meta["task"] == "mountaincar" and meta["variant"] == variant
    assert meta["format"] == fmt
    assert (meta["obs_dim"], meta["act_dim"]) == (2, 1)
    assert meta["action_low"] == [-1.0] and meta["action_high"] == [1.0]
    assert len(meta["obs_low"]) == 2 and meta["obs_low"][0] == pytest.approx(-1.2)
    assert meta["source_policy_sha256"] == hashlib.sha256(policy.read_bytes()).hexdigest()
    assert meta["data_fingerprint"] == f"test-{variant}-3"
    assert meta["package_version"] == __version__


@pytest.mark.parametrize("variant", ["d", "s"])
@pytest.mark.parametrize("fmt", FORMATS)
def test_export_matches_the_policy_in_a_fresh_process(cli, policies, tmp_path, fmt, variant):
    policy = copy_policy(policies[variant], tmp_path)
    result = cli("export", policy, "--format", fmt)
    assert result.exit_code == 0, result.stderr
    out = policy.with_suffix(SUFFIXES[fmt])
    assert out.is_file() and f"wrote {out}" in result.output and "parity" in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([policy.name, out.name])
    # Our own fresh-process load, on observations other than export's, far outside the
    # state bounds too: same actions, and never outside the action bounds.
    rng = np.random.default_rng(7)
    obs = np.concatenate(
        [parity_observations("mountaincar", 64, seed=7), rng.normal(0, 50, (8, 2))]
    )
    actions, meta = run_loader(fmt, out, obs)
    want = policy_actions(policy, obs)
    for key, got in actions.items():
        ref = want[:1] if key == "single" else want
        assert got.dtype == np.float64 and got.shape == ref.shape, key
        assert np.max(np.abs(got - ref)) <= PARITY_TOL, key
        assert np.all(np.abs(got) <= 1.0), key
    assert ("batch_f32" in actions) == (fmt == "torchscript")
    check_metadata(meta, policy, variant, fmt)


def test_export_result_reports_the_parity(policies, tmp_path):
    r = export_policy(policies["s"], "torchscript", tmp_path / "p.ts.pt")
    assert r.n_observations == export_mod.PARITY_BATCH
    assert 0.0 <= r.max_abs_diff <= PARITY_TOL
    assert r.metadata["action"] == "mean"


def test_metadata_readable_with_each_formats_own_tools(policies, tmp_path):
    """Not via our loader: the standard readers see nopg.json too."""
    policy = policies["d"]
    paths = {f: export_policy(policy, f, tmp_path / f"p{SUFFIXES[f]}").path for f in FORMATS}
    extra = {"nopg.json": ""}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit.load is deprecated
        torch.jit.load(str(paths["torchscript"]), _extra_files=extra)
    found = {"torchscript": json.loads(extra["nopg.json"])}
    extra = {"nopg.json": ""}
    torch.export.load(str(paths["pt2"]), extra_files=extra)
    found["pt2"] = json.loads(extra["nopg.json"])
    import onnx

    props = {p.key: p.value for p in onnx.load(str(paths["onnx"])).metadata_props}
    found["onnx"] = json.loads(props["nopg.json"])
    for fmt, meta in found.items():
        check_metadata(meta, policy, "d", fmt)


def test_deployed_policy_has_no_nopg_classes_and_takes_float32(policies):
    net = load_policy(policies["s"], need_model=False).net
    module = DeployedPolicy(net)
    # The captured graph is torch operators only, on tensors copied from the policy.
    batch = torch.export.Dim("batch", min=1)
    ep = torch.export.export(
        module, (torch.zeros(3, 2, dtype=torch.float64),), dynamic_shapes={"obs": {0: batch}}
    )
    calls = [n.target for n in ep.graph.nodes if n.op == "call_function"]
    assert calls and all(isinstance(t, torch._ops.OpOverload) for t in calls)
    assert {t.namespace for t in calls} == {"aten"}
    with torch.no_grad():  # the export holds copies: later changes to the net do not leak in
        net.mean_head.bias.add_(1.0)
    assert not torch.equal(module.b_mean, net.mean_head.bias)
    net = load_policy(policies["s"], need_model=False).net
    obs = parity_observations("mountaincar", 16)
    with torch.no_grad():
        got32 = module(torch.as_tensor(obs, dtype=torch.float32))
        want = net(torch.as_tensor(obs.astype(np.float32), dtype=torch.float64))
    assert got32.dtype == torch.float64
    torch.testing.assert_close(got32, want, rtol=0, atol=0)


@pytest.mark.parametrize("fmt", FORMATS)
def test_export_prints_one_line_and_no_noise(nopg_process, policies, tmp_path, fmt):
    """The torch.jit deprecations and the ONNX exporter's chatter (progress lines, logged
    warnings, FutureWarnings) are handled, not shown, even with every warning enabled."""
    argv, env = nopg_process("export", policies["d"], "--format", fmt, "--out", tmp_path / "p")
    argv[1:1] = ["-W", "always"]
    proc = subprocess.run(argv, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert len(proc.stdout.splitlines()) == 1 and proc.stdout.startswith("wrote ")


def test_failed_parity_removes_the_file_and_keeps_the_old_one(cli, policies, tmp_path, monkeypatch):
    class Broken(DeployedPolicy):
        def __init__(self, net):
            super().__init__(net)
            self.b_mean += 1e-3  # a small, wrong copy of the weights

    monkeypatch.setattr(export_mod, "DeployedPolicy", Broken)
    out = tmp_path / "p.ts.pt"
    out.write_bytes(b"previous export")
    result = cli("export", policies["d"], "--out", out, "--force")
    assert result.exit_code == 2
    assert "parity check failed" in result.stderr and len(result.stderr.splitlines()) == 1
    assert out.read_bytes() == b"previous export"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.ts.pt"]
    result = cli("export", policies["d"], "--out", tmp_path / "new.onnx", "--format", "onnx")
    assert result.exit_code == 2 and not (tmp_path / "new.onnx").exists()


# -- bad input -------------------------------------------------------------------------------


def one_line_error(result) -> str:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.stderr
    return lines[0]


@pytest.mark.parametrize("content", [b"not a policy\n", b"PK\x03\x04garbage"])
def test_not_a_policy_file(cli, tmp_path, content):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(content)
    assert "bad.pt" in one_line_error(cli("export", bad))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.pt"]


def test_a_demonstration_file_is_not_a_policy(cli, tmp_path, demos):
    from nopg_cli.demos import save_demos

    path = tmp_path / "demos.npz"
    save_demos(path, demos)
    assert "demos.npz" in one_line_error(cli("export", path, "--out", tmp_path / "x.ts.pt"))
    assert not (tmp_path / "x.ts.pt").exists()


def test_missing_policy_file(cli, tmp_path):
    assert "no such file" in one_line_error(cli("export", tmp_path / "nope.pt"))


def test_unknown_format(cli, policies, tmp_path):
    result = cli("export", policies["d"], "--format", "tflite", "--out", tmp_path / "x")
    assert result.exit_code == 2 and "tflite" in result.stderr
    assert not (tmp_path / "x").exists()


def test_existing_output_needs_force(cli, policies, tmp_path):
    out = tmp_path / "p.onnx"
    out.write_bytes(b"keep me")
    line = one_line_error(cli("export", policies["d"], "--format", "onnx", "--out", out))
    assert "already exists" in line and "--force" in line
    assert out.read_bytes() == b"keep me"
    result = cli("export", policies["d"], "--format", "onnx", "--out", out, "--force")
    assert result.exit_code == 0, result.stderr
    assert out.read_bytes()[:16] != b"keep me"


def test_refuses_to_overwrite_the_policy_itself(cli, policies, tmp_path):
    policy = copy_policy(policies["d"], tmp_path)
    before = policy.read_bytes()
    assert "input" in one_line_error(cli("export", policy, "--out", policy, "--force"))
    assert policy.read_bytes() == before


# -- the C++ example -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def policy_demo(tmp_path_factory) -> Path:
    """examples/cpp built once per session against this interpreter's torch (~20-60 s)."""
    build = tmp_path_factory.mktemp("cpp-build")
    proc = subprocess.run(
        [
            "make",
            "-C",
            str(REPO / "examples" / "cpp"),
            f"PYTHON={sys.executable}",
            f"BUILD={build}",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return build / "policy_demo"


def parse_actions(stdout: str) -> np.ndarray:
    return np.array([[float(v) for v in line.split()] for line in stdout.splitlines()])


@pytest.mark.slow  # builds the C++ example against libtorch (about a minute)
@pytest.mark.parametrize("variant", ["d", "s"])
def test_cpp_controller_matches_python(policy_demo, policies, tmp_path, variant):
    exported = export_policy(policies[variant], "torchscript", tmp_path / "p.ts.pt").path
    obs = parity_observations("mountaincar", 32, seed=11)
    lines = [" ".join(repr(float(v)) for v in row) for row in obs]
    stdin = "\n".join(lines[:5] + ["", "  "] + lines[5:]) + "\n"  # blank lines are skipped
    proc = subprocess.run(
        [str(policy_demo), str(exported)], input=stdin, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    got = parse_actions(proc.stdout)
    want = policy_actions(policies[variant], obs)
    assert got.shape == want.shape
    assert np.max(np.abs(got - want)) <= 1e-5
    assert '"task": "mountaincar"' in proc.stderr  # the metadata reached C++ too
    # Observations as arguments, one per argument, any whitespace between the numbers.
    x, y = (float(v) for v in obs[1])
    argv = [lines[0], f"  {x!r}\t{y!r} "]
    proc = subprocess.run([str(policy_demo), str(exported), *argv], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert np.max(np.abs(parse_actions(proc.stdout) - want[:2])) <= 1e-5


@pytest.mark.slow
def test_cpp_controller_rejects_bad_observations(policy_demo, policies, tmp_path):
    exported = export_policy(policies["d"], "torchscript", tmp_path / "p.ts.pt").path
    for bad in ("1 2 3", "0.1 x", "0.1"):
        proc = subprocess.run(
            [str(policy_demo), str(exported), bad], capture_output=True, text=True
        )
        assert proc.returncode == 2 and "bad observation" in proc.stderr, bad
    proc = subprocess.run([str(policy_demo), str(policies["d"])], capture_output=True, text=True)
    assert proc.returncode == 2 and "cannot load" in proc.stderr
