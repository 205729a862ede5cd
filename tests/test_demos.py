"""The demonstration file: round trip, merging, and one clear message per kind of bad file."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from nopg_cli.demos import ARRAY_FIELDS, load_demos, load_many, merge_demos, save_demos, validate
from nopg_cli.errors import NopgError


def _assert_same(a, b) -> None:
    for k in ARRAY_FIELDS:
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype, k
        np.testing.assert_array_equal(x, y, err_msg=k)


def test_save_load_round_trip(tmp_path, demos):
    path = save_demos(tmp_path / "d.npz", demos)
    back = load_demos(path)
    _assert_same(back, demos)
    assert back.metadata == demos.metadata
    assert back.files == (str(path),)
    assert back.n_episodes == 3
    assert back.episode_lengths().tolist() == [5, 3, 4]
    np.testing.assert_array_equal(back.episode_returns(), [-5.0, -3.0, -4.0])
    assert not list(tmp_path.glob(".*partial*")), "the temporary file was left behind"


def test_save_refuses_to_overwrite(tmp_path, demos, make_demos):
    path = save_demos(tmp_path / "d.npz", demos)
    other = make_demos((2, 2), seed=7)
    with pytest.raises(NopgError, match="already exists"):
        save_demos(path, other)
    assert load_demos(path).n == demos.n
    save_demos(path, other, overwrite=True)
    assert load_demos(path).n == 4


def test_merge_renumbers_episodes(tmp_path, make_demos):
    a = save_demos(tmp_path / "a.npz", make_demos((5, 3, 4), seed=1))
    b = save_demos(tmp_path / "b.npz", make_demos((2, 6), seed=2))
    merged = load_many([a, b])
    assert merged.n == 20
    assert merged.n_episodes == 5
    assert merged.episode.tolist() == [0] * 5 + [1] * 3 + [2] * 4 + [3] * 2 + [4] * 6
    assert merged.episode_lengths().tolist() == [5, 3, 4, 2, 6]
    assert merged.files == (str(a), str(b))
    assert [m["file"] for m in merged.metadata["merged_from"]] == [str(a), str(b)]
    np.testing.assert_array_equal(
        merged.observations,
        np.concatenate([load_demos(a).observations, load_demos(b).observations]),
    )
    validate(merged)  # still one valid set of episodes


def test_merge_refuses_different_tasks(tmp_path, make_demos):
    a = save_demos(tmp_path / "a.npz", make_demos())
    b = save_demos(tmp_path / "b.npz", make_demos(task="pendulum", env_id="Pendulum-v1", seed=3))
    with pytest.raises(NopgError, match="pass files of one task") as err:
        load_many([a, b])
    assert err.value.path == str(b)
    with pytest.raises(NopgError, match="differs"):
        merge_demos([load_demos(b), load_demos(a)])


def test_load_many_needs_files():
    with pytest.raises(NopgError, match="no demonstration files"):
        load_many([])


# -- bad files: each kind is rejected with its own message ------------------------------------


def _good(tmp_path: Path, make_demos) -> tuple[dict[str, np.ndarray], dict]:
    d = make_demos((4, 4))
    return {k: v.copy() for k, v in d.arrays().items()}, dict(d.metadata)


def _unreadable(tmp_path, make_demos, raw_npz):
    p = tmp_path / "bad.npz"
    p.write_text("observations,actions\n0.1,0.2\n")
    return p


def _empty(tmp_path, make_demos, raw_npz):
    p = tmp_path / "bad.npz"
    p.write_bytes(b"")
    return p


def _truncated(tmp_path, make_demos, raw_npz):
    p = save_demos(tmp_path / "bad.npz", make_demos((50, 50)))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    return p


def _pickled_npz(tmp_path, make_demos, raw_npz):
    arrays, meta = _good(tmp_path, make_demos)
    arrays["observations"] = np.array([{"evil": 1}] * 8, dtype=object)
    return raw_npz(tmp_path / "bad.npz", arrays, meta)


def _plain_pickle(tmp_path, make_demos, raw_npz):
    p = tmp_path / "bad.npz"
    with open(p, "wb") as fh:
        pickle.dump({"observations": [[0.0, 1.0]]}, fh)
    return p


def _old_schema(tmp_path, make_demos, raw_npz):
    arrays, meta = _good(tmp_path, make_demos)
    return raw_npz(tmp_path / "bad.npz", arrays, {**meta, "format_version": 0})


def _newer_schema(tmp_path, make_demos, raw_npz):
    arrays, meta = _good(tmp_path, make_demos)
    return raw_npz(tmp_path / "bad.npz", arrays, {**meta, "format_version": 99})


def _no_metadata(tmp_path, make_demos, raw_npz):
    arrays, _ = _good(tmp_path, make_demos)
    p = tmp_path / "bad.npz"
    np.savez(p, **arrays)
    return p


def _bad_json(tmp_path, make_demos, raw_npz):
    arrays, _ = _good(tmp_path, make_demos)
    return raw_npz(tmp_path / "bad.npz", arrays, "{not json")


def _lacks_metadata_key(tmp_path, make_demos, raw_npz):
    arrays, meta = _good(tmp_path, make_demos)
    del meta["task"]
    return raw_npz(tmp_path / "bad.npz", arrays, meta)


def _missing_array(tmp_path, make_demos, raw_npz):
    arrays, meta = _good(tmp_path, make_demos)
    del arrays["rewards"]
    return raw_npz(tmp_path / "bad.npz", arrays, meta)


def _nan(tmp_path, make_demos, raw_npz):
    arrays, meta = _good(tmp_path, make_demos)
    arrays["observations"][2, 1] = np.nan
    return raw_npz(tmp_path / "bad.npz", arrays, meta)


def _inf(tmp_path, make_demos, raw_npz):
    arrays, meta = _good(tmp_path, make_demos)
    arrays["rewards"][5] = -np.inf
    return raw_npz(tmp_path / "bad.npz", arrays, meta)


def _row_counts(tmp_path, make_demos, raw_npz):
    arrays, meta = _good(tmp_path, make_demos)
    arrays["actions"] = arrays["actions"][:-1]
    return raw_npz(tmp_path / "bad.npz", arrays, meta)


def _end_missing(tmp_path, make_demos, raw_npz):
    arrays, meta = _good(tmp_path, make_demos)
    arrays["truncated"][3] = False  # the first episode's last transition
    return raw_npz(tmp_path / "bad.npz", arrays, meta)


def _end_in_middle(tmp_path, make_demos, raw_npz):
    arrays, meta = _good(tmp_path, make_demos)
    arrays["terminated"][1] = True
    return raw_npz(tmp_path / "bad.npz", arrays, meta)


def _broken_chain(tmp_path, make_demos, raw_npz):
    arrays, meta = _good(tmp_path, make_demos)
    arrays["next_observations"][5, 0] += 0.5
    return raw_npz(tmp_path / "bad.npz", arrays, meta)


def _episode_numbers(tmp_path, make_demos, raw_npz):
    arrays, meta = _good(tmp_path, make_demos)
    arrays["episode"][4:] = 2  # skips episode 1
    return raw_npz(tmp_path / "bad.npz", arrays, meta)


def _wrong_dtype(tmp_path, make_demos, raw_npz):
    arrays, meta = _good(tmp_path, make_demos)
    arrays["terminated"] = arrays["terminated"].astype(np.int8)
    return raw_npz(tmp_path / "bad.npz", arrays, meta)


BAD_FILES = {
    "unreadable": (_unreadable, "unreadable: not an .npz file"),
    "empty": (_empty, "unreadable or truncated .npz file"),
    "truncated": (_truncated, "unreadable or truncated .npz file"),
    "pickled npz": (_pickled_npz, "holds pickled data, which nopg never loads"),
    "plain pickle": (_plain_pickle, "holds pickled data, which nopg never loads"),
    "old schema": (_old_schema, "format version 0, expected 1: an old or unknown schema"),
    "newer schema": (_newer_schema, "format version 99, expected 1: newer than this nopg"),
    "no metadata": (_no_metadata, "not a nopg demonstration file (no metadata)"),
    "bad json": (_bad_json, "metadata is not valid JSON"),
    "metadata key": (_lacks_metadata_key, "metadata lacks task"),
    "missing array": (_missing_array, "missing arrays: rewards"),
    "nan": (_nan, "'observations' holds NaN or Inf (first at transition 2)"),
    "inf": (_inf, "'rewards' holds NaN or Inf (first at transition 5)"),
    "row counts": (_row_counts, "'actions' has 7 rows but 'rewards' has 8"),
    "end missing": (_end_missing, "episode ends are inconsistent at transition 3"),
    "end in middle": (_end_in_middle, "episode ends are inconsistent at transition 1"),
    "broken chain": (_broken_chain, "transition 5 does not chain"),
    "episode numbers": (_episode_numbers, "'episode' must count up from 0 in steps of 1"),
    "dtype": (_wrong_dtype, "'terminated' has dtype int8, expected bool"),
}


@pytest.fixture(params=list(BAD_FILES), ids=list(BAD_FILES))
def bad_file(request, tmp_path, make_demos, raw_npz) -> tuple[Path, str]:
    make, message = BAD_FILES[request.param]
    return make(tmp_path, make_demos, raw_npz), message


def test_loader_rejects_bad_file(bad_file):
    path, message = bad_file
    with pytest.raises(NopgError) as err:
        load_demos(path)
    assert err.value.path == str(path)
    assert message in err.value.problem
    assert str(err.value).startswith(f"{path}: ")


def test_info_reports_bad_file_in_one_line(cli, bad_file):
    path, message = bad_file
    result = cli("info", path)
    assert result.exit_code == 2
    assert result.stdout == ""
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"Error: {path}: ")
    assert message in lines[0]
    assert "Traceback" not in result.stderr


def test_info_missing_file(cli, tmp_path):
    result = cli("info", tmp_path / "nope.npz")
    assert result.exit_code == 2
    assert result.stderr.strip() == f"Error: {tmp_path / 'nope.npz'}: no such file"


def test_info_good_and_mixed_tasks(cli, tmp_path, make_demos):
    a = save_demos(tmp_path / "a.npz", make_demos((5, 3, 4)))
    b = save_demos(tmp_path / "b.npz", make_demos((2, 6), seed=4))
    ok = cli("info", a, b)
    assert ok.exit_code == 0, ok.stderr
    assert "all 2 files" in ok.stdout
    total = next(line for line in ok.stdout.splitlines() if line.startswith("all 2 files"))
    assert total.split()[6:8] == ["5", "20"]  # episodes, transitions of the merged set

    c = save_demos(tmp_path / "c.npz", make_demos(task="pendulum", env_id="Pendulum-v1"))
    mixed = cli("info", a, c)
    assert mixed.exit_code == 2
    assert mixed.stdout == ""
    assert len(mixed.stderr.splitlines()) == 1
    assert mixed.stderr.startswith(f"Error: {c}: task 'pendulum' differs from 'mountaincar'")


def test_metadata_is_plain_json(tmp_path, demos):
    path = save_demos(tmp_path / "d.npz", demos)
    with np.load(path, allow_pickle=False) as npz:
        assert sorted(npz.files) == sorted([*ARRAY_FIELDS, "metadata"])
        meta = json.loads(str(npz["metadata"][()]))
    assert meta["format_version"] == 1
    assert meta["task"] == "mountaincar"


def test_demos_compare_by_value(tmp_path, make_demos):
    a, b = make_demos(), make_demos()
    assert a == b and a is not b
    assert a != make_demos(seed=1)
    assert load_demos(save_demos(tmp_path / "x.npz", a)) != a  # it now knows its file
