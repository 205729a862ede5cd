"""The guided recorder's phase-plane panel, as an RGB array (pygame only blits it).

Red: where the policy acts without support (u of ``nopg_cli.guide``); blue: the model's
predicted visitation μ̂ (Eq. 44); grey dots: the demonstrations, those recorded in this
session included; green: the policy's rollouts; a yellow ring: the proposed start.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nopg_cli.guide import Guide, support_grid
from nopg_cli.tasks import Task

PANEL_SIZE = 320
MAX_DOTS = 3000  # demonstration states drawn (a random subset beyond)


@dataclass
class Panel:
    """A drawn panel: ``image`` (size, size, 3) uint8 and the plane's axes, for ``pixel``."""

    image: np.ndarray
    u_range: tuple[float, float]
    v_range: tuple[float, float]

    def pixel(self, points: np.ndarray) -> np.ndarray:
        """(m, 2) phase-plane points → (m, 2) integer (column, row) pixels, v upwards."""
        size = self.image.shape[0]
        (u0, u1), (v0, v1) = self.u_range, self.v_range
        col = (np.asarray(points)[:, 0] - u0) / (u1 - u0) * (size - 1)
        row = (v1 - np.asarray(points)[:, 1]) / (v1 - v0) * (size - 1)
        return np.clip(np.stack([col, row], axis=1).round(), 0, size - 1).astype(int)


def _resize(grid: np.ndarray, size: int) -> np.ndarray:
    """Nearest-neighbour upsampling of a (g, g) grid to (size, size), v flipped upwards."""
    g = grid.shape[0]
    idx = np.minimum((np.arange(size) * g) // size, g - 1)
    return grid[::-1][idx][:, idx]


def _dots(img: np.ndarray, px: np.ndarray, colour, radius: int = 0) -> None:
    for dr in range(-radius, radius + 1):
        for dc in range(-radius, radius + 1):
            r = np.clip(px[:, 1] + dr, 0, img.shape[0] - 1)
            c = np.clip(px[:, 0] + dc, 0, img.shape[1] - 1)
            img[r, c] = colour


def _ring(img: np.ndarray, centre: np.ndarray, radius: int, colour) -> None:
    angles = np.linspace(0, 2 * np.pi, 8 * radius, endpoint=False)
    for rr in (radius, radius + 1):
        pts = centre[None, :] + rr * np.stack([np.cos(angles), np.sin(angles)], 1)
        _dots(img, np.clip(pts.round().astype(int), 0, img.shape[0] - 1), colour)


def draw_panel(
    guide: Guide,
    task: Task,
    visitation: np.ndarray | None = None,
    start: np.ndarray | None = None,
    size: int = PANEL_SIZE,
    grid: int = 48,
) -> Panel | None:
    """The panel for ``guide`` now; ``visitation`` (grid, grid) μ̂ on the same plane grid
    (``evaluate.phase_maps``), ``start`` (dS,) the proposed start. None without a plane."""
    plane = task.phase_plane
    made = support_grid(guide.model, task, grid)
    if plane is None or made is None:
        return None
    u, v, u_map = made
    img = np.full((size, size, 3), 24, dtype=np.float64)
    img[..., 0] += 200.0 * _resize(u_map, size)
    if visitation is not None and np.ptp(visitation) > 0:
        mu = np.sqrt(np.clip(visitation, 0, None) / max(float(visitation.max()), 1e-300))
        img[..., 2] += 220.0 * _resize(mu, size)
    panel = Panel(np.clip(img, 0, 255).astype(np.uint8), (u[0], u[-1]), (v[0], v[-1]))
    states = guide.model.states
    if len(states) > MAX_DOTS:
        states = states[np.random.default_rng(0).choice(len(states), MAX_DOTS, replace=False)]
    _dots(panel.image, panel.pixel(plane.from_obs(states)), (170, 170, 170))
    for path in guide.paths:
        _dots(panel.image, panel.pixel(plane.from_obs(path)), (60, 220, 90))
    if start is not None:
        centre = panel.pixel(plane.from_obs(np.asarray(start)[None, :]))[0]
        _ring(panel.image, centre, 7, (255, 220, 60))
    return panel
