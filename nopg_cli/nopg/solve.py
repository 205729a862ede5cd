"""q and μ from the nonparametric Bellman equation: Λq = r and Λᵀμ = ε₀, Λ = I − γP̂.

P̂ is sparse (k entries a row), so Λ is too; it is never inverted. A fit holds one
``Solver`` (``make_solver(SolverConfig)``): ``DirectSolver``, a sparse LU (exact, one
factorisation for both solves); ``KrylovSolver``, BiCGSTAB on the operator x ↦ x − γP̂x (and
its transpose), warm-started from the previous updates' solutions, which change little
between policy steps, with GMRES and then LU as fallbacks if it does not converge; and
``AutoSolver``, the default, which keeps the LU while its fill stays small and hands over to
Krylov once it does not. Each solve returns its ``SolveStats`` (method, iterations, fill,
seconds, and on request the residuals), so benchmarks time solvers without patching them.

What decides between them is the LU's fill, not n (benchmarks/results/solvers.md, 30 updates
of real fits, both solvers on the same systems): at 200–300 rows with ≤ 12 000 entries in
L + U the LU costs about what Krylov does (~1 ms); at 729–2000 rows (mountaincar
demonstrations, 10³ random pendulum samples) its factors hold 3–8× Λ's entries and it costs
2–10× a warm Krylov solve, whose q and μ differ from the LU's by ≤ 4e-4 (relative). Measured
on 10⁴ rows × 84 entries: LU 3.4 s, cold BiCGSTAB 0.17 s, warm 0.03 s (rtol 1e-6, relative
error of q ≈ 5e-6). A fit stops at a relative residual of 1e-4: over 100 updates on 10⁴
pendulum transitions Ĵ ended at −179.051 against −179.044 with 1e-6 (4e-5 apart) with 45 %
fewer iterations.

Krylov methods need about log(1/rtol)/(1 − γ) products for Λ's disk-shaped spectrum, so a
fit preconditions them with an incomplete LU of a *skeleton* of Λ (``SkeletonILU``):
Λₘ = I − γPₘ, where Pₘ keeps the m largest entries of each row of P̂, renormalised
(m = k/6 within [8, 16]: ``skeleton_size``).
Pₘ is a local averaging operator like P̂, so it shares the slow, smooth modes that make Λ
ill-conditioned (eigenvalues near 1 − γ); what it misses is rough, which Λ does not amplify.
Its rows and columns are first put in reverse Cuthill–McKee order (neighbours in state
space next to each other), which keeps the factors banded: at 10⁵ rows × 124 entries the
ILU (drop tolerance 1e-2) builds in 0.7 s, against 1.4 s for the skeleton in SuperLU's own
COLAMD order and 205 s for an ILU of the full Λ. It is rebuilt from the current P̂ every 10
updates, so it never goes stale. Each solve starts from a quadratic
extrapolation of the last three solutions (``WarmStarts``). On 10⁴ pendulum transitions
(k = 91, m = 15) BiCGSTAB then needs about 4 iterations for q and 2.5 for μ (m = 8: 6.1
and 3.8; ``benchmarks/results/skeleton.md``). q's and μ's solves run on two threads
(``threads``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from scipy.sparse.csgraph import reverse_cuthill_mckee

from nopg_cli.errors import NopgError
from nopg_cli.nopg.threads import worker

SOLVERS = ("auto", "direct", "krylov")
DIRECT_MAX_N = 2_000
LU_MAX_FILL = 10_000  # where LU and Krylov cost the same: benchmarks/results/solvers.md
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
    vals = P.data.reshape(n, k)
    # torch's top-k, not numpy's argpartition: for m ≈ k/6 it is 6× faster (10⁴ × 92,
    # m = 15: 2 ms against 12.5).
    pos = torch.from_numpy(vals).topk(m, dim=1, sorted=False).indices.numpy()
    # Flat indices into P's arrays: 4× faster than take_along_axis at 10⁴ × 91.
    flat = (pos + (np.arange(n, dtype=np.intp) * k)[:, None]).ravel()
    v, c = P.data[flat].reshape(n, m), P.indices[flat].reshape(n, m)
    total = v.sum(axis=1, keepdims=True)
    v = np.divide(v, total, out=np.zeros_like(v), where=total > 0)
    return sp.csr_matrix((v.ravel(), c.ravel(), np.arange(0, n * m + 1, m)), shape=(n, n))


class PermutedILU:
    """M⁻¹ ≈ Λ⁻¹ from an incomplete LU of Λ's rows and columns reordered by ``perm``:
    Λ[perm][:, perm] ≈ LU, so Λ⁻¹v ≈ (LU)⁻¹(v[perm]) put back in place (and likewise Λ⁻ᵀ).
    m: the size of the skeleton it was built from."""

    def __init__(self, ilu: spla.SuperLU, perm: np.ndarray, m: int = 0) -> None:
        self.ilu, self.perm, self.inverse, self.m = ilu, perm, np.argsort(perm), m

    def solve(self, v: np.ndarray, trans: str = "N") -> np.ndarray:
        return self.ilu.solve(v[self.perm], trans)[self.inverse]


SKELETON_MIN, SKELETON_MAX = 8, 16


def skeleton_size(k: int) -> int:
    """m, the entries a row of the skeleton keeps, for a P̂ with k entries a row: k/6 within
    [8, 16].

    A larger skeleton is closer to P̂, so BiCGSTAB needs fewer iterations, but its ILU
    costs more to build and to apply. Measured on 30 updates of real fits, each system
    solved from the fit's own warm start (``benchmarks/results/skeleton.md``): at k ≈ 100
    (10⁴ pendulum transitions, 10 mountaincar demos) m = 15–16 cuts q's and μ's iterations
    by about a third (6.4 / 4.2 → 4.4 / 2.7 and 7.1 / 12.7 → 4.4 / 7.7) and the solve's
    path, its share of the builds included, by 11 % and 21 % (10⁵ rows, m = 16: 16 %);
    m = 24–32 gains no more, as it takes 1.5× as long to build. At
    k ≈ 25 (two mountaincar demos, 10³ pendulum samples) m barely changes the iterations
    and a larger skeleton only costs its build, so 8 stays.
    """
    return min(SKELETON_MAX, max(SKELETON_MIN, k // 6))


def skeleton_ilu(P: sp.csr_matrix, gamma: float, m: int | None = None) -> PermutedILU:
    """An incomplete LU of the skeleton Λₘ = I − γPₘ (module docstring); m: the skeleton's
    entries a row (None: ``skeleton_size`` of P's)."""
    n = P.shape[0]
    k = int(P.indptr[1] - P.indptr[0]) if n else 0
    m = skeleton_size(k) if m is None else m
    eye = sp.identity(n, format="csr", dtype=P.dtype)
    lam = (eye - P.dtype.type(gamma) * skeleton(P, m)).tocsr()
    # Samples come in trajectory order; reverse Cuthill–McKee on Λₘ's symmetrised pattern
    # puts neighbours in state space next to each other, so the factors stay banded. With
    # it, SuperLU's own column ordering is not needed (10⁵ rows: 0.7 s against 1.4 s with
    # COLAMD, and fewer iterations).
    perm = reverse_cuthill_mckee((lam + lam.T).tocsr(), symmetric_mode=True)
    perm = np.asarray(perm, dtype=np.intp)
    # Λ is strictly diagonally dominant by rows (1 − γPᵢᵢ > γ Σⱼ≠ᵢ Pᵢⱼ as γ < 1), so
    # elimination needs no pivoting; skipping it builds ~20 % faster.
    ilu = spla.spilu(
        lam[perm][:, perm].tocsc(),
        drop_tol=1e-2,
        fill_factor=5,
        diag_pivot_thresh=0.0,
        permc_spec="NATURAL",
    )
    return PermutedILU(ilu, perm, m)


class SkeletonILU:
    """The preconditioner of one fit's updates: a ``skeleton_ilu``, kept across its policy
    updates and rebuilt from the current P̂ every ``refresh`` updates, or at the next update
    when a solve needed more than ``slow`` iterations. m: the skeleton's entries a row
    (None: ``skeleton_size`` of P̂'s at each build).

    The build runs inside the update that needs it. A background build on its own thread
    made the solve itself faster but a whole update not measurably so (the build's CPU time
    competed with the torch work, ``benchmarks/notes/skeleton.md``), and one CI run of the
    SIGTERM tests hung with it in place: not worth a second thread.
    """

    def __init__(self, m: int | None = None, refresh: int = 10, slow: int = 15) -> None:
        self.m, self.refresh, self.slow = m, refresh, slow
        self.ilu: PermutedILU | None = None
        self.age = 0  # updates the current ILU has served

    def get(self, P: sp.csr_matrix, gamma: float) -> PermutedILU:
        """The preconditioner for Λ = I − γP; built from this P when a rebuild is due."""
        if self.ilu is None or self.age >= self.refresh:
            self.ilu, self.age = skeleton_ilu(P, gamma, self.m), 0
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


@dataclass(frozen=True)
class SolverConfig:
    """How a fit solves Λq = r and Λᵀμ = ε₀ (``FitConfig.solver`` picks ``method``).

    method: "direct" (sparse LU, exact), "krylov" (preconditioned, warm-started BiCGSTAB to
    ``rtol``) or "auto": direct while n ≤ ``direct_max_n`` and the LU stays sparse — the
    first factorisation whose L + U hold more than ``lu_max_fill`` entries switches the fit to
    Krylov for good (``AutoSolver``). residuals: also measure each solve's relative
    residuals (two extra products; benchmarks and tests).
    """

    method: str = "auto"
    rtol: float = ITERATIVE_RTOL
    direct_max_n: int = DIRECT_MAX_N
    lu_max_fill: int = LU_MAX_FILL
    residuals: bool = False

    def __post_init__(self) -> None:
        if self.method not in SOLVERS:
            raise NopgError(f"solver must be one of {', '.join(SOLVERS)}, not {self.method!r}")
        if not 0.0 < self.rtol < 1.0:
            raise NopgError(f"solver rtol must be in (0, 1), not {self.rtol}")


@dataclass(frozen=True)
class SolveStats:
    """One solve of both systems: the method used, BiCGSTAB iterations (the larger of q's and
    μ's; 0 for LU), the LU's fill nnz(L) + nnz(U) (0 for Krylov), wall seconds, and the
    relative residuals ‖Λq − r‖/‖r‖ and ‖Λᵀμ − ε₀‖/‖ε₀‖ (NaN unless asked for)."""

    method: str
    iterations: int
    fill: int
    seconds: float
    residual_q: float = math.nan
    residual_mu: float = math.nan


@dataclass(frozen=True)
class Solution:
    """q and μ, each (n,) float64, and how they were found."""

    q: np.ndarray
    mu: np.ndarray
    stats: SolveStats


class Solver(Protocol):
    """Solves the Bellman pair for one fit; may keep state across its updates."""

    def solve(self, P: sp.csr_matrix, gamma: float, r: np.ndarray, eps0: np.ndarray) -> Solution:
        """P: (n, n) sparse P̂; r, eps0: (n,). Returns q = Λ⁻¹r, μ = Λ⁻ᵀε₀, Λ = I − γP̂."""
        ...

    def accept(self, q: np.ndarray, mu: np.ndarray) -> None:
        """The policy stepped from the parameters these were solved for (warm starts)."""
        ...

    def reset(self) -> None:
        """The policy jumped (restored or restarted): forget what the last steps carried."""
        ...


class DirectSolver:
    """Sparse LU of Λ (SuperLU, COLAMD ordering), one factorisation for both solves; exact,
    in float64 whatever P̂'s dtype. Stateless."""

    def __init__(self, residuals: bool = False) -> None:
        self.residuals = residuals

    def solve(self, P: sp.csr_matrix, gamma: float, r: np.ndarray, eps0: np.ndarray) -> Solution:
        t = time.perf_counter()
        n = P.shape[0]
        lam = (sp.identity(n, format="csc") - gamma * P.astype(np.float64)).tocsc()
        lu = spla.splu(lam)
        q = lu.solve(r.astype(np.float64))
        mu = lu.solve(eps0.astype(np.float64), trans="T")
        fill = int(lu.L.nnz + lu.U.nnz)
        return _solution(q, mu, "direct", 0, fill, t, P, gamma, r, eps0, self.residuals)

    def accept(self, q: np.ndarray, mu: np.ndarray) -> None:
        pass

    def reset(self) -> None:
        pass


class KrylovSolver:
    """BiCGSTAB on x ↦ x − γP̂x and its transpose in P̂'s dtype, preconditioned by a
    ``SkeletonILU`` and started from ``WarmStarts``' extrapolation (module docstring), with
    GMRES and then LU as fallbacks. μ's solve runs on a second thread."""

    def __init__(self, rtol: float = ITERATIVE_RTOL, residuals: bool = False) -> None:
        self.rtol, self.residuals = rtol, residuals
        self.precond = SkeletonILU()
        self.warm = WarmStarts()

    def solve(self, P: sp.csr_matrix, gamma: float, r: np.ndarray, eps0: np.ndarray) -> Solution:
        t = time.perf_counter()
        q, mu, its = solve_iterative(P, gamma, r, eps0, self.warm.guess(), self.rtol, self.precond)
        return _solution(q, mu, "krylov", its, 0, t, P, gamma, r, eps0, self.residuals)

    def accept(self, q: np.ndarray, mu: np.ndarray) -> None:
        self.warm.push(q, mu)

    def reset(self) -> None:
        self.warm = WarmStarts()  # the preconditioner is still a good one: kept


class AutoSolver:
    """``SolverConfig.method == "auto"``: exact LU while it is cheap, Krylov once it is not.

    An LU's cost is set by its fill, not by n (benchmarks/results/solvers.md): at 300 rows
    with 12 000 entries in L + U it costs what a warm Krylov solve does; on four mountaincar
    demonstrations (1439 rows, k = 40) its factors hold 5× Λ's entries and it costs 4.5×.
    So the fill of each factorisation is measured, and the first one above
    ``lu_max_fill`` hands the rest of the fit to Krylov, which the warm starts (fed all
    along) then start well. The choice depends only on P̂'s sparsity pattern, never on a
    clock, so a seeded fit is reproducible.
    """

    def __init__(self, cfg: SolverConfig) -> None:
        self.cfg = cfg
        self.direct = DirectSolver(cfg.residuals)
        self.krylov = KrylovSolver(cfg.rtol, cfg.residuals)
        self.use_krylov = False

    def solve(self, P: sp.csr_matrix, gamma: float, r: np.ndarray, eps0: np.ndarray) -> Solution:
        if self.use_krylov or P.shape[0] > self.cfg.direct_max_n:
            return self.krylov.solve(P, gamma, r, eps0)
        sol = self.direct.solve(P, gamma, r, eps0)
        self.use_krylov = sol.stats.fill > self.cfg.lu_max_fill
        return sol

    def accept(self, q: np.ndarray, mu: np.ndarray) -> None:
        self.krylov.accept(q, mu)

    def reset(self) -> None:
        self.krylov.reset()


def make_solver(cfg: SolverConfig | None = None) -> Solver:
    """A fresh solver for one fit (or one evaluation) from its settings."""
    cfg = cfg or SolverConfig()
    if cfg.method == "direct":
        return DirectSolver(cfg.residuals)
    if cfg.method == "krylov":
        return KrylovSolver(cfg.rtol, cfg.residuals)
    return AutoSolver(cfg)


def _solution(q, mu, method, its, fill, t0, P, gamma, r, eps0, residuals) -> Solution:
    seconds = time.perf_counter() - t0
    res_q = res_mu = math.nan
    if residuals:
        P64 = P.astype(np.float64)
        res_q = _relative(q - gamma * (P64 @ q), r)
        res_mu = _relative(mu - gamma * (P64.T @ mu), eps0)
    return Solution(q, mu, SolveStats(method, its, fill, seconds, res_q, res_mu))


def _relative(lhs: np.ndarray, b: np.ndarray) -> float:
    b = np.asarray(b, dtype=np.float64)
    return float(np.linalg.norm(lhs - b) / (np.linalg.norm(b) or 1.0))


def bellman_operators(P: sp.csr_matrix, gamma: float, ilu: PermutedILU | None = None):
    """(Λ, Λᵀ, M, Mᵀ) as scipy LinearOperators in P's dtype: x ↦ x − γP̂x and its
    transpose, and the preconditioner ``ilu``'s solves (None, None without one)."""
    n, dt = P.shape[0], P.dtype
    g = dt.type(gamma)
    PT = P.T  # a CSC view: no copy, and its products are as fast as CSR's
    lam = spla.LinearOperator((n, n), matvec=lambda x: x - g * (P @ x), dtype=dt)
    lam_t = spla.LinearOperator((n, n), matvec=lambda x: x - g * (PT @ x), dtype=dt)
    if ilu is None:
        return lam, lam_t, None, None
    M = spla.LinearOperator((n, n), matvec=ilu.solve, dtype=dt)
    M_t = spla.LinearOperator((n, n), matvec=lambda x: ilu.solve(x, "T"), dtype=dt)
    return lam, lam_t, M, M_t


def solve_iterative(
    P: sp.csr_matrix,
    gamma: float,
    r: np.ndarray,
    eps0: np.ndarray,
    x0: tuple[np.ndarray, np.ndarray] | None = None,
    rtol: float = ITERATIVE_RTOL,
    precond: SkeletonILU | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """(q, μ, iterations): q = Λ⁻¹r, μ = Λ⁻ᵀε₀ (each (n,) float64) by preconditioned
    BiCGSTAB from x0; iterations is the larger of the two systems' counts.

    The solve runs in P̂'s dtype: a float32 P̂ (``fit``'s float32 kernels) is solved
    in float32, which streams half the bytes per product and reaches the same 1e-4 relative
    residual in the same number of iterations (float32 resolves ~1e-7 relative error, times
    Λ's condition ≤ (1 + γ)/(1 − γ)); mixing a float32 P̂ with float64 vectors would make
    scipy convert P̂ on every product.
    """
    n = P.shape[0]
    dt = P.dtype
    g = dt.type(gamma)
    PT = P.T
    ilu = None if precond is None else precond.get(P, gamma)
    lam, lam_t, M, M_t = bellman_operators(P, gamma, ilu)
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
    return q.astype(np.float64), mu.astype(np.float64), max(it_q, it_mu)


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
