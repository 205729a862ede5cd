"""The benchmarks' cell cache: a continued run computes only the cells it lacks, and a
change to what a cell depends on misses the cache instead of reusing a stale result."""

from __future__ import annotations

import json
import os
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.cells import CellCache, run_cached, source_hash


def square_and_mark(cell: tuple[str, int]) -> dict:
    """A cell that leaves a file behind each time it really runs (in a pool worker)."""
    marks, x = cell
    Path(marks, f"{x}.{os.getpid()}.{os.urandom(4).hex()}").touch()
    return {"x": x, "y": x * x}


def runs(marks: Path) -> list[int]:
    return sorted(int(p.name.split(".")[0]) for p in marks.iterdir())


def test_a_continued_run_computes_only_the_missing_cells(tmp_path):
    marks = tmp_path / "marks"
    marks.mkdir()
    cache = CellCache(tmp_path / "cache")
    cells = [(str(marks), x) for x in range(4)]
    keys = [CellCache.key("square", x) for x in range(4)]
    first = list(run_cached(square_and_mark, cells, keys, cache, jobs=2, backend="pool"))
    assert [r for r, _ in first] == [{"x": x, "y": x * x} for x in range(4)]
    assert [c for _, c in first] == [False] * 4 and runs(marks) == [0, 1, 2, 3]

    # Two more cells, and one stored result damaged (a half-written file from a kill).
    (tmp_path / "cache" / f"{keys[1]}.json").write_text('{"x": 1, "y"')
    more = [*cells, (str(marks), 4), (str(marks), 5)]
    more_keys = [*keys, CellCache.key("square", 4), CellCache.key("square", 5)]
    second = list(run_cached(square_and_mark, more, more_keys, cache, jobs=2, backend="pool"))
    assert [r["y"] for r, _ in second] == [0, 1, 4, 9, 16, 25]
    assert [c for _, c in second] == [True, False, True, True, False, False]
    assert runs(marks) == [0, 1, 1, 2, 3, 4, 5]
    assert not list((tmp_path / "cache").glob(".*.tmp"))  # every write was renamed into place


def wait_for_release(cell: tuple[str, int]) -> dict:
    """Cell 0 runs until the test creates ``release``; the others return at once."""
    folder, x = cell
    deadline = time.monotonic() + 120
    while x == 0 and not Path(folder, "release").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    return {"x": x}


def test_finished_cells_are_stored_while_an_earlier_one_still_runs(tmp_path):
    """A stop loses only the running cells: results are stored as cells finish, not when
    their turn comes in the cells' order."""
    cache = CellCache(tmp_path / "cache")
    cells = [(str(tmp_path), x) for x in range(4)]
    keys = [CellCache.key("wait", x) for x in range(4)]
    out: list = []
    runner = threading.Thread(
        target=lambda: out.extend(run_cached(wait_for_release, cells, keys, cache, 2, "pool"))
    )
    runner.start()
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not all(cache.get(k) for k in keys[1:]):
            time.sleep(0.05)
        stored_early = [cache.get(k) for k in keys]
    finally:
        (tmp_path / "release").touch()
        runner.join(timeout=120)
    assert stored_early == [None, {"x": 1}, {"x": 2}, {"x": 3}]
    assert out == [({"x": x}, False) for x in range(4)]


def fail_on_one(cell: tuple[str, int]) -> dict:
    """Cell 1 raises; the others mark that they started, then take a moment."""
    folder, x = cell
    if x == 1:
        raise AssertionError("terminals and timeouts never become True at the same time")
    Path(folder, f"{x}.{os.getpid()}.{os.urandom(4).hex()}").touch()
    time.sleep(0.3)
    return {"x": x}


def test_a_failed_cell_stops_the_run_names_the_cell_and_keeps_the_finished_ones(tmp_path):
    """The first peers run on 5 seeds lost an hour: a d3rlpy cell raised, and the pool's exit
    went on to run all 190 remaining cells before the error surfaced, storing none."""
    marks = tmp_path / "marks"
    marks.mkdir()
    cache = CellCache(tmp_path / "cache")
    cells = [(str(marks), x) for x in range(12)]
    keys = [CellCache.key("fail", x) for x in range(12)]
    with pytest.raises(AssertionError, match="never become True") as failed:
        list(run_cached(fail_on_one, cells, keys, cache, jobs=1, backend="pool"))
    assert any(f"cell ('{marks}', 1)" in note for note in failed.value.__notes__)
    started = runs(marks)
    assert 0 in started and len(started) < 6  # the queued cells were cancelled
    assert cache.get(keys[0]) == {"x": 0}  # finished before the failure: kept


def test_numpy_values_keep_their_type_and_other_objects_are_refused(tmp_path):
    cache = CellCache(tmp_path)
    cache.put("a", {"works": np.bool_(True), "n": np.int64(3), "r": np.float32(0.5)})
    assert cache.get("a") == {"works": True, "n": 3, "r": 0.5}
    assert isinstance((cache.get("a") or {})["works"], bool)
    with pytest.raises(TypeError, match="set"):
        cache.put("b", {"flags": {"overrated"}})


def test_encode_and_decode_carry_what_json_cannot(tmp_path):
    cache = CellCache(tmp_path)
    cells = [(str(tmp_path), 3)]
    keys = [CellCache.key("sq", 3)]

    def encode(r: dict) -> dict:
        return {"y": r["y"]}

    def decode(cell, stored: dict) -> dict:
        return {"x": cell[1], **stored}

    fresh = list(run_cached(square_and_mark, cells, keys, cache, 1, "pool", encode, decode))
    again = list(run_cached(square_and_mark, cells, keys, cache, 1, "pool", encode, decode))
    assert json.loads((tmp_path / f"{keys[0]}.json").read_text()) == {"y": 9}
    assert fresh == [({"x": 3, "y": 9}, False)] and again == [({"x": 3, "y": 9}, True)]


def test_source_hash_follows_every_file_it_covers(tmp_path):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text("A = 1\n")
    (tmp_path / "pkg" / "notes.txt").write_text("not code\n")
    (tmp_path / "run.py").write_text("print()\n")
    h = source_hash(tmp_path, ("pkg", "run.py"))
    assert h == source_hash(tmp_path, ("pkg", "run.py"))
    (tmp_path / "pkg" / "notes.txt").write_text("still not code\n")
    assert source_hash(tmp_path, ("pkg", "run.py")) == h
    (tmp_path / "pkg" / "b.py").write_text("")
    h2 = source_hash(tmp_path, ("pkg", "run.py"))
    assert h2 != h
    (tmp_path / "run.py").write_text("print(1)\n")
    assert source_hash(tmp_path, ("pkg", "run.py")) != h2


def test_peer_keys_follow_the_code_each_method_runs(tmp_path, monkeypatch):
    """A NOPG-D cell's key changes with any nopg source, a d3rlpy cell's only with the
    evaluation's; both change with the seed (other data) and differ between methods."""
    from benchmarks import peers
    from benchmarks.trust import CASES

    for rel in ("nopg_cli/fit.py", "nopg_cli/evaluate.py"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(f"# {rel}\n")
    monkeypatch.setattr(peers, "REPO", tmp_path)
    monkeypatch.setattr(peers, "NOPG_SOURCES", ("nopg_cli",))
    monkeypatch.setattr(peers, "PEER_SOURCES", ("nopg_cli/evaluate.py",))
    cells = [(CASES[0], 0, "NOPG-D", 500), (CASES[0], 0, "BC", 3000), (CASES[0], 1, "BC", 3000)]
    nopg, bc, bc_seed1 = peers.cell_keys(cells)
    assert len({nopg, bc, bc_seed1}) == 3
    (tmp_path / "nopg_cli/fit.py").write_text("# changed\n")
    nopg2, bc2, _ = peers.cell_keys(cells)
    assert nopg2 != nopg and bc2 == bc
    (tmp_path / "nopg_cli/evaluate.py").write_text("# changed\n")
    nopg3, bc3, _ = peers.cell_keys(cells)
    assert nopg3 != nopg2 and bc3 != bc2
    # The cell's functions, its data and the library versions are in the key too.
    monkeypatch.setattr(peers, "works", lambda task, episodes: True)
    nopg4, bc4, _ = peers.cell_keys(cells)
    assert nopg4 == nopg3 and bc4 != bc3
    import nopg_cli.fit

    monkeypatch.setattr(nopg_cli.fit, "fingerprint", lambda demos: "other data")
    nopg5, bc5, _ = peers.cell_keys(cells)
    assert nopg5 != nopg4 and bc5 != bc4
    monkeypatch.setattr(peers, "_version", lambda package: "9.9")
    nopg6, bc6, _ = peers.cell_keys(cells)
    assert nopg6 != nopg5 and bc6 != bc5


def test_peers_cached_only_reports_what_the_cache_holds(tmp_path):
    """A run of five seeds of every case outlasts a session, so ``--cached-only`` writes the
    table from the cells stored so far, computing none, and names every cell it lacks; a
    cell stored by a ``--methods`` run is the same cell (same key) as in a full one."""
    from benchmarks import peers
    from benchmarks.trust import QUICK_CASES

    case = QUICK_CASES[0]
    cells = [(case, 0, "NOPG-D", 20), (case, 0, "BC", 200)]
    cache = CellCache(tmp_path / "cache")
    keys = peers.cell_keys(cells)
    for (c, s, m, n), key, ret in zip(cells, keys, (-120.0, -500.0), strict=True):
        row = {"case": c, "seed": s, "method": m, "works": m == "NOPG-D", "return": ret,
               "steps": -ret, "fit_s": 3.0, "grad_steps": n}  # fmt: skip
        cache.put(key, peers._encode(row))
    out = tmp_path / "peers.md"
    peers.main(["--quick", "--cache", str(cache.root), "--cached-only", "--out", str(out)])
    text = out.read_text()
    assert re.search(r"^\| mountaincar, 2 demos \| NOPG-D \| 1/1 \| 120\.0 ", text, re.M)
    assert re.search(r"^\| mountaincar, 2 demos \| BC \| 0/1 \| 500\.0 ", text, re.M)
    assert "TD3+BC |" not in text and "**NOPG-D**; NOPG-D works 1" in text
    assert "**3 of 5 cells are not in the cache yet**" in text and "min reading the cache" in text
    for method in ("TD3+BC", "IQL", "CQL"):
        assert f"mountaincar, 2 demos {method} (seed 0)" in text
    assert peers._spans([4, 0, 1, 2]) == "0–2, 4" and peers._spans([1, 2]) == "1, 2"
    # Nothing was computed or stored.
    assert sorted(p.name for p in cache.root.iterdir()) == sorted(f"{k}.json" for k in keys)


@pytest.mark.parametrize(
    "argv, message",
    [(["--methods", "BC,SAC"], "unknown SAC"), (["--cached-only"], "needs --cache")],
)
def test_peers_rejects_bad_method_lists(argv, message, capsys):
    from benchmarks import peers

    with pytest.raises(SystemExit) as stop:
        peers.main(["--quick", *argv])
    assert stop.value.code == 2 and message in capsys.readouterr().err


def test_a_failed_cell_on_ray_names_the_cell(tmp_path, monkeypatch):
    """Last in this file: a pool forked after a failed Ray run once lost its worker (CI)."""
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    cells = ['{"x": 1}', '{"x"', '{"x": 3}']
    keys = [CellCache.key("json", x) for x in cells]
    with pytest.raises(ValueError, match="Expecting") as failed:
        list(run_cached(json.loads, cells, keys, CellCache(tmp_path), jobs=1, backend="ray"))
    assert "in the benchmark cell '{\"x\"'" in failed.value.__notes__


def test_a_stored_peers_cell_names_its_case_and_decodes_to_the_cell(tmp_path):
    """The committed peers cache is read by people too: each file names its case by label;
    reading it back gives the cell's own ``Case``, whatever the label says."""
    from benchmarks import peers
    from benchmarks.trust import CASES, label

    cell = (CASES[3], 2, "BC", 3000)
    result = {"case": CASES[3], "seed": 2, "method": "BC", "works": np.bool_(False),
              "return": -500.0, "steps": 500.0, "fit_s": 12.5, "grad_steps": 3000}  # fmt: skip
    cache = CellCache(tmp_path)
    cache.put("k", peers._encode(result))
    stored = json.loads((tmp_path / "k.json").read_text())
    assert stored["case"] == label(CASES[3]) and stored["works"] is False
    back = peers._decode(cell, cache.get("k") or {})
    assert back == {**result, "works": False} and back["case"] is CASES[3]
