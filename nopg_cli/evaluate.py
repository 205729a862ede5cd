"""Rollouts of a policy under the task's evaluation protocol, and their returns."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field, fields

import numpy as np
import torch

from nopg_cli.fit import FitConfig
from nopg_cli.guide import support_model
from nopg_cli.nopg.maps import basis, project, thin_fraction, thin_mass
from nopg_cli.nopg.objective import off_data_share
from nopg_cli.policy import PolicyFile, PolicyNet
from nopg_cli.policy_metadata import PolicyMetadata
from nopg_cli.tasks import Task

# For policy files that predate a metadata key: the fit's own defaults, from one place.
DEFAULTS = FitConfig()

ActionFn = Callable[[np.ndarray], np.ndarray]


@dataclass
class Episode:
    """One rollout: observations (T+1, dS), actions (T, dA), rewards (T,), optional frames."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool
    truncated: bool
    success: bool | None
    frames: list[np.ndarray] = field(default_factory=list)

    @property
    def ret(self) -> float:
        return float(self.rewards.sum())

    def discounted(self, gamma: float) -> float:
        return float((self.rewards * gamma ** np.arange(len(self.rewards))).sum())

    @property
    def length(self) -> int:
        return int(len(self.rewards))


@dataclass
class PhaseMaps:
    """NOPG's value function and state distribution on a grid over a 2-D phase plane.

    ``value[iv, iu]`` = V̂(s) = ε(s)ᵀq (Eq. 39) and ``distribution[iv, iu]`` = μ̂(s) = ε(s)ᵀμ
    (Eq. 44) at u = ``u[iu]``, v = ``v[iv]`` (both ascending), the other state dimensions
    held at 0; ``demo_points`` (m, 2) are the demonstration states in the same plane.
    """

    labels: tuple[str, str]
    u: np.ndarray
    v: np.ndarray
    value: np.ndarray
    distribution: np.ndarray
    demo_points: np.ndarray


@dataclass
class EvalSummary:
    """The numbers ``nopg eval`` reports. The model's: Ĵ, γ and ``thin_mass`` (the share
    of its predicted decisions taken off the data). The rollouts' (None without them):
    returns, success, length, discounted return, and the three warnings' measures —
    ``overrated_by`` (Ĵ above the discounted return beyond tolerance), ``failed_episodes``,
    ``rollout_thin`` (share of visited states where the data are thin)."""

    j_hat: float
    gamma: float
    thin_mass: float | None = None
    # From the policy file: the start's distance to the data in state bandwidths (fit's).
    start_distance: float | None = None
    episodes: int | None = None
    return_mean: float | None = None
    return_ci95: float | None = None
    return_min: float | None = None
    return_max: float | None = None
    length_mean: float | None = None
    success_rate: float | None = None
    discounted_mean: float | None = None
    discounted_ci95: float | None = None
    overrated_by: float | None = None
    failed_episodes: int | None = None
    rollout_thin: float | None = None

    @property
    def rolled_out(self) -> bool:
        return self.episodes is not None

    def items(self) -> list[tuple[str, float | int | None]]:
        """(name, value) of every number, rollout ones only when there were rollouts."""
        pairs = [(f.name, getattr(self, f.name)) for f in fields(self)]
        return [(k, v) for k, v in pairs if self.rolled_out or k in MODEL_NUMBERS]


MODEL_NUMBERS = ("j_hat", "gamma", "thin_mass", "start_distance")


@dataclass
class EvalData:
    """Everything ``nopg eval`` shows: rollouts, their phase-plane paths, the maps, the
    training history stored in the policy file, and the summary numbers."""

    task: str
    state_labels: tuple[str, ...]
    episodes: list[Episode]
    phase_paths: list[np.ndarray]  # per episode (T+1, 2), empty without a phase plane
    maps: PhaseMaps | None
    history: list[dict[str, float]]
    summary: EvalSummary


def policy_actions(net: PolicyNet, sample: bool = False, seed: int = 0) -> ActionFn:
    """obs (dS,) → action (dA,): the mean action, or a draw from NOPG-S with ``sample``."""
    gen = torch.Generator().manual_seed(seed)

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float64).unsqueeze(0)
            mean, std = net.mean_std(o)
            if sample:
                mean = mean + std * torch.randn(mean.shape, generator=gen, dtype=mean.dtype)
            return mean[0].numpy()

    return act


def rollout(
    task: Task,
    act: ActionFn,
    episodes: int,
    seed: int = 0,
    horizon: int | None = None,
    render: bool = False,
    max_frames: int = 1000,
    render_episodes: int = 3,
) -> list[Episode]:
    """``episodes`` rollouts from the task's evaluation start states, actions clipped.

    With ``render``, frames are kept for the first ``render_episodes`` episodes and at most
    ``max_frames`` steps of each: a 10⁴-step cart-pole episode would otherwise hold GBs.
    Long because the step loop keeps several per-step records together (observations,
    actions, rewards, frames); a helper would have to pass them all back.
    """
    rng = np.random.default_rng(seed)
    if render:  # rgb_array frames never need a window; without this SDL may complain
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    env = task.make_env(render_mode="rgb_array" if render else None, horizon=horizon)
    low, high = task.action_bounds()
    out: list[Episode] = []
    try:
        for _ in range(episodes):
            obs = task.reset_eval(env, rng)
            observations, actions, rewards, frames = [obs], [], [], []
            keep_frames = render and len(out) < render_episodes
            if keep_frames:
                frames.append(np.asarray(env.render()))
            while True:
                a = np.clip(np.asarray(act(obs), dtype=np.float64), low, high)
                obs, r, term, trunc, _ = env.step(a.astype(env.action_space.dtype))
                obs = np.asarray(obs, dtype=np.float64)
                observations.append(obs)
                actions.append(a)
                rewards.append(float(r))
                if keep_frames and len(frames) < max_frames:
                    frames.append(np.asarray(env.render()))
                if term or trunc:
                    break
            out.append(
                Episode(
                    observations=np.stack(observations),
                    actions=np.stack(actions),
                    rewards=np.asarray(rewards),
                    terminated=bool(term),
                    truncated=bool(trunc),
                    success=task.episode_success(
                        bool(term), bool(trunc), len(rewards), float(np.sum(rewards))
                    ),
                    frames=frames,
                )
            )
    finally:
        env.close()
    return out


def mean_ci95(x: np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of its 95% t-interval (NaN for a single value: no interval;
    the benchmarks use this one definition too)."""
    from scipy import stats

    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        return float(x.mean()), float("nan")
    half = stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x))
    return float(x.mean()), float(half)


def _policy_draws(
    net: PolicyNet, obs: np.ndarray, seed: int, z: int = FitConfig.mc_policy
) -> torch.Tensor:
    """(m, Z, dA) action draws at obs: the action itself for NOPG-D, Z draws for NOPG-S."""
    o = torch.as_tensor(obs, dtype=torch.float64)
    eta = None
    if net.stochastic:
        gen = torch.Generator().manual_seed(seed)
        eta = torch.randn(
            (len(obs), z, int(net.centre.shape[0])), generator=gen, dtype=torch.float64
        )
    with torch.no_grad():
        return net.draws(o, eta)


def phase_maps(pf: PolicyFile, task: Task, size: int = 64, seed: int = 0) -> PhaseMaps | None:
    """V̂ and μ̂ on a size × size grid over the task's phase plane, or None without one."""
    plane = task.phase_plane
    if plane is None or "support_states" not in pf.model:
        return None
    (lu, u0, u1), (lv, v0, v1) = plane.axes
    u, v = np.linspace(u0, u1, size), np.linspace(v0, v1, size)
    uu, vv = np.meshgrid(u, v)  # (size_v, size_u)
    obs = plane.to_obs(np.stack([uu.ravel(), vv.ravel()], axis=1))
    m = pf.model
    S = m["support_states"].numpy()
    k = min(len(S), pf.metadata.candidates or DEFAULTS.candidates)
    eps, idx = basis(
        obs,
        S,
        m["support_actions"],
        m["h_s"].numpy(),
        m["h_a"],
        # As many draws per state as the fit used for NOPG-S's ε (Eq. 46).
        _policy_draws(
            pf.net,
            obs,
            seed,
            int(pf.metadata.config.get("mc_policy", DEFAULTS.mc_policy)),
        ),
        k,
    )
    value = project(eps, idx, m["q"]).numpy().reshape(size, size)
    dist = project(eps, idx, m["mu"]).numpy().reshape(size, size)
    return PhaseMaps(
        labels=(lu, lv), u=u, v=v, value=value, distribution=dist, demo_points=plane.from_obs(S)
    )


def support_off_data(pf: PolicyFile, seed: int = 0) -> float | None:
    """``objective.off_data_share`` of the stored policy, recomputed from the policy file
    with the fit's support measure (None for files written before it existed)."""
    m, meta = pf.model, pf.metadata
    needs = ("mu0_states", "support_terminated", "support_next_states")
    model = support_model(pf)
    if model is None or meta.gamma is None or any(k not in m for k in needs):
        return None
    live = ~m["support_terminated"].numpy().astype(bool)
    mu = np.clip(m["mu"].numpy(), 0.0, None) * live
    u = model.unsupported(m["support_next_states"].numpy(), seed) * live
    u0 = float(model.unsupported(m["mu0_states"].numpy(), seed, start=True).mean())
    return off_data_share(u0, mu, u, float(meta.gamma) ** meta.model_step)  # μ's own γ


def model_preview(pf: PolicyFile) -> EvalSummary:
    """What the model predicts with no rollout: Ĵ and the share of the policy's predicted
    decisions taken where the demonstrations do not support them (``support_off_data``;
    older files: the joint-density ``thin_mass`` with the fit's widened bandwidths)."""
    m = pf.model
    out = EvalSummary(j_hat=_j_hat(pf.metadata), gamma=_gamma(pf.metadata))
    if pf.metadata.support is not None:
        out.start_distance = pf.metadata.support.start_distance
    off = support_off_data(pf)
    if off is not None:
        out.thin_mass = off
    elif "support_next_states" in m:
        nxt = m["support_next_states"]
        with torch.no_grad():
            act = pf.net(nxt)
        h = np.concatenate([m["h_s"].numpy(), m["h_a"].numpy()])
        support = np.concatenate([m["support_states"].numpy(), m["support_actions"].numpy()], 1)
        queries = np.concatenate([nxt.numpy(), act.numpy()], axis=1)
        out.thin_mass = thin_mass(m["mu"].numpy(), queries, support, h)
    return out


OVERRATE_TOLERANCE = 0.15  # of the span between the worst and the best return the data allow


def _j_hat(meta: PolicyMetadata) -> float:
    return float("nan") if meta.j_hat is None else float(meta.j_hat)


def _gamma(meta: PolicyMetadata) -> float:
    return float("nan") if meta.gamma is None else float(meta.gamma)


def overrated_by(meta: PolicyMetadata, disc_mean: float, disc_half: float) -> float | None:
    """How far the model's Ĵ lies above the rollouts' discounted return beyond its 95%
    interval and a tolerance of ``OVERRATE_TOLERANCE`` × |best − worst| (the returns the
    data allow, stored by ``fit``), or None when it does not (or the file cannot tell)."""
    sp, j_hat = meta.support, _j_hat(meta)
    if sp is None or sp.top_value is None or not math.isfinite(j_hat):
        return None
    tol = OVERRATE_TOLERANCE * abs(float(sp.top_value) - float(sp.halt_value))
    half = disc_half if math.isfinite(disc_half) else 0.0  # one episode: its own return
    gap = j_hat - (disc_mean + half)
    return gap if gap > tol else None


def build_eval_data(
    pf: PolicyFile,
    task: Task,
    *,
    episodes: int,
    seed: int = 0,
    horizon: int | None = None,
    sample: bool = False,
    render: bool = False,
    rollouts: bool = True,
    map_size: int = 64,
) -> EvalData:
    """Roll out (unless ``rollouts`` is False) and gather everything eval prints and draws.

    Long because it fills the ``EvalSummary`` field by field, each one line of ``eval``'s
    report; ``report.eval_summary`` reads them in the same order."""
    eps = (
        rollout(task, policy_actions(pf.net, sample, seed), episodes, seed, horizon, render)
        if rollouts
        else []
    )
    plane = task.phase_plane
    paths = [plane.from_obs(e.observations) for e in eps] if plane is not None else []
    summary = model_preview(pf)
    if eps:
        gamma = _gamma(pf.metadata)
        returns = np.array([e.ret for e in eps])
        mean, half = mean_ci95(returns)
        flags = [e.success for e in eps if e.success is not None]
        summary.episodes = len(eps)
        summary.return_mean, summary.return_ci95 = mean, half
        summary.return_min, summary.return_max = float(returns.min()), float(returns.max())
        summary.length_mean = float(np.mean([e.length for e in eps]))
        summary.success_rate = float(np.mean(flags)) if flags else None
        disc_mean, disc_half = mean_ci95(np.array([e.discounted(gamma) for e in eps]))
        summary.discounted_mean, summary.discounted_ci95 = disc_mean, disc_half
        summary.overrated_by = overrated_by(pf.metadata, disc_mean, disc_half)
        if flags and not all(flags):
            summary.failed_episodes = len(flags) - sum(flags)
        if "support_states" in pf.model:
            visited = np.concatenate([e.observations for e in eps])
            summary.rollout_thin = thin_fraction(
                visited, pf.model["support_states"].numpy(), pf.model["h_s"].numpy()
            )
    return EvalData(
        task=task.name,
        state_labels=tuple(task.state_labels),
        episodes=eps,
        phase_paths=paths,
        maps=phase_maps(pf, task, map_size, seed),
        history=list(pf.metadata.history),
        summary=summary,
    )
