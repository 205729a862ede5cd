"""Ctrl+C and SIGTERM as the commands see them: a KeyboardInterrupt, and a record of the
signal that outlives the exception.

Python raises a handler's exception wherever the main thread happens to be, and some code
there loses it: an exception raised in a class body's ``__set_name__`` comes out as a
RuntimeError (``cli._interrupt_caused`` unwraps that), and a library's bare ``except:``
around an optional import swallows it. A fit whose SIGTERM was lost so ran on into its
100 000 updates in a CI run's signal test. The long loops check the record
(``raise_if_interrupted``), so a lost interrupt still stops them at their next step.

A signal that lands inside an import is recorded but not raised there (see ``handler``); a
short SIGALRM timer raises it once the import has returned, so every command stops, not
only those that check the record after their imports.
"""

from __future__ import annotations

import signal
from types import FrameType
from typing import Any

# Signals ``handler`` turned into KeyboardInterrupt in this process (``__main__`` reads it).
RECEIVED: list[int] = []


def handler(signum: int, frame: FrameType | None) -> None:
    RECEIVED.append(signum)
    if _importing(frame):
        # Raised inside an import, the exception can cross a C++ frame that calls back into
        # Python (torch's ``import`` does) and abort the process (pybind11: "terminate
        # called ..."; a CI signal test, exit −6); the caller checks the record once its
        # imports are done (``raise_if_interrupted``), and the timer raises it once the
        # import has returned, for the callers that do not check.
        _retry_soon()
        return
    cancel_retry()  # raised now: an earlier deferral's timer must not raise it again
    raise KeyboardInterrupt


# Seconds between looks at whether the deferred signal may be raised: short beside any
# import a person waits for, long beside the check itself (a walk up the stack).
RETRY_S = 0.02
_armed = False
_previous_alarm: Any = None  # the SIGALRM handler before ours, put back when we are done


def _retry_soon() -> None:
    global _armed, _previous_alarm
    if not hasattr(signal, "setitimer"):  # Windows: the callers' checks are all there is
        return
    if not _armed:
        _previous_alarm = signal.signal(signal.SIGALRM, _retry)
        _armed = True
    signal.setitimer(signal.ITIMER_REAL, RETRY_S)


def _retry(signum: int, frame: FrameType | None) -> None:
    if RECEIVED and _importing(frame):
        _retry_soon()
        return
    cancel_retry()
    if RECEIVED:  # empty: a new command cleared the record, the signal was an old one's
        raise KeyboardInterrupt


def cancel_retry() -> None:
    """Stop a pending timer and put the SIGALRM handler back: the deferred signal has been
    raised, or its command is over (a test process goes on to run other commands)."""
    global _armed
    if _armed:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, _previous_alarm)
        _armed = False


def _importing(frame: FrameType | None) -> bool:
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def raise_if_interrupted() -> None:
    """KeyboardInterrupt if a signal arrived in this process, handled or not: every one
    means "stop", and the exception it raised may have been lost on the way."""
    if RECEIVED:
        cancel_retry()
        raise KeyboardInterrupt
