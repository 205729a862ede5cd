"""The keyboard recorder driven headless by injected key events (``SDL_VIDEODRIVER=dummy``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import pygame
import pytest

from nopg_cli.demos import load_demos
from nopg_cli.errors import NopgError
from nopg_cli.record.keyboard import KeyboardRecorder
from nopg_cli.record.session import Session
from nopg_cli.tasks import get_task

KEYS = {
    "right": pygame.K_RIGHT,
    "left": pygame.K_LEFT,
    "n": pygame.K_n,
    "r": pygame.K_r,
    "q": pygame.K_q,
    "escape": pygame.K_ESCAPE,
}


def down(name: str) -> pygame.event.Event:
    return pygame.event.Event(pygame.KEYDOWN, key=KEYS[name])


def up(name: str) -> pygame.event.Event:
    return pygame.event.Event(pygame.KEYUP, key=KEYS[name])


class Script:
    """An ``events`` source: call number → the events that call returns (else none).

    While driving, the recorder polls once per env step, so call ``k`` comes just before step
    ``k`` of the session (a keep or restart takes a call without a step).
    """

    def __init__(self, plan: dict[int, Sequence[pygame.event.Event]], limit: int = 1000):
        self.plan = plan
        self.calls = 0
        self.limit = limit

    def __call__(self) -> list[pygame.event.Event]:
        self.calls += 1
        assert self.calls < self.limit, "the recorder never stopped"
        return list(self.plan.get(self.calls - 1, ()))


def recorder(tmp_path, plan, *, episodes=1, horizon=None, noise=0.0, seed=0):
    task = get_task("mountaincar")
    if horizon is not None:
        task = dataclasses.replace(task, horizon=horizon)  # short episodes: the env ends them
    out = tmp_path / "kb.npz"
    session = Session(
        task, out, force=False, source="keyboard", action_noise_std=noise, seed=seed, fps=0.0
    )
    rec = KeyboardRecorder(
        session,
        episodes=episodes,
        noise=noise,
        rng=np.random.default_rng(seed),
        fps=0,
        events=Script(plan),
    )
    return rec, out


def test_actions_follow_the_keys(tmp_path):
    plan = {
        0: [down("right")],
        30: [up("right")],
        40: [down("left")],
        60: [up("left")],
        80: [down("n")],
    }
    rec, out = recorder(tmp_path, plan)
    assert rec.run() == 1
    d = load_demos(out)
    assert d.n == 80 and d.n_episodes == 1
    expected = np.zeros(80)
    expected[0:30] = 1.0
    expected[40:60] = -1.0
    np.testing.assert_array_equal(d.actions[:, 0], expected)
    np.testing.assert_array_equal(np.array(rec.actions_taken)[:, 0], expected)
    # Kept with n before the env ended it: truncated, not terminated.
    assert d.truncated[-1] and not d.terminated.any()
    assert d.metadata["source"] == "keyboard"
    # Pushing right speeds the car up to the right, pushing left turns it round.
    assert d.next_observations[29, 1] > 0
    assert d.next_observations[59, 1] < d.next_observations[39, 1]


def test_noise_is_added_and_clipped(tmp_path):
    rec, out = recorder(tmp_path, {0: [down("right")], 50: [down("n")]}, noise=0.5)
    assert rec.run() == 1
    a = load_demos(out).actions[:, 0]
    np.testing.assert_array_equal(np.array(rec.actions_taken)[:, 0], 1.0)
    assert np.all((a >= -1.0) & (a <= 1.0))
    assert (a == 1.0).any() and (a < 1.0).any()  # clipped above, noisy below
    assert load_demos(out).metadata["action_noise_std"] == 0.5


@pytest.mark.parametrize("key", ["right", "n"])
def test_end_screen_keep_and_next(tmp_path, key):
    # Calls 0-19 drive episode 1 (right held) until the env ends it; call 20, the end screen,
    # gets `key`; episode 2 coasts (calls 21-40) until the env ends it; `key` again finishes.
    plan = {0: [down("right")], 20: [down(key)], 25: [up("right")], 41: [down(key)]}
    rec, out = recorder(tmp_path, plan, episodes=2, horizon=20)
    assert rec.run() == 2
    d = load_demos(out)
    assert d.episode_lengths().tolist() == [20, 20]
    np.testing.assert_array_equal(d.actions[:20, 0], 1.0)
    np.testing.assert_array_equal(d.actions[20:, 0], 0.0)  # held keys are cleared at the end
    assert d.truncated[[19, 39]].all()


@pytest.mark.parametrize("key", ["left", "r"])
def test_end_screen_discard_and_rerecord(tmp_path, key):
    # The only episode pushes right and ends; `key` throws it away on the end screen; the
    # re-recorded one coasts (calls 21-40) and is kept on its end screen.
    plan = {0: [down("right")], 20: [up("right"), down(key)], 41: [down("n")]}
    rec, out = recorder(tmp_path, plan, episodes=1, horizon=20)
    assert rec.run() == 1
    d = load_demos(out)
    assert d.episode_lengths().tolist() == [20]
    np.testing.assert_array_equal(d.actions[:, 0], 0.0)


def test_n_keeps_now_and_r_restarts_while_driving(tmp_path):
    # Calls 0-9 push right, call 10 restarts (no step), calls 11-24 coast, call 25 keeps.
    plan = {0: [down("right")], 10: [up("right"), down("r")], 25: [down("n")]}
    rec, out = recorder(tmp_path, plan)
    assert rec.run() == 1
    d = load_demos(out)
    assert d.n == 14
    np.testing.assert_array_equal(d.actions[:, 0], 0.0)
    assert d.observations[0, 1] == 0.0  # the restart began a fresh episode, at rest
    assert -0.6 <= d.observations[0, 0] <= -0.4


@pytest.mark.parametrize("how", ["escape", "q", "close"])
def test_stop_while_driving_drops_only_the_unfinished_episode(tmp_path, how):
    stop = pygame.event.Event(pygame.QUIT) if how == "close" else down(how)
    # Episode 1 ends at step 20 and is kept with n; episode 2 is stopped after 5 steps.
    plan = {20: [down("n")], 27: [stop]}
    rec, out = recorder(tmp_path, plan, episodes=3, horizon=20)
    assert rec.run() == 1
    d = load_demos(out)
    assert d.episode_lengths().tolist() == [20]


@pytest.mark.parametrize("how", ["escape", "q", "close"])
def test_stop_on_end_screen_keeps_the_finished_episode(tmp_path, how):
    stop = pygame.event.Event(pygame.QUIT) if how == "close" else down(how)
    rec, out = recorder(tmp_path, {20: [stop]}, episodes=3, horizon=20)
    assert rec.run() == 1
    assert load_demos(out).episode_lengths().tolist() == [20]


def test_stop_before_any_episode_writes_nothing(tmp_path):
    rec, out = recorder(tmp_path, {3: [down("escape")]})
    assert rec.run() == 0
    assert not out.exists()


def test_discarding_the_only_episode_removes_the_file(tmp_path):
    # The finished episode is on disk at the end screen; discarding it then stopping leaves
    # no file behind rather than a stale one.
    plan = {20: [down("r")], 22: [down("q")]}
    rec, out = recorder(tmp_path, plan, episodes=2, horizon=20)
    assert rec.run() == 0
    assert not out.exists()


def test_episode_is_on_disk_before_the_end_screen_decides(tmp_path):
    seen: list[int] = []

    class Peek(Script):
        def __call__(self):
            if self.calls == 20:  # the first end-screen poll
                seen.append(load_demos(out).n_episodes)
            return super().__call__()

    rec, out = recorder(tmp_path, {}, episodes=2, horizon=20)
    rec.events = Peek({20: [down("escape")]})
    assert rec.run() == 1
    assert seen == [1]


def test_task_without_keymap_is_refused(tmp_path):
    task = get_task("mountaincar")
    task = dataclasses.replace(task, keymap=None)
    session = Session(
        task,
        tmp_path / "x.npz",
        force=False,
        source="keyboard",
        action_noise_std=0.0,
        seed=0,
        fps=0.0,
    )
    with pytest.raises(NopgError, match="has no keyboard map"):
        KeyboardRecorder(session, episodes=1, noise=0.0, rng=np.random.default_rng(0), fps=0)
