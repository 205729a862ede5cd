"""The NOPG training loop: data → bandwidths → sparse model → Adam on Ĵ(θ) → policy file."""

from __future__ import annotations

import hashlib
import math
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from tqdm import tqdm

from nopg_cli import __version__
from nopg_cli.demos import MAX_MAGNITUDE, MAX_REACH, Demos
from nopg_cli.errors import NopgError
from nopg_cli.interrupts import raise_if_interrupted
from nopg_cli.mirror import mirrored
from nopg_cli.model_step import coarsen, task_step
from nopg_cli.nopg.bandwidth import action_widening, cross_validate, isotropic_actions
from nopg_cli.nopg.neighbours import state_neighbours
from nopg_cli.nopg.objective import (
    ADJUST_SHARE,
    Evaluation,
    Model,
    build_model,
    evaluate,
    row_bound,
    state_explained_share,
)
from nopg_cli.nopg.solve import DIRECT_MAX_N, SOLVERS, SolverConfig, make_solver
from nopg_cli.nopg.sparse import Selection, choose_k, mean_kl_per_k
from nopg_cli.nopg.support import (
    SUPPORT_RATIO,
    SUPPORT_WIDTH,
    Support,
    action_floor,
    best_value,
    halt_value,
    reference_log_tau,
)
from nopg_cli.nopg.variants import variant
from nopg_cli.optim import Adam
from nopg_cli.policy import PolicyFile, PolicyNet, clone_actions, make_policy
from nopg_cli.policy_metadata import START_DISTANCE_WARNING, PolicyMetadata, SupportRecord
from nopg_cli.report import start_warning
from nopg_cli.tasks import Task

DTYPE = torch.float64
PRECISIONS = ("auto", "float64", "float32")
INITS = ("auto", "bc", "random")
GRADIENTS = ("adjusted", "exact")


def kernel_dtype(precision: str, n: int) -> torch.dtype:
    """The dtype of the θ-dependent tensor work (kernels, top-k, surrogate, backward).

    "auto" is float64 while Λ may still be factorised exactly (n ≤ ``DIRECT_MAX_N``) and
    float32 above, where it is always solved iteratively: the solver stops at a relative
    residual of 1e-4, so float64 weights (1e-16) would buy nothing there, while float32
    halves the memory traffic and runs the elementwise kernels 2–3× faster; the Krylov solve
    then runs in float32 too (``solve_iterative`` follows P̂'s dtype) and returns float64 q
    and μ.
    """
    if precision == "auto":
        return torch.float32 if n > DIRECT_MAX_N else torch.float64
    return torch.float32 if precision == "float32" else torch.float64


@dataclass(frozen=True)
class FitConfig:
    """Everything that decides a fit; stored in the policy file."""

    variant: str = "d"
    iterations: int = 500
    lr: float = 1e-2
    gamma: float | None = None  # None: the task's (thesis) discount
    seed: int = 0
    k: int | None = None  # None: k* from kl_delta
    kl_delta: float = 0.01
    candidates: int = 128
    state_bandwidth: tuple[float, ...] | None = None
    action_bandwidth: tuple[float, ...] | None = None
    state_factor: tuple[float, ...] | None = None
    action_factor: tuple[float, ...] | None = None
    rho: float = 0.75
    mc_policy: int = 15  # N_π^MC, NOPG-S only
    mc_mu0: int = 15  # N_μ0^MC
    recheck_every: int = 50
    device: str = "cpu"
    precision: str = "auto"  # of the kernel and gradient tensors; see ``kernel_dtype``
    solver: str = "auto"  # ``nopg.solve.SolverConfig.method``
    pessimism: float = 1.0  # β of ``nopg.support``: 0 is Eq. 34's model, 1 leaks fully
    support_bandwidth: tuple[float, ...] | None = None  # None: CV's action bandwidths
    # Environment steps per model transition (``nopg_cli.model_step``); None: the task's.
    model_step: int | None = None
    # Add the transitions' mirror images where the task declares a symmetry
    # (``Task.mirror_signs``, ``nopg_cli.mirror``); None: whenever it does.
    mirror: bool | None = None
    # The policy's start: "bc" clones the demonstrated actions first, so a pessimistic
    # model starts where the data support it (a random policy acts off keyboard-style
    # demonstrations nearly everywhere, where every row leaks and the gradient is 0); "auto":
    # with pessimism > 0, whichever of the two starts the pessimistic Ĵ rates higher (the
    # clone of random, multimodal data is their mean action, which nobody took), else random.
    init: str = "auto"
    clone_steps: int = 300
    rival: bool = False  # with pessimism: also fit Eq. 34's model (``run_fit``)
    # Fits from this many seeds (seed, seed + 1, ...), keeping the best final Ĵ (``run_fit``):
    # a candidate against local optima such as a stall (benchmarks/results/trust_restarts.md).
    restarts: int = 1
    # The support kernel's action bandwidth is CV's times widening**support_widening: with
    # CV's own (0), the 88-step Eq. 34 policies of 10 mountaincar demonstrations count as
    # off the data and the pessimistic fit stays near the demonstrator (141 steps); with the
    # full widening (1), a policy that stalls on the slope counts as supported (seed 3 of
    # two demos: 496 steps). ½: 116 and 215 steps (benchmarks/results/trust.md).
    support_widening: float = 0.5
    # The action gradient (``objective.policy_pull``): "exact" is the model's own (Eq. 45);
    # "adjusted" removes the part of each row's action–value covariance that the
    # candidates' state offsets explain (NOPG-D only: noise-free mountain car demos then
    # stop teaching a brake, benchmarks/results/trust_adjusted.md). None: NOPG-D adjusts
    # where the data's actions follow their state (``gradient_for``), NOPG-S is exact.
    gradient: str | None = None

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise NopgError(f"precision must be one of {', '.join(PRECISIONS)}")
        if self.solver not in SOLVERS:
            raise NopgError(f"solver must be one of {', '.join(SOLVERS)}")
        variant(self.variant)  # refuses an unknown name
        if self.iterations < 0 or not 0 < self.lr < math.inf:  # `not`: NaN fails too
            raise NopgError("iterations must be ≥ 0 and lr a positive number")
        if self.gamma is not None and not 0.0 <= self.gamma < 1.0:
            raise NopgError(f"gamma must be in [0, 1), not {self.gamma}")
        if self.init not in INITS:
            raise NopgError(f"init must be one of {', '.join(INITS)}")
        if self.gradient is not None and self.gradient not in GRADIENTS:
            raise NopgError(f"gradient must be one of {', '.join(GRADIENTS)}")
        if self.gradient == "adjusted" and self.variant != "d":
            raise NopgError("the adjusted gradient is NOPG-D's; NOPG-S follows the exact one")
        if not 0.0 <= self.pessimism <= 1.0:
            raise NopgError(f"pessimism must be in [0, 1], not {self.pessimism}")
        if not 0.0 <= self.support_widening <= 1.0:
            raise NopgError(f"support-widening must be in [0, 1], not {self.support_widening}")
        if self.restarts < 1:
            raise NopgError("restarts must be ≥ 1")
        if self.k is not None and self.k < 1:
            raise NopgError("k must be ≥ 1")
        if self.model_step is not None and self.model_step < 1:
            raise NopgError("model-step must be ≥ 1")
        if self.candidates < 1 or not 0 < self.kl_delta < math.inf:
            raise NopgError("candidates must be ≥ 1 and kl_delta a positive number")
        for name in (
            "state_bandwidth",
            "action_bandwidth",
            "state_factor",
            "action_factor",
            "support_bandwidth",
        ):
            v = getattr(self, name)
            if v is not None and any(not (x > 0 and math.isfinite(x)) for x in v):
                raise NopgError(f"{name.replace('_', '-')} values must be positive")


@dataclass
class FitState:
    """What the loop produced; ``stop_reason`` is None for a fit that ran to the end."""

    net: PolicyNet
    history: list[dict[str, float]] = field(default_factory=list)
    stop_reason: str | None = None
    backtracks: int = 0  # ``AscentGuard``'s step-size halvings


def fingerprint(demos: Demos) -> str:
    """sha256 of the transition arrays: which data a policy was trained on."""
    h = hashlib.sha256()
    for k, a in demos.arrays().items():
        h.update(k.encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _per_dim(values: tuple[float, ...] | None, d: int, name: str) -> np.ndarray | None:
    if values is None:
        return None
    if len(values) == 1:
        return np.full(d, values[0])
    if len(values) != d:
        want = "1 value" if d == 1 else f"1 value or {d} (one per dimension)"
        raise NopgError(f"{name} needs {want}, got {len(values)}")
    return np.asarray(values, dtype=np.float64)


def data_warnings(demos: Demos, gamma: float) -> list[str]:
    """What makes these data unable to rank policies, in words (empty if nothing does).

    With one reward value and no terminal transition, q = r/(1 − γ) for every sample, so
    Ĵ is the same for every policy and its gradient is 0: the fit keeps its initial policy
    (e.g. mountaincar demonstrations that never reach the flag).
    """
    r = demos.rewards
    if demos.n and not demos.terminated.any() and np.ptp(r) == 0:
        return [
            f"every transition has reward {r[0]:.4g} and none ends an episode, so every "
            f"policy has the same model return {r[0] / (1 - gamma):.4g}: nothing to learn "
            "(add demonstrations that reach the goal or fail)"
        ]
    return []


def late_failures(demos: Demos, gamma: float, task: Task) -> float | None:
    """The median length of the recorded episodes that end in a failure, where it exceeds
    the discount's horizon 1/(1 − γ) (else None): a failure then weighs little in any
    return — random cart-pole data fall after ≈ 250 steps, γ = 0.99 sees ≈ 100."""
    ends = [(sl.stop - 1, sl.stop - sl.start) for sl in demos.episode_slices()]
    falls = [
        length
        for last, length in ends
        if demos.terminated[last] and task.success(True, False, length) is False
    ]
    if falls and float(np.median(falls)) > 1.0 / (1.0 - gamma):
        return float(np.median(falls))
    return None


def policy_bounds(task: Task, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The policy's action range: the task's bounds narrowed to the demonstrated actions.

    NOPG's model knows the dynamics only near the data's actions: for an action beyond
    them the action kernel still normalises over the nearest demonstrated ones, so Ĵ cannot
    tell 8 V from 24 V, and the gradient may drive the policy to untested, saturating
    actions (the thesis' cart-pole policy is likewise 5·tanh on data in ±5 V, Table C4). A
    dimension whose demonstrated actions are all equal keeps the task's bounds.
    actions: (n, dA). Returns (low, high), each (dA,).
    """
    low, high = task.action_bounds()
    lo = np.maximum(low, actions.min(axis=0))
    hi = np.minimum(high, actions.max(axis=0))
    flat = hi <= lo
    return np.where(flat, low, lo), np.where(flat, high, hi)


@dataclass(frozen=True)
class Prepared:
    """The θ-independent part of a fit."""

    model: Model
    next_states: torch.Tensor
    mu0_states: torch.Tensor
    h_s: np.ndarray
    h_a: np.ndarray
    widening: np.ndarray  # (dA,) factors applied to the CV action bandwidths
    gamma: float  # the model's discount: the task's per-step γ to the power model_step
    action_low: np.ndarray  # (dA,) the policy's range, ``policy_bounds``
    action_high: np.ndarray
    support: Support
    # The transitions the model holds (the demos, their mirror images, in k-step windows):
    # not a recording — windows overlap and end in terminal states mid-episode — so nothing
    # reads episodes from it (V_halt comes from the recorded demos).
    data: Demos
    model_step: int = 1
    step_gamma: float = 0.99  # the task's per-step discount (eval's discounted return)
    mirrored: bool = False  # ``data`` hold the demos' mirror images too
    gradient: str = "exact"  # the action gradient the fit follows (``gradient_for``)
    state_share: np.ndarray | None = None  # (dA,) ``objective.state_explained_share``


def gradient_for(cfg: FitConfig, share: np.ndarray) -> str:
    """The action gradient a fit follows: ``cfg.gradient`` where given; by default NOPG-D's
    is adjusted where the state explains at least ``ADJUST_SHARE`` of some action
    dimension (a demonstrator's actions follow the state; random or grid data's do not,
    and there the adjustment has nothing to remove), NOPG-S's exact.
    share: (dA,) ``objective.state_explained_share`` of the model's data."""
    if cfg.gradient is not None:
        return cfg.gradient
    adjust = cfg.variant == "d" and float(np.max(share)) >= ADJUST_SHARE
    return "adjusted" if adjust else "exact"


def _check_reach(h: np.ndarray, x: np.ndarray, what: str, demos: Demos) -> None:
    if not np.all(h <= MAX_MAGNITUDE):  # squared in the kernels; no data are this wide
        raise NopgError(
            f"{what} bandwidths {np.asarray(h).tolist()} are beyond {MAX_MAGNITUDE:g}; check "
            "--state-bandwidth / --action-bandwidth / the factors",
            ", ".join(demos.files) or None,
        )
    reach = np.abs(x).max(axis=0) / h
    if not (np.all(np.isfinite(h)) and np.all(h > 0) and np.all(reach <= MAX_REACH)):
        raise NopgError(
            f"{what} bandwidths {np.asarray(h).tolist()} are too small for data of magnitude "
            f"{np.abs(x).max(axis=0).tolist()} (at most {MAX_REACH:g} bandwidths across); "
            "check --state-bandwidth / --action-bandwidth / the factors",
            ", ".join(demos.files) or None,
        )


def _check_fits_task(demos: Demos, task: Task) -> None:
    """``NopgError`` unless the data are a recording of ``task``: ≥ 2 transitions, the
    task's observation and action widths, actions inside its bounds."""
    S, A = demos.observations, demos.actions
    files = ", ".join(demos.files) or None
    if demos.n < 2:
        raise NopgError(
            "needs at least 2 transitions to fit", demos.files[0] if demos.files else None
        )
    task_low, task_high = task.action_bounds()
    if A.shape[1] != len(task_low):
        raise NopgError(
            f"actions have {A.shape[1]} dimensions, task {task.name} has {len(task_low)}", files
        )
    slack = 1e-6 * (task_high - task_low)
    outside = (A < task_low - slack) | (A > task_high + slack)
    if outside.any():
        row, dim = (int(x) for x in np.argwhere(outside)[0])
        where, local = demos.locate(row)
        raise NopgError(
            f"action {A[row, dim]:.6g} at transition {local} lies outside task {task.name}'s "
            f"bounds [{task_low[dim]:g}, {task_high[dim]:g}]: not a recording of this task",
            where,
        )
    obs_dim = task.spaces()[0].shape[0]
    if S.shape[1] != obs_dim:
        raise NopgError(
            f"observations have {S.shape[1]} dimensions, task {task.name} has {obs_dim}", files
        )


def _base_bandwidths(
    S: np.ndarray,
    A: np.ndarray,
    cfg: FitConfig,
    rng: np.random.Generator,
    task_low: np.ndarray,
    task_high: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """h_s (dS,), h_a (dA,) and the support kernel's h (dA,) before the action widening, and
    the user's --action-bandwidth (None: chosen here): cross-validated where not given, the
    action one floored and made isotropic in the task's bounds, --state-factor applied."""
    dS = S.shape[1]
    hs_over = _per_dim(cfg.state_bandwidth, dS, "--state-bandwidth")
    ha_over = _per_dim(cfg.action_bandwidth, A.shape[1], "--action-bandwidth")
    if hs_over is None or ha_over is None:  # CV only for what the user did not give
        h_joint = cross_validate(np.concatenate([S, A], axis=1), rng, blocks=(dS, A.shape[1]))
        h_s, h_a = h_joint[:dS], h_joint[dS:]
    h_s = hs_over if hs_over is not None else h_s
    if ha_over is not None:
        h_a = ha_over
    else:
        h_a = np.maximum(h_a, action_floor(A, task_high - task_low))
        # The shape follows the task's bounds (what the actuators span), the widening below
        # the policy's range (which actions it can ask the model about).
        h_a = isotropic_actions(h_a, task_low, task_high)
    # The support kernel: the transition kernel's shape, and only √ of the widening that
    # serves the gradient (``FitConfig.support_widening``, applied below). With CV's own
    # per-dimension shape instead, data whose actions lie on a
    # manifold (the appendix-B LQR: u₁ − u₂ fixed by the state) get h ≈ 0 across it, and
    # even the behaviour's mean gain leaked on 22 % of its rows.
    h_support = _per_dim(cfg.support_bandwidth, A.shape[1], "--support-bandwidth")
    if h_support is None:
        h_support = h_a.copy()
    sf = _per_dim(cfg.state_factor, dS, "--state-factor")
    if sf is not None:
        h_s = h_s * sf
    return h_s, h_a, h_support, ha_over


def prepare(
    demos: Demos,
    task: Task,
    cfg: FitConfig,
    rng: np.random.Generator,
    mu0: np.ndarray | None = None,
) -> Prepared:
    """Bandwidths, μ₀ draws (unless given, (N0, dS)) and the state neighbourhoods
    (Algorithm 1's inputs). Long because its steps depend on each other in this order
    (neighbours need h_s, the widening needs the neighbours, the support kernel the
    widening); the checks and the first bandwidths are their own functions."""
    _check_fits_task(demos, task)
    step = cfg.model_step or task_step(demos, task.model_step)
    step_gamma = task.gamma if cfg.gamma is None else cfg.gamma
    values = demos
    if cfg.mirror and task.mirror_signs is None:
        raise NopgError(f"task {task.name} declares no mirror symmetry; fit without --mirror")
    signs = None if cfg.mirror is False else task.mirror_signs
    if signs is not None:
        demos = mirrored(demos, signs)  # itself where the data hold their images already
    with_images = demos is not values
    # The recorded actions, not the k-step means: their range would depend on where the
    # data's episodes ended (a window a fall cuts short keeps one raw action).
    low, high = policy_bounds(task, demos.actions)
    demos = coarsen(demos, step, step_gamma)
    gamma = step_gamma**step
    S, A = demos.observations, demos.actions
    task_low, task_high = task.action_bounds()
    h_s, h_a, h_support, ha_over = _base_bandwidths(S, A, cfg, rng, task_low, task_high)
    _check_reach(h_s, np.concatenate([S, demos.next_observations]), "state", demos)
    if mu0 is None:
        mu0 = task.sample_mu0(rng, cfg.mc_mu0)
    next_nb = state_neighbours(S, demos.next_observations, h_s, cfg.candidates, DTYPE)
    mu0_nb = state_neighbours(S, mu0, h_s, cfg.candidates, DTYPE)
    af = _per_dim(cfg.action_factor, A.shape[1], "--action-factor")
    widening = np.ones(A.shape[1])
    At = torch.as_tensor(A, dtype=DTYPE)
    nbr_actions = At[next_nb.idx]  # (n, K, dA): the share's and the widening's
    share = state_explained_share(next_nb.log_psi, nbr_actions, At).numpy()
    gradient = gradient_for(cfg, share)
    if af is not None:
        h_a = h_a * af
    elif ha_over is None:
        widening = action_widening(next_nb.log_psi, nbr_actions, h_a, low, high, rng, cfg.rho)
        h_a = h_a * widening
    if cfg.support_bandwidth is None:
        h_support = h_support * widening**cfg.support_widening
    _check_reach(h_a, A, "action", demos)
    _check_reach(h_support, A, "support", demos)
    support = support_model(demos, task, cfg, h_s, h_support, values, step_gamma)
    model = build_model(
        torch.as_tensor(A, dtype=DTYPE),
        torch.as_tensor(demos.rewards, dtype=DTYPE),
        torch.as_tensor(demos.terminated),
        next_nb,
        mu0_nb,
        torch.as_tensor(h_a, dtype=DTYPE),
        gamma,
        support,
        torch.as_tensor(S / h_s, dtype=DTYPE) if gradient == "adjusted" else None,
    )
    return Prepared(
        model=model,
        next_states=torch.as_tensor(demos.next_observations, dtype=DTYPE),
        mu0_states=torch.as_tensor(mu0, dtype=DTYPE),
        h_s=h_s,
        h_a=h_a,
        widening=widening,
        gamma=gamma,
        action_low=low,
        action_high=high,
        support=support,
        data=demos,
        model_step=step,
        step_gamma=step_gamma,
        mirrored=with_images,
        gradient=gradient,
        state_share=share,
    )


def support_model(
    demos: Demos,
    task: Task,
    cfg: FitConfig,
    h_s: np.ndarray,
    h_a: np.ndarray,
    values: Demos,
    gamma: float,
) -> Support:
    """The support measure of ``nopg.support`` for the model's transitions ``demos``: the
    leave-one-out density reference from each sample's state neighbours without itself,
    and V_halt and the best value from the recorded episodes ``values`` at the per-step
    ``gamma`` (the model's overlapping k-step windows would count each reward k times)."""
    S, A = demos.observations, demos.actions
    self_nb = state_neighbours(S, S, h_s, cfg.candidates + 1, DTYPE)
    At, h = torch.as_tensor(A, dtype=DTYPE), torch.as_tensor(h_a, dtype=DTYPE)
    if self_nb.k > 1:
        log_psi, idx = self_nb.log_psi[:, 1:], self_nb.idx[:, 1:]
    else:  # a single sample: nothing to leave it out against; it supports itself
        log_psi, idx = self_nb.log_psi, self_nb.idx
    # An episode that can end (a fall, a goal) makes "nothing more to earn" an outcome.
    can_end = task.can_end or bool(values.terminated.any())
    log_tau, log_tau_start = reference_log_tau(log_psi, At[idx], At, h, SUPPORT_RATIO)
    return Support(
        h=h,
        log_tau=log_tau,
        log_tau_start=log_tau_start,
        width=SUPPORT_WIDTH,
        beta=cfg.pessimism,
        halt_value=halt_value(
            values.rewards, values.terminated, list(values.episode_slices()), gamma, can_end
        ),
        best_value=best_value(values.rewards, gamma, can_end),
    )


class Draws:
    """Seeded reparameterisation noise η for NOPG-S (fresh each update), none for NOPG-D."""

    def __init__(self, cfg: FitConfig, n: int, n0: int, dA: int) -> None:
        self.z = cfg.mc_policy if variant(cfg.variant).stochastic else 0
        self.shapes = ((n, self.z, dA), (n0, self.z, dA))
        self.gen = torch.Generator().manual_seed(cfg.seed + 1)

    def __call__(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        if not self.z:
            return None, None
        # Drawn in float32, computed with in float64: torch's vectorised normal sampler is
        # float32's only (10⁴ × 15 draws: 0.6 ms against 3.2 ms), and η's own rounding at
        # 1e-7 is far below the Monte-Carlo error of 15 draws.
        return tuple(  # type: ignore[return-value]
            torch.randn(s, generator=self.gen, dtype=torch.float32).to(DTYPE) for s in self.shapes
        )


class Updater:
    """The θ-dependent state of one fit: the policy on its device, Adam, the action draws
    and the fit's ``Solver``, which carries warm starts and a preconditioner from one update
    to the next. ``run_fit`` and ``benchmarks/speed.py`` run the same updates."""

    def __init__(self, prep: Prepared, net: PolicyNet, cfg: FitConfig) -> None:
        n = prep.data.n  # the model's transitions (k-step windows, mirror images included)
        # --device moves the θ-dependent tensor work (kernels, top-k, backward); the sparse
        # solve always runs on the CPU with scipy.
        self.device = torch.device(cfg.device)
        self.dtype = kernel_dtype(cfg.precision, n)
        self.model = prep.model.to(self.device, self.dtype)
        self.net = net.to(self.device)
        self.next_states = prep.next_states.to(self.device)
        self.mu0_states = prep.mu0_states.to(self.device)
        self.variant = variant(cfg.variant)  # chosen once: NOPG-D or NOPG-S
        self.draws = Draws(cfg, n, len(prep.mu0_states), len(prep.action_low))
        self.opt = Adam(net.parameters(), lr=cfg.lr)
        self.solver = make_solver(SolverConfig(method=cfg.solver))
        self.selection = Selection()  # each row's top k, refreshed where it changed

    def evaluate(
        self, k: int, grad: bool = True, rows: bool = False, support: bool = False
    ) -> Evaluation:
        eta_next, eta0 = (None if e is None else e.to(self.device) for e in self.draws())
        with torch.set_grad_enabled(grad):
            return evaluate(
                self.model,
                self.variant,
                self.net.draws(self.next_states, eta_next),
                self.net.draws(self.mu0_states, eta0),
                k,
                self.solver,
                with_rows=rows,
                with_support=support,
                selection=self.selection,
                eta_next=eta_next,
            )

    def backward(self, ev: Evaluation) -> bool:
        """Gradients of −Ĵ's surrogate into the policy; False if any is non-finite."""
        self.opt.zero_grad()
        if ev.surrogate.requires_grad:
            (-ev.surrogate).backward()
        return all(
            p.grad is None or bool(torch.isfinite(p.grad).all()) for p in self.net.parameters()
        )

    def restart(self, lr: float) -> None:
        """A fresh Adam at ``lr`` and no warm starts (after ``AscentGuard`` moved θ back)."""
        self.opt = Adam(self.net.parameters(), lr=lr)
        self.solver.reset()

    def step(self, ev: Evaluation) -> None:
        self.opt.step()
        self.solver.accept(ev.q, ev.mu)

    def bound(self) -> dict[str, float]:
        with torch.no_grad():
            beta = row_bound(self.model, self.net.draws(self.next_states, None)).cpu().double()
        return {"mean": float(beta.mean()), "median": float(beta.median())}


def copy_state(net: PolicyNet) -> dict[str, torch.Tensor]:
    """A detached copy of the policy's parameters, to restore with ``load_state_dict``."""
    return {kk: v.clone() for kk, v in net.state_dict().items()}


class AscentGuard:
    """Backtracking for the pessimistic model's ascent, and its best policy.

    The leak ramps over a few nats of log density, so Ĵ has cliffs: an Adam step of lr in
    every weight can carry the policy off the data, where every row leaks fully and the
    gradient is 0, and the fit never comes back (two noise-free mountaincar demos, lr
    1e-2: Ĵ −81.6 → −100 in 6 updates, and −100 for the remaining 494; at lr 1e-3 it
    climbs steadily). When Ĵ drops by more than ``DROP`` × the span of returns the data
    allow below the best so far, the guard restores the best parameters, halves the
    learning rate and restarts Adam and the warm starts. ``run_fit`` returns the best
    policy if the last one is worse. Eq. 34's model (β = 0) runs without it, unchanged.
    """

    DROP = 0.02
    MIN_LR = 1e-5

    def __init__(self, prep: Prepared, lr: float) -> None:
        self.tol = self.DROP * prep.support.span
        self.lr = lr
        self.best: dict[str, torch.Tensor] | None = None
        self.best_j = -math.inf
        self.backtracks = 0

    def accept(self, j_hat: float, net: PolicyNet, up: Updater) -> bool:
        """Whether to step from these parameters (else they were replaced by the best)."""
        if j_hat >= self.best_j:
            self.best_j = j_hat
            self.best = copy_state(net)
            return True
        if j_hat >= self.best_j - self.tol or self.best is None or self.lr <= self.MIN_LR:
            return True
        net.load_state_dict(self.best)
        self.lr *= 0.5
        self.backtracks += 1
        up.restart(self.lr)
        return False


def choose_start(
    up: Updater, demos: Demos, cfg: FitConfig, previous: PolicyNet | None = None
) -> dict[str, float]:
    """Set the policy's initial parameters (``FitConfig.init``); the Ĵ of each start tried.

    ``previous`` (``fit --refit``): a policy fitted before, on part of these data; it is
    one more start, kept when the model rates it at least as high as the others (else
    the dict says ``previous_rejected``)."""
    use_bc = cfg.init == "bc" or (cfg.init == "auto" and cfg.pessimism > 0)
    if not use_bc and previous is None:
        return {}
    tried: dict[str, float] = {}
    if use_bc:
        if cfg.init == "auto":
            tried["random"] = up.evaluate(up.model.next_nb.k, grad=False).j_hat
            random_start = copy_state(up.net)
        clone_actions(up.net, demos.observations, demos.actions, cfg.clone_steps, seed=cfg.seed)
        if cfg.init == "auto":
            tried["bc"] = up.evaluate(up.model.next_nb.k, grad=False).j_hat
            if not tried["bc"] >= tried["random"]:  # NaN-safe: a NaN clone loses
                up.net.load_state_dict(random_start)
    if previous is not None:
        best = max(tried.values(), default=-math.inf)
        if not tried:
            best = up.evaluate(up.model.next_nb.k, grad=False).j_hat
        fresh = copy_state(up.net)
        continue_from(up.net, previous)
        tried["previous"] = up.evaluate(up.model.next_nb.k, grad=False).j_hat
        if not tried["previous"] >= best:
            up.net.load_state_dict(fresh)
            tried["previous_rejected"] = 1.0
    up.restart(cfg.lr)
    return tried


def continue_from(net: PolicyNet, previous: PolicyNet) -> None:
    """Copy ``previous``'s weights and input scaling into ``net`` (its action range stays
    the new data's), or ``NopgError`` where the two networks differ in shape."""
    own = net.state_dict()
    theirs = {k: v for k, v in previous.state_dict().items() if k not in ("centre", "half_range")}
    if any(k not in own or own[k].shape != v.shape for k, v in theirs.items()):
        raise NopgError("--refit: that policy's network has another shape or variant")
    net.load_state_dict({**own, **{k: v.to(own[k].dtype) for k, v in theirs.items()}})


def optimise(
    prep: Prepared, cfg: FitConfig, progress: bool, desc: str, previous: PolicyNet | None = None
) -> tuple[Updater, FitState, int, Evaluation, dict[str, Any]]:
    """Adam on one model's Ĵ from ``choose_start``'s policy. Returns the updater (its net
    holding the policy to keep), the loop's state, the final k, that policy's evaluation
    (with its off-data share) and what it tried. Long because the loop's stops (NaN,
    Ctrl+C), the ascent guard and the k* re-check share its locals; the start
    (``choose_start``) and the guard (``AscentGuard``) are already their own."""
    low, high = prep.action_low, prep.action_high
    net = make_policy(cfg.variant, prep.data.observations, low, high, cfg.seed)
    up = Updater(prep, net, cfg)
    t0 = time.perf_counter()
    raise_if_interrupted()  # a signal the preparation lost: nothing to save yet
    info: dict[str, Any] = {"starts_tried": choose_start(up, prep.data, cfg, previous)}
    info["truncation_bound"] = {"initial": up.bound()}
    first = up.evaluate(up.model.next_nb.k, grad=False, rows=cfg.k is None)
    if cfg.k is None:
        assert first.rows is not None  # asked for above
        k = choose_k(first.rows, cfg.kl_delta)
    else:
        k = cfg.k
    k = min(k, up.model.next_nb.k)  # ≤ candidates
    state = FitState(net=net)
    t_loop = time.perf_counter()
    info["start_s"] = t_loop - t0
    good = copy_state(net)
    guard = AscentGuard(prep, cfg.lr) if up.model.pessimistic else None
    solves: dict[str, int] = {}  # updates solved by each method (``SolverConfig``)
    info["solves"] = solves
    # disable=None: a bar on a terminal, silence in logs and pipes (make demo, CI).
    bar = tqdm(range(cfg.iterations), disable=None if progress else True, desc=desc, unit="it")
    if progress and bar.disable:  # no bar (a log, a pipe): one line says where the fit is
        tqdm.write(f"{desc}: {cfg.iterations} updates; Ctrl+C now stops and saves", file=sys.stderr)
    try:
        for it in bar:
            raise_if_interrupted()  # one the loop's own handler did not see
            recheck = cfg.k is None and cfg.recheck_every and (it + 1) % cfg.recheck_every == 0
            ev = up.evaluate(k, rows=bool(recheck))
            grads_ok = up.backward(ev)
            if not (math.isfinite(ev.j_hat) and grads_ok):
                state.stop_reason = f"non-finite Ĵ or gradient at update {it}"
                break
            good = copy_state(net)
            state.history.append({"update": it, "j_hat": ev.j_hat, "k": k})
            if ev.solve is not None:
                solves[ev.solve.method] = solves.get(ev.solve.method, 0) + 1
            bar.set_postfix(J=f"{ev.j_hat:.4g}", k=k)
            if guard is not None and not guard.accept(ev.j_hat, net, up):
                continue
            up.step(ev)
            if recheck and ev.rows is not None:
                if float(mean_kl_per_k(ev.rows)[k - 1]) > cfg.kl_delta:
                    k = choose_k(ev.rows, cfg.kl_delta)
    except KeyboardInterrupt:
        state.stop_reason = "interrupted"
    finally:
        bar.close()
    info["updates_s"] = time.perf_counter() - t_loop
    # Keep the last step's parameters unless the loop stopped on a non-finite value or they
    # evaluate to one; then fall back to the last parameters that evaluated finite.
    final = None
    if state.stop_reason is None or state.stop_reason == "interrupted":
        final = up.evaluate(k, grad=False, support=True)
    if final is None or not math.isfinite(final.j_hat):
        net.load_state_dict(good)
        final = up.evaluate(k, grad=False, support=True)
    if guard is not None and guard.best is not None and final.j_hat < guard.best_j:
        net.load_state_dict(guard.best)  # the pessimistic model's best policy of the fit
        final = up.evaluate(k, grad=False, support=True)
    if guard is not None:
        state.backtracks = guard.backtracks
    return up, state, k, final, info


Fit = tuple["Updater", FitState, int, Evaluation, dict[str, Any]]


def _restarts(
    prep: Prepared,
    cfg: FitConfig,
    progress: bool,
    desc: str,
    fit: Fit,
    spent: dict[str, float],
    solves: dict[str, int],
) -> tuple[Fit, dict[str, int]]:
    """``cfg.restarts`` − 1 more fits from seeds seed + 1, ...; the one with the best final Ĵ
    is kept (with its own starts and bounds). Adds their times to ``spent``."""
    up, state, k, final, info = fit
    tried, kept = [], 0
    for r in range(1, cfg.restarts):
        if state.stop_reason is not None:
            break
        cfg_r = replace(cfg, seed=cfg.seed + r)
        fit_r = optimise(prep, cfg_r, progress, f"{desc} {r}")
        for key in spent:
            spent[key] += fit_r[4].pop(key)
        for method, count in fit_r[4].pop("solves").items():
            solves[method] = solves.get(method, 0) + count
        tried.append(fit_r[3].j_hat)
        if fit_r[1].stop_reason is None and fit_r[3].j_hat > final.j_hat:
            (up, state, k, final, info), kept = fit_r, r
        if fit_r[1].stop_reason == "interrupted":
            state.stop_reason = "interrupted"
    if tried:
        info["restart_j_hats"], info["restart_kept"] = tried, kept
    return (up, state, k, final, info), solves


def _rival(
    prep: Prepared,
    cfg: FitConfig,
    progress: bool,
    up: Updater,
    state: FitState,
    k: int,
    final: Evaluation,
    info: dict[str, Any],
) -> Evaluation:
    """``cfg.rival``: fit Eq. 34's model from its own start and keep its policy (in
    ``up.net``) when the pessimistic model rates it higher; returns the kept evaluation."""
    net = up.net
    sup0 = replace(prep.support, beta=0.0)
    prep0 = replace(prep, model=replace(prep.model, support=sup0), support=sup0)
    cfg0 = replace(cfg, pessimism=0.0)
    up0, state0, *_ = optimise(prep0, cfg0, progress, "nopg fit, Eq. 34 rival")
    own = copy_state(net)
    net.load_state_dict(up0.net.state_dict())
    rival = up.evaluate(k, grad=False, support=True)
    info["rival_j_hat"] = rival.j_hat
    info["own_j_hat"] = final.j_hat
    if state0.stop_reason is None and rival.j_hat > final.j_hat:
        final, info["chosen"] = rival, "eq34"
        state.history += [{**h, "rival": 1.0} for h in state0.history]
    else:
        net.load_state_dict(own)
    if state0.stop_reason == "interrupted":
        state.stop_reason = "interrupted"
    return final


def run_fit(
    demos: Demos,
    task: Task,
    cfg: FitConfig,
    *,
    progress: bool = True,
    previous: PolicyNet | None = None,
) -> tuple[PolicyFile, FitState]:
    """Fit a policy; Ctrl+C or a NaN stops early and keeps the last good policy.
    ``previous``: a policy to continue from where the model rates it best (``choose_start``).

    With pessimism > 0 and ``cfg.rival``, Eq. 34's model is fitted too, from its own random
    start, and its policy is kept instead when the *pessimistic* model rates it higher: the
    optimistic model explores further from the data, the pessimistic one judges. Long
    because it assembles the policy file (metadata, timings, model snapshot) from every
    phase; the phases themselves are ``prepare``, ``optimise``, ``_restarts``, ``_rival``.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    prep = prepare(demos, task, cfg, rng)
    low, high = prep.action_low, prep.action_high
    desc = "nopg fit" if cfg.pessimism == 0 or not cfg.rival else "nopg fit, pessimistic"
    t_prep = time.perf_counter()
    up, state, k, final, info = optimise(prep, cfg, progress, desc, previous)
    spent = {key: info.pop(key) for key in ("start_s", "updates_s")}
    solves = info.pop("solves")
    (up, state, k, final, info), solves = _restarts(
        prep, cfg, progress, desc, (up, state, k, final, info), spent, solves
    )
    t_opt = time.perf_counter()
    net = up.net
    info["chosen"] = "pessimistic" if prep.model.pessimistic else "eq34"
    if prep.model.pessimistic and cfg.rival and state.stop_reason is None:
        final = _rival(prep, cfg, progress, up, state, k, final, info)
    bounds = info.pop("truncation_bound")
    bounds["final"] = up.bound()
    net.to("cpu")
    # After Ctrl+C the user wants the policy now: the checks that solve other models are skipped.
    support, warnings = trust_checks(
        demos, task, cfg, prep, net, k, final, extra_solves=state.stop_reason != "interrupted"
    )
    meta = _metadata(demos, task, cfg, prep, k, state, final.j_hat, low, high)
    meta.selection = info  # starts tried, and which fit's policy was kept, with Ĵs
    meta.truncation_bound = bounds
    meta.solver = {"method": cfg.solver, "updates_by": solves}
    meta.support = support
    meta.warnings += warnings
    # Wall seconds of each phase (not part of the result: a rerun differs only here).
    meta.timing = {
        "prepare_s": t_prep - t0,
        **spent,  # over every restart
        "after_s": time.perf_counter() - t_opt,  # rival fit, final evaluation, trust checks
    }
    data = prep.data  # the model's transitions: the recorded ones, or k-step windows of them
    snapshot = {
        "support_states": torch.as_tensor(data.observations, dtype=DTYPE),
        "support_actions": torch.as_tensor(data.actions, dtype=DTYPE),
        "support_next_states": torch.as_tensor(data.next_observations, dtype=DTYPE),
        "q": torch.as_tensor(final.q),
        "mu": torch.as_tensor(final.mu),
        "h_s": torch.as_tensor(prep.h_s),
        "h_a": torch.as_tensor(prep.h_a),
        # For eval's preview of the support measure (``evaluate.model_preview``).
        "support_terminated": torch.as_tensor(data.terminated),
        "mu0_states": prep.mu0_states,
    }
    return PolicyFile(net=net, metadata=meta, model=snapshot), state


OFF_DATA_WARNING = 0.10
WORST_TOLERANCE = 0.01  # of the span between the worst and the best return the data allow


def trust_checks(
    demos: Demos,
    task: Task,
    cfg: FitConfig,
    prep: Prepared,
    net: PolicyNet,
    k: int,
    ev: Evaluation,
    extra_solves: bool = True,
) -> tuple[SupportRecord, list[str]]:
    """The fitted policy's support metadata and the warnings that say where its Ĵ cannot be
    trusted: visits off the data, a model that rates even constant actions at the best
    return (``constant_j_hats``), Ĵ at the worst return, Ĵ resting on the state bandwidth
    (``bandwidth_sensitivity``, pessimistic fits only). ev: the policy's final evaluation;
    extra_solves: False skips the two checks that solve other models (after Ctrl+C)."""
    meta = support_metadata(prep.support, ev.off_data)
    meta.start_distance = start_distance(prep)
    warnings = []
    if meta.start_distance > START_DISTANCE_WARNING:
        warnings.append(start_warning(meta.start_distance, task.name))
    if ev.off_data is not None and ev.off_data > OFF_DATA_WARNING:
        warnings.append(off_data_warning(ev.off_data))
    worst, span = prep.support.halt_value, prep.support.span
    best = prep.support.best_value
    flat = constant_j_hats(prep, cfg, k) if extra_solves else []
    if flat and all(math.isfinite(j) and best - j <= WORST_TOLERANCE * span for j in flat):
        warnings.append(flat_warning(best, late_failures(demos, prep.step_gamma, task), prep))
    if math.isfinite(ev.j_hat) and ev.j_hat <= worst + WORST_TOLERANCE * span:
        warnings.append(
            f"the model rates the fitted policy at J_hat {ev.j_hat:.4g}, about the worst "
            f"return the data allow ({worst:.4g}): it found no policy that does better on "
            "these data (record demonstrations that reach the goal from more states)"
        )
    if extra_solves and prep.model.pessimistic and math.isfinite(ev.j_hat):
        alt = bandwidth_sensitivity(demos, task, cfg, prep, net, k)
        meta.j_hat_state_bandwidth = alt
        factor = min(alt, key=lambda f: alt[f])
        if ev.j_hat - alt[factor] > SENSITIVITY_WARNING * span:
            warnings.append(
                f"J_hat rests on the state bandwidth: {ev.j_hat:.4g}, but {alt[factor]:.4g} "
                f"with it ×{factor}; the data do not pin this policy's return down (record "
                "where the policy goes; nopg eval --png)"
            )
    return meta, warnings


def start_distance(prep: Prepared) -> float:
    """The median, over μ₀'s draws, of the distance from the start to the nearest state the
    model holds, in state bandwidths (‖(s₀ − sⱼ)/h_s‖).

    The support measure judges the start's decisions by the actions taken near it however
    far "near" is (``support.conditional``: data that start elsewhere must not make every
    start leak), so a start the data never reach is invisible to it: 10³ random pendulum
    samples from upright hold no state within 10 bandwidths of the bottom at rest, where
    evaluation starts, and every seed's Ĵ (−110 … −180) describes some other state's future
    (rollouts earn −250 discounted, −3 800 in all). Mountaincar demonstrations and
    cart-pole data lie within 1.6 bandwidths of theirs (benchmarks/notes/trust.md).
    """
    scale = np.asarray(prep.h_s, dtype=np.float64)
    data = np.asarray(prep.data.observations, dtype=np.float64) / scale
    starts = prep.mu0_states.numpy().astype(np.float64) / scale
    dist, _ = cKDTree(data).query(starts, k=1, workers=1)
    return float(np.median(dist))


def constant_j_hats(prep: Prepared, cfg: FitConfig, k: int) -> list[float]:
    """Eq. 34's Ĵ (no leak: every data action is supported) of the two constant policies
    at the ends of the policy's range. Where a model rates even those at the best return
    the data allow, it does not see its dynamics lead anywhere: on random cart-pole data
    with one-step transitions, a PD balancer, a controller that pushes the pole over and
    both constants all get Ĵ ≈ 99.9 of 100 (``tests/test_model_step.py``)."""
    model = replace(prep.model, support=None)
    n0, rows = len(prep.mu0_states), variant(cfg.variant)
    out = []
    for a in (prep.action_low, prep.action_high):
        act = torch.as_tensor(a, dtype=model.dtype)
        ev = evaluate(
            model, rows, act.expand(model.n, 1, -1), act.expand(n0, 1, -1), min(k, model.next_nb.k)
        )
        out.append(ev.j_hat)
    return out


def flat_warning(best: float, late: float | None, prep: Prepared) -> str:
    """The model rates constant actions at about the best return: Ĵ cannot rank policies."""
    why = (
        f"; the recorded failures come after {late:.0f} steps (median), beyond the discount's "
        f"horizon 1/(1 - gamma) = {1.0 / (1.0 - prep.step_gamma):.0f} steps"
        if late is not None
        else ""
    )
    return (
        f"the model rates even a constant action at about the best return the data allow "
        f"({best:.4g}): J_hat cannot tell a policy that fails from one that works{why} (nopg eval "
        f"shows which; record episodes that fail sooner, fit with --gamma closer to 1, or, "
        f"where one step barely moves the state, with a --model-step above {prep.model_step})"
    )


def off_data_warning(off: float) -> str:
    return (
        f"the model predicts {100 * off:.0f}% of the policy's visits act where no "
        "demonstration acted alike, so J_hat is a guess there; record demonstrations where "
        "the policy goes (nopg eval --png shows where)"
    )


SENSITIVITY_FACTORS = (0.7, 1.4)
SENSITIVITY_WARNING = 0.2  # of the span between the worst and the best return


def bandwidth_sensitivity(
    demos: Demos, task: Task, cfg: FitConfig, prep: Prepared, net: PolicyNet, k: int
) -> dict[str, float]:
    """The fitted policy's pessimistic Ĵ under models whose state bandwidths are
    ``SENSITIVITY_FACTORS`` × the fit's (action and support kernels kept): a two-member
    bandwidth ensemble, as a check rather than an objective. Where the kernel's reach
    carries the model between sparse data (1000 random pendulum samples: Ĵ −178 at ×1,
    −437 at ×0.7, a rollout earns −3752), Ĵ falls when the reach shrinks; where the data
    decide (mountaincar demonstrations) it moves by a few per cent of the span."""
    out = {}
    for f in SENSITIVITY_FACTORS:
        alt = replace(
            cfg,
            state_bandwidth=tuple(float(x) for x in prep.h_s * f),
            state_factor=None,
            action_bandwidth=tuple(float(x) for x in prep.h_a),
            action_factor=None,
            support_bandwidth=tuple(float(x) for x in prep.support.h),
            gradient=prep.gradient,  # the fit's, not one re-decided from the scaled kernel
        )
        p = prepare(demos, task, alt, np.random.default_rng(cfg.seed), prep.mu0_states.numpy())
        up = Updater(p, net, alt)
        out[f"{f:g}"] = up.evaluate(min(k, up.model.next_nb.k), grad=False).j_hat
    return out


def support_metadata(sup: Support, off_data: float | None) -> SupportRecord:
    """The support measure's settings (``eval`` recomputes it) and the fit's off-data share."""
    return SupportRecord(
        h=sup.h.tolist(),
        log_tau=sup.log_tau,
        log_tau_start=sup.log_tau_start,
        width=sup.width,
        pessimism=sup.beta,
        halt_value=sup.halt_value,
        top_value=sup.best_value,
        off_data=off_data,
    )


def _metadata(demos, task, cfg, prep, k, state, j_hat, low, high) -> PolicyMetadata:
    """The fit's own fields; ``run_fit`` adds the per-phase reports."""
    return PolicyMetadata(
        task=task.name,
        env_id=task.env_id,
        env_kwargs=task.metadata_kwargs,
        variant=cfg.variant,
        obs_dim=demos.state_dim,
        act_dim=demos.action_dim,
        action_low=low.tolist(),
        action_high=high.tolist(),
        state_labels=list(task.state_labels),
        gamma=prep.step_gamma,
        model_step=prep.model_step,
        mirrored=prep.mirrored,
        h_s=prep.h_s.tolist(),
        h_a=prep.h_a.tolist(),
        action_widening=prep.widening.tolist(),
        gradient=prep.gradient,
        state_share=None if prep.state_share is None else prep.state_share.tolist(),
        k=k,
        kernel_dtype=str(kernel_dtype(cfg.precision, prep.data.n)).removeprefix("torch."),
        candidates=prep.model.next_nb.k,
        n=prep.data.n,
        data_fingerprint=fingerprint(demos),
        data_files=list(demos.files),
        j_hat=j_hat,
        history=state.history,
        stop_reason=state.stop_reason,
        backtracks=state.backtracks,
        warnings=data_warnings(demos, prep.step_gamma),
        config=asdict(cfg),
        package_version=__version__,
        created_at=datetime.now(timezone.utc).isoformat(timespec="seconds"),
    )
