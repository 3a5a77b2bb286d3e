"""The methods' parameter dataclasses: one name for one meaning across WSAC, SMSM and IEPF."""

from __future__ import annotations

import dataclasses

import pytest

from mapping.iepf import IEPFParams
from mapping.smsm import SMSMParams
from mapping.wsac import WSACParams

PARAMS = (WSACParams, SMSMParams, IEPFParams)
#: Fields every method has, with the same meaning and the same default.
SHARED = ("sigma", "min_range", "min_points", "free_space_sigmas")


def defaults(cls) -> dict:
    return {f.name: getattr(cls(), f.name) for f in dataclasses.fields(cls) if f.init}


@pytest.mark.parametrize("name", SHARED)
def test_shared_fields_have_the_same_default_in_every_method(name):
    values = {cls.__name__: defaults(cls).get(name, "missing") for cls in PARAMS}
    assert len(set(values.values())) == 1, values


@pytest.mark.parametrize("cls", [SMSMParams, IEPFParams])
def test_baselines_have_no_gap_rule_and_no_second_merge_sigma(cls):
    # Segments are cut by the free-space rule only; WSAC's merge_sigma is in sigmas, so SMSM
    # must not have a field of that name in metres.
    fields = set(defaults(cls))
    assert not fields & {"min_line_points", "segment_gap", "segment_index_gap", "merge_sigma"}
    assert "min_split_points" in fields


@pytest.mark.parametrize("cls", PARAMS)
@pytest.mark.parametrize(("name", "bad", "accepted"), [
    ("sigma", 0.0, "> 0 (metres)"),
    ("min_range", -0.01, ">= 0 (metres)"),
    ("min_points", 1, "an int >= 2"),
    ("free_space_sigmas", 0.0, "> 0 (sigmas)"),
])
def test_a_bad_shared_value_names_the_field_and_the_accepted_values(cls, name, bad, accepted):
    with pytest.raises(ValueError) as err:
        cls(**{name: bad})
    assert str(err.value) == f"{cls.__name__}.{name} must be {accepted}, got {bad!r}"


@pytest.mark.parametrize("cls", [SMSMParams, IEPFParams])
def test_a_bad_min_split_points_names_the_field(cls):
    with pytest.raises(ValueError, match=rf"^{cls.__name__}\.min_split_points must be an int >= 2, got 1$"):
        cls(min_split_points=1)
