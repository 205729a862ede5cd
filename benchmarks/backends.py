"""Serial against Ray: each cell benchmark run twice from a cold process, one cell at a time
(``--backend pool --jobs 1``) and on a local Ray with ``--jobs`` of this machine's cores, with
the wall time of each run and whether the two reports agree once their clocks are masked.

    python -m benchmarks.backends                        # make bench's cell runs, twice (hours)
    python -m benchmarks.backends --benches mountaincar pendulum_grid
    python -m benchmarks.backends --benches random_data:pendulum   # one of random_data's two
    python -m benchmarks.backends --quick                # each benchmark's --quick (minutes)

Each run is a subprocess, timed from its start to its exit, as ``make bench`` runs it
(imports and Ray's start included). Reports agree when they are equal once the machine
line, the "Whole run: …" sentence, "N cell(s) at once" and every column headed "fit s" are
masked, and their PNGs byte for byte. Every cell seeds itself, so they should.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from itertools import zip_longest
from pathlib import Path

from benchmarks.common import RESULTS, ROOT, table, write_report


@dataclass(frozen=True)
class Run:
    """One report of a cell benchmark: its module, extra arguments and label."""

    module: str
    args: tuple[str, ...] = ()
    label: str = ""

    @property
    def name(self) -> str:
        return self.label or self.module


# make bench's cell runs (random_data writes one report per task, so it is two runs here).
RUNS = {
    "pendulum_grid": (Run("pendulum_grid"),),
    "random_data": (
        Run("random_data", ("--task", "cartpole"), "random_data (cart-pole)"),
        Run("random_data", ("--task", "pendulum"), "random_data (pendulum)"),
    ),
    "mountaincar": (Run("mountaincar"),),
    "trust": (Run("trust"),),
    "guided": (Run("guided"),),
}
# A single report of a benchmark that writes several, as BENCH:ARG (random_data:pendulum):
# one of random_data's two tasks takes up to 40 minutes both ways, both together an hour more.
REPORTS = {
    f"{bench}:{run.args[-1]}": (run,)
    for bench, runs in RUNS.items()
    if len(runs) > 1
    for run in runs
}
SELECTABLE = {**RUNS, **REPORTS}
HAS_PLOTS = {"pendulum_grid", "random_data", "mountaincar", "guided"}
TIMING_COLUMNS = {"fit s"}
WHOLE_RUN = re.compile(r"Whole run: .*?\.(?=\s|$)")
AT_ONCE = re.compile(r"\d+ cell\(s\) at once")  # the run's own parallelism


def masked(text: str) -> str:
    """The report without what depends on the clock or the backend: the machine line, the
    "Whole run: …" sentence, "N cell(s) at once" and the cells of every column headed in
    ``TIMING_COLUMNS``."""
    out, clock_cols = [], set()
    for line in text.splitlines():
        if line.startswith("started "):
            continue
        line = AT_ONCE.sub("(masked) cell(s) at once", WHOLE_RUN.sub("Whole run: (masked).", line))
        if line.startswith("|"):
            cells = line.strip().strip("|").split("|")
            if not set(line) <= set("|-: "):
                stripped = [c.strip() for c in cells]
                if any(c in TIMING_COLUMNS for c in stripped):  # a header row
                    clock_cols = {i for i, c in enumerate(stripped) if c in TIMING_COLUMNS}
                cells = ["(masked)" if i in clock_cols else c for i, c in enumerate(cells)]
                line = "|" + "|".join(cells) + "|"
        elif not line.strip():  # a table ends at a blank line
            clock_cols = set()
        out.append(line)
    return "\n".join(out)


def same_outputs(a: Path, b: Path) -> tuple[bool, str]:
    """Whether two runs' folders hold the same report (``masked``) and the same PNGs; and,
    when not, the first difference."""
    reports = sorted(p.name for p in a.glob("*.md"))
    if reports != sorted(p.name for p in b.glob("*.md")):
        return False, "different reports"
    for name in reports:
        x, y = masked((a / name).read_text()), masked((b / name).read_text())
        if x != y:
            u, v = next((u, v) for u, v in zip_longest(x.splitlines(), y.splitlines()) if u != v)
            return False, f"{name}: {str(u)[:80]!r} against {str(v)[:80]!r}"
    pngs = sorted(p.name for p in a.glob("*.png"))
    if pngs != sorted(p.name for p in b.glob("*.png")):
        return False, "different plots"
    for name in pngs:
        if (a / name).read_bytes() != (b / name).read_bytes():
            return False, f"{name} differs"
    return True, ""


def timed(run: Run, backend: str, jobs: int, folder: Path, quick: bool) -> float:
    """Run one report under ``backend`` into ``folder`` (its PNGs beside it, so both runs'
    image links read the same); its wall seconds."""
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / "report.md"
    cmd = [sys.executable, "-m", f"benchmarks.{run.module}", *run.args, "--out", str(out)]
    cmd += ["--backend", backend, "--jobs", str(jobs)]
    if run.module in HAS_PLOTS:
        cmd += ["--plots", str(folder)]
    if quick:
        cmd.append("--quick")
    env = dict(os.environ, SDL_VIDEODRIVER="dummy", PYTHONPATH=str(ROOT))
    env.pop("RAY_ADDRESS", None)  # a local Ray: the timing is this machine's
    t = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["(no output)"]
        raise SystemExit(f"{' '.join(cmd)} exited {done.returncode}: {tail[0]}")
    return seconds


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--benches", nargs="+", choices=sorted(SELECTABLE), default=list(RUNS))
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="Ray's CPUs")
    p.add_argument("--quick", action="store_true", help="each benchmark's --quick")
    p.add_argument("--out", type=Path, default=RESULTS / "backends.md")
    p.add_argument("--keep", type=Path, default=None, help="keep the runs' outputs here")
    args = p.parse_args(argv)
    rows, serial_total, ray_total = [], 0.0, 0.0
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        for bench in args.benches:
            for run in SELECTABLE[bench]:
                key = re.sub(r"\W+", "_", run.name).strip("_")
                serial = timed(run, "pool", 1, work / key / "serial", args.quick)
                ray = timed(run, "ray", args.jobs, work / key / "ray", args.quick)
                same, why = same_outputs(work / key / "serial", work / key / "ray")
                serial_total, ray_total = serial_total + serial, ray_total + ray
                rows.append([run.name, f"{serial:.0f}", f"{ray:.0f}", f"{serial / ray:.2f}×",
                             "yes" if same else f"**no**: {why}"])  # fmt: skip
    rows.append(["all", f"{serial_total:.0f}", f"{ray_total:.0f}",
                 f"{serial_total / ray_total:.2f}×", ""])  # fmt: skip
    body = (
        f"Each report run twice from a cold process: serial (`--backend pool --jobs 1`) and "
        f"on a local Ray with {args.jobs} CPUs (`--backend ray --jobs {args.jobs}`)"
        f"{', each with --quick' if args.quick else ''}; wall seconds from start to exit. "
        "'same results': the reports equal once the machine line, the 'Whole run' sentence, "
        "'N cell(s) at once' and the `fit s` columns are masked, and the PNGs equal byte for "
        "byte.\n\n" + table(["report", "serial s", "Ray s", "speed-up", "same results"], rows)
    )
    write_report(args.out, "Cell benchmarks: serial against Ray", body)


if __name__ == "__main__":
    main()
