"""The ``nopg`` program (``python -m nopg_cli``): signals are handled before the first import.

Importing torch, numpy and click takes a second or more; a Ctrl+C or SIGTERM that lands
there would print an import traceback (or kill silently). Nothing has started then, so the
program just says so and exits 130; from ``cli.main`` on, each command handles them.
"""

from __future__ import annotations

import os
import signal
import sys
from types import FrameType

_EARLY: list[int] = []


def _early(signum: int, frame: FrameType | None) -> None:
    _EARLY.append(signum)
    sys.stderr.write("interrupted: nothing started\n")
    raise SystemExit(130)


def run() -> None:
    signal.signal(signal.SIGINT, _early)
    signal.signal(signal.SIGTERM, _early)
    from nopg_cli import cli, interrupts

    if _EARLY:  # the SystemExit was lost inside an import (``nopg_cli.interrupts``)
        _exit_now(130)

    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        cli.main()
    except SystemExit as e:
        if interrupts.RECEIVED:  # the command's handler turned a signal into its exit
            _exit_now(e.code)
        raise


def _exit_now(code: object) -> None:
    """Exit with ``code`` at once, after a handled Ctrl+C or SIGTERM. Left to the normal
    interpreter shutdown, ``nopg fit`` interrupted about 1.3 s after start (amid the lazy
    imports of torch's stack) ended killed by SIGINT (status −2) in 7 of 12 tries, although
    the command had caught the signal, said so and chosen 130; where in the shutdown the
    SIGINT comes from is not pinned down. Every file is complete by now (atomic renames),
    so skipping the exit handlers loses nothing; stdout and stderr are flushed first (a
    reader that has gone, ``nopg … | head``, must not turn the exit into a traceback)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:
        try:
            sys.stderr.write(f"{code}\n")
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        status = 1
    os._exit(status)


if __name__ == "__main__":
    run()
