"""PNG images of an evaluation: V̂ and μ̂ on the phase plane, and the rollouts' phase paths.

Matplotlib is imported inside the functions, with the Agg backend, so that nothing needs a
display and the rest of the package never pays for the import.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from nopg_cli.files import atomic_target

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    # Only for annotations: importing evaluate would pull in torch for nothing.
    from nopg_cli.evaluate import EvalData, PhaseMaps

VALUE_CMAP = "viridis"
DISTRIBUTION_CMAP = "magma"
DPI = 120


def _figure() -> tuple[Figure, Axes]:
    """A new figure on the Agg canvas, never registered with pyplot (no global state to leak)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.8), dpi=DPI, layout="constrained")
    return fig, fig.add_subplot()


def _save(fig: Figure, out: Path) -> Path:
    """Write the PNG under a side name and rename it: never a 0-byte or cut image at ``out``."""
    with atomic_target(out) as partial:
        fig.savefig(partial, format="png")
    return out


def _draw_paths(ax: Axes, paths: list[np.ndarray]) -> None:
    """Each episode's phase path, its start marked with × and its end with ○."""
    for e, path in enumerate(paths):
        p = np.asarray(path, dtype=np.float64).reshape(-1, 2)
        if not len(p):
            continue
        colour = f"C{e % 10}"
        # Past a handful of episodes a legend entry each hides the map; label them once.
        label = f"episode {e}" if len(paths) <= 5 else ("rollouts" if e == 0 else None)
        ax.plot(p[:, 0], p[:, 1], color=colour, lw=1.2, label=label)
        ax.plot(*p[0], marker="x", color=colour, ms=8, mew=2, ls="none")
        ax.plot(*p[-1], marker="o", mfc="none", mec=colour, ms=8, mew=2, ls="none")


def _map_png(
    out: Path,
    maps: PhaseMaps,
    grid: np.ndarray,
    title: str,
    cmap: str,
    paths: list[np.ndarray],
) -> Path:
    """One map with its colour bar, the demonstration states and the phase paths on top."""
    fig, ax = _figure()
    finite = grid[np.isfinite(grid)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    # origin="lower" with the extent puts v upward and the pixels' centres on the grid points.
    du = (maps.u[-1] - maps.u[0]) / max(len(maps.u) - 1, 1) / 2
    dv = (maps.v[-1] - maps.v[0]) / max(len(maps.v) - 1, 1) / 2
    extent = (maps.u[0] - du, maps.u[-1] + du, maps.v[0] - dv, maps.v[-1] + dv)
    im = ax.imshow(
        grid,
        origin="lower",
        extent=extent,
        aspect="auto",
        cmap=cmap,
        vmin=lo,
        vmax=hi,
        interpolation="nearest",
    )
    bar = fig.colorbar(im, ax=ax)
    bar.set_label(f"{title}  [{lo:.4g}, {hi:.4g}]")
    if len(maps.demo_points):
        demo = np.asarray(maps.demo_points).reshape(-1, 2)
        ax.scatter(demo[:, 0], demo[:, 1], s=10, c="white", edgecolors="black", lw=0.4)
        ax.plot([], [], "o", mfc="white", mec="black", ms=4, ls="none", label="demonstrations")
    _draw_paths(ax, paths)
    # Keep the map's window: trajectories leaving it should not shrink the image.
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_xlabel(maps.labels[0])
    ax.set_ylabel(maps.labels[1])
    ax.set_title(title)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize="small", framealpha=0.7)
    return _save(fig, out)


def _phase_png(out: Path, data: EvalData) -> Path:
    """All episodes' phase paths on their own (no map), axis labels from the maps if any."""
    fig, ax = _figure()
    _draw_paths(ax, data.phase_paths)
    if data.maps is not None:
        ax.set_xlabel(data.maps.labels[0])
        ax.set_ylabel(data.maps.labels[1])
    elif len(data.state_labels) == 2:
        # Only a 2-D state is its own phase plane; otherwise the labels would name other axes.
        ax.set_xlabel(data.state_labels[0])
        ax.set_ylabel(data.state_labels[1])
    ax.set_title(f"{data.task}: phase trajectories (× start, ○ end)")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="small")
    return _save(fig, out)


def write_pngs(directory: Path, data: EvalData) -> list[Path]:
    """``value_map.png``, ``state_distribution.png`` (with maps) and ``phase_trajectories.png``
    (with phase paths) in ``directory``; returns the files written."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    if data.maps is not None:
        maps = data.maps
        written.append(
            _map_png(
                directory / "value_map.png",
                maps,
                maps.value,
                "value V̂(s)",
                VALUE_CMAP,
                data.phase_paths,
            )
        )
        written.append(
            _map_png(
                directory / "state_distribution.png",
                maps,
                maps.distribution,
                "state distribution μ̂(s)",
                DISTRIBUTION_CMAP,
                data.phase_paths,
            )
        )
    if any(len(p) for p in data.phase_paths):
        written.append(_phase_png(directory / "phase_trajectories.png", data))
    return written
