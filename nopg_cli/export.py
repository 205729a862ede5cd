"""``nopg export``: a policy file a controller loads without Python or nopg_cli.

The exported module maps a batch of raw observations (m, dS) to actuator commands (m, dA)
with every step in between: input standardisation, the tanh bounds, clipping to the action
bounds. A NOPG-S policy exports its mean action (what a controller should apply; the
Gaussian's spread only matters while learning). The graph is built from a small standalone
``DeployedPolicy`` holding copies of the weights, so it contains no nopg_cli classes.

Numbers: the weights are the trained float64 weights, unrounded, and every format computes
and returns float64, so the export reproduces ``nopg eval``'s actions to the last bits.
TorchScript also accepts float32 (or any floating) input and casts it; the pt2 and ONNX
graphs have a fixed input dtype, float64 (``metadata["input_dtype"]``).

Formats: ``torchscript`` (``torch::jit::load`` in libtorch), ``pt2`` (``torch.export``,
for AOTInductor / ExecuTorch tool chains) and ``onnx`` (onnxruntime and friends; needs the
``onnx`` extras). Each carries its metadata as JSON (``nopg.json``): TorchScript and pt2 as
an extra file in the archive, ONNX in the model's ``metadata_props``.

Every export is checked right after writing: a fresh Python process that imports only torch
(or onnxruntime and numpy) loads the file and computes actions for a seeded batch of
observations drawn uniformly over the task's state bounds; a difference above
``PARITY_TOL`` from the in-memory policy removes the file and raises ``NopgError``.
"""

# No ``from __future__ import annotations`` here: TorchScript must read DeployedPolicy's
# buffer annotations as real types, not strings.
import contextlib
import hashlib
import importlib.util
import io
import json
import logging
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from nopg_cli import __version__
from nopg_cli.errors import NopgError
from nopg_cli.files import (
    atomic_target,
    check_writable,
    refuse_existing,
    refuse_own_input,
    write_serialised,
)
from nopg_cli.policy import PolicyFile, PolicyNet, check_fits_task, load_policy

FORMATS = ("torchscript", "pt2", "onnx")
SUFFIXES = {"torchscript": ".ts.pt", "pt2": ".pt2", "onnx": ".onnx"}
METADATA_KEY = "nopg.json"
INPUT_NAME, OUTPUT_NAME = "obs", "action"
PARITY_TOL = 1e-5
PARITY_BATCH = 256
PARITY_SEED = 0
PARITY_TIMEOUT_S = 300
EXPORT_FORMAT_VERSION = 1


class DeployedPolicy(nn.Module):
    """Raw observations (m, dS), any floating dtype → bounded mean actions (m, dA), float64.

    A plain copy of a ``PolicyNet``'s deterministic path, written with torch functions
    only, so that TorchScript, ``torch.export`` and ONNX see one small graph.
    """

    obs_mean: Tensor
    obs_scale: Tensor
    w_hidden: Tensor
    b_hidden: Tensor
    w_mean: Tensor
    b_mean: Tensor
    centre: Tensor
    half_range: Tensor
    low: Tensor
    high: Tensor

    def __init__(self, net: PolicyNet) -> None:
        super().__init__()
        hidden, mean_head = net.body[0], net.mean_head
        assert isinstance(hidden, nn.Linear)
        tensors = {
            "obs_mean": net.obs_mean,
            "obs_scale": net.obs_scale,
            "w_hidden": hidden.weight,
            "b_hidden": hidden.bias,
            "w_mean": mean_head.weight,
            "b_mean": mean_head.bias,
            "centre": net.centre,
            "half_range": net.half_range,
            "low": net.centre - net.half_range,
            "high": net.centre + net.half_range,
        }
        # Buffers, not parameters: a deployed policy is never trained, and copies (clone) so
        # that the export does not alias the live network.
        for name, t in tensors.items():
            self.register_buffer(name, t.detach().to(torch.float64).clone())

    def forward(self, obs: Tensor) -> Tensor:
        x = (obs.to(torch.float64) - self.obs_mean) / self.obs_scale
        z = torch.relu(torch.nn.functional.linear(x, self.w_hidden, self.b_hidden))
        a = self.centre + self.half_range * torch.tanh(
            torch.nn.functional.linear(z, self.w_mean, self.b_mean)
        )
        # tanh already bounds a; the clip makes "never outside the bounds" exact in floating
        # point too (centre + half_range may round one ulp past high).
        return torch.minimum(torch.maximum(a, self.low), self.high)


@dataclass
class ExportResult:
    """What ``export_policy`` wrote and how closely the reloaded file matched."""

    path: Path
    format: str
    max_abs_diff: float
    n_observations: int
    metadata: dict[str, Any]


def default_out(policy: Path, fmt: str) -> Path:
    """``policies/x.pt`` → ``policies/x.ts.pt`` / ``x.pt2`` / ``x.onnx``."""
    return policy.with_suffix(SUFFIXES[fmt])


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file's bytes (the exported file's link to its source policy)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def parity_observations(
    task_name: str, n: int = PARITY_BATCH, seed: int = PARITY_SEED
) -> np.ndarray:
    """(n, dS) float64 observations drawn uniformly (seeded) over the task's state bounds."""
    from nopg_cli.tasks import get_task

    low, high = get_task(task_name).state_bounds()
    return np.random.default_rng(seed).uniform(low, high, size=(n, len(low)))


def export_metadata(pf: PolicyFile, policy_path: Path, fmt: str) -> dict[str, Any]:
    """The JSON that travels inside the exported file: enough to wire it to a controller."""
    from nopg_cli.tasks import get_task

    m = pf.metadata
    obs_low, obs_high = get_task(m.task).state_bounds()
    return {
        "export_format_version": EXPORT_FORMAT_VERSION,
        "format": fmt,
        "task": m.task,
        "env_id": m.env_id,
        "variant": m.variant,
        "action": "mean" if m.variant == "s" else "deterministic",
        "obs_dim": m.obs_dim,
        "act_dim": m.act_dim,
        "obs_low": obs_low.tolist(),
        "obs_high": obs_high.tolist(),
        "state_labels": list(m.state_labels),
        "action_low": list(m.action_low),
        "action_high": list(m.action_high),
        "input_name": INPUT_NAME,
        "output_name": OUTPUT_NAME,
        "input_dtype": "float32 or float64" if fmt == "torchscript" else "float64",
        "output_dtype": "float64",
        "source_policy": policy_path.name,
        "source_policy_sha256": file_sha256(policy_path),
        "data_fingerprint": m.data_fingerprint,
        "policy_package_version": m.package_version,
        "package_version": __version__,
        "torch_version": torch.__version__,
    }


# -- writers -------------------------------------------------------------------------------


@contextlib.contextmanager
def _quiet_torchscript() -> Iterator[None]:
    """Silence torch ≥ 2.10's "torch.jit.* is deprecated" warnings, and only those.

    TorchScript is deprecated in favour of torch.export, but it is still the one format
    libtorch's C++ ``torch::jit::load`` reads, which is why we write it on purpose; the
    warning tells the user nothing they can act on.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message=r".*torch\.jit\.\w+` is deprecated", category=DeprecationWarning
        )
        yield


def _write_torchscript(module: DeployedPolicy, path: Path, meta_json: str) -> None:
    with _quiet_torchscript():
        scripted = torch.jit.script(module)  # script, not trace: any batch size, any dtype
        # A buffer, not a path: given a path, the archive is named after the file's stem,
        # which fails for names like ".partial-p" (an --out without a suffix).
        buf = io.BytesIO()
        torch.jit.save(scripted, buf, _extra_files={METADATA_KEY: meta_json})
    write_serialised(path, buf.getbuffer())


def _example_and_dynamic_shapes(module: DeployedPolicy) -> tuple[tuple[Tensor], dict[str, Any]]:
    """Example input for graph capture, with the batch dimension marked dynamic (≥ 1)."""
    example = torch.zeros(4, module.obs_mean.shape[0], dtype=torch.float64)
    return (example,), {"obs": {0: torch.export.Dim("batch", min=1)}}


def _write_pt2(module: DeployedPolicy, path: Path, meta_json: str) -> None:
    args, dynamic = _example_and_dynamic_shapes(module)
    program = torch.export.export(module, args, dynamic_shapes=dynamic, strict=False)
    # A buffer, not a path: torch.export.save logs a warning for names not ending in .pt2,
    # and --out may name anything.
    buf = io.BytesIO()
    torch.export.save(program, buf, extra_files={METADATA_KEY: meta_json})
    write_serialised(path, buf.getbuffer())


@contextlib.contextmanager
def _quiet_onnx_exporter() -> Iterator[None]:
    """Silence what torch.onnx (dynamo exporter) prints on a clean, successful export.

    ``verbose=False`` (at the call) stops its "[torch.onnx] ..." progress lines. Two more
    bits of noise are neither ours nor the user's to fix: one logged warning per
    torchvision op it cannot register when torchvision is absent, and a FutureWarning
    about pytree's ``LeafSpec`` raised inside torch's own ``run_decompositions``. Errors
    still raise.
    """
    registration = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registration.level
    registration.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*LeafSpec", category=FutureWarning)
            yield
    finally:
        registration.setLevel(level)


def _write_onnx(module: DeployedPolicy, path: Path, meta_json: str) -> None:
    args, dynamic = _example_and_dynamic_shapes(module)
    with _quiet_onnx_exporter():
        program = torch.onnx.export(
            module,
            args,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_shapes=dynamic,
            dynamo=True,
            verbose=False,
        )
    assert program is not None  # the dynamo exporter always returns its ONNXProgram
    program.model.metadata_props[METADATA_KEY] = meta_json
    # One self-contained file (weights inline: no side .data file for a controller to
    # carry), serialised here and written by our own code, so a full disk is the OSError
    # that names the file (``write_serialised``). The same bytes as ``program.save(path,
    # external_data=False)``.
    write_serialised(path, program.model_proto.SerializeToString())


def _check_onnx_available() -> None:
    missing = [m for m in ("onnxscript", "onnx", "onnxruntime") if not importlib.util.find_spec(m)]
    if missing:
        raise NopgError(f"--format onnx needs {', '.join(missing)}: pip install 'nopg-cli[onnx]'")


WRITERS = {"torchscript": _write_torchscript, "pt2": _write_pt2, "onnx": _write_onnx}


# -- the fresh-process parity check ------------------------------------------------------------

# Runs in a fresh interpreter with nopg_cli made unimportable, so the file is proven to stand
# on its own. argv: format, model file, work dir. Reads obs.npy (float64); writes
# batch.npy (the whole batch), single.npy (the first row alone: batch size 1 must work),
# for TorchScript batch_f32.npy (float32 input), and meta.json (the metadata it found).
_LOADER = r"""
import json, sys, warnings
sys.modules["nopg_cli"] = None  # any import of nopg_cli now fails
fmt, model, work = sys.argv[1:4]
import numpy as np
obs = np.load(work + "/obs.npy")
out = {}
if fmt == "onnx":
    import onnxruntime as ort
    sess = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map.get("nopg.json", "")
    name = sess.get_inputs()[0].name
    run = lambda x: sess.run(None, {name: x})[0]
else:
    import torch
    if fmt == "torchscript":
        extra = {"nopg.json": ""}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit.load is deprecated
            module = torch.jit.load(model, _extra_files=extra)
    else:
        extra = {"nopg.json": ""}
        with open(model, "rb") as fh:
            module = torch.export.load(fh, extra_files=extra).module()
    meta = extra["nopg.json"]
    meta = meta.decode() if isinstance(meta, bytes) else meta
    def run(x):
        with torch.no_grad():
            return module(torch.from_numpy(x)).numpy()
    if fmt == "torchscript":
        out["batch_f32"] = run(obs.astype(np.float32))
out["batch"] = run(obs)
out["single"] = run(obs[:1])
for key, value in out.items():
    np.save(work + "/" + key + ".npy", np.asarray(value))
with open(work + "/meta.json", "w") as fh:
    fh.write(meta)
assert "nopg_cli" not in [m.split(".")[0] for m in sys.modules if sys.modules[m] is not None]
"""


def reference_actions(net: PolicyNet, obs: np.ndarray) -> np.ndarray:
    """The in-memory policy's mean actions for (m, dS) float64 observations."""
    with torch.no_grad():
        return net(torch.as_tensor(obs, dtype=torch.float64)).numpy()


def run_loader(
    fmt: str, path: Path, obs: np.ndarray
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Load ``path`` in a fresh process; (actions by name, metadata found in the file)."""
    with tempfile.TemporaryDirectory(prefix="nopg-export-") as work:
        np.save(Path(work) / "obs.npy", np.asarray(obs, dtype=np.float64))
        try:
            proc = subprocess.run(
                [sys.executable, "-c", _LOADER, fmt, str(path.resolve()), work],
                cwd=work,  # so the source tree is not on the loader's sys.path
                capture_output=True,
                text=True,
                timeout=PARITY_TIMEOUT_S,
            )
        except subprocess.TimeoutExpired:
            raise NopgError(f"parity check: loading timed out after {PARITY_TIMEOUT_S} s") from None
        if proc.returncode != 0:
            lines = proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"]
            raise NopgError(f"parity check: a fresh process could not run it ({lines[-1]})")
        actions = {p.stem: np.load(p) for p in Path(work).glob("*.npy") if p.stem != "obs"}
        raw = (Path(work) / "meta.json").read_text()
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError:
        raise NopgError("parity check: no nopg.json metadata in the written file") from None
    return actions, meta


def parity_diff(net: PolicyNet, actions: dict[str, np.ndarray], obs: np.ndarray) -> float:
    """Max |reloaded − in-memory| over every array the loader returned (inf on bad shape)."""
    ref = reference_actions(net, obs)
    refs = {
        "batch": ref,
        "single": ref[:1],
        # float32 input: compare with the policy on the same (rounded) observations.
        "batch_f32": reference_actions(net, obs.astype(np.float32).astype(np.float64)),
    }
    worst = 0.0
    for key, got in actions.items():
        want = refs[key]
        # NaN compares False with everything, so max() would keep 0: any non-finite output
        # (a controller commanding NaN) is an infinite difference.
        if got.shape != want.shape or got.dtype != np.float64 or not np.isfinite(got).all():
            return float("inf")
        worst = max(worst, float(np.max(np.abs(got - want))))
    return worst


# -- the entry point ---------------------------------------------------------------------------


def export_policy(
    policy_path: str | Path,
    fmt: str = "torchscript",
    out: str | Path | None = None,
    *,
    force: bool = False,
) -> ExportResult:
    """Write ``policy_path`` as ``fmt``, check it in a fresh process, return the result.

    Raises ``NopgError`` (nothing written, nothing overwritten) for a bad policy file, an
    existing output without ``force``, a missing ONNX tool chain or a failed parity check.
    """
    if fmt not in FORMATS:
        raise NopgError(f"unknown export format {fmt!r} (one of {', '.join(FORMATS)})")
    policy_path = Path(policy_path)
    target = Path(out) if out is not None else default_out(policy_path, fmt)
    refuse_own_input(target, [policy_path])
    refuse_existing(target, force)
    pf = load_policy(policy_path, need_model=False)  # the network is all an export needs
    from nopg_cli.tasks import get_task

    check_fits_task(pf, get_task(pf.metadata.task, policy_path), policy_path)
    check_writable(target)
    if fmt == "onnx":
        _check_onnx_available()
    meta = export_metadata(pf, policy_path, fmt)
    module = DeployedPolicy(pf.net).eval()
    # Write and check under a side name: a failed export never replaces a good file.
    # Not holding Ctrl+C: the check runs a process for up to PARITY_TIMEOUT_S.
    with atomic_target(target, hold_signals=False) as partial:
        WRITERS[fmt](module, partial, json.dumps(meta, sort_keys=True))
        obs = parity_observations(meta["task"])
        actions, found = run_loader(fmt, partial, obs)
        if found != meta:
            raise NopgError("parity check: the file's nopg.json metadata does not match")
        diff = parity_diff(pf.net, actions, obs)
        if not diff <= PARITY_TOL:
            raise NopgError(
                f"parity check failed: max |action difference| {diff:.3g} > {PARITY_TOL:g} "
                "between the exported file and the policy; nothing written",
                target,
            )
    return ExportResult(target, fmt, diff, len(obs), meta)
