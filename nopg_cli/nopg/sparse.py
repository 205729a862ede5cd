"""Top-k sparsification of P̂'s rows and the automatic choice of k* (thesis Eq. 51)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from nopg_cli.nopg.threads import by_halves


def top_positions(scores: Tensor, k: int) -> Tensor:
    """(m, k) positions of each row's ``k`` largest scores (m, K), in no particular order.

    Not differentiable (a selection). On the CPU numpy's introselect is 2–3× faster than
    ``torch.topk`` for the k ≈ K/2…K these rows keep (10⁵ × 128: 72 ms against 190 ms), and
    it runs on two threads, half the rows each (35 ms).
    """
    K = scores.shape[1]
    if k >= K:
        return torch.arange(K, device=scores.device).expand(scores.shape[0], K)
    if scores.device.type != "cpu":
        return torch.topk(scores.detach(), k, dim=1, sorted=False).indices

    def top(rows: np.ndarray) -> np.ndarray:
        return np.argpartition(rows, K - k, axis=1)[:, K - k :]

    pos = by_halves(top, scores.detach().numpy())  # stacking the halves makes it contiguous
    return torch.from_numpy(np.ascontiguousarray(pos)).to(torch.int64)


def renormalised_top(eps: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
    """Each row's ``k`` largest weights renormalised to sum to 1: values (m, k), their
    positions (m, k) and the mass they kept before renormalising (m,); eps: (m, K).

    A row of zeros stays zero. Differentiable in ``eps`` (the selection itself is not).
    """
    pos = top_positions(eps, min(k, eps.shape[1]))
    kept = torch.gather(eps, 1, pos)
    mass = kept.sum(dim=1)
    return kept / mass.clamp_min(torch.finfo(kept.dtype).tiny).unsqueeze(1), pos, mass


def top_k(eps: Tensor, idx: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Keep the ``k`` largest weights of each row and renormalise them to sum to 1.

    eps: (m, K) row weights; idx: (m, K) their sample indices. Returns values (m, k) and
    column indices (m, k). Differentiable in ``eps`` (the selection itself is not).
    """
    vals, pos, _ = renormalised_top(eps, k)
    return vals, torch.gather(idx, 1, pos)


def mean_kl_per_k(eps: Tensor) -> Tensor:
    """Mean over rows of KL(P̂ᵢ^sparse(k) ‖ P̂ᵢ) for every k = 1..K, shape (K,).

    The thesis writes KL(P̂ᵢ ‖ P̂ᵢ^sparse), which is infinite whenever a dropped entry is
    non-zero; the reverse direction is finite and equals −log(mass kept by the top k), so it
    is what we threshold.
    """
    eps = eps[eps.sum(dim=1) > 0]  # terminal rows are all zero: nothing to truncate
    if not len(eps):
        return torch.zeros(1, dtype=torch.float64)
    sorted_eps = torch.sort(eps, dim=1, descending=True).values
    kept = torch.cumsum(sorted_eps, dim=1) / sorted_eps.sum(dim=1, keepdim=True)
    return -torch.log(kept.clamp_min(torch.finfo(eps.dtype).tiny)).mean(dim=0)


def choose_k(eps: Tensor, delta: float) -> int:
    """k* = the smallest k whose mean per-row KL is ≤ ``delta`` (Eq. 51). eps: (m, K)."""
    kl = mean_kl_per_k(eps)
    ok = torch.nonzero(kl <= delta)
    return min(int(ok[0, 0]) + 1 if len(ok) else int(eps.shape[1]), int(eps.shape[1]))
