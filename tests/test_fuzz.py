"""Generated hostile input (hypothesis): mutated demonstration and policy files and option
values through ``info``, ``fit --iterations 2``, ``eval --no-rollout`` and ``export``.

The property, for every case: exit 0, or exit 2 with one ``Error:`` line on stderr; never a
traceback (the runner re-raises any exception), never a changed input file, never a file
under a final name that does not load. The default profile is small and derandomised, for
CI (profile ``ci``, ``conftest.py``); ``pytest tests/test_fuzz.py --hypothesis-profile=long``
runs the long search.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from nopg_cli.cli import main
from nopg_cli.demos import ARRAY_FIELDS, REQUIRED_METADATA, load_demos, save_demos
from nopg_cli.policy import load_policy
from tests.conftest import synthetic_demos

ODD_VALUES = [math.nan, math.inf, -math.inf, 1e300, -1e300, 1e9 + 1, 5e-324, -0.0, 2.0, -3.0]
DTYPES = ["float32", "float16", "int64", "int8", "uint64", "bool", "complex128", "<U3", "object"]
JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3)
    ),
    max_leaves=6,
)


def run(*args: str | Path):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def check(r, inputs: dict[Path, bytes], outputs: list[Path], loader) -> None:
    """The fuzz property (module docstring) for one CLI result."""
    assert r.exit_code in (0, 2), (r.exit_code, r.stdout, r.stderr)
    if r.exit_code == 2:
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("Error: "), r.stderr
    assert "Traceback" not in r.stderr
    for path, before in inputs.items():
        assert path.read_bytes() == before, f"{path} changed"
    for out in outputs:
        if out.exists():
            loader(out)
        assert not list(out.parent.glob(f".{out.name}.partial-*"))


# -- demonstration files ------------------------------------------------------------------


def base_arrays() -> tuple[dict[str, np.ndarray], dict]:
    d = synthetic_demos((6, 5, 4))
    return d.arrays(), dict(d.metadata)


@st.composite
def demo_bytes(draw) -> bytes:
    """A valid 15-transition mountaincar file, then one generated mutation of it."""
    arrays, meta = base_arrays()
    kind = draw(
        st.sampled_from(
            ["none", "truncate", "flip", "dtype", "shape", "value", "drop", "extra", "meta"]
        )
    )
    field = draw(st.sampled_from(ARRAY_FIELDS))
    raw_meta: str | None = None
    if kind == "dtype":
        dtype = draw(st.sampled_from(DTYPES))
        arrays[field] = arrays[field].astype(dtype)
    elif kind == "shape":
        how = draw(st.sampled_from(["ravel", "axis", "transpose", "rows", "empty"]))
        a = arrays[field]
        arrays[field] = {
            "ravel": lambda: a.reshape(-1),
            "axis": lambda: a[..., None],
            "transpose": lambda: a.T,
            "rows": lambda: a[: draw(st.integers(0, len(a) - 1))],
            "empty": lambda: a[:0],
        }[how]()
    elif kind == "value" and field not in ("terminated", "truncated"):
        a = arrays[field].astype(np.float64 if field != "episode" else np.int64).copy()
        i = draw(st.integers(0, a.size - 1))
        if field == "episode":
            a.flat[i] = draw(st.integers(-5, 10**6))
        else:
            a.flat[i] = draw(st.sampled_from(ODD_VALUES) | st.floats())
        arrays[field] = a
    elif kind == "drop":
        del arrays[field]
    elif kind == "extra":
        arrays[draw(st.text("abcxyz_", min_size=1, max_size=6))] = np.zeros(3)
    elif kind == "meta":
        edit = draw(st.sampled_from(["delete", "set", "raw"]))
        key = draw(st.sampled_from([*REQUIRED_METADATA, "state_labels"]))
        if edit == "delete":
            meta.pop(key, None)
        elif edit == "set":
            meta[key] = draw(JSON | st.sampled_from(["pendulum", "CartPole-v1", "lqr", 2, -1]))
        else:
            raw_meta = draw(st.text(max_size=30))
    buf = io.BytesIO()
    np.savez(buf, **arrays, metadata=np.array(raw_meta or json.dumps(meta)), allow_pickle=True)
    data = bytearray(buf.getvalue())
    if kind == "truncate":
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif kind == "flip":
        i = draw(st.integers(0, len(data) - 1))
        data[i] ^= draw(st.integers(1, 255))
    return bytes(data)


@given(content=demo_bytes())
def test_mutated_demonstrations_through_info_and_fit(tmp_path_factory, content):
    root = tmp_path_factory.mktemp("fuzz")
    demo = root / "demo.npz"
    demo.write_bytes(content)
    inputs = {demo: content}
    check(run("info", demo), inputs, [], load_demos)
    out = root / "p.pt"
    r = run("fit", demo, "--out", out, "--iterations", "2", "--quiet", "--seed", "0")
    check(r, inputs, [out], load_policy)


# -- policy files ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def policy_blob(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("fuzz-policy")
    demo = save_demos(root / "d.npz", synthetic_demos((6, 5, 4)))
    out = root / "p.pt"
    assert run("fit", demo, "--out", out, "--iterations", "2", "--quiet").exit_code == 0
    return torch.load(out, weights_only=True)


@st.composite
def policy_bytes(draw, blob: dict) -> bytes:
    """The fitted policy's file, with one generated mutation."""
    blob = {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in blob.items()}
    meta = json.loads(blob["metadata"])
    tensors = sorted(k for k, v in blob.items() if isinstance(v, torch.Tensor))
    kind = draw(st.sampled_from(["none", "meta", "value", "shape", "drop", "object", "bytes"]))
    key = draw(st.sampled_from(tensors))
    if kind == "meta":
        mkey = draw(st.sampled_from(sorted(meta)))
        if draw(st.booleans()):
            del meta[mkey]
        else:
            meta[mkey] = draw(JSON)
    elif kind == "value" and blob[key].is_floating_point() and blob[key].numel():
        i = draw(st.integers(0, blob[key].numel() - 1))
        blob[key].view(-1)[i] = draw(st.sampled_from(ODD_VALUES))
    elif kind == "shape":
        blob[key] = blob[key].reshape(-1)[: draw(st.integers(0, blob[key].numel()))]
    elif kind == "drop":
        del blob[key]
    elif kind == "object":
        blob[key] = draw(st.sampled_from([{"a": 1}, "text", 3, [1, 2], Path("x")]))
    blob["metadata"] = json.dumps(meta)
    buf = io.BytesIO()
    torch.save(blob, buf)
    data = bytearray(buf.getvalue())
    if kind == "bytes":
        if draw(st.booleans()):
            data = data[: draw(st.integers(0, len(data) - 1))]
        else:
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= draw(st.integers(1, 255))
    return bytes(data)


def drawn_policy(tmp_path_factory, data, blob: dict) -> tuple[Path, bytes]:
    """A mutated policy file (``policy_bytes``) in a fresh folder, and its bytes."""
    content = data.draw(policy_bytes(blob))
    policy = tmp_path_factory.mktemp("fuzz") / "p.pt"
    policy.write_bytes(content)
    return policy, content


@given(data=st.data())
def test_mutated_policies_through_eval_preview(tmp_path_factory, policy_blob, data):
    policy, content = drawn_policy(tmp_path_factory, data, policy_blob)
    png = policy.parent / "png"
    r = run("eval", policy, "--no-rollout", "--png", png)
    check(r, {policy: content}, [png / "value_map.png"], _load_png)


# Each runs a fresh process for the parity check: a tenth of the profile's budget.
@settings(max_examples=max(4, settings().max_examples // 10))
@given(data=st.data())
def test_mutated_policies_through_export(tmp_path_factory, policy_blob, data):
    policy, content = drawn_policy(tmp_path_factory, data, policy_blob)
    out = policy.parent / "p.ts.pt"
    check(run("export", policy, "--out", out), {policy: content}, [out], torch.jit.load)


def _load_png(path: Path) -> None:
    from matplotlib.image import imread

    assert imread(path).ndim == 3


# -- option values --------------------------------------------------------------------------

NUMBERISH = (
    st.sampled_from(["nan", "inf", "-inf", "-1", "0", "1e-300", "1e300", "0.5", "1,2", "1,2,3", ""])
    | st.floats().map(repr)
    | st.integers().map(str)
    | st.text(max_size=6)
)
FIT_OPTIONS = [
    "--lr", "--gamma", "--kl-delta", "--seed", "--k", "--candidates", "--pessimism",
    "--state-bandwidth", "--action-bandwidth", "--state-factor", "--action-factor",
    "--support-bandwidth", "--support-widening", "--iterations",
]  # fmt: skip


@pytest.fixture(scope="module")
def small_demo(tmp_path_factory) -> Path:
    return save_demos(tmp_path_factory.mktemp("fuzz-opts") / "d.npz", synthetic_demos((6, 5)))


@given(opts=st.lists(st.tuples(st.sampled_from(FIT_OPTIONS), NUMBERISH), max_size=3))
def test_generated_fit_options(tmp_path_factory, small_demo, opts):
    out = tmp_path_factory.mktemp("fuzz") / "p.pt"
    args = [x for pair in opts for x in pair]
    if "--iterations" not in args:
        args += ["--iterations", "2"]
    elif not all(v.isdigit() and int(v) <= 5 for o, v in opts if o == "--iterations"):
        return  # a long fit proves nothing more here
    before = small_demo.read_bytes()
    r = run("fit", small_demo, "--out", out, "--quiet", *args)
    check(r, {small_demo: before}, [out], load_policy)


@given(
    source=st.sampled_from(["script", "random", "grid"]),
    opts=st.lists(
        st.tuples(
            st.sampled_from(["--noise", "--seed", "--fps", "--grid", "--samples"]), NUMBERISH
        ),
        max_size=2,
    ),
)
def test_generated_record_options(tmp_path_factory, source, opts):
    out = tmp_path_factory.mktemp("fuzz") / "d.npz"
    args = [x for pair in opts for x in pair]
    samples = [v for o, v in opts if o == "--samples"]
    grids = [v for o, v in opts if o == "--grid"]
    if any(v.isdigit() and int(v) > 300 for v in samples):
        return  # long recordings prove nothing more here
    if source == "grid" and any(_cells(g) > 400 for g in grids):
        return
    extra = ["--episodes", "1"] if source == "script" else []
    extra += ["--grid", "5x5x2"] if source == "grid" and not grids else []
    extra += ["--samples", "100"] if source == "random" and not samples else []
    r = run("record", "pendulum", "--source", source, "--out", out, *extra, *args)
    check(r, {}, [out], load_demos)


def _cells(spec: str) -> int:
    try:
        return math.prod(int(p) for p in spec.lower().split("x"))
    except ValueError:
        return 0
