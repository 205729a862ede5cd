"""Gaussian product kernels and the basis functions ε (thesis Eq. 34, 46), in log space.

Bandwidths ``h`` are per-dimension standard deviations of diagonal Gaussians. Every kernel
value is kept as a logarithm and normalised with log-sum-exp, so a tiny bandwidth only
makes the weights sharper — it never underflows to 0/0.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def log_gauss(diff: Tensor, h: Tensor) -> Tensor:
    """log N(diff; 0, diag(h²)) of a product Gaussian.

    diff: (..., d) differences; h: (d,) bandwidths > 0. Returns (...).
    """
    d = diff.shape[-1]
    z = diff / h
    return -0.5 * (z * z).sum(-1) - torch.log(h).sum() - 0.5 * d * math.log(2 * math.pi)


def log_epsilon(log_psi: Tensor, nbr_actions: Tensor, actions: Tensor, h_a: Tensor) -> Tensor:
    """Log basis weights log ε_j(s) over each query's candidate samples, one per action draw.

    For query state s with candidates j (its state-kernel neighbours) and action a:
    ε_j(s, a) = ψ_j(s) φ_j(a) / Σ_l ψ_l(s) φ_l(a), normalised over the candidates.

    log_psi: (m, K) log ψ_j(s) of each query's K candidates;
    nbr_actions: (m, K, dA) the candidates' actions a_j;
    actions: (m, Z, dA) Z action draws per query (Z = 1 and a = π(s) for NOPG-D);
    h_a: (dA,). Returns (m, Z, K), each (m, z) row summing to 1 in probability space.
    """
    log_phi = log_gauss(actions.unsqueeze(2) - nbr_actions.unsqueeze(1), h_a)  # (m, Z, K)
    logits = log_psi.unsqueeze(1) + log_phi
    return logits - torch.logsumexp(logits, dim=-1, keepdim=True)


def epsilon(log_psi: Tensor, nbr_actions: Tensor, actions: Tensor, h_a: Tensor) -> Tensor:
    """ε_j(s) of Eq. 34 (Z = 1) or its Monte-Carlo estimate Eq. 46 (mean over Z draws).

    Shapes as ``log_epsilon``; returns (m, K) rows summing to 1.
    """
    return log_epsilon(log_psi, nbr_actions, actions, h_a).exp().mean(dim=1)


def action_logits(log_psi: Tensor, nbr_actions: Tensor, act: Tensor, h: Tensor) -> Tensor:
    """ℓ_zj = log ψⱼ(s) − ½‖(aⱼ − a_z)/h‖² for Z action draws per query, (m, Z, K).

    log_psi: (m, K); nbr_actions: (m, K, dA) the candidates' aⱼ; act: (m, Z, dA); h: (dA,).
    The Gaussian's normalising constant is left out: it is the same for every j. One fused
    multiply-add per action dimension.
    """
    logits = log_psi.unsqueeze(1)
    for d in range(act.shape[2]):
        z = nbr_actions[:, :, d].unsqueeze(1) - act[:, :, d].unsqueeze(2)
        logits = torch.addcmul(logits, z, z, value=-0.5 / float(h[d]) ** 2)
    return logits
