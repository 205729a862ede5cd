"""NOPG-D's state-adjusted action gradient (``objective.policy_pull`` with ``states``): the
action–value covariance under each row with the part the candidates' states explain removed."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nopg_cli.errors import NopgError
from nopg_cli.fit import FitConfig, gradient_for
from nopg_cli.nopg.objective import (
    ADJUST_SHARE,
    STATE_RIDGE,
    policy_pull,
    state_explained_share,
)
from nopg_cli.nopg.solve import transition_matrix


def random_rows(rng: np.random.Generator, n: int, k: int):
    cols = np.stack([rng.choice(n, size=k, replace=False) for _ in range(n)])
    vals = rng.uniform(size=(n, k))
    vals /= vals.sum(axis=1, keepdims=True)
    vals[0] = 0.0  # a terminal row
    return transition_matrix(vals, cols, n)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), d_s=st.integers(1, 4), d_a=st.integers(1, 2))
def test_adjusted_pull_is_each_rows_partial_covariance(seed, d_s, d_a):
    """Against a dense per-row reference: Cov(q, a) − Cov(q, s)(Cov(s, s) + ρI)⁻¹Cov(s, a)."""
    rng = np.random.default_rng(seed)
    n = 30
    P = random_rows(rng, n, 6)
    q, mu = rng.normal(size=n) * 5 - 40, rng.uniform(size=n)
    A, S = rng.normal(size=(n, d_a)) + 3, rng.normal(size=(n, d_s)) * 2
    h_a, gamma = rng.uniform(0.2, 1, size=d_a), 0.9
    pull, value, pq = policy_pull(P, q, mu, A, h_a, gamma, states=S)
    exact, value0, pq0 = policy_pull(P, q, mu, A, h_a, gamma)
    assert value == value0 and np.array_equal(pq, pq0)  # the value is the model's either way
    W = P.toarray()
    for i in range(n):
        w = W[i]
        if w.sum() == 0:
            assert np.all(pull[i] == 0)
            continue

        def cov(x, y, w=w):
            return (w[:, None] * (x - w @ x)).T @ (y - w @ y)

        partial = cov(q[:, None], A) - cov(q[:, None], S) @ np.linalg.solve(
            cov(S, S) + STATE_RIDGE * np.eye(d_s), cov(S, A)
        )
        np.testing.assert_allclose(pull[i], gamma * mu[i] * partial[0] / h_a**2, rtol=1e-8,
                                   atol=1e-10)  # fmt: skip


def one_row(q, A, S):
    """P̂ with one row spreading evenly over n candidates (and n − 1 terminal rows)."""
    n = len(q)
    vals = np.zeros((n, n))
    vals[0] = 1.0 / n
    P = transition_matrix(vals, np.tile(np.arange(n), (n, 1)), n)
    args = (P, q, np.ones(n), A, np.ones(A.shape[1]), 1.0)
    return policy_pull(*args, states=S)[0][0], policy_pull(*args)[0][0]


def test_an_action_that_only_follows_the_state_gets_no_credit():
    """The demonstrator coasts when fast: within a row, the faster candidates coast and are
    worth more. The exact gradient says 'push less'; the adjusted one sees no action effect."""
    rng = np.random.default_rng(0)
    v = rng.uniform(-2, 2, size=40)  # speed offsets, in state bandwidths (variance ≈ 1.3)
    A = (v < 0).astype(float)[:, None]  # push (1) when slow, coast (0) when fast
    q = 10.0 * v  # the value follows the state alone
    adjusted, exact = one_row(q, A, v[:, None])
    assert exact[0] < -1.0  # credits coasting with the speed's value
    assert abs(adjusted[0]) < 0.1 * abs(exact[0])  # what remains is the ridge's shrinkage


def test_an_action_unrelated_to_the_state_keeps_its_credit():
    rng = np.random.default_rng(1)
    v = rng.uniform(-1, 1, size=400)
    A = rng.uniform(-1, 1, size=(400, 1))
    q = 3.0 * A[:, 0] + 0.1 * rng.normal(size=400)
    adjusted, exact = one_row(q, A, v[:, None])
    assert exact[0] > 0.5 and adjusted[0] == pytest.approx(exact[0], rel=0.05)


def test_the_gradient_option_and_its_default():
    follows, random = np.array([0.5]), np.array([0.01, 0.05])
    assert gradient_for(FitConfig(), follows) == "adjusted"
    assert gradient_for(FitConfig(), random) == "exact"
    assert gradient_for(FitConfig(variant="s"), follows) == "exact"
    assert gradient_for(FitConfig(gradient="adjusted"), random) == "adjusted"
    assert gradient_for(FitConfig(gradient="exact"), follows) == "exact"
    assert gradient_for(FitConfig(), np.array([0.0, ADJUST_SHARE])) == "adjusted"  # any dim
    with pytest.raises(NopgError, match="NOPG-D's"):
        FitConfig(variant="s", gradient="adjusted")
    with pytest.raises(NopgError, match="gradient must be one of"):
        FitConfig(gradient="steepest")


def neighbourhoods(states: np.ndarray, k: int):
    """Each state's k nearest states (itself included) with unit-bandwidth log-kernels."""
    from nopg_cli.nopg.neighbours import state_neighbours

    nb = state_neighbours(states, states, np.ones(states.shape[1]), k)
    return nb.log_psi, nb.idx


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10**6), k=st.integers(2, 40), d_a=st.integers(1, 2))
def test_the_state_share_tells_actions_that_follow_the_state_from_random_ones(seed, k, d_a):
    """Independent actions: ≈ 0 however few candidates a row has (the chance correction);
    actions that are a smooth function of the state: most of their variance explained."""
    rng = np.random.default_rng(seed)
    states = rng.uniform(-10, 10, size=(600, 2))
    log_psi, idx = neighbourhoods(states, k)
    noise = torch.as_tensor(rng.uniform(-1, 1, size=(600, d_a)))
    follows = torch.as_tensor(np.sin(states[:, :1] / 3.0).repeat(d_a, axis=1))
    independent = state_explained_share(log_psi, noise[idx], noise)
    explained = state_explained_share(log_psi, follows[idx], follows)
    # Its spread falls with the candidates per row (k = 2: sd ≈ 0.05), the bound with it.
    assert independent.shape == (d_a,) and torch.all(independent < ADJUST_SHARE / 2 + 0.3 / k)
    assert torch.all(explained > 0.8)


def test_the_state_share_of_constant_actions_is_zero():
    log_psi, idx = neighbourhoods(np.arange(20.0)[:, None], 5)
    same = torch.ones(20, 1)
    assert state_explained_share(log_psi, same[idx], same).tolist() == [0.0]


def test_fit_stores_the_gradient_it_followed_and_refuses_a_bad_pair(tmp_path, cli):
    """A grid's actions do not follow the state: the default fit follows the exact
    gradient there, and says so; ``--gradient adjusted`` is followed as asked."""
    from nopg_cli.policy import load_policy

    demo = tmp_path / "pend.npz"
    r = cli("record", "pendulum", "--source", "grid", "--grid", "6x6x2", "--out", demo)
    assert r.exit_code == 0, r.output
    cases = [((), None, "exact"), (("--gradient", "adjusted"), "adjusted", "adjusted")]
    for args, given_, followed in cases:
        out = tmp_path / f"p{len(args)}.pt"
        r = cli("fit", demo, "--iterations", "2", "--out", out, *args)
        assert r.exit_code == 0, r.output
        meta = load_policy(out).metadata
        assert meta.config["gradient"] == given_ and meta.gradient == followed
        assert f"{followed} gradient" in r.output
        assert meta.state_share is not None and meta.state_share[0] < ADJUST_SHARE
    r = cli("fit", demo, "--variant", "s", "--gradient", "adjusted", "--out", tmp_path / "s.pt")
    assert r.exit_code == 2 and "NOPG-D's" in r.stderr and not (tmp_path / "s.pt").exists()


def test_a_demonstrators_actions_get_the_adjusted_gradient_by_default(tmp_path, cli):
    """The scripted mountain car demonstrator acts by state (push when slow, coast when
    fast enough): the default fit adjusts there."""
    from nopg_cli.policy import load_policy

    demo = tmp_path / "mc.npz"
    args = ("--source", "script", "--episodes", "2", "--seed", "0", "--noise", "0")
    assert cli("record", "mountaincar", *args, "--out", demo).exit_code == 0
    out = tmp_path / "mc.pt"
    r = cli("fit", demo, "--iterations", "0", "--out", out)
    assert r.exit_code == 0, r.output
    meta = load_policy(out).metadata
    assert meta.gradient == "adjusted" and meta.state_share[0] > ADJUST_SHARE


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6), d=st.integers(1, 6))
def test_the_stacked_cholesky_solve_matches_numpy(seed, d):
    from nopg_cli.nopg.objective import spd_solve

    rng = np.random.default_rng(seed)
    M = rng.normal(size=(50, d, d))
    A = M @ M.transpose(0, 2, 1) + STATE_RIDGE * np.eye(d)
    b = rng.normal(size=(50, d))
    x = spd_solve({(i, j): A[:, i, j] for i in range(d) for j in range(i + 1)},
                  [b[:, i] for i in range(d)])  # fmt: skip
    np.testing.assert_allclose(np.stack(x, 1), np.linalg.solve(A, b[:, :, None])[:, :, 0],
                               rtol=1e-7, atol=1e-9)  # fmt: skip


def test_a_pivot_rounded_below_zero_gives_a_finite_solution_not_nan():
    from nopg_cli.nopg.objective import spd_solve

    A = {(0, 0): np.array([1.0, -1e-9]), (1, 0): np.array([0.5, 0.0]), (1, 1): np.array([1.0, 1.0])}
    x = spd_solve(A, [np.ones(2), np.ones(2)], floor=1e-4)
    assert all(np.all(np.isfinite(v)) for v in x)
    np.testing.assert_allclose([x[0][0], x[1][0]], np.linalg.solve([[1, 0.5], [0.5, 1]], [1, 1]))
