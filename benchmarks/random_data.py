"""Thesis Figs. 8 and 9: pendulum and cart-pole from random behavioural data, NOPG-D and
NOPG-S vs behaviour cloning (BC: the same network fitted to the random actions, MSE).

For each sample size, method and seed: record ``n`` transitions of the task's random
behaviour policy (``record TASK --source random --samples n``: pendulum starts upright with
torques from a ±2 Gaussian mixture and restarts every 500 steps; cart-pole starts near
upright with voltages uniform in [−5, 5]), fit with ``FitConfig`` defaults (only variant,
seed and, in quick mode, the iterations changed), then roll out the policy's mean action
under the task's evaluation protocol (pendulum: one 500-step episode from the bottom at
rest; cart-pole: 5 episodes of up to 10⁴ steps = 20 s at 500 Hz, the same start states for
every policy). Pendulum reports the return, cart-pole the steps balanced.

    python -m benchmarks.random_data --quick --task pendulum       # CI smoke test, < 60 s
    python -m benchmarks.random_data --quick --task cartpole
    python -m benchmarks.random_data --task cartpole               # full grid, ≈20 min
    python -m benchmarks.random_data --task pendulum
    python -m benchmarks.random_data [--task pendulum|cartpole|all] [--seeds N] [--out FILE]

``--sizes`` and ``--methods`` replace a task's grid (e.g. ``--sizes 3000 --methods s`` to
time one cell); ``--iterations`` overrides the fit's number of updates.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from benchmarks.baselines import behaviour_cloning
from benchmarks.cells import add_cell_arguments, results_by_cell
from benchmarks.common import RESULTS, figure, fmt_ci, mean_ci, record, table, write_report
from nopg_cli.evaluate import policy_actions, rollout
from nopg_cli.fit import FitConfig, run_fit
from nopg_cli.policy import PolicyNet
from nopg_cli.tasks import Task, get_task

METHODS = ("d", "s", "bc")
LABELS = {"d": "NOPG-D", "s": "NOPG-S", "bc": "BC"}
QUICK_SIZES = (100, 300)
QUICK_METHODS = ("d", "bc")
QUICK_ITERATIONS = 50
PENDULUM_SOLVED = -500.0  # thesis §5.2: "a cumulative reward of -500 is considered satisfactory"


@dataclass(frozen=True)
class Sweep:
    """One task's full grid: which sample sizes each method runs, and why some do not.

    ``sizes[m]`` lists the sizes method ``m`` runs; ``skipped`` says, per (method, n) left
    out, why (the measured cost per update on one thread, usually).
    """

    task: str
    sizes: dict[str, tuple[int, ...]]
    skipped: dict[tuple[str, int], str]
    metric: str  # column title of the headline number
    thesis: str  # what the thesis text says about this experiment (its figure has the numbers)
    note: str  # printed under the table when a row is marked below the thesis


ALL_SIZES = (100, 300, 1000, 3000, 10_000)

# The caps come from timing 1 and 51 updates of the larger cells on one thread (2 cores
# shared with other jobs): seconds per update grow with n·k, and k* grows with n. They keep
# each task's full run near 20 minutes for 3 seeds. Numbers are of the fit as of 2026-12,
# before both variants' gradients took their closed form (NOPG-D at n = 10⁴ now takes ≈1
# min per fit on one thread, NOPG-S ≈2.6× less than before per update).
SWEEPS = {
    "pendulum": Sweep(
        task="pendulum",
        sizes={"d": ALL_SIZES, "s": ALL_SIZES, "bc": ALL_SIZES},
        skipped={},
        note="",
        metric="return",
        thesis=(
            "Thesis §5.3 / Fig. 8 (10 runs, 95% CI; values only in the figure): both NOPG "
            "variants 'need less samples (about one order of magnitude) to achieve the same "
            "results as other state-of-the-art algorithms'; 'NOPG-D performs worse than the "
            "stochastic version because during the optimization procedure the policy might "
            "jump to a state-action space location with few samples from where the gradient "
            "is close to zero'. §5.2: a return of −500 'is considered satisfactory'. Thesis "
            "settings (Table C3) differ from ours: 2000 updates, state h-factor (10, 10, 1), "
            "action h-factor 30, N_π^MC = 10; we keep FitConfig defaults."
        ),
    ),
    "cartpole": Sweep(
        task="cartpole",
        sizes={"d": ALL_SIZES, "s": ALL_SIZES, "bc": ALL_SIZES},
        skipped={},
        metric="steps balanced (of 10⁴)",
        thesis=(
            "Thesis §5.3 / Fig. 9 (10 runs, 95% CI; values only in the figure): 'TRPO and "
            "DDPG learn an optimal policy after collecting around 11·10³ samples, while the "
            "offline version of DDPG and PWIS are not able to learn'; 'NOPG shows that it is "
            "capable of learning in a total off-policy setting, using an order of magnitude "
            "less samples', i.e. it balances for the whole 10⁴ steps from about 10³ samples; "
            "Fig. 10's real-system NOPG-S policy was trained on 1500 random samples. Thesis "
            "settings (Table C4) differ from ours: 1500 updates, lr 5·10⁻², action h-factor "
            "20, policy output 5·tanh (±5 V, the data's range) where ours spans ±24 V."
        ),
        # Why rows fall short is written by hand: benchmarks/notes/random_cartpole.md.
        note="",
    ),
}


@dataclass(frozen=True)
class Cell:
    """One (method, n, seed) result: per-episode metric values and the fit's facts."""

    method: str
    n: int
    seed: int
    values: tuple[float, ...]  # per evaluation episode: return (pendulum) or length
    success: tuple[bool, ...]  # pendulum: return ≥ −500; cart-pole: balanced to the end
    discounted: float  # mean over episodes of Σ γᵗ rₜ: what Ĵ predicts
    saturated: float  # share of rollout actions at the action bounds
    fit_s: float
    j_hat: float | None  # the fitted model's own estimate of the discounted return
    k: int | None
    stop_reason: str | None


@dataclass(frozen=True)
class Outcome:
    """What the rollouts of one policy gave (see ``Cell`` for the fields)."""

    values: tuple[float, ...]
    success: tuple[bool, ...]
    discounted: float
    saturated: float


def evaluate(task: Task, net: PolicyNet) -> Outcome:
    """The task's protocol with the policy's mean action."""
    episodes = rollout(task, policy_actions(net), task.eval_episodes, horizon=task.horizon)
    if task.name == "cartpole":
        # Reward is cos θ ≈ 1 while balanced, so the thesis reads the return as steps; the
        # episode length is that count exactly.
        values = tuple(float(e.length) for e in episodes)
        success = tuple(bool(e.success) for e in episodes)
    else:
        values = tuple(e.ret for e in episodes)
        success = tuple(r >= PENDULUM_SOLVED for r in values)
    low, high = task.action_bounds()
    actions = np.concatenate([e.actions for e in episodes])
    # A policy pinned at a bound has usually left the data's actions for the model's
    # extrapolation; 1% of the range counts as "at" it.
    margin = 0.01 * (high - low)
    at_bound = (actions <= low + margin) | (actions >= high - margin)
    return Outcome(
        values=values,
        success=success,
        discounted=float(np.mean([e.discounted(task.gamma) for e in episodes])),
        saturated=float(at_bound.mean()),
    )


def run_cell(task: Task, method: str, n: int, seed: int, iterations: int | None) -> Cell:
    """Record n random transitions (data seed = seed), fit one method, evaluate it."""
    demos = record(task, "random", seed, samples=n)
    t0 = time.perf_counter()
    k = stop = j_hat = None
    if method == "bc":
        net = behaviour_cloning(demos, task, seed)
    else:
        cfg = FitConfig(variant=method, seed=seed)
        if iterations is not None:
            cfg = replace(cfg, iterations=iterations)
        pf, state = run_fit(demos, task, cfg, progress=False)
        assert pf.metadata.k is not None and pf.metadata.j_hat is not None  # a fit sets both
        net, k, stop = pf.net, int(pf.metadata.k), state.stop_reason
        j_hat = float(pf.metadata.j_hat)
    fit_s = time.perf_counter() - t0
    out = evaluate(task, net)
    return Cell(
        method=method,
        n=n,
        seed=seed,
        values=out.values,
        success=out.success,
        discounted=out.discounted,
        saturated=out.saturated,
        fit_s=fit_s,
        j_hat=j_hat,
        k=k,
        stop_reason=stop,
    )


def run_job(job: tuple) -> Cell:
    """``run_cell`` for a (task name, method, n, seed, iterations) job of ``run_cells``, on
    one torch thread."""
    name, method, n, seed, iterations = job
    torch.set_num_threads(1)
    return run_cell(get_task(name), method, n, seed, iterations)


def per_seed(cells: list[Cell]) -> np.ndarray:
    """(seeds,) the mean metric over each seed's evaluation episodes: CIs are over seeds."""
    return np.array([np.mean(c.values) for c in cells])


def thesis_mark(sweep: Sweep, method: str, n: int, cells: list[Cell]) -> str:
    """Where the thesis text makes a claim a row can miss, "below" with its claim; else "".

    Only cart-pole NOPG from n ≥ 10³ has one (balances all 10⁴ steps). The pendulum's
    claims are relative to other algorithms and live in the figure, so no row is marked.
    """
    if sweep.task != "cartpole" or method == "bc" or n < 1000:
        return ""
    return "" if all(all(c.success) for c in cells) else "▼ below (thesis: 10⁴ from ~10³)"


def rows_for(sweep: Sweep, results: dict[tuple[str, int], list[Cell]]) -> list[list[object]]:
    """Markdown rows, one per (method, n) that ran, grouped by method."""
    digits = 1 if sweep.task == "pendulum" else 0
    rows = []
    for (method, n), cells in sorted(
        results.items(), key=lambda kv: (METHODS.index(kv[0][0]), kv[0][1])
    ):
        seed_means = per_seed(cells)
        flags = [s for c in cells for s in c.success]
        ks = sorted({c.k for c in cells if c.k is not None})
        j_hats = [c.j_hat for c in cells if c.j_hat is not None]
        rows.append(
            [
                LABELS[method],
                n,
                fmt_ci(seed_means, digits),
                f"{seed_means.min():.{digits}f} / {seed_means.max():.{digits}f}",
                f"{sum(flags)}/{len(flags)}",
                fmt_ci(j_hats) if j_hats else "–",
                fmt_ci([c.discounted for c in cells]),
                f"{100 * np.mean([c.saturated for c in cells]):.0f}%",
                fmt_ci([c.fit_s for c in cells]),
                "/".join(map(str, ks)) or "–",
                thesis_mark(sweep, method, n, cells),
            ]
        )
    return rows


def skipped_lines(sweep: Sweep, sizes: dict[str, tuple[int, ...]]) -> list[str]:
    """One line per cell of the 10²…10⁴ grid that this run left out, with the reason."""
    lines = []
    for method in METHODS:
        for n in ALL_SIZES:
            if n in sizes.get(method, ()):
                continue
            why = sweep.skipped.get((method, n), "not asked for in this run")
            lines.append(f"- {LABELS[method]} at n = {n}: {why}.")
    return lines


Curves = dict[str, list[tuple[int, float, float]]]


def curves(results: dict[tuple[str, int], list[Cell]]) -> Curves:
    """Per method, (n, mean, 95% half-width) over seeds, by ascending n (nan: one seed)."""
    out: Curves = {}
    for method, n in sorted(results, key=lambda mn: mn[1]):
        out.setdefault(method, []).append((n, *mean_ci(per_seed(results[method, n]))))
    return out


def plot(sweep: Sweep, stats: Curves, out: Path) -> Path:
    """The metric vs n (log x) per method, mean over seeds with its 95% t-band.

    With 3 seeds a t-band is wide (t = 4.3) and runs past what the metric can be; it is
    clipped to the metric's range (return ≤ 0, 0 ≤ steps ≤ 10⁴) so the axis stays readable.
    """
    low, high = (None, 0.0) if sweep.task == "pendulum" else (0.0, 10_000.0)
    fig = figure((6.4, 4.4))
    ax = fig.add_subplot()
    for i, method in enumerate(METHODS):
        if method not in stats:
            continue
        ns, mean, half = (np.array(c) for c in zip(*stats[method], strict=True))
        half = np.nan_to_num(half)  # one seed: no band
        ax.plot(ns, mean, marker="o", color=f"C{i}", label=LABELS[method])
        band = np.clip(mean - half, low, high), np.clip(mean + half, low, high)
        ax.fill_between(ns, *band, color=f"C{i}", alpha=0.2, lw=0)
    if sweep.task == "pendulum":
        ax.axhline(PENDULUM_SOLVED, color="grey", ls="--", lw=1, label="thesis: satisfactory")
    else:
        ax.axhline(10_000, color="grey", ls="--", lw=1, label="whole episode (10⁴)")
    ax.set_xscale("log")
    ax.set_xlabel("random transitions n")
    ax.set_ylabel(sweep.metric)
    ax.set_title(f"{sweep.task} from random data: mean, 95% CI (clipped)")
    ax.legend()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out


def run_task(args: argparse.Namespace, name: str) -> None:
    """Sweep one task's grid, then write its table and plot."""
    sweep = SWEEPS[name]
    task = get_task(name)
    seeds = range(args.seeds or (1 if args.quick else 3))
    iterations = args.iterations or (QUICK_ITERATIONS if args.quick else None)
    methods = tuple(args.methods.split(",")) if args.methods else None
    sizes = {
        m: tuple(args.sizes) if args.sizes else (QUICK_SIZES if args.quick else sweep.sizes[m])
        for m in (methods or (QUICK_METHODS if args.quick else METHODS))
    }
    out = args.out or RESULTS / f"random_{name}.md"
    results: dict[tuple[str, int], list[Cell]] = {}
    t_task = time.perf_counter()
    jobs = [(name, m, n, s, iterations) for m, ns in sizes.items() for n in ns for s in seeds]
    done = results_by_cell(run_job, jobs, args.jobs, args.backend)
    for method, ns in sizes.items():
        for n in ns:
            cells = [done[(name, method, n, s, iterations)] for s in seeds]
            results[method, n] = cells
            print(
                f"{name} {LABELS[method]} n={n}: {[round(float(v), 1) for v in per_seed(cells)]}"
                f" fit s {[round(c.fit_s, 1) for c in cells]}",
                file=sys.stderr,
            )
    total_s = time.perf_counter() - t_task
    png = plot(sweep, curves(results), args.plots / f"random_{name}.png")
    header = [
        "method",
        "n",
        f"{sweep.metric} (mean ± 95% CI)",
        "min / max",
        "solved",
        "Ĵ (model)",
        "discounted return",
        "at bound",
        "fit s",
        "k",
        "vs thesis",
    ]
    solved = (
        "episodes with return ≥ −500 (the thesis' 'satisfactory')"
        if name == "pendulum"
        else "episodes that balanced all 10⁴ steps"
    )
    episodes = (
        "one 500-step episode from the bottom at rest (deterministic)"
        if name == "pendulum"
        else f"{task.eval_episodes} episodes of up to 10⁴ steps, the same start states for all"
    )
    skipped = skipped_lines(sweep, sizes)
    rows = rows_for(sweep, results)
    marked = any(row[-1] for row in rows)
    stops = [
        f"- {LABELS[c.method]} n = {c.n} seed {c.seed}: {c.stop_reason}."
        for cells in results.values()
        for c in cells
        if c.stop_reason
    ]
    parts = [
        f"Seeds {seeds.start}..{seeds.stop - 1} (data and fit seed alike); "
        f"{iterations or FitConfig().iterations} updates, otherwise FitConfig defaults; "
        f"BC: the same network, 2000 full-batch Adam steps on the MSE to the random "
        f"actions. Evaluation: the policy's mean action, {episodes}; the headline number "
        f"is each seed's mean over its episodes, then mean ± 95% t-interval over seeds. "
        f"'solved' counts {solved}. 'fit s' is wall time of one fit on one torch thread "
        f"(including bandwidth CV and neighbour search for NOPG), {args.jobs} cell(s) at once "
        f"on {os.cpu_count()} cores. 'Ĵ (model)' is the fitted model's estimate of the "
        f"discounted return (γ = {task.gamma}) from μ₀, 'discounted return' the rollouts' "
        f"actual one, 'at bound' the share of rollout actions within 1% of the task's "
        f"action bounds. Whole run: {total_s / 60:.1f} min.",
        table(header, rows),
        sweep.note if marked else "",
        "Fits that stopped early (the last finite policy was kept):\n\n" + "\n".join(stops)
        if stops
        else "No fit stopped early.",
        f"![{name}]({os.path.relpath(png, out.parent)})",
        sweep.thesis,
        "Cells of the 10²…10⁴ grid not run:\n\n" + "\n".join(skipped)
        if skipped
        else "Every cell of the grid ran.",
    ]
    body = "\n\n".join(part for part in parts if part)
    figure = 8 if name == "pendulum" else 9
    title = f"{name.capitalize()} from random behavioural data (thesis Fig. {figure})"
    write_report(out, title, body, threads=1)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", choices=("pendulum", "cartpole", "all"), default="all")
    p.add_argument(
        "--quick", action="store_true", help=f"n={QUICK_SIZES}, 1 seed, NOPG-D + BC, 50 updates"
    )
    p.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default 3; quick 1)")
    p.add_argument("--sizes", type=int, nargs="+", default=None, help="replace the grid's sizes")
    p.add_argument("--methods", default=None, help="comma-separated subset of d,s,bc")
    p.add_argument("--iterations", type=int, default=None, help="fit updates (default: FitConfig)")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="report, one task only (default: benchmarks/results/random_<task>.md)",
    )
    p.add_argument("--plots", type=Path, default=RESULTS, help="PNGs: random_<task>.png")
    add_cell_arguments(p)
    args = p.parse_args(argv)
    if args.methods and not set(args.methods.split(",")) <= set(METHODS):
        p.error(f"--methods takes a subset of {','.join(METHODS)}")
    if args.out and args.task == "all":
        p.error("--out names one report: give --task pendulum or cartpole")
    # One thread: the machine's cores are shared, and fit times are reported per thread.
    torch.set_num_threads(1)
    for name in ("cartpole", "pendulum") if args.task == "all" else (args.task,):
        run_task(args, name)


if __name__ == "__main__":
    main()
