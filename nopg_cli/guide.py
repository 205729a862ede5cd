"""Where the demonstrator is needed: the states at which a policy leaves its data.

A failed fit is almost always fixed by more data where the policy goes and the data are
thin. ``SupportModel`` is the fit's support measure (``nopg.support``) rebuilt from a policy
file, so any (state, action) can be judged against the demonstrations the policy was fitted
on — plus any recorded since (``with_data``). ``Guide`` rolls the policy out in the
simulator once and marks, on each rollout, the first state where the policy acts without
support (``u ≥ GAP_U``; a failed rollout that never leaves the data gives the state it
ends in): the start states the recorder proposes, most needed first. As episodes
are added the gaps are re-judged on the same rollouts, so the next episode goes where help
is still missing rather than to the gap just filled.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from nopg_cli.errors import NopgError
from nopg_cli.fit import FitConfig
from nopg_cli.nopg.neighbours import state_neighbours
from nopg_cli.nopg.support import Support, conditional, log_density, unsupported
from nopg_cli.policy import PolicyFile, check_fits_task
from nopg_cli.tasks import Task
from nopg_cli.tasks.base import StartsAt, require

if TYPE_CHECKING:
    from nopg_cli.demos import EpisodeBuffer
    from nopg_cli.evaluate import Episode

DEFAULTS = FitConfig()
GAP_U = 0.5  # a state is a gap where half or more of the policy's action is unsupported
# Where a failed rollout asks for data: at its first unsupported state, or at its start.
GAP_STARTS = ("gap", "failure")


@dataclass(frozen=True)
class SupportModel:
    """The fit's support measure with β = 0 (it measures, it does not leak).

    states (n, dS), actions (n, dA): the supported pairs; h_s (dS,) the state bandwidths;
    k: neighbours per query; draws: the policy's action draws per state (1 for NOPG-D).
    """

    pf: PolicyFile
    states: np.ndarray
    actions: torch.Tensor
    h_s: np.ndarray
    k: int
    sup: Support
    draws: int

    def unsupported(self, states: np.ndarray, seed: int = 0, start: bool = False) -> np.ndarray:
        """(m,) u ∈ [0, 1] of the policy's action at each of ``states`` (m, dS): 0 where
        the data hold that action near that state, 1 where they hold nothing like it.
        ``start``: judged given the state (``support.conditional``), as fit judges μ₀."""
        from nopg_cli.evaluate import _policy_draws

        states = np.asarray(states, dtype=np.float64)
        if not len(states):
            return np.zeros(0)
        # One query thread: scipy's extra ones outlive a Ctrl+C and crash the exit.
        nb = state_neighbours(self.states, states, self.h_s, self.k, workers=1)
        act = _policy_draws(self.pf.net, states, seed, self.draws)
        log_d = log_density(nb.log_psi, self.actions[nb.idx], act, self.sup.h)
        if start:
            return unsupported(self.sup.at_start(), conditional(log_d, nb.log_psi)).mean(1).numpy()
        return unsupported(self.sup, log_d).mean(1).numpy()

    def with_data(self, states: np.ndarray, actions: np.ndarray) -> SupportModel:
        """The same measure with (states, actions) recorded since the fit added."""
        if not len(states):
            return self
        return replace(
            self,
            states=np.concatenate([self.states, np.asarray(states, dtype=np.float64)]),
            actions=torch.cat([self.actions, torch.as_tensor(actions, dtype=torch.float64)]),
        )


def support_model(pf: PolicyFile) -> SupportModel | None:
    """The support measure stored in ``pf``, or None for files written before it existed."""
    m, meta, sp = pf.model, pf.metadata, pf.metadata.support
    if sp is None or "support_states" not in m:
        return None
    sup = Support(
        h=torch.as_tensor(sp.h, dtype=torch.float64),
        log_tau=float(sp.log_tau),
        width=float(sp.width),
        beta=0.0,
        halt_value=float(sp.halt_value),
        log_tau_start=float(sp.log_tau_start),
    )
    S = m["support_states"].numpy()
    return SupportModel(
        pf=pf,
        states=S,
        actions=m["support_actions"].to(torch.float64),
        h_s=m["h_s"].numpy(),
        k=min(len(S), meta.candidates or DEFAULTS.candidates),
        sup=sup,
        draws=int(meta.config.get("mc_policy", DEFAULTS.mc_policy)),
    )


def check_guide_policy(pf: PolicyFile, task: Task, path: str | Path | None = None) -> None:
    """``NopgError`` (naming ``path``) unless ``pf`` is a policy for ``task``: its name and
    its spaces."""
    if pf.metadata.task != task.name:
        raise NopgError(
            f"the guide policy is for task {pf.metadata.task!r}, not {task.name!r}", path
        )
    check_fits_task(pf, task, path)


@dataclass(frozen=True)
class Gap:
    """Where one rollout of the policy needs a demonstrator: ``state`` (dS,) at ``step``,
    with unsupported share ``u``; ``failed``: whether that rollout failed its task."""

    state: np.ndarray
    step: int
    u: float
    episode: int
    failed: bool


@dataclass
class Guide:
    """A policy's rollouts and the gaps in its data along them (``gaps``, most needed
    first: failed rollouts, then the earliest departure)."""

    model: SupportModel
    paths: list[np.ndarray]  # per rollout (T+1, dS) observations
    failed: list[bool]
    gaps: list[Gap]
    proposed: dict[int, int] = field(default_factory=dict)  # rollout → starts proposed there
    # DAgger-style: instead of starting at a gap, the policy drives each episode from the
    # usual start until its own action is unsupported, and the source takes over there.
    drives: bool = False
    starts: str = "gap"  # ``find_gaps``' rule for failed rollouts: GAP_STARTS

    def __post_init__(self) -> None:
        if self.starts not in GAP_STARTS:
            raise NopgError(f"guide starts must be one of {', '.join(GAP_STARTS)}")

    def add(self, states: np.ndarray, actions: np.ndarray) -> None:
        """Count newly recorded (states, actions) as data and re-judge the gaps."""
        self.model = self.model.with_data(states, actions)
        self.gaps = find_gaps(self.model, self.paths, self.failed, self.starts)

    def add_episode(self, ep: EpisodeBuffer) -> None:
        """``add`` a recorded episode's (states, actions)."""
        if len(ep):
            self.add(np.stack(ep.observations), np.stack(ep.actions))

    def peek(self) -> Gap | None:
        """The start ``next_gap`` would give, without using it up."""
        if not self.gaps:
            return None
        # Rollouts whose gap was proposed least often first: a gap the new data did not
        # fill (random actions rarely match the policy's) must not take every episode.
        return min(self.gaps, key=lambda g: self.proposed.get(g.episode, 0))

    def drive(self, obs: np.ndarray) -> np.ndarray | None:
        """The policy's action at ``obs`` (dS,) while the data support it, else None."""
        if self.model.unsupported(np.asarray(obs)[None, :])[0] >= GAP_U:
            return None
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float64).unsqueeze(0)
            return self.model.pf.net.mean_std(o)[0][0].numpy()

    def next_gap(self) -> Gap | None:
        """The most needed start state now, or None where the policy never leaves its data."""
        gap = self.peek()
        if gap is not None:
            self.proposed[gap.episode] = self.proposed.get(gap.episode, 0) + 1
        return gap


def find_gaps(
    model: SupportModel, paths: list[np.ndarray], failed: list[bool], starts: str = "gap"
) -> list[Gap]:
    """The first unsupported state of each rollout, most needed first. A failed rollout
    that never leaves the data gives its last state, where it lingers (a stalled car, the
    pendulum hanging): the data are there but show nothing better to do from it. A
    successful one without any gives no gap. ``starts="failure"``: a failed rollout gives
    its own start instead, so the next episode shows the whole task from a start the
    policy fails from (benchmarks/notes/guided.md)."""
    out = []
    for i, (path, bad) in enumerate(zip(paths, failed, strict=True)):
        states = path[:-1]
        u = model.unsupported(states)
        over = np.flatnonzero(u >= GAP_U)
        if bad and starts == "failure" and len(u):
            j = 0
        elif len(over):
            j = int(over[0])
        elif bad and len(u):
            j = len(u) - 1
        else:
            continue
        out.append(Gap(state=states[j].copy(), step=j, u=float(u[j]), episode=i, failed=bad))
    out.sort(key=lambda g: (not g.failed, g.step, -g.u))
    return out


def make_guide(
    pf: PolicyFile,
    task: Task,
    episodes: int | None = None,
    seed: int = 0,
    rollouts: list[Episode] | None = None,
    starts: str = "gap",
) -> Guide:
    """Roll the policy out ``episodes`` times (the task's evaluation protocol; or take the
    ``rollouts`` eval already made) and find its gaps. ``NopgError`` if the file is for
    another task, has no support measure, or the task cannot start from a chosen state."""
    from nopg_cli.evaluate import policy_actions, rollout

    check_guide_policy(pf, task)
    require(task, StartsAt)
    model = support_model(pf)
    if model is None:
        raise NopgError("the guide policy has no support measure (fitted by an older nopg)")
    if rollouts is None:
        rollouts = rollout(task, policy_actions(pf.net), episodes or task.eval_episodes, seed)
    paths = [e.observations for e in rollouts]
    failed = [e.success is False for e in rollouts]
    gaps = find_gaps(model, paths, failed, starts)
    return Guide(model=model, paths=paths, failed=failed, gaps=gaps, starts=starts)


def support_grid(
    model: SupportModel, task: Task, size: int = 48
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """u of the policy's action on a size × size grid over the task's phase plane (the
    other state dimensions at 0): (u (size,), v (size,), u_map (size_v, size_u)); None
    without a phase plane."""
    plane = task.phase_plane
    if plane is None:
        return None
    (_, u0, u1), (_, v0, v1) = plane.axes
    u, v = np.linspace(u0, u1, size), np.linspace(v0, v1, size)
    uu, vv = np.meshgrid(u, v)
    obs = plane.to_obs(np.stack([uu.ravel(), vv.ravel()], axis=1))
    return u, v, model.unsupported(obs).reshape(size, size)
