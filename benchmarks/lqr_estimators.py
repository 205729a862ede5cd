"""Thesis Fig. 5's gradient estimators on the appendix-B LQR, and the truth they are judged by.

The exact return and gradient of a diagonal gain (closed form, autograd), the steepest-ascent
path, the datasets (the lqr task's scripted source), and the estimators: NOPG-D / NOPG-S
(Eq. 45 through ``nopg_cli``), DPG with an LSTD-Q critic (full quadratic or appendix B's),
PWIS (per-decision importance sampling). ``benchmarks.lqr_gradient`` runs and reports them;
``benchmarks.lqr_plots`` draws them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

import nopg_cli.tasks.lqr as lqr_task
from benchmarks.common import record
from nopg_cli.demos import Demos
from nopg_cli.envs.lqr import GAMMA, B, R, lqr_return, lqr_return_torch
from nopg_cli.fit import DTYPE, FitConfig, Prepared, prepare
from nopg_cli.nopg.objective import evaluate
from nopg_cli.nopg.variants import VARIANTS
from nopg_cli.tasks import get_task

K_BEHAVIOUR = lqr_task.K_INIT  # the scripted source's stabilising mean gain K_b
EPS_STD = 1.0  # the scripted source's per-trajectory ε ~ N(0, 1) (tasks/lqr.py)
SIGMA = 0.1  # appendix B's stochastic policy: Σ = diag(0.01, 0.01); also the record noise
K_ROWS = {"d": 5, "s": 10}  # appendix B: entries kept per row of P̂, NOPG-D / NOPG-S
EPISODES = 100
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
ARROWS = [n for n in ESTIMATORS if n not in (NOPG_D_NOISY, DPG_NOISY)]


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
    cfg = FitConfig(
        variant=variant, k=K_ROWS[variant], mc_mu0=1, seed=seed, pessimism=0.0, gradient="exact"
    )  # the thesis' estimator
    t0 = time.perf_counter()
    prep = prepare(demos, task, cfg, np.random.default_rng(seed))
    prepare_s = time.perf_counter() - t0
    eta_next = eta0 = None
    if variant == "s":
        # Seeded as fit.Draws, which since c5ab0d2 draws in float32: another stream.
        gen = torch.Generator().manual_seed(seed + 1)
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


# -- metrics ------------------------------------------------------------------------------
def cosine(g: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(...,) cosine between estimates g (..., 2) and truth (..., 2); 0 for a zero estimate."""
    dot = (g * truth).sum(-1)
    norm = np.linalg.norm(g, axis=-1) * np.linalg.norm(truth, axis=-1)
    return np.where(norm > 0, dot / np.where(norm > 0, norm, 1.0), 0.0)


def relative_error(g: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(...,) ‖g − truth‖ / ‖truth‖."""
    return np.linalg.norm(g - truth, axis=-1) / np.linalg.norm(truth, axis=-1)


def optimum() -> np.ndarray:
    """(2,) the best diagonal gains (the problem separates per coordinate)."""
    from scipy.optimize import minimize

    best = minimize(lambda k: -lqr_return(np.diag(k)), np.diag(K_BEHAVIOUR), method="Nelder-Mead")
    return np.asarray(best.x)
