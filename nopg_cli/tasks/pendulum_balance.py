"""Pendulum balance: Pendulum-v1 started near the top and held there for 200 steps.

The swing-up's easier sibling, for a first fit in seconds: every episode starts within
0.3 rad and 0.5 rad/s of upright, so the data a person or the scripted catch records cover
the states the policy will see.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from nopg_cli.tasks.base import PhasePlane, register
from nopg_cli.tasks.pendulum import PendulumTask, angle_plane_to_obs, obs_to_angle_plane

START_ANGLE = 0.3
START_SPEED = 0.5


@register("pendulum-balance")
@dataclass(frozen=True)
class PendulumBalanceTask(PendulumTask):
    """Pendulum-v1 from within ±0.3 rad of upright; succeeds when it stays up (return ≥ −50
    over 200 steps: one fall costs more than −1 000)."""

    name: str = "pendulum-balance"
    horizon: int = 200
    eval_episodes: int = 10
    noise_std: float = 0.3
    phase_plane: PhasePlane | None = PhasePlane(
        axes=(("theta", -1.0, 1.0), ("theta_dot", -4.0, 4.0)),
        to_obs=angle_plane_to_obs,
        from_obs=obs_to_angle_plane,
    )
    success_return: float | None = -50.0
    random_reset_every: int | None = 100

    def reset(self, env: gym.Env, rng: np.random.Generator) -> np.ndarray:
        env.reset(seed=int(rng.integers(2**31)))
        start = rng.uniform([-START_ANGLE, -START_SPEED], [START_ANGLE, START_SPEED])
        return self.set_state(env, start)

    def reset_eval(self, env: gym.Env, rng: np.random.Generator) -> np.ndarray:
        return self.reset(env, rng)

    def random_reset(self, env: gym.Env, rng: np.random.Generator) -> np.ndarray:
        return self.reset(env, rng)
