"""Approach speed estimator (alpha-beta filter)."""

from __future__ import annotations

import random

import pytest
from hypothesis import given
from hypothesis import strategies as st

from gateway.speed import ApproachSpeed


@given(v=st.floats(-1500.0, 1500.0), d0=st.floats(50.0, 200.0),
       dt=st.floats(0.005, 0.2))
def test_constant_speed_is_tracked_exactly(v: float, d0: float, dt: float) -> None:
    s = ApproachSpeed(max_gap_s=0.5)
    out = 0.0
    for k in range(40):
        out = s.update(k * dt, d0 - v * k * dt)
    assert out == pytest.approx(v, abs=1e-6 * max(1.0, abs(v)))


def test_noise_is_smoothed() -> None:
    rng = random.Random(1)
    s = ApproachSpeed()
    v = 300.0
    outs = []
    for k in range(300):
        t = k * 0.01
        outs.append(s.update(t, 200.0 - v * t * 0.5 + rng.gauss(0.0, 1.0)))
    tail = outs[100:]
    mean = sum(tail) / len(tail)
    assert mean == pytest.approx(150.0, abs=10.0)
    # 1 mm noise differentiated over 10 ms would be ~140 mm/s RMS; filtered, far less
    rms = (sum((x - mean) ** 2 for x in tail) / len(tail)) ** 0.5
    assert rms < 40.0


def test_no_obstacle_is_zero_and_restarts() -> None:
    s = ApproachSpeed()
    for k in range(10):
        s.update(k * 0.01, 100.0 - k)
    assert s.update(0.1, None) == 0.0
    # the first sample after a gap gives 0, not a stale rate
    assert s.update(0.11, 50.0) == 0.0


def test_jump_restarts_instead_of_spiking() -> None:
    s = ApproachSpeed(max_jump_mm=20.0, max_speed_mm_s=2000.0)
    for k in range(10):
        s.update(k * 0.01, 150.0)
    assert s.update(0.10, 60.0) == 0.0  # a new object 90 mm nearer in 10 ms


def test_gap_restarts() -> None:
    s = ApproachSpeed(max_gap_s=0.1)
    for k in range(10):
        s.update(k * 0.01, 150.0 - k)
    assert s.update(1.0, 140.0) == 0.0


def test_curve_shift_is_not_motion() -> None:
    s = ApproachSpeed()
    for k in range(20):
        s.update(k * 0.01, 100.0)
    s.shift(34.0)  # the same object now read with another curve, 34 mm farther
    assert s.update(0.20, 134.0) == pytest.approx(0.0, abs=1e-9)


def test_repeated_timestamp_does_not_divide_by_zero() -> None:
    s = ApproachSpeed()
    s.update(0.0, 100.0)
    s.update(0.01, 99.0)
    s.update(0.02, 98.0)
    assert s.update(0.02, 97.0) == pytest.approx(100.0, rel=0.5)


def test_bad_parameters() -> None:
    with pytest.raises(ValueError):
        ApproachSpeed(alpha=1.5)
    with pytest.raises(ValueError):
        ApproachSpeed(beta=0.0)
