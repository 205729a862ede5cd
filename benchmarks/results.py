"""Stitch the experiments' reports (benchmarks/results/*.md) into benchmarks/RESULTS.md.

Each experiment script writes its own markdown (with the date, commit and machine it ran
on) and PNGs into ``benchmarks/results/``: tables, figures and the settings, no verdicts.
What the numbers mean is written by hand in ``benchmarks/notes/<report>.md`` (and the
preamble in ``notes/intro.md``); each note starts with the commit of the run it was written
against. This file collects both, in the thesis' order, labels every note as hand-written,
and says so when a report was rerun after its note was written.

    python -m benchmarks.results [--results DIR] [--out FILE]
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from benchmarks.common import RESULTS

NOTES = Path(__file__).parent / "notes"

# (file stem, section title) in the order of the thesis' chapter 5.
SECTIONS = (
    ("lqr_gradient", "1. LQR gradient quality (Fig. 5)"),
    ("pendulum_grid", "2. Pendulum, uniform grid (Table 1)"),
    ("random_pendulum", "3. Pendulum, random behavioural data (Fig. 8)"),
    ("random_cartpole", "4. Cart-pole, random data (Fig. 9)"),
    ("mountaincar", "5. MountainCar, suboptimal demonstrations (Fig. 11, 13)"),
    ("speed", "6. Speed and scale (NOPG-D)"),
    ("speed_s", "7. Speed and scale (NOPG-S)"),
    ("trust", "8. Trust: working controllers and honest warnings (default, Eq. 34)"),
    (
        "trust_candidate_a",
        "9. Trust, a dropped candidate: cloned start, CV's support kernel, "
        "V_halt = r_min/(1 − γ) (the defaults at commit 5f6b30f)",
    ),
    ("trust_candidate_s", "10. Trust, a dropped candidate: NOPG-S as the default variant"),
    ("whole_fit", "11. Whole fit: `nopg fit` from a cold process"),
    ("trust_restarts", "12. Trust, a candidate not adopted: three restarts (mountaincar cells)"),
    ("solvers", "13. Bellman solvers: LU against Krylov on real fits"),
    ("peers", "14. Peers: d3rlpy's BC, TD3+BC, IQL and CQL on the trust cases"),
    ("guided", "15. Guided recording: data where the policy leaves its data"),
    ("trust_pendulum_mirror", "16. Trust, adopted: pendulum mirror images and 2-step model"),
    ("trust_pendulum_variants", "17. Trust, pendulum variants tried (5 seeds)"),
    ("trust_restarts_random", "18. Trust, a candidate not adopted: three restarts on random data"),
    ("trust_ensemble", "19. Trust, a dropped candidate: a bandwidth ensemble's lowest Ĵ"),
    ("trust_ensemble_fresh", "20. Trust, the bandwidth ensemble on the other cells (both rules)"),
    ("trust_10seeds", "21. Trust, two failing cells on 10 seeds (the default)"),
    (
        "trust_support_widening",
        "22. Trust, a candidate not adopted: the full widening in the support kernel (cart-pole)",
    ),
    ("guided_stalls", "23. Guided recording from the stall-prone case (the trust cells that fail)"),
    ("guided_failure_starts", "24. Guided recording, a variant: starts where a rollout failed"),
    ("skeleton", "25. Krylov preconditioner: the skeleton's size m"),
    ("trust_pendulum_10k", "26. Trust, pendulum 10⁴ random samples on 10 seeds (the default)"),
    ("trust_mc_model_step", "27. Trust, a candidate not adopted: mountain car's model step"),
    (
        "trust_cartpole_gamma",
        "28. Trust, a candidate not adopted: a longer cart-pole horizon (γ 0.999)",
    ),
    (
        "trust_mc_support_narrow",
        "29. Trust, a dropped candidate: a support kernel half the keyboard floor",
    ),
    ("peers_5seeds_partial", "30. Peers on 5 seeds, the first three cases (built with the cache)"),
    ("trust_adjusted", "31. Trust, adopted: the state-adjusted action gradient (NOPG-D)"),
    ("trust_adjusted_pendulum_10k", "32. Trust, the adjusted gradient on pendulum 10⁴ (10 seeds)"),
    (
        "trust_gated",
        "33. Trust, adopted: the adjusted gradient only where the actions follow the state",
    ),
    (
        "trust_support_widening_gated",
        "34. Trust, a candidate not adopted: the full support widening with the gated gradient",
    ),
    (
        "trust_support_widening_10seeds",
        "35. Trust, the full support widening on 10 seeds (not adopted)",
    ),
    ("trust_cartpole_10seeds", "36. Trust, cart-pole 10³ samples on 10 seeds: default and Eq. 34"),
    (
        "trust_cartpole_random_start",
        "37. Trust, a candidate not adopted: the pessimistic fit from a random start (cart-pole)",
    ),
    (
        "trust_support_step",
        "38. Trust, a dropped candidate: the support measure on each window's first action",
    ),
    (
        "trust_mc_action_factor",
        "39. Trust, a candidate not adopted: a wider action kernel on noise-free keyboard demos",
    ),
    ("backends", "40. Cell benchmarks: serial against Ray (issue 15)"),
    (
        "trust_exact",
        "41. Trust, the exact gradient (the default before 409d8c4) and the rival Eq. 34 fit",
    ),
    (
        "guided_serial",
        "42. Guided recording, all experiments and arms (the serial half of its Ray timing)",
    ),
    ("peers_5seeds", "43. Peers on 5 seeds, every case (CQL on the seeds stored so far)"),
    (
        "trust_pendulum_1k_10seeds",
        "44. Trust, pendulum 10³ random samples on 10 seeds (the default)",
    ),
)


COMMIT = re.compile(r"\bcommit ([0-9a-f]{7,40})\b")


def note(path: Path, report_text: str | None) -> str:
    """A hand-written note, labelled as such; flagged where the report it interprets was
    rerun: none of the report's commits is the one the note names on its first line (a
    report stitched from several runs names each run's commit, and a note written for any
    one of them is current)."""
    if not path.is_file():
        return ""
    text = path.read_text().strip()
    first, _, body = text.partition("\n")
    wrote = COMMIT.search(first)
    ran = COMMIT.findall(report_text or "")
    label = f"**Interpretation** (hand-written, `notes/{path.name}`, for the run at "
    label += f"commit {wrote.group(1)})" if wrote else "an unnamed commit)"
    if wrote and ran and not any(c[:7] == wrote.group(1)[:7] for c in ran):
        label += f" — **the tables above were rerun at commit {ran[0]}; reread this**"
    return f"{label}:\n\n{body.strip()}\n"


def section(path: Path, title: str, link_prefix: str, notes: Path = NOTES) -> str:
    """One report as a RESULTS.md section: headings demoted, image links re-rooted, and its
    hand-written note (if any) after it."""
    commentary = note(notes / path.name, path.read_text() if path.is_file() else None)
    if not path.is_file():
        return f"## {title}\n\nNot run yet: `{path.name}` is missing.\n"
    text = path.read_text().strip()
    text = re.sub(r"^# .*\n", "", text, count=1)  # the section title replaces it
    text = re.sub(r"^(#+) ", r"#\1 ", text, flags=re.M)
    text = re.sub(r"\]\((?!https?:|/)([^)]+\.png)\)", rf"]({link_prefix}\1)", text)
    out = f"## {title}\n\n_From `{path.name}`._\n\n{text}\n"
    return out + (f"\n{commentary}" if commentary else "")


def build(results: Path, notes: Path = NOTES) -> str:
    """RESULTS.md's text for the reports in ``results`` and the notes in ``notes``."""
    prefix = f"{results.name}/"
    intro = notes / "intro.md"
    parts = [
        "# Benchmarks: the thesis' experiments with the CLI's defaults\n",
        "Generated by `python -m benchmarks.results` from the reports each experiment script "
        "writes (`make bench` runs them all). Every section states the commit, date and "
        "machine it ran on. Text marked **Interpretation** is hand-written "
        "(`benchmarks/notes/`), not generated.\n",
    ]
    if intro.is_file():
        parts.append(intro.read_text().strip() + "\n")
    parts += [section(results / f"{stem}.md", title, prefix, notes) for stem, title in SECTIONS]
    parts.append(
        "Fit wall time of every experiment above is its table's `fit s` column (the LQR "
        "section gives ms per gradient estimate and the model build per dataset).\n"
    )
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=RESULTS)
    p.add_argument("--out", type=Path, default=RESULTS.parent / "RESULTS.md")
    args = p.parse_args(argv)
    args.out.write_text(build(args.results))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
