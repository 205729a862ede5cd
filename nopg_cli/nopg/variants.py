"""NOPG-D and NOPG-S as objects: how each builds P̂'s rows and pulls the P̂ term's gradient
back onto the policy's actions. ``variant(name)`` picks one once, from ``FitConfig.variant``;
``objective.evaluate`` does the rest (solve, leak, surrogate) the same way for both.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.sparse as sp
import torch
from torch import Tensor

from nopg_cli.errors import NopgError
from nopg_cli.nopg.objective import (
    DrawMoments,
    Leak,
    Model,
    contracted_pull,
    deterministic_rows,
    draw_moments,
    draw_softmax,
    policy_pull,
    row_blocks,
    stochastic_pull,
    transition_rows,
)
from nopg_cli.nopg.sparse import Selection, renormalised_top


@dataclass(frozen=True)
class Rows:
    """P̂'s kept entries for one policy, no graph: values (n, k), 0 at terminal rows; their
    positions among the K candidates (n, k); P̂'s CSR columns (n, k) int32; the full (n, K)
    rows when asked for (k* checks); and, for NOPG-S, the mass the kept entries had before
    renormalising (n,) and, when the pull is contracted, the draws' moments."""

    vals: Tensor
    pos: Tensor
    cols: Tensor
    full: Tensor | None
    mass: Tensor | None = None
    draws: DrawMoments | None = None


class Variant(Protocol):
    name: str
    stochastic: bool  # draws actions (Z per state, reparameterised) rather than one

    def rows(
        self,
        model: Model,
        act_next: Tensor,
        k: int,
        full: bool,
        selection: Selection | None,
        eta: Tensor | None = None,
    ) -> Rows:
        """act_next: (n, Z, dA) action draws at the next states; selection: the fit's
        top-k choice carried between updates (``sparse.Selection``), or None; eta: the
        draws' noise (act_next = m + η σ) when their gradient is wanted, so that NOPG-S can
        gather what its pull needs on this pass (``contracted_pull``); None: no such pass."""
        ...

    def p_term(
        self,
        model: Model,
        rows: Rows,
        P: sp.csr_matrix,
        q: np.ndarray,
        mu: np.ndarray,
        keep: np.ndarray | None,
        leak: Leak | None,
        act_next: Tensor,
    ) -> tuple[float, Tensor | None]:
        """The P̂ term γ μ̄ᵀP̂′q̄'s value without the leak's γV_halt μᵀλ (added by the
        caller), and a scalar whose gradient in ``act_next`` is the term's (None: none
        needed). P: P̂ (n, n); keep: 1 − λ (n,), None for Eq. 34's model."""
        ...


def _kept_columns(model: Model, pos: Tensor, k: int) -> Tensor:
    return model.next_cols32 if k >= model.next_nb.k else torch.gather(model.next_cols32, 1, pos)


class Deterministic:
    """NOPG-D: one action per next state; each row is the softmax of its top-k logits and
    its gradient is a covariance under the row (``policy_pull``, one sparse product)."""

    name = "d"
    stochastic = False

    def rows(
        self,
        model: Model,
        act_next: Tensor,
        k: int,
        full: bool,
        selection: Selection | None,
        eta: Tensor | None = None,
    ) -> Rows:
        all_rows = transition_rows(model, act_next) if full else None
        vals, pos = deterministic_rows(model, act_next, k, selection)
        vals.index_fill_(0, torch.nonzero(model.terminal).squeeze(1), 0.0)
        return Rows(vals, pos, _kept_columns(model, pos, k), all_rows)

    def p_term(self, model, rows, P, q, mu, keep, leak, act_next):
        # The rows carry no graph: the gradient enters through the policy's actions, as a
        # term whose value is 0 and whose gradient with respect to π(s′ᵢ) is the pull.
        mu_kept = mu if keep is None else mu * keep  # the P̂ term's weight, (1 − λᵢ)μᵢ
        states = None if model.states is None else model.states.cpu().numpy()
        pull, value, pq = policy_pull(
            P, q, mu_kept, model.actions.cpu().numpy(), model.h_a.cpu().numpy(), model.gamma,
            states,
        )  # fmt: skip
        if keep is not None and leak is not None and model.support is not None:
            lam_grad = leak.grad.squeeze(1).cpu().numpy()
            halt = model.support.halt_value
            pull = pull - (model.gamma * mu * (pq - halt))[:, None] * lam_grad
        pull_t = torch.as_tensor(pull, dtype=act_next.dtype, device=act_next.device)
        return value, (pull_t * act_next.squeeze(1)).sum()


class Stochastic:
    """NOPG-S: Z action draws per next state; each row is the top k of the mean of the
    draws' softmaxes, renormalised (Eq. 46), with ``contracted_pull``'s closed form when the
    draws' noise is given and ``stochastic_pull``'s otherwise."""

    name = "s"
    stochastic = True

    def rows(
        self,
        model: Model,
        act_next: Tensor,
        k: int,
        full: bool,
        selection: Selection | None,
        eta: Tensor | None = None,
    ) -> Rows:
        n, Z, dA = act_next.shape
        K = model.next_nb.k
        eps = torch.empty((n, K), dtype=act_next.dtype, device=act_next.device)
        draws = None
        if eta is not None:
            nbr = model.nbr_actions_next
            centred = nbr - nbr.mean(dim=1, keepdim=True)
            moments = torch.empty((n, 3 * dA + 1, K), dtype=act_next.dtype, device=act_next.device)
            draws = DrawMoments(eps=eps, moments=moments, eta=eta, centred=centred)
        for b in row_blocks(n, Z * K):  # ε = mean of the draws' softmaxes (Eq. 46)
            s = draw_softmax(model, act_next, b)
            if draws is None:
                eps[b] = s.mean(1)
            else:  # ε comes with the moments, as their last row
                eta_b = draws.eta[b].to(s.dtype)
                mo = draw_moments(s, draws.centred[b], eta_b, out=draws.moments[b])
                eps[b] = mo[:, 3 * dA]
        terminal = torch.nonzero(model.terminal).squeeze(1)
        eps.index_fill_(0, terminal, 0.0)  # transition_rows
        vals, pos, mass = renormalised_top(eps, k, selection)
        vals.index_fill_(0, terminal, 0.0)
        return Rows(vals, pos, _kept_columns(model, pos, k), eps if full else None, mass, draws)

    def p_term(self, model, rows, P, q, mu, keep, leak, act_next):
        vals, cols = rows.vals, rows.cols
        mu_kept = mu if keep is None else mu * keep
        qt = torch.as_tensor(q, dtype=vals.dtype, device=vals.device)
        mut = torch.as_tensor(mu_kept, dtype=vals.dtype, device=vals.device)
        qk = qt.index_select(0, cols.reshape(-1)).view(cols.shape)  # int32: no int64 copy
        pq = (vals * qk).sum(1)  # (P̂q)ᵢ
        value = model.gamma * float(mut @ pq)
        if not act_next.requires_grad:
            return value, None
        assert rows.mass is not None
        with torch.no_grad():
            if rows.draws is not None:
                pull = contracted_pull(model, rows.pos, rows.mass, qk, mut, rows.draws, pq)
            else:
                pull = stochastic_pull(model, vals, rows.pos, rows.mass, act_next, qk, mut)
            if keep is not None and leak is not None and model.support is not None:
                mu_t = torch.as_tensor(mu, dtype=vals.dtype, device=vals.device)
                w = model.gamma * mu_t * (pq - model.support.halt_value)
                pull = pull - w[:, None, None] * leak.grad
        return value, (pull * act_next).sum()


VARIANTS: dict[str, Variant] = {"d": Deterministic(), "s": Stochastic()}


def variant(name: str) -> Variant:
    """The variant object for ``FitConfig.variant`` ("d" or "s")."""
    try:
        return VARIANTS[name]
    except KeyError:
        raise NopgError(f"variant must be one of {', '.join(VARIANTS)}, not {name!r}") from None
