"""Cart-pole stabilisation (thesis §5.3) on our Quanser-like env, evaluated for 10⁴ steps."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from nopg_cli.envs import CARTPOLE_ID
from nopg_cli.tasks.base import KeyMap, PhasePlane, Policy, Task, register

FALL_ANGLE = 0.25


def _theta_plane_to_obs(uv: np.ndarray) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    return np.stack([uv[:, 0], np.zeros(len(uv)), uv[:, 1]], axis=1)


def _obs_to_theta_plane(obs: np.ndarray) -> np.ndarray:
    return np.asarray(obs, dtype=np.float64)[:, [0, 2]]


@register("cartpole")
@dataclass(frozen=True)
class CartPoleTask(Task):
    """Continuous cart-pole stabilisation (voltage in [−24, 24] V), 10⁴ steps."""

    name: str = "cartpole"
    env_id: str = CARTPOLE_ID
    horizon: int = 10_000
    gamma: float = 0.99
    noise_std: float = 1.0
    eval_episodes: int = 5
    can_end: bool = True
    # At 500 Hz a step moves θ by ~0.1 of its bandwidth and the model's drift is kernel noise;
    # with 20 steps (40 ms) per transition it sees the pole fall (``nopg_cli.model_step``).
    model_step: int = 20
    # (θ, ẋ, θ̇, V) → −(θ, ẋ, θ̇, V) maps the dynamics and cos θ onto themselves; random
    # data often fall to one side only (seed 4 of 10³ samples: θ ≤ 0.008 throughout).
    mirror_signs: tuple[float, ...] | None = (-1.0, -1.0, -1.0)
    state_labels: tuple[str, ...] = ("theta", "x_dot", "theta_dot")
    keymap: KeyMap | None = KeyMap(
        bindings=(("left", (-6.0,)), ("right", (6.0,))),
        idle=(0.0,),
        help="<- / -> motor -6 V / +6 V, no key: 0 V",
    )
    phase_plane: PhasePlane | None = PhasePlane(
        axes=(("theta", -FALL_ANGLE, FALL_ANGLE), ("theta_dot", -2.0, 2.0)),
        to_obs=_theta_plane_to_obs,
        from_obs=_obs_to_theta_plane,
    )

    def set_state(self, env: gym.Env, state: np.ndarray) -> np.ndarray:
        obs = env.unwrapped.set_state(np.asarray(state, dtype=np.float64))  # type: ignore[attr-defined]
        return np.asarray(obs, dtype=np.float64)

    def start_at(self, env: gym.Env, rng: np.random.Generator, obs: np.ndarray) -> np.ndarray:
        # The cart's position is neither observed nor limited (the thesis drops the track).
        env.reset(seed=int(rng.integers(2**31)))
        theta, x_dot, theta_dot = (float(v) for v in obs)
        return self.set_state(env, np.array([0.0, theta, x_dot, theta_dot]))

    def success(self, terminated: bool, truncated: bool, length: int) -> bool | None:
        return not terminated

    # Random behaviour data (thesis §5.3): from near upright, voltages uniform in [−5, 5].
    def random_action(self, rng: np.random.Generator, obs: np.ndarray) -> np.ndarray:
        return rng.uniform(-5.0, 5.0, size=1)

    def scripted_policy(self, rng: np.random.Generator) -> Policy:
        return _balance


def _balance(obs: np.ndarray) -> np.ndarray:
    """A hand-tuned PD balance controller on (θ, θ̇) with a little cart-speed damping."""
    theta, x_dot, theta_dot = (float(v) for v in obs)
    u = 60.0 * theta + 6.0 * theta_dot + 1.0 * x_dot
    return np.array([np.clip(u, -24.0, 24.0)])
