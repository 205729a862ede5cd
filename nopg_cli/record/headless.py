"""Headless sources: the scripted demonstrator, random behaviour data and the uniform grid."""

from __future__ import annotations

import math

import numpy as np

from nopg_cli.demos import EpisodeBuffer
from nopg_cli.record.session import Session, noisy


def record_script(session: Session, episodes: int, noise: float, rng: np.random.Generator):
    """``episodes`` full episodes of the task's scripted demonstrator, with action noise."""
    task = session.task
    low, high = task.action_bounds()
    env = task.make_env()
    try:
        for _ in range(episodes):
            policy = task.scripted_policy(rng)
            obs = task.reset(env, rng)
            ep = EpisodeBuffer()
            while True:
                action = noisy(policy(obs), noise, rng, low, high)
                nxt, reward, term, trunc, _ = env.step(action.astype(env.action_space.dtype))
                nxt = np.asarray(nxt, dtype=np.float64)
                ep.add(obs, action, float(reward), nxt, term, trunc)
                obs = nxt
                if term or trunc:
                    break
            session.keep(ep)
    finally:
        session.flush()  # also on Ctrl+C: every finished episode is kept
        env.close()


def record_random(session: Session, samples: int, noise: float, rng: np.random.Generator):
    """``samples`` transitions of the task's random behaviour policy, in episodes that end
    when the env ends them or every ``task.random_reset_every`` steps."""
    task = session.task
    low, high = task.action_bounds()
    env = task.make_env()
    try:
        ep = EpisodeBuffer()
        obs = task.random_reset(env, rng)
        for _ in range(samples):
            action = noisy(task.random_action(rng, obs), noise, rng, low, high)
            nxt, reward, term, trunc, _ = env.step(action.astype(env.action_space.dtype))
            nxt = np.asarray(nxt, dtype=np.float64)
            every = task.random_reset_every
            trunc = bool(trunc) or (every is not None and len(ep) + 1 >= every)
            ep.add(obs, action, float(reward), nxt, term, trunc)
            obs = nxt
            if term or trunc:
                session.keep(ep)
                ep = EpisodeBuffer()
                obs = task.random_reset(env, rng)
        session.keep(ep)  # the last, cut episode (closed as truncated)
    finally:
        session.flush()
        env.close()


def record_grid(session: Session, shape: tuple[int, ...], noise: float, rng: np.random.Generator):
    """One transition from each point of the task's state × action grid."""
    task = session.task
    states, actions = task.grid_points(shape)
    low, high = task.action_bounds()
    env = task.make_env()
    try:
        for state, action in zip(states, actions, strict=True):
            task.reset(env, rng)
            obs = task.set_state(env, state)
            a = noisy(action, noise, rng, low, high)
            nxt, reward, term, _, _ = env.step(a.astype(env.action_space.dtype))
            ep = EpisodeBuffer()
            ep.add(obs, a, float(reward), np.asarray(nxt, dtype=np.float64), term, not term)
            session.keep(ep, save=False)  # one file write at the end, not one per point
    finally:
        session.flush()  # also on Ctrl+C: every recorded point is kept
        env.close()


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
