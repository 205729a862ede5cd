"""What a named task is: an env factory plus the thesis' protocols around it.

A ``Task`` knows how to build its environment, where ``fit`` starts the model (μ₀), how
``eval`` starts and ends rollouts, which keys drive it, and which headless data sources
(scripted demonstrator, random behaviour policy, uniform grid) it offers.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar, runtime_checkable

import gymnasium as gym
import numpy as np

from nopg_cli.errors import NopgError

Policy = Callable[[np.ndarray], np.ndarray]
TaskT = TypeVar("TaskT", bound="type[Task]")

# Named tasks by name, filled by ``register`` as ``nopg_cli.tasks`` imports its modules.
REGISTRY: dict[str, Callable[[], Task]] = {}


def register(name: str) -> Callable[[TaskT], TaskT]:
    """Class decorator: make a ``Task`` subclass the task called ``name``. A module in
    ``nopg_cli/tasks/`` that uses it is found and imported by the package (no list to edit);
    the subclass's ``name`` must be ``name`` (the conformance tests check)."""

    def add(cls: TaskT) -> TaskT:
        if name in REGISTRY:
            raise ValueError(f"task {name!r} is registered twice")
        REGISTRY[name] = cls
        return cls

    return add


@dataclass(frozen=True)
class KeyMap:
    """Keyboard control: each held key adds its action; with no key held, ``idle``."""

    bindings: tuple[tuple[str, tuple[float, ...]], ...]
    idle: tuple[float, ...]
    help: str

    def action(self, held: set[str]) -> np.ndarray:
        """(dA,) action for the set of held pygame key names (``pygame.key.name``)."""
        a = np.array(self.idle, dtype=np.float64)
        for name, act in self.bindings:
            if name in held:
                a = a + (np.array(act) - np.array(self.idle))
        return a


def _plane_as_obs(uv: np.ndarray) -> np.ndarray:
    return np.asarray(uv, dtype=np.float64)


def _leading_two(obs: np.ndarray) -> np.ndarray:
    return np.asarray(obs, dtype=np.float64)[:, :2]


@dataclass(frozen=True)
class PhasePlane:
    """A 2-D slice of the state space for maps and trajectories: (label, low, high) per axis,
    and the maps between its points and observations (by default the observation's first two
    coordinates are the plane)."""

    axes: tuple[tuple[str, float, float], tuple[str, float, float]]
    # (m, 2) plane points → (m, dS) observations, other dimensions at a nominal value.
    to_obs: Callable[[np.ndarray], np.ndarray] = _plane_as_obs
    # (m, dS) observations → (m, 2) plane points.
    from_obs: Callable[[np.ndarray], np.ndarray] = _leading_two


@dataclass(frozen=True)
class Task:
    """A named task, declared as a frozen dataclass: subclasses give their fields new defaults
    and override the hooks that differ from a plain gymnasium env. Optional capabilities (a
    scripted demonstrator, setting the env's state, a grid source) are the protocols below."""

    name: str
    env_id: str
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    horizon: int = 500
    gamma: float = 0.99
    noise_std: float = 0.0
    eval_episodes: int = 10
    state_labels: tuple[str, ...] = ()
    keymap: KeyMap | None = None
    # Whether an episode can end before its horizon (a fall, a goal): then an absorbing
    # state worth 0 is a possible outcome, which the pessimistic model's V_halt considers.
    can_end: bool = False
    # The 2-D slice eval draws, or None.
    phase_plane: PhasePlane | None = None
    # An episode succeeds when its return reaches this, for tasks judged by their return
    # (pendulum: −500 from the bottom, "satisfactory" in the thesis, §5.2); None: no such test.
    success_return: float | None = None
    # A random-data run restarts from ``random_reset`` after this many steps (None: only when
    # the env ends the episode).
    random_reset_every: int | None = None
    # Environment steps per model transition (``nopg_cli.model_step``): more than 1 where
    # one step moves the state by much less than a kernel bandwidth (a 500 Hz cart-pole).
    model_step: int = 1
    # A mirror symmetry of the dynamics and reward, as one sign per observation dimension
    # (actions flip sign): fit adds each transition's mirror image (``nopg_cli.mirror``).
    mirror_signs: tuple[float, ...] | None = None

    # -- the environment ------------------------------------------------------------------
    def make_env(self, render_mode: str | None = None, horizon: int | None = None) -> gym.Env:
        """The task's env with its horizon as a time limit."""
        kwargs = dict(self.env_kwargs)
        return gym.make(
            self.env_id,
            render_mode=render_mode,
            max_episode_steps=horizon or self.horizon,
            **kwargs,
        )

    @property
    def metadata_kwargs(self) -> dict[str, Any]:
        """What demo and policy files record about the env's construction."""
        return {**self.env_kwargs, "max_episode_steps": self.horizon}

    def spaces(self) -> tuple[gym.spaces.Box, gym.spaces.Box]:
        """The observation and action spaces (made once: random sources ask at every step)."""
        cached = self.__dict__.get("_spaces")
        if cached is None:
            env = self.make_env()
            try:
                obs, act = env.observation_space, env.action_space
            finally:
                env.close()
            assert isinstance(obs, gym.spaces.Box) and isinstance(act, gym.spaces.Box)
            cached = self.__dict__["_spaces"] = (obs, act)  # a cache, not a field: frozen holds
        return cached

    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        act = self.spaces()[1]
        return act.low.astype(np.float64), act.high.astype(np.float64)

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Finite bounds of the observation, used for grids and parity checks."""
        obs = self.spaces()[0]
        low = np.where(np.isfinite(obs.low), obs.low, -10.0).astype(np.float64)
        high = np.where(np.isfinite(obs.high), obs.high, 10.0).astype(np.float64)
        return low, high

    # -- protocols ------------------------------------------------------------------------
    def reset(self, env: gym.Env, rng: np.random.Generator) -> np.ndarray:
        """Start an episode for recording (the env's own reset unless a task says)."""
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        return np.asarray(obs, dtype=np.float64)

    def reset_eval(self, env: gym.Env, rng: np.random.Generator) -> np.ndarray:
        """Start an evaluation episode per the task's protocol."""
        return self.reset(env, rng)

    def sample_mu0(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """(n, dS) observations drawn from the initial-state distribution μ₀ used by fit."""
        env = self.make_env()
        try:
            return np.stack([self.reset_eval(env, rng) for _ in range(n)])
        finally:
            env.close()

    def success(self, terminated: bool, truncated: bool, length: int) -> bool | None:
        """Whether an evaluation episode succeeded; ``None`` where the task has no notion
        (or judges the return instead: ``success_return``)."""
        return None

    def episode_success(
        self, terminated: bool, truncated: bool, length: int, ret: float
    ) -> bool | None:
        """``success``, or else the ``success_return`` test, or None."""
        ok = self.success(terminated, truncated, length)
        if ok is None and self.success_return is not None:
            return bool(ret >= self.success_return)
        return ok

    # -- the random source ----------------------------------------------------------------
    def random_action(self, rng: np.random.Generator, obs: np.ndarray) -> np.ndarray:
        """The random behaviour policy: uniform in the action bounds unless a task says."""
        low, high = self.action_bounds()
        return rng.uniform(low, high)

    def random_reset(self, env: gym.Env, rng: np.random.Generator) -> np.ndarray:
        return self.reset(env, rng)


# -- optional capabilities: a task has one by defining its method ---------------------------
@runtime_checkable
class Scripted(Protocol):
    """A scripted demonstrator (``--source script``)."""

    def scripted_policy(self, rng: np.random.Generator) -> Policy:
        """A fresh scripted demonstrator for one episode."""
        ...


@runtime_checkable
class SetsState(Protocol):
    """An env whose internal state can be set (grid sources, chosen start states)."""

    def set_state(self, env: gym.Env, state: np.ndarray) -> np.ndarray:
        """Put the env into internal state ``state``; returns the observation there."""
        ...


@runtime_checkable
class Gridded(SetsState, Protocol):
    """A uniform state × action grid (``--source grid``)."""

    def grid_points(self, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """(m, d_state_internal) env states and (m, dA) actions to query."""
        ...


@runtime_checkable
class StartsAt(Protocol):
    """An env that can be put where it shows a given observation (guided recording)."""

    def start_at(self, env: gym.Env, rng: np.random.Generator, obs: np.ndarray) -> np.ndarray:
        """Reset ``env`` into a state whose observation is ``obs`` (dS,); returns it."""
        ...


CapT = TypeVar("CapT", Scripted, SetsState, Gridded, StartsAt)

_LACKS = {
    Scripted: "has no scripted demonstrator; try --source random",
    SetsState: "cannot set its state",
    Gridded: "has no grid source; try --source random",
    StartsAt: "cannot start from a chosen state, so it cannot be guided",
}


def require(task: Task, capability: type[CapT]) -> CapT:
    """``task`` as a ``capability``, or a ``NopgError`` saying what it lacks."""
    if not isinstance(task, capability):
        raise NopgError(f"task {task.name!r} {_LACKS[capability]}")
    return task
