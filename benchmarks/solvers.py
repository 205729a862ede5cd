"""Direct LU against warm-started Krylov on the Bellman systems of real fits (issue 12, item 1).

Each case prepares a fit with every default, starts it as ``fit.optimise`` does (behaviour
clone or random start, k* at the first policy), then runs 30 policy updates (after 2
warm-up ones) in which every solve is done twice on the *same* system: by ``DirectSolver``
(sparse LU, exact; its q and μ drive the fit) and by ``KrylovSolver`` (BiCGSTAB to the fit's
relative residual 1e-4, its warm starts fed the exact solutions of the accepted steps, its
preconditioner rebuilt every 10 updates as in a fit). Reported per case: n, k, the LU's fill
nnz(L) + nnz(U) (mean), the mean wall ms of each solve, Krylov's iterations and its relative
residuals ‖Λq − r‖/‖r‖, ‖Λᵀμ − ε₀‖/‖ε₀‖ (worst over the updates), the relative error of its
q and μ against the LU's (worst), and what ``SolverConfig`` "auto" chooses. Every solve
here is on one machine, back to back, so the two columns compare; absolute ms vary with load.

    python -m benchmarks.solvers [--quick] [--out benchmarks/results/solvers.md]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RESULTS, record, table, write_report

# (task, source, how, noise or None for the task's default): how is record()'s keyword.
CASES: tuple[tuple[str, str, dict[str, Any], float | None], ...] = (
    ("pendulum", "grid", {"shape": (10, 10, 2)}, 0.0),
    ("pendulum", "grid", {"shape": (20, 20, 2)}, 0.0),
    ("pendulum", "grid", {"shape": (30, 30, 2)}, 0.0),
    ("pendulum", "random", {"samples": 300}, 0.0),
    ("pendulum", "random", {"samples": 1000}, 0.0),
    ("pendulum", "random", {"samples": 2000}, 0.0),
    ("cartpole", "random", {"samples": 300}, 0.0),
    ("cartpole", "random", {"samples": 1000}, 0.0),
    ("mountaincar", "script", {"episodes": 1}, None),
    ("mountaincar", "script", {"episodes": 2}, None),
    ("mountaincar", "script", {"episodes": 2}, 0.0),
    ("mountaincar", "script", {"episodes": 4}, None),
)
QUICK = (CASES[0], CASES[9])
WARMUP, UPDATES = 2, 30


class Both:
    """A ``Solver`` that solves each system with LU and with Krylov and keeps the LU's answer."""

    def __init__(self) -> None:
        from nopg_cli.nopg.solve import DirectSolver, KrylovSolver

        self.direct = DirectSolver()
        self.krylov = KrylovSolver(residuals=True)
        self.log: list[dict[str, float]] = []

    def solve(self, P, gamma, r, eps0):
        d = self.direct.solve(P, gamma, r, eps0)
        k = self.krylov.solve(P, gamma, r, eps0)
        self.log.append(
            {
                "fill": d.stats.fill,
                "nnz": P.nnz + P.shape[0],
                "lu_ms": 1e3 * d.stats.seconds,
                "krylov_ms": 1e3 * k.stats.seconds,
                "iterations": k.stats.iterations,
                "residual": max(k.stats.residual_q, k.stats.residual_mu),
                "error": max(_rel(k.q, d.q), _rel(k.mu, d.mu)),
            }
        )
        return d

    def accept(self, q, mu) -> None:
        self.krylov.accept(q, mu)

    def reset(self) -> None:
        self.krylov.reset()


def _rel(x: np.ndarray, ref: np.ndarray) -> float:
    return float(np.linalg.norm(x - ref) / (np.linalg.norm(ref) or 1.0))


def measure(task_name: str, source: str, how: dict[str, Any], noise: float | None) -> dict:
    from nopg_cli.fit import FitConfig, Updater, choose_start, prepare
    from nopg_cli.nopg.sparse import choose_k
    from nopg_cli.policy import make_policy
    from nopg_cli.tasks import get_task

    task = get_task(task_name)
    demos = record(task, source, 0, task.noise_std if noise is None else noise, **how)
    cfg = FitConfig()
    prep = prepare(demos, task, cfg, np.random.default_rng(cfg.seed))
    # The model's transitions, as fit uses them (cart-pole: 20-step windows, mirror images).
    net = make_policy(cfg.variant, prep.data.observations, prep.action_low, prep.action_high, 0)
    up = Updater(prep, net, cfg)
    choose_start(up, prep.data, cfg)
    first = up.evaluate(up.model.next_nb.k, grad=False, rows=True)
    assert first.rows is not None
    k = min(choose_k(first.rows, cfg.kl_delta), up.model.next_nb.k)
    # The Updater's own solver is "auto": what it chose after the starts and k*'s solves.
    ev = up.evaluate(k, grad=False)
    assert ev.solve is not None
    chosen = ev.solve.method
    both = Both()
    up.solver = both
    for i in range(WARMUP + UPDATES):
        if i == WARMUP:
            both.log.clear()
        ev = up.evaluate(k)
        up.backward(ev)
        up.step(ev)
    log = both.log
    mean = {key: float(np.mean([e[key] for e in log])) for key in log[0]}
    worst = {key: float(np.max([e[key] for e in log])) for key in ("residual", "error")}
    return {"n": demos.n, "k": k, **mean, **{f"worst_{kk}": v for kk, v in worst.items()},
            "auto": chosen}  # fmt: skip


def label(task: str, source: str, how: dict[str, Any], noise: float | None) -> str:
    size = how.get("samples") or how.get("episodes") or "×".join(map(str, how["shape"]))
    unit = {"script": "demos", "random": "random samples", "grid": "grid"}[source]
    extra = ", noise 0" if source == "script" and noise == 0.0 else ""
    return f"{task}, {size} {unit}{extra}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=RESULTS / "solvers.md")
    args = ap.parse_args(argv)
    import torch

    from nopg_cli.nopg.solve import LU_MAX_FILL

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    rows = []
    for case in QUICK if args.quick else CASES:
        m = measure(*case)
        rows.append(
            [
                label(*case),
                m["n"],
                m["k"],
                f"{m['fill']:.0f} ({m['fill'] / m['nnz']:.1f}× Λ)",
                f"{m['lu_ms']:.1f}",
                f"{m['krylov_ms']:.1f}",
                f"{m['lu_ms'] / m['krylov_ms']:.1f}×",
                f"{m['iterations']:.1f}",
                f"{m['worst_residual']:.1e}",
                f"{m['worst_error']:.1e}",
                m["auto"],
            ]
        )
        print(" | ".join(map(str, rows[-1])), flush=True)
    header = (
        "case", "n", "k", "LU fill nnz(L+U)", "LU ms", "Krylov ms", "LU / Krylov",
        "Krylov iterations", "Krylov residual (worst)", "Krylov vs LU error (worst)", "auto",
    )  # fmt: skip
    body = (
        f"{__doc__.split(chr(10) + chr(10))[1]}\n\n"
        f'`SolverConfig` "auto": LU while n ≤ 2000 and its fill ≤ {LU_MAX_FILL:,}; the first '
        "factorisation above that hands the fit to Krylov. A fit's first solves use all K = 128 "
        "candidates a row (the starts and the k* check), whose fill is above the limit in "
        "every case here, so 'auto' solves all of them with Krylov: where the LU at k* would "
        "have been cheaper (200–300 rows) that costs under 1 ms per update, and from 729 rows "
        "on it saves 1.4–27 ms per update.\n\n"
        f"{table(header, rows)}\n\nWhole run: {(time.perf_counter() - t0) / 60:.1f} min.\n"
    )
    write_report(args.out, "Bellman solvers: LU against Krylov on real fits", body, threads=1)


if __name__ == "__main__":
    main()
