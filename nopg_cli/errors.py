"""The one exception type for bad user input; the CLI turns it into a one-line error, exit 2."""

from __future__ import annotations

from pathlib import Path


class NopgError(Exception):
    """A problem with what the user gave us (a file, an option), not a bug in nopg.

    ``str(err)`` is the whole message: it names the file (when there is one) and the problem.
    """

    def __init__(self, problem: str, path: str | Path | None = None) -> None:
        self.problem = problem
        self.path = None if path is None else str(path)
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


def first_line(e: BaseException) -> str:
    """The first line of ``e``'s message (its type's name where it has none): what a
    one-line error quotes of a library's multi-line text."""
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__
