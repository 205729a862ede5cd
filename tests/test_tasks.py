"""Task conformance, env_checker style: every registered task and two plain gymnasium ids.

What every task promises the rest of nopg: Box spaces with finite action bounds, observations
of the declared width from both resets, μ₀ draws of the right shape, a phase plane that maps
back to itself, a random source whose actions lie in the bounds, a scripted source (where
there is one) whose states stay bounded, and record (random source) → fit (2 updates) →
eval → export end to end through the CLI. A new task is a module in ``nopg_cli/tasks/`` with
an ``@register("name")`` frozen dataclass: the package imports it and every test here picks it up.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nopg_cli.errors import NopgError
from nopg_cli.tasks import TASKS, get_task
from nopg_cli.tasks.base import Gridded, Scripted, SetsState, require

NAMES = [*TASKS, "Pendulum-v1", "MountainCarContinuous-v0"]


@pytest.fixture(params=NAMES)
def task(request):
    return get_task(request.param)


def test_registered_names_are_the_tasks_own():
    assert TASKS and all(TASKS[name]().name == name for name in TASKS)


def test_a_new_task_module_registers_itself(tmp_path, monkeypatch):
    """Adding a task is adding one file: ``discover`` imports every module of a package, and
    the module's ``@register`` makes its task known to ``get_task`` (and so to the CLI)."""
    from nopg_cli.tasks import base, discover

    pkg = tmp_path / "more_tasks"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "hold.py").write_text(
        "from dataclasses import dataclass\n\n"
        "from nopg_cli.tasks.base import Task, register\n\n\n"
        '@register("pendulum-hold")\n'
        "@dataclass(frozen=True)\n"
        "class HoldTask(Task):\n"
        '    name: str = "pendulum-hold"\n'
        '    env_id: str = "Pendulum-v1"\n'
        "    horizon: int = 200\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(base, "REGISTRY", dict(base.REGISTRY))  # leave the real one alone
    import nopg_cli.tasks as tasks

    monkeypatch.setattr(tasks, "TASKS", base.REGISTRY)
    discover("more_tasks", [str(pkg)])
    task = tasks.get_task("pendulum-hold")
    assert task.horizon == 200 and "pendulum-hold" in tasks.known_tasks()
    with pytest.raises(ValueError, match="registered twice"):
        base.register("pendulum-hold")(type(task))


def test_spaces_and_bounds(task):
    obs_space, act_space = task.spaces()
    low, high = task.action_bounds()
    assert low.shape == high.shape == act_space.shape and low.ndim == 1
    assert np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low < high)
    s_low, s_high = task.state_bounds()
    assert s_low.shape == s_high.shape == obs_space.shape
    assert np.all(s_low < s_high)
    assert 0 < task.gamma < 1 and task.horizon >= 1 and task.eval_episodes >= 1
    assert len(task.state_labels) in (0, obs_space.shape[0])


def test_resets_and_mu0(task):
    rng = np.random.default_rng(0)
    env = task.make_env()
    try:
        dim = task.spaces()[0].shape[0]
        for reset in (task.reset, task.reset_eval, task.random_reset):
            obs = reset(env, rng)
            assert obs.shape == (dim,) and obs.dtype == np.float64 and np.all(np.isfinite(obs))
    finally:
        env.close()
    mu0 = task.sample_mu0(np.random.default_rng(1), 7)
    assert mu0.shape == (7, dim) and np.all(np.isfinite(mu0))
    again = task.sample_mu0(np.random.default_rng(1), 7)
    np.testing.assert_array_equal(mu0, again)  # seeded


def test_tasks_are_frozen(task):
    with pytest.raises(dataclasses.FrozenInstanceError):
        task.horizon = 1
    assert dataclasses.replace(task, horizon=7).horizon == 7 and task.horizon != 7


def test_phase_plane_round_trip(task):
    plane = task.phase_plane
    if plane is None:
        return
    (_, u_lo, u_hi), (_, v_lo, v_hi) = plane.axes
    assert u_lo < u_hi and v_lo < v_hi
    rng = np.random.default_rng(2)
    uv = np.column_stack([rng.uniform(u_lo, u_hi, 20), rng.uniform(v_lo, v_hi, 20)])
    obs = plane.to_obs(uv)
    assert obs.shape == (20, task.spaces()[0].shape[0])
    np.testing.assert_allclose(plane.from_obs(obs), uv, atol=1e-9)


def test_capabilities_are_what_the_task_defines(task):
    """A capability is a method the task defines, nothing else: ``require`` hands the task
    back where it has one and names what is missing where it has not."""
    for capability, method in ((Scripted, "scripted_policy"), (SetsState, "set_state")):
        if hasattr(task, method):
            assert require(task, capability) is task
        else:
            with pytest.raises(NopgError, match=f"task {task.name!r} "):
                require(task, capability)
    if isinstance(task, Gridded):
        states, actions = task.grid_points((2, 2, 2))
        assert len(states) == len(actions) == 8


def test_random_actions_lie_in_the_bounds(task):
    rng = np.random.default_rng(3)
    low, high = task.action_bounds()
    env = task.make_env()
    try:
        obs = task.random_reset(env, rng)
    finally:
        env.close()
    acts = np.array([task.random_action(rng, obs) for _ in range(200)])
    assert acts.shape == (200, len(low))
    assert np.all(acts >= low) and np.all(acts <= high)


def test_scripted_source_stays_bounded(task):
    """Where a task has a scripted demonstrator, its episodes stay finite, within 10× the
    task's state bounds and 100× the start (the lqr task's old default gain diverged to
    |x| ≈ 790 from x₀ = (1, 1))."""
    rng = np.random.default_rng(4)
    if not isinstance(task, Scripted):
        return  # no scripted source: the CLI says so (test_record)
    low, high = task.action_bounds()
    s_low, s_high = task.state_bounds()
    bound = 10 * np.maximum(np.abs(s_low), np.abs(s_high))
    env = task.make_env()
    try:
        for _ in range(5):  # five episodes: the scripted sources draw a fresh behaviour each
            policy = task.scripted_policy(rng)
            obs = task.reset(env, rng)
            # Spaces can be nominal (lqr's ±1e6): also within 100× the start's magnitude.
            reach = np.minimum(bound, 100 * max(1.0, float(np.abs(obs).max())))
            for _ in range(task.horizon):
                action = np.clip(policy(obs), low, high)
                obs, _, term, trunc, _ = env.step(action.astype(env.action_space.dtype))
                obs = np.asarray(obs, dtype=np.float64)
                assert np.all(np.isfinite(obs)) and np.all(np.abs(obs) <= reach), obs
                if term or trunc:
                    break
    finally:
        env.close()


@pytest.mark.parametrize("name", NAMES)
def test_record_fit_eval_export_end_to_end(cli, tmp_path, name):
    demo, policy = tmp_path / "d.npz", tmp_path / "p.pt"
    source = "random"
    r = cli("record", name, "--source", source, "--samples", "300", "--seed", "0", "--out", demo)
    assert r.exit_code == 0, r.stderr
    r = cli("fit", demo, "--out", policy, "--iterations", "2", "--quiet")
    assert r.exit_code == 0, r.stderr
    task = get_task(name)
    assert (f"transitions of {task.model_step} steps" in r.stdout) == (task.model_step > 1)
    assert ("mirror images" in r.stdout) == (task.mirror_signs is not None)
    r = cli("eval", policy, "--episodes", "1", "--horizon", "20")
    assert r.exit_code == 0, r.stderr
    assert "model's J_hat" in r.stdout
    r = cli("export", policy, "--out", tmp_path / "p.ts.pt")
    assert r.exit_code == 0, r.stderr
    assert "parity" in r.stdout


def test_mirror_signs_fit_the_observation(task):
    if task.mirror_signs is None:
        return
    assert len(task.mirror_signs) == task.spaces()[0].shape[0]
    assert set(task.mirror_signs) <= {-1.0, 1.0}
    low, high = task.action_bounds()  # the images negate actions: the bounds must allow it
    np.testing.assert_array_equal(low, -high)
