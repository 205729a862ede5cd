"""MountainCar (thesis §5.4): MountainCarContinuous-v0 with reward −1 per step, 500 steps."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from nopg_cli.tasks.base import KeyMap, PhasePlane, Policy, Task, register

FLAG_X = 0.45


class StepPenalty(gym.RewardWrapper):
    """Reward −1 per step, so the return counts the steps to the flag (thesis §5.4)."""

    def reward(self, reward: SupportsFloat) -> float:
        return -1.0


@register("mountaincar")
@dataclass(frozen=True)
class MountainCarTask(Task):
    """MountainCarContinuous-v0, reward −1 per step, ends at the flag, 500 steps."""

    name: str = "mountaincar"
    env_id: str = "MountainCarContinuous-v0"
    horizon: int = 500
    gamma: float = 0.99
    noise_std: float = 0.25
    eval_episodes: int = 20
    can_end: bool = True
    state_labels: tuple[str, ...] = ("x", "x_dot")
    keymap: KeyMap | None = KeyMap(
        bindings=(("left", (-1.0,)), ("right", (1.0,))),
        idle=(0.0,),
        help="<- / -> push left / right, no key: coast",
    )
    phase_plane: PhasePlane | None = PhasePlane(axes=(("x", -1.2, 0.6), ("x_dot", -0.07, 0.07)))

    def make_env(self, render_mode: str | None = None, horizon: int | None = None) -> gym.Env:
        return StepPenalty(super().make_env(render_mode, horizon))

    @property
    def metadata_kwargs(self) -> dict[str, Any]:
        return {**super().metadata_kwargs, "reward": "-1 per step"}

    def reset(self, env: gym.Env, rng: np.random.Generator) -> np.ndarray:
        # μ₀ of the thesis: x ~ U[-0.6, -0.4], at rest (also gymnasium's own reset).
        env.reset(seed=int(rng.integers(2**31)))
        return self.set_state(env, np.array([rng.uniform(-0.6, -0.4), 0.0]))

    def set_state(self, env: gym.Env, state: np.ndarray) -> np.ndarray:
        env.unwrapped.state = np.asarray(state, dtype=np.float64).copy()  # type: ignore[attr-defined]
        return np.asarray(env.unwrapped.state, dtype=np.float32).astype(np.float64)  # type: ignore[attr-defined]

    def start_at(self, env: gym.Env, rng: np.random.Generator, obs: np.ndarray) -> np.ndarray:
        env.reset(seed=int(rng.integers(2**31)))
        return self.set_state(env, obs)

    def success(self, terminated: bool, truncated: bool, length: int) -> bool | None:
        return bool(terminated)

    def scripted_policy(self, rng: np.random.Generator) -> Policy:
        return TimidPumper(rng)


class TimidPumper:
    """A deliberately suboptimal, human-like demonstrator with keyboard actions {−1, 0, +1}.

    Like a hesitant person, it notices that the car turned around only ``lag`` steps late,
    then holds the key in the new direction of motion for a short, varying while and lets the
    car coast for the rest of the swing. It builds momentum slowly: about 350 steps to the
    flag on average and roughly one episode in five never gets there in 500 steps, close to
    the thesis' human (≈434 steps, 2 of 10 failed); an optimal controller needs ≈100.
    """

    lag = 10
    push = 7

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.velocities: list[float] = []
        self.sign = -1
        self.left = 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self.velocities.append(float(obs[1]))
        seen = self.velocities[max(0, len(self.velocities) - 1 - self.lag)]
        s = 1 if seen > 1e-4 else (-1 if seen < -1e-4 else 0)
        if len(self.velocities) == 1 or (s != 0 and s != self.sign):
            self.sign = s or self.sign
            self.left = int(self.rng.integers(max(1, self.push - 6), self.push + 7))
        self.left -= 1
        return np.array([float(self.sign) if self.left >= 0 else 0.0])
