"""One Rerun recording (.rrd) of an evaluation: frames, phase plane with NOPG's maps, time series.

Everything Rerun lives here; ``rerun`` is imported inside the functions so that the rest of the
package (and ``nopg --help``) never pays for it.

Layout of the recording (entity paths):

* ``maps/value``, ``maps/distribution``: V̂ and μ̂ as colour-mapped RGB images (v upward), each
  with its value range as ``AnyValues``; ``maps/demos``: demonstration states; ``maps/legend``:
  ranges, colour maps and axes as text.
* ``episodes/{e}/frame``: env frames; ``episodes/{e}/phase/path``: the whole state trajectory,
  ``episodes/{e}/phase/state``: the current state; ``episodes/{e}/state/{label}``,
  ``episodes/{e}/action/{i}``, ``episodes/{e}/reward``: scalars — all on the ``step`` timeline.
* ``training/{key}``: the training history on the ``update`` timeline; ``summary``: text.

The phase plane is one 2-D space: with maps, its coordinates are the maps' pixel coordinates,
so trajectories and demonstrations lie on the images; without maps, they are (u, -v) so that v
still grows upward in Rerun's y-down 2-D views.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nopg_cli.errors import NopgError, first_line
from nopg_cli.files import atomic_target

if TYPE_CHECKING:
    # Only for annotations: importing evaluate would pull in torch for nothing.
    import rerun as rr
    import rerun.blueprint as rrb

    from nopg_cli.evaluate import Episode, EvalData, PhaseMaps

APP_ID = "nopg_eval"
STEP = "step"
UPDATE = "update"
VALUE_CMAP = "viridis"
DISTRIBUTION_CMAP = "magma"

# One colour per episode (tab10), so an episode has the same colour in every view.
_EPISODE_COLOURS = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]


def episode_colour(e: int) -> tuple[int, int, int]:
    """The episode's colour, cycling through ten."""
    return _EPISODE_COLOURS[e % len(_EPISODE_COLOURS)]


def value_range(values: np.ndarray) -> tuple[float, float]:
    """(min, max) over the finite entries; (0, 1) when none are finite."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return 0.0, 1.0
    return float(finite.min()), float(finite.max())


def colourise(values: np.ndarray, cmap: str) -> np.ndarray:
    """(nv, nu) grid with v ascending → (nv, nu, 3) uint8 image with v growing upward.

    Row 0 of an image is drawn at the top, so the grid is flipped; non-finite cells are grey.
    """
    from matplotlib import colormaps

    lo, hi = value_range(values)
    span = hi - lo if hi > lo else 1.0
    scaled = np.clip((np.nan_to_num(values, nan=lo) - lo) / span, 0.0, 1.0)
    rgb = (colormaps[cmap](scaled)[..., :3] * 255).round().astype(np.uint8)
    rgb[~np.isfinite(values)] = 128
    return np.ascontiguousarray(rgb[::-1])


def _axis_to_pixel(x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Plane coordinate → pixel coordinate along one axis of an evenly spaced, ascending grid.

    Pixel i covers [i, i + 1] in Rerun, so the grid point ``grid[i]`` sits at i + 0.5; points
    outside the grid extrapolate linearly instead of being clamped onto its edge.
    """
    n = len(grid)
    if n < 2 or grid[-1] == grid[0]:
        return np.full(np.shape(x), n / 2.0)
    return 0.5 + (x - grid[0]) / (grid[-1] - grid[0]) * (n - 1)


def to_pixels(points: np.ndarray, maps: PhaseMaps) -> np.ndarray:
    """(n, 2) phase-plane points (u, v) → (n, 2) pixel coordinates (x, y) of the map images."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    x = _axis_to_pixel(pts[:, 0], maps.u)
    # The image is flipped (v upward), so the pixel row counts down from the top: n - 1 - iv.
    y = len(maps.v) - _axis_to_pixel(pts[:, 1], maps.v)
    return np.stack([x, y], axis=1)


def to_plane(points: np.ndarray, maps: PhaseMaps | None) -> np.ndarray:
    """Phase-plane points in the recording's 2-D phase space (see the module docstring)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if maps is not None:
        return to_pixels(pts, maps)
    return pts * np.array([1.0, -1.0])


def _path_part(name: str) -> str:
    """A label as one entity-path part (escaped, so '/' or spaces in labels stay harmless)."""
    import rerun as rr

    return str(rr.escape_entity_path_part(name))


def _state_label(labels: tuple[str, ...], i: int) -> str:
    return labels[i] if i < len(labels) else f"s{i}"


def _log_series_style(rec: rr.RecordingStream, path: str, name: str, colour: Any) -> None:
    """Static line style of one time series, so the legend shows the label, not the path."""
    import rerun as rr

    rec.log(path, rr.SeriesLines(names=name, colors=colour), static=True)


def log_maps(rec: rr.RecordingStream, maps: PhaseMaps) -> None:
    """V̂ and μ̂ as colour-mapped images, their ranges, the demonstrations and a legend."""
    import rerun as rr

    lines = [
        "# Phase-plane maps",
        "",
        f"Horizontal: **{maps.labels[0]}** in [{maps.u[0]:.4g}, {maps.u[-1]:.4g}], "
        f"vertical (upward): **{maps.labels[1]}** in [{maps.v[0]:.4g}, {maps.v[-1]:.4g}]; "
        "other state dimensions held at 0.",
        "",
    ]
    for name, grid, cmap, title in (
        ("value", maps.value, VALUE_CMAP, "value V̂(s)"),
        ("distribution", maps.distribution, DISTRIBUTION_CMAP, "state distribution μ̂(s)"),
    ):
        lo, hi = value_range(grid)
        rec.log(f"maps/{name}", rr.Image(colourise(grid, cmap), draw_order=0.0), static=True)
        rec.log(f"maps/{name}", rr.AnyValues(vmin=lo, vmax=hi, colormap=cmap), static=True)
        lines.append(f"- {title}: colour map `{cmap}`, from {lo:.6g} (dark) to {hi:.6g} (bright)")
    if len(maps.demo_points):
        rec.log(
            "maps/demos",
            rr.Points2D(
                to_pixels(maps.demo_points, maps),
                radii=rr.Radius.ui_points(2.5),
                colors=(255, 255, 255),
                draw_order=10.0,
            ),
            static=True,
        )
        lines.append(f"- white dots: the {len(maps.demo_points)} demonstration states")
    rec.log(
        "maps/legend", rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True
    )


def log_episode(
    rec: rr.RecordingStream,
    e: int,
    ep: Episode,
    path: np.ndarray | None,
    maps: PhaseMaps | None,
    labels: tuple[str, ...],
) -> None:
    """One episode on the ``step`` timeline: frames, phase-plane path and state, time series.

    Long because each Rerun entity is logged where its data are at hand, in the order the
    viewer's panels show them."""
    import rerun as rr

    base = f"episodes/{e}"
    colour = episode_colour(e)
    obs = np.asarray(ep.observations, dtype=np.float64).reshape(len(ep.observations), -1)
    actions = np.asarray(ep.actions, dtype=np.float64).reshape(len(ep.actions), -1)
    state_paths = [
        f"{base}/state/{_path_part(_state_label(labels, i))}" for i in range(obs.shape[1])
    ]
    action_paths = [f"{base}/action/{i}" for i in range(actions.shape[1])]
    for i, p in enumerate(state_paths):
        _log_series_style(rec, p, _state_label(labels, i), None)
    for i, p in enumerate(action_paths):
        _log_series_style(rec, p, f"action[{i}]" if len(action_paths) > 1 else "action", None)
    _log_series_style(rec, f"{base}/reward", "reward", colour)

    plane: np.ndarray | None = None
    if path is not None and len(path):
        plane = to_plane(path, maps)
        rec.log(
            f"{base}/phase/path",
            rr.LineStrips2D(
                [plane],
                colors=colour,
                radii=rr.Radius.ui_points(1.5),
                labels=f"episode {e}",
                draw_order=20.0,
            ),
            static=True,
        )

    # Observations (and usually frames) have T + 1 entries, actions and rewards T: step t shows
    # the state s_t and the action a_t taken in it, with the reward it earned.
    steps = max(len(obs), len(ep.frames), len(ep.rewards))
    for t in range(steps):
        rec.set_time(STEP, sequence=t)
        if t < len(ep.frames):
            # JPEG: raw frames of a 500-step episode would take ~360 MB.
            rec.log(f"{base}/frame", rr.Image(np.asarray(ep.frames[t])).compress(jpeg_quality=85))
        if t < len(obs):
            for i, p in enumerate(state_paths):
                rec.log(p, rr.Scalars(float(obs[t, i])))
        if t < len(actions):
            for i, p in enumerate(action_paths):
                rec.log(p, rr.Scalars(float(actions[t, i])))
        if t < len(ep.rewards):
            rec.log(f"{base}/reward", rr.Scalars(float(ep.rewards[t])))
        if plane is not None and t < len(plane):
            rec.log(
                f"{base}/phase/state",
                rr.Points2D(
                    plane[t : t + 1],
                    colors=colour,
                    radii=rr.Radius.ui_points(5.0),
                    draw_order=30.0,
                ),
            )


def log_history(rec: rr.RecordingStream, history: list[dict[str, float]]) -> None:
    """Every numeric key of each history entry (Ĵ, k, …) as a scalar on the ``update`` timeline."""
    import rerun as rr

    named: set[str] = set()
    for n, entry in enumerate(history):
        rec.set_time(UPDATE, sequence=int(entry.get("update", n)))
        for key, value in entry.items():
            if key == "update" or not isinstance(value, int | float) or not math.isfinite(value):
                continue
            p = f"training/{_path_part(key)}"
            if key not in named:
                _log_series_style(rec, p, key, None)
                named.add(key)
            rec.log(p, rr.Scalars(float(value)))


def summary_markdown(data: EvalData) -> str:
    """The summary numbers as a Markdown table."""
    rows = ["| quantity | value |", "|---|---|"]
    for key, value in data.summary.items():  # the rollout numbers only after rollouts
        shown = f"{value:.6g}" if isinstance(value, float) else ("—" if value is None else value)
        rows.append(f"| {key} | {shown} |")
    return f"# nopg eval: {data.task}\n\n" + "\n".join(rows) + "\n"


def _phase_view(name: str, image: str | None, data: EvalData, episodes: range) -> rrb.Spatial2DView:
    """A 2-D view of one map with the demonstrations and every episode's path on top."""
    import rerun.blueprint as rrb

    contents = [f"+ /episodes/{e}/phase/**" for e in episodes]
    if data.maps is not None and image is not None:
        contents = [f"+ /maps/{image}", "+ /maps/demos", *contents]
    # Origin "/" so that the maps and the episodes' paths, which live in different subtrees
    # but share one untransformed space, land in the same view.
    return rrb.Spatial2DView(origin="/", contents=contents, name=name)


def build_blueprint(data: EvalData) -> rrb.Blueprint:
    """Tabs: the phase plane with both maps and the summary, then one tab per episode."""
    import rerun.blueprint as rrb

    episodes = range(len(data.episodes))
    overview: list[Any] = []
    if data.maps is not None:
        overview += [
            _phase_view("value V̂", "value", data, episodes),
            _phase_view("state distribution μ̂", "distribution", data, episodes),
        ]
    elif any(len(p) for p in data.phase_paths):
        overview.append(_phase_view("phase plane", None, data, episodes))
    side: list[Any] = [rrb.TextDocumentView(origin="/summary", name="summary")]
    if data.maps is not None:
        side.append(rrb.TextDocumentView(origin="/maps/legend", name="maps"))
    overview.append(rrb.Vertical(*side))
    tabs: list[Any] = [rrb.Horizontal(*overview, name="overview")]
    if data.history:
        # A time series plots against the time panel's timeline, and the history lives on
        # ``update``, not ``step``: the tab's name says which timeline to pick.
        tabs.append(rrb.TimeSeriesView(origin="/training", name="training (timeline: update)"))
    for e, ep in enumerate(data.episodes):
        series = rrb.Vertical(
            rrb.TimeSeriesView(origin=f"/episodes/{e}/state", name="state"),
            rrb.TimeSeriesView(origin=f"/episodes/{e}/action", name="action"),
            rrb.TimeSeriesView(origin=f"/episodes/{e}/reward", name="reward"),
        )
        parts: list[Any] = [series]
        if ep.frames:
            parts.insert(0, rrb.Spatial2DView(origin=f"/episodes/{e}/frame", name="frames"))
        tabs.append(rrb.Horizontal(*parts, name=f"episode {e}"))
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0),
        rrb.TimePanel(timeline=STEP if data.episodes else UPDATE),
        collapse_panels=False,
    )


def write_recording(path: Path, data: EvalData) -> Path:
    """Write ``data`` as one Rerun recording to ``path`` (.rrd) and return the path.

    A dedicated ``RecordingStream`` (not the global one) so that calling this twice, or from a
    process that logs elsewhere, never mixes recordings.
    """
    path = Path(path)
    # Streamed to a side name and renamed when complete: an interrupt or a full disk never
    # leaves a truncated recording (which `rerun rrd verify` would accept) under ``path``.
    with atomic_target(path, hold_signals=False) as partial:
        try:
            _stream(partial, path.stem, data)
        except RuntimeError as e:  # rerun's file writer: a full disk, an I/O error
            first = first_line(e)
            if not any(w in first.lower() for w in ("write", "writer", "os error")):
                raise  # not the file: a bug, which keeps its traceback
            raise NopgError(f"could not write the recording ({first[:100]})", path) from None
    return path


def _stream(target: Path, name: str, data: EvalData) -> None:
    import rerun as rr

    # A fresh recording id on each call: two evaluations opened side by side stay apart.
    rec = rr.RecordingStream(APP_ID)
    rec.save(target)
    rec.send_recording_name(f"{data.task}: {name}")
    rec.send_blueprint(build_blueprint(data))
    rec.log(
        "summary", rr.TextDocument(summary_markdown(data), media_type="text/markdown"), static=True
    )
    if data.maps is not None:
        log_maps(rec, data.maps)
    for e, ep in enumerate(data.episodes):
        phase = data.phase_paths[e] if e < len(data.phase_paths) else None
        log_episode(rec, e, ep, phase, data.maps, data.state_labels)
        # set_time sticks to the stream: without a reset, everything logged after this episode
        # (the training history) would also carry its last step.
        rec.reset_time()
    log_history(rec, data.history)
    rec.reset_time()
    # Block until every message is on disk, then close the file so the footer is written.
    rec.flush()
    rec.disconnect()
