"""Minari datasets both ways: our recordings out to a local Minari dataset, and back.

Minari (Farama's offline-RL format, 0.5.x) keeps a dataset at
``$MINARI_DATASETS_PATH/<id>/data/`` (default root ``~/.minari/datasets``): a
``metadata.json`` and, in the HDF5 format, ``main_data.hdf5`` with one group per episode
holding ``observations`` (T + 1 rows: every state the episode visited), ``actions``,
``rewards``, ``terminations`` and ``truncations`` (T rows each).

Export writes exactly that through Minari's own storage class, with float64 Box spaces (so
our float64 arrays go in unconverted), the env spec where the task is a registered gymnasium
id, and our whole demonstration metadata (task, source, noise, seed, ...) under the key
``"nopg"`` of Minari's metadata; an export then an import gives back identical arrays and
metadata. The dataset is built under a side name beside its target and renamed into place
when complete, so an interrupted export leaves no half dataset under the id.

Import reads the HDF5 file itself with h5py, after checking the metadata's spaces (Box
only), every array's shape and dtype and each episode's size against ``MAX_STEPS``: a
dataset from elsewhere is data, never code — Minari's own reader would ``gym.make`` an env
spec taken from the file when the spaces are missing, which imports whatever module the
spec names. Nothing is ever downloaded: an id that is not on this machine is an error that
says how to fetch it with Minari's own CLI.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from nopg_cli.demos import Demos, check_metadata, make_metadata, validate
from nopg_cli.errors import NopgError
from nopg_cli.files import deferred_signals, process_alive

PREFIX = "minari:"
METADATA_FILE = "metadata.json"
DATA_FILE = "main_data.hdf5"
MAX_METADATA_BYTES = 16 * 2**20
MAX_STEPS = 50_000_000  # transitions in one imported dataset: ~ several GB of float64
# Minari's id grammar: (namespace/)name-v(version), the namespace itself may nest.
ID_RE = re.compile(r"(?:[\w.-]+/)*[\w.-]+-v\d+")


def is_minari(arg: str | os.PathLike[str]) -> bool:
    """Whether a command-line data argument names a Minari dataset (``minari:ID``)."""
    return str(arg).startswith(PREFIX)


def datasets_root() -> Path:
    """Where Minari keeps local datasets: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


def dataset_dir(dataset_id: str) -> Path:
    """The folder of dataset ``dataset_id`` (its ``data/`` folder holds the files)."""
    check_id(dataset_id)
    return datasets_root() / dataset_id


def check_id(dataset_id: str) -> None:
    if not ID_RE.fullmatch(dataset_id) or ".." in dataset_id.split("/"):
        raise NopgError(
            f"{dataset_id!r} is not a Minari dataset id: write [namespace/]name-vN, "
            "e.g. nopg/mountaincar-script-v0"
        )


def _input_path(name: str) -> Path:
    """Where an input named in ``Demos.files`` lies: ``minari:ID`` is that dataset's folder."""
    if name.startswith(PREFIX):
        return dataset_dir(name[len(PREFIX) :]).resolve()
    return Path(name).resolve()


# -- export -------------------------------------------------------------------------------
def export_minari(demos: Demos, dataset_id: str, *, force: bool = False) -> Path:
    """Write ``demos`` as local Minari dataset ``dataset_id``; returns its folder.

    An existing dataset under that id is refused unless ``force``, and then replaced only
    once the new one is complete; never when one of ``demos.files`` lies inside it.
    """
    target = dataset_dir(dataset_id)
    if target.parent.is_dir():
        _recover(target)
    if target.exists():
        inside = [f for f in demos.files if _input_path(f).is_relative_to(target.resolve())]
        if inside:
            raise NopgError(f"holds this command's input ({inside[0]}); choose another id", target)
        if not force:
            raise NopgError("a Minari dataset with this id exists (--force replaces it)", target)
    validate(demos)
    target.parent.mkdir(parents=True, exist_ok=True)
    side = target.with_name(f".{target.name}.partial-{os.getpid()}")
    shutil.rmtree(side, ignore_errors=True)
    try:
        _write_dataset(side / "data", demos, dataset_id)
        with deferred_signals():  # the old dataset goes only once the new one is in place
            old = None
            if target.exists():
                old = target.with_name(f".{target.name}.old-{os.getpid()}")
                target.rename(old)
            side.rename(target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(side, ignore_errors=True)
        raise
    return target


def _write_dataset(data: Path, demos: Demos, dataset_id: str) -> None:
    """Minari's files for ``demos`` in the new folder ``data`` (``<dataset>/data``)."""
    import gymnasium as gym
    from minari.data_collector.episode_buffer import EpisodeBuffer
    from minari.dataset.minari_storage import MinariStorage

    env_id = demos.metadata.get("env_id")
    spec = gym.spec(env_id) if isinstance(env_id, str) and env_id in gym.registry else None
    act_low, act_high = _action_bounds(demos)
    data.parent.mkdir()
    storage = MinariStorage.new(
        data,
        observation_space=gym.spaces.Box(-np.inf, np.inf, (demos.state_dim,), np.float64),
        action_space=gym.spaces.Box(act_low, act_high, dtype=np.float64),
        env_spec=spec,
        data_format="hdf5",
    )
    storage.update_metadata(
        {
            "dataset_id": dataset_id,
            "minari_version": _minari_version(),
            "algorithm_name": f"nopg record --source {demos.metadata.get('source')}",
            "description": (
                f"{demos.n_episodes} episodes ({demos.n} transitions) of nopg-cli's "
                f"{demos.task!r} task, action noise std {demos.metadata.get('action_noise_std')}"
            ),
            "nopg": demos.metadata,
        }
    )
    obs, nxt = demos.observations, demos.next_observations
    storage.update_episodes(
        EpisodeBuffer(
            id=i,
            observations=np.concatenate([obs[sl], nxt[sl][-1:]]),
            actions=demos.actions[sl],
            rewards=demos.rewards[sl],
            terminations=demos.terminated[sl],
            truncations=demos.truncated[sl],
        )
        for i, sl in enumerate(demos.episode_slices())
    )


def _recover(target: Path) -> None:
    """Tidy what exports killed mid-way (SIGKILL, a power cut) left beside ``target``: a
    half-built dataset is deleted; a replaced one whose successor never arrived is put
    back. Side names carry their writer's pid, so a running export's are left alone."""
    for side in target.parent.glob(f".{target.name}.*-*"):
        kind, _, pid = side.name.removeprefix(f".{target.name}.").rpartition("-")
        if kind not in ("partial", "old") or not pid.isdigit() or process_alive(int(pid)):
            continue
        if kind == "old" and not target.exists():
            side.rename(target)
        else:
            shutil.rmtree(side, ignore_errors=True)


def _action_bounds(demos: Demos) -> tuple[np.ndarray, np.ndarray]:
    """The task's action bounds where it is known, else the data's own range."""
    from nopg_cli.tasks import get_task

    try:
        return get_task(demos.task).action_bounds()
    except NopgError:
        return demos.actions.min(axis=0), demos.actions.max(axis=0)


def _minari_version() -> str:
    import minari

    return str(minari.__version__)


# -- import -------------------------------------------------------------------------------
def dataset_files(arg: str) -> list[Path]:
    """The files dataset ``minari:ID`` (or ``ID``) is read from."""
    data = dataset_dir(arg.removeprefix(PREFIX)) / "data"
    return [data / METADATA_FILE, data / DATA_FILE]


def load_minari(arg: str) -> Demos:
    """The demonstrations of local Minari dataset ``minari:ID`` (or a bare ``ID``)."""
    dataset_id = arg.removeprefix(PREFIX)
    meta_file, data_file = dataset_files(dataset_id)
    if not meta_file.is_file():
        raise NopgError(
            f"no local Minari dataset {dataset_id!r} under {datasets_root()} (nopg never "
            f"downloads; fetch it with `minari download {dataset_id}`, or set "
            "MINARI_DATASETS_PATH)"
        )
    meta = _read_metadata(meta_file)
    name = f"{PREFIX}{dataset_id}"
    fmt = meta.get("data_format")
    if fmt != "hdf5":
        raise NopgError(f"{name}: data format {fmt!r} is not supported (only hdf5)")
    obs_dim = _box_dim(meta.get("observation_space"), "observation", name)
    act_dim = _box_dim(meta.get("action_space"), "action", name)
    episodes = list(_read_episodes(data_file, name, obs_dim, act_dim))
    if not episodes:
        raise NopgError(f"{name}: the dataset holds no transitions")
    metadata = meta.get("nopg")
    if not isinstance(metadata, dict):
        metadata = _foreign_metadata(meta, name)
    # A dataset's nopg block is read like an .npz file's metadata: a hand-edited or
    # foreign one would otherwise fail later, in another command, with a KeyError.
    check_metadata(metadata, f"{name} (metadata.json's nopg entry)")
    demos = _stack(episodes, metadata, name)
    validate(demos, name)
    return demos


def _read_metadata(path: Path) -> dict[str, Any]:
    if path.stat().st_size > MAX_METADATA_BYTES:
        raise NopgError(f"metadata larger than {MAX_METADATA_BYTES >> 20} MiB", path)
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise NopgError(f"unreadable Minari metadata ({type(e).__name__})", path) from None
    if not isinstance(meta, dict):
        raise NopgError("Minari metadata is not a JSON object", path)
    return meta


def _box_dim(raw: Any, what: str, name: str) -> int:
    """The flat size of a serialised 1-D Box space; anything else is refused."""
    try:
        space = json.loads(raw) if isinstance(raw, str) else raw
        ok = isinstance(space, dict) and space.get("type") == "Box"
        shape = space.get("shape") if ok else None
    except json.JSONDecodeError:
        ok, shape = False, None
    if not ok:
        raise NopgError(f"{name}: the {what} space is not a Box (nopg needs continuous spaces)")
    if not (isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int)):
        raise NopgError(f"{name}: the {what} space has shape {shape!r}, not a flat vector")
    if not 1 <= shape[0] <= 1024:
        raise NopgError(f"{name}: the {what} space has {shape[0]} dimensions")
    return shape[0]


def _read_episodes(path: Path, name: str, obs_dim: int, act_dim: int) -> Iterator[dict]:
    import h5py

    if not path.is_file():
        raise NopgError(f"{name}: {DATA_FILE} is missing")
    want = {
        "observations": (1, obs_dim),
        "actions": (0, act_dim),
        "rewards": (0, None),
        "terminations": (0, None),
        "truncations": (0, None),
    }
    total = 0
    try:
        with h5py.File(path, "r") as f:
            keys = sorted((k for k in f if k.startswith("episode_")), key=_episode_index)
            for key in keys:
                group = f[key]
                if not isinstance(group, h5py.Group):
                    raise NopgError(f"{name}: {key} is not an episode group")
                lengths = {}
                for field, (extra, dim) in want.items():
                    ds = group.get(field)
                    if not isinstance(ds, h5py.Dataset) or ds.dtype.kind not in "fiub":
                        raise NopgError(f"{name}: {key}/{field} is missing or not numeric")
                    shape = ds.shape
                    if len(shape) != (1 if dim is None else 2) or (dim and shape[1] != dim):
                        raise NopgError(f"{name}: {key}/{field} has shape {shape}")
                    lengths[field] = shape[0] - extra
                steps = lengths["rewards"]
                if len(set(lengths.values())) != 1 or steps < 1:
                    raise NopgError(f"{name}: {key}'s arrays disagree in length ({lengths})")
                total += steps
                if total > MAX_STEPS:
                    raise NopgError(f"{name}: more than {MAX_STEPS:,} transitions")
                yield {field: group[field][()] for field in want}
    except OSError as e:
        raise NopgError(f"{name}: unreadable {DATA_FILE} ({e})") from None


def _episode_index(key: str) -> int:
    tail = key.removeprefix("episode_")
    return int(tail) if tail.isdigit() else -1


def _foreign_metadata(meta: dict[str, Any], name: str) -> dict[str, Any]:
    """Our metadata for a dataset another tool wrote: the task is its env spec's id."""
    raw = meta.get("env_spec")
    try:
        spec = json.loads(raw) if isinstance(raw, str) else None
    except json.JSONDecodeError:
        spec = None
    if not isinstance(spec, dict) or not isinstance(spec.get("id"), str):
        raise NopgError(f"{name}: no env spec, so the task is unknown (nopg needs its env id)")
    env_id: str = spec["id"]
    kwargs = spec["kwargs"] if isinstance(spec.get("kwargs"), dict) else {}
    return make_metadata(
        task=env_id,
        env_id=env_id,
        env_kwargs={k: v for k, v in kwargs.items() if isinstance(v, (int, float, str, bool))},
        source="minari",
        action_noise_std=0.0,
        seed=None,
        fps=0.0,
        minari_id=meta.get("dataset_id"),
    )


def _stack(episodes: list[dict], metadata: dict[str, Any], name: str) -> Demos:
    def cat(parts: list[np.ndarray], dtype) -> np.ndarray:
        return np.concatenate(parts).astype(dtype, copy=False)

    obs = [np.asarray(e["observations"], dtype=np.float64) for e in episodes]
    terminated = cat([e["terminations"] for e in episodes], bool)
    truncated = cat([e["truncations"] for e in episodes], bool)
    # Minari lets an episode end without either flag (a collector stopped); for us such an
    # episode was cut short: truncated.
    last = np.cumsum([len(e["rewards"]) for e in episodes]) - 1
    truncated[last] |= ~terminated[last]
    return Demos(
        observations=cat([o[:-1] for o in obs], np.float64),
        actions=cat([e["actions"] for e in episodes], np.float64),
        rewards=cat([e["rewards"] for e in episodes], np.float64),
        next_observations=cat([o[1:] for o in obs], np.float64),
        terminated=terminated,
        truncated=truncated,
        episode=np.concatenate(
            [np.full(len(e["rewards"]), i, dtype=np.int64) for i, e in enumerate(episodes)]
        ),
        metadata=dict(metadata),
        files=(name,),
    )
