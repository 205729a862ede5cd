"""Guided recording: where a policy leaves its data, and recorders that start there."""

from __future__ import annotations

import dataclasses

import numpy as np
import pygame
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from nopg_cli.demos import load_demos
from nopg_cli.errors import NopgError
from nopg_cli.fit import FitConfig, run_fit
from nopg_cli.guide import GAP_U, find_gaps, make_guide, support_model
from nopg_cli.policy import load_policy, save_policy
from nopg_cli.record import headless
from nopg_cli.record.guide_panel import draw_panel
from nopg_cli.record.keyboard import KeyboardRecorder
from nopg_cli.record.session import Session
from nopg_cli.tasks import get_task


@pytest.fixture(scope="module")
def mc_guide_policy(tmp_path_factory):
    """One scripted mountaincar demonstration, a short fit: a policy that fails somewhere
    (with the exact gradient: the default's policy on these data stays on its support in
    the headless drives, which then test nothing). The model rates every policy near the
    worst return here, so its gradient is about as small as a Krylov solve's tolerance:
    with the exact LU the policy does not depend on how the preconditioner rounds (b712ba1
    moved it from driving-then-leaving to never or always supported)."""
    task = get_task("mountaincar")
    demos = headless.in_memory(task, "script", 0, 0.25, episodes=1)
    cfg = FitConfig(iterations=20, seed=0, gradient="exact", solver="direct")
    pf, _ = run_fit(demos, task, cfg, progress=False)
    path = save_policy(tmp_path_factory.mktemp("guide") / "p.pt", pf)
    return path, load_policy(path), task


def test_gaps_are_where_the_policy_first_acts_without_support(mc_guide_policy):
    _, pf, task = mc_guide_policy
    guide = make_guide(pf, task, episodes=6, seed=0)
    assert guide.gaps, "a one-demonstration policy should leave its data somewhere"
    for g in guide.gaps:
        u = guide.model.unsupported(guide.paths[g.episode][:-1])
        if g.u >= GAP_U:  # the first state over the threshold, none before it
            assert u[g.step] >= GAP_U and (u[: g.step] < GAP_U).all()
        else:  # a failed rollout that never left the data: where it ended up
            assert g.failed and g.step == len(u) - 1
    keys = [(not g.failed, g.step) for g in guide.gaps]
    assert keys == sorted(keys)


def test_failure_starts_propose_where_failed_rollouts_began(mc_guide_policy):
    """starts="failure": each failed rollout's gap is its own start state, ahead of the
    successful rollouts' departures, which stay as the default finds them."""
    _, pf, task = mc_guide_policy
    gap_guide = make_guide(pf, task, episodes=6, seed=0)
    guide = make_guide(pf, task, episodes=6, seed=0, starts="failure")
    assert any(guide.failed), "a one-demonstration policy should fail some rollout"
    failed = [g for g in guide.gaps if g.failed]
    assert sorted(g.episode for g in failed) == [i for i, f in enumerate(guide.failed) if f]
    for g in failed:
        assert g.step == 0 and np.array_equal(g.state, guide.paths[g.episode][0])
    assert guide.gaps[: len(failed)] == failed
    others = [(g.episode, g.step) for g in guide.gaps if not g.failed]
    assert others == [(g.episode, g.step) for g in gap_guide.gaps if not g.failed]
    guide.add(guide.model.states[:3], guide.model.actions[:3].numpy())  # re-judged: same rule
    assert all(g.step == 0 for g in guide.gaps if g.failed)
    with pytest.raises(NopgError, match="guide starts"):
        dataclasses.replace(guide, starts="middle")


def test_data_where_the_policy_acts_closes_its_gaps(mc_guide_policy):
    """The policy's own (state, action) along its rollouts, counted as data, leave only
    the failed rollouts' end states as gaps."""
    _, pf, task = mc_guide_policy
    guide = make_guide(pf, task, episodes=4, seed=1)
    states = np.concatenate([p[:-1] for p in guide.paths])
    with torch.no_grad():
        actions = pf.net(torch.as_tensor(states)).numpy()
    before = [g for g in guide.gaps if g.u >= GAP_U]
    guide.add(states, actions)
    assert before
    assert all(g.u < GAP_U and g.failed for g in guide.gaps)
    assert guide.model.unsupported(states).max() < GAP_U


def test_next_gap_spreads_the_starts(mc_guide_policy):
    _, pf, task = mc_guide_policy
    guide = make_guide(pf, task, episodes=4, seed=0)
    used = [guide.next_gap().episode for _ in range(len(guide.gaps))]
    assert sorted(used) == sorted(g.episode for g in guide.gaps)


def test_no_gap_without_failure_or_departure(mc_guide_policy):
    _, pf, _ = mc_guide_policy
    model = support_model(pf)
    path = model.states[:5]  # demonstration states with the policy's action: maybe supported
    u = model.unsupported(path[:-1])
    gaps = find_gaps(model, [path], [False])
    assert bool(gaps) == bool((u >= GAP_U).any())


@pytest.mark.parametrize("source", ["script", "random"])
def test_guided_sources_start_at_the_proposed_states(mc_guide_policy, source):
    _, pf, task = mc_guide_policy
    guide = make_guide(pf, task, episodes=4, seed=0)
    taken, propose = [], guide.next_gap

    def logged():
        taken.append(propose())
        return taken[-1]

    guide.next_gap = logged  # type: ignore[method-assign]
    rng = np.random.default_rng(3)
    if source == "script":
        eps = list(headless.script_episodes(task, 2, 0.25, rng, guide))
    else:
        task = dataclasses.replace(task, random_reset_every=50)
        eps = list(headless.random_episodes(task, 100, 0.0, rng, guide))
    assert len(taken) >= len(eps) >= 2
    for ep, gap in zip(eps, taken, strict=False):
        assert np.abs(ep.observations[0] - gap.state).max() < 1e-6  # float32 state


def test_cli_guided_recording(mc_guide_policy, tmp_path, cli):
    path, _, _ = mc_guide_policy
    out = tmp_path / "g.npz"
    r = cli("record", "mountaincar", "--source", "script", "--episodes", "1", "--seed", "2",
            "--guide", path, "--out", out)  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "leave its data and" in r.output
    demos = load_demos(out)
    assert demos.metadata["guided_by"] == path.name
    r = cli("info", out)
    assert r.exit_code == 0 and f"script, guided by {path.name}" in r.output


def test_cli_guide_errors(mc_guide_policy, tmp_path, cli):
    path, _, _ = mc_guide_policy
    for args, words in [
        (("mountaincar", "--source", "grid", "--guide", path), "not grid"),
        (("pendulum", "--source", "random", "--guide", path), "for task 'mountaincar'"),
        (("mountaincar", "--source", "script", "--guide", tmp_path / "none.pt"), "no such"),
    ]:
        r = cli("record", *args, "--out", tmp_path / "x.npz")
        assert r.exit_code == 2, r.output
        assert words in r.output and "Traceback" not in r.output
        assert not (tmp_path / "x.npz").exists()
    before = path.read_bytes()
    r = cli("record", "mountaincar", "--source", "script", "--guide", path, "--out", path,
            "--force")  # fmt: skip
    assert r.exit_code == 2 and "input" in r.output and path.read_bytes() == before
    r = cli("record", "mountaincar", "--source", "script", "--policy-drives",
            "--out", tmp_path / "x.npz")  # fmt: skip
    assert r.exit_code == 2 and "needs --guide" in r.output


def test_panel_marks_the_start_and_the_unsupported_region(mc_guide_policy):
    _, pf, task = mc_guide_policy
    guide = make_guide(pf, task, episodes=4, seed=0)
    start = guide.gaps[0].state
    panel = draw_panel(guide, task, start=start)
    assert panel is not None and panel.image.shape == (320, 320, 3)
    yellow = (panel.image == np.array([255, 220, 60], dtype=np.uint8)).all(-1)
    rows, cols = np.nonzero(yellow)
    c, r = panel.pixel(task.phase_plane.from_obs(start[None, :]))[0]
    assert abs(cols.mean() - c) < 2 and abs(rows.mean() - r) < 2
    # Far from every demonstration (top-left corner: x = −1.2, full speed right) is red.
    assert panel.image[2, 2, 0] > 150 and panel.image[2, 2, 1] < 80


def key(name: int) -> list[pygame.event.Event]:
    return [pygame.event.Event(pygame.KEYDOWN, key=name)]


@pytest.mark.parametrize("choice, expect", [(pygame.K_RETURN, "guided"), (pygame.K_u, "usual")])
def test_keyboard_offers_the_guided_start(mc_guide_policy, tmp_path, choice, expect):
    _, pf, task = mc_guide_policy
    guide = make_guide(pf, task, episodes=4, seed=0)
    gap = guide.peek()
    task = dataclasses.replace(task, horizon=20)
    session = Session(task, tmp_path / "k.npz", force=False, source="keyboard",
                      action_noise_std=0.0, seed=0, fps=0.0)  # fmt: skip
    plan = {0: key(choice), 25: key(pygame.K_n)}
    calls = iter(range(10_000))
    rec = KeyboardRecorder(session, episodes=1, noise=0.0, rng=np.random.default_rng(0), fps=0,
                           events=lambda: plan.get(next(calls), []), guide=guide)  # fmt: skip
    assert rec.run() == 1
    assert rec.starts_taken == [expect]
    first = load_demos(tmp_path / "k.npz").observations[0]
    at_gap = np.abs(first - gap.state).max() < 1e-6
    assert at_gap == (expect == "guided")
    assert rec.window_size[0] == 600 + 320  # the env's frame and the panel beside it


def test_keyboard_takeover_is_recorded(mc_guide_policy, tmp_path):
    """--policy-drives: the policy acts until an arrow key is pressed; the file says how
    many of the episode's first steps were the policy's, and those are its actions."""
    _, pf, task = mc_guide_policy
    guide = make_guide(pf, task, episodes=4, seed=0)
    session = Session(task, tmp_path / "t.npz", force=False, source="keyboard",
                      action_noise_std=0.0, seed=0, fps=0.0)  # fmt: skip
    plan = {0: key(pygame.K_RETURN), 10: key(pygame.K_RIGHT), 15: key(pygame.K_n)}
    calls = iter(range(10_000))
    rec = KeyboardRecorder(session, episodes=1, noise=0.0, rng=np.random.default_rng(0), fps=0,
                           events=lambda: plan.get(next(calls), []), guide=guide,
                           policy_drives=True)  # fmt: skip
    assert rec.run() == 1
    d = load_demos(tmp_path / "t.npz")
    (steps,) = d.metadata["policy_steps"]
    assert steps == 9 and d.n == 14
    with torch.no_grad():
        own = pf.net(torch.as_tensor(d.observations[:steps])).numpy()
    np.testing.assert_allclose(d.actions[:steps], np.clip(own, -1, 1))
    assert (d.actions[steps:] == 1.0).all()


def test_policy_steps_survive_merging_and_are_checked(tmp_path, raw_npz):
    from nopg_cli.demos import EpisodeBuffer, from_episodes, merge_demos, save_demos
    from nopg_cli.record.session import session_metadata

    task = get_task("mountaincar")
    rng = np.random.default_rng(0)
    eps = list(headless.script_episodes(task, 2, 0.25, rng))
    eps[1].policy_steps = 5
    meta = session_metadata(task, source="keyboard", action_noise_std=0.0, seed=0, fps=0.0)
    a = save_demos(tmp_path / "a.npz", from_episodes(eps, meta))
    b = save_demos(tmp_path / "b.npz", from_episodes(eps[:1], meta))
    merged = merge_demos([load_demos(b), load_demos(a)])
    assert merged.metadata["policy_steps"] == [0, 0, 5]
    bad = from_episodes(eps, meta)
    for wrong in ([5], [0, 10_000], [0, -1], "5", [0, 2.5]):
        bad.metadata["policy_steps"] = wrong
        with pytest.raises(NopgError, match="policy_steps"):
            save_demos(tmp_path / "bad.npz", bad, overwrite=True)
        path = raw_npz(tmp_path / "bad.npz", bad.arrays(), bad.metadata)
        with pytest.raises(NopgError, match="policy_steps"):
            load_demos(path)
    assert EpisodeBuffer().policy_steps == 0


def test_refit_continues_from_the_previous_policy(tmp_path, cli):
    """On the data it was fitted on, the previous policy is the best start the model has
    (its own optimum): the refit keeps it, Ĵ does not fall, and the output says so."""

    data = tmp_path / "d.npz"
    r = cli("record", "mountaincar", "--source", "script", "--episodes", "1", "--seed", "1",
            "--out", data)  # fmt: skip
    path = tmp_path / "p.pt"
    r = cli("fit", data, "--iterations", "20", "--out", path, "--quiet")
    pf = load_policy(path)
    out = tmp_path / "again.pt"
    r = cli("fit", data, "--refit", path, "--iterations", "5", "--out", out, "--quiet")
    assert r.exit_code == 0, r.output
    assert "refit of p.pt (continued from its weights)" in r.output
    again = load_policy(out)
    assert again.metadata.selection["starts_tried"]["previous"] >= pf.metadata.j_hat - 1e-6
    # Within the Krylov solve's 1e-4 relative tolerance: from its own optimum the adjusted
    # gradient (not Ĵ's own) need not climb, and the same weights re-solved from another
    # warm start read 1e-6 apart (CI: −81.93913 against −81.93903).
    assert again.metadata.j_hat >= pf.metadata.j_hat - 1e-4 * abs(pf.metadata.j_hat)
    assert pf.metadata.j_hat > -99  # data that can rank policies: the test means something


def test_refit_refuses_to_overwrite_its_policy_or_mix_tasks(mc_guide_policy, tmp_path, cli):
    path, _, _ = mc_guide_policy
    before = path.read_bytes()
    mc = save_demos_for(tmp_path, "mountaincar")
    r = cli("fit", mc, "--refit", path, "--out", path, "--force")
    assert r.exit_code == 2 and "input" in r.output and path.read_bytes() == before
    pend = save_demos_for(tmp_path, "pendulum")
    r = cli("fit", pend, "--refit", path, "--out", tmp_path / "x.pt")
    assert r.exit_code == 2 and "for task 'mountaincar'" in r.output
    assert not (tmp_path / "x.pt").exists()


def save_demos_for(tmp_path, name):
    from nopg_cli.demos import save_demos

    task = get_task(name)
    demos = headless.in_memory(task, "random", 0, 0.0, samples=60)
    return save_demos(tmp_path / f"{name}.npz", demos)


@pytest.mark.parametrize("source", ["script", "random"])
def test_headless_policy_drives_until_its_action_is_unsupported(mc_guide_policy, source):
    _, pf, task = mc_guide_policy
    guide = make_guide(pf, task, episodes=2, seed=0)
    guide.drives = True
    guide.add = lambda states, actions: None  # type: ignore[method-assign]  # one measure
    model, rng = support_model(pf), np.random.default_rng(5)
    if source == "script":
        eps = list(headless.script_episodes(task, 4, 0.0, rng, guide))
    else:
        eps = list(headless.random_episodes(task, 2000, 0.0, rng, guide))
    for ep in eps:
        k = ep.policy_steps
        obs, acts = np.stack(ep.observations), np.stack(ep.actions)
        with torch.no_grad():
            own = np.clip(pf.net(torch.as_tensor(obs[:k])).numpy(), -1, 1)
        np.testing.assert_allclose(acts[:k], own)
        u = model.unsupported(obs)
        assert (u[:k] < GAP_U).all()
        if k < len(ep):  # the source took over where the policy's action lost its support
            assert u[k] >= GAP_U
    assert any(0 < ep.policy_steps < len(ep) for ep in eps)  # it drove, then the source


@given(
    steps=st.one_of(
        st.none(),
        st.integers(-5, 600),
        st.text(max_size=3),
        st.lists(
            st.one_of(st.integers(-5, 600), st.floats(), st.booleans(), st.none()), max_size=4
        ),  # fmt: skip
    )
)
def test_any_policy_steps_metadata_loads_or_is_refused_in_one_line(tmp_path, raw_npz, steps):
    from nopg_cli.errors import NopgError

    demos = headless.in_memory(get_task("mountaincar"), "random", 0, 0.0, samples=40)
    lengths = demos.episode_lengths().tolist()
    meta = dict(demos.metadata, policy_steps=steps)
    path = raw_npz(tmp_path / "f.npz", demos.arrays(), meta)
    ok = steps is None or (
        isinstance(steps, list)
        and len(steps) == len(lengths)
        and all(type(k) is int and 0 <= k <= n for k, n in zip(steps, lengths, strict=True))
    )
    try:
        load_demos(path)
        assert ok, steps
    except NopgError as e:
        assert not ok and "policy_steps" in str(e) and "\n" not in str(e)
