"""Headless sources: the scripted demonstrator, random behaviour data and the uniform grid."""

from __future__ import annotations

import math
from collections.abc import Generator
from contextlib import closing
from typing import TYPE_CHECKING, Any

import numpy as np

from nopg_cli.demos import Demos, EpisodeBuffer, from_episodes
from nopg_cli.record.session import Session, noisy, session_metadata
from nopg_cli.tasks import Task
from nopg_cli.tasks.base import Gridded, Scripted, StartsAt, require

if TYPE_CHECKING:
    import gymnasium as gym

    from nopg_cli.guide import Guide


def start(
    task: Task, env: gym.Env, rng: np.random.Generator, guide: Guide | None, usual
) -> np.ndarray:
    """An episode's first observation: the guide's most needed start state, or ``usual``
    (the source's own reset) without a guide or when the policy leaves its data nowhere."""
    gap = guide.next_gap() if guide is not None and not guide.drives else None
    if gap is None:
        return usual(env, rng)
    return require(task, StartsAt).start_at(env, rng, gap.state)


class Driver:
    """Who acts in an episode: with a guide that ``drives``, its policy from the start
    until its action is unsupported, then the source (counted in ``policy_steps``)."""

    def __init__(self, guide: Guide | None) -> None:
        self.guide = guide if guide is not None and guide.drives else None
        self.driving = self.guide is not None

    def act(self, obs: np.ndarray, source_action: np.ndarray) -> np.ndarray:
        if self.driving:
            assert self.guide is not None
            own = self.guide.drive(obs)
            if own is not None:
                return own
            self.driving = False
        return source_action

    def count(self, ep: EpisodeBuffer) -> None:
        if self.driving:
            ep.policy_steps = len(ep)


def _learn(guide: Guide | None, ep: EpisodeBuffer) -> None:
    if guide is not None:
        guide.add_episode(ep)


def script_episodes(
    task: Task, episodes: int, noise: float, rng: np.random.Generator, guide: Guide | None = None
) -> Generator[EpisodeBuffer, None, None]:
    """``episodes`` full episodes of the task's scripted demonstrator, with action noise;
    with a ``guide``, each from where the policy most needs data (``nopg_cli.guide``)."""
    scripted = require(task, Scripted)
    low, high = task.action_bounds()
    env = task.make_env()
    try:
        for _ in range(episodes):
            policy = scripted.scripted_policy(rng)
            obs = start(task, env, rng, guide, task.reset)
            ep, driver = EpisodeBuffer(), Driver(guide)
            while True:
                # The script sees every step, driving or not: its own state stays current.
                action = noisy(driver.act(obs, policy(obs)), noise, rng, low, high)
                nxt, reward, term, trunc, _ = env.step(action.astype(env.action_space.dtype))
                nxt = np.asarray(nxt, dtype=np.float64)
                ep.add(obs, action, float(reward), nxt, term, trunc)
                driver.count(ep)
                obs = nxt
                if term or trunc:
                    break
            _learn(guide, ep)
            yield ep
    finally:
        env.close()


def random_episodes(
    task: Task, samples: int, noise: float, rng: np.random.Generator, guide: Guide | None = None
) -> Generator[EpisodeBuffer, None, None]:
    """``samples`` transitions of the task's random behaviour policy, in episodes that end
    when the env ends them or every ``task.random_reset_every`` steps; with a ``guide``,
    each from where the policy most needs data."""
    low, high = task.action_bounds()
    every = task.random_reset_every
    env = task.make_env()
    try:
        ep, driver = EpisodeBuffer(), Driver(guide)
        obs = start(task, env, rng, guide, task.random_reset)
        for _ in range(samples):
            own = task.random_action(rng, obs)  # drawn every step: the stream stays aligned
            action = noisy(driver.act(obs, own), noise, rng, low, high)
            nxt, reward, term, trunc, _ = env.step(action.astype(env.action_space.dtype))
            nxt = np.asarray(nxt, dtype=np.float64)
            trunc = bool(trunc) or (every is not None and len(ep) + 1 >= every)
            ep.add(obs, action, float(reward), nxt, term, trunc)
            driver.count(ep)
            obs = nxt
            if term or trunc:
                _learn(guide, ep)
                yield ep
                ep, driver = EpisodeBuffer(), Driver(guide)
                obs = start(task, env, rng, guide, task.random_reset)
        if len(ep):
            yield ep  # the last, cut episode (closed as truncated)
    finally:
        env.close()


def grid_episodes(
    task: Task, shape: tuple[int, ...], noise: float, rng: np.random.Generator
) -> Generator[EpisodeBuffer, None, None]:
    """One one-step episode from each point of the task's state × action grid."""
    gridded = require(task, Gridded)
    states, actions = gridded.grid_points(shape)
    low, high = task.action_bounds()
    env = task.make_env()
    try:
        for state, action in zip(states, actions, strict=True):
            task.reset(env, rng)
            obs = gridded.set_state(env, state)
            a = noisy(action, noise, rng, low, high)
            nxt, reward, term, _, _ = env.step(a.astype(env.action_space.dtype))
            ep = EpisodeBuffer()
            ep.add(obs, a, float(reward), np.asarray(nxt, dtype=np.float64), term, not term)
            yield ep
    finally:
        env.close()


def source_episodes(
    task: Task,
    source: str,
    noise: float,
    rng: np.random.Generator,
    *,
    episodes: int = 0,
    samples: int = 0,
    shape: tuple[int, ...] | None = None,
    guide: Guide | None = None,
) -> Generator[EpisodeBuffer, None, None]:
    """The episodes of headless ``source`` (script: ``episodes``, random: ``samples``,
    grid: ``shape``), made lazily: the recorder saves each as it ends. A ``guide`` picks
    the script's and random source's start states."""
    if guide is not None and source == "grid":
        raise ValueError("a grid covers its states already; --guide is for script and random")
    if source == "script":
        return script_episodes(task, episodes, noise, rng, guide)
    if source == "random":
        return random_episodes(task, samples, noise, rng, guide)
    if source == "grid":
        assert shape is not None
        return grid_episodes(task, shape, noise, rng)
    raise ValueError(f"unknown source {source!r}")


def record(
    session: Session, episodes: Generator[EpisodeBuffer, None, None], *, save_each: bool = True
) -> None:
    """Keep every episode in ``session`` as it ends (saved as ``Session.keep`` decides; with
    ``save_each=False`` only at the end, as the grid's one-step episodes want)."""
    with closing(episodes):  # the env closes even when Ctrl+C lands between episodes
        try:
            for ep in episodes:
                session.keep(ep, save=save_each)
        finally:
            session.flush()  # also on Ctrl+C: every finished episode is kept


def in_memory(task: Task, source: str, seed: int, noise: float = 0.0, **how: Any) -> Demos:
    """Demos from a headless source with no file, as ``nopg record`` with ``--seed seed``
    would write them; ``how`` as in ``source_episodes``."""
    rng = np.random.default_rng(seed)
    meta = session_metadata(task, source=source, action_noise_std=noise, seed=seed, fps=0.0)
    return from_episodes(list(source_episodes(task, source, noise, rng, **how)), meta)


# One env step and one stored transition per cell: beyond this a grid would run for days.
MAX_GRID_CELLS = 10**7


def parse_grid(spec: str) -> tuple[int, ...]:
    """``"20x20x2"`` → ``(20, 20, 2)``."""
    try:
        shape = tuple(int(p) for p in spec.lower().split("x"))
    except ValueError:
        raise ValueError(f"grid {spec!r} is not like 20x20x2") from None
    if not shape or any(s < 1 for s in shape):
        raise ValueError(f"grid {spec!r} needs positive sizes")
    cells = math.prod(shape)
    if cells > MAX_GRID_CELLS:
        raise ValueError(f"grid {spec!r} has {cells:.3g} cells, at most {MAX_GRID_CELLS:.0e}")
    return shape
