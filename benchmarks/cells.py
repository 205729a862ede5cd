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
import hashlib
import json
import os
from collections.abc import Callable, Hashable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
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


def run_cells(
    fn: Callable[[Any], Any], cells: Sequence[Any], jobs: int, backend: str | None = None
) -> Iterator[Any]:
    """``fn(cell)`` for every cell, yielded in the cells' order as they complete in it.

    jobs: cells at once (pool: processes; local Ray: CPUs). backend: "pool", "ray" or None
    (``default_backend``).
    """
    backend = backend or default_backend()
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, not {backend!r}")
    if backend == "pool":
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            yield from pool.map(fn, cells)
        return
    import ray

    address = os.environ.get("RAY_ADDRESS")
    started = not ray.is_initialized()
    if started:
        # A cluster brings its own CPUs; a local Ray gets `jobs` of this machine's.
        ray.init(address=address or None, num_cpus=None if address else jobs,
                 include_dashboard=False, log_to_driver=False)  # fmt: skip
    try:
        task = ray.remote(num_cpus=1)(fn)
        refs = [task.remote(c) for c in cells]
        for ref in refs:
            yield ray.get(ref)
    finally:
        if started:
            ray.shutdown()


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
        tmp.write_text(json.dumps(value, default=float))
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
    it holds ``keys[i]``, else a fresh one from ``run_cells``, stored as soon as it arrives.
    ``encode`` makes a result JSON-safe, ``decode`` rebuilds it from the stored form."""
    stored = [cache.get(k) for k in keys]
    fresh = run_cells(fn, [c for c, s in zip(cells, stored, strict=True) if s is None], jobs,
                      backend)  # fmt: skip
    for cell, key, s in zip(cells, keys, stored, strict=True):
        if s is not None:
            yield decode(cell, s), True
            continue
        r = next(fresh)
        cache.put(key, encode(r))
        yield r, False
