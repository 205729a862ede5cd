"""The model's time step (``nopg_cli.model_step``): k-step windows and what they buy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import synthetic_demos
from hypothesis import given
from hypothesis import strategies as st

from nopg_cli.demos import Demos
from nopg_cli.errors import NopgError
from nopg_cli.model_step import chains, coarsen


def reference_windows(demos, k: int, gamma: float) -> list[tuple]:
    """Each kept window by a plain walk: (start, mean action, discounted reward, end)."""
    out = []
    for t in range(demos.n):
        steps = [t]
        while len(steps) < k and not demos.terminated[steps[-1]]:
            u = steps[-1]
            if not (
                u + 1 < demos.n
                and demos.episode[u + 1] == demos.episode[u]
                and not demos.truncated[u]
                and np.array_equal(demos.next_observations[u], demos.observations[u + 1])
            ):
                break
            steps.append(u + 1)
        if len(steps) == k or demos.terminated[steps[-1]]:
            reward = sum(gamma**i * demos.rewards[s] for i, s in enumerate(steps))
            out.append((t, demos.actions[steps].mean(0), reward, steps[-1]))
    return out


def test_one_step_is_the_data_themselves(demos) -> None:
    assert coarsen(demos, 1, 0.9) is demos


def test_windows_by_hand() -> None:
    """Episodes of 5, 3 and 4 steps, the last ending in a terminal state, k = 3: windows
    that a truncation cuts short are dropped, those a terminal state ends are kept."""
    d = synthetic_demos((5, 3, 4), terminate_last=True)
    d.rewards[:] = np.arange(d.n)
    c = coarsen(d, 3, 0.5)
    # episode 0: starts 0, 1, 2; episode 1: start 5; episode 2: 8, 9 full, 10 and 11 end.
    np.testing.assert_array_equal(c.observations, d.observations[[0, 1, 2, 5, 8, 9, 10, 11]])
    np.testing.assert_array_equal(
        c.next_observations, d.next_observations[[2, 3, 4, 7, 10, 11, 11, 11]]
    )
    np.testing.assert_array_equal(c.terminated, [0, 0, 0, 0, 0, 1, 1, 1])
    assert c.rewards[0] == 0 + 0.5 * 1 + 0.25 * 2
    assert c.rewards[-1] == 11
    np.testing.assert_allclose(c.actions[6], d.actions[10:12].mean(0))
    assert c.metadata["model_step"] == 3 and c.files == d.files


@given(
    lengths=st.lists(st.integers(1, 9), min_size=1, max_size=5),
    k=st.integers(2, 6),
    terminate=st.booleans(),
    gap=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_windows_match_a_plain_walk(lengths, k, terminate, gap, seed) -> None:
    """Any episodes: the vectorised windows equal a step-by-step walk, including where an
    episode's chain is broken (a state that does not continue its predecessor)."""
    d = synthetic_demos(tuple(lengths), seed=seed, terminate_last=terminate)
    if gap and d.n > 2:
        d.observations[d.n // 2] += 1.0  # not the previous next state: the chain breaks
    ref = reference_windows(d, k, 0.9)
    if len(ref) < 2 or not any(end - t + 1 == k for t, _, _, end in ref):
        with pytest.raises(NopgError, match="model-step"):
            coarsen(d, k, 0.9)
        return
    c = coarsen(d, k, 0.9)
    assert c.n == len(ref)
    for i, (t, act, rew, end) in enumerate(ref):
        np.testing.assert_array_equal(c.observations[i], d.observations[t])
        np.testing.assert_allclose(c.actions[i], act, rtol=1e-12)
        np.testing.assert_allclose(c.rewards[i], rew, rtol=1e-12)
        np.testing.assert_array_equal(c.next_observations[i], d.next_observations[end])
        assert c.terminated[i] == d.terminated[end]
    assert not chains(d)[-1]


def test_float32_chains_within_the_loaders_tolerance_still_chain() -> None:
    """Files written in float32 by other tools chain within ``CHAIN_ATOL`` (the loader
    accepts them): their windows are the same as for exact chains."""
    d = synthetic_demos((30,))
    d.next_observations[:-1] = d.observations[1:] + 1e-7
    assert chains(d)[:-1].all()
    assert coarsen(d, 5, 0.9).n == 26


def test_too_short_episodes_are_refused() -> None:
    d = synthetic_demos((2, 2))
    with pytest.raises(NopgError, match="--model-step 5 needs episodes of at least 5"):
        coarsen(d, 5, 0.9)


@pytest.fixture(scope="module")
def cartpole_random():
    from benchmarks.common import record
    from nopg_cli.tasks import get_task

    task = get_task("cartpole")
    return task, record(task, "random", 0, samples=1000)


def _j_hats(task, demos, step: int) -> dict[str, float]:
    """Ĵ of a balancing PD controller and of one that pushes the pole over, Eq. 34's model
    (no leak: the test is about the dynamics), at the given model step."""
    from nopg_cli.fit import FitConfig, Updater, prepare
    from nopg_cli.policy import make_policy

    torch.manual_seed(0)
    cfg = FitConfig(pessimism=0.0, model_step=step, init="random")
    prep = prepare(demos, task, cfg, np.random.default_rng(0))
    out = {}
    for name, sign in (("balance", 1.0), ("topple", -1.0)):
        net = make_policy("d", prep.data.observations, prep.action_low, prep.action_high, 0)
        up = Updater(prep, net, cfg)
        # The policy's mean: a clipped PD law on (θ, θ̇), through the network's own output.
        gain = torch.tensor([60.0, 1.0, 6.0], dtype=torch.float64) * sign
        low, high = (torch.as_tensor(x) for x in (prep.action_low, prep.action_high))
        up.net.forward = lambda obs, g=gain, lo=low, hi=high: torch.clamp(obs @ g, lo, hi)[:, None]
        up.net.draws = lambda obs, eta, f=up.net.forward: f(obs).unsqueeze(1)
        out[name] = up.evaluate(prep.model.next_nb.k, grad=False).j_hat
    return out


def test_coarse_model_step_sees_the_cart_pole_fall(cartpole_random) -> None:
    """At 500 Hz one step moves θ by ~0.1 bandwidth: the one-step model rates a controller
    that pushes the pole over like one that balances it (both near the ceiling); with the
    task's 20-step transitions the model tells them apart."""
    task, demos = cartpole_random
    fine, coarse = _j_hats(task, demos, 1), _j_hats(task, demos, task.model_step)
    ceiling = 1.0 / (1.0 - task.gamma)
    assert abs(fine["balance"] - fine["topple"]) < 0.02 * ceiling
    assert coarse["balance"] - coarse["topple"] > 0.05 * ceiling


def test_mirrored_data_are_the_images_as_new_episodes() -> None:
    from nopg_cli.mirror import mirrored

    d = synthetic_demos((4, 3), terminate_last=True)
    m = mirrored(d, (-1.0, 1.0))
    assert m.n == 2 * d.n and m.n_episodes == 2 * d.n_episodes
    np.testing.assert_array_equal(m.observations[d.n :], d.observations * [-1.0, 1.0])
    np.testing.assert_array_equal(m.actions[d.n :], -d.actions)
    np.testing.assert_array_equal(m.rewards[d.n :], d.rewards)
    np.testing.assert_array_equal(m.terminated[d.n :], d.terminated)
    assert chains(m).sum() == 2 * chains(d).sum()  # the images chain as the data do
    assert coarsen(m, 3, 0.9).n == 2 * coarsen(d, 3, 0.9).n


# Per task: state ranges for set_state, the action's bound, draws, next-observation atol.
MIRROR_CASES = {
    "cartpole": (([-1, -0.2, -1, -2], [1, 0.2, 1, 2]), 24.0, 20, 1e-6),
    "pendulum": (([-np.pi, -8.0], [np.pi, 8.0]), 2.0, 50, 1e-5),
}


@pytest.mark.parametrize("name", sorted(MIRROR_CASES))
def test_mirror_maps_the_dynamics_onto_themselves(name) -> None:
    """The symmetry each task declares, against the env itself (pendulum's θ̇ clipping and
    angle wrapping included): from the mirrored state with the negated action the env
    gives the mirrored observations, the same reward and the same end."""
    from nopg_cli.tasks import get_task

    (low, high), bound, draws, atol = MIRROR_CASES[name]
    task = get_task(name)
    signs = np.asarray(task.mirror_signs)
    rng = np.random.default_rng(0)
    env = task.make_env()
    try:
        for _ in range(draws):
            state = rng.uniform(low, high)
            action = rng.uniform(-bound, bound, size=1).astype(np.float32)
            out = []
            for st_, a in ((state, action), (-state, -action)):
                env.reset(seed=0)
                obs0 = task.set_state(env, st_)
                obs, r, term, *_ = env.step(a)
                out.append((np.asarray(obs0), np.asarray(obs, dtype=np.float64), r, term))
            np.testing.assert_allclose(out[1][0], out[0][0] * signs, atol=1e-6)
            np.testing.assert_allclose(out[1][1], out[0][1] * signs, atol=atol)
            assert out[1][2] == pytest.approx(out[0][2], rel=1e-6) and out[1][3] == out[0][3]
    finally:
        env.close()


def test_mirror_leaves_out_images_the_data_already_hold() -> None:
    """The mirror of a symmetric pendulum grid is the grid: no image is added, so Table 1's
    data (and numbers) are what they were. Random data gain every image; an episode is
    left out only when all its images are duplicates."""
    from benchmarks.common import record
    from nopg_cli.mirror import mirrored
    from nopg_cli.tasks import get_task

    task = get_task("pendulum")
    grid = record(task, "grid", 0, shape=(10, 10, 2))
    assert mirrored(grid, task.mirror_signs) is grid
    d = synthetic_demos((4, 3, 5))
    signs = (-1.0, -1.0)
    # Episode 1 made its own mirror image's twin: append the image of episode 0 as data.
    first = slice(0, 4)
    twin = Demos(
        observations=np.concatenate([d.observations, d.observations[first] * signs]),
        actions=np.concatenate([d.actions, -d.actions[first]]),
        rewards=np.concatenate([d.rewards, d.rewards[first]]),
        next_observations=np.concatenate([d.next_observations, d.next_observations[first] * signs]),
        terminated=np.concatenate([d.terminated, d.terminated[first]]),
        truncated=np.concatenate([d.truncated, d.truncated[first]]),
        episode=np.concatenate([d.episode, np.full(4, 3)]),
        metadata=d.metadata,
        files=d.files,
    )
    m = mirrored(twin, signs)
    # Episodes 0 and 3 are each other's images: both images are already there.
    assert m.n == twin.n + 3 + 5
    np.testing.assert_array_equal(m.episode[twin.n :], [4] * 3 + [5] * 5)
    np.testing.assert_array_equal(m.observations[twin.n : twin.n + 3], d.observations[4:7] * signs)
    full = mirrored(d, signs)
    assert full.n == 2 * d.n


def test_fit_mirrors_where_the_task_declares_a_symmetry(cartpole_random) -> None:
    from nopg_cli.fit import FitConfig, prepare
    from nopg_cli.tasks import get_task

    task, demos = cartpole_random
    on = prepare(demos, task, FitConfig(), np.random.default_rng(0))
    off = prepare(demos, task, FitConfig(mirror=False), np.random.default_rng(0))
    assert on.mirrored and not off.mirrored
    assert on.data.n == 2 * off.data.n
    assert np.allclose(on.action_low, -on.action_high)  # the images make the range symmetric
    # The range is the recorded voltages', not the 20-step means' (which depend on where
    # the episodes fell).
    np.testing.assert_allclose(on.action_high, np.abs(demos.actions).max(0))
    mc = get_task("mountaincar")
    with pytest.raises(NopgError, match="declares no mirror symmetry"):
        prepare(synthetic_demos((30, 30)), mc, FitConfig(mirror=True), np.random.default_rng(0))


def test_cli_refuses_impossible_model_options(cli, tmp_path) -> None:
    """A one-line error and exit code 2, nothing written: a mirror the task does not have,
    a model step longer than every episode."""
    demo, out = tmp_path / "mc.npz", tmp_path / "p.pt"
    # One episode of 334 steps that reaches the flag: every 600-step window would run from
    # its start to the flag.
    r = cli("record", "mountaincar", "--source", "script", "--episodes", "1", "--out", demo)
    assert r.exit_code == 0, r.stderr
    for extra, says in (
        (["--mirror"], "declares no mirror symmetry"),
        (["--model-step", "600"], "--model-step 600 needs episodes of at least 600"),
    ):
        r = cli("fit", demo, "--out", out, "--quiet", *extra)
        assert r.exit_code == 2 and says in r.stderr and len(r.stderr.strip().splitlines()) == 1
        assert not out.exists()


def test_task_step_falls_back_to_one_where_episodes_are_single_steps() -> None:
    """Pendulum's model step is 2, but a uniform grid records one step per episode: the
    fit keeps 1 there (and the grid's own images: none added), so Table 1's model is the
    one-step Eq. 34 model it was. Random data chain: the task's 2."""
    from nopg_cli.fit import FitConfig, prepare
    from nopg_cli.model_step import task_step, window_share
    from nopg_cli.record.headless import in_memory
    from nopg_cli.tasks import get_task

    task = get_task("pendulum")
    grid = in_memory(task, "grid", 0, 0.0, shape=(10, 10, 2))
    rand = in_memory(task, "random", 0, 0.0, samples=300)
    assert window_share(grid, 2) == 0.0 and task_step(grid, 2) == 1
    assert window_share(rand, 2) == pytest.approx(299 / 300) and task_step(rand, 2) == 2
    g = prepare(grid, task, FitConfig(), np.random.default_rng(0))
    assert g.model_step == 1 and not g.mirrored and g.data.n == grid.n
    r = prepare(rand, task, FitConfig(), np.random.default_rng(0))
    assert r.model_step == 2 and r.mirrored and r.data.n == 2 * (rand.n - 1)
    # An explicit --model-step is the user's: coarsen refuses what the grid cannot give.
    with pytest.raises(NopgError, match="model-step 2"):
        prepare(grid, task, FitConfig(model_step=2), np.random.default_rng(0))
