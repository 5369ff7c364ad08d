"""firmware_sim.sensor_model: the physics the simulated boards report."""

from __future__ import annotations

import dataclasses
import statistics

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import Calibration
from firmware_sim import sensor_model as sm
from protocol import units

CAL = Calibration()


def model(seed: int = 0, noise: bool = True, cal: Calibration = CAL) -> sm.SensorModel:
    rng = np.random.default_rng(seed)
    p = sm.SensorParams.from_calibration(cal, rng)
    if not noise:
        p = dataclasses.replace(p, cap_noise_ff=0.0, ind_noise_ppm=0.0)
    return sm.SensorModel(p, rng)


QUIET = model(noise=False)
distances = st.floats(0.0, 200.0, allow_nan=False)
materials = st.sampled_from(["human", "metal", "plastic"])


@given(materials, distances, distances)
def test_capacitance_falls_with_distance(mat, d1, d2):
    lo, hi = sorted((d1, d2))
    assert QUIET.cap_ff(lo, mat) >= QUIET.cap_ff(hi, mat)
    # and the word rises (less capacitance = higher frequency)
    assert QUIET.sample(lo, mat)[0] <= QUIET.sample(hi, mat)[0]


@given(distances)
def test_material_ordering(d):
    base = QUIET.cap_ff(None, "none")
    metal, human, plastic = (QUIET.cap_ff(d, m) - base for m in ("metal", "human", "plastic"))
    assert metal > human > plastic > 0
    assert human >= 5 * plastic  # metal > human >> plastic


@given(materials, st.floats(200.001, 1e4, allow_nan=False), st.integers(0, 2**31))
def test_nothing_beyond_200_mm(mat, d, seed):
    a, b = model(seed), model(seed)
    assert a.sample(d, mat) == b.sample(None, "none")
    assert QUIET.cap_ff(d, mat) == QUIET.cap_ff(None, "none")
    assert QUIET.ind_uh(d, mat) == QUIET.ind_uh(None, "none")


def test_the_curve_is_the_configured_calibration():
    cal = Calibration(cap_baseline_ff=7500.0,
                      cap_amplitude_ff={"human": 300.0, "metal": 1200.0, "plastic": 20.0},
                      cap_decay_mm=30.0)
    m = model(noise=False, cal=cal)
    for mat, a in cal.cap_amplitude_ff.items():
        for d in (0.0, 15.0, 60.0, 150.0):
            raw = m.sample(d, mat)[0]
            got = units.cap_raw_to_ff(raw) - 7500.0
            assert got == pytest.approx(a * np.exp(-d / 30.0), abs=units.cap_lsb_ff())
    assert units.cap_raw_to_ff(m.sample(None, "none")[0]) == pytest.approx(
        7500.0, abs=units.cap_lsb_ff())


def test_human_at_200_mm_is_above_the_noise():
    shift = QUIET.cap_ff(200.0, "human") - QUIET.cap_ff(None, "none")
    assert shift > 10 * units.CAP_NOISE_FF


def test_noise_level():
    m = model(seed=3)
    cap = [units.cap_raw_to_ff(m.sample(None, "none")[0]) for _ in range(4000)]
    # 0.3 fF RMS plus the quantisation of one count (LSB / sqrt 12)
    expected = (units.CAP_NOISE_FF**2 + units.cap_lsb_ff()**2 / 12) ** 0.5
    assert statistics.pstdev(cap) == pytest.approx(expected, rel=0.08)
    base_ind = m.sample(None, "none")[1]
    ind = [units.ind_shift_ppm(m.sample(None, "none")[1], base_ind) for _ in range(4000)]
    expected = (units.IND_NOISE_PPM**2 + units.ind_lsb_ppm()**2 / 12) ** 0.5
    assert statistics.pstdev(ind) == pytest.approx(expected, rel=0.1)


def test_inductance_metal_falls_short_range_human_rises_slightly():
    l0 = QUIET.ind_uh(None, "none")
    assert QUIET.ind_uh(0.0, "metal") == pytest.approx(l0 * (1 - sm.IND_METAL_K))
    assert (QUIET.ind_uh(10.0, "metal") / l0 - 1) * 1e6 < -10_000
    # sensitivity gone beyond a few tenths of the coil diameter
    assert abs(QUIET.ind_uh(100.0, "metal") / l0 - 1) * 1e6 < units.IND_NOISE_PPM
    for d in (0.0, 20.0, 100.0):
        ppm = (QUIET.ind_uh(d, "human") / l0 - 1) * 1e6
        assert 0 < ppm < 1000
    # the human's effect reaches further than the metal's
    assert QUIET.ind_uh(80.0, "human") / l0 - 1 > abs(QUIET.ind_uh(80.0, "metal") / l0 - 1)
    assert QUIET.ind_uh(5.0, "plastic") == l0


@given(st.sampled_from(["human", "metal", "plastic", "none"]),
       st.one_of(st.none(), st.floats(-10.0, 400.0, allow_nan=False)),
       st.floats(-20.0, 60.0, allow_nan=False))
def test_sample_is_the_reference_physics(mat, d, temp):
    cap, ind, flags = QUIET.sample(d, mat, temp)
    assert cap == units.cap_ff_to_raw(QUIET.cap_ff(d, mat, temp))
    assert ind == units.ind_uh_to_raw(QUIET.ind_uh(d, mat, temp))
    assert flags == 0


@given(materials, distances, distances)
def test_inductive_words_monotonic(mat, d1, d2):
    lo, hi = sorted((d1, d2))
    if mat == "metal":  # L falls near metal: frequency up, word up
        assert QUIET.sample(lo, mat)[1] >= QUIET.sample(hi, mat)[1]
    elif mat == "human":
        assert QUIET.sample(lo, mat)[1] <= QUIET.sample(hi, mat)[1]


def test_baseline_drifts_with_temperature():
    c25, c35 = QUIET.cap_ff(None, "none", 25.0), QUIET.cap_ff(None, "none", 35.0)
    assert c35 - c25 == pytest.approx(10 * sm.CAP_TEMPCO_FF_PER_C)
    l25, l35 = QUIET.ind_uh(None, "none", 25.0), QUIET.ind_uh(None, "none", 35.0)
    assert (l35 / l25 - 1) * 1e6 == pytest.approx(10 * sm.IND_TEMPCO_PPM_PER_C, rel=1e-3)
    r25, r35 = QUIET.baseline_raw(25.0), QUIET.baseline_raw(35.0)
    assert r35[0] < r25[0] and r35[1] < r25[1]


def test_boards_differ_and_seeds_repeat():
    a, b, c = model(1), model(1), model(2)
    sa = [a.sample(50.0, "human") for _ in range(50)]
    assert sa == [b.sample(50.0, "human") for _ in range(50)]
    assert sa != [c.sample(50.0, "human") for _ in range(50)]
    assert a.p.cap_parasitic_ff != c.p.cap_parasitic_ff


@settings(max_examples=50)
@given(st.floats(-50, 0, allow_nan=False), materials)
def test_negative_distance_is_contact(d, mat):
    assert QUIET.cap_ff(d, mat) == QUIET.cap_ff(0.0, mat)


def test_extreme_capacitance_saturates_with_a_flag():
    p = dataclasses.replace(QUIET.p, cap_amplitude_ff={"human": 1e12, "metal": 1.0,
                                                       "plastic": 1.0})
    m = sm.SensorModel(p, np.random.default_rng(0))
    cap, ind, flags = m.sample(0.0, "human")
    assert cap == 0 and flags == 0x01  # cap_watchdog: no oscillation
    assert m.sample(None, "none")[2] == 0


def test_sampling_the_noise_block_refills():
    m = model(seed=5)
    vals = {m.sample(None, "none") for _ in range(sm.SensorModel.NOISE_BLOCK + 10)}
    assert len(vals) > 10
