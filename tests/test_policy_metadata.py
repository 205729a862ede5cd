"""The policy file's typed metadata: every field checked at load, a lossless JSON round trip."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from nopg_cli.policy_metadata import CHECKS, REQUIRED, PolicyMetadata, SupportRecord

MINIMAL = {
    "task": "mountaincar",
    "variant": "d",
    "obs_dim": 2,
    "act_dim": 1,
    "action_low": [-1.0],
    "action_high": [1.0],
}
JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner),
    max_leaves=6,
)


def test_every_field_has_a_check():
    assert set(CHECKS) == {f.name for f in dataclasses.fields(PolicyMetadata)}
    assert set(REQUIRED) <= set(CHECKS)


def test_round_trip_through_json_is_lossless():
    meta = PolicyMetadata(
        **MINIMAL,
        gamma=0.99,
        k=12,
        history=[{"j_hat": -3.5, "step": 1.0}],
        support=SupportRecord(
            h=[0.3],
            log_tau=-2.0,
            width=1.0,
            pessimism=1.0,
            halt_value=-100.0,
            j_hat_state_bandwidth={"0.7": -50.0},
        ),
        selection={"chosen": "pessimistic"},
    )
    again = PolicyMetadata.from_dict(json.loads(json.dumps(meta.to_dict())))
    assert again == meta and isinstance(again.support, SupportRecord)


def test_only_the_networks_fields_are_required_and_unknown_keys_are_ignored():
    assert PolicyMetadata.from_dict({**MINIMAL, "from_the_future": 1}) == PolicyMetadata(**MINIMAL)
    for key in REQUIRED:
        with pytest.raises(KeyError, match=key):
            PolicyMetadata.from_dict({k: v for k, v in MINIMAL.items() if k != key})


@pytest.mark.parametrize(
    "key, value",
    [
        ("variant", "x"),
        ("obs_dim", 0),
        ("obs_dim", True),
        ("gamma", 1.5),
        ("k", 2.5),
        ("j_hat", float("nan")),
        ("warnings", [1]),
        ("support", {"h": [0.1]}),
        ("timing", {"a": "b"}),
    ],
)
def test_a_wrong_type_is_refused_naming_the_field(key, value):
    with pytest.raises(ValueError, match=repr(key)):
        PolicyMetadata.from_dict({**MINIMAL, key: value})


@given(key=st.sampled_from(sorted(CHECKS)), value=JSON)
def test_any_json_value_is_accepted_as_typed_or_refused(key, value):
    """Generated values for any field: either a ValueError naming it, or metadata whose
    field holds exactly that value (no other exception, no conversion)."""
    try:
        meta = PolicyMetadata.from_dict({**MINIMAL, key: value})
    except ValueError as e:
        assert repr(key) in str(e)
        return
    got = getattr(meta, key)
    if isinstance(got, SupportRecord):  # its keys it knows, each as given
        assert all(value[k] == v for k, v in dataclasses.asdict(got).items() if k in value)
    else:
        assert got == value


def test_what_fit_may_write_loads_back():
    """γ = 0 (FitConfig allows it) and a bandwidth-sensitivity Ĵ the model could not
    evaluate (NaN) are what a fit can write: both load."""
    meta = PolicyMetadata.from_dict(
        {
            **MINIMAL,
            "gamma": 0.0,
            "support": {"h": [0.1], "log_tau": -1.0, "width": 1.0, "pessimism": 1.0,
                        "halt_value": -5.0, "j_hat_state_bandwidth": {"0.7": float("nan")}},
        }
    )  # fmt: skip
    assert meta.gamma == 0.0 and meta.support is not None
    assert math.isnan(meta.support.j_hat_state_bandwidth["0.7"])
