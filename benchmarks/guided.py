"""Guided recording: does recording where the policy leaves its data (``nopg record
--guide``) get to a working controller with fewer episodes or samples than recording more
of the same?

Each cell is one seed of one experiment and one arm, run as the loop a user lives in:
record a small start, then round after round fit (NOPG-D, ``FitConfig`` defaults), run
``nopg eval``'s rollouts, and record one more batch — *guided*: from the start states the
fitted policy's rollouts leave the data at (``nopg_cli.guide``), *unguided*: from the
task's usual starts, *failure starts*: from the usual starts the fitted policy failed from
(``find_gaps``' starts="failure"), *policy drives*: from the usual starts, the fitted
policy acting until its action is unsupported, then the source (``--policy-drives``). The
arms of a seed share the first batch; each arm's extra batches come from the same seeded
random stream.

- mountaincar: 1 scripted demonstration (task noise) to start, +1 per round, up to 6;
  the target is ≤ 150 mean steps over the 20 evaluation episodes, every one at the flag;
- mountaincar-stalls: the issue's stall-prone case — per seed, the data of one cell where
  the trust benchmark's default fit fails (``STALLS``), then +1 demonstration per round
  with that cell's noise, up to +5; the same target;
- cartpole: 500 random samples to start, +500 per round, up to 2 000; the target is all
  5 evaluation episodes balancing 10⁴ steps.

    python -m benchmarks.guided [--quick] [--seeds N] [--jobs N] [--experiments a,b]
        [--arms a,b] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from benchmarks.cells import add_cell_arguments, run_cells
from benchmarks.common import RESULTS, figure, fmt_ci, table, write_report


@dataclass(frozen=True)
class Experiment:
    task: str
    source: str
    first: int  # episodes (script) or samples (random) before the first fit
    step: int  # added per round
    rounds: int  # fits
    unit: str
    # Instead of ``first`` from the seed: per seed, the data of one (``trust.CASES`` index,
    # seed) cell, fitted with that seed, and the extra batches with that case's noise.
    from_trust: tuple[tuple[int, int], ...] = ()


# The trust benchmark's default fits that failed, on 5 and 10 seeds, when these were chosen
# (the exact gradient at 2faaf6a): 4 demos with the task's noise, seed 2 (266 steps, one
# episode short of the flag); noise-free 2 demos, seeds 3, 7 (stalls, 500 steps) and 9 (339,
# 4 of 20 short); noise-free 4 demos, seed 4 (277, short). Today's default fails only on
# (3, 7) (results/trust.md, trust_10seeds.md); the set stays, so sections 23 and 42 compare.
STALLS = ((1, 2), (3, 3), (3, 7), (3, 9), (4, 4))
EXPERIMENTS = {
    "mountaincar": Experiment("mountaincar", "script", 1, 1, 6, "demos"),
    "mountaincar-stalls": Experiment("mountaincar", "script", 0, 1, 6, "extra demos", STALLS),
    "cartpole": Experiment("cartpole", "random", 500, 500, 4, "samples"),
}
QUICK = {"mountaincar": Experiment("mountaincar", "script", 1, 1, 2, "demos")}
# "failure starts": the guide's variant that starts where a failed rollout started
# (``guide.find_gaps``' starts="failure").
ARMS = ("unguided", "guided", "failure starts", "policy drives")
COLOURS = ("tab:grey", "tab:blue", "tab:green", "tab:orange")
MC_TARGET_STEPS = 150.0


def reached(task: str, episodes) -> bool:
    """The experiment's target: mountaincar ≤ 150 mean steps, all at the flag; cartpole
    every episode balancing its 10⁴ steps."""
    if task == "mountaincar":
        steps = float(np.mean([e.length for e in episodes]))
        return all(bool(e.success) for e in episodes) and steps <= MC_TARGET_STEPS
    return all(e.length >= 10_000 for e in episodes)


def batch(task, ex: Experiment, count: int, rng, guide, noise: float):
    from nopg_cli.record import headless

    if ex.source == "script":
        return list(headless.script_episodes(task, count, noise, rng, guide))
    return list(headless.random_episodes(task, count, noise, rng, guide))


def run_cell(args: tuple[str, Experiment, int, str, int]) -> dict:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    from nopg_cli.demos import from_episodes
    from nopg_cli.evaluate import build_eval_data
    from nopg_cli.fit import FitConfig, run_fit
    from nopg_cli.guide import make_guide
    from nopg_cli.record.session import session_metadata
    from nopg_cli.tasks import get_task

    name, ex, seed, arm, iterations = args
    task = get_task(ex.task)
    noise = task.noise_std if ex.source == "script" else 0.0
    fit_seed, first_count = seed, ex.first
    if ex.from_trust:  # the trust cell's own recording (``trust.case_demos``) and fit seed
        from benchmarks.trust import CASES, case_noise

        case, fit_seed = CASES[ex.from_trust[seed][0]], ex.from_trust[seed][1]
        noise = case_noise(case, task)
        first_count = case.size
    meta = session_metadata(task, source=ex.source, action_noise_std=noise, seed=seed, fps=0.0)
    first = batch(task, ex, first_count, np.random.default_rng(fit_seed), None, noise)
    rng = np.random.default_rng([seed, 1])  # the extra batches' stream, the same for each arm
    eps, rounds, t0 = list(first), [], time.perf_counter()
    for r in range(ex.rounds):
        demos = from_episodes(eps, meta)
        cfg = replace(FitConfig(seed=fit_seed), iterations=iterations)
        pf, _ = run_fit(demos, task, cfg, progress=False)
        data = build_eval_data(pf, task, episodes=task.eval_episodes, seed=0)
        rounds.append(
            {
                "size": ex.first + r * ex.step,
                "steps": float(np.mean([e.length for e in data.episodes])),
                "return": float(data.summary.return_mean or 0.0),
                "reached": reached(ex.task, data.episodes),
                "starts": [e.observations[0].tolist() for e in eps[len(first) :]],
            }
        )
        if r + 1 == ex.rounds:
            break
        guide = None
        if arm != "unguided":
            starts = "failure" if arm == "failure starts" else "gap"
            guide = make_guide(pf, task, rollouts=data.episodes, starts=starts)
            guide.drives = arm == "policy drives"
        eps += batch(task, ex, ex.step, rng, guide, noise)
    return {"name": name, "seed": seed, "arm": arm, "rounds": rounds,
            "seconds": time.perf_counter() - t0}  # fmt: skip


def first_reached(rounds: list[dict]) -> int | None:
    return next((r["size"] for r in rounds if r["reached"]), None)


def plot(rows: list[dict], experiments: dict[str, Experiment], path: Path) -> None:
    fig = figure((6.4 * len(experiments), 4.4))
    axes = fig.subplots(1, len(experiments), squeeze=False)[0]
    for ax, (name, ex) in zip(axes, experiments.items(), strict=True):
        for arm, colour in zip(ARMS, COLOURS, strict=True):
            rs = [r for r in rows if r["name"] == name and r["arm"] == arm]
            if not rs:
                continue
            for i, r in enumerate(rs):
                x = [q["size"] for q in r["rounds"]]
                y = [q["steps"] for q in r["rounds"]]
                ax.plot(x, y, color=colour, alpha=0.35, lw=1, label=None)
                if i == 0:
                    ax.plot([], [], color=colour, label=arm)
            mean = np.mean([[q["steps"] for q in r["rounds"]] for r in rs], axis=0)
            ax.plot([q["size"] for q in rs[0]["rounds"]], mean, color=colour, lw=2.5)
        if ex.task == "mountaincar":
            ax.axhline(MC_TARGET_STEPS, color="k", ls=":", lw=1)
        ax.set_xlabel(f"{ex.unit} recorded")
        ax.set_ylabel("mean steps per evaluation episode")
        ax.set_title(f"{name}: thin lines one seed, thick the mean")
        ax.legend()
    fig.savefig(path)


def report(rows: list[dict], experiments: dict[str, Experiment], seeds: int, png: str) -> str:
    out = [
        f"{seeds} seeds per arm, NOPG-D with the fit's defaults, `nopg eval`'s protocol. "
        f"Steps vs data recorded: ![guided]({png})"
    ]
    for name, ex in experiments.items():
        sizes = [ex.first + r * ex.step for r in range(ex.rounds)]
        header = ["arm", *(f"{q} {ex.unit}" for q in sizes), f"{ex.unit} to the target, per seed"]
        body, reach = [], {}
        arms = [a for a in ARMS if any(r["name"] == name and r["arm"] == a for r in rows)]
        heading = f"## {name}\n\n"
        if ex.from_trust:
            heading += (
                "Seed i starts from the trust benchmark's failing cell "
                f"`trust.CASES`[c] with seed s, (c, s) = {', '.join(map(str, ex.from_trust))}"
                " (`STALLS`); '+0' is that cell's own fit.\n\n"
            )
        for arm in arms:
            rs = sorted((r for r in rows if r["name"] == name and r["arm"] == arm),
                        key=lambda r: r["seed"])  # fmt: skip
            cols = list(zip(*[r["rounds"] for r in rs], strict=True))
            reach[arm] = [first_reached(r["rounds"]) for r in rs]
            cells = [
                f"{fmt_ci([q['steps'] for q in col])} steps "
                f"({sum(q['reached'] for q in col)}/{len(col)})"
                for col in cols
            ]
            firsts = " / ".join("never" if v is None else str(v) for v in reach[arm])
            body.append([arm, *cells, firsts])
        out.append(heading + table(header, body))
        inf = ex.first + ex.rounds * ex.step  # "never" counts as one batch beyond the last
        u = [inf if v is None else v for v in reach["unguided"]]
        for arm in arms[1:]:
            g = [inf if v is None else v for v in reach[arm]]
            fewer = sum(a < b for a, b in zip(g, u, strict=True))
            same = sum(a == b for a, b in zip(g, u, strict=True))
            out.append(
                f"{arm}: reached the target with fewer {ex.unit} than unguided in {fewer} of "
                f"{len(g)} seeds, as many in {same}, more in {len(g) - fewer - same} (never "
                f"= {inf})."
            )
    return "\n\n".join(out)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="mountaincar, 2 rounds, 1 seed, 50 updates")
    p.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default 5; quick 1)")
    p.add_argument("--iterations", type=int, default=None, help="updates per fit (default 500)")
    p.add_argument("--experiments", default=None, help=f"comma-separated, from {list(EXPERIMENTS)}")
    p.add_argument("--arms", default=None, help=f"comma-separated, from {list(ARMS)} (all)")
    add_cell_arguments(p)
    p.add_argument("--out", type=Path, default=None, help="report path")
    p.add_argument("--plots", type=Path, default=RESULTS, help="folder for the PNG")
    args = p.parse_args(argv)
    seeds = args.seeds or (1 if args.quick else 5)
    iterations = args.iterations or (50 if args.quick else 500)
    experiments = QUICK if args.quick else dict(EXPERIMENTS)
    if args.experiments:
        experiments = {k: EXPERIMENTS[k] for k in args.experiments.split(",")}
    out = args.out or (RESULTS / "guided.md")
    arms = ARMS if args.arms is None else tuple(a.strip() for a in args.arms.split(","))
    if "unguided" not in arms or set(arms) - set(ARMS):
        p.error(f"--arms: from {list(ARMS)}, unguided among them (the baseline)")
    for n, ex in experiments.items():
        if ex.from_trust and seeds > len(ex.from_trust):
            p.error(f"{n} has {len(ex.from_trust)} start cells, not {seeds} seeds")
    cells = [(n, ex, s, arm, iterations) for n, ex in experiments.items()
             for s in range(seeds) for arm in arms]  # fmt: skip
    cells.sort(key=lambda c: c[0] != "cartpole")  # the long ones first
    rows = []
    for r in run_cells(run_cell, cells, args.jobs, args.backend):
        rows.append(r)
        steps = ", ".join(f"{q['size']}: {q['steps']:.0f}" for q in r["rounds"])
        print(f"{r['name']} seed {r['seed']} {r['arm']}: {steps} ({r['seconds']:.0f} s)",
              file=sys.stderr, flush=True)  # fmt: skip
    args.plots.mkdir(parents=True, exist_ok=True)
    png = args.plots / (out.stem + ".png")
    plot(rows, experiments, png)
    write_report(out, "Guided recording", report(rows, experiments, seeds, png.name), threads=1)
    print(f"wrote {out} and {png}")


if __name__ == "__main__":
    main()
