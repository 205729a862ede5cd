"""Trust, a candidate: a bandwidth ensemble whose lowest Ĵ chooses the policy (issue 11).

For each cell of ``benchmarks.trust`` asked for, three fits on the same data, with the
state bandwidths at ``FACTORS`` × cross-validation's (the action and support kernels as
the default fit chooses them; ×1 is the default fit). Every member's policy is then rated
by every member's model, and the ensemble keeps the policy whose *lowest* Ĵ is highest —
a pessimistic choice among models that disagree where the data are thin ("lowest"). A
second rule, the highest *mean* Ĵ over the models ("mean"), was picked after the first
run's outcomes and is tested on cells that run did not hold (``notes/trust_ensemble.md``).
Each member is rolled out too, so the table shows the default (×1), each rule's choice,
and whether any member would have worked (what a perfect chooser could reach).

    python -m benchmarks.trust_ensemble [--quick] [--cases 6,8,3,4] [--seeds N] [--jobs N]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.cells import add_cell_arguments, run_cells
from benchmarks.common import RESULTS, fmt_ci, table, write_report
from benchmarks.trust import CASES, case_demos, label, weight, works

FACTORS = (0.7, 1.0, 1.4)
DEFAULT_CASES = "6,8,3,4"  # the cells where the default fails some seed (results/trust.md)


def run_cell(args: tuple[int, int, int]) -> dict:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    from nopg_cli.evaluate import build_eval_data
    from nopg_cli.fit import FitConfig, Updater, prepare, run_fit
    from nopg_cli.nopg.sparse import choose_k

    index, seed, iterations = args
    case = CASES[index]
    task, demos = case_demos(case, seed)
    base = FitConfig(seed=seed, iterations=iterations)
    ref = prepare(demos, task, base, np.random.default_rng(seed))
    t0 = time.perf_counter()
    cfgs = [replace(base, state_bandwidth=tuple(float(x) for x in ref.h_s * f)) for f in FACTORS]
    fits = [run_fit(demos, task, c, progress=False)[0] for c in cfgs]
    # Every member's model from the same μ₀ draws, so the ratings differ only in the model.
    mu0 = ref.mu0_states.numpy()
    preps = [prepare(demos, task, c, np.random.default_rng(seed), mu0) for c in cfgs]
    rating = np.zeros((len(fits), len(preps)))  # [policy, model]
    for i, pf in enumerate(fits):
        for m, (p, c) in enumerate(zip(preps, cfgs, strict=True)):
            up = Updater(p, pf.net, c)
            first = up.evaluate(up.model.next_nb.k, grad=False, rows=True)
            assert first.rows is not None
            k = min(choose_k(first.rows, c.kl_delta), up.model.next_nb.k)
            rating[i, m] = up.evaluate(k, grad=False).j_hat
    fit_s = time.perf_counter() - t0
    members = []
    for pf in fits:
        data = build_eval_data(pf, task, episodes=task.eval_episodes, seed=0)
        s = data.summary
        metric = s.length_mean if case.task == "mountaincar" else s.return_mean
        assert metric is not None  # rollouts ran
        members.append({"works": works(case.task, data.episodes), "metric": float(metric)})
    return {
        "case": index,
        "seed": seed,
        "rating": rating.tolist(),
        "members": members,
        "fit_s": fit_s,
    }


def chosen(r: dict, rule: str) -> int:
    """The member ``rule`` ("lowest" or "mean") keeps: the highest score of its ratings
    (row: one policy, columns: the models)."""
    rating = np.asarray(r["rating"])
    score = rating.min(axis=1) if rule == "lowest" else rating.mean(axis=1)
    return int(np.argmax(score))


def per_seed(members: list[dict]) -> str:
    return " / ".join(f"{m['metric']:.0f}" for m in members)


def report(rows: list[dict], iterations: int) -> str:
    own = FACTORS.index(1.0)
    out = [
        f"{len({r['seed'] for r in rows})} seeds per cell, {iterations} updates, NOPG-D, "
        f"`FitConfig` defaults but the state bandwidths, × {', '.join(map(str, FACTORS))} "
        "of cross-validation's (×1 is the default fit). 'lowest' keeps the member whose "
        "lowest Ĵ over the three models is highest, 'mean' the one whose mean Ĵ is (a rule "
        "chosen after the first run: module docstring); 'any member' counts seeds where "
        "some member works (the best a chooser could do). Mean ± 95% t-interval over seeds; "
        "per seed in brackets (steps for mountaincar, return otherwise)."
    ]
    header = [
        "case",
        "default (×1) works",
        "lowest's choice works",
        "mean's choice works",
        "any member works",
        "default (×1)",
        "lowest's choice",
        "mean's choice",
        "members chosen (×; lowest, mean)",
        "3 fits + ratings s",
    ]
    body = []
    for c in dict.fromkeys(r["case"] for r in rows):
        rs = sorted((r for r in rows if r["case"] == c), key=lambda r: r["seed"])
        mine = [r["members"][own] for r in rs]
        low = [r["members"][chosen(r, "lowest")] for r in rs]
        mean = [r["members"][chosen(r, "mean")] for r in rs]
        body.append(
            [
                label(CASES[c]),
                f"{sum(m['works'] for m in mine)}/{len(rs)}",
                f"{sum(m['works'] for m in low)}/{len(rs)}",
                f"{sum(m['works'] for m in mean)}/{len(rs)}",
                f"{sum(any(m['works'] for m in r['members']) for r in rs)}/{len(rs)}",
                f"{fmt_ci([m['metric'] for m in mine])} ({per_seed(mine)})",
                f"{fmt_ci([m['metric'] for m in low])} ({per_seed(low)})",
                f"{fmt_ci([m['metric'] for m in mean])} ({per_seed(mean)})",
                " / ".join(
                    f"{FACTORS[chosen(r, 'lowest')]:g}, {FACTORS[chosen(r, 'mean')]:g}" for r in rs
                ),
                f"{np.mean([r['fit_s'] for r in rs]):.0f}",
            ]
        )
    out.append(table(header, body))
    out.append(
        "Ratings (Ĵ of each member's policy, rows, under each member's model, columns), "
        "per seed:\n\n"
        + "\n".join(
            f"- {label(CASES[r['case']])}, seed {r['seed']}: "
            + "; ".join(
                f"×{FACTORS[i]:g} policy {'works' if m['works'] else 'fails'} "
                f"[{', '.join(f'{v:.1f}' for v in r['rating'][i])}]"
                for i, m in enumerate(r["members"])
            )
            for r in sorted(rows, key=lambda r: (r["case"], r["seed"]))
        )
    )
    return "\n\n".join(out)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="one mountaincar cell, 1 seed, 20 updates")
    p.add_argument("--cases", default=None, help=f"trust's case indices (default {DEFAULT_CASES})")
    p.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default 5; quick 1)")
    p.add_argument("--iterations", type=int, default=None, help="updates (default 500)")
    add_cell_arguments(p)
    p.add_argument("--out", type=Path, default=RESULTS / "trust_ensemble.md")
    args = p.parse_args(argv)
    cases = [int(i) for i in (args.cases or ("3" if args.quick else DEFAULT_CASES)).split(",")]
    seeds = args.seeds or (1 if args.quick else 5)
    iterations = args.iterations or (20 if args.quick else 500)
    cells = [(c, s, iterations) for c in cases for s in range(seeds)]
    cells.sort(key=lambda x: -weight(CASES[x[0]]))
    rows = []
    for r in run_cells(run_cell, cells, args.jobs, args.backend):
        rows.append(r)
        what = f"{r['members']} ratings {np.round(r['rating'], 1).tolist()}, {r['fit_s']:.0f} s"
        print(f"{label(CASES[r['case']])} seed {r['seed']}: {what}", file=sys.stderr, flush=True)
    title = "Trust, a candidate: a bandwidth ensemble's lowest Ĵ"
    write_report(args.out, title, report(rows, iterations), threads=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
