"""The 2-D LQR of thesis appendix B, with its closed-form return for gradient checks."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from nopg_cli.envs import LQR_ID
from nopg_cli.tasks.base import KeyMap, PhasePlane, Policy, Task, register

# The scripted behaviour's mean gain. Appendix B prints diag(0.7, −0.7), which is unstable
# with its matrices (ρ(A + BK) ≈ 1.27: recordings reached |x| ≈ 790); diag(−6, −3)
# stabilises them and is what the gradient benchmark and test record with.
K_INIT = np.diag([-6.0, -3.0])
X0 = np.array([1.0, 1.0])


@register("lqr")
@dataclass(frozen=True)
class LQRTask(Task):
    """2-D LQR of appendix B, x₀ = (1, 1), γ = 0.9, 30 steps."""

    name: str = "lqr"
    env_id: str = LQR_ID
    horizon: int = 30
    gamma: float = 0.9
    noise_std: float = 0.0
    eval_episodes: int = 1
    state_labels: tuple[str, ...] = ("x1", "x2")
    keymap: KeyMap | None = KeyMap(
        bindings=(
            ("left", (-1.0, 0.0)),
            ("right", (1.0, 0.0)),
            ("down", (0.0, -1.0)),
            ("up", (0.0, 1.0)),
        ),
        idle=(0.0, 0.0),
        help="<- / -> u1 = -1 / +1, down / up u2 = -1 / +1",
    )
    phase_plane: PhasePlane | None = PhasePlane(axes=(("x1", -2.0, 2.0), ("x2", -2.0, 2.0)))

    def set_state(self, env: gym.Env, state: np.ndarray) -> np.ndarray:
        obs = env.unwrapped.set_state(np.asarray(state, dtype=np.float64))  # type: ignore[attr-defined]
        return np.asarray(obs, dtype=np.float64)

    def start_at(self, env: gym.Env, rng: np.random.Generator, obs: np.ndarray) -> np.ndarray:
        env.reset(seed=int(rng.integers(2**31)))
        return self.set_state(env, obs)

    def scripted_policy(self, rng: np.random.Generator) -> Policy:
        """Appendix B's behaviour: per trajectory K = K_init + ε·𝟙𝟙ᵀ with ε ~ N(0, 1)."""
        gain = K_INIT + rng.normal() * np.ones((2, 2))
        return lambda obs: gain @ np.asarray(obs, dtype=np.float64)
