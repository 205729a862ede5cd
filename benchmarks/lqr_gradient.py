"""Thesis Fig. 5: how well NOPG-D / NOPG-S, DPG and PWIS estimate the LQR policy gradient.

The appendix-B LQR (``nopg_cli.envs.lqr``) with a diagonal linear policy u = diag(k₁, k₂)x.
Per dataset: 100 trajectories × 30 steps of the task's scripted source (a fixed gain per
trajectory, K = K_b + ε𝟙𝟙ᵀ, ε ~ N(0, 1)); the deterministic experiment (NOPG-D, DPG) records
it without action noise, the stochastic one (NOPG-S, PWIS) with N(0, 0.1²) per action
(appendix B's Σ = diag(0.01, 0.01)). K_b is diag(−6, −3), not the appendix' diag(0.7, −0.7),
which is unstable with the printed matrices (see ``tests/test_lqr_gradient.py``); it is the
lqr task's own default (``nopg_cli.tasks.lqr.K_INIT``), so ``nopg record lqr --source
script`` records the same behaviour.

All estimators are evaluated at the same points: the true return's steepest-ascent curve
from ``--start`` until the true gradient is small, resampled at equal arc length. It starts
at diag(−2.5, −1), not at K_b as in Fig. 5: K_b is within 0.5 of the optimum (−6.39, −3.36),
so a path from there would have no length. Each is
compared with the exact gradient (autograd of the closed-form return): cosine similarity and
relative error ‖g − g_true‖ / ‖g_true‖. In addition each estimator follows its own gradient
with Adam from the same start on the first dataset, like the arrow paths of Fig. 5.

The estimators and the truth live in ``benchmarks.lqr_estimators``, the figures in
``benchmarks.lqr_plots``; this module runs them and writes the tables. What the numbers mean
is hand-written in ``benchmarks/notes/lqr_gradient.md``, which RESULTS.md shows beside them.

    python -m benchmarks.lqr_gradient [--quick] [--datasets N] [--points N] [--own-steps N]
        [--start K1,K2] [--stop-grad G] [--threads 1] [--out FILE] [--plots DIR]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import fmt_ci, table, write_report
from benchmarks.lqr_estimators import (
    ARROWS,
    EPISODES,
    ESTIMATORS,
    K_BEHAVIOUR,
    K_ROWS,
    OWN_LR,
    SIGMA,
    Dataset,
    cosine,
    estimators,
    make_dataset,
    optimum,
    own_path,
    relative_error,
    steepest_path,
    true_gradient,
    without_draws,
)
from benchmarks.lqr_plots import plot_contour, plot_curves, plot_own_paths
from nopg_cli.envs.lqr import lqr_return
from nopg_cli.fit import FitConfig

START = (-2.5, -1.0)  # a poor gain far from K_b (‖k − K_b‖ ≈ 4), J = −1.98 vs J* = −0.85
STOP_GRAD = 0.02  # end the path where ‖∇J‖ falls to about its value at K_b (0.018)
FULL_DATASETS, QUICK_DATASETS = 5, 2
FULL_POINTS, QUICK_POINTS = 25, 5
FULL_OWN_STEPS, QUICK_OWN_STEPS = 20, 1


@dataclass
class Results:
    """grads[name]: (D, P, 2) estimates; seconds[name]: per-estimate wall times; truth[v]:
    (P, 2) exact gradients for v = "d" / "s"; ess: (D, P) PWIS effective sample sizes."""

    path: np.ndarray
    truth: dict[str, np.ndarray]
    grads: dict[str, np.ndarray]
    seconds: dict[str, list[float]]
    ess: np.ndarray
    prepare_s: list[float]
    own: dict[str, np.ndarray]
    bandwidths: dict[str, dict[str, np.ndarray]]
    x_max: float  # largest |state| in the deterministic experiment's data


def run(datasets: int, path: np.ndarray, own_steps: int, quick: bool) -> Results:
    """Record and prepare each dataset, then evaluate every estimator at every path point."""
    names = list(ESTIMATORS)
    grads = {n: np.zeros((datasets, len(path), 2)) for n in names}
    seconds: dict[str, list[float]] = {n: [] for n in names}
    ess = np.zeros((datasets, len(path)))
    prepare_s: list[float] = []
    own: dict[str, np.ndarray] = {}
    used: dict[str, list[Dataset]] = {"d": [], "s": []}
    truth = {
        v: np.array([true_gradient(k, SIGMA if v == "s" else 0.0) for k in path]) for v in "ds"
    }
    for d in range(datasets):
        sto = make_dataset(1000 + d, "s")
        # Quick mode feeds the stochastic data to the deterministic estimators too: one
        # bandwidth CV per dataset instead of two keeps the smoke run short.
        det = without_draws(sto) if quick else make_dataset(d, "d")
        prepare_s += [sto.prepare_s] + ([] if quick else [det.prepare_s])
        used["s"].append(sto)
        used["d"].append(det)
        ess_d: list[float] = []
        est = estimators(det, sto, ess_d)
        for p, gains in enumerate(path):
            for name, fn in est.items():
                t0 = time.perf_counter()
                grads[name][d, p] = fn(gains)
                seconds[name].append(time.perf_counter() - t0)
        ess[d] = ess_d[: len(path)]
        if d == 0 and own_steps:
            own = {n: own_path(est[n], path[0], own_steps, OWN_LR) for n in ARROWS}
        cos = {
            n: round(float(cosine(grads[n][d], truth[ESTIMATORS[n][0]]).mean()), 3) for n in names
        }
        print(f"dataset {d}: path-mean cosines {cos}", file=sys.stderr, flush=True)
    x_max = max(float(np.abs(d.demos.observations).max()) for d in used["d"])
    bw = mean_bandwidths(used)
    return Results(path, truth, grads, seconds, ess, prepare_s, own, bw, x_max)


def summary_rows(res: Results) -> tuple[list[list[object]], list[list[object]]]:
    """Cosine and relative-error table rows: mean ± 95% t-interval over datasets."""
    mid, end = len(res.path) // 2, len(res.path) - 1
    cos_rows: list[list[object]] = []
    err_rows: list[list[object]] = []
    for name, (variant, _, thesis) in ESTIMATORS.items():
        cos = cosine(res.grads[name], res.truth[variant][None])  # (D, P)
        err = relative_error(res.grads[name], res.truth[variant][None])
        ms = 1e3 * np.median(res.seconds[name])
        cos_rows.append([name, *(fmt_ci(cos[:, p], 3) for p in (0, mid, end))])
        cos_rows[-1] += [fmt_ci(cos.mean(1), 3), fmt_ci(cos.min(1), 3), thesis]
        err_rows.append([name, *(fmt_ci(err[:, p], 2) for p in (0, mid, end))])
        err_rows[-1] += [fmt_ci(err.mean(1), 2), f"{ms:.1f}"]
    return cos_rows, err_rows


def stats_table(res: Results) -> str:
    """Per estimator, over the whole path: the numbers the hand-written interpretation
    (``benchmarks/notes/lqr_gradient.md``) reads, with the PWIS ESS and the data's reach."""
    rows = []
    for name in ESTIMATORS:
        s = path_stats(res, name)
        rows.append(
            [
                name,
                f"{s['cos']:.2f}",
                f"{s['good']:.0%}",
                f"{s['min']:.2f}",
                f"{s['ratio']:.3g}",
                f"{s['err']:.3g}",
            ]
        )
    header = ["estimator", "path-mean cosine", "points ≥ 0.9", "worst", "median ‖g‖/‖g_true‖"]
    ess = [res.ess[:, p].mean() for p in (0, len(res.path) // 2, len(res.path) - 1)]
    return (
        "**Along the whole path** (all datasets and points):\n\n"
        + table([*header, "path-mean rel. error"], rows)
        + f"\n\nPWIS ESS at start / middle / end: {ess[0]:.1f} / {ess[1]:.1f} / {ess[2]:.1f} "
        f"trajectories of {EPISODES}; largest |x| in the deterministic experiment's data: "
        f"{res.x_max:.0f}."
    )


def path_stats(res: Results, name: str) -> dict[str, float]:
    """Mean over datasets of the path-mean cosine, its worst point over all datasets, the
    share of points with cosine ≥ 0.9, the median length ratio and the path-mean error."""
    truth = res.truth[ESTIMATORS[name][0]][None]
    cos = cosine(res.grads[name], truth)
    ratio = np.linalg.norm(res.grads[name], axis=-1) / np.linalg.norm(truth, axis=-1)
    return {
        "cos": float(cos.mean()),
        "min": float(cos.min()),
        "good": float((cos >= 0.9).mean()),
        "ratio": float(np.median(ratio)),
        "err": float(relative_error(res.grads[name], truth).mean()),
    }


# -- report -------------------------------------------------------------------------------
COS_HEADER = ["estimator", "start", "middle", "end", "path mean", "path min", "thesis (Fig. 5)"]
ERR_HEADER = ["estimator", "start", "middle", "end", "path mean", "‖g‖/‖g_true‖", "ms / estimate"]


def path_rows(res: Results) -> list[list[object]]:
    """Start, middle and end of the path: gains, exact return, ‖∇J‖, distance to K_b."""
    rows: list[list[object]] = []
    for label, p in (("start", 0), ("middle", len(res.path) // 2), ("end", len(res.path) - 1)):
        k = res.path[p]
        rows.append(
            [
                f"{label} ({p})",
                f"({k[0]:.2f}, {k[1]:.2f})",
                f"{lqr_return(np.diag(k)):.4f}",
                f"{np.linalg.norm(res.truth['d'][p]):.3f}",
                f"{np.linalg.norm(k - np.diag(K_BEHAVIOUR)):.2f}",
                f"{res.ess[:, p].mean():.1f}",
            ]
        )
    return rows


def norm_ratio(res: Results, name: str) -> str:
    """Median over datasets and points of ‖g‖ / ‖g_true‖: separates scale from direction."""
    truth = res.truth[ESTIMATORS[name][0]][None]
    ratio = np.linalg.norm(res.grads[name], axis=-1) / np.linalg.norm(truth, axis=-1)
    return f"{np.median(ratio):.3g}"


def report(args, res: Results, plots: dict[str, Path], wall_s: float) -> str:
    """The markdown body: settings, the path, the tables, the figures (no interpretation:
    that is hand-written in ``benchmarks/notes/lqr_gradient.md``)."""
    cos_rows, err_rows = summary_rows(res)
    for row in err_rows:
        row.insert(5, norm_ratio(res, str(row[0])))
    rel = {k: os.path.relpath(p, args.out.parent) for k, p in plots.items()}
    datasets = res.grads["NOPG-D"].shape[0]
    data_note = (
        "Quick mode: one σ = 0.1 dataset per seed feeds every estimator (one bandwidth "
        "CV per dataset)."
        if args.quick
        else "NOPG-D and DPG use a dataset recorded without action noise, NOPG-S and PWIS "
        "one with N(0, 0.1²) per action (different seeds)."
    )
    return (
        f"{datasets} datasets × {EPISODES} trajectories × 30 steps of the `lqr` scripted "
        f"source, K = K_b + ε𝟙𝟙ᵀ (ε ~ N(0, 1) per trajectory) with **K_b = diag(−6, −3)**: "
        "appendix B's diag(0.7, −0.7) is unstable with the matrices as printed (ρ(A + BK) "
        "≈ 1.27, J = −∞), so the lqr task's scripted source uses K_b (`tasks/lqr.py` K_INIT). "
        f"{data_note} Policy u = diag(k₁, k₂)x (NOPG-S, PWIS: + N(0, 0.1²I), appendix B's "
        f"Σ). γ = 0.9; NOPG: FitConfig defaults (bandwidth CV, action widening, "
        f"{FitConfig().candidates} candidates, Z = {FitConfig().mc_policy} draws for NOPG-S, "
        f"fixed along the path) with k = {K_ROWS['d']} (D) / {K_ROWS['s']} (S) entries per "
        f"row as in appendix B; {bandwidth_text(res)}.\n\n"
        "Ground truth: autograd of the closed-form return (the thesis used finite "
        "differences); for the Gaussian policy J adds −σ²(½ tr R + ½γ tr BᵀPB)/(1−γ). "
        "Estimators: **NOPG-D / NOPG-S** ∇Ĵ of Eq. 45 from `nopg_cli.nopg.objective."
        "evaluate`; **DPG** Σ_t γᵗ ∇_aQ̂(s_t, π(s_t)) ∂π/∂θ over the data (the behaviour's "
        "discounted state distribution), Q̂ by LSTD-Q for the target policy — the fixed "
        "point of appendix B's TD training — with all quadratic, linear and constant terms "
        "of (s, a) (can represent Q^π exactly) or with appendix B's own xᵀQ̂x + uᵀR̂u (no s–a cross "
        "terms); **PWIS** G(PO)MDP with per-decision weights w_{0:t} = Π π/β, β the "
        "scripted source's exact density with ε integrated out, prefixes with a clipped "
        "action (±10) weighted 0. Two diagnostic rows run NOPG-D and DPG on the stochastic "
        "experiment's σ = 0.1 data (and NOPG-S's model), to separate data from method.\n\n"
        f"Path: the true return's steepest-ascent curve from k = ({res.path[0, 0]:g}, "
        f"{res.path[0, 1]:g}) until "
        f"‖∇J‖ < {args.stop_grad}, {len(res.path)} points at equal arc length; every "
        "estimator is evaluated at the same points. It does not start at K_b as Fig. 5 "
        f"does: K_b is within {np.linalg.norm(np.diag(K_BEHAVIOUR) - optimum()):.2f} of the "
        "optimum, so a path from there would have no length; this one runs from a poor "
        "gain far from the data's gains to K_b. ESS: effective number of trajectories "
        "behind PWIS (of 100).\n\n"
        + table(["point", "(k₁, k₂)", "J", "‖∇J‖", "‖k − K_b‖", "PWIS ESS"], path_rows(res))
        + "\n\n**Cosine similarity** to the true gradient (mean ± 95% t-interval over "
        "datasets; path mean / min: per dataset over the path, then over datasets):\n\n"
        + table(COS_HEADER, cos_rows)
        + "\n\n**Relative error** ‖g − g_true‖ / ‖g_true‖ (same statistics), the median "
        "norm ratio (1 = right length), and the median wall time of one estimate with "
        f"{args.threads} torch thread(s) (NOPG: the sparse solve and one backward pass; "
        "DPG: the LSTD-Q fit and the gradient; model building excluded):\n\n"
        + table(ERR_HEADER, err_rows)
        + "\n\nNOPG model build (bandwidth CV + neighbourhoods) per dataset: "
        f"{fmt_ci(res.prepare_s)} s. Whole run: {wall_s:.0f} s.\n\n"
        + stats_table(res)
        + f"\n\n![contour]({rel['contour']})\n\n"
        "Isolines of the exact return over the diagonal gains (J/J* − 1 = 0.001 … 30, "
        "log-spaced); black: the evaluation path and the "
        "true gradient's direction, colours: each estimator's direction on dataset 0 (unit "
        "arrows). × K_b, ○ the optimum.\n\n"
        + own_paths_text(res, rel)
        + f"![curves]({rel['curves']})\n\n"
        "Cosine and relative error along the path, mean ± 95% t-interval over datasets.\n"
    )


def own_paths_text(res: Results, rel: dict[str, str]) -> str:
    """The own-paths figure and where each estimator's ascent ended."""
    if "own" not in rel:
        return ""
    ends = ", ".join(
        f"{n} ({p[-1, 0]:.2f}, {p[-1, 1]:.2f}), J = {lqr_return(np.diag(p[-1])):.4f}"
        for n, p in res.own.items()
    )
    return (
        f"![own paths]({rel['own']})\n\n"
        f"Each estimator's own Adam ascent (lr {OWN_LR}, dataset 0) from the start, as "
        f"Fig. 5's arrow trajectories; black: Adam on the true gradient. Ends: {ends}; "
        f"optimum J* = {lqr_return(np.diag(optimum())):.4f}.\n\n"
    )


def mean_bandwidths(used: dict[str, list[Dataset]]) -> dict[str, dict[str, np.ndarray]]:
    """Per experiment ("d" / "s"): h_s (dS,), h_a (dA,) and the action widening (dA,), each
    averaged over datasets, as appendix B reports its bandwidths."""
    return {
        v: {
            "h_s": np.mean([d.prep.h_s for d in data], axis=0),
            "h_a": np.mean([d.prep.h_a for d in data], axis=0),
            "widening": np.mean([d.prep.widening for d in data], axis=0),
        }
        for v, data in used.items()
    }


def bandwidth_text(res: Results) -> str:
    """The mean bandwidths next to appendix B's."""
    thesis = {"d": ("[0.03, 0.05]", "[0.33, 0.27]"), "s": ("[0.008, 0.003]", "[0.02, 0.02]")}
    parts = []
    for v, bw in res.bandwidths.items():
        parts.append(
            f"NOPG-{v.upper()} data: h_ψ = {np.round(bw['h_s'], 3).tolist()}, h_φ = "
            f"{np.round(bw['h_a'], 2).tolist()} (widening ×{bw['widening'].mean():.2f}; "
            f"appendix B: {thesis[v][0]}, {thesis[v][1]})"
        )
    return "bandwidths on average: " + "; ".join(parts)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"{QUICK_DATASETS} datasets, {QUICK_POINTS} path points, {QUICK_OWN_STEPS} own steps",
    )
    p.add_argument("--datasets", type=int, default=None, help=f"default {FULL_DATASETS}")
    p.add_argument("--points", type=int, default=None, help=f"path points (default {FULL_POINTS})")
    p.add_argument("--own-steps", type=int, default=None, help=f"default {FULL_OWN_STEPS}")
    p.add_argument("--start", default=",".join(map(str, START)), help="k1,k2 of the path start")
    p.add_argument("--stop-grad", type=float, default=STOP_GRAD, help="path ends at this ‖∇J‖")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the machine is shared)")
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results/lqr_gradient.md")
    p.add_argument("--plots", type=Path, default=Path(__file__).parent / "results")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    wall = time.perf_counter()
    datasets = args.datasets or (QUICK_DATASETS if args.quick else FULL_DATASETS)
    points = args.points or (QUICK_POINTS if args.quick else FULL_POINTS)
    own_steps = (
        args.own_steps
        if args.own_steps is not None
        else (QUICK_OWN_STEPS if args.quick else FULL_OWN_STEPS)
    )
    start = np.array([float(v) for v in args.start.split(",")])
    path = steepest_path(start, points, args.stop_grad)
    res = run(datasets, path, own_steps, args.quick)
    k_opt = optimum()
    args.plots.mkdir(parents=True, exist_ok=True)
    plots = {
        "contour": plot_contour(args.plots / "lqr_contour.png", res, k_opt),
        "curves": plot_curves(args.plots / "lqr_curves.png", res),
    }
    if res.own:
        plots["own"] = plot_own_paths(args.plots / "lqr_own_paths.png", res, k_opt)
    body = report(args, res, plots, time.perf_counter() - wall)
    write_report(args.out, "LQR gradient quality (thesis Fig. 5)", body, threads=args.threads)


if __name__ == "__main__":
    main()
