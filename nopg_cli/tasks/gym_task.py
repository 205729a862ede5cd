"""Any gymnasium id with Box spaces, with the env's own reward, reset and horizon."""

from __future__ import annotations

import gymnasium as gym

from nopg_cli.errors import NopgError
from nopg_cli.tasks.base import KeyMap, Task


def gym_task(env_id: str) -> Task:
    """A ``Task`` for a registered gymnasium id; ``NopgError`` if it is unusable."""
    try:
        env = gym.make(env_id)
    except Exception as e:  # gymnasium raises many types for unknown or broken ids
        raise NopgError(f"cannot make gymnasium env {env_id!r}: {e}") from None
    try:
        obs, act = env.observation_space, env.action_space
        horizon = env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else 1000
    finally:
        env.close()
    if not isinstance(obs, gym.spaces.Box) or not isinstance(act, gym.spaces.Box):
        raise NopgError(f"{env_id!r} needs Box observation and action spaces")
    if len(obs.shape) != 1 or len(act.shape) != 1:
        raise NopgError(f"{env_id!r} needs flat (1-D) observations and actions")
    if not act.is_bounded():
        raise NopgError(f"{env_id!r} has unbounded actions; NOPG's policies need finite bounds")
    keymap = None
    if act.shape == (1,):
        keymap = KeyMap(
            bindings=(("left", (float(act.low[0]),)), ("right", (float(act.high[0]),))),
            idle=(float((act.low[0] + act.high[0]) / 2),),
            help="<- / -> action low / high, no key: middle",
        )
    return Task(
        name=env_id,
        env_id=env_id,
        horizon=int(horizon),
        gamma=0.99,
        noise_std=0.1 * float((act.high - act.low).max()),
        state_labels=tuple(f"s{i}" for i in range(obs.shape[0])),
        keymap=keymap,
    )
