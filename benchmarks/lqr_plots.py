"""The LQR gradient benchmark's figures: return isolines with each estimator's direction,
the estimators' own ascent paths, and cosine / error along the path."""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from benchmarks.common import figure, mean_ci
from benchmarks.lqr_estimators import (
    ARROWS,
    ESTIMATORS,
    K_BEHAVIOUR,
    OWN_LR,
    SIGMA,
    cosine,
    own_path,
    relative_error,
    true_gradient,
)
from nopg_cli.envs.lqr import GAMMA, X0, A, B, Q, R, lqr_return

if TYPE_CHECKING:
    from benchmarks.lqr_gradient import Results


def return_grid(k1: np.ndarray, k2: np.ndarray) -> np.ndarray:
    """(len(k2), len(k1)) exact return J(diag(k1, k2)) from x₀; −inf where unstable.

    ``lqr_return`` batched: solves (I − γ Mᵀ⊗Mᵀ) vec P = vec C for all grid points at once.
    """
    K = np.zeros((len(k2), len(k1), 2, 2))
    K[..., 0, 0], K[..., 1, 1] = k1[None, :], k2[:, None]
    M = A + B @ K
    C = Q + np.swapaxes(K, -1, -2) @ R @ K
    Mt = np.swapaxes(M, -1, -2)
    lhs = np.eye(4) - GAMMA * np.einsum("...ij,...kl->...ikjl", Mt, Mt).reshape(*K.shape[:2], 4, 4)
    P = np.linalg.solve(lhs, C.reshape(*K.shape[:2], 4, 1)).reshape(K.shape)
    j = -0.5 * np.einsum("i,...ij,j->...", X0, P, X0)
    stable = np.sqrt(GAMMA) * np.abs(np.linalg.eigvals(M)).max(-1) < 1.0
    return np.where(stable, j, -np.inf)


# Bounds of the diagonal gains with a finite return, ρ(√γ(A + BK)) < 1, per coordinate.
STABLE = (np.array([-22.5, -10.7]), np.array([-1.5, -0.25]))
# The figures draw the five estimators of the experiment; the diagnostics only get curves.


def _contour(ax, points: np.ndarray, k_opt: np.ndarray) -> None:
    """Isolines of the return around the optimum over a window holding points (m, 2), K_b
    and the optimum (2,): levels of J/J* − 1 (≥ 0) on a log scale, as J spans decades."""
    box = np.vstack([points, k_opt, np.diag(K_BEHAVIOUR)])
    lo = np.maximum(box.min(0) - 0.7, STABLE[0])
    hi = np.minimum(box.max(0) + 0.7, STABLE[1])
    k1, k2 = np.linspace(lo[0], hi[0], 90), np.linspace(lo[1], hi[1], 90)
    j = return_grid(k1, k2)
    excess = np.where(np.isfinite(j), j / lqr_return(np.diag(k_opt)) - 1.0, np.nan)
    ax.contour(k1, k2, excess, levels=np.geomspace(1e-3, 30.0, 13), colors="0.6", linewidths=0.8)
    ax.plot(*np.diag(K_BEHAVIOUR), "kx", ms=9, mew=2, label="behaviour K_b")
    ax.plot(*k_opt, "o", mfc="none", mec="r", ms=11, mew=2, label="optimum")
    ax.set_xlabel("k₁")
    ax.set_ylabel("k₂")
    ax.set_xlim(k1[0], k1[-1])
    ax.set_ylim(k2[0], k2[-1])


def plot_contour(path: Path, res: Results, k_opt: np.ndarray) -> Path:
    """Fig. 5 analogue, two panels (deterministic, stochastic): the evaluation path on the
    return's isolines, with each estimator's unit direction (dataset 0) at every point."""
    fig = figure((11.0, 4.8))
    every = max(1, len(res.path) // 10)  # about 10 arrows per estimator stay readable
    at = res.path[::every]
    length = 0.08 * float(np.linalg.norm(np.ptp(res.path, axis=0)) + 1.0)
    for col, (variant, title) in enumerate((("d", "deterministic"), ("s", "stochastic"))):
        ax = fig.add_subplot(1, 2, col + 1)
        _contour(ax, res.path, k_opt)
        ax.plot(*res.path.T, "k.-", lw=0.8, ms=4, label="path (true ascent)")
        named = [("true", res.truth[variant], "k")] + [
            (n, res.grads[n][0], ESTIMATORS[n][1]) for n in ARROWS if ESTIMATORS[n][0] == variant
        ]
        for name, g, colour in named:
            # Equal-length arrows: the lengths differ by orders of magnitude (see the tables).
            g = g[::every]
            u = g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-300)
            ax.quiver(
                *at.T,
                *(length * u).T,
                color=colour,
                angles="xy",
                scale_units="xy",
                scale=1.0,
                width=0.004,
                label=name,
            )
        ax.set_title(f"{title}: gradient directions along the path (dataset 0)", fontsize="medium")
        ax.legend(fontsize="x-small", loc="upper left")
    fig.savefig(path)
    return path


def plot_own_paths(path: Path, res: Results, k_opt: np.ndarray) -> Path:
    """Each estimator's own Adam path from the start (dataset 0), as Fig. 5's arrow paths."""
    fig = figure((11.0, 4.8))
    steps = max(len(p) for p in res.own.values()) - 1
    for col, (variant, title) in enumerate((("d", "deterministic"), ("s", "stochastic"))):
        ax = fig.add_subplot(1, 2, col + 1)
        sigma = SIGMA if variant == "s" else 0.0
        true_own = own_path(partial(true_gradient, sigma=sigma), res.path[0], steps, OWN_LR)
        named = [("true gradient", true_own, "k")] + [
            (n, res.own[n], ESTIMATORS[n][1]) for n in ARROWS if ESTIMATORS[n][0] == variant
        ]
        _contour(ax, np.vstack([p for _, p, _ in named]), k_opt)
        for name, p, colour in named:
            still = np.allclose(p, p[0])  # e.g. PWIS where every weight underflows
            ax.plot(*p.T, ".-", color=colour, lw=1.2, ms=5, label=name + " (stays)" * still)
        ax.plot(*res.path[0], "k+", ms=12, mew=2)
        ax.set_title(
            f"{title}: Adam (lr {OWN_LR}), {steps} steps on each estimate", fontsize="medium"
        )
        ax.legend(fontsize="x-small", loc="upper left")
    fig.savefig(path)
    return path


def plot_curves(path: Path, res: Results) -> Path:
    """Cosine and relative error vs path point, mean ± 95% t-interval over datasets."""
    fig = figure((11.0, 4.8))
    axes = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    x = np.arange(len(res.path))
    for name, (variant, colour, _) in ESTIMATORS.items():
        for ax, metric in zip(axes, (cosine, relative_error), strict=True):
            vals = metric(res.grads[name], res.truth[variant][None])
            stats = [mean_ci(vals[:, p]) for p in x]
            mean = np.array([m for m, _ in stats])
            half = np.nan_to_num(np.array([h for _, h in stats]))
            style = ".-" if name in ARROWS else ".--"  # diagnostics dashed
            ax.plot(x, mean, style, color=colour, label=name)
            ax.fill_between(x, mean - half, mean + half, color=colour, alpha=0.15, lw=0)
    axes[0].set_ylabel("cosine to the true gradient")
    axes[0].set_ylim(-1.05, 1.05)
    axes[1].set_ylabel("‖g − g_true‖ / ‖g_true‖")
    axes[1].set_yscale("log")
    for ax in axes:
        ax.set_xlabel("path point (start → near the optimum)")
        ax.grid(True, alpha=0.3)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=4)
    fig.savefig(path)
    return path
