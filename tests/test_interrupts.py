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
from nopg_cli.errors import NopgError
from nopg_cli.files import deferred_signals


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
    with pytest.raises(KeyboardInterrupt):
        importlib.import_module("signals_itself_too")
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:  # the command's own work, which never checks
            pass
    assert sys.modules.pop("signals_itself_too").FINISHED  # the import itself was whole
    assert interrupts.RECEIVED == [signal.SIGTERM]
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)  # raised once, not re-armed
    assert signal.getsignal(signal.SIGALRM) is not interrupts._retry  # the old one is back


def test_a_deferred_signal_waits_for_a_started_save(sigterm_handler):
    interrupts.RECEIVED.append(signal.SIGTERM)  # deferred during an import just ended
    interrupts._retry_soon()
    saved = False
    with pytest.raises(KeyboardInterrupt):
        with deferred_signals():
            time.sleep(10 * interrupts.RETRY_S)  # the timer fires in here
            saved = True
    assert saved


def test_a_pending_retry_stops_with_its_command(cli, monkeypatch, sigterm_handler):
    # A signal deferred in a command's import, then the command fails before raising it:
    # the timer must not go off later, in whatever this process runs next.
    import nopg_cli.tasks

    def deferred_then_failed(name: str) -> None:
        interrupts.RECEIVED.append(signal.SIGTERM)
        interrupts._retry_soon()
        raise NopgError("no such task")

    monkeypatch.setattr(nopg_cli.tasks, "get_task", deferred_then_failed)
    before = signal.getsignal(signal.SIGALRM)
    r = cli("record", "anything", "--source", "random")
    assert r.exit_code == 2 and "no such task" in r.stderr, r.stderr
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
    assert signal.getsignal(signal.SIGALRM) is before
    time.sleep(5 * interrupts.RETRY_S)  # a timer left running would raise here


def test_a_second_signal_raised_at_once_cancels_the_first_ones_timer(sigterm_handler):
    # Two signals a few ms apart (Ctrl+C, and a wrapper forwarding it): the second raises,
    # and the first one's timer must not raise again in the code handling it (a save).
    interrupts.RECEIVED.append(signal.SIGINT)
    interrupts._retry_soon()
    with pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(10**6):
            pass
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
