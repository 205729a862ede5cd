"""Shared fixtures: small valid demonstration files, raw (unvalidated) writers, the CLI."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

# Headless pygame for every test; the Xvfb test overrides these for its own subprocess.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from click.testing import CliRunner, Result  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

from nopg_cli.cli import main  # noqa: E402
from nopg_cli.demos import Demos, EpisodeBuffer, from_episodes, make_metadata  # noqa: E402

REPO = Path(__file__).resolve().parent.parent

# Generated-input tests (test_fuzz.py): a small derandomised budget for CI, the same cases on
# every run; `--hypothesis-profile=long` for a real search.
_SLOW_OK = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
settings.register_profile(
    "ci", max_examples=12, deadline=None, derandomize=True, suppress_health_check=_SLOW_OK
)
settings.register_profile("long", max_examples=400, deadline=None, suppress_health_check=_SLOW_OK)


def pytest_configure(config: pytest.Config) -> None:
    # Runs after hypothesis' own option handling: "ci" unless a profile was asked for.
    if not config.getoption("hypothesis_profile", None):
        settings.load_profile("ci")


@pytest.fixture(autouse=True)
def _no_interrupt_left_over() -> Iterator[None]:
    """A test that records a signal (``interrupts.RECEIVED``) must not stop the next test's
    fits, which check the record outside any command."""
    yield
    from nopg_cli import interrupts

    interrupts.RECEIVED.clear()


def synthetic_demos(
    lengths: tuple[int, ...] = (5, 3, 4),
    *,
    task: str = "mountaincar",
    env_id: str = "MountainCarContinuous-v0",
    seed: int = 0,
    terminate_last: bool = False,
) -> Demos:
    """Valid, chained episodes of the given lengths (2-D states, 1-D actions)."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i, length in enumerate(lengths):
        ep = EpisodeBuffer()
        obs = rng.normal(size=2)
        for t in range(length):
            nxt = obs + rng.normal(scale=0.1, size=2)
            last = t == length - 1
            term = last and terminate_last and i == len(lengths) - 1
            ep.add(obs, rng.uniform(-1, 1, size=1), -1.0, nxt, term, last and not term)
            obs = nxt
        episodes.append(ep)
    meta = make_metadata(
        task=task,
        env_id=env_id,
        env_kwargs={"max_episode_steps": 500},
        source="script",
        action_noise_std=0.25,
        seed=seed,
        fps=30.0,
    )
    return from_episodes(episodes, meta)


def write_raw(path: Path, arrays: dict[str, np.ndarray], metadata: dict[str, Any] | str) -> Path:
    """Write an .npz exactly as given, bypassing every check ``save_demos`` makes."""
    meta = metadata if isinstance(metadata, str) else json.dumps(metadata)
    np.savez(path, **arrays, metadata=np.array(meta))
    return path


@pytest.fixture
def demos() -> Demos:
    return synthetic_demos()


@pytest.fixture
def make_demos() -> Callable[..., Demos]:
    """``synthetic_demos`` as a fixture, for tests that need several."""
    return synthetic_demos


@pytest.fixture
def raw_npz() -> Callable[..., Path]:
    """``write_raw`` as a fixture."""
    return write_raw


@pytest.fixture
def cli() -> Callable[..., Result]:
    """Run ``nopg ARGS`` in-process; stdout and stderr stay separate (``result.stderr``)."""

    def run(*args: str | os.PathLike[str]) -> Result:
        return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)

    return run


def subprocess_env(**overrides: str) -> dict[str, str]:
    """Environment for ``[sys.executable, "-m", "nopg_cli", ...]`` from the source tree."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    env.update(overrides)
    return env


@pytest.fixture(scope="session")
def nopg_process() -> Callable[..., tuple[list[str], dict[str, str]]]:
    """``(argv, env)`` to run ``nopg ARGS`` as a real subprocess from the source tree."""

    def make(*args: str | os.PathLike[str], **env: str) -> tuple[list[str], dict[str, str]]:
        argv = [sys.executable, "-m", "nopg_cli", *(str(a) for a in args)]
        return argv, subprocess_env(**env)

    return make
