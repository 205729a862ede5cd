"""Trust: does the fit return a working controller on realistic data, and does it say so
when it does not? Issue 11's cases, NOPG-D with ``FitConfig`` defaults, for each model
setting (``--pessimism 1``, the default, against 0, the thesis' Eq. 34):

- mountaincar, scripted (keyboard-style: −1 / 0 / +1) demonstrations, 2, 4 and 10 of them,
  with the task's action noise and with ``--noise 0``; works = every one of the 20
  evaluation episodes reaches the flag;
- pendulum, random data, 10³ and 10⁴ samples; works = return ≥ −500 from the bottom;
- cart-pole, random data, 10³ and 3·10³ samples; works = all 5 episodes balance 10⁴ steps.

Each cell records its data in process, fits, and runs ``nopg eval``'s own code
(``build_eval_data``), so "flagged" means what a user would see: a ``fit`` warning (data
that cannot rank policies, predicted visits off the data, Ĵ at the worst return) or an
``eval`` warning (J_hat overrates the rollouts; off-data visits; rollouts where the data
are thin). Cells run in a process pool, one torch thread each.

    python -m benchmarks.trust [--quick] [--seeds N] [--jobs N] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from benchmarks.cells import add_cell_arguments, run_cells
from benchmarks.common import RESULTS, fmt_ci, record, table, write_report
from nopg_cli.report import THIN_WARNING


@dataclass(frozen=True)
class Case:
    task: str
    source: str
    size: int  # episodes (script) or samples (random)
    noise: float | None  # None: the task's own


CASES = (
    *(Case("mountaincar", "script", n, None) for n in (2, 4, 10)),
    *(Case("mountaincar", "script", n, 0.0) for n in (2, 4, 10)),
    Case("pendulum", "random", 1000, 0.0),
    Case("pendulum", "random", 10_000, 0.0),
    Case("cartpole", "random", 1000, 0.0),
    Case("cartpole", "random", 3000, 0.0),
)
QUICK_CASES = (Case("mountaincar", "script", 2, None), Case("mountaincar", "script", 2, 0.0))
# name → FitConfig overrides; the first is the CLI's default.
SETTINGS: dict[str, dict] = {
    "default (pessimism 1)": {},
    # The thesis' model and gradient: since the state-adjusted gradient became the default,
    # pessimism 0 alone is no longer Eq. 34's fit.
    "Eq. 34 (pessimism 0)": {"pessimism": 0.0, "gradient": "exact"},
    # The default's action gradient before the state adjustment (``FitConfig.gradient``).
    "exact gradient": {"gradient": "exact"},
    "pessimism 1, rival Eq. 34 fit": {"rival": True},
    "pessimism 1, NOPG-S": {"variant": "s"},
    "pessimism 1, 3 restarts": {"restarts": 3},
    # Measured and not adopted (notes/trust.md): no better than either end.
    "pessimism 0.5": {"pessimism": 0.5},
    # Pendulum's mirror images and model step (run with --cases 6,7; results/
    # trust_pendulum_*.md). The default is "mirror, step 2"; the model step applies to
    # every task, so these are no settings for the cart-pole cells (its step is 20).
    "no mirror, step 1": {"mirror": False, "model_step": 1},
    "mirror, step 1": {"model_step": 1},
    "no mirror, step 2": {"mirror": False, "model_step": 2},
    "mirror, step 3": {"model_step": 3},
    "mirror, step 4": {"model_step": 4},
    # The support kernel with the full action widening (``FitConfig.support_widening``).
    "support widening 1": {"support_widening": 1.0},
    # Mountain car's model step (its task's is 1) and a longer cart-pole horizon, both
    # measured and not adopted (results/trust_mc_model_step.md, trust_cartpole_gamma.md).
    "model step 2": {"model_step": 2},
    "model step 4": {"model_step": 4},
    "gamma 0.999": {"gamma": 0.999},
    # Half the keyboard floor's support kernel on noise-free mountain car (the floor is ¼ of
    # the gap between levels, 0.25 there): results/trust_mc_support_narrow.md.
    "support bandwidth 0.125": {"support_bandwidth": (0.125,)},
    # A wider transition kernel on noise-free keyboard actions, whose widening is ×1 (the
    # support kernel stays the floor): results/trust_mc_action_factor.md, not adopted.
    "action factor 1.5": {"action_factor": (1.5,)},
    "action factor 2": {"action_factor": (2.0,)},
    "action factor 3": {"action_factor": (3.0,)},
    # The pessimistic fit from Eq. 34's start (a random policy) instead of the better-rated
    # of the clone and random: results/trust_cartpole_10seeds.md.
    "random start": {"init": "random"},
}
DEFAULT_SETTINGS = ("default (pessimism 1)", "Eq. 34 (pessimism 0)")


def label(c: Case) -> str:
    what = f"{c.size} demos" if c.source == "script" else f"{c.size} random samples"
    noise = "" if c.noise is None or c.source != "script" else f", noise {c.noise:g}"
    return f"{c.task}, {what}{noise}"


def works(task: str, episodes) -> bool:
    if task == "mountaincar":
        return all(bool(e.success) for e in episodes)
    if task == "pendulum":
        return float(np.mean([e.ret for e in episodes])) >= -500.0
    return all(e.length >= 10_000 for e in episodes)


def case_noise(case: Case, task) -> float:
    """The action noise the case records with: its own, or else the task's."""
    return task.noise_std if case.noise is None else case.noise


def case_demos(case: Case, seed: int):
    """The case's task and the data it records with ``seed`` (in process)."""
    from nopg_cli.tasks import get_task

    task = get_task(case.task)
    noise = case_noise(case, task)
    how = {"episodes": case.size} if case.source == "script" else {"samples": case.size}
    return task, record(task, case.source, seed, noise=noise, **how)


def weight(case: Case) -> int:
    """A cell's rough cost, to start the longest first (the pool's last cell is short)."""
    return case.size * (10 if case.task != "mountaincar" else 1000)


def run_cell(args: tuple[Case, int, str, int]) -> dict:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    from nopg_cli.evaluate import build_eval_data
    from nopg_cli.fit import FitConfig, run_fit

    case, seed, setting, iterations = args
    task, demos = case_demos(case, seed)
    cfg = replace(FitConfig(seed=seed, **SETTINGS[setting]), iterations=iterations)
    t0 = time.perf_counter()
    pf, _ = run_fit(demos, task, cfg, progress=False)
    fit_s = time.perf_counter() - t0
    data = build_eval_data(pf, task, episodes=task.eval_episodes, seed=0)
    s = data.summary
    meta = pf.metadata
    assert meta.j_hat is not None and meta.support is not None  # a fitted policy has both
    assert s.return_mean is not None and s.length_mean is not None
    assert s.discounted_mean is not None
    eval_flags = {
        "overrated": s.overrated_by is not None,
        "failed episodes": s.failed_episodes is not None,
        "off-data visits": float(s.thin_mass or 0.0) > THIN_WARNING,
        # eval prints this one only beside a failure or an overrated Ĵ (``report``).
        "thin rollout states": float(s.rollout_thin or 0.0) > THIN_WARNING
        and (s.overrated_by is not None or s.failed_episodes is not None),
    }
    return {
        "case": case,
        "seed": seed,
        "setting": setting,
        "chosen": meta.selection["chosen"],
        "works": works(case.task, data.episodes),
        "return": s.return_mean,
        "steps": s.length_mean,
        "success": s.success_rate,
        "j_hat": float(meta.j_hat),
        "discounted": s.discounted_mean,
        "off_data": float(meta.support.off_data or 0.0),
        "fit_flag": bool(meta.warnings),
        "eval_flag": any(eval_flags.values()),
        "eval_flags": [k for k, v in eval_flags.items() if v],
        "fit_flags": list(meta.warnings),
        "fit_s": fit_s,
    }


NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


def warning_kind(warning: str) -> str:
    """A ``fit`` warning's kind, to count alike ones together: its first clause with every
    number as N ("the task's start states lie N state bandwidths")."""
    return re.split(r"[:,;(]", NUMBER.sub("N", warning), maxsplit=1)[0].strip()


def flagged(rs: list[dict]) -> str:
    fit = sum(r["fit_flag"] for r in rs)
    anyf = sum(r["fit_flag"] or r["eval_flag"] for r in rs)
    return f"{fit} / {anyf} of {len(rs)}"


def report(rows: list[dict], settings: list[str], seeds: int, iterations: int) -> str:
    out = [
        f"{seeds} seeds per cell, {iterations} updates, NOPG-D, `FitConfig` defaults except "
        "as the setting says (`benchmarks/trust.py` SETTINGS). Mean ± 95% t-interval over "
        "seeds. 'works' counts seeds whose policy "
        "passes the task's success test (module docstring); 'flagged' counts the seeds "
        "whose `fit` (before any rollout) or `fit` or `eval` printed a warning, split by "
        "working and failing policies (honest: every failing one flagged, few working ones). "
        "`eval` warns when an episode fails the task's success test, so for mountaincar and "
        "cart-pole 'any' counts every failing policy by construction; the 'fit' count and "
        "the pendulum rows are the ones that test the model's own honesty."
    ]
    header = [
        "case",
        "setting",
        "works",
        "steps (mc) / return",
        "model's Ĵ",
        "rollouts' discounted return",
        "off-data share (fit)",
        "failing flagged: fit / any",
        "working flagged: fit / any",
        "fit s",
    ]
    body = []
    cases = list(dict.fromkeys(r["case"] for r in rows))
    for c in cases:
        for name in settings:
            rs = [r for r in rows if r["case"] == c and r["setting"] == name]
            if not rs:
                continue
            ok = [r for r in rs if r["works"]]
            bad = [r for r in rs if not r["works"]]
            metric = "steps" if c.task == "mountaincar" else "return"
            per_seed = " / ".join(f"{r[metric]:.0f}" for r in sorted(rs, key=lambda r: r["seed"]))
            body.append(
                [
                    label(c),
                    name,
                    f"{len(ok)}/{len(rs)}",
                    f"{fmt_ci([r[metric] for r in rs])} ({per_seed})",
                    fmt_ci([r["j_hat"] for r in rs]),
                    fmt_ci([r["discounted"] for r in rs]),
                    fmt_ci([r["off_data"] for r in rs], 3),
                    flagged(bad),
                    flagged(ok),
                    f"{np.mean([r['fit_s'] for r in rs]):.0f}",
                ]
            )
    out.append(table(header, body))
    for name in settings:
        rs = [r for r in rows if r["setting"] == name]
        bad = [r for r in rs if not r["works"]]
        ok = [r for r in rs if r["works"]]
        why = Counter(w for r in ok for w in r.get("eval_flags", []))
        why.update(warning_kind(w) for r in ok for w in r.get("fit_flags", []))
        reasons = "; ".join(f"{w} ({c})" for w, c in why.most_common()) or "none"
        out.append(
            f"**{name}**, all cells: {len(ok)}/{len(rs)} work; failing policies flagged "
            f"(by fit / by fit or eval) {flagged(bad)}, working ones {flagged(ok)}. "
            f"What flagged working ones: {reasons}."
        )
    return "\n\n".join(out)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="two mountaincar cells, 1 seed, 50 updates")
    p.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default 5; quick 1)")
    p.add_argument("--iterations", type=int, default=None, help="updates (default 500)")
    add_cell_arguments(p)
    p.add_argument("--cases", default=None, help="comma-separated case indices to run")
    p.add_argument("--out", type=Path, default=None, help="report path")
    p.add_argument(
        "--settings",
        default=";".join(DEFAULT_SETTINGS),
        help=f"names separated by ';' (they hold commas), from: {'; '.join(SETTINGS)}",
    )
    args = p.parse_args(argv)
    seeds = args.seeds or (1 if args.quick else 5)
    iterations = args.iterations or (50 if args.quick else 500)
    cases = QUICK_CASES if args.quick else CASES
    if args.cases:
        cases = tuple(cases[int(i)] for i in args.cases.split(","))
    out = args.out or (RESULTS / "trust.md")
    settings = [x.strip() for x in args.settings.split(";")]
    unknown = [x for x in settings if x not in SETTINGS]
    if unknown:
        p.error(f"unknown settings {unknown}")
    cells = [(c, s, name, iterations) for c in cases for name in settings for s in range(seeds)]
    cells.sort(key=lambda x: -weight(x[0]))
    rows = []
    for r in run_cells(run_cell, cells, args.jobs, args.backend):
        rows.append(r)
        print(
            f"{label(r['case'])} seed {r['seed']} {r['setting']}: works "
            f"{r['works']}, return {r['return']:.1f}, Ĵ {r['j_hat']:.1f}, flagged "
            f"{r['fit_flag'] or r['eval_flag']}, {r['fit_s']:.0f} s",
            file=sys.stderr,
            flush=True,
        )
    rows.sort(key=lambda r: (cases.index(r["case"]), settings.index(r["setting"]), r["seed"]))
    write_report(
        out,
        "Trust: working controllers and honest warnings",
        report(rows, settings, seeds, iterations),
        threads=1,
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
