"""The Krylov preconditioner's skeleton size m on the Bellman systems of real fits (issue 12).

``solve.SkeletonILU`` preconditions BiCGSTAB with an incomplete LU of Λₘ = I − γPₘ, Pₘ the m
largest entries of each row of P̂. Each case runs a fit with its defaults (the speed table's
pendulum settings at 10⁴ and 10⁵ rows: no mirror images, one-step model) for ``WARMUP``
updates, then records the next ``UPDATES`` systems (P̂′, r′, ε₀′) together with the warm
start the fit's solver would have used. Every m then solves the *same* systems from the
*same* starts, its ILU rebuilt every 10 systems as in a fit, q's and μ's solves timed one
after the other (``REPEATS`` times, interleaved across m; the median is shown). Reported per
m: the ILU's entries nnz(L + U), BiCGSTAB's iterations for q and μ, the build's cost per
update, each solve's ms, and the critical path of a fit's update: the slower of the two
solves (they run on two threads), plus the build's share, as fits make it inside the
update (``solve.SkeletonILU``); "build beside" is the path without it, as with a build on a
thread of its own (tried at acd9a09, removed: ``notes/skeleton.md``).

    python -m benchmarks.skeleton [--quick] [--out benchmarks/results/skeleton.md]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RESULTS, record, table, write_report

# (label, task, source, how, FitConfig overrides): how is record()'s keyword.
CASES: tuple[tuple[str, str, str, dict[str, Any], dict[str, Any]], ...] = (
    ("mountaincar, 2 demos", "mountaincar", "script", {"episodes": 2}, {}),
    ("mountaincar, 10 demos", "mountaincar", "script", {"episodes": 10}, {}),
    ("pendulum, 1000 random samples", "pendulum", "random", {"samples": 1000}, {}),
    (
        "pendulum, 10000 random samples (no mirror, 1 step)",
        "pendulum",
        "random",
        {"samples": 10_000},
        {"mirror": False, "model_step": 1},
    ),
    (
        "pendulum, 100000 random samples (no mirror, 1 step)",
        "pendulum",
        "random",
        {"samples": 100_000},
        {"mirror": False, "model_step": 1},
    ),
)
QUICK = (CASES[0],)
SIZES = (8, 12, 16, 24, 32)
BIG_SIZES = (8, 16)  # 10⁵ rows: each pass over 30 systems takes ~40 s
WARMUP, UPDATES, REPEATS, REFRESH = 30, 30, 3, 10


def systems(task_name: str, source: str, how: dict[str, Any], overrides: dict[str, Any]):
    """(n, k, [(P̂′, γ, r′, ε₀′, warm start)] * UPDATES) from a default fit's updates."""
    from nopg_cli.fit import FitConfig, Updater, prepare
    from nopg_cli.nopg.solve import KrylovSolver
    from nopg_cli.nopg.sparse import choose_k
    from nopg_cli.policy import make_policy
    from nopg_cli.tasks import get_task

    task = get_task(task_name)
    demos = record(task, source, 0, task.noise_std if source == "script" else 0.0, **how)
    cfg = FitConfig(seed=0, **overrides)
    prep = prepare(demos, task, cfg, np.random.default_rng(cfg.seed))
    net = make_policy(cfg.variant, prep.data.observations, prep.action_low, prep.action_high, 0)
    up = Updater(prep, net, cfg)
    first = up.evaluate(up.model.next_nb.k, grad=False, rows=True)
    assert first.rows is not None
    k = choose_k(first.rows, cfg.kl_delta)
    up.solver = solver = KrylovSolver()
    log: list[tuple] = []
    solve = solver.solve

    def spy(P, gamma, r, eps0):
        log.append((P.copy(), gamma, r.copy(), eps0.copy(), solver.warm.guess()))
        return solve(P, gamma, r, eps0)

    solver.solve = spy  # type: ignore[method-assign]
    for _ in range(WARMUP + UPDATES):
        ev = up.evaluate(k)
        up.backward(ev)
        up.step(ev)
    return up.model.n, k, log[WARMUP:]


def solve_all(log: list[tuple], m: int) -> dict[str, float]:
    """Every system of ``log`` with an m-entry skeleton: means per system."""
    from nopg_cli.nopg.solve import ITERATIVE_RTOL, _iterative, bellman_operators, skeleton_ilu

    build = t_q = t_mu = 0.0
    its_q, its_mu = [], []
    for i, (P, gamma, r, eps0, start) in enumerate(log):
        dt = P.dtype
        if i % REFRESH == 0:  # timed on its own, every REFRESH updates as in a fit
            t = time.perf_counter()
            ilu = skeleton_ilu(P, gamma, m)
            build += time.perf_counter() - t
        lam, lam_t, M, M_t = bellman_operators(P, gamma, ilu)
        x0 = (None, None) if start is None else start
        t = time.perf_counter()
        _, it = _iterative(lam, r.astype(dt), x0[0], ITERATIVE_RTOL, None, M)
        t_q += time.perf_counter() - t
        its_q.append(it)
        t = time.perf_counter()
        _, it = _iterative(lam_t, eps0.astype(dt), x0[1], ITERATIVE_RTOL, None, M_t)
        t_mu += time.perf_counter() - t
        its_mu.append(it)
    u = len(log)
    return {
        "nnz": float(ilu.ilu.L.nnz + ilu.ilu.U.nnz),
        "its_q": float(np.mean(its_q)),
        "its_mu": float(np.mean(its_mu)),
        "build_ms": 1e3 * build / u,
        "q_ms": 1e3 * t_q / u,
        "mu_ms": 1e3 * t_mu / u,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two mountaincar demos, m = 8 and 16")
    ap.add_argument("--out", type=Path, default=RESULTS / "skeleton.md")
    args = ap.parse_args(argv)
    import torch

    from nopg_cli.nopg.solve import skeleton_size

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    rows = []
    for label, *case in QUICK if args.quick else CASES:
        n, k, log = systems(*case)  # type: ignore[arg-type]
        sizes: tuple[int, ...] = BIG_SIZES if args.quick or n > 50_000 else SIZES
        sizes = tuple(sorted({*sizes, skeleton_size(k)}))  # the default is always a row
        runs: dict[int, list[dict[str, float]]] = {m: [] for m in sizes}
        for _ in range(1 if args.quick or n > 50_000 else REPEATS):
            for m in sizes:
                runs[m].append(solve_all(log, m))
        for m in sizes:
            med = {key: float(np.median([r[key] for r in runs[m]])) for key in runs[m][0]}
            beside = max(med["q_ms"], med["mu_ms"])
            rows.append(
                [
                    label, n, k, m, "yes" if m == skeleton_size(k) else "",
                    f"{med['nnz']:.0f}", f"{med['its_q']:.1f}", f"{med['its_mu']:.1f}",
                    f"{med['build_ms']:.2f}", f"{med['q_ms']:.1f}", f"{med['mu_ms']:.1f}",
                    f"{med['build_ms'] + beside:.1f}", f"{beside:.1f}",
                ]
            )  # fmt: skip
            print(" | ".join(map(str, rows[-1])), flush=True)
        del log
    header = (
        "case", "n", "k", "m", "default m", "ILU nnz(L+U)", "iterations q", "iterations μ",
        "build ms / update", "q ms", "μ ms", "path ms, build inside", "path ms, build beside",
    )  # fmt: skip
    body = (
        f"{__doc__.split(chr(10) + chr(10))[1]}\n\n"
        f"The default m is `solve.skeleton_size(k)`; {WARMUP} updates before the "
        f"{UPDATES} recorded ones, relative residual 1e-4, one thread per solve.\n\n"
        f"{table(header, rows)}\n\nWhole run: {(time.perf_counter() - t0) / 60:.1f} min.\n"
    )
    write_report(args.out, "Krylov preconditioner: the skeleton's size m", body, threads=1)


if __name__ == "__main__":
    main()
