"""``nopg record``: each headless source makes what it documents, files survive a kill, and the
command refuses bad input with one line."""

from __future__ import annotations

import signal
import subprocess
import time

import numpy as np
import pytest

from nopg_cli.demos import load_demos
from nopg_cli.errors import NopgError
from nopg_cli.tasks.mountaincar import FLAG_X


def test_grid_covers_the_pendulum_grid(cli, tmp_path):
    out = tmp_path / "grid.npz"
    result = cli(
        "record", "pendulum", "--source", "grid", "--grid", "20x20x2", "--seed", "0", "--out", out
    )
    assert result.exit_code == 0, result.stderr
    d = load_demos(out)
    assert d.n == 800
    assert d.n_episodes == 800  # one transition per grid point, each its own episode
    assert d.metadata["source"] == "grid" and d.metadata["grid"] == "20x20x2"
    assert np.all(d.truncated | d.terminated)

    thetas = np.linspace(-np.pi, np.pi, 20)
    speeds = np.linspace(-8.0, 8.0, 20)
    torques = np.array([-2.0, 2.0])
    # θ = ±π are one physical state, but the grid holds both: the sign of sin θ tells them apart.
    theta = np.arctan2(d.observations[:, 1], d.observations[:, 0])
    i = np.abs(theta[:, None] - thetas[None, :]).argmin(axis=1)
    j = np.abs(d.observations[:, 2, None] - speeds[None, :]).argmin(axis=1)
    k = np.abs(d.actions[:, 0, None] - torques[None, :]).argmin(axis=1)
    np.testing.assert_allclose(theta, thetas[i], atol=1e-6)
    np.testing.assert_allclose(d.observations[:, 2], speeds[j], atol=1e-5)
    np.testing.assert_array_equal(d.actions[:, 0], torques[k])  # noise 0 for grid
    points = set(zip(i.tolist(), j.tolist(), k.tolist(), strict=True))
    assert len(points) == 800, "some grid point is missing or recorded twice"

    # The step really started from the grid point: Pendulum-v1's cost there.
    norm = (thetas[i] + np.pi) % (2 * np.pi) - np.pi
    cost = norm**2 + 0.1 * speeds[j] ** 2 + 0.001 * torques[k] ** 2
    np.testing.assert_allclose(d.rewards, -cost, rtol=1e-5, atol=1e-5)


def test_random_pendulum_follows_its_mixture(cli, tmp_path):
    out = tmp_path / "random.npz"
    result = cli(
        "record", "pendulum", "--source", "random", "--samples", "1200", "--seed", "3", "--out", out
    )
    assert result.exit_code == 0, result.stderr
    d = load_demos(out)
    assert d.n == 1200
    assert d.metadata["action_noise_std"] == 0.0
    # Restarts upright at rest every 500 steps; the last, cut episode is closed as truncated.
    assert d.episode_lengths().tolist() == [500, 500, 200]
    for s in d.episode_slices():
        np.testing.assert_allclose(d.observations[s.start], [1.0, 0.0, 0.0], atol=1e-7)
    assert not d.terminated.any()

    a = d.actions[:, 0]
    assert a.min() >= -2.0 and a.max() <= 2.0
    assert 0.4 < (a > 0).mean() < 0.6  # an even mixture of the two modes
    # N(±2, 0.75²) clipped to [-2, 2]: half of each mode lands exactly on its bound ...
    assert 0.4 < (np.abs(a) == 2.0).mean() < 0.6
    # ... and the rest lies below it by a half-normal distance of scale 0.75.
    gap = 2.0 - np.abs(a[np.abs(a) < 2.0])
    assert 0.5 < gap.mean() < 0.7  # 0.75 * sqrt(2 / pi) = 0.60
    assert 0.33 < gap.std() < 0.57  # 0.75 * sqrt(1 - 2 / pi) = 0.45


def test_scripted_mountaincar(cli, tmp_path):
    out = tmp_path / "script.npz"
    result = cli(
        "record",
        "mountaincar",
        "--source",
        "script",
        "--episodes",
        "10",
        "--seed",
        "1",
        "--out",
        out,
    )
    assert result.exit_code == 0, result.stderr
    assert f"wrote {out}: 10 episodes" in result.stdout
    d = load_demos(out)
    assert d.n_episodes == 10
    assert d.metadata["source"] == "script"
    assert d.metadata["action_noise_std"] == 0.25  # the thesis' noise, the task default
    lengths = d.episode_lengths()
    assert 250 <= lengths.mean() <= 500
    assert lengths.max() <= 500
    np.testing.assert_array_equal(d.rewards, -1.0)  # the thesis' reward: -1 per step
    assert np.all(np.abs(d.actions) <= 1.0)
    # Some episodes reach the flag (terminated there); any that don't run the full 500 steps.
    reached = d.terminated
    assert reached.any()
    assert np.all(d.next_observations[reached, 0] >= FLAG_X)
    assert np.all(lengths[~reached[d.truncated | d.terminated]] == 500)
    # Every episode starts from μ₀: x in [-0.6, -0.4], at rest.
    starts = d.observations[[s.start for s in d.episode_slices()]]
    assert np.all((starts[:, 0] >= -0.6) & (starts[:, 0] <= -0.4))
    np.testing.assert_array_equal(starts[:, 1], 0.0)


def test_same_seed_same_file(cli, tmp_path):
    for name in ("a.npz", "b.npz"):
        r = cli(
            "record",
            "mountaincar",
            "--source",
            "script",
            "--episodes",
            "2",
            "--seed",
            "5",
            "--out",
            tmp_path / name,
        )
        assert r.exit_code == 0, r.stderr
    a, b = load_demos(tmp_path / "a.npz"), load_demos(tmp_path / "b.npz")
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.observations, b.observations)
    assert a.metadata["seed"] == 5


def test_killed_recorder_keeps_every_finished_episode(tmp_path, nopg_process):
    out = tmp_path / "killed.npz"
    argv, env = nopg_process(
        "record",
        "mountaincar",
        "--source",
        "script",
        "--episodes",
        "1000",
        "--fps",
        "0",
        "--seed",
        "2",
        "--out",
        out,
    )
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    seen = 0
    try:
        deadline = time.monotonic() + 60  # a guard against hanging, not a timing assertion
        while seen < 2:
            assert proc.poll() is None, proc.communicate()[1].decode()
            assert time.monotonic() < deadline, "the recorder never wrote two episodes"
            if out.exists():
                seen = load_demos(out).n_episodes  # every snapshot a reader sees is whole
            time.sleep(0.005)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    d = load_demos(out)
    assert d.n_episodes >= seen >= 2
    assert d.n_episodes < 1000
    # Each kept episode is whole: it ran until the flag or the 500-step limit.
    ends = d.terminated | d.truncated
    assert ends.sum() == d.n_episodes
    lengths = d.episode_lengths()
    assert np.all(d.terminated[ends] | (lengths == 500))


def test_record_refuses_to_overwrite_without_force(cli, tmp_path):
    out = tmp_path / "d.npz"
    base = ("record", "mountaincar", "--source", "script", "--seed", "0", "--out", out)
    assert cli(*base, "--episodes", "1").exit_code == 0
    before = out.read_bytes()

    again = cli(*base, "--episodes", "2")
    assert again.exit_code == 2
    assert again.stderr == f"Error: {out}: already exists (pass --force to overwrite)\n"
    assert out.read_bytes() == before

    forced = cli(*base, "--episodes", "2", "--force")
    assert forced.exit_code == 0, forced.stderr
    assert load_demos(out).n_episodes == 2


def test_unknown_task_lists_known_tasks(cli, tmp_path):
    result = cli("record", "no-such-task", "--source", "script", "--out", tmp_path / "x.npz")
    assert result.exit_code == 2
    assert len(result.stderr.splitlines()) == 1
    assert result.stderr.startswith("Error: unknown task 'no-such-task'; known tasks: ")
    for name in ("mountaincar", "pendulum", "cartpole", "lqr"):
        assert name in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize(
    ("args", "out_name", "message"),
    [
        (("mountaincar", "--source", "grid"), "x.npz", "task 'mountaincar' has no grid source"),
        (("pendulum", "--source", "grid", "--grid", "20x20"), "x.npz", "the pendulum grid is"),
        (("pendulum", "--source", "grid", "--grid", "20xfoo"), "x.npz", "is not like 20x20x2"),
        (("mountaincar", "--source", "script"), "x.csv", "output must end in .npz"),
    ],
)
def test_record_bad_input_is_one_line(cli, tmp_path, args, out_name, message):
    result = cli("record", *args, "--out", tmp_path / out_name)
    assert result.exit_code == 2
    assert len(result.stderr.splitlines()) == 1
    assert result.stderr.startswith("Error: ")
    assert message in result.stderr
    assert not (tmp_path / out_name).exists()


def test_session_refuses_existing_file_before_recording(tmp_path):
    from nopg_cli.record.session import Session
    from nopg_cli.tasks import get_task

    out = tmp_path / "d.npz"
    out.write_bytes(b"precious")
    with pytest.raises(NopgError, match="already exists"):
        Session(
            get_task("mountaincar"),
            out,
            force=False,
            source="script",
            action_noise_std=0.0,
            seed=0,
            fps=30.0,
        )
    assert out.read_bytes() == b"precious"


def test_keyboard_without_display_is_a_one_line_error(cli, tmp_path, monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    r = cli("record", "mountaincar", "--out", tmp_path / "k.npz")
    assert r.exit_code == 2 and "no display" in r.stderr and len(r.stderr.splitlines()) == 1
    assert not (tmp_path / "k.npz").exists()


def test_unwritable_output_is_a_one_line_error(cli, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = cli(
        "record",
        "pendulum",
        "--source",
        "grid",
        "--grid",
        "2x2x2",
        "--out",
        blocker / "sub" / "g.npz",
    )
    assert r.exit_code == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_unbounded_gym_actions_are_refused(cli, tmp_path):
    import gymnasium as gym

    from nopg_cli.envs.lqr import LQREnv

    if "nopg-test/Unbounded-v0" not in gym.registry:
        gym.register("nopg-test/Unbounded-v0", entry_point=lambda: _unbounded(LQREnv))
    r = cli("record", "nopg-test/Unbounded-v0", "--source", "random", "--out", tmp_path / "u.npz")
    assert r.exit_code == 2 and "unbounded actions" in r.stderr


def _unbounded(base):
    import gymnasium as gym
    import numpy as np

    env = base()
    env.action_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    return env


def test_scripted_lqr_recordings_stay_bounded(cli, tmp_path):
    """The lqr task's default behaviour gain is stable: its recordings do not diverge
    (appendix B's printed diag(0.7, −0.7) reached |x| ≈ 790 in 30 steps)."""
    out = tmp_path / "lqr.npz"
    r = cli("record", "lqr", "--source", "script", "--episodes", "20", "--seed", "0", "--out", out)
    assert r.exit_code == 0, r.stderr
    d = load_demos(out)
    assert np.abs(d.observations).max() < 20
    assert np.abs(d.next_observations[d.truncated]).max() < 2  # each trajectory settles
