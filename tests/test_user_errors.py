"""Bad input found by a review that the fuzz tests had not reached: each gets one line
naming its file and exit code 2, and nothing on disk changes."""

from __future__ import annotations

import errno
import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from nopg_cli import export as export_mod
from nopg_cli import viz as viz_mod
from nopg_cli.demos import check_metadata, save_demos
from nopg_cli.errors import NopgError
from tests.conftest import synthetic_demos


def one_line(r, *says: str) -> str:
    assert r.exit_code == 2, (r.exit_code, r.output)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), r.stderr
    for s in says:
        assert s in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def policy(tmp_path_factory) -> dict[str, Path]:
    """A small mountaincar recording and a policy fitted on it."""
    from click.testing import CliRunner

    from nopg_cli.cli import main

    d = tmp_path_factory.mktemp("fitted")
    demo = d / "mc.npz"
    save_demos(demo, synthetic_demos((30, 30)))
    out = d / "mc.pt"
    r = CliRunner().invoke(main, ["fit", str(demo), "--iterations", "2", "--quiet", "--out",
                                  str(out)], catch_exceptions=False)  # fmt: skip
    assert r.exit_code == 0, r.output
    return {"demo": demo, "policy": out}


def relabelled(src: Path, dst: Path, task: str) -> Path:
    """``src`` with only its metadata's task changed (the network keeps its spaces)."""
    blob = torch.load(src, weights_only=True)
    meta = json.loads(blob["metadata"])
    meta["task"] = task
    blob["metadata"] = json.dumps(meta)
    torch.save(blob, dst)
    return dst


def test_a_policy_whose_network_does_not_fit_its_task_is_refused(cli, policy, tmp_path):
    wrong = relabelled(policy["policy"], tmp_path / "wrong.pt", "pendulum")
    before = wrong.read_bytes()
    line = one_line(cli("eval", wrong, "--episodes", "1", "--no-rollout"), str(wrong))
    assert "2 observation" in line and "task pendulum has 3" in line
    r = cli("record", "pendulum", "--source", "random", "--samples", "5", "--guide", wrong,
            "--out", tmp_path / "g.npz")  # fmt: skip
    one_line(r, str(wrong), "task pendulum has 3")
    out = tmp_path / "w.ts.pt"
    one_line(cli("export", wrong, "--out", out), str(wrong), "task pendulum has 3")
    assert wrong.read_bytes() == before and not (tmp_path / "g.npz").exists()
    assert not out.exists()


@pytest.mark.parametrize(
    "key, value, says",
    [
        ("action_noise_std", "abc", "action_noise_std is 'abc'"),
        ("action_noise_std", -1.0, "≥ 0"),
        ("task", [1], "task is [1], not text"),
        ("env_kwargs", "x", "a JSON object"),
        ("seed", 1.5, "whole number"),
        ("fps", True, "fps is True"),
    ],
)
def test_metadata_of_the_wrong_type_is_refused(cli, raw_npz, tmp_path, key, value, says):
    d = synthetic_demos()
    meta = dict(d.metadata, **{key: value})
    path = raw_npz(tmp_path / "m.npz", d.arrays(), meta)
    one_line(cli("info", path), str(path), says)
    with pytest.raises(NopgError, match="metadata"):
        check_metadata(meta, path)


def _flag_member(path: Path, member: str, *, encrypted: bool = False, method: int = 0) -> None:
    """Set the zip flags of ``member``'s central-directory entry (its local header too)."""
    data = bytearray(path.read_bytes())
    name = member.encode()
    for sig, flag_at, method_at in ((b"PK\x01\x02", 8, 10), (b"PK\x03\x04", 6, 8)):
        i = 0
        while (i := data.find(sig, i)) >= 0:
            head = 46 if sig == b"PK\x01\x02" else 30
            if data[i + head : i + head + len(name)] == name:
                if encrypted:
                    (flags,) = struct.unpack_from("<H", data, i + flag_at)
                    struct.pack_into("<H", data, i + flag_at, flags | 1)
                if method:
                    struct.pack_into("<H", data, i + method_at, method)
            i += 4
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["encrypted", "method"])
def test_a_zip_member_python_cannot_open_is_a_one_line_error(cli, policy, tmp_path, how):
    path = tmp_path / "odd.npz"
    shutil.copy(policy["demo"], path)
    _flag_member(
        path, "metadata.npy", encrypted=how == "encrypted", method=1 * (how != "encrypted")
    )
    one_line(cli("info", path), str(path), "unreadable .npz member")


def test_an_exported_controller_given_as_a_policy_is_named_as_such(cli, policy, tmp_path):
    for fmt, name in (("torchscript", "p.ts.pt"), ("pt2", "p.pt2")):
        out = tmp_path / name
        assert cli("export", policy["policy"], "--format", fmt, "--out", out).exit_code == 0
        one_line(cli("eval", out, "--no-rollout"), str(out), "nopg export's output")
        r = cli("fit", policy["demo"], "--refit", out, "--iterations", "1", "--out",
                tmp_path / "re.pt")  # fmt: skip
        one_line(r, str(out), "nopg export's output")


def test_errors_about_the_data_name_the_file(cli, raw_npz, tmp_path):
    d = synthetic_demos()
    arrays = d.arrays()
    pad = ((0, 0), (0, 1))
    wide = dict(arrays, observations=np.pad(arrays["observations"], pad),
                next_observations=np.pad(arrays["next_observations"], pad))  # fmt: skip
    path = raw_npz(tmp_path / "wide.npz", wide, d.metadata)
    one_line(cli("fit", path, "--iterations", "1", "--out", tmp_path / "w.pt"), str(path),
             "observations have 3 dimensions")  # fmt: skip
    unknown = raw_npz(tmp_path / "unknown.npz", arrays, dict(d.metadata, task="nosuchtask"))
    one_line(cli("fit", unknown, "--out", tmp_path / "u.pt"), str(unknown), "unknown task")


def test_a_failed_write_names_the_file_it_was_writing(cli, policy, tmp_path, monkeypatch):
    def disk_full(path, buf):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(export_mod, "write_serialised", disk_full)
    for fmt in ("torchscript", "pt2", "onnx"):
        out = tmp_path / f"full.{fmt}"
        r = cli("export", policy["policy"], "--format", fmt, "--out", out)
        one_line(r, str(out), "No space left on device")
        assert not out.exists() and not list(tmp_path.glob(".full*"))


def test_an_output_under_a_file_or_a_dangling_link_says_so(cli, policy, tmp_path):
    blocker = tmp_path / "a.npz"
    blocker.write_bytes(b"x")
    dangling = tmp_path / "gone"
    dangling.symlink_to(tmp_path / "nowhere")
    for parent in (blocker, dangling):
        out = parent / "p.pt"
        r = cli("fit", policy["demo"], "--iterations", "1", "--out", out)
        one_line(r, str(out), f"{parent} is not a folder")
    assert blocker.read_bytes() == b"x"


def test_a_rerun_error_that_is_not_about_the_file_keeps_its_traceback(policy, tmp_path,
                                                                      monkeypatch):  # fmt: skip
    from nopg_cli.evaluate import build_eval_data
    from nopg_cli.policy import load_policy
    from nopg_cli.tasks import get_task

    def bug(target, name, data):
        raise RuntimeError("index out of range in a blueprint")

    monkeypatch.setattr(viz_mod, "_stream", bug)
    pf = load_policy(policy["policy"])
    data = build_eval_data(pf, get_task("mountaincar"), episodes=1)
    with pytest.raises(RuntimeError, match="blueprint"):
        viz_mod.write_recording(tmp_path / "b.rrd", data)
    assert not list(tmp_path.glob("*b.rrd*"))


def test_a_recording_rerun_cannot_finish_is_a_one_line_error(cli, policy, tmp_path, monkeypatch):
    def writer_died(target, name, data):
        Path(target).write_bytes(b"half")
        raise RuntimeError("File-writer thread shut down prematurely")

    monkeypatch.setattr(viz_mod, "_stream", writer_died)
    out = tmp_path / "o.rrd"
    r = cli("eval", policy["policy"], "--episodes", "1", "--rrd", out)
    one_line(r, str(out), "could not write the recording")
    assert not out.exists() and not list(tmp_path.glob(".o.rrd*"))


def test_a_minari_nopg_entry_is_checked_like_npz_metadata(cli, policy, tmp_path, monkeypatch):
    from nopg_cli.minari_data import dataset_dir

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    for edit, says in ((lambda m: m.clear(), "format version"),
                       (lambda m: m.pop("env_id"), "lacks env_id")):  # fmt: skip
        assert cli("minari", "export", policy["demo"], "--id", "t/x-v0", "--force").exit_code == 0
        meta_file = dataset_dir("t/x-v0") / "data" / "metadata.json"
        meta = json.loads(meta_file.read_text())
        edit(meta["nopg"])
        meta_file.write_text(json.dumps(meta))
        one_line(cli("info", "minari:t/x-v0"), "t/x-v0", says)
        one_line(cli("fit", "minari:t/x-v0", "--out", tmp_path / "x.pt"), "t/x-v0", says)
        out = tmp_path / "x.npz"
        one_line(cli("minari", "import", "t/x-v0", "--out", out), "t/x-v0", says)
        assert not out.exists()


def test_minari_export_never_replaces_the_dataset_it_reads(cli, policy, tmp_path, monkeypatch):
    from nopg_cli.minari_data import dataset_dir

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    assert cli("minari", "export", policy["demo"], "--id", "t/own-v0").exit_code == 0
    data = dataset_dir("t/own-v0") / "data"
    before = {f.name: f.read_bytes() for f in data.iterdir()}
    r = cli("minari", "export", "minari:t/own-v0", "--id", "t/own-v0", "--force")
    one_line(r, "this command's input")
    assert {f.name: f.read_bytes() for f in data.iterdir()} == before
