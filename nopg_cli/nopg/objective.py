"""One NOPG evaluation: sparse P̂(θ), ε₀(θ), the closed-form q and μ, Ĵ and its gradient.

Algorithm 1, lines 2–6. The gradient of Eq. 45 is that of the surrogate
L(θ) = ε₀(θ)ᵀq̄ + γ μ̄ᵀP̂(θ)q̄  with q̄ and μ̄ held fixed: ∇L = (∂ε₀ᵀ)q + γ μᵀ(∂P̂)q, exactly
Eq. 45. Each row of P̂ is a softmax (NOPG-D) or a mean of softmaxes (NOPG-S, one per action
draw) over logits ℓᵢⱼ = log ψⱼ(s′ᵢ) − ½‖(aⱼ − a)/h‖², so the P̂ term's gradient with respect
to each action a has a closed form (``policy_pull``, ``stochastic_pull`` or, given the
draws' noise, ``contracted_pull``) and only the policy network is differentiated — no
autograd graph over the n·k kept entries (NOPG-D at 10⁵ rows: its surrogate and backward
pass took 0.27 s of a 1.4 s update; the closed form takes one sparse product. NOPG-S at
3000 rows: 0.31 → 0.12 s per update).

A pessimistic model (``Model.support``, ``nopg.support``) leaks λᵢ of row i to an
absorbing state worth V_halt: P̂′ = diag(1 − λ)P̂, r′ = r + γλV_halt, and the surrogate
gains the leak's own closed-form pull (``row_leak``, ``evaluate``). Which rows and pull a
variant uses is ``nopg.variants``' business; ``evaluate`` is the same for both.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
import torch
from torch import Tensor

from nopg_cli.nopg.kernels import action_logits, epsilon, log_epsilon, log_gauss
from nopg_cli.nopg.neighbours import Neighbours, truncation_bound
from nopg_cli.nopg.solve import Solver, SolveStats, make_solver, transition_matrix
from nopg_cli.nopg.sparse import Selection, top_positions
from nopg_cli.nopg.support import (
    Support,
    conditional,
    log_density,
    unsupported,
)

if TYPE_CHECKING:
    from nopg_cli.nopg.variants import Variant


@dataclass(frozen=True)
class Model:
    """Everything about the data that does not change with θ.

    actions (n, dA) the aⱼ, rewards (n,), terminal (n,) bool, nbr_actions_next (n, K, dA)
    and nbr_actions_mu0 (N0, K, dA) the candidates' actions, ``next_nb`` / ``mu0_nb`` their
    neighbourhoods, next_cols32 (n, K) ``next_nb.idx`` as int32 (P̂'s CSR columns), h_a (dA,).
    """

    actions: Tensor
    rewards: Tensor
    terminal: Tensor
    next_nb: Neighbours
    mu0_nb: Neighbours
    nbr_actions_next: Tensor
    nbr_actions_mu0: Tensor
    next_cols32: Tensor
    h_a: Tensor
    gamma: float
    support: Support | None = None  # the pessimistic leak (``support``); None: Eq. 34
    # (n,) what ``to`` subtracted from each next state's log ψ: the support measure is a
    # density, not a ratio within a row, and adds it back.
    next_shift: Tensor | None = None
    # (n, dS) the samples' states in state-bandwidth units, for NOPG-D's state-adjusted
    # gradient (``policy_pull``); None: the model's exact gradient.
    states: Tensor | None = None

    @property
    def pessimistic(self) -> bool:
        return self.support is not None and self.support.beta > 0

    @property
    def n(self) -> int:
        return int(self.rewards.shape[0])

    def to(
        self, device: str | torch.device | None = None, dtype: torch.dtype | None = None
    ) -> Model:
        """The same model with every tensor on ``device`` and its floats as ``dtype``.

        A cast also shifts each row's log ψ by its maximum: ε, the k* rows and the truncation
        bound are ratios within a row, so nothing changes, but float32 then keeps its
        precision where the weights are (near 0) rather than at −10³.
        """

        def f(x: Tensor) -> Tensor:
            return x.to(device=device, dtype=dtype or x.dtype)

        def shift(x: Neighbours) -> Tensor | None:
            if dtype is None or dtype == x.log_psi.dtype:
                return None
            return x.log_psi.max(dim=1).values

        def nb(x: Neighbours, by: Tensor | None) -> Neighbours:
            log_psi = x.log_psi if by is None else x.log_psi - by.unsqueeze(1)
            return Neighbours(idx=x.idx.to(device), log_psi=f(log_psi))

        by = shift(self.next_nb)
        next_shift = self.next_shift
        if by is not None:
            next_shift = by if next_shift is None else by + next_shift.to(by)

        return Model(
            actions=f(self.actions),
            rewards=f(self.rewards),
            terminal=self.terminal.to(device),
            next_nb=nb(self.next_nb, by),
            mu0_nb=nb(self.mu0_nb, shift(self.mu0_nb)),
            nbr_actions_next=f(self.nbr_actions_next),
            nbr_actions_mu0=f(self.nbr_actions_mu0),
            next_cols32=self.next_cols32.to(device),
            h_a=f(self.h_a),
            gamma=self.gamma,
            support=None if self.support is None else self.support.to(device, dtype),
            next_shift=None if next_shift is None else next_shift.to(device, torch.float64),
            states=None if self.states is None else f(self.states),
        )

    @property
    def dtype(self) -> torch.dtype:
        return self.h_a.dtype


def build_model(
    actions: Tensor,
    rewards: Tensor,
    terminal: Tensor,
    next_nb: Neighbours,
    mu0_nb: Neighbours,
    h_a: Tensor,
    gamma: float,
    support: Support | None = None,
    states: Tensor | None = None,
) -> Model:
    """actions: (n, dA) the a_j; neighbourhoods of the n next states and of N0 μ₀ draws;
    states: (n, dS) the samples' states over their bandwidths, for the state-adjusted
    gradient (None: the exact one)."""
    return Model(
        actions=actions,
        rewards=rewards,
        terminal=terminal,
        next_nb=next_nb,
        mu0_nb=mu0_nb,
        nbr_actions_next=actions[next_nb.idx],
        nbr_actions_mu0=actions[mu0_nb.idx],
        next_cols32=next_nb.idx.to(torch.int32),
        h_a=h_a,
        gamma=gamma,
        support=support,
        states=states,
    )


def transition_rows(model: Model, act_next: Tensor) -> Tensor:
    """ε_j(s'_i) over each row's K candidates, (n, K); terminal rows are 0 (Algorithm 1, l. 3).

    act_next: (n, Z, dA) policy action draws at the next states (Eq. 50: P̂_ij = ε_j(s'_i)).
    """
    eps = epsilon(model.next_nb.log_psi, model.nbr_actions_next, act_next, model.h_a)
    return eps * (~model.terminal).to(eps.dtype).unsqueeze(1)


def row_bound(model: Model, act_next: Tensor) -> Tensor:
    """(n,) the truncation bound β_i (see ``neighbours``) at one action per next state.

    act_next: (n, 1, dA), e.g. the policy's (mean) action.
    """
    act_next = act_next.to(model.dtype)
    log_phi = log_gauss(act_next - model.nbr_actions_next, model.h_a)  # (n, K)
    log_mass = torch.logsumexp(model.next_nb.log_psi + log_phi, dim=1)
    return truncation_bound(model.next_nb, log_mass, model.n, model.h_a)


def initial_weights(model: Model, act_mu0: Tensor) -> Tensor:
    """ε₀ (n,) = mean over the μ₀ draws of ε(s_z) (Eq. 47). act_mu0: (N0, Z, dA)."""
    return initial_terms(model, act_mu0)[0]


def initial_terms(model: Model, act_mu0: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
    """ε₀′ (n,), the start's halt term c₀ (scalar), so that Ĵ = ε₀′ᵀq + c₀, and the mean
    support measure u of the start's decisions (scalar; None without a support measure).

    Eq. 47's ε₀ = mean over the μ₀ draws of ε(s_z); a pessimistic model first moves λ_z
    of each draw's weight to the absorbing state: ε₀′ = mean (1 − λ_z) ε(s_z), c₀ =
    V_halt · mean λ_z. Differentiable in act_mu0 (N0, Z, dA): N0·Z rows are few.
    """
    log_eps = log_epsilon(model.mu0_nb.log_psi, model.nbr_actions_mu0, act_mu0, model.h_a)
    w = log_eps.exp()  # (N0, Z, K)
    halt = torch.zeros((), dtype=w.dtype, device=w.device)
    u0 = None
    if model.support is not None:
        sup = model.support
        log_psi = model.mu0_nb.log_psi
        log_d = conditional(log_density(log_psi, model.nbr_actions_mu0, act_mu0, sup.h), log_psi)
        sup = sup.at_start()
        u = unsupported(sup, log_d)  # (N0, Z)
        u0 = u.detach().mean()
        if model.pessimistic:
            lam = sup.beta * u
            w = w * (1.0 - lam).unsqueeze(2)
            halt = sup.halt_value * lam.mean()
    eps = w.mean(dim=1)
    out = torch.zeros(model.n, dtype=eps.dtype, device=eps.device)
    eps0 = out.index_add(0, model.mu0_nb.idx.reshape(-1), eps.reshape(-1)) / eps.shape[0]
    return eps0, halt, u0


def draw_logits(model: Model, act_next: Tensor) -> Tensor:
    """Row logits for Z action draws per next state, (n, Z, K); act_next: (n, Z, dA).

    ℓᵢ_zⱼ = log ψⱼ(s′ᵢ) − ½‖(aⱼ − a_z)/h‖², a_z the z-th draw at s′ᵢ; the Gaussian's
    normalising constant cancels in each draw's softmax (``kernels.action_logits``).
    """
    return action_logits(model.next_nb.log_psi, model.nbr_actions_next, act_next, model.h_a)


# Elements of (m, Z, K) per pass of the row computations. NOPG-S's Z = 15 draws make its
# (n, Z, K) tensors ~80 MB at n = 10⁴ (float32), so each of their dozen elementwise passes
# went to memory; in blocks of this size the temporaries stay in the 32 MiB L3 cache. NOPG-D
# (Z = 1) gets blocks of thousands of rows, so few extra calls.
CHUNK_ELEMENTS = 1 << 19


def row_blocks(n: int, per_row: int) -> list[slice]:
    """Consecutive row ranges covering 0..n, each of about ``CHUNK_ELEMENTS / per_row`` rows."""
    step = max(1, CHUNK_ELEMENTS // max(1, per_row))
    return [slice(a, min(a + step, n)) for a in range(0, n, step)]


def draw_softmax(model: Model, act_next: Tensor, rows: slice) -> Tensor:
    """The per-draw row softmaxes s_z of next states ``rows``, (m, Z, K); act_next: (n, Z, dA)."""
    logits = action_logits(
        model.next_nb.log_psi[rows], model.nbr_actions_next[rows], act_next[rows], model.h_a
    )
    return torch.softmax(logits, dim=2)


def deterministic_logits(model: Model, act_next: Tensor) -> Tensor:
    """NOPG-D's row logits ℓᵢⱼ = log ψⱼ(s′ᵢ) − ½‖(aⱼ − π(s′ᵢ))/h‖² over the K candidates,
    (n, K); act_next: (n, 1, dA). P̂ᵢ is their softmax: the Gaussian's normalising constant
    is the same for every j and cancels (``draw_logits`` with Z = 1).
    """
    return draw_logits(model, act_next).squeeze(1)


def deterministic_rows(
    model: Model, act_next: Tensor, k: int, selection: Selection | None = None
) -> tuple[Tensor, Tensor]:
    """NOPG-D's kept entries before the terminal mask: values (n, k) and their positions
    among the K candidates (n, k). act_next: (n, 1, dA).

    ε_j ∝ exp(ℓ_j), so the renormalised top k of a row's softmax is the softmax of its top k
    logits. Differentiable in ``act_next``; ``evaluate`` calls it without a graph.
    selection: the fit's ``sparse.Selection`` (None: a fresh top k).
    """
    logits = deterministic_logits(model, act_next)
    pos = top_positions(logits, k, selection)
    if k < logits.shape[1]:
        logits = torch.gather(logits, 1, pos)
    return torch.softmax(logits, dim=1), pos


def state_explained_share(log_psi: Tensor, nbr_actions: Tensor, actions: Tensor) -> Tensor:
    """How much of the data's action variance the state kernel explains, beyond chance, (dA,).

    1 − E_i[Var_{ψᵢ}(a)] / (Var(a) E_i[1 − Σⱼ wᵢⱼ²]) with wᵢ row i's normalised state
    weights: under actions drawn independently of the state a row's weighted variance is
    Var(a)(1 − Σⱼ wᵢⱼ²) in expectation, so the share is ≈ 0 (or below) there however few
    candidates a row has, and 1 where the behaviour is a function of the state. It decides
    whether the state-adjusted gradient has anything to remove (``ADJUST_SHARE``).
    log_psi: (m, K) the candidates' state log-kernels; nbr_actions: (m, K, dA) their
    actions; actions: (n, dA) all the data's actions.
    """
    w = torch.softmax(log_psi.to(torch.float64), dim=1)
    a = nbr_actions.to(torch.float64)
    mean = (w[..., None] * a).sum(1, keepdim=True)
    local = (w[..., None] * (a - mean) ** 2).sum(1).mean(0)  # (dA,)
    chance = actions.to(torch.float64).var(0, correction=0) * (1 - (w * w).sum(1)).mean()
    # No spread to explain (one action, or one candidate per row): nothing to adjust for.
    some = chance > 0
    return torch.where(some, 1 - local / torch.where(some, chance, 1.0), 0.0)


# The default NOPG-D fit adjusts its gradient where the state explains at least this share
# of the actions: mountain car's scripted demos 0.34–0.72, random pendulum and cart-pole
# 3·10³ samples ≤ 0.06, the uniform grids below 0, random cart-pole 10³ 0.12–0.48 (its
# overlapping k-step windows share actions with their neighbours in time); where the
# actions do not follow the state the adjustment only adds noise (Table 1's 200 samples:
# −948 against −498, benchmarks/results/trust_adjusted.md).
ADJUST_SHARE = 0.2

# Added to each row's covariance of the candidates' states (in state-bandwidth units) before
# it is inverted: rows whose candidates share a state (one demonstration's repeats, a
# terminal's neighbours) would otherwise be singular.
STATE_RIDGE = 0.05


def policy_pull(
    P: sp.csr_matrix,
    q: np.ndarray,
    mu: np.ndarray,
    actions: np.ndarray,
    h_a: np.ndarray,
    gamma: float,
    states: np.ndarray | None = None,
) -> tuple[np.ndarray, float, np.ndarray]:
    """NOPG-D's P̂ term γ μ̄ᵀP̂q̄: its gradient with respect to each π(s′ᵢ), (n, dA), in
    closed form from one product with P̂, its value and P̂q (n,).

    Row i is a softmax over ℓᵢⱼ with ∂ℓᵢⱼ/∂π(s′ᵢ) = (aⱼ − π(s′ᵢ))/h², so
    ∂(P̂q)ᵢ/∂π(s′ᵢ) = Σⱼ P̂ᵢⱼ (qⱼ − (P̂q)ᵢ)(aⱼ − π(s′ᵢ))/h² = Cov_{P̂ᵢ}(q, a)/h²
    = ((P̂(q∘a))ᵢ − (P̂q)ᵢ(P̂a)ᵢ)/h²: one product of P̂ with [q, a, q∘a] instead of a pass
    over the n·k entries per term. A covariance does not change when q and a are shifted
    (rows sum to 1, or are 0 for terminal transitions), so both are centred first to keep
    float32 from cancelling large values.

    ``states`` (n, dS), the samples' sⱼ in state-bandwidth units, asks for the
    state-adjusted gradient instead: Cov(q, a) − Cov(q, s) (Cov(s, s) + ρI)⁻¹ Cov(s, a)
    under each row, ρ = ``STATE_RIDGE`` — the action's covariance with q once what the
    candidates' state offsets explain linearly is removed (the action coefficient of a
    local-linear fit of q on s and a, times the action's residual variance). A row's
    candidates lie up to a state bandwidth apart, and a demonstrator's action depends on
    the state (push when slow, coast when fast enough), so the exact gradient credits the
    action with what the state did: two noise-free mountain car demonstrations teach a
    brake on the last climb, where the coasting samples are the faster ones.
    P: (n, n) P̂; q, mu: (n,); actions: (n, dA) the aⱼ; h_a: (dA,).
    """
    dA = actions.shape[1]
    qc = (q - q.mean())[:, None]
    ac = actions - actions.mean(axis=0)
    parts = [q[:, None], qc, ac, qc * ac]
    if states is not None:
        sc = states - states.mean(axis=0)
        dS = sc.shape[1]
        pairs = [(a, b) for a in range(dS) for b in range(a, dS)]
        ss = np.stack([sc[:, a] * sc[:, b] for a, b in pairs], axis=1)
        sa = (ac[:, :, None] * sc[:, None, :]).reshape(len(sc), dA * dS)
        parts += [sc, qc * sc, ss, sa]
    PX = P @ np.concatenate(parts, axis=1).astype(P.dtype)  # (n, 2 + 2 dA [+ states'])
    Eq, Ea = PX[:, 1:2], PX[:, 2 : 2 + dA]
    cov = PX[:, 2 + dA : 2 + 2 * dA] - Eq * Ea
    pq = PX[:, 0].astype(np.float64)
    if states is not None:
        cov = cov.astype(np.float64) - _state_part(PX[:, 2 + 2 * dA :], Eq, Ea, dA, dS, pairs)
    return gamma * mu[:, None] * cov / (h_a * h_a), gamma * float(mu @ pq), pq


def _state_part(
    E: np.ndarray, Eq: np.ndarray, Ea: np.ndarray, dA: int, dS: int, pairs: list
) -> np.ndarray:
    """Cov(q, s) (Cov(s, s) + ρI)⁻¹ Cov(s, a) per row, (n, dA), from the row means E of
    [s, q∘s, s∘s (pairs), a∘s] and of q (Eq, (n, 1)) and a (Ea, (n, dA))."""
    E = E.astype(np.float64)
    eq, Ea = Eq[:, 0].astype(np.float64), Ea.astype(np.float64)
    Es, Eqs = E[:, :dS], E[:, dS : 2 * dS]
    Ess, Esa = E[:, 2 * dS : 2 * dS + len(pairs)], E[:, 2 * dS + len(pairs) :]
    cov_ss: dict[tuple[int, int], np.ndarray] = {}
    for t, (a, b) in enumerate(pairs):
        cov_ss[b, a] = Ess[:, t] - Es[:, a] * Es[:, b] + (STATE_RIDGE if a == b else 0.0)
    # The true matrices are ≥ ρI; float32 row means of squares far from 0 can round a pivot
    # below that, so pivots are floored at ρ/1000 rather than risk a NaN gradient.
    w = spd_solve(cov_ss, [Eqs[:, i] - eq * Es[:, i] for i in range(dS)], STATE_RIDGE / 1000)
    out = np.zeros((len(E), dA))
    for d in range(dA):
        for i in range(dS):
            out[:, d] += (Esa[:, d * dS + i] - Ea[:, d] * Es[:, i]) * w[i]
    return out


def spd_solve(
    A: dict[tuple[int, int], np.ndarray], b: list[np.ndarray], floor: float = 0.0
) -> list[np.ndarray]:
    """x with A x = b in every row of a stack of small symmetric positive definite systems,
    by Cholesky with one vector operation per entry: A[i, j] (i ≥ j) and b[i] are (n,)
    arrays, the lower triangle of n d × d matrices and their right-hand sides; each pivot is
    kept ≥ ``floor``. For d ≤ 8 it is 5–10× faster than ``np.linalg.solve`` on an (n, d, d)
    stack (per-matrix overhead)."""
    d = len(b)
    L: dict[tuple[int, int], np.ndarray] = {}
    for j in range(d):
        s = A[j, j] - sum((L[j, k] * L[j, k] for k in range(j)), np.zeros_like(b[0]))
        L[j, j] = np.sqrt(np.maximum(s, floor))
        for i in range(j + 1, d):
            t = A[i, j] - sum((L[i, k] * L[j, k] for k in range(j)), np.zeros_like(b[0]))
            L[i, j] = t / L[j, j]
    y: list[np.ndarray] = []
    for i in range(d):
        y.append((b[i] - sum((L[i, k] * y[k] for k in range(i)), np.zeros_like(b[0]))) / L[i, i])
    x: list[np.ndarray] = [np.empty(0)] * d
    for i in reversed(range(d)):
        t = y[i] - sum((L[k, i] * x[k] for k in range(i + 1, d)), np.zeros_like(b[0]))
        x[i] = t / L[i, i]
    return x


def stochastic_pull(
    model: Model,
    vals: Tensor,
    pos: Tensor,
    mass: Tensor,
    act_next: Tensor,
    qk: Tensor,
    mu: Tensor,
) -> Tensor:
    """∂(γ μ̄ᵀP̂q̄)/∂a_z for NOPG-S, (n, Z, dA), in closed form.

    Row i: ε_ij = (1/Z) Σ_z s_zj with s_z the softmax of draw z's logits over the K
    candidates, kept set T (the top k of ε_i), P̂ᵢⱼ = εᵢⱼ / Eᵢ with Eᵢ = Σ_{j∈T} εᵢⱼ. Then
    ∂(P̂q)ᵢ/∂a_z = (1/(Z Eᵢ)) Σ_{j∈T} s_zj (qⱼ − (P̂q)ᵢ)(aⱼ − ā_z)/h², ā_z = Σ_{l≤K} s_zl aₗ
    (the softmax's own mean action), so no autograd graph over the n·Z·K weights is needed.
    With cⱼ = qⱼ − (P̂q)ᵢ on T and 0 elsewhere, Σ_{j∈T} s_zj (qⱼ − (P̂q)ᵢ)(aⱼ − ā_z) =
    (s_z·(c∘a)) − (s_z·c)(s_z·a): one product of the draws with [a, c, c∘a] per row.
    vals, pos: (n, k) P̂'s kept entries and their candidate positions; mass: (n,) Eᵢ, 0 for
    terminal rows; act_next: (n, Z, dA); qk: (n, k) q at the kept columns; mu: (n,). The
    s_z are recomputed block by block (``row_blocks``): cheaper than keeping (n, Z, K). The
    fit passes the draws' noise and takes ``contracted_pull`` instead, which needs no pass.
    """
    n, Z, dA = act_next.shape
    nbr = model.nbr_actions_next  # (n, K, dA)
    pq = (vals * qk).sum(1, keepdim=True)
    c = torch.zeros(nbr.shape[:2], dtype=vals.dtype, device=vals.device)
    c.scatter_(1, pos, qk - pq)  # (n, K): qⱼ − (P̂q)ᵢ on the kept candidates, 0 elsewhere
    # Each row's s_z sum to 1, so a per-row shift of the aⱼ cancels: centred, float32 does
    # not lose the difference of two large products.
    ac = nbr - nbr.mean(dim=1, keepdim=True)
    X = torch.cat([ac, c.unsqueeze(2), c.unsqueeze(2) * ac], dim=2)  # (n, K, 2 dA + 1)
    live = mass > 0
    scale = torch.where(live, 1.0 / (Z * mass.clamp_min(torch.finfo(mass.dtype).tiny)), 0.0)
    weight = (mu * scale)[:, None, None]
    out = torch.empty_like(act_next)
    for b in row_blocks(n, Z * nbr.shape[1]):
        Y = torch.bmm(draw_softmax(model, act_next, b), X[b])  # (m, Z, 2 dA + 1)
        g = Y[..., dA + 1 :] - Y[..., dA : dA + 1] * Y[..., :dA]  # Σ_j s c (a_j − ā_z)
        out[b] = model.gamma * weight[b] * g / (model.h_a * model.h_a)
    return out


@dataclass(frozen=True)
class DrawMoments:
    """What NOPG-S's pull needs of the per-draw softmaxes, gathered by the rows' pass so
    that no second pass over (n, Z, K) follows the solve (``contracted_pull``).

    eps (n, K) the mean of the draws' softmaxes (the rows before truncation, 0 at terminal
    rows); moments (n, 3 dA + 1, K) Σ_z s_zj · [ā_z, η_z, η_z ā_z, 1/Z] (``draw_moments``;
    its last row is the rows' ε before the terminal rows are zeroed); eta
    (n, Z, dA) as the policy drew them (float64); centred (n, K, dA) the candidates' actions
    less their row mean.
    """

    eps: Tensor
    moments: Tensor
    eta: Tensor
    centred: Tensor


def mean_actions(s: Tensor, nbr: Tensor) -> Tensor:
    """Σⱼ s_zj aⱼ, (m, Z, dA): each draw's weighted mean of its candidates' actions.
    s: (m, Z, K) weights; nbr: (m, K, dA). One elementwise sum over K per dimension."""
    return torch.stack([(s * nbr[:, :, d].unsqueeze(1)).sum(2) for d in range(nbr.shape[2])], 2)


def draw_moments(s: Tensor, centred: Tensor, eta: Tensor, out: Tensor | None = None) -> Tensor:
    """Σ_z s_zj · [ā_z, η_z, η_z ā_z, 1/Z] over the Z draws, (m, 3 dA + 1, K).

    s: (m, Z, K) the draws' softmaxes; centred: (m, K, dA) the candidates' actions less
    their row mean (as ``stochastic_pull``: float32 keeps the differences); eta: (m, Z, dA)
    the draws' noise; out: where to write, e.g. the rows' slice of the whole (n, 3 dA + 1, K).
    ā_z = Σ_j s_zj a_j is draw z's softmax mean action; the last row is ε, the mean of the
    draws' softmaxes (Eq. 46), which the same product gives for one more row instead of a
    pass of its own over s. At 10⁴ rows (Z = 15, K = 128, dA = 1; measured with the three
    moment rows, before ε joined them) an elementwise sum over K takes 7 ms against a
    ``bmm``'s 18, and the product over the draws as (3 dA × Z)(Z × K) 12 ms against
    (K × Z)(Z × 3 dA)'s 51.
    """
    abar = mean_actions(s, centred)
    mean = torch.full_like(eta[:, :, :1], 1.0 / s.shape[1])
    w = torch.cat([abar, eta, eta * abar, mean], dim=2)  # (m, Z, 3 dA + 1)
    return torch.bmm(w.transpose(1, 2), s, out=out)


def contracted_pull(
    model: Model,
    pos: Tensor,
    mass: Tensor,
    qk: Tensor,
    mu: Tensor,
    draws: DrawMoments,
    pq: Tensor,
) -> Tensor:
    """A per-draw pull p (n, Z, dA) with the θ-gradient of ``stochastic_pull``'s, from the
    rows' ``DrawMoments`` alone; pq (n,) is (P̂q)ᵢ.

    The draws are reparameterised, a_z = m + η_z σ (``PolicyNet.draws``), so only
    G₀ = Σ_z g_z and G₁ = Σ_z η_z g_z of the per-draw pulls g_z reach θ. With
    cⱼ = qⱼ − (P̂q)ᵢ on the kept set (0 elsewhere), g_z ∝ Σⱼ s_zj cⱼ (aⱼ − ā_z), so
    G₀ ∝ Σⱼ cⱼ (Z εⱼ aⱼ − Σ_z s_zj ā_z) and G₁ ∝ Σⱼ cⱼ (Σ_z η_z s_zj aⱼ − Σ_z η_z s_zj ā_z):
    sums over K of the moments. p_z = G₀/Z + (G₁ − η̄G₀)(η_z − η̄)/Σ_z(η_z − η̄)² then has
    Σ_z p_z = G₀ and Σ_z η_z p_z = G₁, so Σ_z p_z ∂a_z = G₀ ∂m + G₁ ∂σ: the exact
    θ-gradient, though not the per-draw pulls themselves, and only for draws of that form.
    Shapes as ``stochastic_pull`` (without its vals: pq carries what they gave).
    """
    n, Z, dA = draws.eta.shape
    K = draws.eps.shape[1]
    g0 = torch.empty((n, dA), dtype=qk.dtype, device=qk.device)
    g1 = torch.empty_like(g0)
    # In blocks of rows, one action dimension at a time: at 10⁵ rows whole (n, K)
    # temporaries go to memory (and are fresh pages each update).
    for b in row_blocks(n, K):
        c = torch.zeros((len(pq[b]), K), dtype=qk.dtype, device=qk.device)
        c.scatter_(1, pos[b], qk[b] - pq[b].unsqueeze(1))
        weight_eps = Z * draws.eps[b]
        mo, centred = draws.moments[b], draws.centred[b]
        for d in range(dA):
            a = centred[:, :, d]
            g0[b, d] = (c * (weight_eps * a - mo[:, d])).sum(1)
            g1[b, d] = (c * (mo[:, dA + d] * a - mo[:, 2 * dA + d])).sum(1)
    live = mass > 0
    scale = torch.where(live, 1.0 / (Z * mass.clamp_min(torch.finfo(mass.dtype).tiny)), 0.0)
    weight = (model.gamma * mu * scale).unsqueeze(1) / (model.h_a * model.h_a)  # (n, dA)
    g0, g1 = weight * g0, weight * g1
    # The spread of the draws in float64 and centred: Z Σ η² − (Σ η)² in float32 loses it
    # for draws close together (Z = 2, |η₁ − η₂| = 7e-3: 1e-3 relative error).
    eta = draws.eta.to(torch.float64)
    eta_bar = eta.mean(1)  # (n, dA)
    dev = eta - eta_bar.unsqueeze(1)
    spread = (dev * dev).sum(1)
    # Where every draw has the same η (or Z = 1) every a_z moves alike, G₁ = η G₀, and
    # p_z = G₀/Z alone has the gradient.
    live_spread = spread > 0
    inv = torch.where(live_spread, 1.0 / torch.where(live_spread, spread, 1.0), 0.0)
    tilt = (g1 - eta_bar.to(g0.dtype) * g0) * inv.to(g0.dtype)  # (n, dA)
    return (g0 / Z).unsqueeze(1) + tilt.unsqueeze(1) * dev.to(g0.dtype)


@dataclass(frozen=True)
class Evaluation:
    """Ĵ = ε₀′ᵀq + c₀, the surrogate whose gradient is Eq. 45, and the solved q, μ (n,).

    ``off_data``: ``off_data_share`` of the policy's predicted decisions; None unless asked
    for or the model is pessimistic.
    """

    j_hat: float
    surrogate: Tensor
    q: np.ndarray
    mu: np.ndarray
    rows: Tensor | None  # (n, K) un-truncated rows for k* checks, when asked for
    off_data: float | None = None
    solve: SolveStats | None = None  # None when the rows were non-finite and nothing was solved


def off_data_share(u0: float, mu: np.ndarray, u: np.ndarray, gamma: float) -> float:
    """The share of the model's discounted decisions taken where the data do not support
    them: (ū₀ + γ Σᵢ μᵢuᵢ) / (1 + γ Σᵢ μᵢ), the start's decisions weighing 1 and the one at
    each s′ᵢ weighing γμᵢ. u0: the start's mean u; mu (n,) μ, 0 at terminal rows; u (n,)
    the support measure at (s′ᵢ, π(s′ᵢ)). Mass the model sent to the absorbing state makes
    no further decisions.
    """
    return (u0 + gamma * float(mu @ u)) / (1.0 + gamma * float(mu.sum()))


@dataclass(frozen=True)
class Leak:
    """λ per row (n,), its gradient per action draw (n, Z, dA) and u per row (n,); all 0 at
    terminal rows. For NOPG-S, λᵢ = mean over the draws, so ∂λᵢ/∂a_z = ∂λ_z/∂a_z / Z."""

    lam: Tensor
    grad: Tensor
    u: Tensor


LEAK_PREFIX = 16  # candidates whose share of the support density clears most rows
LEAK_MARGIN = 1e-3  # nats, plus 1e-5 |log τ| (``leaking_rows``)


def _density_shift(model: Model, rows: Tensor | slice, like: Tensor) -> Tensor | None:
    """(r, 1) what takes ``rows``' log densities back to the scale log τ was set on
    (``Model.to``'s shift of log ψ), in ``like``'s dtype; None without a shift."""
    if model.next_shift is None:
        return None
    return model.next_shift[rows].to(like.dtype).unsqueeze(1)


def leaking_rows(model: Model, act_next: Tensor, prefix: int | None = None) -> Tensor:
    """(r,) int64, ascending: the next states where some draw's support density may fall
    below log τ — every row that ``row_leak`` must compute in full; act_next: (n, Z, dA).

    log d is a log-sum-exp of positive terms, so the sum over any of a row's candidates
    bounds it from below: where the ``prefix`` (None: ``LEAK_PREFIX``) state-nearest ones
    (neighbourhoods are sorted by distance) reach log τ for every draw, u = 0 with no
    gradient, exactly. On 10⁴ pendulum transitions 16 of the 128 leave 0.5–2 % of the rows
    (0.2–0.6 % leak), where each row's single largest term left 4–17 %: one pass over an
    eighth of the candidates instead of all of them (NOPG-S: 26 → 8 ms a call).
    The test is Σ exp(ℓ − log τ) ≥ 1 rather than a log-sum-exp against log τ: no row
    maximum to find and no logarithm. A term that overflows makes the sum inf, which clears
    (as the row's density does); terms that all underflow make it 0, which sends the row to
    the exact pass: either way nothing is skipped that could leak.
    """
    sup = model.support
    assert sup is not None
    log_psi, nbr = model.next_nb.log_psi, model.nbr_actions_next
    n, z, _ = act_next.shape
    p = min(LEAK_PREFIX if prefix is None else prefix, nbr.shape[1])
    # The margin keeps rows whose bound clears log τ only within rounding (float32 sums of
    # 16 and of 128 terms round differently, by a step that grows with |log τ|) on the
    # exact path.
    clear = sup.log_tau + (LEAK_MARGIN + 1e-5 * abs(sup.log_tau))  # log τ + the margin
    out = []
    for b in row_blocks(n, z * p):
        lg = action_logits(log_psi[b, :p], nbr[b, :p], act_next[b], sup.h)  # (m, Z, p)
        by = _density_shift(model, b, lg)
        above = clear if by is None else clear - by.unsqueeze(2)
        mass = (lg - above).exp_().sum(2)  # (m, Z): d / (τ e^margin) over the prefix
        out.append(torch.nonzero((~(mass >= 1.0)).any(1)).squeeze(1) + b.start)
    if not out:
        return torch.zeros(0, dtype=torch.int64, device=act_next.device)
    return torch.cat(out)


def row_leak(model: Model, act_next: Tensor, grad: bool = True) -> Leak:
    """The support measure at every (s′ᵢ, a_z) and the rows' leak (``support``), no graph.

    ``grad``: also ∂λ/∂a, which is 0 off the ramp, so only the rows on it pay for the
    softmax and the product with their candidates' actions (10⁵ rows: most are off it).
    """
    sup = model.support
    assert sup is not None
    log_psi, nbr = model.next_nb.log_psi, model.nbr_actions_next
    n, z, _ = act_next.shape
    live = (~model.terminal).to(act_next.dtype)
    u = torch.zeros((n, z), dtype=act_next.dtype, device=act_next.device)
    dlam = torch.zeros_like(act_next)

    low = leaking_rows(model, act_next)
    for c in row_blocks(len(low), z * nbr.shape[1]):
        rows = low[c]
        lg = action_logits(log_psi[rows], nbr[rows], act_next[rows], sup.h)  # (r, Z, K)
        log_d0 = torch.logsumexp(lg, dim=2)
        by = _density_shift(model, rows, log_d0)
        log_d = log_d0 if by is None else log_d0 + by
        u_raw = (sup.log_tau - log_d) / sup.width
        u[rows] = u_raw.clamp(0.0, 1.0)
        if grad and sup.beta > 0:
            ramp = (u_raw > 0) & (u_raw < 1)  # (r, Z)
            on = torch.nonzero(ramp.any(1)).squeeze(1)
            if len(on):
                w = torch.exp(lg[on] - log_d0[on].unsqueeze(2))
                rows_on = rows[on]
                # NOPG-S's (r, Z, K) weights: the elementwise sum (``mean_actions``) is 2–3×
                # a bmm's speed; NOPG-D's rows keep the bmm and so their results bit for bit.
                wa = mean_actions(w, nbr[rows_on]) if z > 1 else torch.bmm(w, nbr[rows_on])
                g = (wa - act_next[rows_on]) / (sup.h * sup.h)
                ramp_on = ramp[on].to(g.dtype).unsqueeze(2)  # g: ∂log d/∂a
                tail = (live[rows_on] / z)[:, None, None]
                dlam[rows_on] = -(sup.beta / sup.width) * ramp_on * g * tail
    return Leak(lam=(sup.beta * u).mean(1) * live, grad=dlam, u=u.mean(1) * live)


def evaluate(
    model: Model,
    variant: Variant,
    act_next: Tensor,
    act_mu0: Tensor,
    k: int,
    solver: Solver | None = None,
    with_rows: bool = False,
    with_support: bool = False,
    selection: Selection | None = None,
    eta_next: Tensor | None = None,
) -> Evaluation:
    """Algorithm 1 lines 2–6 for the current policy's action draws.

    variant: ``variants.variant("d" | "s")``, which builds the rows and pulls the P̂ term's
    gradient back; act_next: (n, Z, dA) at the next states; act_mu0: (N0, Z, dA) at the μ₀
    draws; k: kept entries per row; solver: the fit's ``solve.Solver`` (its warm starts and
    preconditioner carry over between updates; None: a fresh default one); with_rows:
    also return the full (n, K) rows, needed only when k* is (re)checked (NOPG-D: an extra
    pass); with_support: also return ``off_data`` when the model is not pessimistic;
    selection: the fit's ``sparse.Selection``, carried between updates like the solver;
    eta_next: (n, Z, dA) the noise of NOPG-S's reparameterised draws, act_next = m + η σ
    (``PolicyNet.draws``): given, the rows' pass gathers what the pull needs and no second
    pass over (n, Z, K) follows the solve (``contracted_pull``: the same θ-gradient, which
    holds only if act_next was drawn with this η).

    A pessimistic model (``model.support.beta`` > 0) solves with P̂′ = diag(1 − λ)P̂ and
    r′ = r + γλV_halt, and its surrogate adds, per row, −γμᵢ((P̂q)ᵢ − V_halt) ∂λᵢ/∂a to
    the P̂ term's pull, which it scales by (1 − λᵢ).

    Long because Algorithm 1's lines run here in their order on shared intermediates
    (rows, leak, P̂′, q, μ); the per-variant parts are ``Variant.rows`` and ``p_term``.
    """
    # The policy computes in float64; a float32 model takes its actions cast (differentiably).
    act_next, act_mu0 = act_next.to(model.dtype), act_mu0.to(model.dtype)
    with torch.no_grad():  # both variants' P̂ terms get their gradients in closed form
        eta = eta_next if variant.stochastic and act_next.requires_grad else None
        rows = variant.rows(model, act_next, k, with_rows, selection, eta)
        measure = model.support is not None and (model.pessimistic or with_support)
        lk = row_leak(model, act_next, grad=act_next.requires_grad) if measure else None
    eps0, halt0, u0 = initial_terms(model, act_mu0)
    vals = rows.vals
    # A sum is NaN or ±inf iff some term is (rows sum to ≤ 1, so no overflow): one reduction
    # instead of an (n, k) boolean mask.
    if not (bool(torch.isfinite(vals.sum())) and bool(torch.isfinite(eps0.sum()))):
        nan = torch.full((), float("nan"), dtype=vals.dtype, device=vals.device)
        nans = np.full(model.n, np.nan)
        return Evaluation(float("nan"), nan, nans, nans.copy(), rows.full)
    vals_np, cols_np = vals.cpu().numpy(), rows.cols.cpu().numpy()
    P = transition_matrix(vals_np, cols_np, model.n)
    r = model.rewards.detach().cpu().numpy().astype(np.float64)
    e0 = eps0.detach().cpu().numpy().astype(np.float64)
    P_solve, keep = P, None
    if model.pessimistic:
        assert lk is not None and model.support is not None
        lam = lk.lam.cpu().numpy().astype(np.float64)
        keep = 1.0 - lam
        # P̂′ shares P̂'s columns and row pointers: only the values are scaled.
        P_solve = transition_matrix(vals_np * keep[:, None].astype(vals_np.dtype), cols_np, model.n)
        r = r + model.gamma * model.support.halt_value * lam
    sol = (solver or make_solver()).solve(P_solve, model.gamma, r, e0)
    q, mu = sol.q, sol.mu
    value, tilt = variant.p_term(model, rows, P, q, mu, keep, lk, act_next)
    if keep is not None and model.support is not None:
        value += model.gamma * model.support.halt_value * float(mu @ (1.0 - keep))
    qt = torch.as_tensor(q, dtype=vals.dtype, device=vals.device)
    surrogate = eps0 @ qt + halt0 + value
    if tilt is not None:
        surrogate = surrogate + (tilt - tilt.detach())
    off = None
    if lk is not None and u0 is not None:
        live = (~model.terminal).cpu().numpy()
        off = off_data_share(
            float(u0), np.clip(mu, 0.0, None) * live, lk.u.cpu().numpy(), model.gamma
        )
    return Evaluation(
        j_hat=float(e0 @ q) + float(halt0.detach()),
        surrogate=surrogate,
        q=q,
        mu=mu,
        rows=rows.full,
        off_data=off,
        solve=sol.stats,
    )
