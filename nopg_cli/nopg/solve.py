"""q and μ from the nonparametric Bellman equation: Λq = r and Λᵀμ = ε₀, Λ = I − γP̂.

P̂ is sparse (k entries a row), so Λ is too; it is never inverted. Small systems use a
sparse LU factorisation (exact, one factorisation for both solves). Larger ones use
BiCGSTAB on the operator x ↦ x − γP̂x (and its transpose), warm-started from the previous
update's solution, which changes little between policy steps, with GMRES and then LU as
fallbacks if it does not converge. Measured on 10⁴ rows × 84 entries: LU 3.4 s, cold
BiCGSTAB 0.17 s, warm 0.03 s (rtol 1e-6, relative error of q ≈ 5e-6). A fit stops at a
relative residual of 1e-4: over 100 updates on 10⁴ pendulum transitions Ĵ ended at −179.051
against −179.044 with 1e-6 (4e-5 apart) with 45 % fewer iterations.

Krylov methods need about log(1/rtol)/(1 − γ) products for Λ's disk-shaped spectrum, so a
fit preconditions them with an incomplete LU of a *skeleton* of Λ (``SkeletonILU``):
Λₘ = I − γPₘ, where Pₘ keeps the m = 8 largest entries of each row of P̂, renormalised.
Pₘ is a local averaging operator like P̂, so it shares the slow, smooth modes that make Λ
ill-conditioned (eigenvalues near 1 − γ); what it misses is rough, which Λ does not amplify.
With a tenth of the entries its ILU builds ~20× faster than that of Λ (10⁴ rows × 91:
0.09 s against 1.7 s; 10⁵ × 124: the full ILU took 205 s) and costs half as much to apply,
so it is rebuilt from the current P̂ every 10 updates and never goes stale: 10⁴ pendulum
transitions over 100 updates needed 5.3 BiCGSTAB iterations per system, where an ILU of the
full Λ rebuilt every 50 updates needed 4.7 and cost 2.7× the time. q's and μ's solves run
on two threads (10⁵ rows: 951 → 697 ms per update).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

DIRECT_MAX_N = 2_000
ITERATIVE_RTOL = 1e-4


def transition_matrix(vals: np.ndarray, cols: np.ndarray, n: int) -> sp.csr_matrix:
    """P̂ as CSR from per-row values and distinct columns, both (n, k)."""
    k = vals.shape[1]
    indptr = np.arange(0, n * k + 1, k, dtype=np.int64)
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


class SkeletonILU:
    """An incomplete LU of the skeleton Λₘ = I − γPₘ (module docstring), kept across the
    policy updates of one fit and rebuilt every ``refresh`` updates, or at the next update
    when a solve needed more than ``slow`` iterations."""

    def __init__(self, m: int = 8, refresh: int = 10, slow: int = 15) -> None:
        self.m, self.refresh, self.slow = m, refresh, slow
        self.ilu: spla.SuperLU | None = None
        self.age = 0

    def get(self, P: sp.csr_matrix, gamma: float) -> spla.SuperLU:
        """The preconditioner for Λ = I − γP; built from this P when a rebuild is due."""
        if self.ilu is None or self.age >= self.refresh:
            n = P.shape[0]
            eye = sp.identity(n, format="csr", dtype=P.dtype)
            lam = (eye - P.dtype.type(gamma) * skeleton(P, self.m)).tocsc()
            # Λ is strictly diagonally dominant by rows (1 − γPᵢᵢ > γ Σⱼ≠ᵢ Pᵢⱼ as γ < 1),
            # so elimination needs no pivoting; skipping it builds ~20 % faster.
            self.ilu = spla.spilu(lam, drop_tol=1e-3, fill_factor=5, diag_pivot_thresh=0.0)
            self.age = 0
        self.age += 1
        return self.ilu

    def report(self, iterations: int) -> None:
        if iterations > self.slow:
            self.age = self.refresh  # stale: rebuild on the next update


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
    mu_job = _pool().submit(_iterative, lam_t, eps0.astype(dt), mu0, rtol, explicit(PT), M_t)
    q, it_q = _iterative(lam, r.astype(dt), q0, rtol, explicit(P), M)
    mu, it_mu = mu_job.result()
    if precond is not None:
        precond.report(max(it_q, it_mu))
    return q.astype(np.float64), mu.astype(np.float64)


_POOL: ThreadPoolExecutor | None = None


def _pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="nopg-solve")
    return _POOL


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
