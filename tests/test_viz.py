"""The Rerun recording and the PNGs of ``nopg eval``, read back from disk.

The .rrd is read with the ``rerun`` CLI that ships in the rerun-sdk wheel (``python -m
rerun_cli rrd print -vvv``): it prints every chunk with its entity path, its index (timeline)
and data columns, and one table row per logged row, which is what these tests count.
"""

from __future__ import annotations

import re
import subprocess
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest

from nopg_cli import plots, viz
from nopg_cli.evaluate import Episode, EvalData, EvalSummary, PhaseMaps

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
LENGTHS = (5, 7)
FRAME_HW = (16, 24)
GRID = (8, 10)  # (nv, nu)


@dataclass
class Chunk:
    """One chunk of ``rerun rrd print -vvv``: entity, column names and the rows as text."""

    entity: str
    rows: int
    columns: list[str] = field(default_factory=list)
    table: list[dict[str, str]] = field(default_factory=list)


_CHUNK = re.compile(r"^Chunk\(\S+\) with (\d+) rows .* - (/\S*) - ")


def _cells(line: str) -> list[str]:
    """The cells of one table line '│ │ a ┆ b ┆ c │ │'."""
    return [c.strip() for c in line.strip().strip("│").strip().strip("│").split("┆")]


def read_rrd(path: Path) -> list[Chunk]:
    """Every data chunk of the recording (blueprint chunks included), parsed from the CLI."""
    out = subprocess.run(
        [sys.executable, "-m", "rerun_cli", "rrd", "print", "-vvv", str(path)],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    ).stdout
    chunks: list[Chunk] = []
    for line in out.splitlines():
        if m := _CHUNK.match(line):
            chunks.append(Chunk(entity=m.group(2), rows=int(m.group(1))))
        elif chunks and line.startswith("│ │ RowId"):
            chunks[-1].columns = _cells(line)
        elif chunks and line.startswith("│ │ row_"):
            chunks[-1].table.append(dict(zip(chunks[-1].columns, _cells(line), strict=True)))
    return chunks


def by_entity(chunks: list[Chunk]) -> dict[str, list[Chunk]]:
    out: dict[str, list[Chunk]] = {}
    for c in chunks:
        out.setdefault(c.entity, []).append(c)
    return out


def rows_with(chunks: list[Chunk], column: str) -> list[dict[str, str]]:
    """All rows, over an entity's chunks, that carry ``column`` (e.g. 'Scalars:scalars')."""
    return [row for c in chunks if column in c.columns for row in c.table]


def steps(chunks: list[Chunk], column: str) -> list[int]:
    """The ``step`` time of each row carrying ``column``, sorted."""
    return sorted(int(row["step"]) for row in rows_with(chunks, column))


def synthetic_eval(
    *, maps: bool = True, frames: bool = True, history: bool = True, seed: int = 0
) -> EvalData:
    """Two episodes of 5 and 7 steps, a 2-D state, 1-D actions, 16×24 frames, 8×10 maps."""
    rng = np.random.default_rng(seed)
    episodes = []
    for t in LENGTHS:
        episodes.append(
            Episode(
                observations=rng.normal(size=(t + 1, 2)),
                actions=rng.uniform(-1, 1, size=(t, 1)),
                rewards=-rng.uniform(size=t),
                terminated=False,
                truncated=True,
                success=None,
                frames=[rng.integers(0, 256, (*FRAME_HW, 3), dtype=np.uint8) for _ in range(t + 1)]
                if frames
                else [],
            )
        )
    nv, nu = GRID
    u, v = np.linspace(-1.0, 1.0, nu), np.linspace(-2.0, 2.0, nv)
    phase = PhaseMaps(
        labels=("x", "x_dot"),
        u=u,
        v=v,
        value=np.add.outer(v, u),  # grows with u and with v: brightest top-right
        distribution=np.exp(-np.add.outer(v**2, u**2)),
        demo_points=rng.uniform(-1, 1, size=(6, 2)),
    )
    return EvalData(
        task="lqr",
        state_labels=("x1", "x2"),
        episodes=episodes,
        phase_paths=[e.observations.copy() for e in episodes],
        maps=phase if maps else None,
        history=[{"update": i, "j_hat": -10.0 + i, "k": 4.0} for i in range(3)] if history else [],
        summary=EvalSummary(j_hat=-3.5, gamma=0.9, episodes=2),
    )


@pytest.fixture(scope="module")
def full_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[EvalData, Path]:
    data = synthetic_eval()
    path = tmp_path_factory.mktemp("rrd") / "eval.rrd"
    assert viz.write_recording(path, data) == path
    return data, path


@pytest.fixture(scope="module")
def full_entities(full_recording: tuple[EvalData, Path]) -> dict[str, list[Chunk]]:
    return by_entity(read_rrd(full_recording[1]))


def test_recording_file_is_valid_rrd(full_recording: tuple[EvalData, Path]) -> None:
    _, path = full_recording
    assert path.stat().st_size > 0
    verify = subprocess.run(
        [sys.executable, "-m", "rerun_cli", "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert verify.returncode == 0, verify.stderr


def test_recording_holds_maps_and_trajectories(full_entities: dict[str, list[Chunk]]) -> None:
    for name in ("value", "distribution"):
        chunks = full_entities[f"/maps/{name}"]
        assert rows_with(chunks, "Image:buffer"), name
        # The value range travels with the image.
        assert rows_with(chunks, "vmin") and rows_with(chunks, "vmax"), name
        (fmt,) = [r["Image:format"] for r in rows_with(chunks, "Image:format")]
        assert f"width: {GRID[1]}" in fmt and f"height: {GRID[0]}" in fmt
    assert rows_with(full_entities["/maps/demos"], "Points2D:positions")
    for e in range(len(LENGTHS)):
        assert rows_with(full_entities[f"/episodes/{e}/phase/path"], "LineStrips2D:strips")
    assert rows_with(full_entities["/summary"], "TextDocument:text")
    assert rows_with(full_entities["/maps/legend"], "TextDocument:text")


def test_recording_steps_per_episode(full_entities: dict[str, list[Chunk]]) -> None:
    for e, t in enumerate(LENGTHS):
        base = f"/episodes/{e}"
        assert steps(full_entities[f"{base}/frame"], "EncodedImage:blob") == list(range(t + 1))
        for label in ("x1", "x2"):
            assert steps(full_entities[f"{base}/state/{label}"], "Scalars:scalars") == list(
                range(t + 1)
            )
        assert steps(full_entities[f"{base}/action/0"], "Scalars:scalars") == list(range(t))
        assert steps(full_entities[f"{base}/reward"], "Scalars:scalars") == list(range(t))
        assert steps(full_entities[f"{base}/phase/state"], "Points2D:positions") == list(
            range(t + 1)
        )
        media = [
            r["EncodedImage:media_type"]
            for r in rows_with(full_entities[f"{base}/frame"], "EncodedImage:media_type")
        ]
        assert media and all("jpeg" in m for m in media)  # frames are JPEG-compressed


def test_recording_values_match_data(
    full_recording: tuple[EvalData, Path], full_entities: dict[str, list[Chunk]]
) -> None:
    data, _ = full_recording
    ep = data.episodes[1]
    rows = rows_with(full_entities["/episodes/1/state/x2"], "Scalars:scalars")
    got = {int(r["step"]): float(r["Scalars:scalars"].strip("[]")) for r in rows}
    assert got == pytest.approx(dict(enumerate(ep.observations[:, 1])))
    # The current state in the phase plane sits at the map's pixel coordinates.
    assert data.maps is not None
    rows = rows_with(full_entities["/episodes/1/phase/state"], "Points2D:positions")
    first = next(r for r in rows if r["step"] == "0")
    xy = [float(x) for x in re.findall(r"-?\d+\.?\d*(?:e-?\d+)?", first["Points2D:positions"])]
    assert xy == pytest.approx(viz.to_pixels(ep.observations[:1], data.maps)[0], rel=1e-5)


def test_recording_history_on_update_timeline(full_entities: dict[str, list[Chunk]]) -> None:
    for key in ("j_hat", "k"):
        rows = rows_with(full_entities[f"/training/{key}"], "Scalars:scalars")
        assert sorted(int(r["update"]) for r in rows) == [0, 1, 2]
        # The history is not an episode: it must not sit on the step timeline.
        assert all("step" not in r for r in rows)


def test_recording_has_blueprint(full_entities: dict[str, list[Chunk]]) -> None:
    assert "/viewport" in full_entities
    assert any(e.startswith("/view/") for e in full_entities)


def test_recording_without_maps_or_frames(tmp_path: Path) -> None:
    data = synthetic_eval(maps=False, frames=False, history=False)
    path = viz.write_recording(tmp_path / "sub" / "bare.rrd", data)
    entities = by_entity(read_rrd(path))
    assert not any(e.startswith("/maps") for e in entities)
    assert not any(e.endswith("/frame") for e in entities)
    assert not any(e.startswith("/training") for e in entities)
    for e, t in enumerate(LENGTHS):
        assert steps(entities[f"/episodes/{e}/reward"], "Scalars:scalars") == list(range(t))
        assert rows_with(entities[f"/episodes/{e}/phase/path"], "LineStrips2D:strips")


def test_recording_without_episodes(tmp_path: Path) -> None:
    data = replace(synthetic_eval(), episodes=[], phase_paths=[])
    entities = by_entity(read_rrd(viz.write_recording(tmp_path / "maps_only.rrd", data)))
    assert "/maps/value" in entities
    assert not any(e.startswith("/episodes") for e in entities)


def test_pixel_mapping_puts_v_upward() -> None:
    data = synthetic_eval()
    maps = data.maps
    assert maps is not None
    nv, nu = GRID
    corners = np.array([[maps.u[0], maps.v[0]], [maps.u[-1], maps.v[-1]]])
    # Lowest v is the bottom row (largest y), highest v the top row; pixel centres at +0.5.
    assert viz.to_pixels(corners, maps) == pytest.approx(
        np.array([[0.5, nv - 0.5], [nu - 0.5, 0.5]])
    )
    img = viz.colourise(maps.value, "viridis")
    assert img.shape == (nv, nu, 3) and img.dtype == np.uint8
    # value = u + v: brightest (viridis: yellow, largest R+G) top-right, darkest bottom-left.
    brightness = img[..., :2].astype(int).sum(axis=-1)
    assert brightness[0, -1] == brightness.max() and brightness[-1, 0] == brightness.min()


def test_colourise_greys_out_non_finite() -> None:
    grid = np.array([[0.0, np.nan], [1.0, 2.0]])
    img = viz.colourise(grid, "viridis")
    assert viz.value_range(grid) == (0.0, 2.0)
    assert (img[1, 1] == 128).all()  # grid[0, 1] lands in the bottom row after the flip


def _assert_png(path: Path) -> None:
    assert path.is_file(), path
    assert path.stat().st_size > 1000, path
    assert path.read_bytes()[:8] == PNG_MAGIC, path


def test_pngs(tmp_path: Path) -> None:
    written = plots.write_pngs(tmp_path / "png", synthetic_eval())
    names = sorted(p.name for p in written)
    assert names == ["phase_trajectories.png", "state_distribution.png", "value_map.png"]
    for p in written:
        _assert_png(p)


def test_pngs_without_maps(tmp_path: Path) -> None:
    written = plots.write_pngs(tmp_path, synthetic_eval(maps=False))
    assert [p.name for p in written] == ["phase_trajectories.png"]
    _assert_png(written[0])


def test_pngs_without_anything(tmp_path: Path) -> None:
    data = replace(synthetic_eval(maps=False), episodes=[], phase_paths=[])
    assert plots.write_pngs(tmp_path, data) == []
