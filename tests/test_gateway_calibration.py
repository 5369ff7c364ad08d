"""Calibration: the exponential curve, its inverse, thresholds and baselines."""

from __future__ import annotations

import math

import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from common.config import Calibration
from gateway.calibration import (
    BoardCalibration,
    capacitance_shift_ff,
    distance_mm,
)
from protocol import units

CAL = Calibration(cap_baseline_ff=8000.0, ind_baseline=1_900_000.0)
amplitudes = st.floats(5.0, 5000.0)
decays = st.floats(5.0, 200.0)


@given(d=st.floats(0.0, 200.0), a=amplitudes, lam=decays)
def test_inverse_recovers_distance_within_range(d: float, a: float, lam: float) -> None:
    shift = capacitance_shift_ff(d, a, lam)
    got = distance_mm(shift, a, lam, 200.0)
    assert got is not None
    assert got == pytest.approx(d, abs=1e-6 * max(1.0, d))


@given(d=st.floats(200.0 + 1e-3, 2000.0), a=amplitudes, lam=decays)
def test_beyond_max_range_is_no_obstacle(d: float, a: float, lam: float) -> None:
    assert distance_mm(capacitance_shift_ff(d, a, lam), a, lam, 200.0) is None


@given(shift=st.floats(-1e6, 1e6), a=amplitudes, lam=decays, thr=st.floats(0.0, 10.0))
def test_inverse_is_clamped_and_respects_threshold(shift: float, a: float, lam: float,
                                                   thr: float) -> None:
    got = distance_mm(shift, a, lam, 200.0, thr)
    if shift <= thr or shift <= 0:
        assert got is None
    if got is not None:
        assert 0.0 <= got <= 200.0
        assert shift > thr


@given(s1=st.floats(0.01, 5000.0), s2=st.floats(0.01, 5000.0), a=amplitudes, lam=decays)
def test_inverse_is_monotonic_more_capacitance_is_nearer(s1: float, s2: float, a: float,
                                                         lam: float) -> None:
    assume(s1 < s2)
    d1 = distance_mm(s1, a, lam, 1e9)
    d2 = distance_mm(s2, a, lam, 1e9)
    assert d1 is not None and d2 is not None
    assert d2 <= d1


@given(d=st.floats(0.0, 200.0))
def test_board_calibration_forward_and_inverse_per_material(d: float) -> None:
    bc = BoardCalibration(CAL, 200.0)
    for mat in ("human", "metal"):
        shift = bc.shift_for(d, mat)
        assert bc.distance(shift, mat) == pytest.approx(d, abs=1e-6 * max(1.0, d))


def test_human_curve_is_the_conservative_one() -> None:
    # the same capacitance shift reads nearer with the human curve (smaller amplitude):
    # a metal object read as human is reported nearer than it is, never farther
    bc = BoardCalibration(CAL, 200.0)
    for d in (10.0, 50.0, 100.0, 150.0):
        shift = bc.shift_for(d, "metal")
        d_h = bc.distance(shift, "human")
        assert d_h < d
        expected = d - CAL.cap_decay_mm * math.log(CAL.cap_amplitude_ff["metal"]
                                                   / CAL.cap_amplitude_ff["human"])
        assert d_h == pytest.approx(max(0.0, expected))


def test_presence_threshold_is_human_curve_at_max_range_or_noise() -> None:
    bc = BoardCalibration(CAL, 200.0, noise_ff=1.5)
    at_range = capacitance_shift_ff(200.0, CAL.cap_amplitude_ff["human"], CAL.cap_decay_mm)
    assert bc.threshold_ff == pytest.approx(max(1.5, at_range))
    assert not bc.present(bc.threshold_ff * 0.99, was_present=False)
    assert bc.present(bc.threshold_ff * 1.01, was_present=False)
    # hysteresis: once present, it stays until the lower exit threshold
    assert bc.present(bc.threshold_ff * 0.9, was_present=True)
    assert not bc.present(bc.exit_threshold_ff * 0.99, was_present=True)
    noisy = BoardCalibration(CAL, 200.0, noise_ff=50.0)
    assert noisy.threshold_ff == 50.0


def test_distance_of_present_object_clamps_to_range() -> None:
    bc = BoardCalibration(CAL, 200.0)
    assert bc.distance(1e-9, "human") == 200.0
    assert bc.distance(-5.0, "human") == 200.0
    assert bc.distance(1e9, "metal") == 0.0


def test_verify_compares_the_median_of_the_first_samples_and_adopts_nothing() -> None:
    base_ind = 1_900_000.0
    bc = BoardCalibration(Calibration(cap_baseline_ff=8000.0, ind_baseline=base_ind), 200.0,
                          verify_samples=5)
    samples = [(8000.0, 1_900_000), (8001.0, 1_900_010), (9999.0, 1_900_005),
               (7999.0, 1_899_990), (8000.5, 1_900_002)]
    got = [bc.verify(c, i, 2.0, 100.0) for c, i in samples]
    assert got == [None, None, None, None, True]  # the outlier 9999 does not move the median
    assert (bc.cap_baseline_ff, bc.ind_baseline_raw) == (8000.0, base_ind)
    # a median 2.5 fF above (a person at ~200 mm): disagrees
    assert [bc.verify(8002.5, 1_900_000, 2.0, 100.0) for _ in range(5)][-1] is False
    # inductance 1 per mille lower (metal near the coil): disagrees; ppm as units computes it
    lower = int(base_ind * (1 + 0.5e-3))  # a higher word is a lower inductance
    assert units.ind_shift_ppm(lower, base_ind) < -100.0
    assert [bc.verify(8000.0, lower, 2.0, 100.0) for _ in range(5)][-1] is False
    assert (bc.cap_baseline_ff, bc.ind_baseline_raw) == (8000.0, base_ind)


def test_verify_needs_a_baseline() -> None:
    bc = BoardCalibration(Calibration(), 200.0, verify_samples=1)
    assert not bc.ready and bc.verify(8000.0, 1_900_000, 2.0, 100.0) is None
    assert bc.cap_baseline_ff is None


def test_config_baseline_used_and_rebaseline_replaces_it() -> None:
    bc = BoardCalibration(CAL, 200.0)
    assert bc.ready and bc.cap_baseline_ff == 8000.0
    bc.set_baseline(8010.0, 1_900_100.0)
    assert (bc.cap_baseline_ff, bc.ind_baseline_raw) == (8010.0, 1_900_100.0)
    bc.set_baseline(None, float("nan"))
    assert (bc.cap_baseline_ff, bc.ind_baseline_raw) == (8010.0, 1_900_100.0)


def test_bad_parameters_rejected() -> None:
    with pytest.raises(ValueError):
        BoardCalibration(CAL, 200.0, verify_samples=0)
    with pytest.raises(ValueError):
        BoardCalibration(CAL, 200.0, exit_ratio=1.5)


def test_tracking_follows_slow_drift_and_freezes_when_paused() -> None:
    bc = BoardCalibration(CAL, 200.0, track_tau_s=10.0)
    t = 0.0
    drift_ff_s = 0.05  # ~0.03 fF/s is a board warming up (1.6 fF/degC)
    for k in range(6000):  # 60 s at 100 Hz
        t = k * 0.01
        bc.track(t, 8000.0 + drift_ff_s * t, 1_900_000 + int(0.5 * t))
    # a first-order tracker lags a ramp by rate * tau
    assert bc.cap_baseline_ff == pytest.approx(8000.0 + drift_ff_s * (t - 10.0), abs=0.1)
    assert bc.ind_baseline_raw == pytest.approx(1_900_000 + 0.5 * (t - 10.0), abs=1.5)
    frozen = bc.cap_baseline_ff
    bc.track_pause()
    bc.track(t + 5.0, 9000.0, 1)  # after a pause: restarts the clock, moves nothing
    assert bc.cap_baseline_ff == frozen


def test_tracking_ignores_gaps_and_can_be_disabled() -> None:
    bc = BoardCalibration(CAL, 200.0, track_tau_s=10.0)
    bc.track(0.0, 8000.0, 1_900_000)
    bc.track(1.0, 9000.0, 1_900_000)  # a 1 s gap: not a drift sample
    assert bc.cap_baseline_ff == 8000.0
    off = BoardCalibration(CAL, 200.0, track_tau_s=0.0)
    for k in range(100):
        off.track(k * 0.01, 8100.0, 1_900_000)
    assert off.cap_baseline_ff == 8000.0
