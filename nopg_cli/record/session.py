"""A recording session: the one output file, rewritten atomically as episodes finish."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from nopg_cli.demos import EpisodeBuffer, from_episodes, make_metadata, save_demos
from nopg_cli.errors import NopgError
from nopg_cli.files import check_writable, refuse_existing
from nopg_cli.tasks import Task

# The whole file is rewritten (and recompressed) on each save, so saving after every one of
# many short episodes would cost O(n²). A save waits until this many times its own last
# duration has passed since it ended: saving then takes at most 1/(1 + SAVE_SPACING) of a
# session. Slow episodes (a person driving, the scripted sources) are saved one by one.
SAVE_SPACING = 4.0


def noisy(action: np.ndarray, std: float, rng: np.random.Generator, low, high) -> np.ndarray:
    """The executed (and recorded) action: ``action + N(0, std²)``, clipped to the bounds."""
    a = np.asarray(action, dtype=np.float64)
    if std > 0:
        a = a + rng.normal(0.0, std, size=a.shape)
    return np.clip(a, low, high)


def session_metadata(task: Task, **meta: Any) -> dict[str, Any]:
    """A recording's metadata: the task's own, plus ``meta`` (source, noise, seed, fps)."""
    return make_metadata(
        task=task.name,
        env_id=task.env_id,
        env_kwargs=task.metadata_kwargs,
        state_labels=list(task.state_labels),
        **meta,
    )


class Session:
    """Collects episodes of one task and keeps ``out`` on disk up to date with them.

    The file is replaced atomically, with Ctrl+C / SIGTERM held until the rename is done, so
    killing the process at any moment leaves either the previous or the new complete file,
    and ``saved`` (episodes in the file on disk) is never more than the file holds. Call
    ``flush`` when recording ends. ``out=None`` keeps the episodes in memory only.
    """

    def __init__(self, task: Task, out: str | Path | None, *, force: bool, **meta: Any) -> None:
        self.task = task
        self.out = None if out is None else Path(out)
        if self.out is not None:
            refuse_existing(self.out, force)
            if self.out.suffix != ".npz":
                raise NopgError("output must end in .npz", self.out)
            check_writable(self.out)
        self.metadata = session_metadata(task, **meta)
        self.episodes: list[EpisodeBuffer] = []
        self.saved = 0  # episodes in the file on disk
        self._next_save = 0.0  # monotonic time before which an automatic save waits

    def keep(self, episode: EpisodeBuffer, *, save: bool = True, now: bool = False) -> None:
        """Add a finished episode; write the file if ``now``, or if ``save`` and a save is
        due (``SAVE_SPACING``); otherwise the next due save or ``flush`` writes it."""
        if len(episode):
            self.episodes.append(episode)
            if now or (save and time.monotonic() >= self._next_save):
                self.save()

    def discard_last(self) -> None:
        if self.episodes:
            self.episodes.pop()
            if self.episodes:
                self.save()
            elif self.out is not None and self.out.exists():
                self.out.unlink()
                self.saved = 0

    def flush(self) -> None:
        """Write every kept episode that is not on disk yet."""
        if self.saved != len(self.episodes):
            self.save()

    def save(self) -> None:
        if not self.episodes or self.out is None:
            return
        t0 = time.monotonic()
        count = len(self.episodes)
        try:
            save_demos(self.out, from_episodes(self.episodes, self.metadata), overwrite=True)
        except OSError as e:
            raise NopgError(
                f"could not save episode {count} ({e.strerror or e}); the file holds the "
                f"first {self.saved}",
                self.out,
            ) from None
        self.saved = count
        done = time.monotonic()
        self._next_save = done + SAVE_SPACING * (done - t0)

    @property
    def transitions(self) -> int:
        return sum(len(e) for e in self.episodes)

    @property
    def saved_transitions(self) -> int:
        return sum(len(e) for e in self.episodes[: self.saved])
