"""Helpers the benchmark scripts share: in-memory recording, statistics, markdown output."""

from __future__ import annotations

import os
import platform
import subprocess
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path

import numpy as np
import torch

from nopg_cli.demos import Demos
from nopg_cli.record import headless
from nopg_cli.tasks import Task, get_task


def record(task: Task | str, source: str, seed: int, noise: float = 0.0, **how) -> Demos:
    """Demos from a headless source, in process: ``how`` is ``episodes=`` (script),
    ``samples=`` (random) or ``shape=`` (grid)."""
    task = get_task(task) if isinstance(task, str) else task
    return headless.in_memory(task, source, seed, noise, **how)


def figure(size: tuple[float, float] = (6.4, 4.4)):
    """A matplotlib figure on the Agg canvas (no display, no pyplot state), 120 dpi."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    return Figure(figsize=size, dpi=120, layout="constrained")


def mean_ci(values) -> tuple[float, float]:
    """Mean and the half-width of its 95% t-interval (nan for fewer than 2 values): ``nopg
    eval``'s own ``mean_ci95``, so tables and the CLI never disagree."""
    from nopg_cli.evaluate import mean_ci95

    return mean_ci95(np.asarray(values, dtype=np.float64))


def fmt_ci(values, digits: int = 1) -> str:
    mean, half = mean_ci(values)
    return f"{mean:.{digits}f}" if np.isnan(half) else f"{mean:.{digits}f} ± {half:.{digits}f}"


def table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"  # every script's markdown and PNGs


def git_head(root: Path = ROOT) -> str:
    """The short commit hash: read from .git directly, else ``git rev-parse``; or "unknown"."""
    try:
        head = (root / ".git" / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head[:7]
        ref = head[5:]
        if (root / ".git" / ref).is_file():
            return (root / ".git" / ref).read_text().strip()[:7]
        for line in (root / ".git" / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line[:7]
    except OSError:
        pass
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def _dirty(root: Path = ROOT) -> bool:
    """Whether the package (nopg_cli/) differs from the commit: then the label says so."""
    try:
        out = subprocess.run(
            ["git", "status", "--porcelain", "--", "nopg_cli"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return False
    return out.returncode == 0 and bool(out.stdout.strip())


# Taken when a script starts, not when it writes its report: a long run must name the code
# it imported, even if commits land while it runs.
STARTED = datetime.now().isoformat(timespec="seconds")
COMMIT = git_head() + (" + uncommitted nopg_cli changes" if _dirty() else "")


def machine(threads: int | None = None) -> str:
    """One line about where the numbers came from (``threads``: torch threads, if not ours)."""
    return (
        f"started {STARTED}, finished {datetime.now().isoformat(timespec='seconds')}, "
        f"commit {COMMIT}, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs "
        f"(torch threads {threads or torch.get_num_threads()}), torch {torch.__version__}, "
        f"Python {platform.python_version()}"
    )


def write_report(path: str | Path, title: str, body: str, threads: int | None = None) -> None:
    text = f"# {title}\n\n{machine(threads)}\n\n{body.rstrip()}\n"
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(text)
    print(text)
