"""A signal inside an import is recorded, not raised there (a KeyboardInterrupt raised in
torch's import crossed a C++ frame and aborted ``nopg fit`` with −6 in a CI signal test);
the command raises it once its imports are done."""

from __future__ import annotations

import importlib
import os
import signal
import sys

import pytest

from nopg_cli import interrupts


@pytest.fixture
def sigterm_handler():
    interrupts.RECEIVED.clear()
    old = signal.signal(signal.SIGTERM, interrupts.handler)
    yield
    signal.signal(signal.SIGTERM, old)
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
