"""What a session hands out (app/session/views.py): the choices the app offers, a selection, and the
panel's number formatting."""

import dataclasses
from types import SimpleNamespace

import pytest

from app.session.views import (
    COLOR_BY,
    COORDINATES,
    ESTIMATES,
    OCCLUSION_CODES,
    Selection,
    finite_or_none,
    held_out_mean,
    mm_text,
)


def test_the_choices_are_the_documented_ones():
    assert COLOR_BY == ("deflection", "std", "error") and ESTIMATES == ("filtered", "smoothed")
    assert COORDINATES == ("deflection", "x", "y", "z") and len(OCCLUSION_CODES) == 5


def test_a_selection_is_frozen_and_defaults_to_the_policy():
    s = Selection()
    assert s.n_measurement is None and s.seed == 0
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.seed = 1


def test_numbers_for_the_panel():
    assert finite_or_none(float("nan")) is None and finite_or_none(float("inf")) is None and finite_or_none(None) is None
    assert finite_or_none(2) == 2.0
    assert mm_text(None) == "n/a" and mm_text(0.12345) == "0.123 mm"
    model = SimpleNamespace(metrics=SimpleNamespace(held_out=SimpleNamespace(mean=0.25)))
    assert held_out_mean(model) == 0.25 and held_out_mean(SimpleNamespace()) is None
    assert held_out_mean(SimpleNamespace(metrics=SimpleNamespace(held_out=SimpleNamespace(mean=None)))) is None
