"""The demonstration file: one ``.npz`` per recording, schema-versioned, never pickled.

Layout (format version 1), all arrays over the ``n`` transitions in recording order:

============== ============ =======================================================
key            shape, dtype meaning
============== ============ =======================================================
observations   (n, dS) f8   s_i, the observation the action was chosen from
actions        (n, dA) f8   a_i, the action executed (noise included, clipped)
rewards        (n,)    f8   r_i, the environment's (or task's) reward
next_obs...    (n, dS) f8   s'_i, ``next_observations``
terminated     (n,)    bool the episode ended in a terminal state at s'_i
truncated      (n,)    bool the episode was cut (time limit, user kept it early)
episode        (n,)    i8   episode index, non-decreasing from 0
metadata       ()      str  JSON: see ``REQUIRED_METADATA``
============== ============ =======================================================

Each episode is a contiguous run of one ``episode`` index whose transitions chain
(``next_observations[t] == observations[t + 1]``) and whose last transition, and only
that one, is terminated or truncated. Files are written atomically (temporary file in
the same folder, fsync, rename), so a reader never sees half a file.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from nopg_cli import __version__
from nopg_cli.errors import NopgError
from nopg_cli.files import atomic_target, refuse_existing, same_file

FORMAT_VERSION = 1

FLOAT_FIELDS = ("observations", "actions", "rewards", "next_observations")
BOOL_FIELDS = ("terminated", "truncated")
ARRAY_FIELDS = (*FLOAT_FIELDS, *BOOL_FIELDS, "episode")
NDIM = {
    "observations": 2,
    "actions": 2,
    "rewards": 1,
    "next_observations": 2,
    "terminated": 1,
    "truncated": 1,
    "episode": 1,
}
REQUIRED_METADATA = (
    "format_version",
    "task",
    "env_id",
    "env_kwargs",
    "source",
    "action_noise_std",
    "seed",
    "fps",
    "created_at",
    "package_version",
)
_TEXT = ((str,), "text")
_NUMBER = ((int, float), "a finite number ≥ 0")
METADATA_TYPES: dict[str, tuple[tuple[type, ...], str]] = {
    "task": _TEXT,
    "env_id": _TEXT,
    "source": _TEXT,
    "created_at": _TEXT,
    "package_version": _TEXT,
    "env_kwargs": ((dict,), "a JSON object"),
    "action_noise_std": _NUMBER,
    "fps": _NUMBER,
    "seed": ((int, type(None)), "a whole number or null"),
}
NON_NEGATIVE = ("action_noise_std", "fps")
# Kernels square distances: beyond this, float64 (and float32 far sooner) loses them.
MAX_MAGNITUDE = 1e9
# Distances are taken in bandwidth units and squared: a bandwidth this many times smaller
# than the data's magnitude overflows them (1e-300 made the KD-tree return no neighbours).
MAX_REACH = 1e12
# Chained states are copied, not recomputed, so they match exactly; the slack only forgives
# files written by other tools in float32.
CHAIN_ATOL = 1e-6


def continues(demos: Demos) -> np.ndarray:
    """(n − 1,) bool: each transition's next observation is the following transition's
    observation, within ``CHAIN_ATOL`` (episode boundaries are the caller's business)."""
    gap = np.abs(demos.next_observations[:-1] - demos.observations[1:])
    return np.asarray(gap.max(axis=1, initial=0.0) <= CHAIN_ATOL)


@dataclass(frozen=True, eq=False)
class Demos:
    """Transitions of one task, from one file or several merged (see module docstring).

    ``==`` compares the arrays' values, the metadata and the files (the dataclass default
    would compare arrays with ``==`` and raise on their truth value).
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode: np.ndarray
    metadata: dict[str, Any]
    files: tuple[str, ...] = field(default=())

    @property
    def n(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def state_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def task(self) -> str:
        return str(self.metadata["task"])

    def episode_slices(self) -> Iterator[slice]:
        """Contiguous ``slice`` per episode, in order."""
        if self.n == 0:
            return
        starts = np.flatnonzero(np.diff(self.episode)) + 1
        bounds = [0, *starts.tolist(), self.n]
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            yield slice(a, b)

    def locate(self, row: int) -> tuple[str | None, int]:
        """The file transition ``row`` came from and its index there (merged demos record
        each part's length); (None, row) where that is unknown."""
        if len(self.files) == 1:
            return self.files[0], row
        parts = self.metadata.get("merged_from") or []
        ends = np.cumsum([int(p.get("n", 0)) for p in parts])
        if len(parts) != len(self.files) or not len(ends) or ends[-1] != self.n:
            return None, row
        i = int(np.searchsorted(ends, row, side="right"))
        return self.files[i], row - (int(ends[i - 1]) if i else 0)

    @property
    def n_episodes(self) -> int:
        return sum(1 for _ in self.episode_slices())

    def episode_returns(self) -> np.ndarray:
        """(E,) undiscounted return of each episode."""
        return np.array([self.rewards[s].sum() for s in self.episode_slices()])

    def episode_lengths(self) -> np.ndarray:
        """(E,) number of transitions of each episode."""
        return np.array([s.stop - s.start for s in self.episode_slices()])

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in ARRAY_FIELDS}

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Demos):
            return NotImplemented
        return (
            self.metadata == other.metadata
            and self.files == other.files
            and all(np.array_equal(getattr(self, k), getattr(other, k)) for k in ARRAY_FIELDS)
        )

    # Equal by value and the arrays are mutable: unhashable, like the arrays themselves.
    __hash__ = None  # type: ignore[assignment]


@dataclass
class EpisodeBuffer:
    """Transitions of one episode as they are recorded."""

    observations: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    next_observations: list[np.ndarray] = field(default_factory=list)
    terminated: list[bool] = field(default_factory=list)
    truncated: list[bool] = field(default_factory=list)
    # Leading transitions a policy drove before the person took over (``record --guide
    # --policy-drives``); the file lists them per episode as metadata "policy_steps".
    policy_steps: int = 0

    def add(self, obs: Any, action: Any, reward: float, next_obs: Any, term: bool, trunc: bool):
        self.observations.append(np.asarray(obs, dtype=np.float64).reshape(-1))
        self.actions.append(np.asarray(action, dtype=np.float64).reshape(-1))
        self.rewards.append(float(reward))
        self.next_observations.append(np.asarray(next_obs, dtype=np.float64).reshape(-1))
        self.terminated.append(bool(term))
        self.truncated.append(bool(trunc))

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def ended(self) -> bool:
        return bool(self) and (self.terminated[-1] or self.truncated[-1])

    def close(self) -> None:
        """Mark the last transition truncated: the episode was kept before the env ended it."""
        if self and not self.ended:
            self.truncated[-1] = True


def make_metadata(
    *,
    task: str,
    env_id: str,
    env_kwargs: dict[str, Any],
    source: str,
    action_noise_std: float,
    seed: int | None,
    fps: float,
    **extra: Any,
) -> dict[str, Any]:
    """The metadata dict every demonstration file carries (``REQUIRED_METADATA`` + extras)."""
    return {
        "format_version": FORMAT_VERSION,
        "task": task,
        "env_id": env_id,
        "env_kwargs": env_kwargs,
        "source": source,
        "action_noise_std": float(action_noise_std),
        "seed": seed,
        "fps": float(fps),
        "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "package_version": __version__,
        **extra,
    }


def from_episodes(episodes: Sequence[EpisodeBuffer], metadata: dict[str, Any]) -> Demos:
    """Stack finished episodes (each non-empty) into one ``Demos``."""
    eps = [e for e in episodes if len(e)]
    if not eps:
        raise NopgError("no transitions to save")
    for e in eps:
        e.close()

    def cat(name: str) -> np.ndarray:
        return np.concatenate([np.asarray(getattr(e, name)) for e in eps])

    meta = dict(metadata)
    if any(e.policy_steps for e in eps):
        meta["policy_steps"] = [e.policy_steps for e in eps]

    return Demos(
        observations=np.stack([o for e in eps for o in e.observations]),
        actions=np.stack([a for e in eps for a in e.actions]),
        rewards=cat("rewards").astype(np.float64),
        next_observations=np.stack([o for e in eps for o in e.next_observations]),
        terminated=cat("terminated").astype(bool),
        truncated=cat("truncated").astype(bool),
        episode=np.concatenate([np.full(len(e), i, dtype=np.int64) for i, e in enumerate(eps)]),
        metadata=meta,
    )


def save_demos(path: str | Path, demos: Demos, *, overwrite: bool = False) -> Path:
    """Validate and write ``demos`` to ``path`` atomically; refuse to replace a file unless
    ``overwrite``."""
    path = Path(path)
    refuse_existing(path, overwrite)
    validate(demos, path)
    with atomic_target(path) as tmp, open(tmp, "wb") as fh:
        payload: dict[str, Any] = {
            **demos.arrays(),
            "metadata": np.array(json.dumps(demos.metadata, sort_keys=True)),
        }
        np.savez_compressed(fh, **payload)
        fh.flush()
        os.fsync(fh.fileno())  # on disk before the rename makes it visible
    return path


def load_demos(path: str | Path) -> Demos:
    """Read and validate one demonstration file; any problem raises ``NopgError`` naming it."""
    path = Path(path)
    if not path.is_file():
        raise NopgError("no such file" if not path.exists() else "not a file", path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(6)
        # np.load treats anything that is neither a zip nor an .npy as a pickle; say which.
        if not head.startswith((b"PK\x03\x04", b"PK\x05\x06", b"\x93NUMPY")):
            if not head:
                raise NopgError("unreadable or truncated .npz file (empty)", path)
            if head[:1] == b"\x80":  # the protocol opcode that starts every modern pickle
                raise NopgError("holds pickled data, which nopg never loads", path)
            raise NopgError("unreadable: not an .npz file", path)
        if head.startswith(b"\x93NUMPY"):
            raise NopgError("not a demonstration file (a bare .npy array, not an .npz)", path)
        contents = read_members(path, (*ARRAY_FIELDS, "metadata"))
    except NopgError:
        raise
    except ValueError as e:
        if "pickle" in str(e).lower():
            raise NopgError("holds pickled data, which nopg never loads", path) from None
        raise NopgError(f"not a readable .npz file ({str(e)[:120]})", path) from None
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise NopgError(f"unreadable or truncated .npz file ({str(e)[:120]})", path) from None
    except (RuntimeError, NotImplementedError) as e:  # zipfile: encrypted, unknown method
        raise NopgError(f"unreadable .npz member ({str(e)[:120]})", path) from None

    if "metadata" not in contents:
        raise NopgError("not a nopg demonstration file (no metadata)", path)
    metadata = _parse_metadata(contents.pop("metadata"), path)
    missing = [k for k in ARRAY_FIELDS if k not in contents]
    if missing:
        raise NopgError(f"missing arrays: {', '.join(missing)}", path)
    arrays: dict[str, np.ndarray] = {}
    for k in ARRAY_FIELDS:
        a = contents[k]
        if k in FLOAT_FIELDS:
            if not np.issubdtype(a.dtype, np.floating):
                raise NopgError(f"'{k}' has dtype {a.dtype}, expected floating point", path)
            a = a.astype(np.float64)
        elif k in BOOL_FIELDS:
            if a.dtype != np.bool_:
                raise NopgError(f"'{k}' has dtype {a.dtype}, expected bool", path)
        elif not np.issubdtype(a.dtype, np.integer):
            raise NopgError(f"'{k}' has dtype {a.dtype}, expected integer", path)
        arrays[k] = a
    demos = Demos(**arrays, metadata=metadata, files=(str(path),))
    validate(demos, path)
    return demos


# Limits on what a file may make us allocate: far above any recording (10⁶ transitions of a
# 100-D task are 0.8 GB per array), far below what would exhaust the machine.
MAX_MEMBER_BYTES = 2 * 1024**3
MAX_FILE_BYTES = 6 * 1024**3


def read_members(path: Path, names: Sequence[str]) -> dict[str, np.ndarray]:
    """The named ``.npy`` members of the zip at ``path`` (absent ones left out), never
    unpickling and never decompressing more than the sizes the archive and each array's
    header declare, both checked against ``MAX_MEMBER_BYTES`` / ``MAX_FILE_BYTES`` first.
    Other members are never read, so a small file cannot make us inflate gigabytes."""
    out: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(path) as zf:
        if any(n.endswith("data.pkl") for n in zf.namelist()):
            raise NopgError(
                "is a policy file (a torch archive), not demonstrations; nopg eval / export "
                "take it",
                path,
            )
        infos = {i.filename.removesuffix(".npy"): i for i in zf.infolist()}
        wanted = [infos[n] for n in names if n in infos]
        total = sum(i.file_size for i in wanted)
        big = [i for i in wanted if i.file_size > MAX_MEMBER_BYTES]
        if big or total > MAX_FILE_BYTES:
            what = big[0].filename if big else "its arrays"
            raise NopgError(
                f"{what} would decompress to {max(total, 1) / 1024**3:.1f} GiB, over the "
                f"limit of {MAX_MEMBER_BYTES / 1024**3:.0f} GiB per array",
                path,
            )
        for info in wanted:
            with zf.open(info) as fh:
                out[info.filename.removesuffix(".npy")] = _read_npy(fh, info.file_size)
    return out


def _read_npy(fh: Any, size: int) -> np.ndarray:
    """One ``.npy`` stream whose header must describe at most ``size`` bytes of plain data."""
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
    else:
        raise ValueError(f"unsupported .npy version {version}")
    if dtype.hasobject:
        raise ValueError("an array of Python objects (pickle)")
    count = int(np.prod(shape, dtype=object))
    nbytes = count * dtype.itemsize
    if nbytes > size:
        raise ValueError(f"an array header claims {nbytes} bytes in a {size}-byte member")
    data = fh.read(nbytes)
    if len(data) != nbytes:
        raise EOFError("array data cut short")
    flat = np.frombuffer(data, dtype=dtype, count=count)
    return flat.reshape(shape, order="F" if fortran else "C").copy()


def _parse_metadata(raw: np.ndarray, path: Path) -> dict[str, Any]:
    if raw.shape != () or raw.dtype.kind != "U":
        raise NopgError("metadata is not a JSON string", path)
    try:
        meta = json.loads(str(raw[()]))
    except json.JSONDecodeError as e:
        raise NopgError(f"metadata is not valid JSON ({e.msg})", path) from None
    if not isinstance(meta, dict):
        raise NopgError("metadata is not a JSON object", path)
    return check_metadata(meta, path)


def check_metadata(meta: dict[str, Any], path: str | Path | None) -> dict[str, Any]:
    """``meta`` itself if it is our metadata: this format version, every required key,
    and values of the types the readers use (a text noise level would break ``info``, a
    list for a task name every lookup); ``NopgError`` naming ``path`` otherwise."""
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        if isinstance(version, int) and version > FORMAT_VERSION:
            why = "newer than this nopg reads (upgrade nopg-cli)"
        else:
            why = "an old or unknown schema; re-record it"
        raise NopgError(
            f"format version {version!r}, expected {FORMAT_VERSION}: {why}",
            path,
        )
    missing = [k for k in REQUIRED_METADATA if k not in meta]
    if missing:
        raise NopgError(f"metadata lacks {', '.join(missing)}", path)
    for key, (types, what) in METADATA_TYPES.items():
        value = meta[key]
        ok = isinstance(value, types) and not isinstance(value, bool)
        if ok and isinstance(value, float) and not math.isfinite(value):
            ok = False
        if ok and key in NON_NEGATIVE and value < 0:
            ok = False
        if not ok:
            raise NopgError(f"metadata {key} is {repr(value)[:60]}, not {what}", path)
    return meta


def validate(demos: Demos, path: str | Path | None = None) -> None:
    """Check shapes, finiteness and episode structure; raise ``NopgError`` on the first
    problem. Long because it is one check after another, each with its own message."""
    arrays = demos.arrays()
    for k, a in arrays.items():
        if a.ndim != NDIM[k]:
            raise NopgError(f"'{k}' has {a.ndim} dimensions, expected {NDIM[k]}", path)
    n = demos.rewards.shape[0]
    if n == 0:
        raise NopgError("holds no transitions", path)
    for k, a in arrays.items():
        if a.shape[0] != n:
            raise NopgError(f"'{k}' has {a.shape[0]} rows but 'rewards' has {n}", path)
    if demos.next_observations.shape[1] != demos.observations.shape[1]:
        raise NopgError("'next_observations' and 'observations' differ in width", path)
    if demos.observations.shape[1] == 0 or demos.actions.shape[1] == 0:
        raise NopgError("observations or actions have zero width", path)
    for k in FLOAT_FIELDS:
        bad = ~np.isfinite(arrays[k])
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise NopgError(f"'{k}' holds NaN or Inf (first at transition {row})", path)
        huge = np.abs(arrays[k]) > MAX_MAGNITUDE
        if huge.any():
            row = int(np.argwhere(huge)[0][0])
            raise NopgError(
                f"'{k}' holds values beyond ±{MAX_MAGNITUDE:g} (first at transition {row}); "
                "no physical recording is this large",
                path,
            )
    ep = demos.episode
    if ep[0] != 0 or np.any(np.diff(ep) < 0) or np.any(np.diff(ep) > 1):
        raise NopgError("'episode' must count up from 0 in steps of 1", path)
    ends = demos.terminated | demos.truncated
    last = np.append(ep[1:] != ep[:-1], True)
    if np.any(ends != last):
        row = int(np.flatnonzero(ends != last)[0])
        raise NopgError(
            f"episode ends are inconsistent at transition {row}: terminated/truncated must be "
            "set on each episode's last transition and only there",
            path,
        )
    inner = ~last[:-1]
    broken = np.flatnonzero(inner & ~continues(demos))
    if broken.size:
        raise NopgError(
            f"transition {int(broken[0])} does not chain: its next observation is not the "
            "following observation of the same episode",
            path,
        )
    _check_policy_steps(demos, path)


def _check_policy_steps(demos: Demos, path: str | Path | None) -> None:
    """metadata "policy_steps", where present: one count per episode, within its length."""
    steps = demos.metadata.get("policy_steps")
    if steps is None:
        return
    lengths = demos.episode_lengths()
    if (
        not isinstance(steps, list)
        or len(steps) != len(lengths)
        or not all(isinstance(k, int) and not isinstance(k, bool) for k in steps)
        or not all(0 <= k <= n for k, n in zip(steps, lengths, strict=True))
    ):
        raise NopgError(
            "metadata 'policy_steps' must list, per episode, how many of its first steps "
            "the policy drove (0 to the episode's length)",
            path,
        )


def load_many(paths: Sequence[str | Path]) -> Demos:
    """Load several files of one task and merge them, renumbering episodes."""
    if not paths:
        raise NopgError("no demonstration files given")
    refuse_duplicates(paths)
    return merge_demos([load_source(p) for p in paths])


def load_source(arg: str | Path) -> Demos:
    """One demonstration file, or a local Minari dataset given as ``minari:ID``."""
    from nopg_cli.minari_data import is_minari, load_minari  # minari_data imports this module

    if is_minari(arg):
        return load_minari(str(arg))
    return load_demos(arg)


def refuse_duplicates(paths: Sequence[str | Path]) -> None:
    """``NopgError`` if one file is given twice (under any spelling or link)."""
    for i, p in enumerate(paths):
        for q in paths[:i]:
            if same_file(p, q) or str(p) == str(q):
                raise NopgError(f"given twice (also as {q}): its data would count double", p)


def merge_demos(parts: Sequence[Demos]) -> Demos:
    """Merge loaded demonstrations of one task, renumbering episodes; refuse mixed tasks."""
    first = parts[0]
    for p in parts[1:]:
        for key in ("task", "env_id"):
            if p.metadata[key] != first.metadata[key]:
                raise NopgError(
                    f"{key} {p.metadata[key]!r} differs from {first.metadata[key]!r} in "
                    f"{first.files[0]}; pass files of one task",
                    p.files[0],
                )
        if (p.state_dim, p.action_dim) != (first.state_dim, first.action_dim):
            raise NopgError(
                f"state/action widths {p.state_dim}/{p.action_dim} differ from "
                f"{first.state_dim}/{first.action_dim} in {first.files[0]}",
                p.files[0],
            )
    if len(parts) == 1:
        return first
    offset = 0
    episodes = []
    for p in parts:
        episodes.append(p.episode + offset)
        offset += int(p.episode[-1]) + 1
    merged = {k: np.concatenate([getattr(p, k) for p in parts]) for k in ARRAY_FIELDS}
    merged["episode"] = np.concatenate(episodes)
    meta = dict(first.metadata)
    meta["merged_from"] = [dict(p.metadata, file=p.files[0], n=p.n) for p in parts]
    steps = [k for p in parts for k in p.metadata.get("policy_steps", [0] * p.n_episodes)]
    meta.pop("policy_steps", None)  # the first file's list: one count per *its* episodes
    if any(steps):
        meta["policy_steps"] = steps
    return Demos(**merged, metadata=meta, files=tuple(f for p in parts for f in p.files))
