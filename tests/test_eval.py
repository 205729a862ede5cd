"""nopg eval: maps against the direct formula, rollouts against an independent loop, the CLI."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from nopg_cli.evaluate import build_eval_data, phase_maps, policy_actions, rollout
from nopg_cli.fit import FitConfig, run_fit
from nopg_cli.policy import load_policy, save_policy
from nopg_cli.record.headless import in_memory
from nopg_cli.tasks import get_task


@pytest.fixture(scope="module")
def mc_policy(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mc")
    task = get_task("mountaincar")
    demos = in_memory(task, "script", 0, 0.25, episodes=1)
    pf, _ = run_fit(demos, task, FitConfig(iterations=5, candidates=600), progress=False)
    path = save_policy(tmp / "mc.pt", pf)
    return path, load_policy(path), task


def gauss(x, y, h):
    return math.prod(
        math.exp(-0.5 * ((a - b) / c) ** 2) / (math.sqrt(2 * math.pi) * c)
        for a, b, c in zip(x, y, h, strict=True)
    )


def test_value_map_equals_direct_formula(mc_policy):
    _, pf, task = mc_policy
    m = pf.model
    S, A = m["support_states"].numpy(), m["support_actions"].numpy()
    assert len(S) <= pf.metadata.candidates  # candidates cover every support point
    h_s, h_a = m["h_s"].numpy(), m["h_a"].numpy()
    q, mu = m["q"].numpy(), m["mu"].numpy()
    maps = phase_maps(pf, task, size=5)
    assert maps is not None and maps.value.shape == (5, 5)
    checked = 0
    for iv in (0, 2, 4):
        for iu in (0, 3):
            s = np.array([maps.u[iu], maps.v[iv]])
            with torch.no_grad():
                a = pf.net(torch.as_tensor(s).unsqueeze(0))[0].numpy()
            w = np.array([gauss(s, S[j], h_s) * gauss(a, A[j], h_a) for j in range(len(S))])
            if w.sum() == 0:  # far outside the data both are a hard nearest-sample choice
                continue
            eps = w / w.sum()
            assert maps.value[iv, iu] == pytest.approx(eps @ q, rel=1e-8, abs=1e-8)
            assert maps.distribution[iv, iu] == pytest.approx(eps @ mu, rel=1e-8, abs=1e-8)
            checked += 1
    assert checked >= 3
    np.testing.assert_allclose(maps.demo_points, S)


def test_returns_and_success_match_an_independent_loop(mc_policy):
    _, pf, task = mc_policy
    episodes = rollout(task, policy_actions(pf.net), 4, seed=3)
    env = gym.make("MountainCarContinuous-v0", max_episode_steps=500)
    for ep in episodes:
        env.reset(seed=0)
        env.unwrapped.state = ep.observations[0].copy()
        obs, steps, reached = ep.observations[0], 0, False
        while True:
            with torch.no_grad():
                a = pf.net(torch.as_tensor(obs, dtype=torch.float64).unsqueeze(0))[0].numpy()
            obs, _, term, trunc, _ = env.step(np.clip(a, -1, 1).astype(np.float32))
            steps += 1
            if term or trunc:
                reached = bool(term) and obs[0] >= 0.45
                break
        assert ep.length == steps
        assert ep.ret == -steps  # the task's reward is -1 per step
        assert ep.success == reached


def test_summary_numbers(mc_policy):
    _, pf, task = mc_policy
    data = build_eval_data(pf, task, episodes=3, seed=1)
    s = data.summary
    returns = [e.ret for e in data.episodes]
    assert s.return_mean == pytest.approx(np.mean(returns))
    assert s.return_min == min(returns) and s.return_max == max(returns)
    assert s.success_rate == np.mean([e.success for e in data.episodes])
    assert 0.0 <= s.thin_mass <= 1.0 and math.isfinite(s.j_hat)
    assert 0.0 <= s.rollout_thin <= 1.0
    assert len(data.phase_paths) == 3 and data.phase_paths[0].shape[1] == 2


def test_cli_eval_writes_table_rrd_and_pngs(mc_policy, tmp_path, cli):
    path, _, _ = mc_policy
    rrd = tmp_path / "out.rrd"
    r = cli("eval", path, "--episodes", "2", "--rrd", rrd, "--png", tmp_path / "png")
    assert r.exit_code == 0, r.output
    assert "return mean ± 95% CI" in r.output and "J_hat" in r.output
    assert rrd.stat().st_size > 0
    for name in ("value_map.png", "state_distribution.png", "phase_trajectories.png"):
        assert (tmp_path / "png" / name).read_bytes()[:4] == b"\x89PNG"
    before = rrd.read_bytes()
    r = cli("eval", path, "--episodes", "1", "--rrd", rrd)
    assert r.exit_code == 2 and "already exists" in r.stderr and rrd.read_bytes() == before
    r = cli("eval", path, "--no-rollout")
    assert r.exit_code == 0 and "return mean" not in r.output and "off the data" in r.output


def test_cli_eval_bad_policy_files(mc_policy, tmp_path, cli):
    path, _, _ = mc_policy
    blob = torch.load(path, weights_only=True)
    blob["format_version"] = torch.tensor(99)
    torch.save(blob, tmp_path / "v99.pt")
    (tmp_path / "corrupt.pt").write_bytes(path.read_bytes()[:200])
    cases = {
        tmp_path / "v99.pt": "format version 99",
        tmp_path / "missing.pt": "no such file",
        tmp_path / "corrupt.pt": "not a readable policy file",
    }
    for bad, message in cases.items():
        r = cli("eval", bad)
        assert r.exit_code == 2, (bad, r.output)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and str(bad) in lines[0] and message in lines[0]
        assert "Traceback" not in r.stderr


def test_thin_measures_flag_points_outside_the_data():
    from nopg_cli.nopg.maps import thin_fraction, thin_mass

    rng = np.random.default_rng(0)
    support = rng.normal(size=(400, 3))
    h = np.full(3, 0.3)
    inside, outside = support[:100] + 0.01, support[:100] + 10.0
    assert thin_fraction(inside, support, h) < 0.05
    assert thin_fraction(outside, support, h) == 1.0
    mu = np.ones(200)
    assert thin_mass(mu, np.concatenate([inside, outside]), support[:200], h) == pytest.approx(
        0.5, abs=0.05
    )


def test_preview_recomputes_the_fits_off_data_share(mc_policy):
    """eval's safety preview reads the support measure from the file and gets the fit's own
    off-data share back, without the demonstrations."""
    from nopg_cli.evaluate import support_off_data

    _, pf, _ = mc_policy
    stored = pf.metadata.support.off_data
    assert stored is not None
    assert support_off_data(pf) == pytest.approx(stored, abs=1e-6)


def test_preview_flags_a_policy_that_acts_unlike_the_demonstrations(mc_policy):
    """A network pushed to output +1 everywhere acts where the demonstrator coasted or
    pushed left: the preview's off-data share rises well above the fitted policy's."""
    from nopg_cli.evaluate import support_off_data
    from nopg_cli.policy import PolicyFile

    _, pf, _ = mc_policy
    net = type(pf.net)(2, 1, np.array([-1.0]), np.array([1.0]), np.zeros(2), np.ones(2), False)
    net = net.double()
    net.load_state_dict(pf.net.state_dict())
    with torch.no_grad():
        net.mean_head.bias.fill_(20.0)  # tanh saturates: a = +1 in every state
    pushing = PolicyFile(net=net, metadata=pf.metadata, model=pf.model)
    assert support_off_data(pushing) > support_off_data(pf) + 0.05


@pytest.mark.parametrize("claimed, warned", [("top", True), ("rollouts", False)])
def test_eval_warns_when_the_model_overrates_the_policy(mc_policy, tmp_path, cli, claimed, warned):
    """The same policy, its file claiming either the best return the data allow or what its
    rollouts earn: only the first is called overrated."""
    from nopg_cli.policy import PolicyFile

    _, pf, task = mc_policy
    data = build_eval_data(pf, task, episodes=3, seed=0)
    top = pf.metadata.support.top_value
    j_hat = top if claimed == "top" else data.summary.discounted_mean
    meta = dataclasses.replace(pf.metadata, j_hat=j_hat)
    path = save_policy(tmp_path / f"{claimed}.pt", PolicyFile(pf.net, meta, pf.model))
    r = cli("eval", path, "--episodes", "3")
    assert r.exit_code == 0, r.output
    assert ("overrates this policy" in r.output) == warned


def test_tasks_judged_by_their_return_have_a_success_test():
    """Pendulum succeeds at the thesis' −500 from the bottom, so eval can say it failed;
    mountaincar keeps its own test (the flag), and a task with neither says None."""
    pendulum, mc, lqr = get_task("pendulum"), get_task("mountaincar"), get_task("lqr")
    assert pendulum.episode_success(False, True, 500, -400.0) is True
    assert pendulum.episode_success(False, True, 500, -3700.0) is False
    assert mc.episode_success(True, False, 120, -3700.0) is True
    assert lqr.episode_success(False, True, 30, -1.0) is None


def test_start_far_from_the_data_is_flagged_by_fit_and_eval(mc_policy, tmp_path, cli):
    """Random pendulum data recorded from upright never come near the bottom at rest, where
    evaluation starts: fit measures the start's distance to the data in state bandwidths,
    stores it and warns; eval's preview shows it and warns too. Mountain-car demonstrations
    start where the task does: no such warning."""
    from nopg_cli.demos import save_demos
    from nopg_cli.policy_metadata import START_DISTANCE_WARNING

    task = get_task("pendulum")
    demos = in_memory(task, "random", 0, 0.0, samples=300)
    data = save_demos(tmp_path / "random.npz", demos)
    out = tmp_path / "p.pt"
    r = cli("fit", data, "--out", out, "--iterations", "3", "--quiet")
    assert r.exit_code == 0, r.output
    pf = load_policy(out)
    # Independently: the nearest recorded state to the bottom at rest, in bandwidths.
    z = (demos.observations - [-1.0, 0.0, 0.0]) / np.asarray(pf.metadata.h_s)
    nearest = float(np.sqrt((z**2).sum(1)).min())
    assert pf.metadata.support.start_distance == pytest.approx(nearest, rel=1e-4)
    assert nearest > START_DISTANCE_WARNING
    assert any("start states lie" in w for w in pf.metadata.warnings)
    assert "start states lie" in r.stderr and str(data) in r.stderr
    r = cli("eval", out, "--no-rollout")
    assert r.exit_code == 0 and "start states to the data" in r.output
    assert "start states lie" in r.output

    _, mc, _ = mc_policy
    assert mc.metadata.support.start_distance < START_DISTANCE_WARNING
    assert not any("start states lie" in w for w in mc.metadata.warnings)
