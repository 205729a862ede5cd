"""The support measure and the pessimistic model (nopg/support.py): against a dense loop of
its equations, its gradient against finite differences, β = 0 against Eq. 34 bit for bit."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from nopg_cli.nopg.objective import evaluate
from nopg_cli.nopg.support import Support, action_floor, halt_value
from nopg_cli.nopg.variants import VARIANTS
from nopg_cli.policy import make_policy
from tests.test_nopg_math import F64, gauss_pdf, setup_model, tiny_data

D = VARIANTS["d"]


def naive_pessimistic(S, A, R, S2, T, mu0, h_s, h_a, sup, gamma, policy_np):
    """Eq. 34 rows leaking λ = β·clip((log τ − log d)/w, 0, 1) to a state worth V_halt, with
    d(s, a) = Σⱼ ψⱼ(s) exp(−½‖(aⱼ − a)/h_sup‖²), as plain loops and dense inverses."""
    n = len(S)
    h = sup.h.numpy()

    def row(s, start=False):
        a = policy_np(s)
        w = np.array([gauss_pdf(s, S[j], h_s) * gauss_pdf(a, A[j], h_a) for j in range(n)])
        psi = np.array([gauss_pdf(s, S[j], h_s) for j in range(n)])
        d = sum(psi[j] * math.exp(-0.5 * float(np.sum(((A[j] - a) / h) ** 2))) for j in range(n))
        # The start's decisions: the density of the action given the state.
        log_d, tau = (
            (math.log(d / psi.sum()), sup.log_tau_start) if start else (math.log(d), sup.log_tau)
        )
        lam = sup.beta * min(1.0, max(0.0, (tau - log_d) / sup.width))
        return w / w.sum(), lam

    P, r = np.zeros((n, n)), np.array(R, dtype=float)
    for i in range(n):
        if not T[i]:
            eps, lam = row(S2[i])
            P[i] = (1 - lam) * eps
            r[i] += gamma * lam * sup.halt_value
    starts = [row(s, start=True) for s in mu0]
    eps0 = np.mean([(1 - lam) * e for e, lam in starts], axis=0)
    c0 = np.mean([lam * sup.halt_value for _, lam in starts])
    inv = np.linalg.inv(np.eye(n) - gamma * P)
    q = inv @ r
    return q, inv.T @ eps0, float(eps0 @ q + c0)


def pessimistic_setup(variant, n=14, da=1, beta=0.8, seed=0):
    S, A, R, S2, T, mu0 = tiny_data(n=n, da=da, seed=seed)
    h_s, h_a, gamma = np.array([0.7, 0.9]), np.full(da, 0.4), 0.9
    model = setup_model(S, A, R, S2, T, mu0, h_s, h_a, gamma, K=n)
    # A threshold inside the data's range of log densities, a wide ramp: most rows leak part.
    sup = Support(
        h=torch.full((da,), 0.15, dtype=F64),
        log_tau=-1.0,
        width=4.0,
        beta=beta,
        halt_value=-5.0,
        log_tau_start=-0.5,
    )
    net = make_policy(variant, S, np.full(da, -1.0), np.full(da, 1.0), seed=3)
    return (S, A, R, S2, T, mu0, h_s, h_a, gamma), replace(model, support=sup), net


def test_pessimistic_model_equals_dense_loop():
    data, model, net = pessimistic_setup("d")
    S, A, R, S2, T, mu0, h_s, h_a, gamma = data
    n = len(S)
    with torch.no_grad():
        ev = evaluate(
            model, D, net.draws(torch.as_tensor(S2), None), net.draws(torch.as_tensor(mu0), None), n
        )

    def policy_np(s):
        with torch.no_grad():
            return net(torch.as_tensor(s[None], dtype=F64))[0].numpy()

    q, mu, j = naive_pessimistic(S, A, R, S2, T, mu0, h_s, h_a, model.support, gamma, policy_np)
    np.testing.assert_allclose(ev.q, q, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ev.mu, mu, rtol=1e-9, atol=1e-9)
    assert ev.j_hat == pytest.approx(j, rel=1e-9)
    # The test is not vacuous: some rows leak, and not all of them fully.
    assert 0.0 < ev.off_data < 1.0


@pytest.mark.parametrize("variant", ["d", "s", "s-contracted"])
@pytest.mark.parametrize("da", [1, 2])
def test_pessimistic_gradient_matches_finite_differences(variant, da):
    """The closed-form gradient (rows, leak and start terms) = central differences of Ĵ;
    for NOPG-S also with the pull contracted over the draws (``eta_next`` given)."""
    contracted = variant == "s-contracted"
    variant = variant[0]
    data, model, net = pessimistic_setup(variant, n=20, da=da, seed=2)
    S2, mu0 = torch.as_tensor(data[3]), torch.as_tensor(data[5])
    n = len(S2)
    gen = torch.Generator().manual_seed(0)
    z = 4
    eta = torch.randn((n, z, da), generator=gen, dtype=F64) if variant == "s" else None
    eta0 = torch.randn((len(mu0), z, da), generator=gen, dtype=F64) if variant == "s" else None

    def j_hat():
        with torch.no_grad():
            return evaluate(
                model, VARIANTS[variant], net.draws(S2, eta), net.draws(mu0, eta0), n
            ).j_hat

    ev = evaluate(
        model, VARIANTS[variant], net.draws(S2, eta), net.draws(mu0, eta0), n,
        eta_next=eta if contracted else None,
    )  # fmt: skip
    params = list(net.parameters())
    grads = torch.autograd.grad(ev.surrogate, params)
    rng = np.random.default_rng(0)
    checked = 0
    for p, g in zip(params, grads, strict=True):
        flat, gflat = p.data.view(-1), g.view(-1)
        for i in rng.choice(flat.numel(), size=min(4, flat.numel()), replace=False):
            old = float(flat[i])
            flat[i] = old + 1e-6
            up = j_hat()
            flat[i] = old - 1e-6
            down = j_hat()
            flat[i] = old
            fd = (up - down) / 2e-6
            assert float(gflat[i]) == pytest.approx(fd, rel=1e-4, abs=1e-7)
            checked += abs(fd) > 1e-4
    assert checked >= 3  # some of the checked components are not ~0


@pytest.mark.parametrize("variant", ["d", "s"])
def test_zero_pessimism_is_eq34_bit_for_bit(variant):
    _, model, net = pessimistic_setup(variant, beta=0.0)
    plain = replace(model, support=None)
    S2 = torch.as_tensor(tiny_data()[3])
    mu0 = torch.as_tensor(tiny_data()[5])
    gen = torch.Generator().manual_seed(0)
    eta = torch.randn((14, 3, 1), generator=gen, dtype=F64) if variant == "s" else None
    eta0 = torch.randn((3, 3, 1), generator=gen, dtype=F64) if variant == "s" else None
    out = []
    for m in (model, plain):
        ev = evaluate(m, VARIANTS[variant], net.draws(S2, eta), net.draws(mu0, eta0), 9)
        out.append((ev, torch.autograd.grad(ev.surrogate, list(net.parameters()))))
    (a, ga), (b, gb) = out
    assert a.j_hat == b.j_hat
    assert np.array_equal(a.q, b.q) and np.array_equal(a.mu, b.mu)
    for x, y in zip(ga, gb, strict=True):
        assert torch.equal(x, y)


def test_off_data_actions_are_rated_down_and_reported():
    """A policy pinned far from every demonstrated action leaks fully: Ĵ moves to the halt
    value and off_data is 1; the same data with β = 0 rate it as if it acted like them."""
    data, model, _ = pessimistic_setup("d", beta=1.0)
    S, A, R, S2, T, mu0, *_ = data
    n = len(S)
    far = torch.full((n, 1, 1), 25.0, dtype=F64)  # the data's actions lie in [−1, 1]
    far0 = torch.full((len(mu0), 1, 1), 25.0, dtype=F64)
    pess = evaluate(model, D, far, far0, n)
    plain = evaluate(
        replace(model, support=replace(model.support, beta=0.0)), D, far, far0, n, with_support=True
    )
    assert pess.j_hat == pytest.approx(model.support.halt_value)
    assert pess.off_data == pytest.approx(1.0)
    assert plain.off_data == pytest.approx(1.0)
    assert plain.j_hat > pess.j_hat + 1.0
    # Acting exactly as the data did, at their own states, is supported.
    own = torch.as_tensor(A, dtype=F64).unsqueeze(1)
    sup = replace(model.support, log_tau=-30.0, log_tau_start=-30.0)
    ev = evaluate(replace(model, support=sup), D, own, far0[:, :, :] * 0, n)
    assert ev.off_data == pytest.approx(0.0)


def test_action_floor_bridges_keyboard_levels_only():
    keys = np.array([[-1.0], [0.0], [0.0], [1.0], [0.0015], [-0.999]])
    np.testing.assert_allclose(action_floor(keys, np.array([2.0])), [0.25], rtol=0.01)
    smooth = np.random.default_rng(0).normal(size=(500, 1))
    assert action_floor(smooth, np.array([2.0]))[0] == 0.0
    assert action_floor(np.zeros((10, 1)), np.array([2.0]))[0] == 0.0


def test_halt_value_is_the_worst_outcome():
    one = [slice(0, 3)]
    steps = np.array([-1.0, -1.0, -1.0])
    cut, ended = np.array([False, False, False]), np.array([False, False, True])
    # Cut episodes hold their last reward forever: −1 a step is −1/(1 − γ).
    assert halt_value(steps, cut, one, 0.99, can_end=True) == pytest.approx(-100.0)
    assert halt_value(steps, ended, one, 0.5, can_end=False) == pytest.approx(-1.75)
    alive = np.array([0.97, 1.0, 0.98])
    assert halt_value(alive, cut, one, 0.99, can_end=True) == 0.0
    # Returns-to-go 98.01, 98.02 and 98 (= 0.98 held): the least of them.
    assert halt_value(alive, cut, one, 0.99, can_end=False) == pytest.approx(98.0)
    # The worst episode decides, wherever it stands.
    two = [slice(0, 3), slice(3, 6)]
    both = np.concatenate([alive, steps])
    assert halt_value(both, np.r_[cut, ended], two, 0.5, can_end=False) == pytest.approx(-1.75)


@pytest.mark.parametrize("precision", [(torch.float64, 20, 1e-12), (torch.float32, 7, 1e-5)])
@pytest.mark.parametrize("variant", ["d", "s", "s-contracted"])
def test_row_blocks_do_not_change_the_evaluation(variant, precision, monkeypatch):
    """The rows, leak and NOPG-S pull (per draw, or contracted over the draws) computed in
    blocks of a few rows (as n = 10⁴ runs) give the one-block result: values, q, μ and the
    policy gradient; also in float32 (rows shifted by their largest log ψ, ``next_shift``)
    with k < K kept entries."""
    from nopg_cli.nopg import objective

    contracted = variant == "s-contracted"
    variant = variant[0]

    dtype, k, tol = precision
    data, model, net = pessimistic_setup(variant, n=20, da=2, seed=4)
    model = model.to(None, dtype)
    assert (model.next_shift is not None) == (dtype == torch.float32)
    S2, mu0 = torch.as_tensor(data[3]), torch.as_tensor(data[5])
    gen = torch.Generator().manual_seed(1)
    z = 5 if variant == "s" else 1
    eta = torch.randn((len(S2), z, 2), generator=gen, dtype=F64) if variant == "s" else None
    eta0 = torch.randn((len(mu0), z, 2), generator=gen, dtype=F64) if variant == "s" else None

    def run():
        ev = evaluate(
            model, VARIANTS[variant], net.draws(S2, eta), net.draws(mu0, eta0), k,
            eta_next=eta if contracted else None,
        )  # fmt: skip
        return ev, torch.autograd.grad(ev.surrogate, list(net.parameters()))

    one, g_one = run()
    monkeypatch.setattr(objective, "CHUNK_ELEMENTS", 3 * z * 20)  # blocks of 3 rows
    assert len(objective.row_blocks(20, z * 20)) == 7
    blocks, g_blocks = run()
    assert blocks.j_hat == pytest.approx(one.j_hat, rel=tol)
    np.testing.assert_allclose(blocks.q, one.q, rtol=tol, atol=tol)
    np.testing.assert_allclose(blocks.mu, one.mu, rtol=tol, atol=tol)
    assert any(float(g.abs().max()) > 0 for g in g_one)
    for a, b in zip(g_blocks, g_one, strict=True):
        torch.testing.assert_close(a, b, rtol=100 * tol, atol=tol * float(b.abs().max()))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("variant", ["d", "s"])
def test_leak_skips_only_rows_it_can_prove_supported(variant, dtype, monkeypatch):
    """``row_leak`` takes the full log-sum-exp only where some draw's density over the
    first few candidates lies below log τ (``leaking_rows``); u, λ and ∂λ/∂a are what
    computing it for every row gives, with log τ inside the rows' densities so that rows
    are cleared by the prefix, cleared only by the full sum, or leak, in blocks of two rows
    (float32: with ``next_shift``)."""
    from nopg_cli.nopg import objective
    from nopg_cli.nopg.kernels import action_logits

    data, model, net = pessimistic_setup(variant, n=40, da=2, seed=5)
    model = model.to(None, dtype)
    S2 = torch.as_tensor(data[3])
    z = 4 if variant == "s" else 1
    gen = torch.Generator().manual_seed(3)
    eta = torch.randn((len(S2), z, 2), generator=gen, dtype=F64) if variant == "s" else None
    act = net.draws(S2, eta).detach().to(dtype)
    sup, nbr, K = model.support, model.nbr_actions_next, model.next_nb.k
    logits = action_logits(model.next_nb.log_psi, nbr, act, sup.h)  # (n, Z, K)
    shift = 0.0 if model.next_shift is None else model.next_shift.to(dtype).unsqueeze(1)
    log_d = torch.logsumexp(logits, dim=2) + shift
    tau = float(torch.quantile(log_d.min(1).values.double(), 0.4))
    sup = replace(sup, log_tau=tau, width=3.0)
    model = replace(model, support=sup)
    # The reference: every row's log-sum-exp.
    u_raw = (tau - log_d) / sup.width
    live = (~model.terminal).to(dtype)
    ramp = ((u_raw > 0) & (u_raw < 1)).to(dtype).unsqueeze(2)
    g = (torch.bmm(torch.softmax(logits, dim=2), nbr) - act) / (sup.h * sup.h)
    dlam = -(sup.beta / sup.width) * ramp * g * (live / z)[:, None, None]
    lam = (sup.beta * u_raw.clamp(0.0, 1.0)).mean(1) * live
    prefix = 3
    part = torch.logsumexp(logits[:, :, :prefix], dim=2) + shift
    kept = (part < tau + objective.LEAK_MARGIN + 1e-5 * abs(tau)).any(1)
    leaks = (u_raw > 0).any(1)
    # rows the prefix clears, rows only the full sum clears, and rows that leak
    assert int((~kept).sum()) > 0 and int((kept & ~leaks).sum()) > 0 and int(leaks.sum()) > 0
    assert int(ramp.sum()) > 0

    monkeypatch.setattr(objective, "LEAK_PREFIX", prefix)
    monkeypatch.setattr(objective, "CHUNK_ELEMENTS", 2 * z * K)  # blocks of two rows
    low = objective.leaking_rows(model, act)
    assert torch.equal(low, torch.nonzero(kept).squeeze(1))
    assert len(objective.row_blocks(len(low), z * K)) > 1
    lk = objective.row_leak(model, act, grad=True)
    # Bit for bit what the full pass over every row gives (an infinite margin sends all
    # rows there).
    monkeypatch.setattr(objective, "LEAK_MARGIN", math.inf)
    every = objective.row_leak(model, act, grad=True)
    for a, b in ((lk.lam, every.lam), (lk.grad, every.grad), (lk.u, every.u)):
        assert torch.equal(a, b)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(lk.lam, lam, rtol=tol, atol=tol)
    torch.testing.assert_close(lk.grad, dlam, rtol=tol, atol=tol * float(dlam.abs().max()))
    assert float(dlam.abs().max()) > 0


def test_support_widening_moves_the_support_kernel_between_cvs_and_the_gradients(tmp_path, cli):
    """``fit --support-widening p``: the support measure's action bandwidth is CV's times
    the gradient's widening to the power p (noisy scripted demos widen, so p matters);
    outside [0, 1] it is refused with nothing written."""
    from nopg_cli.policy import load_policy

    demo = tmp_path / "mc.npz"
    args = ("--source", "script", "--episodes", "2", "--seed", "0")
    assert cli("record", "mountaincar", *args, "--out", demo).exit_code == 0
    h = {}
    for p in ("0", "0.5", "1"):
        out = tmp_path / f"w{p}.pt"
        r = cli("fit", demo, "--iterations", "0", "--support-widening", p, "--out", out)
        assert r.exit_code == 0, r.output
        meta = load_policy(out).metadata
        assert meta.config["support_widening"] == float(p)
        assert meta.support is not None
        h[p], h_a, widening = meta.support.h[0], meta.h_a[0], meta.action_widening[0]
    assert widening > 1.5  # noisy demos: the gradient's kernel is widened
    assert h["1"] == pytest.approx(h_a)  # the gradient's own
    assert h["0"] == pytest.approx(h_a / widening)  # CV's (after the keyboard floor)
    assert h["0.5"] == pytest.approx(h_a / math.sqrt(widening))
    r = cli("fit", demo, "--support-widening", "2", "--out", tmp_path / "bad.pt")
    assert r.exit_code == 2 and "--support-widening" in r.stderr
    assert not (tmp_path / "bad.pt").exists()
