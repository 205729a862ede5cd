"""Thesis Table 1: pendulum swing-up from uniform-grid data, with the CLI's default fit.

For each grid size and seed: record one transition per grid point (``record pendulum
--source grid``, no action noise), fit NOPG-D and NOPG-S with ``FitConfig`` defaults (only
variant, seed and, in quick mode, the iterations changed) and behaviour cloning (the same
network fitted to the grid's actions), then one 500-step rollout from the bottom at rest
(NOPG-S: its mean action). Reports the return's mean and 95% t-interval over seeds next to
the thesis' numbers (10 trials there), and a plot of return against grid size. Each
(method, grid, seed) is a cell of ``benchmarks.cells``: ``--jobs`` at once in a process pool,
or on Ray (``--backend ray``, ``$RAY_ADDRESS``), with the same results.

    python -m benchmarks.pendulum_grid [--quick] [--variants d,s] [--seeds N] [--jobs J]
        [--backend pool|ray] [--out FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from benchmarks.baselines import behaviour_cloning
from benchmarks.cells import add_cell_arguments, results_by_cell
from benchmarks.common import RESULTS, figure, fmt_ci, mean_ci, record, table, write_report
from nopg_cli.evaluate import policy_actions, rollout
from nopg_cli.fit import FitConfig, run_fit
from nopg_cli.tasks import get_task

FULL_GRIDS = ((10, 10, 2), (15, 15, 2), (20, 20, 2), (25, 25, 2), (30, 30, 2), (40, 40, 2))
QUICK_GRIDS = ((10, 10, 2),)
THESIS = {  # Table 1: NOPG-D, NOPG-S (mean ± 95% CI over 10 trials)
    "d": {200: -3794.9, 450: -576.3, 800: -572.3, 1250: -567.9, 1800: -472.0, 3200: -415.4},
    "s": {200: -3788.5, 450: -594.1, 800: -572.8, 1250: -564.2, 1800: -457.9, 3200: -428.0},
}
QUICK_ITERATIONS = 50


def run_one(shape: tuple[int, ...], variant: str, seed: int, iterations: int | None):
    """(return of the 500-step rollout, fit wall seconds, k) for one grid, method and seed;
    ``variant`` "d", "s" or "bc"."""
    task = get_task("pendulum")
    demos = record(task, "grid", seed, shape=shape)
    t0 = time.perf_counter()
    if variant == "bc":
        net, k = behaviour_cloning(demos, task, seed), 0
    else:
        cfg = FitConfig(variant=variant, seed=seed)
        if iterations is not None:
            cfg = replace(cfg, iterations=iterations)
        pf, _ = run_fit(demos, task, cfg, progress=False)
        net, k = pf.net, pf.metadata.k or 0
    fit_s = time.perf_counter() - t0
    (episode,) = rollout(task, policy_actions(net), 1)
    return episode.ret, fit_s, k


def run_cell(cell: tuple) -> tuple[float, float, int]:
    """``run_one`` for a (shape, variant, seed, iterations, torch threads) cell."""
    shape, variant, seed, iterations, threads = cell
    torch.set_num_threads(threads)
    return run_one(shape, variant, seed, iterations)


def plot(results: dict[str, dict[int, list[float]]], path: Path) -> None:
    """Return (mean ± 95% CI over seeds) against grid size per method, thesis dashed."""
    fig = figure((6.4, 4.2))
    ax = fig.add_subplot()
    for method, by_n in results.items():
        ns = sorted(by_n)
        stats = [mean_ci(by_n[n]) for n in ns]
        mean = np.array([m for m, _ in stats])
        half = np.nan_to_num(np.array([h for _, h in stats]))
        label = "behaviour cloning" if method == "bc" else f"NOPG-{method.upper()} (ours)"
        (line,) = ax.plot(ns, mean, "o-", label=label)
        ax.fill_between(ns, mean - half, mean + half, color=line.get_color(), alpha=0.2)
        if method in THESIS:
            tn = sorted(THESIS[method])
            ax.plot(tn, [THESIS[method][n] for n in tn], "--", color=line.get_color(), alpha=0.7,
                    label=f"NOPG-{method.upper()} (thesis)")  # fmt: skip
    ax.set_xlabel("samples (uniform grid)")
    ax.set_ylabel("500-step return from the bottom")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Pendulum from grid data (thesis Table 1)")
    fig.savefig(path)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="10x10x2 only, 1 seed, 50 updates")
    p.add_argument("--variants", default="d,s,bc", help="comma-separated: d, s, bc")
    p.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default 5; quick 1)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per cell (default 1)")
    add_cell_arguments(p)
    p.add_argument("--out", type=Path, default=RESULTS / "pendulum_grid.md")
    p.add_argument("--plots", type=Path, default=None, help="PNG folder (default: --out's)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    seeds = range(args.seeds or (1 if args.quick else 5))
    iterations = QUICK_ITERATIONS if args.quick else None
    grids = QUICK_GRIDS if args.quick else FULL_GRIDS
    variants = args.variants.split(",")
    cells = [(g, v, s, iterations, args.threads) for v in variants for g in grids for s in seeds]
    done = results_by_cell(run_cell, cells, args.jobs, args.backend)
    rows: list[list[object]] = []
    results: dict[str, dict[int, list[float]]] = {}
    for variant in variants:
        results[variant] = {}
        for shape in grids:
            returns, fit_s, ks = zip(
                *(done[(shape, variant, s, iterations, args.threads)] for s in seeds), strict=True
            )
            n = int(np.prod(shape))
            results[variant][n] = list(returns)
            print(f"{variant} {shape}: returns {[round(r, 1) for r in returns]}", file=sys.stderr)
            thesis = THESIS.get(variant, {}).get(n)
            mean = float(np.mean(returns))
            mark = "" if thesis is None or mean >= thesis else " ▼"
            rows.append(
                [
                    "behaviour cloning" if variant == "bc" else f"NOPG-{variant.upper()}",
                    "x".join(map(str, shape)),
                    n,
                    fmt_ci(returns) + mark,
                    f"{min(returns):.1f} / {max(returns):.1f}",
                    "n/a" if thesis is None else thesis,
                    fmt_ci(fit_s),
                    "—" if variant == "bc" else "/".join(map(str, sorted(set(ks)))),
                ]
            )
    header = ["method", "grid", "n", "return (mean ± 95% CI)", "min / max", "thesis", "fit s", "k"]
    plots = args.plots or args.out.parent
    plots.mkdir(parents=True, exist_ok=True)
    png = plots / ("pendulum_grid_quick.png" if args.quick else "pendulum_grid.png")
    plot(results, png)
    body = (
        f"Seeds {seeds.start}..{seeds.stop - 1}, "
        f"{iterations or FitConfig().iterations} updates, otherwise FitConfig defaults; "
        "return of one 500-step rollout from the bottom at rest (Pendulum-v1 reward; NOPG-S "
        "acts with its mean). Behaviour cloning: the same network, MSE on the grid's actions "
        "(2000 full-batch Adam steps). ▼: mean below the thesis' (10 trials there). Fit time "
        f"includes bandwidth CV and neighbour search, {args.threads} torch thread(s) per cell, "
        f"{args.jobs} cell(s) at once.\n\n"
        + table(header, rows)
        + f"\n\n![return against grid size]({png.name})\n"
    )
    write_report(args.out, "Pendulum from grid data (thesis Table 1)", body, threads=args.threads)


if __name__ == "__main__":
    main()
