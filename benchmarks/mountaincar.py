"""Thesis Fig. 11 and Fig. 13: mountain car from a few scripted, suboptimal demonstrations;
steps to the flag of NOPG-D vs the demonstrator and behaviour cloning (BC: the same network
fitted to the demonstrated actions).

For each demo count (1…10) and seed: record that many episodes of the task's scripted
(timid, human-like) demonstrator with the task's action noise (``record mountaincar --source
script``), fit NOPG-D with ``FitConfig`` defaults, then evaluate NOPG-D and BC on the same 20
evaluation start states. An episode that misses the flag counts its 500 steps. Writes a
markdown table, a plot of steps vs demo count (Fig. 11) and the phase-plane trajectories of
one NOPG-D policy over its demonstrations (Fig. 13).

    python -m benchmarks.mountaincar [--quick] [--seeds N] [--demos 1,2,...] [--iterations N]
                                     [--out FILE] [--plots DIR]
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
from benchmarks.common import (
    RESULTS,
    figure,
    fmt_ci,
    git_head,
    mean_ci,
    record,
    table,
    write_report,
)
from nopg_cli.demos import Demos
from nopg_cli.evaluate import Episode, policy_actions, rollout
from nopg_cli.fit import FitConfig, run_fit
from nopg_cli.tasks import get_task
from nopg_cli.tasks.mountaincar import FLAG_X

FULL_DEMOS = tuple(range(1, 11))
QUICK_DEMOS = (1, 2)
EVAL_EPISODES = 20
QUICK_EVAL_EPISODES = 5
QUICK_ITERATIONS = 50
# Fig. 13 shows a policy fitted on 4 demonstrations; the largest count ≤ this is drawn.
PHASE_DEMOS = 4
# What the thesis text says (§5.4; Fig. 11 itself is an image): the human's 10 demos take
# ≈434 steps on average, 8 of 10 reach the flag; NOPG learns "an optimal policy already using
# a minimum of 2 trajectories", where "it is possible to solve the task with nearly 100
# steps"; Fig. 13's two evaluation runs (4 demos) take 79 and 139 steps.
THESIS_HUMAN_STEPS = 434
THESIS_OPTIMAL_STEPS = 100
THESIS_MIN_DEMOS = 2
# A row is marked when NOPG-D is slower than this: the worse of Fig. 13's two runs.
THESIS_SLOWEST_RUN = 139
# A missed run "stalled" if |ẋ| stayed below STALL_SPEED over its last STALL_WINDOW steps: a
# car still pumping swings through several times that speed (the demos reach ≈0.06).
STALL_WINDOW = 100
STALL_SPEED = 0.01


@dataclass
class Run:
    """One (demo count, seed): the summary numbers, and the data Fig. 13 draws."""

    stats: dict[str, float]
    demos: Demos
    evals: list[Episode]


def run_one(episodes: int, seed: int, iterations: int, eval_episodes: int) -> Run:
    """Record ``episodes`` demos, fit NOPG-D and BC on them, evaluate both."""
    task = get_task("mountaincar")
    demos = record(task, "script", seed, noise=task.noise_std, episodes=episodes)
    lengths = np.bincount(demos.episode)
    cfg = replace(FitConfig(seed=seed), iterations=iterations)
    t0 = time.perf_counter()
    pf, _ = run_fit(demos, task, cfg, progress=False)
    fit_s = time.perf_counter() - t0
    evals = rollout(task, policy_actions(pf.net), eval_episodes)
    bc = rollout(task, policy_actions(behaviour_cloning(demos, task, seed)), eval_episodes)
    meta = pf.metadata
    assert meta.k is not None and meta.j_hat is not None and meta.gamma is not None  # fitted
    stats = {
        "n": demos.n,
        "k": meta.k,
        "model_steps": model_steps(float(meta.j_hat), float(meta.gamma)),
        "demo_steps": float(lengths.mean()),
        "demo_success": float(np.mean(demos.terminated[np.cumsum(lengths) - 1])),
        "steps": float(np.mean([e.length for e in evals])),
        "success": float(np.mean([bool(e.success) for e in evals])),
        "stalled": float(np.mean([stalled(e) for e in evals])),
        "bc_steps": float(np.mean([e.length for e in bc])),
        "bc_success": float(np.mean([bool(e.success) for e in bc])),
        "fit_s": fit_s,
    }
    return Run(stats, demos, evals)


def stalled(e: Episode) -> bool:
    """Whether a run missed the flag because the car came to rest, not for lack of time."""
    return not e.success and float(np.abs(e.observations[-STALL_WINDOW:, 1]).max()) < STALL_SPEED


def model_steps(j_hat: float, gamma: float) -> float:
    """The episode length whose discounted −1-per-step return is the model's Ĵ: Ĵ =
    −(1 − γᵀ)/(1 − γ) ⇒ T = log(1 + (1 − γ)Ĵ)/log γ (inf where Ĵ ≤ −1/(1 − γ)). Set
    against the rollouts' steps, it shows how far the model misjudges the fitted policy.
    """
    inner = 1.0 + (1.0 - gamma) * j_hat
    return float(np.log(inner) / np.log(gamma)) if inner > 0 else float("inf")


def demo_paths(demos: Demos) -> list[np.ndarray]:
    """Each demonstration's (T+1, 2) phase path: its states, then its last next state."""
    paths = []
    for i in np.unique(demos.episode):
        sel = demos.episode == i
        obs = demos.observations[sel]
        paths.append(np.vstack([obs, demos.next_observations[sel][-1:]])[:, :2])
    return paths


def pick_trajectories(evals: list[Episode]) -> list[Episode]:
    """Like Fig. 13, one run started right of the valley's floor (x > −0.5) and one left
    of it, the first of each in evaluation order (so not cherry-picked by their length)."""
    right = [e for e in evals if e.observations[0, 0] > -0.5]
    left = [e for e in evals if e.observations[0, 0] <= -0.5]
    return [side[0] for side in (right, left) if side]


def plot_steps(path: Path, counts: list[int], runs: dict[int, list[Run]], title: str) -> Path:
    """Fig. 11 analogue: mean steps (± 95% t-interval over seeds) vs number of demos."""
    fig = figure()
    ax = fig.add_subplot()
    series = (
        ("steps", "NOPG-D", "C0"),
        ("bc_steps", "BC", "C1"),
        ("demo_steps", "demonstrator", "C2"),
    )
    for key, label, colour in series:
        stats = [mean_ci([r.stats[key] for r in runs[c]]) for c in counts]
        mean = np.array([m for m, _ in stats])
        half = np.nan_to_num(np.array([h for _, h in stats]))  # one seed: no band
        ax.plot(counts, mean, "o-", color=colour, label=label)
        # Steps lie in [0, 500]; a 3-seed t-interval of pass-or-fail seeds overshoots both.
        lo, hi = np.clip(mean - half, 0, 500), np.clip(mean + half, 0, 500)
        ax.fill_between(counts, lo, hi, color=colour, alpha=0.2, lw=0)
    ax.axhline(THESIS_HUMAN_STEPS, color="k", ls="--", lw=1, label="thesis human (≈434)")
    ax.axhline(THESIS_OPTIMAL_STEPS, color="k", ls=":", lw=1, label="≈ optimal (100)")
    ax.set_xticks(counts)
    ax.set_ylim(0, 640)  # headroom for the legend above the 500-step ceiling
    ax.set_yticks(range(0, 501, 100))
    ax.set_xlabel("demonstrations (episodes)")
    ax.set_ylabel("steps to the flag (500 = missed)")
    ax.set_title(title, fontsize="medium")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="upper center", ncols=3)
    fig.savefig(path)
    return path


def plot_phase(path: Path, run: Run, title: str) -> Path:
    """Fig. 13 analogue: NOPG-D evaluation runs in the (x, ẋ) plane over the demonstrations."""
    fig = figure()
    ax = fig.add_subplot()
    for i, p in enumerate(demo_paths(run.demos)):
        ax.plot(p[:, 0], p[:, 1], color="0.6", lw=0.7, label="demonstrations" if i == 0 else None)
    for i, e in enumerate(pick_trajectories(run.evals)):
        p, colour = e.observations[:, :2], f"C{i}"
        reached = "" if e.success else ", missed"
        ax.plot(
            p[:, 0],
            p[:, 1],
            color=colour,
            lw=1.6,
            label=f"NOPG-D run {i + 1}: {e.length} steps{reached}",
        )
        ax.plot(*p[0], marker="x", color=colour, ms=9, mew=2, ls="none")
        ax.plot(*p[-1], marker="o", mfc="none", mec=colour, ms=9, mew=2, ls="none")
    # The thesis' caption puts the goal at x = −0.45, a sign slip: the flag is at +0.45.
    ax.axvline(FLAG_X, color="k", ls="--", lw=1, label=f"flag x = {FLAG_X}")
    ax.set_xlim(-1.2, 0.6)
    ax.set_ylim(-0.07, 0.07)
    ax.set_xlabel("position x")
    ax.set_ylabel("velocity ẋ")
    ax.set_title(title, fontsize="medium")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="upper left")
    fig.savefig(path)
    return path


def thesis_nopg(count: int) -> str:
    """What the thesis text says NOPG reaches with ``count`` demos."""
    if count < THESIS_MIN_DEMOS:
        return "—"
    return "optimal (≈100); 79 / 139 (Fig. 13)" if count == 4 else "optimal (≈100)"


def col(runs: list[Run], key: str) -> list[float]:
    """One statistic across seeds."""
    return [r.stats[key] for r in runs]


def mark(count: int, runs: list[Run]) -> str:
    """The benchmarks' below-the-thesis mark ▼ where NOPG-D's mean is slower than the
    thesis' slower Fig. 13 run, saying so when it is not even faster than its demonstrator;
    none where it is as fast or where the thesis says nothing (1 demo)."""
    steps = np.mean(col(runs, "steps"))
    if count < THESIS_MIN_DEMOS or steps <= THESIS_SLOWEST_RUN:
        return ""
    worse = steps >= np.mean(col(runs, "demo_steps"))
    return " ▼ (no faster than the demonstrator)" if worse else " ▼"


def row(count: int, runs: list[Run]) -> list[object]:
    """One table row: means ± 95% t-intervals over seeds, success rates pooled."""

    def pct(key: str) -> str:
        return f"{100 * np.mean(col(runs, key)):.0f}%"

    return [
        count,
        fmt_ci(col(runs, "n"), 0),
        fmt_ci(col(runs, "demo_steps")),
        pct("demo_success"),
        fmt_ci(col(runs, "steps")) + mark(count, runs),
        pct("success"),
        pct("stalled"),
        " / ".join(f"{s:.0f}" for s in col(runs, "steps")),
        # Past the 500-step horizon the number says only "never", not how long.
        " / ".join(f"{s:.0f}" if s <= 500 else ">500" for s in col(runs, "model_steps")),
        thesis_nopg(count),
        fmt_ci(col(runs, "bc_steps")),
        pct("bc_success"),
        "/".join(str(int(k)) for k in sorted(set(col(runs, "k")))),
        fmt_ci(col(runs, "fit_s")),
    ]


HEADER = [
    "demos",
    "transitions",
    "demonstrator steps",
    "demonstrator reached",
    "NOPG-D steps",
    "NOPG-D reached",
    "NOPG-D stalled",
    "NOPG-D per seed",
    "model's Ĵ as steps",
    "thesis NOPG (text)",
    "BC steps",
    "BC reached",
    "k",
    "fit s",
]


def stall_summary(runs: list[Run]) -> str:
    """Where the stalled runs stopped and how hard the policy pushed there, per direction."""
    eps = [e for r in runs for e in r.evals if stalled(e)]
    parts = []
    for name, sign in (("right", 1), ("left", -1)):
        side = [e for e in eps if sign * e.actions[-STALL_WINDOW:].mean() > 0]
        if side:
            x = [float(e.observations[-1, 0]) for e in side]
            a = [float(e.actions[-STALL_WINDOW:].mean()) for e in side]
            parts.append(
                f"{len(side)} pushing {name} at x = {min(x):.2f}…{max(x):.2f}, "
                f"a = {min(a):.2f}…{max(a):.2f}"
            )
    return f"{len(eps)} stalled runs: " + "; ".join(parts) if parts else "no run stalled"


def why(runs: dict[int, list[Run]]) -> str:
    """Why marked rows fall short of the thesis: the columns above, the stalled runs, and one
    check by hand (4 demos, seeds 0–2, ``--iterations 1500`` i.e. Table C5's updates)."""
    marked = [r for c, rs in runs.items() if mark(c, rs) for r in rs]
    return (
        "Why rows are marked: the thesis says NOPG is near-optimal (≈100 steps) from 2 "
        "demonstrations on. Here a seed's policy either improves on its data, by less with "
        "fewer demos (see 'NOPG-D per seed'), or it stalls: holds the car (nearly) still on a "
        "slope of the valley, where gravity balances its steady push (in the marked rows "
        f"{stall_summary(marked)}), a state–action pair the demonstrations never show (the "
        "demonstrator is at rest only at the start and then pumps with ±1). The model, built "
        "from demonstrated transitions that all move on, cannot predict the stop: its Ĵ for "
        "stalling seeds is no worse than for good ones ('model's Ĵ as steps'), so the fit "
        "cannot see the failure, and more updates do not cure it: on 4 demos, 1500 updates "
        "(Table C5) instead of 500 gave 155 / 361 / 432 steps for seeds 0–2 against 149 / 128 "
        "/ 431 (a check by hand on 2026-12-13). Each stalled run counts 500 steps, so one "
        "stalling seed in three moves a row's mean by ≈100–130 and its 3-seed interval past "
        "0…500. Other differences from the thesis: a scripted demonstrator, not its human; "
        "the CLI's cross-validated bandwidths with automatic action widening, not Table C5's "
        "hand-set action factor 50; 3 seeds, not 10. With 1 demo, a seed whose one "
        "demonstration misses the flag gives data with no terminal state, in which every "
        "action costs the same −1 a step: nothing to learn (500 steps)."
    )


def report(
    out: Path,
    seeds: range,
    runs: dict[int, list[Run]],
    plots: tuple[int, Path, Path],
    iterations: int,
    eval_episodes: int,
    provenance: str,
) -> str:
    """The markdown body: settings, the table, what the marks mean, the two figures."""
    phase_count, steps_png, phase_png = plots
    counts = list(runs)
    notes = (
        f"▼: below the thesis, slower than its slower Fig. 13 run ({THESIS_SLOWEST_RUN} "
        "steps). " + why(runs)
        if any(mark(c, runs[c]) for c in counts)
        else ""
    )
    return (
        f"Seeds {seeds.start}..{seeds.stop - 1}; mean ± 95% t-interval over seeds (none with "
        f"one seed) of each seed's mean over {eval_episodes} evaluation episodes, the same "
        "start states x₀ ~ U[−0.6, −0.4] for every policy; 500 = never reached the flag; "
        "'reached' pools all episodes. Demonstrations: the task's scripted timid pumper with "
        "N(0, 0.25) action noise; seed s's k-demo set is the first k episodes of its 10. "
        f"NOPG-D: FitConfig defaults but the seed, {iterations} updates (thesis Table C5: "
        "1500); k: the sparse model's neighbours at the end; model's Ĵ as steps: the episode "
        "length whose discounted return is the fitted model's own Ĵ. BC: the same network, "
        "2000 full-batch Adam steps on the MSE to the demonstrated actions. Thesis (§5.4, "
        f"text): the human's 10 demos take ≈{THESIS_HUMAN_STEPS} steps, 8 of 10 reach the "
        f"flag; Fig. 11 (an image) has 10 runs per point. {provenance}\n\n"
        + table(HEADER, [row(c, runs[c]) for c in counts])
        + (f"\n\n{notes}" if notes else "")
        + "\n\nSteps vs demos (Fig. 11 analogue): mean over seeds, shaded its 95% t-interval "
        "clipped to 0…500; dashed the thesis' human, dotted ≈ optimal."
        + f"\n\n![steps vs demos]({os.path.relpath(steps_png, out.parent)})\n\n"
        f"Phase plane (Fig. 13 analogue): NOPG-D fitted on {phase_count} demos (seed "
        f"{seeds.start}); of its evaluation runs the first that started right of the valley "
        "floor (x₀ > −0.5) and the first that started left of it; × start, ○ end. Thesis "
        "Fig. 13 (4 demos): 79 and 139 steps, one swing back and two.\n\n"
        f"![phase plane]({os.path.relpath(phase_png, out.parent)})\n"
    )


def run_cell(cell: tuple[int, int, int, int]) -> Run:
    """``run_one`` for a (demo count, seed, updates, eval episodes) cell, one torch thread."""
    torch.set_num_threads(1)
    return run_one(*cell)


def collect(
    counts: list[int],
    seeds: range,
    iterations: int,
    eval_episodes: int,
    jobs: int = 1,
    backend: str | None = None,
) -> dict[int, list[Run]]:
    """Every (demo count, seed) run as a cell of ``benchmarks.cells``, logged to stderr."""
    cells = [(c, s, iterations, eval_episodes) for c in counts for s in seeds]
    done = results_by_cell(run_cell, cells, jobs, backend)
    runs: dict[int, list[Run]] = {}
    for count in counts:
        runs[count] = [done[(count, s, iterations, eval_episodes)] for s in seeds]
        stats = [{k: round(v, 2) for k, v in r.stats.items()} for r in runs[count]]
        print(f"{count} demos: {stats}", file=sys.stderr, flush=True)
    return runs


def render(args: argparse.Namespace, runs: dict[int, list[Run]], provenance: str) -> None:
    """Both PNGs and the markdown report; ``provenance`` is a line on how the run went."""
    seeds, iterations, eval_episodes = settings(args)
    plots_dir = args.plots or args.out.parent
    plots_dir.mkdir(parents=True, exist_ok=True)
    setting = f"{len(seeds)} seed(s), {iterations} updates, {eval_episodes} eval episodes"
    phase_count = max((c for c in runs if c <= PHASE_DEMOS), default=min(runs))
    plots = (
        phase_count,
        plot_steps(
            plots_dir / "mountaincar_steps.png", list(runs), runs, f"Mountain car: {setting}"
        ),
        plot_phase(
            plots_dir / "mountaincar_phase.png",
            runs[phase_count][0],
            f"NOPG-D from {phase_count} demos (seed {seeds.start}), {iterations} updates",
        ),
    )
    body = report(args.out, seeds, runs, plots, iterations, eval_episodes, provenance)
    write_report(args.out, "Mountain car from scripted demonstrations (thesis Fig. 11, 13)", body)


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line; the mode's defaults are resolved by ``settings``/``demo_counts``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"demos {QUICK_DEMOS}, one seed, {QUICK_ITERATIONS} updates, "
        f"{QUICK_EVAL_EPISODES} evaluation episodes",
    )
    p.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default 3; quick 1)")
    p.add_argument(
        "--demos", default=None, help="comma-separated demo counts (default 1..10; quick 1,2)"
    )
    p.add_argument(
        "--iterations", type=int, default=None, help="updates (default FitConfig's; quick 50)"
    )
    p.add_argument(
        "--out",
        type=Path,
        default=RESULTS / "mountaincar.md",
        help="the markdown report (default benchmarks/results/mountaincar.md)",
    )
    p.add_argument(
        "--plots",
        type=Path,
        default=None,
        help="directory for mountaincar_*.png (default: that of --out, benchmarks/results)",
    )
    add_cell_arguments(p)
    return p.parse_args(argv)


def settings(args: argparse.Namespace) -> tuple[range, int, int]:
    """(seeds, updates, evaluation episodes) for the chosen mode."""
    seeds = range(args.seeds or (1 if args.quick else 3))
    default = QUICK_ITERATIONS if args.quick else FitConfig().iterations
    iterations = default if args.iterations is None else args.iterations
    return seeds, iterations, QUICK_EVAL_EPISODES if args.quick else EVAL_EPISODES


def demo_counts(args: argparse.Namespace) -> list[int]:
    """The demo counts to run, ascending (the x axis of the plot)."""
    if args.demos:
        return sorted({int(c) for c in args.demos.split(",")})
    return list(QUICK_DEMOS if args.quick else FULL_DEMOS)


def main(argv: list[str] | None = None) -> None:
    args = parse(argv)
    torch.set_num_threads(1)  # the numbers are for one thread; the machine is shared
    start, commit = time.perf_counter(), git_head()
    seeds, iterations, eval_episodes = settings(args)
    runs = collect(demo_counts(args), seeds, iterations, eval_episodes, args.jobs, args.backend)
    # The header's commit is read at the end; nopg_cli may be committed to meanwhile, and the
    # code that ran is the one imported at the start.
    render(
        args,
        runs,
        f"Whole run: {time.perf_counter() - start:.0f} s, {args.jobs} cell(s) at once, "
        f"from commit {commit}.",
    )


if __name__ == "__main__":
    main()
