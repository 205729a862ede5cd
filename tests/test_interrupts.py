"""A signal inside an import is recorded, not raised there (a KeyboardInterrupt raised in
torch's import crossed a C++ frame and aborted ``nopg fit`` with −6 in a CI signal test);
the command raises it once its imports are done."""

from __future__ import annotations

import importlib
import os
import signal
import sys
import time

import pytest

from nopg_cli import interrupts


@pytest.fixture
def sigterm_handler():
    interrupts.RECEIVED.clear()
    old = signal.signal(signal.SIGTERM, interrupts.handler)
    old_alarm = signal.getsignal(signal.SIGALRM)
    yield
    interrupts.cancel_retry()
    signal.signal(signal.SIGTERM, old)
    signal.signal(signal.SIGALRM, old_alarm)
    interrupts.RECEIVED.clear()


def test_a_signal_during_an_import_is_deferred(tmp_path, monkeypatch, sigterm_handler):
    (tmp_path / "signals_itself.py").write_text(
        "import os, signal\nos.kill(os.getpid(), signal.SIGTERM)\nFINISHED = True\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    module = importlib.import_module("signals_itself")
    sys.modules.pop("signals_itself", None)
    assert module.FINISHED and interrupts.RECEIVED == [signal.SIGTERM]
    with pytest.raises(KeyboardInterrupt):
        interrupts.raise_if_interrupted()


def test_a_signal_elsewhere_raises_at_once(sigterm_handler):
    with pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(10**6):  # the handler runs at the next bytecode boundary
            pass
    assert interrupts.RECEIVED == [signal.SIGTERM]


def test_a_deferred_signal_is_raised_once_the_import_returns(
    tmp_path, monkeypatch, sigterm_handler
):
    # `record`, `merge` and the Minari commands import lazily but do not check the record
    # after their imports: the timer must raise the signal for them.
    (tmp_path / "signals_itself_too.py").write_text(
        "import os, signal\nos.kill(os.getpid(), signal.SIGTERM)\nFINISHED = True\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    finished = False
    with pytest.raises(KeyboardInterrupt):
        module = importlib.import_module("signals_itself_too")
        finished = module.FINISHED
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:  # the command's own work, which never checks
            pass
    sys.modules.pop("signals_itself_too", None)
    assert finished and interrupts.RECEIVED == [signal.SIGTERM]
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)  # raised once, not re-armed


def test_a_pending_retry_stops_with_its_command(sigterm_handler):
    interrupts.RECEIVED.append(signal.SIGTERM)  # deferred, and its command ends unraised
    interrupts._retry_soon()
    interrupts.cancel_retry()
    time.sleep(5 * interrupts.RETRY_S)  # a timer left running would raise here
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
