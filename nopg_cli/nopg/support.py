"""Where the data end: a support measure for (state, action) pairs and the pessimistic leak.

Eq. 34's rows are normalised over the data's neighbours, so a policy that acts where nobody
acted is modelled as if it moved like the nearest demonstration — Ĵ is optimistic exactly
where the data say nothing (a stalled mountain car, a pole driven out of the recorded
states). Following MOReL's unknown-state-action detector and HALT state (Kidambi et al.
2020) with a kernel density as the detector, each row of P̂ gives the part of its mass that
the data do not support to an absorbing state whose value is pessimistic:

    P̂′ᵢ = (1 − λᵢ) P̂ᵢ,   r′ᵢ = rᵢ + γ λᵢ V_halt,   λᵢ = β · u(s′ᵢ, π(s′ᵢ)).

The support of (s, a) is the joint kernel density d(s, a) = (1/n) Σⱼ ψⱼ(s) φⱼ(a) with the
*support* action bandwidth: the cross-validated one, before the widening that ``bandwidth``
applies for the gradient's sake (a kernel wide enough to move the policy is too wide to
tell demonstrated actions from new ones). ``u`` ramps linearly in log d from 0, at the log
density ``log_tau`` — ``ratio`` × the median leave-one-out density of the data's own
(sⱼ, aⱼ) — to 1, ``width`` nats lower. β ∈ [0, 1] is ``--pessimism``; β = 0 is Eq. 34.

The leak keeps the model linear in q, so q = (I − γP̂′)⁻¹r′ and μ = (I − γP̂′)⁻ᵀε₀′ are
solved as before, and its gradient has a closed form: ∂λᵢ/∂a = −(β/width) ∂log d/∂a on the
ramp, with ∂log d/∂a = Σⱼ wⱼ (aⱼ − a)/h² (w: the support kernel's softmax over the row);
``objective.row_leak`` computes both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from nopg_cli.nopg.kernels import action_logits

SUPPORT_RATIO = 0.05  # leaking starts below 1/20 of the data's median density …
SUPPORT_WIDTH = math.log(20.0)  # … and is complete 20× lower still


@dataclass(frozen=True)
class Support:
    """The support measure's settings, fixed by the data.

    h (dA,) the support kernel's action bandwidths; log_tau the log density where leaking
    starts; width the ramp's length in nats; beta the pessimism β; halt_value V_halt.
    """

    h: Tensor
    log_tau: float
    width: float
    beta: float
    halt_value: float
    log_tau_start: float = 0.0  # the same for ``conditional`` densities, used at the start
    best_value: float = 0.0  # ``best_value``: with halt_value, the span of returns allowed

    @property
    def span(self) -> float:
        """|best − worst| of the returns the data allow: the scale of Ĵ's tolerances."""
        return abs(self.best_value - self.halt_value)

    def to(self, device=None, dtype: torch.dtype | None = None) -> Support:
        return replace(self, h=self.h.to(device=device, dtype=dtype or self.h.dtype))

    def at_start(self) -> Support:
        """The measure for the start's decisions: conditional on the state (below)."""
        return replace(self, log_tau=self.log_tau_start)


def log_density(log_psi: Tensor, nbr_actions: Tensor, act: Tensor, h: Tensor) -> Tensor:
    """log Σⱼ ψⱼ(s) exp(−½‖(aⱼ − a)/h‖²) over each query's K candidates, (m, Z).

    The density up to constants that are the same for every query (1/n and the action
    kernel's normalisation), so only differences of it mean anything: ``log_tau`` is made
    with this same function. log_psi: (m, K); nbr_actions: (m, K, dA); act: (m, Z, dA).
    """
    return torch.logsumexp(action_logits(log_psi, nbr_actions, act, h), dim=2)


def conditional(log_d: Tensor, log_psi: Tensor) -> Tensor:
    """``log_density`` (m, Z) less the state part log Σⱼ ψⱼ(s): how likely the action is
    among the actions the data took near s, however far s is from the data. The start's
    decisions are judged by it: μ₀'s states come from the task, not from the policy, so
    data that start elsewhere must not make every start leak (two noise-free mountaincar
    demonstrations start at two points; μ₀ spans x ∈ [−0.6, −0.4]). log_psi: (m, K)."""
    return log_d - torch.logsumexp(log_psi, dim=1, keepdim=True)


def unsupported(sup: Support, log_d: Tensor) -> Tensor:
    """u ∈ [0, 1] of each log density (any shape): 0 where the data support the pair."""
    return ((sup.log_tau - log_d) / sup.width).clamp(0.0, 1.0)


def reference_log_tau(
    self_log_psi: Tensor, self_nbr_actions: Tensor, actions: Tensor, h: Tensor, ratio: float
) -> tuple[float, float]:
    """log τ: log(``ratio``) + the median leave-one-out ``log_density`` of the data's own
    (sⱼ, aⱼ), and the same for its ``conditional``. self_log_psi (n, K) and
    self_nbr_actions (n, K, dA): each sample's state neighbours *without itself*; actions
    (n, dA)."""
    log_d = log_density(self_log_psi, self_nbr_actions, actions.unsqueeze(1), h)
    cond = conditional(log_d, self_log_psi)
    return (
        float(torch.median(log_d)) + math.log(ratio),
        float(torch.median(cond)) + math.log(ratio),
    )


def halt_value(
    rewards: np.ndarray, terminated: np.ndarray, episodes: list[slice], gamma: float, can_end: bool
) -> float:
    """V_halt: the worst discounted return-to-go the data show, or 0 — an episode that ends,
    with nothing more to earn — where that is worse (rewards > 0) and the task or the data
    have episodes that end.

    Returns-to-go run backwards through each episode from its last reward, held forever
    where the episode was cut rather than ended (so −1 a step gives −1/(1 − γ) = −100).
    Not r_min/(1 − γ): one extreme reward — the appendix-B LQR's −355 at its widest start
    — would make every leak cost 10× the worst return any demonstration had, and its
    gradient would swamp the model's own. rewards, terminated: (n,); episodes: their slices.
    """
    worst = np.inf
    for sl in episodes:
        r, ended = rewards[sl], bool(terminated[sl][-1])
        g = float(r[-1]) if ended else float(r[-1]) / (1.0 - gamma)
        worst = min(worst, g)
        for x in r[-2::-1]:
            g = float(x) + gamma * g
            worst = min(worst, g)
    if not np.isfinite(worst):
        worst = float(np.min(rewards)) / (1.0 - gamma)
    return min(float(worst), 0.0) if can_end else float(worst)


def best_value(rewards: np.ndarray, gamma: float, can_end: bool) -> float:
    """The best return the data allow: r_max/(1 − γ), or 0 where episodes end and that is
    better; with ``halt_value`` it spans the scale on which ``fit`` and ``eval`` judge Ĵ."""
    best = float(np.max(rewards)) / (1.0 - gamma)
    return max(best, 0.0) if can_end else best


def action_floor(actions: np.ndarray, span: np.ndarray, max_levels: int = 12) -> np.ndarray:
    """(dA,) the smallest action bandwidth that lets the kernel interpolate keyboard-style
    actions: ¼ of the widest gap between a dimension's distinct action levels when it has
    at most ``max_levels`` of them (values within 1 % of ``span`` are one level), else 0.

    Cross-validation drives h → 0 on a few exact values (three arrow-key actions: h = 0.008
    on [−1, 1]), where ε is a nearest-action switch with no gradient and every policy gets
    the same Ĵ. actions: (n, dA); span: (dA,) the task's action range (non-finite: the
    data's).
    """
    out = np.zeros(actions.shape[1])
    for d in range(actions.shape[1]):
        col = np.sort(actions[:, d])
        s = span[d] if np.isfinite(span[d]) and span[d] > 0 else float(np.ptp(col))
        if s <= 0 or len(col) < 2:
            continue
        breaks = np.flatnonzero(np.diff(col) > 0.01 * s)
        if len(breaks) + 1 > max_levels or not len(breaks):
            continue
        levels = [g.mean() for g in np.split(col, breaks + 1)]
        out[d] = 0.25 * float(np.max(np.diff(levels)))
    return out
