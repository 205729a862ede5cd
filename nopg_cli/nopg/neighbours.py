"""State-kernel neighbourhoods, found once: ψ does not depend on the policy parameters.

Each query state (a next state s'_i, or a draw from μ₀) keeps its K samples with the
largest state kernel ψ_j — the K nearest in bandwidth-scaled coordinates — found with a
KD-tree in O(n log n), never as an n×n matrix.

Truncation bound. Row i of P̂ should be normalised over all n samples; we normalise over the
K candidates N_i. Every sample outside N_i has ψ_j(s) ≤ ψ_(K)(s), the K-th largest, and
φ_j ≤ φ_max = (2π)^(−dA/2) / Π h_a, so the probability mass the full row would put outside
N_i is at most  β_i = (n − K) ψ_(K) φ_max / Σ_{j∈N_i} ψ_j φ_j(π(s)).  ``truncation_bound``
evaluates β for the current policy; fit stores its mean and median at the initial and final
policy in the policy file (``truncation_bound``), where a large value says: raise
``--candidates``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from nopg_cli.nopg.kernels import log_gauss


@dataclass(frozen=True)
class Neighbours:
    """Candidate samples of m query states: ``idx`` (m, K) int64 and ``log_psi`` (m, K)."""

    idx: Tensor
    log_psi: Tensor

    @property
    def k(self) -> int:
        return int(self.idx.shape[1])


def state_neighbours(
    data_states: np.ndarray,
    queries: np.ndarray,
    h_s: np.ndarray,
    k: int,
    dtype=torch.float64,
    workers: int = -1,
) -> Neighbours:
    """The ``k`` largest-ψ samples of each query.

    data_states: (n, dS) the s_j; queries: (m, dS); h_s: (dS,) state bandwidths. workers:
    the KD-tree's query threads (-1: every core). scipy runs them as Python threads that a
    Ctrl+C in the main thread abandons mid-query: callers that are interrupted while they
    go on (the recorder's guide) pass 1.
    """
    n = data_states.shape[0]
    k = int(min(max(k, 1), n))
    tree = cKDTree(data_states / h_s)
    _, idx = tree.query(queries / h_s, k=k, workers=workers)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(queries), k)
    diff = torch.as_tensor(queries[:, None, :] - data_states[idx], dtype=dtype)
    log_psi = log_gauss(diff, torch.as_tensor(h_s, dtype=dtype))
    return Neighbours(idx=torch.as_tensor(idx), log_psi=log_psi)


def truncation_bound(nb: Neighbours, nbr_log_phi_sum: Tensor, n: int, h_a: Tensor) -> Tensor:
    """β_i of the module docstring, (m,): an upper bound on the row mass the K candidates miss.

    nbr_log_phi_sum: (m,) log Σ_{j∈N_i} ψ_j φ_j(a) at the policy's action.
    """
    if nb.k >= n:
        return torch.zeros(nb.idx.shape[0], dtype=nb.log_psi.dtype)
    da = h_a.shape[0]
    log_phi_max = -torch.log(h_a).sum() - 0.5 * da * np.log(2 * np.pi)
    log_psi_k = nb.log_psi.min(dim=1).values
    return torch.exp(np.log(n - nb.k) + log_psi_k + log_phi_max - nbr_log_phi_sum)
