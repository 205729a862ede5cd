"""Plain-text tables for the terminal."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from nopg_cli.demos import Demos
from nopg_cli.policy_metadata import START_DISTANCE_WARNING

if TYPE_CHECKING:
    from nopg_cli.evaluate import EvalSummary


def table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A left-aligned text table with a rule under the header."""
    cells = [[str(c) for c in header], *[[str(c) for c in r] for r in rows]]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _stats(x: np.ndarray, fmt: str = ".1f") -> str:
    return f"{x.mean():{fmt}} ± {x.std():{fmt}} [{x.min():{fmt}}, {x.max():{fmt}}]"


def _source(meta: dict) -> str:
    """The source column: the source, its guide and how many steps the guide drove."""
    out = str(meta["source"])
    if meta.get("guided_by"):
        out += f", guided by {meta['guided_by']}"
    if meta.get("policy_steps"):
        out += f" (drove {sum(meta['policy_steps'])} steps)"
    return out


def demos_summary(parts: Sequence[Demos], merged: Demos | None = None) -> str:
    """One row per file (and a total row for merged files), then the state ranges."""
    rows = []
    for d in [*parts, *([merged] if merged is not None else [])]:
        label = d.files[0] if d is not merged else f"all {len(parts)} files"
        m = d.metadata
        rows.append(
            [
                label,
                d.task,
                _source(m) if d is not merged else "-",
                f"{m['action_noise_std']:g}" if d is not merged else "-",
                d.n_episodes,
                d.n,
                _stats(d.episode_returns()),
                _stats(d.episode_lengths().astype(float)),
            ]
        )
    out = table(
        [
            "file",
            "task",
            "source",
            "noise std",
            "episodes",
            "transitions",
            "return mean ± std [min, max]",
            "length mean ± std [min, max]",
        ],
        rows,
    )
    d = merged if merged is not None else parts[0]
    labels = d.metadata.get("state_labels") or [f"s{i}" for i in range(d.state_dim)]
    ranges = [
        [
            labels[i] if i < len(labels) else f"s{i}",
            f"{d.observations[:, i].min():.4g}",
            f"{d.observations[:, i].max():.4g}",
        ]
        for i in range(d.state_dim)
    ]
    ranges += [
        [f"action {j}", f"{d.actions[:, j].min():.4g}", f"{d.actions[:, j].max():.4g}"]
        for j in range(d.action_dim)
    ]
    return out + "\n\n" + table(["dimension", "min", "max"], ranges)


THIN_WARNING = 0.10


def start_warning(distance: float, task: str = "TASK") -> str:
    """fit's and eval's words for a start the data never reach (``START_DISTANCE_WARNING``)."""
    return (
        f"the task's start states lie {distance:.1f} state bandwidths (median) from the "
        "nearest recorded state, so J_hat from there is a guess about states the data never "
        f"reach; record episodes from the start (nopg record {task} --guide POLICY "
        "starts where the policy needs data)"
    )


def eval_summary(name: str, summary: EvalSummary) -> str:
    """The eval table: measured returns next to the model's own predictions.

    Long because it is the report itself, one line (and its warning) after another."""
    s = summary

    def num(v: float | None, fmt: str = ".1f") -> str:
        return "-" if v is None else f"{float(v):{fmt}}"

    def ci(v: float | None, fmt: str = ".1f") -> str:
        # One episode has no interval; "± 0.0" would claim a certain mean.
        one = s.episodes is not None and s.episodes < 2
        return " (1 episode: no interval)" if one else f" ± {num(v, fmt)}"

    gamma = num(s.gamma, "g")
    rows = []
    if s.rolled_out:
        rows += [
            ["episodes", num(s.episodes, ".0f")],
            ["return mean ± 95% CI", f"{num(s.return_mean)}{ci(s.return_ci95)}"],
            ["return min / max", f"{num(s.return_min)} / {num(s.return_max)}"],
            ["success rate", "-" if s.success_rate is None else f"{100 * s.success_rate:.0f}%"],
            ["mean length", num(s.length_mean)],
            [
                f"discounted return (γ={gamma}) ± 95% CI",
                f"{num(s.discounted_mean, '.4g')}{ci(s.discounted_ci95, '.2g')}",
            ],
        ]
    rows.append([f"model's J_hat (γ={gamma})", num(s.j_hat, ".4g")])
    if s.thin_mass is not None:
        rows.append(["predicted visits acting off the data", f"{100 * s.thin_mass:.1f}%"])
    if s.rollout_thin is not None:
        rows.append(["rollout states where data are thin", f"{100 * s.rollout_thin:.1f}%"])
    if s.start_distance is not None:
        rows.append(["start states to the data (state bandwidths)", num(s.start_distance)])
    out = f"{name}\n" + table(["", "value"], rows)
    if s.start_distance is not None and s.start_distance > START_DISTANCE_WARNING:
        out += f"\nwarning: {start_warning(s.start_distance)}"
    if s.thin_mass is not None and s.thin_mass > THIN_WARNING:
        out += (
            f"\nwarning: the model predicts {100 * s.thin_mass:.0f}% of the policy's visits "
            "acting where no demonstration acted alike: it leads the system outside the "
            "data's support, so J_hat is an extrapolation there"
        )
    if s.failed_episodes is not None:
        out += (
            f"\nwarning: {s.failed_episodes} of {num(s.episodes, '.0f')} episodes fail the "
            "task's success test"
        )
    if s.overrated_by is not None:
        out += (
            f"\nwarning: the model overrates this policy by {s.overrated_by:.4g} (J_hat "
            f"{num(s.j_hat, '.4g')} against a discounted return of "
            f"{num(s.discounted_mean, '.4g')}): it acts where the demonstrations mislead the "
            "model; record demonstrations where the policy goes (nopg eval --png shows where) "
            "and fit again"
        )
    # Thin rollout states alone are no fault: a policy better than its demonstrator goes
    # where they never went (benchmarks/trust.py: the only warning on 8 of 31 working
    # policies). Next to a failure or an overrated J_hat they say where to record more.
    troubled = s.failed_episodes is not None or s.overrated_by is not None
    if s.rollout_thin is not None and s.rollout_thin > THIN_WARNING and troubled:
        out += (
            f"\nwarning: {100 * s.rollout_thin:.0f}% of the states the rollouts visited lie "
            "where the demonstrations are thin: record there"
        )
    return out
