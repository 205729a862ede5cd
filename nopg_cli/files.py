"""Writing outputs safely: never replace a file without --force, never replace the command's
own input, never leave half a file under a final name, never lose a write to Ctrl+C."""

from __future__ import annotations

import os
import signal
import tempfile
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from types import FrameType
from typing import Any

from nopg_cli.errors import NopgError

PARTIAL = ".partial-"  # infix of every temporary name: ``.NAME.partial-PID``


def refuse_existing(path: str | Path, force: bool) -> None:
    """``NopgError`` if ``path`` exists and the user did not pass --force."""
    if Path(path).exists() and not force:
        raise NopgError("already exists (pass --force to overwrite)", path)


def same_file(a: str | Path, b: str | Path) -> bool:
    """Whether ``a`` and ``b`` are one file on disk (by device and inode, so a second
    spelling, a symlink or a hard link counts); False when either does not exist."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def refuse_own_input(out: str | Path, inputs: Iterable[str | Path]) -> None:
    """``NopgError`` if writing ``out`` would replace one of the command's inputs; --force
    never allows that."""
    for src in inputs:
        if same_file(out, src):
            raise NopgError(f"is this command's input ({src}); choose another output", out)


def check_writable(path: str | Path) -> None:
    """``NopgError`` unless a file can be created beside ``path`` (its folder is made if
    missing): checked before the work, so a long fit or recording never ends in an error."""
    path = Path(path)
    if path.is_dir():
        raise NopgError("is a folder, not a file name", path)
    # mkdir would say "File exists", which names nothing useful (a dangling link too)
    blocker = next((p for p in path.parents if p.is_symlink() or p.exists()), None)
    if blocker is not None and not blocker.is_dir():
        raise NopgError(f"{blocker} is not a folder", path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.probe-"):
            pass
    except OSError as e:
        raise NopgError(f"cannot write here ({e.strerror or e})", path) from None


def remove_stale_partials(path: Path) -> None:
    """Delete temporary files of ``path`` left by processes that no longer run (SIGKILL, a
    power cut): their names carry the writer's pid."""
    for tmp in path.parent.glob(f".{path.name}{PARTIAL}*"):
        pid = tmp.name.rsplit(PARTIAL, 1)[1]
        if pid.isdigit() and int(pid) != os.getpid() and not process_alive(int(pid)):
            tmp.unlink(missing_ok=True)


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` runs (this one included)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


@contextmanager
def deferred_signals() -> Iterator[None]:
    """Hold SIGINT and SIGTERM until the block ends, then deliver them: a write that has
    started finishes, so what the tool reports as saved is on disk. A no-op off the main
    thread (Python only handles signals there)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []

    def hold(signum: int, frame: FrameType | None) -> None:
        caught.append(signum)

    # SIGALRM too: it is how ``interrupts`` raises a signal deferred during an import.
    held = (
        signal.SIGINT,
        signal.SIGTERM,
        *([signal.SIGALRM] if hasattr(signal, "SIGALRM") else []),
    )
    old: dict[int, Any] = {s: signal.signal(s, hold) for s in held}
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        for s in dict.fromkeys(caught):
            if s in (signal.SIGINT, signal.SIGTERM) or callable(old[s]):
                signal.raise_signal(s)


@contextmanager
def atomic_target(path: str | Path, *, hold_signals: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on a clean exit it replaces ``path`` in one
    rename, on an exception it is removed and ``path`` is untouched. Unique per process,
    hidden (a leading dot), so ``demos/*.npz`` globs never pick it up.

    ``hold_signals``: Ctrl+C / SIGTERM wait until the write and the rename are done (for
    short writes; a long streaming writer passes False and is simply abandoned)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(path)
    tmp = path.with_name(f".{path.name}{PARTIAL}{os.getpid()}")
    with deferred_signals() if hold_signals else nullcontext():
        try:
            yield tmp
            os.replace(tmp, path)
        except OSError as e:
            if e.filename is None:  # a write's ENOSPC names no file: name the one we write
                raise OSError(e.errno, e.strerror or str(e), str(path)) from None
            raise
        finally:
            tmp.unlink(missing_ok=True)


def write_serialised(path: str | Path, data: bytes | memoryview) -> None:
    """Write ``data``, a file serialised in memory (a torch archive, an ONNX model), to
    ``path``. torch's zip writers, given a file, turn a full disk into an internal
    "unexpected pos" error (and pt2's into a C++ abort when its destructor runs), and
    onnx's own save was never converted; our own write raises the OSError (ENOSPC) that
    names the problem."""
    with open(path, "wb") as fh:
        fh.write(data)
