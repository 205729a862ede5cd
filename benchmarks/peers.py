"""Peers: the offline-RL algorithms a user would try instead, on the trust benchmark's data.

d3rlpy 2.8 (BC, TD3+BC, IQL, CQL; continuous-action versions) against NOPG-D with the CLI's
defaults, on ``benchmarks/trust.py``'s cases — scripted mountaincar demonstrations (2, 4,
10; the task's action noise and ``--noise 0``), random pendulum (10³, 10⁴) and random
cart-pole (10³, 3·10³) samples — with the same seeds, the same recorded data and the same
evaluation (``nopg eval``'s rollouts: mountaincar 20 episodes, works = all reach the flag;
pendulum one episode from the bottom, works = return ≥ −500; cart-pole 5 episodes, works =
all balance 10⁴ steps). Every d3rlpy algorithm runs with its config's defaults except one
setting each needs here: a ``MinMaxActionScaler`` on the task's action bounds (their actors
end in tanh, so without it pendulum's ±2 and cart-pole's ±24 would be out of reach), and
``--steps`` gradient steps (default 3 000, as in the published table, where CQL already takes
14 minutes a cell on one torch thread, 25 with a second job beside it — 0.28 s a step,
eight times IQL's: its conservative loss puts 10 sampled actions per state, from three
sources, through both critics; d3rlpy's own examples train for 10⁵–10⁶ on D4RL).
The transitions go in as d3rlpy's ``MDPDataset`` (observations, actions, rewards,
terminals, timeouts): the same arrays a Minari export of the recording holds.

d3rlpy pins ``gymnasium==1.0.0``, so this runs in its own environment, ``.venv-peers``
(``make bench-peers`` creates it); nopg itself is installed there too, so NOPG's cells run in
the same process with the same code as ``benchmarks/trust.py``.

    .venv-peers/bin/python -m benchmarks.peers [--quick] [--seeds N] [--steps N] [--out FILE]
        [--cache DIR] [--methods NOPG-D,BC,...] [--cached-only]

``--cache DIR`` keeps each finished cell (``benchmarks.cells.CellCache``), keyed by the cell,
a fingerprint of its recorded data, the library versions and the code it runs — all of
``nopg_cli`` and ``benchmarks/trust.py`` for NOPG-D, the evaluation's modules and this
file's cell functions for the d3rlpy algorithms — so a run can be stopped and continued,
or widened to more seeds, at the cost of only the cells it lacks. Five seeds of every case
take about 12.5 hours on 2 cores (CQL's 50 cells about ten of them), longer than one working
session — ``--methods`` runs some methods first, ``--cached-only`` writes the table from the
cells stored so far and names the ones missing — and a git-ignored cache is lost with its
checkout: ``make bench-peers`` keeps its cells in ``benchmarks/cache/peers``,
which is committed, so a run stopped in one session goes on in the next. A change to the
code a cell runs makes its key miss, so a stale cell is never read.
"""

from __future__ import annotations

import argparse
import inspect
import os
import platform
import sys
import time
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path

import numpy as np

from benchmarks.cells import CellCache, add_cell_arguments, run_cached, run_cells, source_hash
from benchmarks.common import RESULTS, fmt_ci, table, write_report
from benchmarks.trust import CASES, QUICK_CASES, Case, case_demos, label, run_cell, works

PEERS = ("BC", "TD3+BC", "IQL", "CQL")
NOPG = "NOPG-D"
METHODS = (NOPG, *PEERS)


def make_peer(name: str, low: np.ndarray, high: np.ndarray, seed: int):
    import d3rlpy
    from d3rlpy.preprocessing import MinMaxActionScaler

    d3rlpy.seed(seed)
    scaler = MinMaxActionScaler(minimum=low.astype(np.float32), maximum=high.astype(np.float32))
    configs = {
        "BC": d3rlpy.algos.BCConfig,
        "TD3+BC": d3rlpy.algos.TD3PlusBCConfig,
        "IQL": d3rlpy.algos.IQLConfig,
        "CQL": d3rlpy.algos.CQLConfig,
    }
    return configs[name](action_scaler=scaler).create(device="cpu:0")


def peer_flags(terminated: np.ndarray, truncated: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d3rlpy's terminals and timeouts (float32, (n,)) from our per-step flags (bool, (n,)).

    Gymnasium flags a goal reached on the time limit's last step as both terminated and
    truncated (10 mountain car demos, seed 2); d3rlpy refuses that, and the goal is what
    the value must see, so such a step is a terminal, not a timeout."""
    return terminated.astype(np.float32), (truncated & ~terminated).astype(np.float32)


def run_peer(case: Case, seed: int, name: str, steps: int) -> dict:
    import d3rlpy
    import torch
    from d3rlpy.logging import NoopAdapterFactory

    from nopg_cli.evaluate import rollout

    torch.set_num_threads(1)
    task, demos = case_demos(case, seed)
    terminals, timeouts = peer_flags(demos.terminated, demos.truncated)
    # Keyboard actions (−1 / 0 / +1) would make d3rlpy guess a discrete action space.
    dataset = d3rlpy.dataset.MDPDataset(
        action_space=d3rlpy.constants.ActionSpace.CONTINUOUS,
        observations=demos.observations.astype(np.float32),
        actions=demos.actions.astype(np.float32),
        rewards=demos.rewards.astype(np.float32),
        terminals=terminals,
        timeouts=timeouts,
    )
    low, high = task.action_bounds()
    algo = make_peer(name, low, high, seed)
    t0 = time.perf_counter()
    algo.fit(dataset, n_steps=steps, n_steps_per_epoch=steps, show_progress=False,
             logger_adapter=NoopAdapterFactory(), save_interval=10**9)  # fmt: skip
    fit_s = time.perf_counter() - t0

    def act(obs: np.ndarray) -> np.ndarray:
        return np.asarray(algo.predict(obs[None].astype(np.float32))[0], dtype=np.float64)

    episodes = rollout(task, act, task.eval_episodes, seed=0)
    s = {"return_mean": float(np.mean([e.ret for e in episodes])),
         "length_mean": float(np.mean([e.length for e in episodes]))}  # fmt: skip
    return {"case": case, "seed": seed, "method": name, "works": works(case.task, episodes),
            "return": float(s["return_mean"]), "steps": float(s["length_mean"]),
            "fit_s": fit_s, "grad_steps": steps}  # fmt: skip


def run(cell: tuple[Case, int, str, int]) -> dict:
    """One (case, seed, method, steps) cell; for NOPG-D ``steps`` is its number of updates."""
    case, seed, method, steps = cell
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    if method == NOPG:
        r = run_cell((case, seed, "default (pessimism 1)", steps))
        return {**r, "method": NOPG, "grad_steps": steps}
    return run_peer(case, seed, method, steps)


REPO = Path(__file__).resolve().parent.parent
# What a cell's result depends on in the code, besides its recorded data (fingerprinted)
# and the functions that run it (``cell_code``): a change to this file's report keeps them.
NOPG_SOURCES = ("nopg_cli", "benchmarks/trust.py")
PEER_SOURCES = ("nopg_cli/evaluate.py", "nopg_cli/tasks", "nopg_cli/envs")


def cell_code(nopg: bool) -> str:
    """The code a NOPG-D or a d3rlpy cell runs: its source files' hash and the functions."""
    funcs = (run,) if nopg else (run, run_peer, peer_flags, make_peer, works)
    files = source_hash(REPO, NOPG_SOURCES if nopg else PEER_SOURCES)
    return CellCache.key(files, *(inspect.getsource(f) for f in funcs))


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "absent"


def cell_keys(cells: list[tuple[Case, int, str, int]]) -> list[str]:
    """``CellCache`` keys: the cell, its data's fingerprint (recorded here, a second per
    seed), the code it runs, the CPU architecture and the versions of Python and the
    libraries it uses."""
    from nopg_cli.fit import fingerprint

    data = {(c, s): fingerprint(case_demos(c, s)[1]) for c, s in {(c, s) for c, s, _, _ in cells}}
    code = {True: cell_code(True), False: cell_code(False)}
    versions = [platform.machine(), platform.python_version(), *(_version(p) for p in
                ("torch", "numpy", "scipy", "gymnasium", "d3rlpy"))]  # fmt: skip
    return [CellCache.key(repr(c), s, m, n, data[(c, s)], code[m == NOPG], versions)
            for c, s, m, n in cells]  # fmt: skip


def report(rows: list[dict], cases: tuple[Case, ...], seeds: int, steps: int) -> str:
    methods = (NOPG, *PEERS)
    lines = []
    verdicts = []
    for case in cases:
        by = {m: [r for r in rows if r["case"] == case and r["method"] == m] for m in methods}
        metric = "steps" if case.task == "mountaincar" else "return"
        for m in methods:
            rs = by[m]
            if not rs:
                continue
            vals = [r[metric] for r in rs]
            lines.append([
                label(case), m, f"{sum(r['works'] for r in rs)}/{len(rs)}",
                f"{fmt_ci(vals)} ({' / '.join(f'{v:.0f}' for v in vals)})",
                f"{np.mean([r['fit_s'] for r in rs]):.0f}", rs[0]["grad_steps"],
            ])  # fmt: skip
        if by[NOPG] and any(by[m] for m in PEERS):  # a --methods run may hold only one side
            verdicts.append(verdict(case, by, metric))
    header = ("case", "method", "works", "steps (mc) / return", "train s", "gradient steps")
    updates = next((r["grad_steps"] for r in rows if r["method"] == NOPG), 500)
    return (
        f"{__doc__.split(chr(10) + chr(10))[0]}\n\n{seeds} seed(s) per cell (data and fit seed "
        f"alike), d3rlpy {steps} gradient steps, NOPG-D {updates} updates; mean ± 95% t-interval "
        "over seeds, per-seed values in brackets; 'train s' is the wall time of one fit on "
        "one torch thread, on 2 cores shared with the other jobs.\n\n"
        f"{table(header, lines)}\n\nWho wins, per case (most seeds that work, then the better "
        "mean):\n\n" + "\n".join(f"- {v}" for v in verdicts) + "\n"
    )


def verdict(case: Case, by: dict[str, list[dict]], metric: str) -> str:
    better = min if metric == "steps" else max
    score = {m: (sum(r["works"] for r in rs), np.mean([r[metric] for r in rs]))
             for m, rs in by.items() if rs}  # fmt: skip
    best_works = max(w for w, _ in score.values())
    top = [m for m, (w, _) in score.items() if w == best_works]
    win = better(top, key=lambda m: score[m][1])
    peers = {m: v for m, v in score.items() if m != NOPG}
    best_peer = max(peers, key=lambda m: (peers[m][0], -peers[m][1] if metric == "steps"
                                          else peers[m][1]))  # fmt: skip
    unit = "steps" if metric == "steps" else "return"
    ours, theirs = score[NOPG], score[best_peer]
    return (f"{label(case)}: **{win}**; NOPG-D works {ours[0]}, mean {ours[1]:.0f} {unit}; "
            f"best peer {best_peer} works {theirs[0]}, mean {theirs[1]:.0f} "
            f"(NOPG-D − peer: {ours[1] - theirs[1]:+.0f}; "
            f"{'fewer steps' if metric == 'steps' else 'a higher return'} is better)")  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--quick", action="store_true", help="one mountaincar cell, 1 seed, 200 steps, 20 updates"
    )
    p.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default 5; quick 1)")
    p.add_argument("--steps", type=int, default=None, help="d3rlpy gradient steps (3000)")
    add_cell_arguments(p)
    p.add_argument("--cases", default=None, help="comma-separated indices of trust's cases")
    p.add_argument("--out", type=Path, default=RESULTS / "peers.md")
    p.add_argument("--cache", type=Path, default=None, help="keep finished cells here")
    p.add_argument(
        "--methods", default=",".join(METHODS), help=f"comma-separated, of {', '.join(METHODS)}"
    )
    p.add_argument(
        "--cached-only", action="store_true",
        help="compute nothing: report the cells --cache holds and count the ones it lacks",
    )  # fmt: skip
    args = p.parse_args(argv)
    methods = tuple(m.strip() for m in args.methods.split(","))
    if unknown := sorted(set(methods) - set(METHODS)):
        p.error(f"--methods: unknown {', '.join(unknown)} (known: {', '.join(METHODS)})")
    if args.cached_only and args.cache is None:
        p.error("--cached-only needs --cache DIR")
    seeds = args.seeds or (1 if args.quick else 5)
    steps = args.steps or (200 if args.quick else 3000)
    cases = QUICK_CASES[:1] if args.quick else CASES
    if args.cases:
        cases = tuple(CASES[int(i)] for i in args.cases.split(","))
    updates = 20 if args.quick else 500
    cells = [(c, s, m, updates if m == NOPG else steps)
             for c in cases for s in range(seeds) for m in METHODS if m in methods]  # fmt: skip
    t0 = time.perf_counter()
    rows, reused = [], 0
    results: Iterator[tuple[dict, bool]]
    missing: list[tuple[Case, int, str, int]] = []
    if args.cache is None:
        results = ((r, False) for r in run_cells(run, cells, args.jobs, args.backend))
    elif args.cached_only:
        cache = CellCache(args.cache)
        stored = [(c, cache.get(k)) for c, k in zip(cells, cell_keys(cells), strict=True)]
        missing = [c for c, v in stored if v is None]
        results = ((_decode(c, v), True) for c, v in stored if v is not None)
    else:
        results = run_cached(run, cells, cell_keys(cells), CellCache(args.cache), args.jobs,
                             args.backend, encode=_encode, decode=_decode)  # fmt: skip
    for r, cached in results:
        rows.append(r)
        reused += cached
        print(
            f"{label(r['case'])} seed {r['seed']} {r['method']}: works {r['works']}, "
            f"return {r['return']:.1f}, {r['fit_s']:.0f} s{' (cached)' if cached else ''}",
            file=sys.stderr,
            flush=True,
        )
    body = report(rows, cases, seeds, steps)
    if missing:
        body += "\n" + missing_note(missing, len(cells))
    if reused:
        body += (f"\n{reused} of {len(cells)} cells came from the cache (`--cache`; computed "
                 "by an earlier run, perhaps at another commit, with the same code for the "
                 "cell, data and library versions); their 'train s' are from that run.\n"
                 )  # fmt: skip
    what = "This run" if reused else "Whole run"  # cached cells' time was spent before
    where = "reading the cache" if args.cached_only else f"on {args.jobs} jobs"
    body += f"\n{what}: {(time.perf_counter() - t0) / 60:.1f} min {where}.\n"
    write_report(args.out, "Peers: d3rlpy's offline RL on the trust cases", body, threads=1)


def missing_note(missing: list[tuple[Case, int, str, int]], total: int) -> str:
    """What a ``--cached-only`` report lacks: its rows then stand on fewer seeds."""
    by: dict[tuple[str, str], list[int]] = {}
    for c, s, m, _ in missing:
        by.setdefault((label(c), m), []).append(s)
    parts = [f"{case} {m} (seed{'s' if len(ss) > 1 else ''} {_spans(ss)})"
             for (case, m), ss in by.items()]  # fmt: skip
    return (
        f"**{len(missing)} of {total} cells are not in the cache yet** (`--cached-only`), so "
        f"their rows stand on fewer seeds (the 'works' column counts them): "
        f"{'; '.join(parts)}.\n"
    )


def _spans(seeds: list[int]) -> str:
    """[0, 1, 2, 4] -> '0–2, 4': a run's missing seeds are mostly whole ranges."""
    runs: list[list[int]] = []
    for s in sorted(seeds):
        if runs and s == runs[-1][-1] + 1:
            runs[-1].append(s)
        else:
            runs.append([s])
    return ", ".join(f"{r[0]}–{r[-1]}" if len(r) > 2 else ", ".join(map(str, r)) for r in runs)


def _encode(r: dict) -> dict:
    # The case as its label, so a stored cell reads on its own; the cell gives the case back.
    return {**r, "case": label(r["case"])}


def _decode(cell: tuple[Case, int, str, int], stored: dict) -> dict:
    return {**stored, "case": cell[0]}


if __name__ == "__main__":
    main()
