"""Thesis Fig. 5: how well NOPG-D / NOPG-S, DPG and PWIS estimate the LQR policy gradient.

The appendix-B LQR (``nopg_cli.envs.lqr``) with a diagonal linear policy u = diag(k₁, k₂)x.
Per dataset: 100 trajectories × 30 steps of the task's scripted source (a fixed gain per
trajectory, K = K_b + ε𝟙𝟙ᵀ, ε ~ N(0, 1)); the deterministic experiment (NOPG-D, DPG) records
it without action noise, the stochastic one (NOPG-S, PWIS) with N(0, 0.1²) per action
(appendix B's Σ = diag(0.01, 0.01)). K_b is diag(−6, −3), not the appendix' diag(0.7, −0.7),
which is unstable with the printed matrices (see ``tests/test_lqr_gradient.py``); it is the
lqr task's own default (``nopg_cli.tasks.lqr.K_INIT``), so ``nopg record lqr --source
script`` records the same behaviour.

All estimators are evaluated at the same points: the true return's steepest-ascent curve
from ``--start`` until the true gradient is small, resampled at equal arc length. It starts
at diag(−2.5, −1), not at K_b as in Fig. 5: K_b is within 0.5 of the optimum (−6.39, −3.36),
so a path from there would have no length. Each is
compared with the exact gradient (autograd of the closed-form return): cosine similarity and
relative error ‖g − g_true‖ / ‖g_true‖. In addition each estimator follows its own gradient
with Adam from the same start on the first dataset, like the arrow paths of Fig. 5.

    python -m benchmarks.lqr_gradient [--quick] [--datasets N] [--points N] [--own-steps N]
        [--start K1,K2] [--stop-grad G] [--threads 1] [--out FILE] [--plots DIR]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch

import nopg_cli.tasks.lqr as lqr_task
from benchmarks.common import figure, fmt_ci, mean_ci, record, table, write_report
from nopg_cli.demos import Demos
from nopg_cli.envs.lqr import GAMMA, X0, A, B, Q, R, lqr_return, lqr_return_torch
from nopg_cli.fit import DTYPE, FitConfig, Prepared, prepare
from nopg_cli.nopg.objective import evaluate
from nopg_cli.nopg.variants import VARIANTS
from nopg_cli.tasks import get_task

K_BEHAVIOUR = lqr_task.K_INIT  # the scripted source's stabilising mean gain K_b
EPS_STD = 1.0  # the scripted source's per-trajectory ε ~ N(0, 1) (tasks/lqr.py)
SIGMA = 0.1  # appendix B's stochastic policy: Σ = diag(0.01, 0.01); also the record noise
K_ROWS = {"d": 5, "s": 10}  # appendix B: entries kept per row of P̂, NOPG-D / NOPG-S
START = (-2.5, -1.0)  # a poor gain far from K_b (‖k − K_b‖ ≈ 4), J = −1.98 vs J* = −0.85
STOP_GRAD = 0.02  # end the path where ‖∇J‖ falls to about its value at K_b (0.018)
EPISODES = 100
FULL_DATASETS, QUICK_DATASETS = 5, 2
FULL_POINTS, QUICK_POINTS = 25, 5
FULL_OWN_STEPS, QUICK_OWN_STEPS = 20, 1
OWN_LR = 0.25  # appendix B: NOPG-S 0.25 (NOPG-D and DPG 0.5); one rate keeps paths comparable

# Which true gradient each estimator targets, its plot colour, and Fig. 5's verdict on it.
# The two diagnostic rows run a deterministic estimator on the stochastic experiment's data.
NOPG_D_NOISY = "NOPG-D on the σ = 0.1 data"
DPG_NOISY = "DPG on the σ = 0.1 data"
ESTIMATORS: dict[str, tuple[str, str, str]] = {
    "NOPG-D": ("d", "C0", "Fig. 5a: close to the true gradient, also away from the data"),
    NOPG_D_NOISY: ("d", "C9", "(diagnostic: the stochastic experiment's data and model)"),
    "DPG": ("d", "C3", "Fig. 5a: biased; bad once a step leaves the region of the samples"),
    DPG_NOISY: ("d", "C5", "(diagnostic: data on which the critic is identified)"),
    "DPG (app. B critic)": ("d", "C1", "as DPG (this is appendix B's critic)"),
    "NOPG-S": ("s", "C2", "Fig. 5b: a good approximation of the true gradient"),
    "PWIS": ("s", "C4", "Fig. 5b: high-variance estimates"),
}


# -- the truth ----------------------------------------------------------------------------
def true_return(gains: torch.Tensor, sigma: float = 0.0) -> torch.Tensor:
    """0-d exact discounted return of u = diag(gains)x + σξ from x₀ (gains: (2,) float64).

    For σ > 0 the noise adds −σ²/(1−γ) · (½ tr R + ½γ tr(BᵀPB)) with P the deterministic
    policy's value matrix; P_ii = −2 J(e_i), the return started at the unit vector e_i.
    """
    K = torch.diag(gains)
    j = lqr_return_torch(K)
    if sigma == 0.0:
        return j
    eye = np.eye(2)
    bpb = sum(-2.0 * B[i, i] ** 2 * lqr_return_torch(K, x0=eye[i]) for i in range(2))
    return j - sigma**2 / (1.0 - GAMMA) * 0.5 * (float(np.trace(R)) + GAMMA * bpb)


def true_gradient(gains: np.ndarray, sigma: float = 0.0) -> np.ndarray:
    """(2,) ∇J at gains (2,); zeros where the closed loop is unstable (J = −∞)."""
    g = torch.tensor(gains, dtype=DTYPE, requires_grad=True)
    j = true_return(g, sigma)
    if not torch.isfinite(j):
        return np.zeros(2)
    (grad,) = torch.autograd.grad(j, g)
    return grad.numpy()


def steepest_path(
    start: np.ndarray, points: int, stop_grad: float, h: float = 0.005, max_steps: int = 20000
) -> np.ndarray:
    """(points, 2) gains along the true return's steepest-ascent curve from start (2,).

    Integrated with normalised-gradient steps of length h until ‖∇J‖ < stop_grad, then
    resampled at equal arc length, so the points do not bunch up where J is flat.
    """
    curve = [np.asarray(start, dtype=np.float64)]
    for _ in range(max_steps):
        g = true_gradient(curve[-1])
        if np.linalg.norm(g) < stop_grad:
            break
        curve.append(curve[-1] + h * g / np.linalg.norm(g))
    c = np.array(curve)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    at = np.linspace(0.0, arc[-1], points)
    return np.stack([np.interp(at, arc, c[:, i]) for i in range(2)], axis=1)


# -- data ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Dataset:
    """One recorded dataset and what the estimators precompute from it.

    ``t`` (n,) is each transition's time step in its episode; ``prep`` is NOPG's
    θ-independent model (bandwidth CV, neighbourhoods); ``eta_next`` (n, Z, 2) and
    ``eta0`` (N0, Z, 2) are NOPG-S's reparameterisation draws, fixed along the path so that
    the estimate changes only with θ (None for NOPG-D).
    """

    demos: Demos
    t: np.ndarray
    prep: Prepared
    prepare_s: float
    eta_next: torch.Tensor | None
    eta0: torch.Tensor | None


def time_index(demos: Demos) -> np.ndarray:
    """(n,) step of each transition within its episode."""
    t = np.zeros(demos.n, dtype=np.int64)
    for s in demos.episode_slices():
        t[s] = np.arange(s.stop - s.start)
    return t


def make_dataset(seed: int, variant: str) -> Dataset:
    """Record 100 × 30 LQR transitions (action noise σ for ``variant`` "s") and prepare NOPG.

    FitConfig defaults except k (appendix B) and one μ₀ draw: x₀ = (1, 1) is deterministic.
    """
    task = get_task("lqr")
    noise = SIGMA if variant == "s" else 0.0
    demos = record(task, "script", seed, noise, episodes=EPISODES)
    # The thesis' gradient estimators, so Eq. 34's model (tests/test_lqr_gradient.py says why).
    cfg = FitConfig(variant=variant, k=K_ROWS[variant], mc_mu0=1, seed=seed, pessimism=0.0)
    t0 = time.perf_counter()
    prep = prepare(demos, task, cfg, np.random.default_rng(seed))
    prepare_s = time.perf_counter() - t0
    eta_next = eta0 = None
    if variant == "s":
        gen = torch.Generator().manual_seed(seed + 1)  # as fit.Draws
        eta_next = torch.randn((demos.n, cfg.mc_policy, 2), generator=gen, dtype=DTYPE)
        eta0 = torch.randn((len(prep.mu0_states), cfg.mc_policy, 2), generator=gen, dtype=DTYPE)
    return Dataset(demos, time_index(demos), prep, prepare_s, eta_next, eta0)


# -- NOPG ---------------------------------------------------------------------------------
def nopg_gradient(data: Dataset, gains: torch.Tensor, k: int) -> torch.Tensor:
    """(2,) NOPG's ∇Ĵ (Eq. 45) for u = diag(gains)x (+ σ·η when data has draws), keeping k
    entries per row of P̂. The actions at the n next states are (n, Z, 2), Z = 1 for NOPG-D.
    """
    prep = data.prep
    act_next = (prep.next_states * gains).unsqueeze(1)
    act_mu0 = (prep.mu0_states * gains).unsqueeze(1)
    if data.eta_next is not None and data.eta0 is not None:
        act_next = act_next + SIGMA * data.eta_next
        act_mu0 = act_mu0 + SIGMA * data.eta0
    stochastic = data.eta_next is not None
    ev = evaluate(prep.model, VARIANTS["s" if stochastic else "d"], act_next, act_mu0, k=k)
    (g,) = torch.autograd.grad(ev.surrogate, gains)
    return g


# -- DPG ----------------------------------------------------------------------------------
def quadratic_features(x: torch.Tensor, u: torch.Tensor, full: bool) -> torch.Tensor:
    """(n, F) critic features of states x (n, 2) and actions u (n, 2).

    full: every monomial of z = (x, u) of degree ≤ 2 (F = 15), which holds the exact Q^π of
    any linear policy; else appendix B's xᵀQ̂x + uᵀR̂u (F = 6: no x–u cross terms).
    """
    if full:
        z = torch.cat([x, u], dim=1)
        i, j = torch.triu_indices(4, 4)
        return torch.cat([z[:, i] * z[:, j], z, torch.ones_like(z[:, :1])], dim=1)
    sq = [x[:, 0] ** 2, x[:, 0] * x[:, 1], x[:, 1] ** 2, u[:, 0] ** 2, u[:, 0] * u[:, 1]]
    return torch.stack([*sq, u[:, 1] ** 2], dim=1)


def lstdq(demos: Demos, gains: np.ndarray, full: bool, gamma: float = GAMMA) -> np.ndarray:
    """(F,) LSTD-Q weights of Q^π for the target u = diag(gains)x on the off-policy data.

    The fixed point that appendix B's TD training with target networks converges to:
    Φᵀ(Φ − γΦ')w = Φᵀr with Φ' the features at (s', π(s')); no bootstrap after termination.
    Without action noise every sample satisfies u₁ − u₂ = −6x₁ + 3x₂ (all behaviour gains
    are K_b + ε𝟙𝟙ᵀ), so Φ is rank-deficient, Q̂ is not identified off that hyperplane, and
    lstsq returns its minimum-norm solution; with noise the full critic recovers Q^π.
    """
    x = torch.as_tensor(demos.observations, dtype=DTYPE)
    x1 = torch.as_tensor(demos.next_observations, dtype=DTYPE)
    k = torch.as_tensor(gains, dtype=DTYPE)
    phi = quadratic_features(x, torch.as_tensor(demos.actions, dtype=DTYPE), full).numpy()
    phi1 = quadratic_features(x1, x1 * k, full).numpy()
    cont = gamma * (~demos.terminated).astype(np.float64)[:, None]
    w, *_ = np.linalg.lstsq(phi.T @ (phi - cont * phi1), phi.T @ demos.rewards, rcond=None)
    return w


def dpg_gradient(data: Dataset, gains: torch.Tensor, full: bool) -> torch.Tensor:
    """(2,) off-policy DPG: Σ over data states of γᵗ ∇_a Q̂(s, a)|_{a=π(s)} ∂π/∂θ, per trajectory.

    Weighting by γᵗ and averaging over trajectories is the behaviour's discounted state
    distribution ρ^β of the DPG theorem, which puts the estimate on the scale of J(x₀)
    (all trajectories start at x₀); the critic is held fixed (autograd only through a = π(s)).
    """
    demos = data.demos
    w = torch.as_tensor(lstdq(demos, gains.detach().numpy(), full), dtype=DTYPE)
    x = torch.as_tensor(demos.observations, dtype=DTYPE)
    disc = torch.as_tensor(GAMMA**data.t, dtype=DTYPE)
    q = quadratic_features(x, x * gains, full) @ w
    episodes = int(demos.episode.max()) + 1
    (g,) = torch.autograd.grad((disc * q).sum() / episodes, gains)
    return g


# -- PWIS ---------------------------------------------------------------------------------
def padded(demos: Demos, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(E, T, ...) per-episode copy of per-transition ``values`` (n, ...), and (E, T) mask."""
    slices = list(demos.episode_slices())
    T = max(s.stop - s.start for s in slices)
    out = np.zeros((len(slices), T, *values.shape[1:]))
    mask = np.zeros((len(slices), T), dtype=bool)
    for e, s in enumerate(slices):
        out[e, : s.stop - s.start] = values[s]
        mask[e, : s.stop - s.start] = True
    return out, mask


def behaviour_log_density(x: np.ndarray, a: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(E, T) log β(a_0..a_t | s_0..s_t) of each trajectory prefix under the scripted source.

    x, a: (E, T, 2). The source acts a_t = (K_b + ε𝟙𝟙ᵀ)x_t + η_t with one ε ~ N(0, s²) per
    trajectory and η_t ~ N(0, σ²I), so the residuals r_t = a_t − K_b x_t = ε c_t 𝟙 + η_t
    (c_t = x_t1 + x_t2) of a prefix are jointly N(0, σ²I + s² v vᵀ), v = (c_t 𝟙)_t: ε is
    integrated out exactly (Sherman–Morrison). The recorder's clipping to ±10 is left out
    here; ``Trajectories`` gives prefixes with a clipped action weight 0.
    """
    r = a - x @ K_BEHAVIOUR.T
    c = x.sum(-1)
    m = mask.astype(np.float64)
    rr = np.cumsum(m * (r**2).sum(-1), axis=1)
    vr = np.cumsum(m * c * r.sum(-1), axis=1)
    vv = np.cumsum(m * 2.0 * c**2, axis=1) * EPS_STD**2
    dims = 2.0 * np.cumsum(m, axis=1)
    s2 = SIGMA**2
    quad = (rr - EPS_STD**2 * vr**2 / (s2 + vv)) / s2
    return -0.5 * (quad + dims * math.log(2 * math.pi * s2) + np.log1p(vv / s2))


@dataclass(frozen=True)
class Trajectories:
    """PWIS's view of a dataset: (E, T, 2) states and actions; (E, T) rewards, mask, γᵗ,
    the behaviour's prefix log densities, and whether a prefix holds a clipped action.

    A clipped action (the recorder clips to the action bounds) makes the Gaussian β above
    wrong, but such prefixes come from diverging behaviour trajectories that a stabilising
    target almost never produces (p_π ≈ 0, and its own actions stay far inside ±10), so
    they get weight 0 rather than an absurd β. Without this one trajectory with
    |x| ≈ 400 gets log w ≈ +3·10⁷.
    """

    x: torch.Tensor
    a: torch.Tensor
    r: torch.Tensor
    mask: torch.Tensor
    disc: torch.Tensor
    log_beta: torch.Tensor
    clipped: torch.Tensor

    @classmethod
    def of(cls, demos: Demos, bound: float) -> Trajectories:
        """From demos whose actions were clipped to ±bound."""
        x, mask = padded(demos, demos.observations)
        a, _ = padded(demos, demos.actions)
        r, _ = padded(demos, demos.rewards)
        log_beta = behaviour_log_density(x, a, mask)
        disc = GAMMA ** np.arange(x.shape[1])[None, :] * mask
        clipped = np.cumsum(np.any(np.abs(a) >= bound, axis=-1), axis=1) > 0

        def t(v: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(v, dtype=DTYPE)

        return cls(
            t(x), t(a), t(r), torch.as_tensor(mask), t(disc), t(log_beta), torch.as_tensor(clipped)
        )


def pwis_log_weights(traj: Trajectories, gains: torch.Tensor) -> torch.Tensor:
    """(E, T) log w_{0:t} = Σ_{t'≤t} log π(a_t'|s_t') − log β(a_0..a_t|s_0..s_t) for the
    Gaussian target π = N(diag(gains)s, σ²I); −inf from a prefix's first clipped action on.
    """
    z = (traj.a - traj.x * gains) / SIGMA
    log_pi = -0.5 * (z**2).sum(-1) - 2.0 * math.log(SIGMA) - math.log(2 * math.pi)
    log_w = torch.cumsum(log_pi * traj.mask, dim=1) - traj.log_beta
    return log_w.masked_fill(traj.clipped, -math.inf)


def pwis_gradient(traj: Trajectories, gains: torch.Tensor) -> tuple[torch.Tensor, float]:
    """(2,) G(PO)MDP with per-decision importance weights, and the ESS of the full-path weights.

    ∇J ≈ 1/E Σ_τ Σ_t γᵗ r_t w_{0:t} Σ_{t'≤t} ∇log π(a_t'|s_t'): the gradient of the
    per-decision IS estimate 1/E Σ_τ Σ_t γᵗ r_t w_{0:t}(θ), since ∇w = w ∇log w.
    """
    log_w = pwis_log_weights(traj, gains)
    j_is = (traj.disc * traj.r * torch.exp(log_w)).sum() / traj.x.shape[0]
    (g,) = torch.autograd.grad(j_is, gains)
    last = traj.mask.sum(1) - 1
    w = torch.exp(log_w.detach()[torch.arange(len(last)), last])
    ess = float(w.sum() ** 2 / (w**2).sum()) if float(w.sum()) > 0 else 0.0
    return g, ess


# -- running ------------------------------------------------------------------------------
Estimator = Callable[[np.ndarray], np.ndarray]


def without_draws(data: Dataset) -> Dataset:
    """The same data and model for a deterministic policy (NOPG-D)."""
    return Dataset(data.demos, data.t, data.prep, data.prepare_s, None, None)


def estimators(det: Dataset, sto: Dataset, ess: list[float]) -> dict[str, Estimator]:
    """name → function from gains (2,) to the estimate (2,). PWIS appends its ESS to ``ess``.

    det: the deterministic experiment's data (no draws), sto: the stochastic one's.
    """
    bound = float(get_task("lqr").action_bounds()[1].min())
    traj = Trajectories.of(sto.demos, bound)

    def wrap(fn: Callable[[torch.Tensor], torch.Tensor]) -> Estimator:
        return lambda k: fn(torch.tensor(k, dtype=DTYPE, requires_grad=True)).detach().numpy()

    def pwis(k: torch.Tensor) -> torch.Tensor:
        g, e = pwis_gradient(traj, k)
        ess.append(e)
        return g

    return {
        "NOPG-D": wrap(lambda k: nopg_gradient(det, k, K_ROWS["d"])),
        NOPG_D_NOISY: wrap(lambda k: nopg_gradient(without_draws(sto), k, K_ROWS["d"])),
        "DPG": wrap(lambda k: dpg_gradient(det, k, full=True)),
        DPG_NOISY: wrap(lambda k: dpg_gradient(sto, k, full=True)),
        "DPG (app. B critic)": wrap(lambda k: dpg_gradient(det, k, full=False)),
        "NOPG-S": wrap(lambda k: nopg_gradient(sto, k, K_ROWS["s"])),
        "PWIS": wrap(pwis),
    }


def own_path(estimate: Estimator, start: np.ndarray, steps: int, lr: float) -> np.ndarray:
    """(steps + 1, 2) gains of Adam ascent on the estimator's own gradient from start (2,)."""
    k = torch.tensor(start, dtype=DTYPE, requires_grad=True)
    opt = torch.optim.Adam([k], lr=lr)
    path = [k.detach().clone().numpy()]
    for _ in range(steps):
        g = estimate(k.detach().numpy())
        if not np.all(np.isfinite(g)):
            break
        k.grad = -torch.as_tensor(g, dtype=DTYPE)  # ascent
        opt.step()
        path.append(k.detach().clone().numpy())
    return np.array(path)


@dataclass
class Results:
    """grads[name]: (D, P, 2) estimates; seconds[name]: per-estimate wall times; truth[v]:
    (P, 2) exact gradients for v = "d" / "s"; ess: (D, P) PWIS effective sample sizes."""

    path: np.ndarray
    truth: dict[str, np.ndarray]
    grads: dict[str, np.ndarray]
    seconds: dict[str, list[float]]
    ess: np.ndarray
    prepare_s: list[float]
    own: dict[str, np.ndarray]
    bandwidths: dict[str, dict[str, np.ndarray]]
    x_max: float  # largest |state| in the deterministic experiment's data


def run(datasets: int, path: np.ndarray, own_steps: int, quick: bool) -> Results:
    """Record and prepare each dataset, then evaluate every estimator at every path point."""
    names = list(ESTIMATORS)
    grads = {n: np.zeros((datasets, len(path), 2)) for n in names}
    seconds: dict[str, list[float]] = {n: [] for n in names}
    ess = np.zeros((datasets, len(path)))
    prepare_s: list[float] = []
    own: dict[str, np.ndarray] = {}
    used: dict[str, list[Dataset]] = {"d": [], "s": []}
    truth = {
        v: np.array([true_gradient(k, SIGMA if v == "s" else 0.0) for k in path]) for v in "ds"
    }
    for d in range(datasets):
        sto = make_dataset(1000 + d, "s")
        # Quick mode feeds the stochastic data to the deterministic estimators too: one
        # bandwidth CV per dataset instead of two keeps the smoke run short.
        det = without_draws(sto) if quick else make_dataset(d, "d")
        prepare_s += [sto.prepare_s] + ([] if quick else [det.prepare_s])
        used["s"].append(sto)
        used["d"].append(det)
        ess_d: list[float] = []
        est = estimators(det, sto, ess_d)
        for p, gains in enumerate(path):
            for name, fn in est.items():
                t0 = time.perf_counter()
                grads[name][d, p] = fn(gains)
                seconds[name].append(time.perf_counter() - t0)
        ess[d] = ess_d[: len(path)]
        if d == 0 and own_steps:
            own = {n: own_path(est[n], path[0], own_steps, OWN_LR) for n in ARROWS}
        cos = {
            n: round(float(cosine(grads[n][d], truth[ESTIMATORS[n][0]]).mean()), 3) for n in names
        }
        print(f"dataset {d}: path-mean cosines {cos}", file=sys.stderr, flush=True)
    x_max = max(float(np.abs(d.demos.observations).max()) for d in used["d"])
    bw = mean_bandwidths(used)
    return Results(path, truth, grads, seconds, ess, prepare_s, own, bw, x_max)


# -- metrics ------------------------------------------------------------------------------
def cosine(g: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(...,) cosine between estimates g (..., 2) and truth (..., 2); 0 for a zero estimate."""
    dot = (g * truth).sum(-1)
    norm = np.linalg.norm(g, axis=-1) * np.linalg.norm(truth, axis=-1)
    return np.where(norm > 0, dot / np.where(norm > 0, norm, 1.0), 0.0)


def relative_error(g: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(...,) ‖g − truth‖ / ‖truth‖."""
    return np.linalg.norm(g - truth, axis=-1) / np.linalg.norm(truth, axis=-1)


def summary_rows(res: Results) -> tuple[list[list[object]], list[list[object]]]:
    """Cosine and relative-error table rows: mean ± 95% t-interval over datasets."""
    mid, end = len(res.path) // 2, len(res.path) - 1
    cos_rows: list[list[object]] = []
    err_rows: list[list[object]] = []
    for name, (variant, _, thesis) in ESTIMATORS.items():
        cos = cosine(res.grads[name], res.truth[variant][None])  # (D, P)
        err = relative_error(res.grads[name], res.truth[variant][None])
        ms = 1e3 * np.median(res.seconds[name])
        cos_rows.append([name, *(fmt_ci(cos[:, p], 3) for p in (0, mid, end))])
        cos_rows[-1] += [fmt_ci(cos.mean(1), 3), fmt_ci(cos.min(1), 3), thesis]
        err_rows.append([name, *(fmt_ci(err[:, p], 2) for p in (0, mid, end))])
        err_rows[-1] += [fmt_ci(err.mean(1), 2), f"{ms:.1f}"]
    return cos_rows, err_rows


# -- plots --------------------------------------------------------------------------------
def return_grid(k1: np.ndarray, k2: np.ndarray) -> np.ndarray:
    """(len(k2), len(k1)) exact return J(diag(k1, k2)) from x₀; −inf where unstable.

    ``lqr_return`` batched: solves (I − γ Mᵀ⊗Mᵀ) vec P = vec C for all grid points at once.
    """
    K = np.zeros((len(k2), len(k1), 2, 2))
    K[..., 0, 0], K[..., 1, 1] = k1[None, :], k2[:, None]
    M = A + B @ K
    C = Q + np.swapaxes(K, -1, -2) @ R @ K
    Mt = np.swapaxes(M, -1, -2)
    lhs = np.eye(4) - GAMMA * np.einsum("...ij,...kl->...ikjl", Mt, Mt).reshape(*K.shape[:2], 4, 4)
    P = np.linalg.solve(lhs, C.reshape(*K.shape[:2], 4, 1)).reshape(K.shape)
    j = -0.5 * np.einsum("i,...ij,j->...", X0, P, X0)
    stable = np.sqrt(GAMMA) * np.abs(np.linalg.eigvals(M)).max(-1) < 1.0
    return np.where(stable, j, -np.inf)


# Bounds of the diagonal gains with a finite return, ρ(√γ(A + BK)) < 1, per coordinate.
STABLE = (np.array([-22.5, -10.7]), np.array([-1.5, -0.25]))
# The figures draw the five estimators of the experiment; the diagnostics only get curves.
ARROWS = [n for n in ESTIMATORS if n not in (NOPG_D_NOISY, DPG_NOISY)]


def _contour(ax, points: np.ndarray, k_opt: np.ndarray) -> None:
    """Isolines of the return around the optimum over a window holding points (m, 2), K_b
    and the optimum (2,): levels of J/J* − 1 (≥ 0) on a log scale, as J spans decades."""
    box = np.vstack([points, k_opt, np.diag(K_BEHAVIOUR)])
    lo = np.maximum(box.min(0) - 0.7, STABLE[0])
    hi = np.minimum(box.max(0) + 0.7, STABLE[1])
    k1, k2 = np.linspace(lo[0], hi[0], 90), np.linspace(lo[1], hi[1], 90)
    j = return_grid(k1, k2)
    excess = np.where(np.isfinite(j), j / lqr_return(np.diag(k_opt)) - 1.0, np.nan)
    ax.contour(k1, k2, excess, levels=np.geomspace(1e-3, 30.0, 13), colors="0.6", linewidths=0.8)
    ax.plot(*np.diag(K_BEHAVIOUR), "kx", ms=9, mew=2, label="behaviour K_b")
    ax.plot(*k_opt, "o", mfc="none", mec="r", ms=11, mew=2, label="optimum")
    ax.set_xlabel("k₁")
    ax.set_ylabel("k₂")
    ax.set_xlim(k1[0], k1[-1])
    ax.set_ylim(k2[0], k2[-1])


def plot_contour(path: Path, res: Results, k_opt: np.ndarray) -> Path:
    """Fig. 5 analogue, two panels (deterministic, stochastic): the evaluation path on the
    return's isolines, with each estimator's unit direction (dataset 0) at every point."""
    fig = figure((11.0, 4.8))
    every = max(1, len(res.path) // 10)  # about 10 arrows per estimator stay readable
    at = res.path[::every]
    length = 0.08 * float(np.linalg.norm(np.ptp(res.path, axis=0)) + 1.0)
    for col, (variant, title) in enumerate((("d", "deterministic"), ("s", "stochastic"))):
        ax = fig.add_subplot(1, 2, col + 1)
        _contour(ax, res.path, k_opt)
        ax.plot(*res.path.T, "k.-", lw=0.8, ms=4, label="path (true ascent)")
        named = [("true", res.truth[variant], "k")] + [
            (n, res.grads[n][0], ESTIMATORS[n][1]) for n in ARROWS if ESTIMATORS[n][0] == variant
        ]
        for name, g, colour in named:
            # Equal-length arrows: the lengths differ by orders of magnitude (see the tables).
            g = g[::every]
            u = g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-300)
            ax.quiver(
                *at.T,
                *(length * u).T,
                color=colour,
                angles="xy",
                scale_units="xy",
                scale=1.0,
                width=0.004,
                label=name,
            )
        ax.set_title(f"{title}: gradient directions along the path (dataset 0)", fontsize="medium")
        ax.legend(fontsize="x-small", loc="upper left")
    fig.savefig(path)
    return path


def plot_own_paths(path: Path, res: Results, k_opt: np.ndarray) -> Path:
    """Each estimator's own Adam path from the start (dataset 0), as Fig. 5's arrow paths."""
    fig = figure((11.0, 4.8))
    steps = max(len(p) for p in res.own.values()) - 1
    for col, (variant, title) in enumerate((("d", "deterministic"), ("s", "stochastic"))):
        ax = fig.add_subplot(1, 2, col + 1)
        sigma = SIGMA if variant == "s" else 0.0
        true_own = own_path(partial(true_gradient, sigma=sigma), res.path[0], steps, OWN_LR)
        named = [("true gradient", true_own, "k")] + [
            (n, res.own[n], ESTIMATORS[n][1]) for n in ARROWS if ESTIMATORS[n][0] == variant
        ]
        _contour(ax, np.vstack([p for _, p, _ in named]), k_opt)
        for name, p, colour in named:
            still = np.allclose(p, p[0])  # e.g. PWIS where every weight underflows
            ax.plot(*p.T, ".-", color=colour, lw=1.2, ms=5, label=name + " (stays)" * still)
        ax.plot(*res.path[0], "k+", ms=12, mew=2)
        ax.set_title(
            f"{title}: Adam (lr {OWN_LR}), {steps} steps on each estimate", fontsize="medium"
        )
        ax.legend(fontsize="x-small", loc="upper left")
    fig.savefig(path)
    return path


def plot_curves(path: Path, res: Results) -> Path:
    """Cosine and relative error vs path point, mean ± 95% t-interval over datasets."""
    fig = figure((11.0, 4.8))
    axes = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    x = np.arange(len(res.path))
    for name, (variant, colour, _) in ESTIMATORS.items():
        for ax, metric in zip(axes, (cosine, relative_error), strict=True):
            vals = metric(res.grads[name], res.truth[variant][None])
            stats = [mean_ci(vals[:, p]) for p in x]
            mean = np.array([m for m, _ in stats])
            half = np.nan_to_num(np.array([h for _, h in stats]))
            style = ".-" if name in ARROWS else ".--"  # diagnostics dashed
            ax.plot(x, mean, style, color=colour, label=name)
            ax.fill_between(x, mean - half, mean + half, color=colour, alpha=0.15, lw=0)
    axes[0].set_ylabel("cosine to the true gradient")
    axes[0].set_ylim(-1.05, 1.05)
    axes[1].set_ylabel("‖g − g_true‖ / ‖g_true‖")
    axes[1].set_yscale("log")
    for ax in axes:
        ax.set_xlabel("path point (start → near the optimum)")
        ax.grid(True, alpha=0.3)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=4)
    fig.savefig(path)
    return path


# -- report -------------------------------------------------------------------------------
COS_HEADER = ["estimator", "start", "middle", "end", "path mean", "path min", "thesis (Fig. 5)"]
ERR_HEADER = ["estimator", "start", "middle", "end", "path mean", "‖g‖/‖g_true‖", "ms / estimate"]


def path_rows(res: Results) -> list[list[object]]:
    """Start, middle and end of the path: gains, exact return, ‖∇J‖, distance to K_b."""
    rows: list[list[object]] = []
    for label, p in (("start", 0), ("middle", len(res.path) // 2), ("end", len(res.path) - 1)):
        k = res.path[p]
        rows.append(
            [
                f"{label} ({p})",
                f"({k[0]:.2f}, {k[1]:.2f})",
                f"{lqr_return(np.diag(k)):.4f}",
                f"{np.linalg.norm(res.truth['d'][p]):.3f}",
                f"{np.linalg.norm(k - np.diag(K_BEHAVIOUR)):.2f}",
                f"{res.ess[:, p].mean():.1f}",
            ]
        )
    return rows


def norm_ratio(res: Results, name: str) -> str:
    """Median over datasets and points of ‖g‖ / ‖g_true‖: separates scale from direction."""
    truth = res.truth[ESTIMATORS[name][0]][None]
    ratio = np.linalg.norm(res.grads[name], axis=-1) / np.linalg.norm(truth, axis=-1)
    return f"{np.median(ratio):.3g}"


def report(args, res: Results, plots: dict[str, Path], wall_s: float) -> str:
    """The markdown body: settings, the path, the two tables, notes, the figures."""
    cos_rows, err_rows = summary_rows(res)
    for row in err_rows:
        row.insert(5, norm_ratio(res, str(row[0])))
    rel = {k: os.path.relpath(p, args.out.parent) for k, p in plots.items()}
    datasets = res.grads["NOPG-D"].shape[0]
    data_note = (
        "Quick mode: one σ = 0.1 dataset per seed feeds every estimator (one bandwidth "
        "CV per dataset)."
        if args.quick
        else "NOPG-D and DPG use a dataset recorded without action noise, NOPG-S and PWIS "
        "one with N(0, 0.1²) per action (different seeds)."
    )
    return (
        f"{datasets} datasets × {EPISODES} trajectories × 30 steps of the `lqr` scripted "
        f"source, K = K_b + ε𝟙𝟙ᵀ (ε ~ N(0, 1) per trajectory) with **K_b = diag(−6, −3)**: "
        "appendix B's diag(0.7, −0.7) is unstable with the matrices as printed (ρ(A + BK) "
        "≈ 1.27, J = −∞), so the lqr task's scripted source uses K_b (`tasks/lqr.py` K_INIT). "
        f"{data_note} Policy u = diag(k₁, k₂)x (NOPG-S, PWIS: + N(0, 0.1²I), appendix B's "
        f"Σ). γ = 0.9; NOPG: FitConfig defaults (bandwidth CV, action widening, "
        f"{FitConfig().candidates} candidates, Z = {FitConfig().mc_policy} draws for NOPG-S, "
        f"fixed along the path) with k = {K_ROWS['d']} (D) / {K_ROWS['s']} (S) entries per "
        f"row as in appendix B; {bandwidth_text(res)}.\n\n"
        "Ground truth: autograd of the closed-form return (the thesis used finite "
        "differences); for the Gaussian policy J adds −σ²(½ tr R + ½γ tr BᵀPB)/(1−γ). "
        "Estimators: **NOPG-D / NOPG-S** ∇Ĵ of Eq. 45 from `nopg_cli.nopg.objective."
        "evaluate`; **DPG** Σ_t γᵗ ∇_aQ̂(s_t, π(s_t)) ∂π/∂θ over the data (the behaviour's "
        "discounted state distribution), Q̂ by LSTD-Q for the target policy — the fixed "
        "point of appendix B's TD training — with all quadratic, linear and constant terms "
        "of (s, a) (can represent Q^π exactly) or with appendix B's own xᵀQ̂x + uᵀR̂u (no s–a cross "
        "terms); **PWIS** G(PO)MDP with per-decision weights w_{0:t} = Π π/β, β the "
        "scripted source's exact density with ε integrated out, prefixes with a clipped "
        "action (±10) weighted 0. Two diagnostic rows run NOPG-D and DPG on the stochastic "
        "experiment's σ = 0.1 data (and NOPG-S's model), to separate data from method.\n\n"
        f"Path: the true return's steepest-ascent curve from k = ({res.path[0, 0]:g}, "
        f"{res.path[0, 1]:g}) until "
        f"‖∇J‖ < {args.stop_grad}, {len(res.path)} points at equal arc length; every "
        "estimator is evaluated at the same points. It does not start at K_b as Fig. 5 "
        f"does: K_b is within {np.linalg.norm(np.diag(K_BEHAVIOUR) - optimum()):.2f} of the "
        "optimum, so a path from there would have no length; this one runs from a poor "
        "gain far from the data's gains to K_b. ESS: effective number of trajectories "
        "behind PWIS (of 100).\n\n"
        + table(["point", "(k₁, k₂)", "J", "‖∇J‖", "‖k − K_b‖", "PWIS ESS"], path_rows(res))
        + "\n\n**Cosine similarity** to the true gradient (mean ± 95% t-interval over "
        "datasets; path mean / min: per dataset over the path, then over datasets):\n\n"
        + table(COS_HEADER, cos_rows)
        + "\n\n**Relative error** ‖g − g_true‖ / ‖g_true‖ (same statistics), the median "
        "norm ratio (1 = right length), and the median wall time of one estimate with "
        f"{args.threads} torch thread(s) (NOPG: the sparse solve and one backward pass; "
        "DPG: the LSTD-Q fit and the gradient; model building excluded):\n\n"
        + table(ERR_HEADER, err_rows)
        + "\n\nNOPG model build (bandwidth CV + neighbourhoods) per dataset: "
        f"{fmt_ci(res.prepare_s)} s. Whole run: {wall_s:.0f} s.\n\n"
        + notes(res, args.quick)
        + f"\n\n![contour]({rel['contour']})\n\n"
        "Isolines of the exact return over the diagonal gains (J/J* − 1 = 0.001 … 30, "
        "log-spaced); black: the evaluation path and the "
        "true gradient's direction, colours: each estimator's direction on dataset 0 (unit "
        "arrows). × K_b, ○ the optimum.\n\n"
        + own_paths_text(res, rel)
        + f"![curves]({rel['curves']})\n\n"
        "Cosine and relative error along the path, mean ± 95% t-interval over datasets.\n"
    )


def own_paths_text(res: Results, rel: dict[str, str]) -> str:
    """The own-paths figure and where each estimator's ascent ended."""
    if "own" not in rel:
        return ""
    ends = ", ".join(
        f"{n} ({p[-1, 0]:.2f}, {p[-1, 1]:.2f}), J = {lqr_return(np.diag(p[-1])):.4f}"
        for n, p in res.own.items()
    )
    return (
        f"![own paths]({rel['own']})\n\n"
        f"Each estimator's own Adam ascent (lr {OWN_LR}, dataset 0) from the start, as "
        f"Fig. 5's arrow trajectories; black: Adam on the true gradient. Ends: {ends}; "
        f"optimum J* = {lqr_return(np.diag(optimum())):.4f}.\n\n"
    )


def path_stats(res: Results, name: str) -> dict[str, float]:
    """Mean over datasets of the path-mean cosine, its worst point over all datasets, the
    share of points with cosine ≥ 0.9, the median length ratio and the path-mean error."""
    truth = res.truth[ESTIMATORS[name][0]][None]
    cos = cosine(res.grads[name], truth)
    ratio = np.linalg.norm(res.grads[name], axis=-1) / np.linalg.norm(truth, axis=-1)
    return {
        "cos": float(cos.mean()),
        "min": float(cos.min()),
        "good": float((cos >= 0.9).mean()),
        "ratio": float(np.median(ratio)),
        "err": float(relative_error(res.grads[name], truth).mean()),
    }


def notes(res: Results, quick: bool) -> str:
    """One line per estimator: how it compares with Fig. 5 and, where it falls short, why."""
    st = {n: path_stats(res, n) for n in ESTIMATORS}
    d, s, n = st["NOPG-D"], st["NOPG-S"], st[NOPG_D_NOISY]
    bw_d, bw_s = res.bandwidths["d"], res.bandwidths["s"]
    ess = [res.ess[:, p].mean() for p in (0, len(res.path) // 2, len(res.path) - 1)]

    def nopg(label: str, x: dict[str, float]) -> str:
        verdict = "as the thesis" if x["cos"] >= 0.9 else "**below the thesis**"
        return (
            f"{label}: {verdict}, path-mean cosine {x['cos']:.2f}, {x['good']:.0%} of the "
            f"points ≥ 0.9, worst {x['min']:.2f}; its length is {x['ratio']:.2f}× the true "
            f"one (median), relative error {x['err']:.2f}"
            + (
                "; with the direction this close, that error is mostly length."
                if x["cos"] >= 0.9
                else "."
            )
        )

    lines = [nopg("NOPG-D", d)]
    if d["cos"] < 0.9 and not quick:
        lines[0] += (
            " Likely why: the noise-free samples lie on the hyperplane u₁ − u₂ = −6x₁ + 3x₂ "
            "of (s, a)-space (every behaviour gain is K_b + ε𝟙𝟙ᵀ), π(s′) leaves it as k "
            f"moves from K_b, and the bandwidth CV picks h_φ ≈ {bw_d['h_a'].mean():.2f} with "
            f"the action widening at ×{bw_d['widening'].mean():.2f}, so each row of P̂ "
            "follows θ through the kernel tails of a few candidates. The same pipeline on the "
            f"σ = 0.1 data picks h_φ ≈ {bw_s['h_a'].mean():.2f} "
            f"(×{bw_s['widening'].mean():.2f}) and NOPG-D there reaches a path-mean cosine of "
            f"{n['cos']:.2f} (diagnostic row)."
        )
    dpg, dpg_n = st["DPG"], st[DPG_NOISY]
    noise_free = (
        ""
        if quick
        else "On the noise-free data every sample has u₁ − u₂ = −6x₁ + 3x₂, so the critic is "
        "not identified off that hyperplane (minimum-norm LSTD-Q solution) and ∇_aQ̂ at π(s) "
        "is an extrapolation, the failure Fig. 5a ascribes to DPG. "
    )
    lines += [
        f"DPG (full quadratic critic): cosine {dpg['cos']:.2f}, length {dpg['ratio']:.3g}× "
        f"the true one. {noise_free}On the σ = 0.1 data (diagnostic row: cosine "
        f"{dpg_n['cos']:.2f}, length {dpg_n['ratio']:.3g}×) the critic is Q^π exactly; the "
        "LQR is decoupled (A, B, Q, R and π diagonal), so ∂Q^π/∂u_i · "
        "∂π_i/∂k_i = G_i x_i² and the behaviour's state distribution only rescales each "
        "component by a positive factor: the signs stay right, the direction close, and the "
        f"diverging behaviour trajectories (|x| up to {res.x_max:.0f}) inflate the length.",
        f"DPG (appendix B critic xᵀQ̂x + uᵀR̂u): cosine {st['DPG (app. B critic)']['cos']:.2f}, "
        f"length {st['DPG (app. B critic)']['ratio']:.3g}×: with no x–u cross terms ∇_uQ̂ = 2R̂u "
        "knows nothing of the dynamics, so the estimate is biased as Fig. 5a says.",
        nopg("NOPG-S", s),
        f"PWIS: as the thesis, poor (cosine {st['PWIS']['cos']:.2f}, relative error "
        f"{st['PWIS']['err']:.3g}). ESS {ess[0]:.1f} / {ess[1]:.1f} / {ess[2]:.1f} trajectories "
        "of 100 at start / middle / end: the scripted source draws one gain per trajectory "
        "(ε ~ N(0, 1)), far wider than the target's σ = 0.1, so one or two trajectories carry "
        "all the weight, and away from K_b the weights underflow to an estimate ≈ 0.",
    ]
    return "Notes:\n\n" + "\n".join(
        f"- {line}" if not line.startswith("  ") else line for line in lines
    )


def mean_bandwidths(used: dict[str, list[Dataset]]) -> dict[str, dict[str, np.ndarray]]:
    """Per experiment ("d" / "s"): h_s (dS,), h_a (dA,) and the action widening (dA,), each
    averaged over datasets, as appendix B reports its bandwidths."""
    return {
        v: {
            "h_s": np.mean([d.prep.h_s for d in data], axis=0),
            "h_a": np.mean([d.prep.h_a for d in data], axis=0),
            "widening": np.mean([d.prep.widening for d in data], axis=0),
        }
        for v, data in used.items()
    }


def bandwidth_text(res: Results) -> str:
    """The mean bandwidths next to appendix B's."""
    thesis = {"d": ("[0.03, 0.05]", "[0.33, 0.27]"), "s": ("[0.008, 0.003]", "[0.02, 0.02]")}
    parts = []
    for v, bw in res.bandwidths.items():
        parts.append(
            f"NOPG-{v.upper()} data: h_ψ = {np.round(bw['h_s'], 3).tolist()}, h_φ = "
            f"{np.round(bw['h_a'], 2).tolist()} (widening ×{bw['widening'].mean():.2f}; "
            f"appendix B: {thesis[v][0]}, {thesis[v][1]})"
        )
    return "bandwidths on average: " + "; ".join(parts)


def optimum() -> np.ndarray:
    """(2,) the best diagonal gains (the problem separates per coordinate)."""
    from scipy.optimize import minimize

    best = minimize(lambda k: -lqr_return(np.diag(k)), np.diag(K_BEHAVIOUR), method="Nelder-Mead")
    return np.asarray(best.x)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"{QUICK_DATASETS} datasets, {QUICK_POINTS} path points, {QUICK_OWN_STEPS} own steps",
    )
    p.add_argument("--datasets", type=int, default=None, help=f"default {FULL_DATASETS}")
    p.add_argument("--points", type=int, default=None, help=f"path points (default {FULL_POINTS})")
    p.add_argument("--own-steps", type=int, default=None, help=f"default {FULL_OWN_STEPS}")
    p.add_argument("--start", default=",".join(map(str, START)), help="k1,k2 of the path start")
    p.add_argument("--stop-grad", type=float, default=STOP_GRAD, help="path ends at this ‖∇J‖")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the machine is shared)")
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results/lqr_gradient.md")
    p.add_argument("--plots", type=Path, default=Path(__file__).parent / "results")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    wall = time.perf_counter()
    datasets = args.datasets or (QUICK_DATASETS if args.quick else FULL_DATASETS)
    points = args.points or (QUICK_POINTS if args.quick else FULL_POINTS)
    own_steps = (
        args.own_steps
        if args.own_steps is not None
        else (QUICK_OWN_STEPS if args.quick else FULL_OWN_STEPS)
    )
    start = np.array([float(v) for v in args.start.split(",")])
    path = steepest_path(start, points, args.stop_grad)
    res = run(datasets, path, own_steps, args.quick)
    k_opt = optimum()
    args.plots.mkdir(parents=True, exist_ok=True)
    plots = {
        "contour": plot_contour(args.plots / "lqr_contour.png", res, k_opt),
        "curves": plot_curves(args.plots / "lqr_curves.png", res),
    }
    if res.own:
        plots["own"] = plot_own_paths(args.plots / "lqr_own_paths.png", res, k_opt)
    body = report(args, res, plots, time.perf_counter() - wall)
    write_report(args.out, "LQR gradient quality (thesis Fig. 5)", body, threads=args.threads)


if __name__ == "__main__":
    main()
