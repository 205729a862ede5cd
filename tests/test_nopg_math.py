"""Tier (a) and (b): the sparse NOPG math against a naive dense loop, and autograd against
finite differences."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nopg_cli.errors import NopgError
from nopg_cli.nopg.bandwidth import action_widening, cross_validate, silverman
from nopg_cli.nopg.kernels import epsilon, log_gauss
from nopg_cli.nopg.neighbours import state_neighbours
from nopg_cli.nopg.objective import (
    Model,
    build_model,
    deterministic_rows,
    evaluate,
    initial_weights,
    transition_rows,
)
from nopg_cli.nopg.solve import transition_matrix
from nopg_cli.nopg.sparse import choose_k, mean_kl_per_k, renormalised_top
from nopg_cli.nopg.variants import VARIANTS
from nopg_cli.policy import make_policy

F64 = torch.float64


def tiny_data(n=14, ds=2, da=1, seed=0, terminal_every=5):
    rng = np.random.default_rng(seed)
    S = rng.normal(size=(n, ds))
    A = rng.uniform(-1, 1, size=(n, da))
    S2 = S + 0.3 * rng.normal(size=(n, ds))
    R = -np.sum(S**2, axis=1) - 0.1 * np.sum(A**2, axis=1)
    T = np.zeros(n, dtype=bool)
    T[::terminal_every] = True
    mu0 = rng.normal(size=(3, ds))
    return S, A, R, S2, T, mu0


def gauss_pdf(x, y, h):
    """Naive product Gaussian, one pair of points at a time."""
    out = 1.0
    for d in range(len(h)):
        out *= math.exp(-0.5 * ((x[d] - y[d]) / h[d]) ** 2) / (math.sqrt(2 * math.pi) * h[d])
    return out


def top_k(eps: torch.Tensor, idx: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference: each row's k largest weights renormalised (m, k), and their sample
    indices (m, k); eps, idx: (m, K). Differentiable in ``eps``."""
    vals, pos, _ = renormalised_top(eps, k)
    return vals, torch.gather(idx, 1, pos)


def reference_rows(model: Model, act_next: torch.Tensor, k: int):
    """Reference: P̂'s kept entries (n, k) and sample indices (n, k) with their autograd
    graph (the thesis' rows; ``evaluate`` builds them without one and takes the gradient in
    closed form). act_next: (n, Z, dA)."""
    if act_next.shape[1] == 1:
        vals, pos = deterministic_rows(model, act_next, k)
        cols = torch.gather(model.next_nb.idx, 1, pos)
    else:
        vals, cols = top_k(transition_rows(model, act_next), model.next_nb.idx, k)
    # Multiplying terminal rows by 0 (rather than zeroing the full rows first) keeps top_k's
    # division by a clamped zero sum out of the backward pass.
    return vals * (~model.terminal).to(vals.dtype).unsqueeze(1), cols


def naive_nopg(S, A, R, S2, T, mu0, h_s, h_a, gamma, act_next, act0):
    """Thesis equations 34/46, 47, 50, 38, 43 with plain loops and dense inverses;
    act_next (n, Z, dA), act0 (N0, Z, dA): the policy's actions (Z draws for NOPG-S, whose
    ε is the mean of the draws' normalised kernels, Eq. 46)."""
    n = len(S)

    def eps(s, acts):
        rows = []
        for a in acts:
            w = np.array([gauss_pdf(s, S[j], h_s) * gauss_pdf(a, A[j], h_a) for j in range(n)])
            rows.append(w / w.sum())
        return np.mean(rows, axis=0)

    P = np.zeros((n, n))
    for i in range(n):
        if not T[i]:
            P[i] = eps(S2[i], act_next[i])
    eps0 = np.mean([eps(s, a) for s, a in zip(mu0, act0, strict=True)], axis=0)
    lam = np.eye(n) - gamma * P
    q = np.linalg.inv(lam) @ R
    mu = np.linalg.inv(lam).T @ eps0
    return P, q, mu, float(eps0 @ q)


def setup_model(S, A, R, S2, T, mu0, h_s, h_a, gamma, K):
    next_nb = state_neighbours(S, S2, h_s, K)
    mu0_nb = state_neighbours(S, mu0, h_s, K)
    return build_model(
        torch.as_tensor(A, dtype=F64),
        torch.as_tensor(R, dtype=F64),
        torch.as_tensor(T),
        next_nb,
        mu0_nb,
        torch.as_tensor(h_a, dtype=F64),
        gamma,
    )


def test_log_gauss_matches_scipy_density():
    from scipy.stats import multivariate_normal

    x = np.array([[0.3, -1.2], [2.0, 0.1]])
    h = np.array([0.5, 2.0])
    ours = log_gauss(torch.as_tensor(x), torch.as_tensor(h)).numpy()
    ref = multivariate_normal(mean=[0, 0], cov=np.diag(h**2)).logpdf(x)
    np.testing.assert_allclose(ours, ref, rtol=1e-12)


def test_tiny_bandwidth_gives_no_nan():
    log_psi = torch.tensor([[-1e6, -2e6, -3e6]], dtype=F64)
    nbr = torch.tensor([[[0.0], [1.0], [2.0]]], dtype=F64)
    e = epsilon(log_psi, nbr, torch.tensor([[[5.0]]], dtype=F64), torch.tensor([1e-9], dtype=F64))
    assert torch.isfinite(e).all()
    assert float(e.sum()) == pytest.approx(1.0)


@pytest.mark.parametrize("variant", ["d", "s"])
def test_sparse_model_equals_dense_loop(variant):
    S, A, R, S2, T, mu0 = tiny_data()
    h_s, h_a, gamma = np.array([0.7, 0.9]), np.array([0.4]), 0.9
    net = make_policy(variant, S, np.array([-1.0]), np.array([1.0]), seed=3)
    n = len(S)
    model = setup_model(S, A, R, S2, T, mu0, h_s, h_a, gamma, K=n)
    gen = torch.Generator().manual_seed(2)
    z = 4 if variant == "s" else 1  # NOPG-S: its own Z draws, not the mean action
    eta = torch.randn((n, z, 1), generator=gen, dtype=F64) if variant == "s" else None
    eta0 = torch.randn((len(mu0), z, 1), generator=gen, dtype=F64) if variant == "s" else None
    with torch.no_grad():
        act_next = net.draws(torch.as_tensor(S2), eta)
        act0 = net.draws(torch.as_tensor(mu0), eta0)
        ev = evaluate(model, VARIANTS[variant], act_next, act0, k=n)
        rows = VARIANTS[variant].rows(model, act_next, n, False, None)  # evaluate's own rows
    P = transition_matrix(rows.vals.numpy(), rows.cols.numpy(), n).toarray()
    P_ref, q_ref, mu_ref, J_ref = naive_nopg(
        S, A, R, S2, T, mu0, h_s, h_a, gamma, act_next.numpy(), act0.numpy()
    )
    if variant == "s":  # the draws differ, so Eq. 46's mean is not one draw's row
        assert not np.allclose(act_next[:, 0].numpy(), act_next[:, 1].numpy())
    np.testing.assert_allclose(P, P_ref, atol=1e-8, rtol=0)
    np.testing.assert_allclose(ev.q, q_ref, atol=1e-8, rtol=1e-8)
    np.testing.assert_allclose(ev.mu, mu_ref, atol=1e-8, rtol=1e-8)
    assert ev.j_hat == pytest.approx(J_ref, abs=1e-8, rel=1e-8)
    assert np.allclose(P[T], 0.0) and np.allclose(P[~T].sum(axis=1), 1.0)


def test_stochastic_epsilon_is_mean_over_draws():
    S, A, R, S2, T, mu0 = tiny_data(n=10)
    h_a = torch.tensor([0.3], dtype=F64)
    nb = state_neighbours(S, S2, np.array([0.6, 0.6]), 10)
    acts = torch.as_tensor(np.random.default_rng(1).uniform(-1, 1, (10, 4, 1)))
    nbr = torch.as_tensor(A)[nb.idx]
    per_draw = [epsilon(nb.log_psi, nbr, acts[:, z : z + 1], h_a) for z in range(4)]
    torch.testing.assert_close(epsilon(nb.log_psi, nbr, acts, h_a), sum(per_draw) / 4)


@pytest.mark.parametrize("variant", ["d", "s"])
def test_gradient_matches_finite_differences(variant):
    S, A, R, S2, T, mu0 = tiny_data(n=30, seed=2)
    h_s, h_a, gamma = np.array([0.6, 0.8]), np.array([0.35]), 0.95
    model = setup_model(S, A, R, S2, T, mu0, h_s, h_a, gamma, K=12)
    net = make_policy(variant, S, np.array([-1.0]), np.array([1.0]), seed=5)
    gen = torch.Generator().manual_seed(0)
    eta_next = torch.randn((30, 5, 1), generator=gen, dtype=F64)
    eta0 = torch.randn((3, 5, 1), generator=gen, dtype=F64)
    params = list(net.parameters())
    k = 6

    def j_of(flat):
        torch.nn.utils.vector_to_parameters(flat, params)
        with torch.no_grad():
            return evaluate(
                model,
                VARIANTS[variant],
                net.draws(torch.as_tensor(S2), eta_next),
                net.draws(torch.as_tensor(mu0), eta0),
                k,
            ).j_hat

    theta = torch.nn.utils.parameters_to_vector(params).detach().clone()
    torch.nn.utils.vector_to_parameters(theta, params)
    ev = evaluate(
        model,
        VARIANTS[variant],
        net.draws(torch.as_tensor(S2), eta_next),
        net.draws(torch.as_tensor(mu0), eta0),
        k,
    )
    grad = torch.autograd.grad(ev.surrogate, params)
    g = torch.cat([x.reshape(-1) for x in grad])
    assert g.norm() > 0
    rng = np.random.default_rng(0)
    for _ in range(4):
        v = torch.as_tensor(rng.normal(size=theta.shape))
        v = v / v.norm()
        e = 1e-6
        fd = (j_of(theta + e * v) - j_of(theta - e * v)) / (2 * e)
        analytic = float(g @ v)
        assert analytic == pytest.approx(fd, rel=1e-4, abs=1e-7 * max(1.0, abs(ev.j_hat)))


def test_kl_and_k_star():
    eps = torch.tensor([[0.7, 0.2, 0.1, 0.0], [0.25, 0.25, 0.25, 0.25]], dtype=F64)
    kl = mean_kl_per_k(eps)
    assert kl[-1] == pytest.approx(0.0, abs=1e-12)
    assert kl[0] == pytest.approx(-(math.log(0.7) + math.log(0.25)) / 2)
    assert torch.all(kl[:-1] >= kl[1:])
    assert choose_k(eps, 1e-9) == 4
    assert choose_k(eps, float(kl[1]) + 1e-12) == 2


def test_top_k_renormalises_and_keeps_largest():
    eps = torch.tensor([[0.1, 0.5, 0.4]], dtype=F64)
    idx = torch.tensor([[7, 8, 9]])
    vals, cols = top_k(eps, idx, 2)
    order = torch.argsort(cols, dim=1)  # the kept entries come in no particular order
    assert torch.gather(cols, 1, order).tolist() == [[8, 9]]
    torch.testing.assert_close(
        torch.gather(vals, 1, order), torch.tensor([[5 / 9, 4 / 9]], dtype=F64)
    )


@pytest.mark.parametrize("k", [3, 7, 12])
def test_deterministic_fast_path_equals_top_k_of_full_rows(k):
    """NOPG-D's softmax over the top-k logits = renormalised top k of the full rows."""
    S, A, R, S2, T, mu0 = tiny_data(n=12, seed=3)
    model = setup_model(S, A, R, S2, T, mu0, np.array([0.7, 0.9]), np.array([0.4]), 0.9, K=10)
    assert bool(model.terminal.any())  # the fast path must zero terminal rows too
    net = make_policy("d", S, np.array([-1.0]), np.array([1.0]), seed=3)
    with torch.no_grad():
        act_next = net.draws(torch.as_tensor(S2), None)
    gains = act_next.clone().requires_grad_(True)
    fast_vals, fast_cols = reference_rows(model, gains, k)
    ref_vals, ref_cols = top_k(transition_rows(model, act_next), model.next_nb.idx, k)
    ref_vals = ref_vals * (~model.terminal).to(F64).unsqueeze(1)
    dense_fast = torch.zeros(model.n, model.n, dtype=F64).scatter_add(1, fast_cols, fast_vals)
    dense_ref = torch.zeros(model.n, model.n, dtype=F64).scatter_add(1, ref_cols, ref_vals)
    torch.testing.assert_close(dense_fast, dense_ref, rtol=1e-12, atol=1e-14)
    (g,) = torch.autograd.grad(dense_fast.sum(), gains)
    assert torch.isfinite(g).all()


@pytest.mark.parametrize("variant", ["d", "s", "s-contracted"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("da", [1, 2])
def test_closed_form_gradient_equals_autograd_through_rows(variant, dtype, da):
    """Both variants' closed-form P̂ gradients (policy_pull, stochastic_pull, and NOPG-S's
    contracted_pull when the draws' noise is passed) = autograd of γ μ̄ᵀP̂(θ)q̄ through the
    top-k rows, with terminal rows, k < K and actions far from 0."""
    contracted = variant == "s-contracted"
    variant = variant[0]
    S, A, R, S2, T, mu0 = tiny_data(n=40, da=da, seed=4)
    A = A + 30.0  # actions far from 0, as volts or torques are
    h_a = np.full(da, 0.5)
    model = setup_model(S, A, R, S2, T, mu0, np.array([0.7, 0.9]), h_a, 0.9, K=16)
    model = model.to(None, dtype)
    net = make_policy(variant, S, np.full(da, 29.0), np.full(da, 31.0), seed=1)
    params = list(net.parameters())
    next_s, mu0_s = torch.as_tensor(S2), torch.as_tensor(mu0)
    gen = torch.Generator().manual_seed(0)
    z = 1 if variant == "d" else 5
    eta_next = torch.randn((40, z, da), generator=gen, dtype=F64) if variant == "s" else None
    eta0 = torch.randn((3, z, da), generator=gen, dtype=F64) if variant == "s" else None
    k = 9
    act_next, act0 = net.draws(next_s, eta_next), net.draws(mu0_s, eta0)
    contract = eta_next if contracted else None
    ev = evaluate(model, VARIANTS[variant], act_next, act0, k, eta_next=contract)
    fast = torch.autograd.grad(ev.surrogate, params)
    # Reference: the same surrogate with the rows in the autograd graph.
    vals, cols = reference_rows(model, net.draws(next_s, eta_next).to(dtype), k)
    eps0 = initial_weights(model, net.draws(mu0_s, eta0).to(dtype))
    q, mu = (torch.as_tensor(x, dtype=dtype) for x in (ev.q, ev.mu))
    ref_value = eps0 @ q + model.gamma * (mu.unsqueeze(1) * vals * q[cols]).sum()
    ref = torch.autograd.grad(ref_value, params)
    assert float(ev.surrogate.detach()) == pytest.approx(float(ref_value.detach()), rel=1e-5)
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    for f, r in zip(fast, ref, strict=True):
        torch.testing.assert_close(f, r, rtol=tol, atol=tol * float(r.abs().max()))
    assert max(float(r.abs().max()) for r in ref) > 0


@pytest.mark.parametrize("draws", ["one", "alike", "spread", "close-float32"])
def test_contracted_pull_has_the_per_draw_gradient(draws):
    """NOPG-S's pull contracted over the draws (``contracted_pull``) gives the per-draw
    pull's θ-gradient, with a different action bandwidth per dimension, also where
    Σ(η − η̄)² vanishes (one draw, every draw alike) or nearly does in float32 (two draws
    7e-3 apart)."""
    S, A, R, S2, T, mu0 = tiny_data(n=30, da=2, seed=7)
    h_a = np.array([0.3, 1.7])
    model = setup_model(S, A, R, S2, T, mu0, np.array([0.7, 0.9]), h_a, 0.9, K=12)
    net = make_policy("s", S, np.full(2, -2.0), np.full(2, 2.0), seed=3)
    gen = torch.Generator().manual_seed(2)
    z = {"one": 1, "close-float32": 2, "spread": 3}.get(draws, 4)  # 3: 1/Z is inexact
    eta = torch.randn((30, z, 2), generator=gen, dtype=F64)
    if draws == "alike":
        eta = eta[:, :1].expand(30, z, 2).contiguous()
    if draws == "close-float32":
        eta = eta[:, :1] + torch.tensor([0.0, 7e-3], dtype=F64)[None, :, None]
        model = model.to(None, torch.float32)
    eta0 = torch.randn((3, z, 2), generator=gen, dtype=F64)
    next_s, mu0_s = torch.as_tensor(S2), torch.as_tensor(mu0)
    params = list(net.parameters())

    def grads(contracted):
        ev = evaluate(
            model, VARIANTS["s"], net.draws(next_s, eta), net.draws(mu0_s, eta0), 7,
            eta_next=eta if contracted else None,
        )  # fmt: skip
        return ev.j_hat, torch.autograd.grad(ev.surrogate, params)

    (j_ref, ref), (j_fast, fast) = grads(False), grads(True)
    # The same rows but for rounding: with the draws' noise, ε comes out of the moments'
    # product instead of a mean over the draws.
    tol = 1e-4 if draws == "close-float32" else 1e-9
    assert j_fast == pytest.approx(j_ref, rel=tol)
    assert max(float(r.abs().max()) for r in ref) > 0
    for f, r in zip(fast, ref, strict=True):
        torch.testing.assert_close(f, r, rtol=tol, atol=tol * float(r.abs().max()) + 1e-15)


def test_iterative_solver_matches_direct():
    from nopg_cli.nopg import solve

    rng = np.random.default_rng(0)
    n, k = 400, 12  # k > the skeleton's 8, so the preconditioner is a real approximation
    cols = np.stack([rng.choice(n, size=k, replace=False) for _ in range(n)])
    vals = rng.uniform(size=(n, k))
    vals /= vals.sum(axis=1, keepdims=True)
    P = transition_matrix(vals, cols, n)
    r, e0 = rng.normal(size=n), rng.uniform(size=n)
    exact = solve.DirectSolver(residuals=True).solve(P, 0.97, r, e0)
    q1, mu1 = exact.q, exact.mu
    assert exact.stats.method == "direct" and exact.stats.fill >= n
    assert exact.stats.residual_q < 1e-12 and exact.stats.residual_mu < 1e-12
    q2, mu2, _ = solve.solve_iterative(P, 0.97, r, e0, x0=(q1 * 0.9, mu1 * 1.1), rtol=1e-10)
    np.testing.assert_allclose(q2, q1, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(mu2, mu1, rtol=1e-7, atol=1e-7)
    # A preconditioner from a perturbed (older) matrix still gives the exact solution.
    pre = solve.SkeletonILU()
    old = transition_matrix(np.roll(vals, 1, axis=1), cols, n)
    pre.get(old, 0.97)
    q3, mu3, _ = solve.solve_iterative(P, 0.97, r, e0, rtol=1e-10, precond=pre)
    np.testing.assert_allclose(q3, q1, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(mu3, mu1, rtol=1e-7, atol=1e-7)
    # float32 kernels: the solve runs in float32 and still reaches the requested residual,
    # and the statistics it reports are the residuals one computes by hand.
    sol = solve.KrylovSolver(residuals=True).solve(P.astype(np.float32), 0.97, r, e0)
    q4, mu4 = sol.q, sol.mu
    assert q4.dtype == np.float64 and sol.stats.method == "krylov" and sol.stats.iterations > 0
    lam = sp.identity(n) - 0.97 * P
    res_q = np.linalg.norm(lam @ q4 - r) / np.linalg.norm(r)
    res_mu = np.linalg.norm(lam.T @ mu4 - e0) / np.linalg.norm(e0)
    assert res_q <= 2e-4 and res_mu <= 2e-4
    assert sol.stats.residual_q == pytest.approx(res_q, rel=1e-3)
    assert sol.stats.residual_mu == pytest.approx(res_mu, rel=1e-3)
    dense = np.eye(n) - 0.97 * P.toarray()
    np.testing.assert_allclose(dense @ q1, r, atol=1e-9)


def test_auto_solver_hands_over_to_krylov_when_the_lu_fills_in():
    """Direct while the LU's fill stays under the limit; the first factorisation above it
    hands every later solve to Krylov, started from the solutions accepted so far."""
    from nopg_cli.nopg import solve

    rng = np.random.default_rng(3)
    n, k = 300, 10
    cols = np.stack([rng.choice(n, size=k, replace=False) for _ in range(n)])
    vals = rng.uniform(size=(n, k))
    vals /= vals.sum(axis=1, keepdims=True)
    P = transition_matrix(vals, cols, n)
    r, e0 = rng.normal(size=n), rng.uniform(size=n)
    fill = solve.DirectSolver().solve(P, 0.9, r, e0).stats.fill
    roomy = solve.make_solver(solve.SolverConfig(lu_max_fill=fill))
    assert [roomy.solve(P, 0.9, r, e0).stats.method for _ in range(3)] == ["direct"] * 3
    tight = solve.make_solver(solve.SolverConfig(lu_max_fill=fill - 1))
    first = tight.solve(P, 0.9, r, e0)
    tight.accept(first.q, first.mu)
    second = tight.solve(P, 0.9, r, e0)
    assert (first.stats.method, second.stats.method) == ("direct", "krylov")
    assert second.stats.iterations <= 1  # warm-started from the exact solution
    np.testing.assert_allclose(second.q, first.q, rtol=1e-4, atol=1e-4 * np.abs(first.q).max())
    # Large systems never try the LU.
    small = solve.make_solver(solve.SolverConfig(direct_max_n=n - 1))
    assert small.solve(P, 0.9, r, e0).stats.method == "krylov"
    with pytest.raises(NopgError, match="solver must be one of"):
        solve.SolverConfig(method="cholesky")


def test_skeleton_ilu_approximates_the_inverse_in_original_order():
    """The RCM-permuted ILU is applied in the caller's order: on a P whose rows keep ≤ m
    entries the skeleton is P itself, so M⁻¹ ≈ Λ⁻¹ and M⁻ᵀ ≈ Λ⁻ᵀ closely."""
    from nopg_cli.nopg.solve import SkeletonILU

    rng = np.random.default_rng(1)
    n, k = 300, 4
    # Local averaging like P̂'s: each sample's k nearest on a line, in shuffled order.
    x = rng.permutation(n).astype(float)
    cols = np.argsort(np.abs(x[:, None] - x[None, :]), axis=1)[:, :k].astype(np.int32)
    vals = np.exp(-0.5 * (x[:, None] - x[cols]) ** 2)
    vals /= vals.sum(axis=1, keepdims=True)
    P = transition_matrix(vals, cols, n)
    assert P.indices.dtype == np.int32
    lam = (sp.identity(n) - 0.9 * P).toarray()
    M = SkeletonILU(m=8).get(P, 0.9)
    assert not np.array_equal(M.perm, np.arange(n))  # a real reordering is exercised
    v = rng.normal(size=n)
    np.testing.assert_allclose(lam @ M.solve(v), v, atol=0.05 * np.abs(v).max())
    np.testing.assert_allclose(lam.T @ M.solve(v, "T"), v, atol=0.05 * np.abs(v).max())


def test_skeleton_size_grows_with_the_rows_within_its_bounds():
    from nopg_cli.nopg.solve import SkeletonILU, skeleton_size

    assert [skeleton_size(k) for k in (4, 25, 48, 60, 91, 103, 128)] == [8, 8, 8, 10, 15, 16, 16]
    rng = np.random.default_rng(2)
    n, k = 200, 60
    cols = np.stack([rng.choice(n, size=k, replace=False) for _ in range(n)]).astype(np.int32)
    vals = rng.uniform(size=(n, k))
    vals /= vals.sum(axis=1, keepdims=True)
    assert SkeletonILU().get(transition_matrix(vals, cols, n), 0.9).m == 10
    assert SkeletonILU(m=8).get(transition_matrix(vals, cols, n), 0.9).m == 8


def _local_averaging(rng, n: int, k: int, shift: float = 0.0) -> sp.csr_matrix:
    """A P̂-like matrix: each of n points on a line averages over its k nearest."""
    x = rng.permutation(n).astype(float)
    cols = np.argsort(np.abs(x[:, None] - x[None, :]), axis=1)[:, :k].astype(np.int32)
    vals = np.exp(-0.5 * ((x[:, None] - x[cols]) / (2.0 + shift)) ** 2)
    vals /= vals.sum(axis=1, keepdims=True)
    return transition_matrix(vals, cols, n)


def test_preconditioner_is_rebuilt_from_the_current_p_on_a_fixed_schedule():
    """Built at the first update, rebuilt from that update's P after ``refresh`` updates,
    and at the next update after a slow solve."""
    from nopg_cli.nopg.solve import SkeletonILU, skeleton_ilu

    rng = np.random.default_rng(3)
    Ps = [_local_averaging(np.random.default_rng(4), 120, 20, 0.3 * t) for t in range(8)]
    pre = SkeletonILU(refresh=3)
    served = [pre.get(P, 0.9) for P in Ps]
    firsts = [i for i, ilu in enumerate(served) if i == 0 or ilu is not served[i - 1]]
    assert firsts == [0, 3, 6]
    v = rng.normal(size=120)
    for first in firsts:
        np.testing.assert_array_equal(served[first].solve(v), skeleton_ilu(Ps[first], 0.9).solve(v))
    slow = SkeletonILU(refresh=100)
    first = slow.get(Ps[0], 0.9)
    slow.report(iterations=slow.slow + 1)  # a slow solve: rebuilt at the next update
    assert slow.get(Ps[1], 0.9) is not first


def test_warm_starts_extrapolate_smooth_paths():
    from nopg_cli.nopg.solve import WarmStarts

    w = WarmStarts()
    assert w.guess() is None
    path = [(np.array([t * t, 1.0]), np.array([2.0 * t, -t])) for t in range(5)]
    w.push(*path[0])
    np.testing.assert_array_equal(w.guess()[0], path[0][0])  # one point: itself
    w.push(*path[1])
    np.testing.assert_array_equal(w.guess()[1], 2 * path[1][1] - path[0][1])  # linear
    for t in (2, 3):
        w.push(*path[t])
    q, mu = w.guess()  # a quadratic through the last three is exact on a quadratic path
    np.testing.assert_allclose(q, path[4][0])
    np.testing.assert_allclose(mu, path[4][1])


def test_skeleton_keeps_the_largest_entries_renormalised():
    from nopg_cli.nopg.solve import skeleton

    vals = np.zeros((10, 4))  # rows 1..9: terminal
    vals[0] = [0.1, 0.4, 0.2, 0.3]
    cols = np.tile([5, 6, 7, 8], (10, 1))
    Pm = skeleton(transition_matrix(vals, cols, 10), 2).toarray()
    expected = np.zeros((10, 10))
    expected[0, 6], expected[0, 8] = 0.4 / 0.7, 0.3 / 0.7
    np.testing.assert_allclose(Pm, expected, atol=1e-15)


def test_neighbours_are_the_largest_state_kernels():
    rng = np.random.default_rng(0)
    S, Q = rng.normal(size=(200, 3)), rng.normal(size=(20, 3))
    h = np.array([0.5, 1.0, 2.0])
    nb = state_neighbours(S, Q, h, 10)
    full = log_gauss(torch.as_tensor(Q[:, None] - S[None]), torch.as_tensor(h))
    best = torch.topk(full, 10, dim=1)
    assert set(nb.idx[0].tolist()) == set(best.indices[0].tolist())
    torch.testing.assert_close(torch.sort(nb.log_psi, 1).values, torch.sort(best.values, 1).values)


def test_bandwidths_are_positive_and_cv_beats_extremes():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(size=(300, 2)), np.full((300, 1), 3.0)], axis=1)
    h = cross_validate(x, np.random.default_rng(1), blocks=(2, 1))
    assert np.all(h > 0) and h[2] == 1.0  # constant dimension: documented fallback
    base = silverman(x[:, :2])
    assert 0.05 * base.min() <= h[:2].min() and h[:2].max() <= 1.5 * base.max() + 1e-12


def test_action_widening_bridges_sparse_actions():
    # Each state seen with actions ±2 only: a typical action needs a wide kernel.
    rng = np.random.default_rng(0)
    m, K = 50, 8
    log_psi = torch.zeros((m, K), dtype=F64)
    nbr = torch.as_tensor(np.tile([[-2.0], [2.0]], (m, K // 2, 1)), dtype=F64)
    c = action_widening(log_psi, nbr, np.array([0.05]), np.array([-2.0]), np.array([2.0]), rng)
    assert c.shape == (1,) and 0.05 * c[0] > 1.0
    # Densely demonstrated actions need no widening.
    nbr2 = torch.as_tensor(rng.uniform(-2, 2, size=(m, K, 1)))
    c2 = action_widening(log_psi, nbr2, np.array([2.0]), np.array([-2.0]), np.array([2.0]), rng)
    assert c2.tolist() == [1.0]


def test_truncation_bound_covers_the_missed_mass():
    from nopg_cli.nopg.objective import row_bound

    S, A, R, S2, T, mu0 = tiny_data(n=60, seed=4)
    h_s, h_a = np.array([0.5, 0.5]), np.array([0.3])
    full = setup_model(S, A, R, S2, T, mu0, h_s, h_a, 0.9, K=60)
    cut = setup_model(S, A, R, S2, T, mu0, h_s, h_a, 0.9, K=8)
    act = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (60, 1, 1)))
    assert torch.all(row_bound(full, act) == 0)
    # Unnormalised row mass over all n samples vs over the 8 candidates.
    lp = log_gauss(act - full.nbr_actions_next, full.h_a) + full.next_nb.log_psi
    lc = log_gauss(act - cut.nbr_actions_next, cut.h_a) + cut.next_nb.log_psi
    missed = 1 - torch.exp(torch.logsumexp(lc, 1) - torch.logsumexp(lp, 1))
    beta = row_bound(cut, act)
    assert torch.all(missed <= beta / (1 + beta) + 1e-12)
    assert float(missed.max()) > 1e-6  # the case is not trivial


def test_terminal_rows_do_not_disable_k_star():
    eps = torch.tensor([[0.9, 0.1, 0.0], [0.0, 0.0, 0.0]], dtype=F64)  # row 2 is terminal
    kl = mean_kl_per_k(eps)
    assert torch.isfinite(kl).all()
    assert choose_k(eps, 0.2) == 1


def heldout_loglik(x: np.ndarray, h: np.ndarray, folds: np.ndarray) -> float:
    """The plain reference: mean held-out log-likelihood of the product KDE with bandwidths
    h (d,), by folds (n,), every pair recomputed."""
    xt, ht = torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(h, dtype=torch.float64)
    total = 0.0
    for f in np.unique(folds):
        test, train = xt[folds == f], xt[folds != f]
        lp = log_gauss(test[:, None, :] - train[None, :, :], ht)
        total += float((torch.logsumexp(lp, dim=1) - np.log(len(train))).sum())
    return total / len(x)


@pytest.mark.parametrize("block", [(0, 2), (2, 3)])
def test_block_scores_are_heldout_logliks_per_factor(block):
    """CV's batched sweep gives each factor the likelihood the plain reference gives it."""
    from nopg_cli.nopg.bandwidth import CV_FACTORS, block_scores, floor_bandwidths

    rng = np.random.default_rng(4)
    x = np.column_stack(
        [rng.normal(size=300), rng.uniform(size=300), rng.choice([-1.0, 0, 1], 300)]
    )
    base = floor_bandwidths(silverman(x), x)
    factors = np.array([0.7, 0.7, 1.2])
    folds = rng.permutation(np.arange(300) % 5)
    got = block_scores(x, base, factors, block, folds)
    for t, f in enumerate(CV_FACTORS):
        trial = factors.copy()
        trial[block[0] : block[1]] = f
        want = heldout_loglik(x, floor_bandwidths(base * trial, x), folds)
        assert got[t] == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_worker_thread_survives_a_fork():
    """A process forked after the worker thread started (a benchmark pool forked from a
    test runner that fitted) gets a worker of its own instead of waiting on a thread that
    was not copied: the trust benchmark's quick run hung in CI without this."""
    import multiprocessing as mp

    from nopg_cli.nopg.threads import worker

    assert worker().submit(int, "7").result() == 7  # the parent's thread exists now
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        out = pool.apply_async(_doubled_in_child).get(timeout=60)
    np.testing.assert_array_equal(out, np.arange(5000) * 2)
    assert worker().submit(int, "8").result() == 8


def _doubled_in_child() -> np.ndarray:
    from nopg_cli.nopg.threads import worker

    return worker().submit(lambda r: r * 2, np.arange(5000)).result()


def test_a_carried_selection_of_rows_tied_at_the_boundary_is_a_top_k():
    """Rows whose k-th and (k+1)-th scores tie (all zeros, as NOPG-S's terminal rows; a few
    non-zero weights and the rest underflowed to 0) get a top k on every call, and an untied
    row keeps its choice beside them."""
    from nopg_cli.nopg.sparse import Selection

    scores = torch.tensor(
        [[0.0] * 6, [5.0, 4.0, 0.0, 0.0, 0.0, 0.0], [3.0, 1.0, 2.0, 0.0, 5.0, 4.0]]
    )
    sel = Selection()
    for step in range(3):
        got = sel.top(scores, 3).clone()
        vals = torch.gather(scores, 1, got)
        dropped = [[j for j in range(6) if j not in set(row.tolist())] for row in got]
        assert bool((torch.gather(scores, 1, torch.tensor(dropped)).amax(1) <= vals.amin(1)).all())
        assert set(got[1].tolist()) >= {0, 1}
        assert set(got[2].tolist()) == ({0, 4, 5} if step < 2 else {3, 4, 5})
        if step == 1:
            scores[2, 3] = 9.0  # a dropped score now beats a kept one


@given(
    m=st.integers(1, 3000),
    K=st.integers(2, 40),
    data=st.data(),
)
@settings(max_examples=40, deadline=None)
def test_a_carried_selection_is_always_the_top_k(m, K, data):
    """``Selection`` reuses a row's previous top k only while it is still the top k: over a
    sequence of small moves, a k change and NaN rows, its set equals a fresh selection's
    (scores without ties, so the top k is unique), a NaN counted as the largest score
    wherever it falls, so that the row's values show it."""
    from nopg_cli.nopg.sparse import Selection, top_positions

    seed = data.draw(st.integers(0, 2**16))
    gen = torch.Generator().manual_seed(seed)
    k = data.draw(st.integers(1, K - 1))
    sel = Selection()
    scores = torch.randn((m, K), generator=gen)
    chosen = torch.empty(0)
    for step in range(6):
        if step == 3:
            k = data.draw(st.integers(1, K - 1))
        if step == 4:  # a NaN among one row's kept scores and one among another's dropped
            scores[0, chosen[0, 0]] = float("nan")
            if m > 1:
                kept = set(chosen[m - 1].tolist())
                scores[m - 1, next(j for j in range(K) if j not in kept)] = float("nan")
        chosen = sel.top(scores, k)
        got = torch.sort(chosen, 1).values
        fresh = torch.sort(top_positions(scores, k), 1).values
        assert torch.equal(got, fresh)
        nan_rows = torch.isnan(scores).any(1)
        assert bool(torch.isnan(torch.gather(scores, 1, got)).any(1)[nan_rows].all())
        scores = scores + 0.05 * torch.randn((m, K), generator=gen)  # most rows keep their set
