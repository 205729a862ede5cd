"""Run a benchmark's cells (experiment × size × seed) in parallel: a local process pool, or
Ray — a local Ray with this machine's cores, or the cluster at ``$RAY_ADDRESS``.

A cell is a picklable argument for a module-level function; results come back in the
cells' order whatever the backend, and each cell seeds itself, so a serial run, a pool and
Ray give the same results (``tests/test_benchmarks.py`` checks it on ``trust --quick``).
Ray is a benchmark dependency (the ``bench`` extra), never imported by nopg itself.
``run_cached`` keeps finished cells on disk (``CellCache``), so a long run can be continued.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
from collections.abc import Callable, Hashable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

BACKENDS = ("pool", "ray")


def add_cell_arguments(p: argparse.ArgumentParser) -> None:
    """``--jobs`` and ``--backend``, the two options every cell-based benchmark takes."""
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="cells at once")
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default=None,
        help="pool or ray (default: ray if RAY_ADDRESS)",
    )


def default_backend() -> str:
    """Ray when ``$RAY_ADDRESS`` names a cluster, else the process pool."""
    return "ray" if os.environ.get("RAY_ADDRESS") else "pool"


def completed(
    fn: Callable[[Any], Any], cells: Sequence[Any], jobs: int, backend: str | None = None
) -> Iterator[tuple[int, Any]]:
    """``(i, fn(cells[i]))`` for every cell, in the order the cells finish.

    jobs: cells at once (pool: processes; local Ray: CPUs). backend: "pool", "ray" or None
    (``default_backend``).
    """
    backend = backend or default_backend()
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, not {backend!r}")
    if backend == "pool":
        pool = ProcessPoolExecutor(max_workers=jobs)
        try:
            futures = {pool.submit(fn, c): i for i, c in enumerate(cells)}
            for f in as_completed(futures):
                yield futures[f], _result(f.result, cells[futures[f]])
        finally:
            # A failed cell (or a stopped caller) cancels the cells not yet started: the
            # pool's own exit would run all of them first — hours, for a peers run — and
            # only then raise.
            pool.shutdown(wait=True, cancel_futures=True)
        return
    import ray

    address = os.environ.get("RAY_ADDRESS")
    started = not ray.is_initialized()
    if started:
        # A cluster brings its own CPUs; a local Ray gets `jobs` of this machine's.
        ray.init(address=address or None, num_cpus=None if address else jobs,
                 include_dashboard=False, log_to_driver=False)  # fmt: skip
    refs: dict[Any, int] = {}
    try:
        task = ray.remote(num_cpus=1)(fn)
        refs = {task.remote(c): i for i, c in enumerate(cells)}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                i = refs.pop(ref)
                yield i, _result(functools.partial(ray.get, ref), cells[i])
    finally:
        if started:
            ray.shutdown()  # ends a failed run's other cells with the local Ray
        else:
            for ref in refs:  # a cluster's Ray outlives this run: cancel what is left
                ray.cancel(ref)


def _result(get: Callable[[], Any], cell: Any) -> Any:
    """``get()``, with the cell named on the error it raises (a pool's traceback is the
    worker's, with no sign of which of a run's cells failed)."""
    try:
        return get()
    except Exception as e:
        e.add_note(f"in the benchmark cell {cell!r}")
        raise


def run_cells(
    fn: Callable[[Any], Any], cells: Sequence[Any], jobs: int, backend: str | None = None
) -> Iterator[Any]:
    """``fn(cell)`` for every cell, yielded in the cells' order (``completed``'s results,
    each held back until the cells before it are done)."""
    done: dict[int, Any] = {}
    head = 0
    for i, r in completed(fn, cells, jobs, backend):
        done[i] = r
        while head in done:
            yield done.pop(head)
            head += 1


def results_by_cell(
    fn: Callable[[Any], Any], cells: Sequence[Hashable], jobs: int, backend: str | None = None
) -> dict[Any, Any]:
    """``{cell: fn(cell)}`` for every cell, run as ``run_cells`` runs them (cells hashable)."""
    return dict(zip(cells, run_cells(fn, cells, jobs, backend), strict=True))


def source_hash(root: Path, paths: Sequence[str]) -> str:
    """sha256 of the Python sources under ``paths`` (files or folders, relative to ``root``),
    names and contents in a fixed order: what a cell's result depends on in the code. Reads
    the working tree, so an uncommitted change counts."""
    h = hashlib.sha256()
    for rel in paths:
        p = root / rel
        files = sorted(p.rglob("*.py")) if p.is_dir() else [p]
        for f in files:
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def _plain(o: Any) -> Any:
    """numpy scalars as the Python values they hold (a bool stays a bool); nothing else."""
    if hasattr(o, "item") and type(o).__module__ == "numpy":
        return o.item()
    raise TypeError(f"a cell's result holds {type(o).__name__}, which JSON cannot store")


class CellCache:
    """Finished cells' results on disk, one JSON file per cell named by a key that covers
    everything its result depends on (the caller's: the cell, the code's ``source_hash``,
    the data, the library versions), so a run that was stopped, or one that adds seeds or
    cases, computes only the cells it lacks and a change to the code or the data misses the
    cache instead of mixing old results in. Opt-in: a run whose wall time is the point
    must not use one."""

    def __init__(self, root: Path) -> None:
        self.root = root

    @staticmethod
    def key(*parts: Any) -> str:
        return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()

    def get(self, key: str) -> dict | None:
        """The stored result, or None when absent or unreadable (the cell then runs again)."""
        try:
            value = json.loads((self.root / f"{key}.json").read_text())
        except (OSError, ValueError):
            return None
        return value if isinstance(value, dict) else None

    def put(self, key: str, value: dict) -> None:
        """Written whole or not at all (a temporary file renamed over the name)."""
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / f".{key}.{os.getpid()}.tmp"
        tmp.write_text(json.dumps(value, default=_plain))
        os.replace(tmp, self.root / f"{key}.json")


def run_cached(
    fn: Callable[[Any], dict],
    cells: Sequence[Any],
    keys: Sequence[str],
    cache: CellCache,
    jobs: int,
    backend: str | None = None,
    encode: Callable[[dict], dict] = lambda r: r,
    decode: Callable[[Any, dict], dict] = lambda cell, r: r,
) -> Iterator[tuple[dict, bool]]:
    """``(fn(cell), from_cache)`` for every cell in the cells' order: ``cache``'s result where
    it holds ``keys[i]``, else a fresh one, stored the moment its cell finishes (out of
    order: a stop loses only the cells still running). ``encode`` makes a result JSON-safe,
    ``decode`` rebuilds it from the stored form."""
    stored = [cache.get(k) for k in keys]
    todo = [i for i, s in enumerate(stored) if s is None]
    # A generator: no pool or Ray starts unless a cell is missing.
    fresh = completed(fn, [cells[i] for i in todo], jobs, backend)
    results: dict[int, dict] = {}
    for pos, cell in enumerate(cells):
        s = stored[pos]
        if s is not None:
            yield decode(cell, s), True
            continue
        while pos not in results:
            j, r = next(fresh)
            cache.put(keys[todo[j]], encode(r))
            results[todo[j]] = r
        yield results.pop(pos), False
