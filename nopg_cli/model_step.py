"""The model's time step: k consecutive environment steps fitted as one transition.

NOPG's P̂ moves a next state s'ᵢ to the data transitions j whose sⱼ lie within a state
bandwidth of it and continues from their s'ⱼ. Each such hop adds an error of about one
bandwidth, so where one environment step moves the state by much less than a bandwidth,
the model's drift is that noise, not the dynamics: on random cart-pole data at 500 Hz a
step moves θ by 0.001 rad, its bandwidth is 0.007, and the model's predicted one-step
change of θ under a PD controller correlates 0.5 with the true one (error 2× the signal) —
P̂ cannot see the pole fall, and Ĵ rates every policy at its 1/(1 − γ) ceiling
(``benchmarks/results/trust.md``).

Fitting k steps as one transition makes each hop carry k steps of motion: transition t
becomes (s_t, mean of a_t … a_{t+k−1}, Σᵢ γⁱ r_{t+i}, s'_{t+k−1}) with discount γᵏ, one per
start t (windows overlap, so n barely shrinks). Ĵ then estimates the same discounted
return, for a policy that holds its action for k steps; the fitted policy still acts at
every step.
"""

from __future__ import annotations

import numpy as np

from nopg_cli.demos import Demos, continues
from nopg_cli.errors import NopgError


def chains(demos: Demos) -> np.ndarray:
    """(n,) bool: transition t continues into t + 1 (same episode, not ended there, and
    ``next_observations[t]`` equals ``observations[t + 1]`` within the tolerance the loader
    accepts for files written in float32, ``demos.continues``); False for the last."""
    out = np.zeros(demos.n, dtype=bool)
    if demos.n > 1:
        out[:-1] = (
            (demos.episode[:-1] == demos.episode[1:])
            & ~demos.terminated[:-1]
            & ~demos.truncated[:-1]
            & continues(demos)
        )
    return out


def chain_runs(demos: Demos) -> np.ndarray:
    """(n,) i8: how many transitions from t on are chained (t, t + 1, … each continuing)."""
    link = chains(demos)
    run = np.ones(demos.n, dtype=np.int64)
    for t in range(demos.n - 2, -1, -1):
        if link[t]:
            run[t] = run[t + 1] + 1
    return run


def windows(demos: Demos, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(span, last, keep), each (n,): the length of the window from t (≤ k), its last
    transition, and whether ``coarsen`` keeps it — a full chain of k, or a shorter one that
    a terminal state ends."""
    span = np.minimum(chain_runs(demos), k)
    last = np.arange(demos.n) + span - 1
    return span, last, (span == k) | demos.terminated[last]


def window_share(demos: Demos, k: int) -> float:
    """The share of transitions that start a ``k``-step window ``coarsen`` keeps."""
    return float(np.mean(windows(demos, k)[2])) if demos.n else 0.0


def task_step(demos: Demos, k: int) -> int:
    """The task's model step where the data have the episodes for it, else 1: where fewer
    than half the transitions start a k-step window (a uniform grid records one step per
    episode) coarsening would drop most of the data. An explicit ``--model-step`` is not
    second-guessed; ``coarsen`` refuses data that cannot take it."""
    return k if k == 1 or window_share(demos, k) >= 0.5 else 1


def coarsen(demos: Demos, k: int, gamma: float) -> Demos:
    """Transitions of ``k`` environment steps, one starting at each t that has them.

    A window runs over k chained transitions (``chains``), or fewer where a terminal one
    ends it (after a terminal state the return is 0, so a shorter window is exact). Windows
    that a cut — truncation, the end of the data, a break in the chain — leaves shorter are
    dropped: their sum would be discounted as if k steps had passed. k = 1 returns
    ``demos`` itself. Raises ``NopgError`` when fewer than 2 windows remain or none spans
    k steps.
    """
    if k < 1:
        raise NopgError(f"model step must be ≥ 1, not {k}")
    if k == 1:
        return demos
    n = demos.n
    span, last, keep = windows(demos, k)
    full = span == k
    starts = np.flatnonzero(keep)
    # Without a full window every transition would run to its episode's end: no dynamics.
    if len(starts) < 2 or not full.any():
        raise NopgError(
            f"--model-step {k} needs episodes of at least {k} chained steps; these data give "
            f"{len(starts)} window(s), {int(full.sum())} of them {k} steps long (fit with a "
            "smaller --model-step)",
            ", ".join(demos.files) or None,
        )
    offsets = np.arange(k)
    idx = np.minimum(starts[:, None] + offsets, n - 1)  # (m, k)
    inside = offsets[None, :] < span[starts, None]  # (m, k)
    weights = inside.astype(np.float64)
    actions = (demos.actions[idx] * weights[:, :, None]).sum(1) / weights.sum(1, keepdims=True)
    rewards = (demos.rewards[idx] * (gamma**offsets) * weights).sum(1)
    ends = last[starts]
    metadata = {**demos.metadata, "model_step": k}
    return Demos(
        observations=demos.observations[starts],
        actions=actions,
        rewards=rewards,
        next_observations=demos.next_observations[ends],
        terminated=demos.terminated[ends].copy(),
        truncated=np.zeros(len(starts), dtype=bool),
        episode=demos.episode[starts].copy(),
        metadata=metadata,
        files=demos.files,
    )
