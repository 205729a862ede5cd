"""The ``nopg`` program (``python -m nopg_cli``): signals are handled before the first import.

Importing torch, numpy and click takes a second or more; a Ctrl+C or SIGTERM that lands
there would print an import traceback (or kill silently). Nothing has started then, so the
program just says so and exits 130; from ``cli.main`` on, each command handles them.
"""

from __future__ import annotations

import signal
import sys
from types import FrameType


def _early(signum: int, frame: FrameType | None) -> None:
    sys.stderr.write("interrupted: nothing started\n")
    raise SystemExit(130)


def run() -> None:
    signal.signal(signal.SIGINT, _early)
    signal.signal(signal.SIGTERM, _early)
    from nopg_cli.cli import main

    signal.signal(signal.SIGINT, signal.default_int_handler)
    main()


if __name__ == "__main__":
    run()
