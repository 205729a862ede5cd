"""Mirror images of transitions, for tasks whose dynamics and reward have a sign symmetry.

A cart-pole is the same system seen from behind: (θ, ẋ, θ̇) → (−θ, −ẋ, −θ̇) with the voltage
negated maps every trajectory onto another one with the same rewards. Random data show this
rarely: 10³ random samples hold three or four falls, and for some seeds all of them fall to
the same side (seed 4: θ ≤ 0.008 in every sample), so the model knows nothing of the other
half of the state space, and a policy that drifts there falls unseen. Adding each
transition's mirror image gives the model both halves from the same data.
"""

from __future__ import annotations

import numpy as np

from nopg_cli.demos import Demos


def mirrored(demos: Demos, signs: tuple[float, ...]) -> Demos:
    """``demos`` followed by their mirror images as new episodes: observations and next
    observations times ``signs`` (dS,), actions negated, rewards and ends unchanged."""
    s = np.asarray(signs, dtype=np.float64)
    offset = int(demos.episode.max()) + 1 if demos.n else 0

    def both(x: np.ndarray, image: np.ndarray) -> np.ndarray:
        return np.concatenate([x, image])

    return Demos(
        observations=both(demos.observations, demos.observations * s),
        actions=both(demos.actions, -demos.actions),
        rewards=both(demos.rewards, demos.rewards),
        next_observations=both(demos.next_observations, demos.next_observations * s),
        terminated=both(demos.terminated, demos.terminated),
        truncated=both(demos.truncated, demos.truncated),
        episode=both(demos.episode, demos.episode + offset),
        metadata={**demos.metadata, "mirrored": True},
        files=demos.files,
    )
