"""Run a benchmark's cells (experiment × size × seed) in parallel: a local process pool, or
Ray — a local Ray with this machine's cores, or the cluster at ``$RAY_ADDRESS``.

A cell is a picklable argument for a module-level function; results come back in the
cells' order whatever the backend, and each cell seeds itself, so a serial run, a pool and
Ray give the same results (``tests/test_benchmarks.py`` checks it on ``trust --quick``).
Ray is a benchmark dependency (the ``bench`` extra), never imported by nopg itself.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Hashable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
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
