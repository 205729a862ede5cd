"""Top-k sparsification of P̂'s rows and the automatic choice of k* (thesis Eq. 51)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from nopg_cli.nopg.threads import by_halves


def top_positions(scores: Tensor, k: int, selection: Selection | None = None) -> Tensor:
    """(m, k) positions of each row's ``k`` largest scores (m, K), in no particular order.

    Not differentiable (a selection). On the CPU numpy's introselect is 2–3× faster than
    ``torch.topk`` for the k ≈ K/2…K these rows keep (10⁵ × 128: 72 ms against 190 ms), and
    it runs on two threads, half the rows each (35 ms). ``selection``: the fit's
    ``Selection``, which reuses the previous update's choice in the rows where it is still
    the top k (the same set: only the order of a row's entries can differ).
    """
    K = scores.shape[1]
    if k >= K:
        return torch.arange(K, device=scores.device).expand(scores.shape[0], K)
    if scores.device.type != "cpu":
        return torch.topk(scores.detach(), k, dim=1, sorted=False).indices
    if selection is not None:
        return selection.top(scores.detach(), k)
    return partition(scores.detach(), k)[:, K - k :]


def partition(scores: Tensor, k: int) -> Tensor:
    """(m, K) positions per row, the K − k smallest scores first and the k largest last.
    CPU only."""
    K = scores.shape[1]

    def split(rows: np.ndarray) -> np.ndarray:
        return np.argpartition(rows, K - k, axis=1)

    part = by_halves(split, scores.numpy())  # stacking the halves makes it contiguous
    return torch.from_numpy(np.ascontiguousarray(part)).to(torch.int64)


class Selection:
    """The fit's top-k choice per row, carried from one update to the next: the policy moves
    a little per update, and 8 in 10 rows keep their top-k set (pendulum, 10⁴ random
    samples), so only the others are partitioned again. A row keeps its previous choice
    iff its smallest kept score is ≥ its largest dropped one, so the set is always the top
    k (ties aside) and only the order of the entries within a row depends on the history."""

    def __init__(self) -> None:
        self.part: Tensor | None = None  # (m, K): dropped positions first, kept last
        self.k = 0

    def top(self, scores: Tensor, k: int) -> Tensor:
        m, K = scores.shape
        part = self.part
        if part is None or part.shape != (m, K) or self.k != k:
            part = partition(scores, k)
        else:
            kept_min = torch.gather(scores, 1, part[:, K - k :]).amin(1)
            dropped_max = torch.gather(scores, 1, part[:, : K - k]).amax(1)
            # NaN scores compare False either way: such rows are partitioned again too.
            stale = torch.nonzero(~(dropped_max <= kept_min)).squeeze(1)
            if len(stale):
                part = part.clone()
                part[stale] = partition(scores[stale], k)
        self.part, self.k = part, k
        return part[:, K - k :]


def renormalised_top(
    eps: Tensor, k: int, selection: Selection | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Each row's ``k`` largest weights renormalised to sum to 1: values (m, k), their
    positions (m, k) and the mass they kept before renormalising (m,); eps: (m, K).

    A row of zeros stays zero. Differentiable in ``eps`` (the selection itself is not).
    ``selection``: as in ``top_positions``.
    """
    pos = top_positions(eps, min(k, eps.shape[1]), selection)
    kept = torch.gather(eps, 1, pos)
    mass = kept.sum(dim=1)
    return kept / mass.clamp_min(torch.finfo(kept.dtype).tiny).unsqueeze(1), pos, mass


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
