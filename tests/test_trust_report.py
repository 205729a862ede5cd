"""The trust benchmark's report: how it counts the warnings it quotes."""

from __future__ import annotations

from benchmarks.trust import warning_kind
from nopg_cli.fit import off_data_warning
from nopg_cli.report import start_warning


def test_trust_counts_fit_warnings_of_one_kind_together():
    """Warnings that differ only in their numbers are one kind; different kinds stay apart."""
    far, farther = start_warning(4.5, "pendulum"), start_warning(22.8, "pendulum")
    kind = "the task's start states lie N state bandwidths"
    assert warning_kind(far) == warning_kind(farther) == kind
    assert warning_kind(off_data_warning(0.16)) == warning_kind(off_data_warning(0.77))
    assert warning_kind(off_data_warning(0.16)) != kind
