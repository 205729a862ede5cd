"""Minari both ways: lossless round trips, Minari's own reader on our export, foreign datasets,
and one-line refusals of what nopg cannot or must not read."""

from __future__ import annotations

import json
import os
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nopg_cli.demos import ARRAY_FIELDS, load_demos
from nopg_cli.minari_data import dataset_dir, export_minari, load_minari
from nopg_cli.policy import load_policy


@pytest.fixture(autouse=True)
def minari_root(tmp_path, monkeypatch) -> Path:
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


@pytest.fixture
def recording(tmp_path, cli) -> Path:
    out = tmp_path / "mc.npz"
    r = cli("record", "mountaincar", "--source", "script", "--episodes", "3", "--seed", "1",
            "--out", out)  # fmt: skip
    assert r.exit_code == 0, r.output
    return out


def test_record_export_import_is_lossless(tmp_path, cli, recording):
    r = cli("minari", "export", recording, "--id", "nopg/mc-script-v0")
    assert r.exit_code == 0, r.output
    back = tmp_path / "back.npz"
    r = cli("minari", "import", "minari:nopg/mc-script-v0", "--out", back)
    assert r.exit_code == 0, r.output
    a, b = load_demos(recording), load_demos(back)
    for name in ARRAY_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name  # bit for bit
    assert a.metadata == b.metadata
    assert a.n_episodes == 3


def test_minari_reads_our_export(cli, recording):
    import minari

    assert cli("minari", "export", recording, "--id", "mc-v1").exit_code == 0
    ds = minari.load_dataset("mc-v1")
    demos = load_demos(recording)
    assert ds.total_episodes == demos.n_episodes and ds.total_steps == demos.n
    first = next(ds.iterate_episodes())
    sl = next(demos.episode_slices())
    np.testing.assert_array_equal(first.actions, demos.actions[sl])
    np.testing.assert_array_equal(first.observations[1:], demos.next_observations[sl])
    assert ds.spec.env_spec.id == demos.metadata["env_id"]  # a registered gymnasium id
    assert ds.storage.metadata["nopg"]["source"] == "script"


def test_fit_reads_a_minari_dataset_written_by_another_tool(tmp_path, cli):
    """Pendulum-v1 transitions in float32, written with Minari's own API and no nopg
    metadata: the task comes from the env spec, and `fit minari:ID` runs on it."""
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(0)
    buffers = []
    for i in range(3):
        obs, _ = env.reset(seed=i)
        o, a, r, te, tr = [obs], [], [], [], []
        for t in range(60):
            act = rng.uniform(-2, 2, size=1).astype(np.float32)
            obs, rew, term, trunc, _ = env.step(act)
            o.append(obs), a.append(act), r.append(rew), te.append(term), tr.append(t == 59)
        buffers.append(EpisodeBuffer(id=i, observations=np.array(o), actions=np.array(a),
                                     rewards=np.array(r), terminations=np.array(te),
                                     truncations=np.array(tr)))  # fmt: skip
    minari.create_dataset_from_buffers(
        "peer/pendulum-random-v0", buffers, env="Pendulum-v1", algorithm_name="random",
        author="test", author_email="t@example.org", code_permalink="none", description="d",
    )  # fmt: skip
    demos = load_minari("minari:peer/pendulum-random-v0")
    assert demos.task == "Pendulum-v1" and demos.n == 180 and demos.metadata["source"] == "minari"
    out = tmp_path / "p.pt"
    r = cli("fit", "minari:peer/pendulum-random-v0", "--iterations", "2", "--out", out, "--quiet")
    assert r.exit_code == 0, r.stderr
    assert load_policy(out).metadata.data_files == ["minari:peer/pendulum-random-v0"]


def test_an_id_not_on_this_machine_is_never_downloaded(cli, minari_root):
    r = cli("fit", "minari:D4RL/pen/human-v2", "--iterations", "1")
    assert r.exit_code == 2 and len(r.stderr.splitlines()) == 1, r.stderr
    assert "nopg never downloads" in r.stderr and "minari download D4RL/pen/human-v2" in r.stderr
    assert not (minari_root / "D4RL").exists()
    r = cli("minari", "import", "not an id")
    assert r.exit_code == 2 and "not a Minari dataset id" in r.stderr


def test_export_refuses_to_replace_without_force_and_never_its_input(cli, recording, tmp_path):
    assert cli("minari", "export", recording, "--id", "mc-v0").exit_code == 0
    meta = dataset_dir("mc-v0") / "data" / "metadata.json"
    before = meta.read_bytes()
    r = cli("minari", "export", recording, "--id", "mc-v0")
    assert r.exit_code == 2 and "--force" in r.stderr and meta.read_bytes() == before
    r = cli("minari", "export", recording, recording, "--id", "mc-v0", "--force")
    assert r.exit_code == 2 and "given twice" in r.stderr
    inside = dataset_dir("mc-v0") / "mine.npz"
    inside.write_bytes(recording.read_bytes())
    r = cli("minari", "export", inside, "--id", "mc-v0", "--force")
    assert r.exit_code == 2 and "this command's input" in r.stderr and inside.exists()
    one = tmp_path / "one.npz"
    assert cli("record", "pendulum", "--source", "random", "--samples", "50", "--out",
               one).exit_code == 0  # fmt: skip
    assert cli("minari", "export", one, "--id", "mc-v0", "--force").exit_code == 0
    assert load_minari("mc-v0").task == "pendulum"
    assert not list(dataset_dir("mc-v0").parent.glob(".*"))  # no side folders left
    r = cli("minari", "import", "mc-v0", "--out", meta, "--force")
    assert r.exit_code == 2 and "this command's input" in r.stderr


def test_export_recovers_what_a_killed_export_left(recording):
    """A SIGKILL between the two renames leaves the old dataset under a side name: the next
    export puts it back before deciding; a half-built one is deleted."""
    demos = load_demos(recording)
    target = export_minari(demos, "mc-v0")
    dead = 2**22 + 12345  # above pid_max's default: no such process
    old = target.with_name(f".{target.name}.old-{dead}")
    target.rename(old)
    half = target.with_name(f".{target.name}.partial-{dead}")
    half.mkdir()
    with pytest.raises(Exception, match="--force"):
        export_minari(demos, "mc-v0")
    assert target.is_dir() and not old.exists() and not half.exists()


def _export(recording) -> Path:
    return export_minari(load_demos(recording), "mc-v0") / "data"


@pytest.mark.parametrize(
    "damage, says",
    [
        (lambda d: (d / "metadata.json").write_text("{"), "unreadable Minari metadata"),
        (lambda d: (d / "main_data.hdf5").unlink(), "main_data.hdf5 is missing"),
        (lambda d: (d / "main_data.hdf5").write_bytes(b"junk"), "unreadable main_data.hdf5"),
        (
            lambda d: _edit_meta(d, action_space=json.dumps({"type": "Discrete", "n": 3})),
            "not a Box",
        ),  # fmt: skip
        (lambda d: _edit_meta(d, data_format="arrow"), "only hdf5"),
        (lambda d: _edit_h5(d, "episode_0/actions", np.zeros((5, 1))), "disagree in length"),
        (lambda d: _edit_h5(d, "episode_1/observations", np.zeros((4, 7))), "has shape"),
        (lambda d: _edit_h5(d, "episode_0/rewards", np.full(1, np.nan)), "disagree in length"),
    ],
)
def test_damaged_datasets_get_one_line_errors(cli, recording, damage, says):
    damage(_export(recording))
    r = cli("info", "minari:mc-v0")
    assert r.exit_code == 2 and len(r.stderr.splitlines()) == 1, r.stderr
    assert says in r.stderr and "mc-v0" in r.stderr, r.stderr  # the dataset or its file


def _edit_meta(data: Path, **changes) -> None:
    meta = json.loads((data / "metadata.json").read_text())
    meta.update(changes)
    (data / "metadata.json").write_text(json.dumps(meta))


def _edit_h5(data: Path, key: str, value: np.ndarray) -> None:
    with h5py.File(data / "main_data.hdf5", "a") as f:
        del f[key]
        f[key] = value


@settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    field=st.sampled_from(["observations", "actions", "rewards", "terminations", "truncations"]),
    shape=st.lists(st.integers(0, 6), min_size=0, max_size=3),
    kind=st.sampled_from(["f8", "f4", "i4", "u1", "b1", "S3"]),
    fill=st.sampled_from([0.0, 1.0, np.nan, np.inf, 1e300]),
    episode=st.integers(0, 2),
)
def test_any_replaced_array_loads_or_fails_in_one_line(
    tmp_path_factory, recording, field, shape, kind, fill, episode
):
    """Whatever one array of a dataset is replaced with, loading gives demonstrations that
    validate or a one-line NopgError naming the dataset, never another exception."""
    from nopg_cli.demos import validate
    from nopg_cli.errors import NopgError

    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path_factory.mktemp("m"))
    data = _export(recording)
    value = np.full(shape, fill if kind[0] == "f" else 1).astype(kind)
    _edit_h5(data, f"episode_{episode}/{field}", value)
    try:
        demos = load_minari("minari:mc-v0")
    except NopgError as e:
        assert "mc-v0" in str(e) and "\n" not in str(e)
    else:
        validate(demos)
