"""Top-k sparsification of P̂'s rows and the automatic choice of k* (thesis Eq. 51)."""

from __future__ import annotations

import torch
from torch import Tensor


def top_positions(scores: Tensor, k: int, selection: Selection | None = None) -> Tensor:
    """(m, k) positions of each row's ``k`` largest scores (m, K), in no particular order.

    Not differentiable (a selection); a NaN counts as the largest score, so the row's
    values show it. ``selection``: the fit's ``Selection``, which reuses the previous
    update's choice in the rows where it is still the top k (the same set: only the order
    of a row's entries can differ).
    """
    K = scores.shape[1]
    if k >= K:
        return torch.arange(K, device=scores.device).expand(scores.shape[0], K)
    if selection is not None and scores.device.type == "cpu":  # as measured: CPU fits only
        return selection.top(scores.detach(), k)
    return fresh_top(scores.detach(), k)


def fresh_top(scores: Tensor, k: int) -> Tensor:
    """(m, k) positions of each row's k largest of its K scores, chosen anew.

    torch's top-k, on torch's own threads. On random scores alone numpy's introselect on two
    threads (half the rows each) is about as fast (4 500 × 128, k = 91: 3.2 ms against 3.8),
    but inside a fit, right after torch's work, it was 3× slower: 10⁴ pendulum rows, the
    rows each update chooses again, 4.5 against 1.5 ms (NOPG-D, ~2 900 rows) and 6.2
    against 2.4 ms (NOPG-S, ~4 450). Why was not pinned down; torch's OpenMP threads still
    spinning on the second core is the likely suspect.
    """
    return torch.topk(scores, k, dim=1, sorted=False).indices


class Selection:
    """The fit's top-k choice per row, carried from one update to the next: the policy moves
    a little per update, and 8 in 10 rows keep their top-k set (pendulum, 10⁴ random
    samples), so only the others are chosen again. A row keeps its previous choice iff
    exactly K − k of its scores lie below its smallest kept one, so the set is always the
    top k and only the order of the entries within a row depends on the history. A NaN
    anywhere in the row, or a tie at the boundary, sends it to a fresh choice: ties are
    rows of zeros (NOPG-S's terminal rows, weights underflowed in float32), few enough that
    choosing them again is cheaper than a second, tie-aware test of every row that fails
    this one (10⁴ pendulum rows, NOPG-S: 5.3 against 6.5 ms per selection).

    The positions ``top`` returns are the selection's own (m, k) array, which the next call
    rewrites in place (a fresh 10⁵ × 124 copy each update cost ~40 ms, most of it page
    faults): a caller uses them before the next update.
    """

    def __init__(self) -> None:
        self.kept: Tensor | None = None  # (m, k) positions

    def top(self, scores: Tensor, k: int) -> Tensor:
        m, K = scores.shape
        kept = self.kept
        if kept is None or kept.shape != (m, k):
            kept = fresh_top(scores, k)
        else:
            # One comparison pass instead of keeping and gathering the dropped positions
            # (whose complement costs more to build than the pass): NaN compares False, so a
            # NaN among the kept (their minimum is NaN) or the dropped scores leaves fewer
            # than K − k below. An int32 count: summing the booleans into int64 took 2×.
            kept_min = torch.gather(scores, 1, kept).amin(1, keepdim=True)
            below = (scores < kept_min).sum(1, dtype=torch.int32)
            stale = torch.nonzero(below != K - k).squeeze(1)
            if len(stale):
                kept.index_copy_(0, stale, fresh_top(scores[stale], k))
        self.kept = kept
        return kept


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
