"""Pendulum (thesis §5.2–5.3): Pendulum-v1, its own reward, evaluated from the bottom."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from nopg_cli.tasks.base import KeyMap, PhasePlane, Policy, Task, register

MAX_SPEED = 8.0
MAX_TORQUE = 2.0


def angle_plane_to_obs(uv: np.ndarray) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    return np.stack([np.cos(uv[:, 0]), np.sin(uv[:, 0]), uv[:, 1]], axis=1)


def obs_to_angle_plane(obs: np.ndarray) -> np.ndarray:
    obs = np.asarray(obs, dtype=np.float64)
    return np.stack([np.arctan2(obs[:, 1], obs[:, 0]), obs[:, 2]], axis=1)


@register("pendulum")
@dataclass(frozen=True)
class PendulumTask(Task):
    """Pendulum-v1 swing-up, evaluated from the bottom for 500 steps."""

    name: str = "pendulum"
    env_id: str = "Pendulum-v1"
    horizon: int = 500
    gamma: float = 0.97
    noise_std: float = 0.5
    eval_episodes: int = 1
    state_labels: tuple[str, ...] = ("cos_theta", "sin_theta", "theta_dot")
    keymap: KeyMap | None = KeyMap(
        bindings=(("left", (-MAX_TORQUE,)), ("right", (MAX_TORQUE,))),
        idle=(0.0,),
        help="<- / -> torque -2 / +2, no key: 0",
    )
    phase_plane: PhasePlane | None = PhasePlane(
        axes=(("theta", -np.pi, np.pi), ("theta_dot", -MAX_SPEED, MAX_SPEED)),
        to_obs=angle_plane_to_obs,
        from_obs=obs_to_angle_plane,
    )
    success_return: float | None = -500.0
    # Random behaviour data (thesis §5.3): start upright at rest, torques from an even mixture
    # of N(−2, 0.75²) and N(+2, 0.75²), clipped; restart every 500 steps.
    random_reset_every: int | None = 500
    # Pendulum-v1 seen in a mirror: θ̈ = 15 sin θ + 3u is odd in (θ, u) and the reward even,
    # so (cos θ, sin θ, θ̇) → (cos θ, −sin θ, −θ̇) with the torque negated maps trajectories
    # onto trajectories (``nopg_cli.mirror``). And one 50-ms step moves θ by a fraction of
    # its bandwidth below |θ̇| ≈ 1, so the model steps twice as far (``nopg_cli.model_step``;
    # grid data, one step per episode, keep 1). Together, on random data (10 seeds,
    # benchmarks/notes/trust.md): 10³ samples swing up in 7 of 10 fits against 0 of 10,
    # 10⁴ in 4 against 5 — at twice the fit time. Neither alone did (1 of 5 each at 10³).
    mirror_signs: tuple[float, ...] | None = (1.0, -1.0, -1.0)
    model_step: int = 2

    # The evaluation protocol starts at the bottom at rest (θ = π, θ̇ = 0), deterministic,
    # so one episode says all; μ₀ for fit is that single state too.
    def reset_eval(self, env: gym.Env, rng: np.random.Generator) -> np.ndarray:
        env.reset(seed=int(rng.integers(2**31)))
        return self.set_state(env, np.array([np.pi, 0.0]))

    def set_state(self, env: gym.Env, state: np.ndarray) -> np.ndarray:
        env.unwrapped.state = np.asarray(state, dtype=np.float64).copy()  # type: ignore[attr-defined]
        return np.asarray(env.unwrapped._get_obs(), dtype=np.float64)  # type: ignore[attr-defined]

    def random_reset(self, env: gym.Env, rng: np.random.Generator) -> np.ndarray:
        env.reset(seed=int(rng.integers(2**31)))
        return self.set_state(env, np.zeros(2))

    def start_at(self, env: gym.Env, rng: np.random.Generator, obs: np.ndarray) -> np.ndarray:
        env.reset(seed=int(rng.integers(2**31)))
        cos, sin, speed = (float(v) for v in obs)
        return self.set_state(env, np.array([np.arctan2(sin, cos), speed]))

    def random_action(self, rng: np.random.Generator, obs: np.ndarray) -> np.ndarray:
        centre = MAX_TORQUE if rng.random() < 0.5 else -MAX_TORQUE
        return np.clip(rng.normal(centre, 0.75, size=1), -MAX_TORQUE, MAX_TORQUE)

    def grid_points(self, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Thesis Table C1: θ ∈ [−π, π] × θ̇ ∈ [−8, 8] × u ∈ [−2, 2], linearly spaced."""
        if len(shape) != 3:
            raise ValueError("the pendulum grid is THETAxTHETADOTxACTIONS, e.g. 20x20x2")
        th, thd, u = np.meshgrid(
            np.linspace(-np.pi, np.pi, shape[0]),
            np.linspace(-MAX_SPEED, MAX_SPEED, shape[1]),
            np.linspace(-MAX_TORQUE, MAX_TORQUE, shape[2]),
            indexing="ij",
        )
        return np.stack([th.ravel(), thd.ravel()], axis=1), u.reshape(-1, 1)

    def scripted_policy(self, rng: np.random.Generator) -> Policy:
        return _swing_up


def _swing_up(obs: np.ndarray) -> np.ndarray:
    """Energy pumping, then a PD catch near the top: a plain swing-up demonstrator."""
    th = float(np.arctan2(obs[1], obs[0]))
    thd = float(obs[2])
    if np.cos(th) > 0.85:
        u = -(12.0 * th + 2.5 * thd)
    else:
        # Pendulum-v1: θ̈ = 15 sin θ + 3u, so E = ½θ̇² + 15(cos θ − 1) is 0 upright at rest.
        energy = 0.5 * thd**2 + 15.0 * (np.cos(th) - 1.0)
        u = MAX_TORQUE * np.sign(thd * -energy) if abs(thd) > 1e-3 else MAX_TORQUE
    return np.array([np.clip(u, -MAX_TORQUE, MAX_TORQUE)])
