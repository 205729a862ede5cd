"""Whole fit: the wall time of ``nopg fit`` from a cold process, as a user waits for it.

Each case records its data first (``nopg record``, not timed), then runs ``nopg fit FILE``
with all defaults (500 updates, NOPG-D unless ``--variant``) in a fresh Python process and
splits the wall time into: import (torch, ``nopg_cli.cli`` and the fit's modules: scipy,
gymnasium), preparation (bandwidth CV,
neighbours, widening, support model), start (the initial policy: behaviour clone against a
random start, and k*), updates, after (final evaluation and the trust checks, which fit two
more models) and other (interpreter start, loading the data, saving the policy). The phases
come from the policy file's ``metadata.timing``; import is timed inside the child.

    python -m benchmarks.whole_fit [--quick] [--variant d|s] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import RESULTS, table, write_report

# (task, source, size): size is episodes (script) or transitions (random); goal in s or None.
CASES = (
    ("mountaincar", "script", 2, 10.0),
    ("mountaincar", "script", 4, None),
    ("mountaincar", "script", 10, 20.0),
    ("pendulum", "random", 1_000, None),
    ("pendulum", "random", 10_000, None),
    ("pendulum", "random", 100_000, None),
)
QUICK = (("mountaincar", "script", 2, 10.0), ("pendulum", "random", 1_000, None))
# Issue 12's goal for n = 10⁴: preparation ≤ 10 s.
PREPARE_GOAL = {("pendulum", 10_000): 10.0}

CHILD = """
import json, sys, time
t0 = time.perf_counter()
import torch
from nopg_cli.cli import main
import nopg_cli.fit, nopg_cli.tasks  # what `fit` imports when it runs
t_import = time.perf_counter() - t0
try:
    main(sys.argv[1:])
except SystemExit as e:
    code = e.code
print(json.dumps({"import_s": t_import, "exit": code}))
"""


def record(task: str, source: str, size: int, out: Path) -> None:
    how = ["--episodes", str(size)] if source == "script" else ["--samples", str(size)]
    cmd = [sys.executable, "-m", "nopg_cli", "record", task, "--source", source, *how]
    subprocess.run([*cmd, "--seed", "0", "--out", str(out)], check=True, capture_output=True)


def fit_cold(data: Path, policy: Path, variant: str, iterations: int) -> dict:
    argv = ["fit", str(data), "--out", str(policy), "--force", "--quiet", "--variant", variant]
    argv += ["--iterations", str(iterations)]
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", CHILD, *argv], capture_output=True, text=True, check=True
    )
    wall = time.perf_counter() - t0
    child = json.loads(out.stdout.strip().splitlines()[-1])
    if child["exit"] not in (0, None):
        raise RuntimeError(f"fit failed: {out.stderr}")
    from nopg_cli.policy import load_policy

    meta = load_policy(policy).metadata
    timing = meta.timing
    known = child["import_s"] + sum(timing.values())
    return {"wall_s": wall, **child, **timing, "other_s": wall - known, "n": meta.n}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="two small cases, 20 updates")
    p.add_argument("--variant", choices=("d", "s"), default="d")
    p.add_argument("--iterations", type=int, default=None, help="updates (default 500)")
    p.add_argument("--out", type=Path, default=RESULTS / "whole_fit.md")
    args = p.parse_args(argv)
    iterations = args.iterations or (20 if args.quick else 500)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for task, source, size, goal in QUICK if args.quick else CASES:
            data = Path(tmp) / f"{task}-{size}.npz"
            record(task, source, size, data)
            r = fit_cold(data, Path(tmp) / "p.pt", args.variant, iterations)
            what = f"{size} demos" if source == "script" else f"{size} random transitions"
            prep_goal = PREPARE_GOAL.get((task, size))
            verdicts = []
            if goal is not None:
                verdicts.append(f"wall ≤ {goal:g} s: {'met' if r['wall_s'] <= goal else 'NOT met'}")
            if prep_goal is not None:
                ok = r["prepare_s"] <= prep_goal
                verdicts.append(f"prepare ≤ {prep_goal:g} s: {'met' if ok else 'NOT met'}")
            per_update = 1e3 * r["updates_s"] / max(iterations, 1)
            rows.append(
                [
                    f"{task}, {what}",
                    r["n"],
                    f"{r['wall_s']:.1f}",
                    f"{r['import_s']:.1f}",
                    f"{r['prepare_s']:.1f}",
                    f"{r['start_s']:.1f}",
                    f"{r['updates_s']:.1f} ({per_update:.0f} ms each)",
                    f"{r['after_s']:.1f}",
                    f"{r['other_s']:.1f}",
                    "; ".join(verdicts) or "-",
                ]
            )
            print(" | ".join(map(str, rows[-1])), file=sys.stderr, flush=True)
    body = (
        f"`nopg fit FILE --quiet` (NOPG-{args.variant.upper()}, {iterations} updates, all other "
        "options default) in a fresh process per case, torch's default threads; seconds of wall "
        "time (module docstring: `benchmarks/whole_fit.py`). Data: `nopg record --seed 0`.\n\n"
        + table(
            [
                "data",
                "n",
                "wall s",
                "import s",
                "prepare s",
                "start s",
                "updates s",
                "after s",
                "other s",
                "goal (issue 12)",
            ],
            rows,
        )
    )
    write_report(args.out, "Whole fit: `nopg fit` from a cold process", body)


if __name__ == "__main__":
    main()
