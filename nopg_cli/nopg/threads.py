"""One worker thread shared by the NOPG numerics, for work that releases the GIL.

scipy's sparse products and SuperLU solves, and numpy's selection, run in C without the GIL,
so a second thread gives them the second core while torch's own threads are idle. Every
job is sequential in itself, so results do not depend on how the threads are scheduled.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

_POOL: ThreadPoolExecutor | None = None
_PID = 0  # the process that made _POOL


def worker() -> ThreadPoolExecutor:
    """The shared worker, made on first use in each process. A process forked after a fit
    (a benchmark's pool, a test runner) inherits the executor but not its thread, so a job
    it submitted would wait forever: the child makes its own."""
    global _POOL, _PID
    if _POOL is None or _PID != os.getpid():
        _POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="nopg")
        _PID = os.getpid()
    return _POOL


def by_halves(fn: Callable[[np.ndarray], np.ndarray], rows: np.ndarray) -> np.ndarray:
    """``fn`` applied to the first and second half of ``rows`` on two threads, stacked.

    ``fn`` must treat rows independently (e.g. a per-row selection).
    """
    if len(rows) < 2_048:  # too small to pay for the hand-off
        return fn(rows)
    half = len(rows) // 2
    second = worker().submit(fn, rows[half:])
    first = fn(rows[:half])
    return np.concatenate([first, second.result()])
