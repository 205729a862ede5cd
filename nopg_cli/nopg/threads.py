"""One worker thread shared by the NOPG numerics, for work that releases the GIL.

scipy's sparse products and SuperLU solves run in C without the GIL, so a second thread
gives μ's solve the second core while q's runs on this one and torch's threads are idle. Every
job is sequential in itself, so results do not depend on how the threads are scheduled.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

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
