"""What a policy file says about itself, typed: ``PolicyMetadata`` and its ``SupportRecord``.

Written as JSON with ``dataclasses.asdict``; read back by ``PolicyMetadata.from_dict``, which
checks every field it finds (a hand-edited or fuzzed file is refused at load, not deep inside
an evaluation) and ignores keys it does not know. Only the fields the network needs are
required: a policy made outside ``fit`` (tests, exports of older files) may omit the rest.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import Any

# Beyond 3 state bandwidths a start's nearest data state has a kernel weight below e^-4.5
# (1 %) of its own: the model's rows from there are normalised over data that barely reach
# it. fit warns above it, and eval's table beside the number.
START_DISTANCE_WARNING = 3.0


@dataclass
class SupportRecord:
    """The support measure's settings (``eval`` recomputes the measure from them), the
    returns the data allow, and the fit's share of predicted visits off the data."""

    h: list[float]
    log_tau: float
    width: float
    pessimism: float  # β
    halt_value: float  # the worst return the data allow (V_halt)
    log_tau_start: float = 0.0
    top_value: float | None = None  # the best return the data allow
    off_data: float | None = None
    # Pessimistic fits: Ĵ of the final policy with the state bandwidths × each factor.
    j_hat_state_bandwidth: dict[str, float] | None = None
    # Median distance from μ₀'s draws to the nearest model state, in state bandwidths.
    start_distance: float | None = None


@dataclass
class PolicyMetadata:
    """Everything a policy file records besides its tensors. ``config`` is the fit's
    ``FitConfig`` as a dict; ``selection``, ``truncation_bound``, ``solver`` and ``timing``
    are per-fit reports whose keys ``fit.run_fit`` documents."""

    task: str
    variant: str  # "d" or "s"
    obs_dim: int
    act_dim: int
    action_low: list[float]
    action_high: list[float]
    gamma: float | None = None
    model_step: int = 1  # environment steps per model transition (q, μ are over those)
    mirrored: bool = False  # the model holds the data's mirror images too (``mirror``)
    env_id: str | None = None
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    state_labels: list[str] = field(default_factory=list)
    h_s: list[float] = field(default_factory=list)
    h_a: list[float] = field(default_factory=list)
    action_widening: list[float] = field(default_factory=list)
    # The action gradient followed, "adjusted" or "exact" (None: a file from before it was
    # chosen per fit), and the share of the actions the state explains that chose it.
    gradient: str | None = None
    state_share: list[float] | None = None
    k: int | None = None  # entries per row of P̂ at the end of the fit
    kernel_dtype: str | None = None
    candidates: int | None = None  # state-kernel neighbours per next state
    n: int | None = None  # transitions fitted on
    data_fingerprint: str | None = None
    data_files: list[str] = field(default_factory=list)
    j_hat: float | None = None
    history: list[dict[str, float]] = field(default_factory=list)
    stop_reason: str | None = None
    backtracks: int = 0
    warnings: list[str] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)
    support: SupportRecord | None = None
    selection: dict[str, Any] = field(default_factory=dict)
    truncation_bound: dict[str, Any] = field(default_factory=dict)
    solver: dict[str, Any] = field(default_factory=dict)
    timing: dict[str, float] = field(default_factory=dict)
    package_version: str | None = None
    created_at: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Any) -> PolicyMetadata:
        """Typed metadata from a file's JSON; ``ValueError`` naming the first bad field."""
        if not isinstance(d, dict):
            raise ValueError("metadata is not a JSON object")
        known = {f.name for f in fields(cls)}
        values = {k: v for k, v in d.items() if k in known}
        for key, value in values.items():
            if not CHECKS[key](value):
                raise ValueError(f"metadata {key!r} is {str(value)[:40]!r}")
        missing = [k for k in REQUIRED if k not in values]
        if missing:
            raise KeyError(missing[0])
        if values.get("support") is not None:
            values["support"] = _support(values["support"])
        return cls(**values)


def _required(cls: type) -> tuple[str, ...]:
    """A dataclass's fields without a default: what a file must hold to build it."""
    return tuple(
        f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING
    )


REQUIRED = _required(PolicyMetadata)  # the network's fields
# Fields ``eval`` needs beyond the network (``load_policy`` asks for them with the model).
EVAL_FIELDS = (*REQUIRED, "gamma")


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _numbers(x: Any) -> bool:
    return isinstance(x, list) and all(_number(v) for v in x)


def _count(x: Any, most: int | None = None) -> bool:
    """An int (not a bool) ≥ 1, and ≤ ``most`` if given."""
    ok = isinstance(x, int) and not isinstance(x, bool) and x >= 1
    return ok and (most is None or x <= most)


def _text(x: Any) -> bool:
    return isinstance(x, str)


def _maybe(check: Callable[[Any], bool]) -> Callable[[Any], bool]:
    return lambda x: x is None or check(x)


def _texts(x: Any) -> bool:
    return isinstance(x, list) and all(isinstance(v, str) for v in x)


def _object(x: Any) -> bool:
    return isinstance(x, dict)


def _gamma(x: Any) -> bool:
    return _number(x) and 0 <= x < 1  # FitConfig's range: γ = 0 is a one-step fit


def _numbers_by_name(x: Any) -> bool:
    return isinstance(x, dict) and all(_number(v) for v in x.values())


def _floats_by_name(x: Any) -> bool:
    """Numbers that may be NaN or ±inf (a diagnostic a model could not evaluate)."""
    return isinstance(x, dict) and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in x.values()
    )


SUPPORT_CHECKS: dict[str, Callable[[Any], bool]] = {
    "h": _numbers,
    "log_tau": _number,
    "width": _number,
    "pessimism": _number,
    "halt_value": _number,
    "log_tau_start": _number,
    "top_value": _maybe(_number),
    "off_data": _maybe(_number),
    "j_hat_state_bandwidth": _maybe(_floats_by_name),
    "start_distance": _maybe(_number),
}


def _support_ok(x: Any) -> bool:
    return (
        isinstance(x, dict)
        and all(k in x for k in _required(SupportRecord))
        and all(SUPPORT_CHECKS[k](v) for k, v in x.items() if k in SUPPORT_CHECKS)
    )


def _support(x: dict[str, Any]) -> SupportRecord:
    return SupportRecord(**{k: v for k, v in x.items() if k in SUPPORT_CHECKS})


# Per field of ``PolicyMetadata``: what its JSON value must be (a test checks every field
# has one).
CHECKS: dict[str, Callable[[Any], bool]] = {
    "task": _text,
    "variant": lambda x: x in ("d", "s"),
    "obs_dim": _count,
    "act_dim": _count,
    "action_low": _numbers,
    "action_high": _numbers,
    "gamma": _maybe(_gamma),
    "model_step": _count,
    "mirrored": lambda x: isinstance(x, bool),
    "env_id": _maybe(_text),
    "env_kwargs": _object,
    "state_labels": _texts,
    "h_s": _numbers,
    "h_a": _numbers,
    "action_widening": _numbers,
    "gradient": _maybe(lambda x: x in ("adjusted", "exact")),
    "state_share": _maybe(_numbers),
    "k": _maybe(_count),
    "kernel_dtype": _maybe(_text),
    "candidates": _maybe(_count),
    "n": _maybe(_count),
    "data_fingerprint": _maybe(_text),
    "data_files": _texts,
    "j_hat": _maybe(_number),
    "history": lambda x: isinstance(x, list) and all(_numbers_by_name(e) for e in x),
    "stop_reason": _maybe(_text),
    "backtracks": lambda x: isinstance(x, int) and not isinstance(x, bool) and x >= 0,
    "warnings": _texts,
    "config": lambda x: _object(x) and ("mc_policy" not in x or _count(x["mc_policy"], 1000)),
    "support": _maybe(_support_ok),
    "selection": _object,
    "truncation_bound": _object,
    "solver": _object,
    "timing": _numbers_by_name,
    "package_version": _maybe(_text),
    "created_at": _maybe(_text),
}
