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
from scipy.spatial import cKDTree

from nopg_cli.demos import Demos

# An image within this distance (max-norm, relative to the data's largest magnitude) of a
# recorded transition is that transition: files hold float32, and a grid that is
# symmetric on paper (np.linspace(-π, π, N)) is symmetric only to a few ulps.
SAME_TOL = 1e-5


def mirrored(demos: Demos, signs: tuple[float, ...]) -> Demos:
    """``demos`` followed by their mirror images as new episodes: observations and next
    observations times ``signs`` (dS,), actions negated, rewards and ends unchanged.

    An image episode whose every transition is already in the data (the mirror of a
    symmetric grid is the grid) is left out: a duplicate would count twice in every kernel
    sum and in cross-validation, changing the model without adding anything. With no image
    left, ``demos`` itself comes back.
    """
    if demos.n == 0:
        return demos
    s = np.asarray(signs, dtype=np.float64)
    img_obs, img_next = demos.observations * s, demos.next_observations * s
    keep = _new_image_episodes(demos, img_obs, -demos.actions, img_next)
    if not keep.any():
        return demos
    offset = int(demos.episode.max()) + 1
    # Episodes count up in steps of 1, so the kept images are renumbered.
    _, renumbered = np.unique(demos.episode[keep], return_inverse=True)

    def both(x: np.ndarray, image: np.ndarray) -> np.ndarray:
        return np.concatenate([x, image[keep]])

    return Demos(
        observations=both(demos.observations, img_obs),
        actions=both(demos.actions, -demos.actions),
        rewards=both(demos.rewards, demos.rewards),
        next_observations=both(demos.next_observations, img_next),
        terminated=both(demos.terminated, demos.terminated),
        truncated=both(demos.truncated, demos.truncated),
        episode=np.concatenate([demos.episode, renumbered.astype(np.int64) + offset]),
        metadata={**demos.metadata, "mirrored": True},
        files=demos.files,
    )


def _new_image_episodes(
    demos: Demos, img_obs: np.ndarray, img_actions: np.ndarray, img_next: np.ndarray
) -> np.ndarray:
    """(n,) bool: the transition's image belongs to an episode with at least one image
    that no recorded transition matches (within ``SAME_TOL``); ``demos`` not empty."""
    data = np.hstack([demos.observations, demos.actions, demos.next_observations])
    images = np.hstack([img_obs, img_actions, img_next])
    tol = SAME_TOL * max(1.0, float(np.abs(data).max()))
    dist, _ = cKDTree(data).query(images, k=1, p=np.inf, distance_upper_bound=tol, workers=1)
    new = ~np.isfinite(dist)
    new_episode = np.zeros(int(demos.episode.max()) + 1, dtype=bool)
    np.logical_or.at(new_episode, demos.episode, new)
    return new_episode[demos.episode]
