"""Per-update time and peak memory of NOPG against the number of samples n (3-D states).

Data: n transitions of the thesis' random pendulum behaviour policy (``record random``).
Each n runs in a fresh subprocess, so its peak resident set size (``ru_maxrss``) is its own.
Timed separately: the one-time preparation (bandwidth CV, KD-tree neighbours, action
widening, model) and the policy update of the fit loop (policy draws, ``evaluate`` with the
sparse Bellman solves, backward pass, Adam step). The update time is the *mean* over 30
updates after 2 warm-up ones, so it carries its share of the preconditioner rebuilds (every
10 updates) as a whole fit does; the median is shown too. "solver ms" is the Bellman solve's
part of an update (mean, from ``Evaluation.solve``), "iterations" BiCGSTAB's per solve (the
larger of q's and μ's, mean; 0 for the LU) and "solver" the method ``SolverConfig`` "auto"
used.

    python -m benchmarks.speed [--quick] [--threads T] [--out benchmarks/results/speed.md]
    python -m benchmarks.speed --variant s --sizes 1000 3000 10000 --out .../speed_s.md
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS, figure, record, table, write_report

FULL_N = (1_000, 3_000, 4_000, 10_000, 30_000, 100_000)  # 4000: issue 12 asks ≤ 20 ms
QUICK_N = (1_000, 10_000)
COLUMNS = (  # (header, key of measure()'s result, format)
    ("n", "n", "{}"),
    ("k", "k", "{}"),
    ("prepare s", "prepare_s", "{:.2f}"),
    ("kernels", "dtype", "{}"),
    ("update ms (mean)", "update_ms", "{:.1f}"),
    ("update ms (median)", "update_median_ms", "{:.1f}"),
    ("solver ms", "solver_ms", "{:.1f}"),
    ("iterations", "iterations", "{:.1f}"),
    ("solver", "solver", "{}"),
    ("RSS before prepare MB", "base_rss_mb", "{:.0f}"),
    ("peak RSS MB", "peak_rss_mb", "{:.0f}"),
)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def measure(
    n: int,
    updates: int,
    threads: int | None,
    variant: str = "d",
    warmup: int = 2,
    seed: int = 0,
    pessimism: float = 1.0,
    solver: str = "auto",
    gradient: str | None = None,
) -> dict[str, Any]:
    """Time ``prepare`` and ``updates`` fit-loop updates on n random pendulum transitions."""
    import numpy as np
    import torch

    if threads:
        torch.set_num_threads(threads)

    from nopg_cli.fit import FitConfig, Updater, prepare
    from nopg_cli.nopg.sparse import choose_k
    from nopg_cli.policy import make_policy
    from nopg_cli.tasks import get_task

    task = get_task("pendulum")
    demos = record(task, "random", seed, samples=n)
    base_rss = peak_rss_mb()
    # One-step transitions without mirror images: the model holds n transitions, so the
    # table is update time against model size (``whole_fit`` times the default fit).
    cfg = FitConfig(
        seed=seed, variant=variant, pessimism=pessimism, solver=solver, mirror=False,
        model_step=1, gradient=gradient,
    )  # fmt: skip
    t0 = time.perf_counter()
    prep = prepare(demos, task, cfg, np.random.default_rng(seed))
    prepare_s = time.perf_counter() - t0

    net = make_policy(variant, demos.observations, prep.action_low, prep.action_high, seed)
    up = Updater(prep, net, cfg)  # the fit loop's own state and steps
    first = up.evaluate(up.model.next_nb.k, grad=False, rows=True)
    assert first.rows is not None
    k = choose_k(first.rows, cfg.kl_delta)
    update_ms, solver_ms = [], []
    iterations: list[int] = []
    methods: set[str] = set()
    for i in range(warmup + updates):
        t = time.perf_counter()
        ev = up.evaluate(k)
        up.backward(ev)
        up.step(ev)
        if i >= warmup:
            assert ev.solve is not None
            update_ms.append(1e3 * (time.perf_counter() - t))
            solver_ms.append(1e3 * ev.solve.seconds)
            iterations.append(ev.solve.iterations)
            methods.add(ev.solve.method)
    return {
        "n": demos.n,
        "k": k,
        "candidates": up.model.next_nb.k,
        "dtype": str(up.dtype).removeprefix("torch."),
        "prepare_s": prepare_s,
        "update_ms": float(np.mean(update_ms)),
        "update_median_ms": float(np.median(update_ms)),
        "solver_ms": float(np.mean(solver_ms)),
        "iterations": float(np.mean(iterations)) if iterations else 0.0,
        "solver": "+".join(sorted(methods)),
        "base_rss_mb": base_rss,
        "peak_rss_mb": peak_rss_mb(),
        "threads": torch.get_num_threads(),
    }


def plot(measured: list[dict[str, Any]], path: Path, label: str) -> None:
    """Mean update time and peak memory against n (log-log), the issue's targets dotted."""
    n = [r["n"] for r in measured]
    fig = figure((9, 3.6))
    ax1, ax2 = fig.subplots(1, 2)
    ax1.loglog(n, [r["update_ms"] for r in measured], "o-", label="update (mean)")
    ax1.loglog(n, [r["solver_ms"] for r in measured], "s--", label="of which solver")
    ax1.loglog([1e4, 1e5], [50, 1000], "k:", marker="x", label="targets")
    ax1.set_xlabel("transitions n")
    ax1.set_ylabel("ms per policy update")
    ax1.legend(fontsize=8)
    ax2.semilogx(n, [r["peak_rss_mb"] / 1024 for r in measured], "o-", label="peak RSS")
    ax2.axhline(4, color="k", ls=":", label="target (10⁵)")
    ax2.set_xlabel("transitions n")
    ax2.set_ylabel("GB")
    ax2.legend(fontsize=8)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3, which="both")
    fig.suptitle(f"{label} on random pendulum data (3-D states)")
    fig.savefig(path)


def run_child(
    n: int,
    updates: int,
    threads: int | None,
    variant: str,
    pessimism: float = 1.0,
    gradient: str | None = None,
) -> dict[str, Any]:
    """``measure(n)`` in a fresh interpreter, so that ``ru_maxrss`` is that n's alone."""
    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "benchmarks.speed", "--child", str(n), "--updates", str(updates)]
    cmd += ["--variant", variant, "--pessimism", str(pessimism)]
    cmd += ["--threads", str(threads)] if threads else []
    cmd += ["--gradient", gradient] if gradient else []
    out = subprocess.run(cmd, cwd=root, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"n={n} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="n = 1e3 and 1e4 only")
    p.add_argument("--out", type=Path, default=RESULTS / "speed.md")
    p.add_argument("--updates", type=int, default=None, help="timed updates per n")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--variant", choices=("d", "s"), default="d", help="NOPG-D (default) or -S")
    p.add_argument("--sizes", type=int, nargs="+", default=None, help="replace the n's")
    p.add_argument(
        "--pessimism", type=float, default=1.0, help="FitConfig.pessimism (0: Eq. 34's model)"
    )
    p.add_argument(
        "--gradient", choices=("adjusted", "exact"), default=None, help="FitConfig.gradient"
    )
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    updates = args.updates or (10 if args.quick else 30)
    if args.child is not None:
        r = measure(args.child, updates, args.threads, args.variant, pessimism=args.pessimism,
                    gradient=args.gradient)  # fmt: skip
        print(json.dumps(r))
        return

    label = (
        f"NOPG-{args.variant.upper()}"
        + ("" if args.pessimism == 1.0 else f", pessimism {args.pessimism:g}")
        + (f", {args.gradient} gradient" if args.gradient else "")
    )
    rows, measured = [], []
    for n in args.sizes or (QUICK_N if args.quick else FULL_N):
        r = run_child(n, updates, args.threads, args.variant, args.pessimism, args.gradient)
        print(f"n={n}: {r}", file=sys.stderr)
        measured.append(r)
        rows.append([fmt.format(r[key]) for _, key, fmt in COLUMNS])
    png = args.out.with_suffix(".png")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot(measured, png, label)
    header = [name for name, _, _ in COLUMNS]
    body = (
        f"{label} on random pendulum data (3-D states), {r['threads']} torch thread(s), "
        f"{r['candidates']} candidates, k = k* (kl_delta 0.01) at the initial policy; "
        f"mean (and median) of {updates} updates after 2 warm-up ones, so that the mean "
        "carries the preconditioner rebuilds (every 10 updates) like a whole fit; one fresh "
        "process per n (its peak RSS includes the interpreter, torch and the recorded "
        "data). The issue's targets (NOPG-D): 50 ms at n = 10⁴, 1 s at 10⁵ with ≤ 4 GB.\n\n"
        + table(header, rows)
        + f"\n\n![update time and memory against n]({png.name})\n"
    )
    write_report(args.out, f"{label} update time and memory", body, threads=r["threads"])


if __name__ == "__main__":
    main()
