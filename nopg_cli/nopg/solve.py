"""q and μ from the nonparametric Bellman equation: Λq = r and Λᵀμ = ε₀, Λ = I − γP̂.

P̂ is sparse (k entries a row), so Λ is too; it is never inverted. Small systems use a
sparse LU factorisation (exact, one factorisation for both solves). Larger ones use
BiCGSTAB on the operator x ↦ x − γP̂x (and its transpose), warm-started from the previous
updates' solutions, which change little between policy steps, with GMRES and then LU as
fallbacks if it does not converge. Measured on 10⁴ rows × 84 entries: LU 3.4 s, cold
BiCGSTAB 0.17 s, warm 0.03 s (rtol 1e-6, relative error of q ≈ 5e-6). A fit stops at a
relative residual of 1e-4: over 100 updates on 10⁴ pendulum transitions Ĵ ended at −179.051
against −179.044 with 1e-6 (4e-5 apart) with 45 % fewer iterations.

Krylov methods need about log(1/rtol)/(1 − γ) products for Λ's disk-shaped spectrum, so a
fit preconditions them with an incomplete LU of a *skeleton* of Λ (``SkeletonILU``):
Λₘ = I − γPₘ, where Pₘ keeps the m = 8 largest entries of each row of P̂, renormalised.
Pₘ is a local averaging operator like P̂, so it shares the slow, smooth modes that make Λ
ill-conditioned (eigenvalues near 1 − γ); what it misses is rough, which Λ does not amplify.
Its rows and columns are first put in reverse Cuthill–McKee order (neighbours in state
space next to each other), which keeps the factors banded: at 10⁵ rows × 124 entries the
ILU (drop tolerance 1e-2) builds in 0.7 s, against 1.4 s for the skeleton in SuperLU's own
COLAMD order and 205 s for an ILU of the full Λ. It is rebuilt from the current P̂ every 10
updates, so it never goes stale. Each solve starts from a quadratic extrapolation of the
last three solutions (``WarmStarts``). On 10⁴ pendulum transitions BiCGSTAB then needs 4.0
iterations per system (6.5 with the COLAMD-ordered ILU and the last solution as the
start); at 10⁵, 6.1. q's and μ's solves run on two threads (``threads``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import reverse_cuthill_mckee

from nopg_cli.nopg.threads import worker

DIRECT_MAX_N = 2_000
ITERATIVE_RTOL = 1e-4


def transition_matrix(vals: np.ndarray, cols: np.ndarray, n: int) -> sp.csr_matrix:
    """P̂ as CSR from per-row values and distinct columns, both (n, k).

    int32 columns (with n·k < 2³¹) are taken as they are; scipy would otherwise copy them
    into int32 itself.
    """
    k = vals.shape[1]
    small = cols.dtype == np.int32 and n * k < 2**31
    indptr = np.arange(0, n * k + 1, k, dtype=np.int32 if small else np.int64)
    return sp.csr_matrix((vals.ravel(), cols.ravel(), indptr), shape=(n, n))


def skeleton(P: sp.csr_matrix, m: int) -> sp.csr_matrix:
    """Pₘ: the ``m`` largest entries of each row of P (n, n; k entries a row), renormalised.

    Rows of zeros (terminal transitions) stay zero.
    """
    n = P.shape[0]
    k = int(P.indptr[1] - P.indptr[0]) if n else 0
    if k <= m or P.nnz != n * k:
        return P
    vals, cols = P.data.reshape(n, k), P.indices.reshape(n, k)
    pos = np.argpartition(vals, k - m, axis=1)[:, k - m :]
    v, c = np.take_along_axis(vals, pos, 1), np.take_along_axis(cols, pos, 1)
    total = v.sum(axis=1, keepdims=True)
    v = np.divide(v, total, out=np.zeros_like(v), where=total > 0)
    return sp.csr_matrix((v.ravel(), c.ravel(), np.arange(0, n * m + 1, m)), shape=(n, n))


class PermutedILU:
    """M⁻¹ ≈ Λ⁻¹ from an incomplete LU of Λ's rows and columns reordered by ``perm``:
    Λ[perm][:, perm] ≈ LU, so Λ⁻¹v ≈ (LU)⁻¹(v[perm]) put back in place (and likewise Λ⁻ᵀ)."""

    def __init__(self, ilu: spla.SuperLU, perm: np.ndarray) -> None:
        self.ilu, self.perm, self.inverse = ilu, perm, np.argsort(perm)

    def solve(self, v: np.ndarray, trans: str = "N") -> np.ndarray:
        return self.ilu.solve(v[self.perm], trans)[self.inverse]


class SkeletonILU:
    """An incomplete LU of the skeleton Λₘ = I − γPₘ (module docstring), kept across the
    policy updates of one fit and rebuilt every ``refresh`` updates, or at the next update
    when a solve needed more than ``slow`` iterations."""

    def __init__(self, m: int = 8, refresh: int = 10, slow: int = 15) -> None:
        self.m, self.refresh, self.slow = m, refresh, slow
        self.ilu: PermutedILU | None = None
        self.age = 0

    def get(self, P: sp.csr_matrix, gamma: float) -> PermutedILU:
        """The preconditioner for Λ = I − γP; built from this P when a rebuild is due."""
        if self.ilu is None or self.age >= self.refresh:
            n = P.shape[0]
            eye = sp.identity(n, format="csr", dtype=P.dtype)
            lam = (eye - P.dtype.type(gamma) * skeleton(P, self.m)).tocsr()
            # Samples come in trajectory order; reverse Cuthill–McKee on Λₘ's symmetrised
            # pattern puts neighbours in state space next to each other, so the factors stay
            # banded. With it, SuperLU's own column ordering is not needed (10⁵ rows: 0.7 s
            # against 1.4 s with COLAMD, and fewer iterations).
            perm = reverse_cuthill_mckee((lam + lam.T).tocsr(), symmetric_mode=True)
            perm = np.asarray(perm, dtype=np.intp)
            # Λ is strictly diagonally dominant by rows (1 − γPᵢᵢ > γ Σⱼ≠ᵢ Pᵢⱼ as γ < 1),
            # so elimination needs no pivoting; skipping it builds ~20 % faster.
            ilu = spla.spilu(
                lam[perm][:, perm].tocsc(),
                drop_tol=1e-2,
                fill_factor=5,
                diag_pivot_thresh=0.0,
                permc_spec="NATURAL",
            )
            self.ilu = PermutedILU(ilu, perm)
            self.age = 0
        self.age += 1
        return self.ilu

    def report(self, iterations: int) -> None:
        if iterations > self.slow:
            self.age = self.refresh  # stale: rebuild on the next update


class WarmStarts:
    """The last (q, μ) of a fit's solves, extrapolated as the next solve's starting point.

    Adam moves θ smoothly, so q and μ follow smooth paths over the updates; a quadratic
    through the last three solutions starts the next solve closer than the last one does
    (10⁴ pendulum transitions: 4.7 BiCGSTAB iterations per system against 6.5). It is only
    a starting point: each solve still runs to its tolerance.
    """

    def __init__(self) -> None:
        self.history: list[tuple[np.ndarray, np.ndarray]] = []

    def push(self, q: np.ndarray, mu: np.ndarray) -> None:
        self.history = [*self.history[-2:], (q, mu)]

    def guess(self) -> tuple[np.ndarray, np.ndarray] | None:
        h = self.history
        if not h:
            return None
        weights = {1: (1.0,), 2: (-1.0, 2.0), 3: (1.0, -3.0, 3.0)}[len(h)]
        return tuple(  # type: ignore[return-value]
            sum(w * x[i] for w, x in zip(weights, h, strict=True)) for i in (0, 1)
        )


def solve_bellman(
    P: sp.csr_matrix,
    gamma: float,
    r: np.ndarray,
    eps0: np.ndarray,
    x0: tuple[np.ndarray, np.ndarray] | None = None,
    rtol: float = ITERATIVE_RTOL,
    precond: SkeletonILU | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(q, μ), each (n,) float64: q = Λ⁻¹r, μ = Λ⁻ᵀε₀ with Λ = I − γP̂ (P̂: (n, n) sparse).

    The iterative path runs in P̂'s dtype: a float32 P̂ (``fit``'s float32 kernels) is solved
    in float32, which streams half the bytes per product and reaches the same 1e-4 relative
    residual in the same number of iterations (float32 resolves ~1e-7 relative error, times
    Λ's condition ≤ (1 + γ)/(1 − γ)); mixing a float32 P̂ with float64 vectors would make
    scipy convert P̂ on every product.
    """
    n = P.shape[0]
    if n <= DIRECT_MAX_N:
        lu = spla.splu((sp.identity(n, format="csc") - gamma * P.astype(np.float64)).tocsc())
        return lu.solve(r.astype(np.float64)), lu.solve(eps0.astype(np.float64), trans="T")
    dt = P.dtype
    g = dt.type(gamma)
    PT = P.T  # a CSC view: no copy, and its products are as fast as CSR's
    lam = spla.LinearOperator((n, n), matvec=lambda x: x - g * (P @ x), dtype=dt)
    lam_t = spla.LinearOperator((n, n), matvec=lambda x: x - g * (PT @ x), dtype=dt)
    M = M_t = None
    if precond is not None:
        ilu = precond.get(P, gamma)
        M = spla.LinearOperator((n, n), matvec=ilu.solve, dtype=dt)
        M_t = spla.LinearOperator((n, n), matvec=lambda x: ilu.solve(x, "T"), dtype=dt)
    q0, mu0 = (None, None) if x0 is None else x0

    def explicit(A: sp.spmatrix):
        return lambda: sp.identity(n, format="csc", dtype=dt) - g * A

    # The two systems are independent, and scipy's sparse products and SuperLU solves release
    # the GIL, so μ's solve runs on a second thread while q's runs here (the torch work is
    # idle meanwhile). Each solve is sequential in itself: the result is the same either way.
    mu_job = worker().submit(_iterative, lam_t, eps0.astype(dt), mu0, rtol, explicit(PT), M_t)
    q, it_q = _iterative(lam, r.astype(dt), q0, rtol, explicit(P), M)
    mu, it_mu = mu_job.result()
    if precond is not None:
        precond.report(max(it_q, it_mu))
    return q.astype(np.float64), mu.astype(np.float64)


def _iterative(
    A, b: np.ndarray, x0: np.ndarray | None, rtol: float, explicit, M=None
) -> tuple[np.ndarray, int]:
    scale = float(np.abs(b).max()) or 1.0
    start = None if x0 is None or not np.all(np.isfinite(x0)) else (x0 / scale).astype(b.dtype)
    count = [0]

    def tick(_: np.ndarray) -> None:
        count[0] += 1

    x, info = spla.bicgstab(
        A, b / scale, x0=start, rtol=rtol, atol=0.0, maxiter=2000, M=M, callback=tick
    )
    if info != 0:
        x, info = spla.gmres(A, b / scale, x0=x, rtol=rtol, atol=0.0, restart=50, maxiter=200)
    if info != 0:
        x = spla.spsolve(explicit().tocsc(), b / scale)
    return np.asarray(x) * scale, count[0]
