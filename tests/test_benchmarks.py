"""Smoke test of every benchmark's --quick mode: it runs, writes its report and its plots.

The numbers themselves are not asserted (speed never is; learning is checked by the
learning tests); what could fail here is a script that crashes, writes no table, or
points its report at a PNG it did not write.
"""

from __future__ import annotations

import re
import sys

import pytest

from benchmarks import results

pytestmark = pytest.mark.slow

# (module, extra arguments) — each script's --quick takes a minute or two on 2 cores.
QUICK = [
    ("benchmarks.lqr_gradient", []),
    ("benchmarks.pendulum_grid", []),
    ("benchmarks.random_data", ["--task", "pendulum"]),
    ("benchmarks.random_data", ["--task", "cartpole"]),
    ("benchmarks.mountaincar", []),
    ("benchmarks.speed", []),
    ("benchmarks.speed", ["--variant", "s", "--sizes", "1000"]),
    ("benchmarks.trust", ["--jobs", "1"]),
    ("benchmarks.trust_ensemble", ["--jobs", "1"]),
    ("benchmarks.whole_fit", []),
    ("benchmarks.solvers", []),
    ("benchmarks.skeleton", []),
    ("benchmarks.guided", ["--jobs", "1"]),
]
NO_PLOTS = (
    "benchmarks.speed",
    "benchmarks.trust",
    "benchmarks.trust_ensemble",
    "benchmarks.whole_fit",
    "benchmarks.solvers",
    "benchmarks.skeleton",
)


@pytest.mark.parametrize(("module", "extra"), QUICK, ids=[m + " ".join(e) for m, e in QUICK])
def test_quick_mode_writes_a_report(module, extra, tmp_path, monkeypatch):
    import importlib

    mod = importlib.import_module(module)
    out = tmp_path / "report.md"
    args = ["--quick", "--out", str(out), *extra]
    if module not in NO_PLOTS:
        args += ["--plots", str(tmp_path)]
    monkeypatch.setattr(sys, "argv", [module, *args])
    mod.main(args)
    text = out.read_text()
    assert re.search(r"commit \w+.*, \d+ CPUs", text), text[:300]  # where the numbers came from
    rows = [line for line in text.splitlines() if line.startswith("| ") and "---" not in line]
    assert len(rows) >= 2, text  # a header and at least one measured row
    for png in re.findall(r"\]\(([^)]+\.png)\)", text):
        assert (tmp_path / png).is_file(), f"{png} is linked but was not written"


def test_results_stitches_sections_and_reroots_images(tmp_path):
    (tmp_path / "pendulum_grid.md").write_text(
        "# Pendulum\n\nmachine line\n\n| a |\n|---|\n| 1 |\n\n![plot](pendulum_grid.png)\n"
    )
    text = results.build(tmp_path)
    assert "## 2. Pendulum, uniform grid (Table 1)" in text
    assert f"]({tmp_path.name}/pendulum_grid.png)" in text
    assert "# Pendulum\n" not in text  # its own title is replaced by the section's
    assert "Not run yet: `lqr_gradient.md` is missing." in text


def test_hand_written_notes_are_labelled_and_flagged_when_stale(tmp_path):
    reports, notes = tmp_path / "results", tmp_path / "notes"
    reports.mkdir()
    notes.mkdir()
    (reports / "pendulum_grid.md").write_text("# P\n\nfinished x, commit abc1234, x86\n")
    (notes / "pendulum_grid.md").write_text("Written for commit abc1234.\n\nIt works.\n")
    (notes / "intro.md").write_text("Preamble by hand.\n")
    text = results.build(reports, notes)
    assert "Preamble by hand." in text
    assert "**Interpretation** (hand-written, `notes/pendulum_grid.md`" in text
    assert "It works." in text and "reread this" not in text
    (reports / "pendulum_grid.md").write_text("# P\n\nfinished y, commit def5678, x86\n")
    assert "rerun at commit def5678; reread this" in results.build(reports, notes)
    # A report stitched from two runs is current for a note on either of them.
    (reports / "pendulum_grid.md").write_text("commit def5678\n\n## later\n\ncommit abc1234\n")
    assert "reread this" not in results.build(reports, notes)


def _run_or_show_why(cmd, **kwargs):
    """Run ``cmd``; on failure, fail with the end of its output. CI's log shows a test's
    captured output cut in the middle, which hid why ``make peers-venv`` failed once (pip's
    one-line warnings about absent local indexes fill the head)."""
    import subprocess

    done = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    if done.returncode != 0:
        lines = [line for line in (done.stdout + done.stderr).splitlines()
                 if "is ignored: it is neither a file nor a directory" not in line]  # fmt: skip
        pytest.fail(f"{' '.join(map(str, cmd))} exited {done.returncode}:\n"
                    + "\n".join(lines[-40:]), pytrace=False)  # fmt: skip


def test_a_failed_setup_command_shows_its_last_lines_not_pips_index_warnings():
    warning = "WARNING: Location 'file:///opt/x' is ignored: it is neither a file nor a directory."
    noisy = f'for i in 1 2; do echo "{warning}" >&2; done; echo "ERROR: No space left" >&2; exit 3'
    with pytest.raises(pytest.fail.Exception) as failed:
        _run_or_show_why(["sh", "-c", noisy])
    head, shown = str(failed.value).split("\n", 1)
    assert "exited 3" in head and shown == "ERROR: No space left"
    _run_or_show_why(["true"])


def test_a_goal_on_the_time_limits_last_step_reaches_d3rlpy_as_a_terminal():
    """d3rlpy asserts that no step is both; gymnasium's time limit can make one so."""
    import numpy as np

    from benchmarks.peers import peer_flags

    terminated = np.array([False, False, True, False, True])
    truncated = np.array([False, False, True, True, False])
    terminals, timeouts = peer_flags(terminated, truncated)
    assert terminals.dtype == timeouts.dtype == np.float32
    assert terminals.tolist() == [0, 0, 1, 0, 1] and timeouts.tolist() == [0, 0, 0, 1, 0]


def test_peers_quick_mode_in_its_own_environment(tmp_path):
    """The peers benchmark runs in .venv-peers (d3rlpy pins gymnasium 1.0.0): make builds it,
    and the quick run writes a row for NOPG-D and each d3rlpy algorithm on the same data. Run
    again on its ``--cache``, it computes nothing and writes the same table."""
    import os
    from pathlib import Path

    repo = Path(__file__).resolve().parent.parent
    _run_or_show_why(["make", "--no-print-directory", "peers-venv"], cwd=repo)
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    texts = []
    for name in ("peers.md", "again.md"):
        _run_or_show_why(
            [str(repo / ".venv-peers/bin/python"), "-m", "benchmarks.peers", "--quick", "--jobs",
             "1", "--out", str(tmp_path / name), "--cache", str(tmp_path / "cache")],
            cwd=repo, env=env,
        )  # fmt: skip
        texts.append((tmp_path / name).read_text())
    text, again = texts
    assert "came from the cache" not in text and "5 of 5 cells came from the cache" in again
    rows = [[line for line in t.splitlines() if line.startswith("| ")] for t in texts]
    assert len(rows[0]) == 6 and rows[1] == rows[0]  # the header and five methods
    assert re.search(r"commit \w+.*, \d+ CPUs", text)
    for method in ("NOPG-D", "BC", "TD3+BC", "IQL", "CQL"):
        assert re.search(rf"^\| mountaincar, 2 demos \| {re.escape(method)} \| [01]/1 \|", text,
                         re.M), method  # fmt: skip
    assert "Who wins" in text


def test_trust_quick_on_ray_equals_the_process_pool(tmp_path, monkeypatch):
    """Every cell seeds itself, so a local Ray gives the pool's table (wall seconds aside)."""
    from benchmarks import trust

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    tables = {}
    for backend in ("pool", "ray"):
        out = tmp_path / f"{backend}.md"
        trust.main(["--quick", "--jobs", "2", "--backend", backend, "--out", str(out)])
        rows = [line.split(" | ") for line in out.read_text().splitlines() if line.startswith("| ")]
        tables[backend] = [row[:-1] for row in rows]  # the last column is the fit's wall time
    assert len(tables["pool"]) >= 4 and tables["ray"] == tables["pool"]


def test_pendulum_grid_quick_on_ray_equals_a_serial_run(tmp_path, monkeypatch):
    """The grid benchmark's cells: one job in a pool (serial) and a local Ray with two give
    the same returns and k (the fit-seconds column aside)."""
    from benchmarks import pendulum_grid

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    tables = {}
    for backend, jobs in (("pool", "1"), ("ray", "2")):
        out = tmp_path / f"{backend}.md"
        pendulum_grid.main(["--quick", "--variants", "d,bc", "--seeds", "2", "--jobs", jobs,
                            "--backend", backend, "--out", str(out)])  # fmt: skip
        rows = [line.split(" | ") for line in out.read_text().splitlines() if line.startswith("| ")]
        tables[backend] = [row[:6] + row[7:] for row in rows]  # column 7: fit seconds
    assert len(tables["pool"]) == 3 and tables["ray"] == tables["pool"]


def test_run_cells_keeps_the_cells_order_on_every_backend():
    import posixpath

    from benchmarks.cells import run_cells

    cells = [f"cell/{i}" for i in range(7)]
    for backend in ("pool", "ray"):
        assert list(run_cells(posixpath.basename, cells, 2, backend)) == [str(i) for i in range(7)]
    with pytest.raises(ValueError, match="backend"):
        list(run_cells(posixpath.basename, cells, 1, "dask"))


def test_backends_masks_only_the_clock_and_finds_a_real_difference(tmp_path):
    """``benchmarks.backends`` compares two runs' reports with their timings masked: a
    different fit time, 'Whole run' or cells at once agree; a different number elsewhere or
    a different PNG does not."""
    from benchmarks.backends import same_outputs

    def report(folder, fit_s, ret, whole, png=b"png"):
        folder.mkdir()
        (folder / "report.md").write_text(
            f"# T\n\nstarted 2026-12-18T0{whole}:00:00, finished x, commit abc\n\n"
            f"Seeds 0..2, {whole} cell(s) at once. Whole run: {whole}00 s, {whole} cell(s) at "
            "once, from commit abc.\n\n| method | return | fit s | k |\n|---|---|---|---|\n"
            f"| NOPG-D | {ret} | {fit_s} | 13 |\n\n![plot](p.png)\n"
        )
        (folder / "p.png").write_bytes(png)
        return folder

    serial = report(tmp_path / "serial", "2.2 ± 0.1", "-498.3", 1)
    assert same_outputs(serial, report(tmp_path / "ray", "2.9 ± 0.3", "-498.3", 2)) == (True, "")
    same, why = same_outputs(serial, report(tmp_path / "other", "2.2 ± 0.1", "-498.4", 1))
    assert not same and "report.md: '| NOPG-D | -498.3 |" in why and "-498.4" in why
    same, why = same_outputs(serial, report(tmp_path / "img", "2.2 ± 0.1", "-498.3", 1, b"x"))
    assert not same and "p.png" in why


def test_backends_runs_one_report_of_a_benchmark_that_writes_two(tmp_path, monkeypatch):
    """``--benches random_data:pendulum`` times pendulum's report alone, both ways; plain
    ``random_data`` still times both tasks."""
    from benchmarks import backends

    calls = []

    def fake_timed(run, backend, jobs, folder, quick):
        calls.append((run.name, backend))
        return 2.0 if backend == "pool" else 1.0

    monkeypatch.setattr(backends, "timed", fake_timed)
    monkeypatch.setattr(backends, "same_outputs", lambda a, b: (True, ""))
    out = tmp_path / "backends.md"
    backends.main(["--benches", "random_data:pendulum", "--out", str(out)])
    assert calls == [("random_data (pendulum)", "pool"), ("random_data (pendulum)", "ray")]
    assert "| random_data (pendulum) | 2 | 1 | 2.00× | yes |" in out.read_text()
    calls.clear()
    backends.main(["--benches", "random_data", "--out", str(out)])
    assert [name for name, _ in calls[::2]] == ["random_data (cart-pole)", "random_data (pendulum)"]
    with pytest.raises(SystemExit):
        backends.main(["--benches", "random_data:mountaincar", "--out", str(out)])


def test_backends_quick_mountaincar_agrees_between_serial_and_ray(tmp_path, monkeypatch):
    """Both runs are real subprocesses (``make bench``'s way); their reports agree."""
    from benchmarks import backends

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    out = tmp_path / "backends.md"
    backends.main(["--quick", "--benches", "mountaincar", "--jobs", "2", "--out", str(out)])
    rows = {line.split(" | ")[0]: line.split(" | ") for line in out.read_text().splitlines()
            if line.startswith("| ")}  # fmt: skip
    assert rows["| mountaincar"][4].strip(" |") == "yes", rows
    assert float(rows["| mountaincar"][1]) > 0 and float(rows["| mountaincar"][2]) > 0
