"""Material classifier: thresholds, hysteresis, fail-safe debounce."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from gateway.classifier import HUMAN, METAL, NONE, MaterialClassifier
from protocol import units

ENTER, EXIT = -1500.0, -1000.0


def clf(debounce: int = 3) -> MaterialClassifier:
    return MaterialClassifier(ENTER, EXIT, 150.0, 80.0, debounce)


def feed(c: MaterialClassifier, samples: list[tuple[bool, float]]) -> list[str]:
    return [c.update(p, s) for p, s in samples]


def test_nothing_present_is_none_whatever_the_inductance() -> None:
    c = clf()
    assert feed(c, [(False, -5000.0)] * 5 + [(False, 500.0)] * 5) == [NONE] * 10


def test_object_appears_as_human_at_once_even_if_inductance_is_ambiguous() -> None:
    c = clf()
    assert c.update(True, 0.0) == HUMAN
    assert not c.confirmed  # the safe default, not an inductive verdict
    assert c.update(True, 200.0) == HUMAN
    assert c.confirmed


def test_metal_needs_debounce_consecutive_samples() -> None:
    c = clf(debounce=3)
    out = feed(c, [(True, 0.0), (True, -2000.0), (True, -2000.0), (True, -2000.0)])
    assert out == [HUMAN, HUMAN, HUMAN, METAL]
    c = clf(debounce=3)
    # interrupted run: the count restarts
    out = feed(c, [(True, -2000.0), (True, -2000.0), (True, 0.0), (True, -2000.0),
                   (True, -2000.0), (True, -2000.0)])
    assert out == [HUMAN, HUMAN, HUMAN, HUMAN, HUMAN, METAL]


def test_metal_hysteresis_between_enter_and_exit_thresholds() -> None:
    c = clf(debounce=1)
    assert c.update(True, -1600.0) == METAL
    # between exit and enter: stays metal
    assert c.update(True, -1200.0) == METAL
    # above exit: back to human at once (the safe direction)
    assert c.update(True, -900.0) == HUMAN
    # between the thresholds from the human side: stays human
    assert c.update(True, -1200.0) == HUMAN


def test_leaving_needs_debounce_but_metal_to_human_is_immediate() -> None:
    c = clf(debounce=3)
    feed(c, [(True, -2000.0)] * 4)
    assert c.material == METAL
    assert feed(c, [(False, 0.0), (False, 0.0), (False, 0.0)]) == [METAL, METAL, NONE]


def test_default_thresholds_fit_the_sensor_physics() -> None:
    # the firmware model's inductive response (firmware_sim.sensor_model): metal is seen
    # well before contact, a human never reads as metal, and temperature drift of a few
    # degrees (25 ppm/degC) never makes metal of a human
    from firmware_sim import sensor_model as sm

    c = MaterialClassifier()
    metal_ppm_at_40 = -sm.IND_METAL_K * 1e6 * math.exp(-40.0 / sm.IND_METAL_DECAY_MM)
    assert metal_ppm_at_40 < c.metal_enter
    human_at_0 = sm.IND_HUMAN_STRAY_PF / (units.IND_TANK_F * 1e12) * 1e6
    assert human_at_0 > c.human_enter and human_at_0 - 5 * 25.0 > c.metal_enter
    assert -5 * sm.IND_TEMPCO_PPM_PER_C > c.metal_enter
    assert 10 * units.IND_NOISE_PPM < c.human_enter


def test_reset() -> None:
    c = clf()
    c.update(True, 0.0)
    c.reset()
    assert c.material == NONE and not c.confirmed


@given(st.lists(st.tuples(st.booleans(), st.floats(-5000.0, 5000.0)), max_size=60),
       st.integers(1, 5))
def test_properties_over_random_sequences(samples: list[tuple[bool, float]],
                                          n: int) -> None:
    c = clf(debounce=n)
    prev = NONE
    run_metal = 0
    run_absent = 0
    for present, shift in samples:
        run_metal = run_metal + 1 if present and shift < ENTER else 0
        run_absent = run_absent + 1 if not present else 0
        m = c.update(present, shift)
        # present object -> never "none"
        if present:
            assert m != NONE
        # becoming metal needs n consecutive metal samples (from human or none)
        if m == METAL and prev != METAL:
            assert run_metal >= n
        # becoming none needs n consecutive absent samples
        if m == NONE and prev != NONE:
            assert run_absent >= n
        # while metal, a shift above the exit threshold turns it human at once
        if present and shift >= EXIT:
            assert m == HUMAN
        prev = m


def test_bad_parameters() -> None:
    with pytest.raises(ValueError):
        MaterialClassifier(-1000.0, -1500.0)  # enter above exit: no hysteresis
    with pytest.raises(ValueError):
        MaterialClassifier(human_enter_ppm=50.0, human_exit_ppm=80.0)
    with pytest.raises(ValueError):
        MaterialClassifier(debounce=0)
