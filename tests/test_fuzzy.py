"""Fuzzy damping (Fig. 8) against scikit-fuzzy, hand-computed cases and properties."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import skfuzzy as fuzz
from hypothesis import example, given, settings
from hypothesis import strategies as st

from controller import fuzzy as F

# --- scikit-fuzzy reference -------------------------------------------------------
# skfuzzy's ControlSystem needs networkx, which this venv lacks; its functional API is
# the same Mamdani machinery (trapmf / interp_membership / fmin / fmax / defuzz), used
# the way its documented "tipping problem" example does.  Fine universes so that the
# reference itself is accurate to ~1e-4.

U_D = np.linspace(*F.DISTANCE_MM, 401)
U_R = np.linspace(*F.ROBOT_SPEED_M_S, 241)
U_O = np.linspace(*F.OBSTACLE_SPEED_MM_S, 401)
U_A = np.linspace(*F.ALPHA, 2001)
_C = F.output_centers()
_H = _C[1] - _C[0]
MF_D = {k: fuzz.trapmf(U_D, list(v)) for k, v in F.DISTANCE_TERMS.items()}
MF_R = {k: fuzz.trapmf(U_R, list(v)) for k, v in F.ROBOT_SPEED_TERMS.items()}
MF_O = {k: fuzz.trapmf(U_O, list(v)) for k, v in F.OBSTACLE_SPEED_TERMS.items()}
MF_A = {k: fuzz.trimf(U_A, [c - _H, c, c + _H]) for k, c in zip(F.OUTPUT_TERMS, _C,
                                                                strict=True)}


def skfuzzy_ratio(d: float, r: float, o: float) -> float:
    d = min(max(d, U_D[0]), U_D[-1])
    r = min(max(r, U_R[0]), U_R[-1])
    o = min(max(o, U_O[0]), U_O[-1])
    agg = np.zeros_like(U_A)
    for dn, rn, on, out in F.rules():
        s = min(fuzz.interp_membership(U_D, MF_D[dn], d),
                fuzz.interp_membership(U_R, MF_R[rn], r),
                fuzz.interp_membership(U_O, MF_O[on], o))
        agg = np.fmax(agg, np.fmin(s, MF_A[out]))
    return float(fuzz.defuzz(U_A, agg, "centroid"))


GRID_D = [0.0, 20.0, 40.0, 55.0, 70.0, 80.0, 95.0, 110.0, 130.0, 150.0, 175.0, 200.0]
GRID_R = [0.0, 0.15, 0.25, 0.3, 0.4, 0.5, 0.8, 1.2]
GRID_O = [-500.0, -150.0, -100.0, -40.0, 0.0, 30.0, 75.0, 100.0, 250.0, 500.0]


@pytest.fixture(scope="module")
def fz() -> F.FuzzyDamping:
    return F.FuzzyDamping()


@pytest.fixture(scope="module")
def reference_grid() -> tuple[np.ndarray, np.ndarray]:
    pts = np.array(list(itertools.product(GRID_D, GRID_R, GRID_O)))
    ref = np.array([skfuzzy_ratio(*p) for p in pts])
    return pts, ref


def test_matches_skfuzzy_on_a_grid(fz: F.FuzzyDamping, reference_grid) -> None:
    pts, ref = reference_grid
    ours = np.array([fz.ratio(*p) for p in pts])
    err = np.abs(ours - ref)
    # exact up to the reference's own 2001-point output grid: 1.2e-6 measured
    assert err.max() <= 1e-5, pts[int(np.argmax(err))]
    # and the grid really exercises the output range, not one corner of it
    assert ref.min() < 1.2 and ref.max() > 2.8


def test_batch_matches_scalar_and_skfuzzy(fz: F.FuzzyDamping, reference_grid) -> None:
    pts, ref = reference_grid
    batch = fz.ratios(pts[:, 0], pts[:, 1], pts[:, 2])
    # the scalar path is exact, the batch path integrates on a 401-point grid: 3.3e-5
    # from either measured
    assert np.abs(batch - ref).max() <= 5e-5
    assert np.abs(batch - [fz.ratio(*p) for p in pts]).max() <= 5e-5


@settings(max_examples=60, deadline=None)
@given(st.floats(0, 200), st.floats(0, 1.2), st.floats(-500, 500))
def test_matches_skfuzzy_anywhere(d: float, r: float, o: float) -> None:
    assert abs(F.FuzzyDamping().ratio(d, r, o) - skfuzzy_ratio(d, r, o)) <= 1e-5


# --- the rule table, written out independently of the module ----------------------
# Fig. 8 (Sec. III-D): 3 inputs, 18 rules, 9 output terms.  The figure's table is not in
# the paper's text; its caption and Sec. III-D fix the direction of every rule: damping
# low when the obstacle is close or approaching or the robot fast, high when the
# obstacle is far or receding and the robot slow.  The paper names two obstacle-speed
# terms (approaching, receding) yet counts 18 rules; the project adds "still" (a static
# obstacle, docs/controller.md "18 rules = 3 x 2 x 3").  The table below is
# docs/controller.md's, typed in here by hand, not computed from the module's scores.

OUT = ("very low", "low", "slightly low", "mid-", "mid", "mid+", "slightly high", "high",
       "very high")
FIG8 = {  # (distance, robot speed): (approaching, still, receding)
    ("very close", "dangerous"): ("very low", "low", "mid-"),
    ("very close", "safe"): ("low", "slightly low", "mid"),
    ("close", "dangerous"): ("slightly low", "mid-", "mid+"),
    ("close", "safe"): ("mid-", "mid", "slightly high"),
    ("normal", "dangerous"): ("mid", "mid+", "high"),
    ("normal", "safe"): ("mid+", "slightly high", "very high"),
}
OBSTACLE = ("approaching", "still", "receding")
# A point inside each term's core (membership 1 there, 0 for every other term of the
# same input; docs/controller.md's trapezoids), so exactly one rule fires, fully.
CORE = {"very close": 20.0, "close": 95.0, "normal": 180.0, "safe": 0.1, "dangerous": 0.8,
        "approaching": 300.0, "still": 0.0, "receding": -300.0}
# Output terms: triangles peaking at 1.0, 1.25, ..., 3.0 (alpha; "mid" = Table I's 2.0),
# each reaching 0 at its neighbours' peaks.  One term clipped at 1 alone: its centroid,
# the peak for the symmetric inner ones, 1 + 0.25/3 and 3 - 0.25/3 for the half
# triangles at the ends of the universe.
CENTROID = dict(zip(OUT, [1.0 + 0.25 / 3] + [1.0 + 0.25 * i for i in range(1, 8)]
                    + [3.0 - 0.25 / 3], strict=True))


def _name(term: str) -> str:
    return term.replace("_", " ").replace("mid minus", "mid-").replace("mid plus", "mid+")


def test_rule_base_is_fig8s_table() -> None:
    table = {(dn, rn, on): out for (dn, rn), outs in FIG8.items()
             for on, out in zip(OBSTACLE, outs, strict=True)}
    assert len(table) == 18
    module = {(_name(dn), _name(rn), _name(on)): _name(out) for dn, rn, on, out in F.rules()}
    assert module == table
    assert [_name(t) for t in F.OUTPUT_TERMS] == list(OUT)


def test_each_rule_alone_gives_its_output_terms_centroid(fz: F.FuzzyDamping) -> None:
    # the whole inference (memberships, rule strengths, aggregation, centroid), one rule
    # at a time, against the table
    for (dn, rn), outs in FIG8.items():
        for on, out in zip(OBSTACLE, outs, strict=True):
            got = fz.ratio(CORE[dn], CORE[rn], CORE[on])
            assert got == pytest.approx(CENTROID[out], abs=1e-12), (dn, rn, on, out)


def test_fig8_table_follows_the_papers_rules() -> None:
    # Sec. III-D / Fig. 8's caption, checked on the typed-in table: a closer obstacle, a
    # faster robot or a faster approaching obstacle never raises the damping, and each
    # strictly lowers it somewhere; the extremes are very low and very high.
    rank = {(dn, rn, on): OUT.index(out) for (dn, rn), outs in FIG8.items()
            for on, out in zip(OBSTACLE, outs, strict=True)}
    dist, robot = ("very close", "close", "normal"), ("dangerous", "safe")
    for (dn, rn, on), r in rank.items():
        i, j, k = dist.index(dn), robot.index(rn), OBSTACLE.index(on)
        if i + 1 < 3:
            assert r < rank[(dist[i + 1], rn, on)]
        if j + 1 < 2:
            assert r < rank[(dn, robot[j + 1], on)]
        if k + 1 < 3:
            assert r < rank[(dn, rn, OBSTACLE[k + 1])]
    assert rank[("very close", "dangerous", "approaching")] == 0
    assert rank[("normal", "safe", "receding")] == 8


# --- hand-computed cases ----------------------------------------------------------

def test_single_rule_corners(fz: F.FuzzyDamping) -> None:
    # very close, dangerous, approaching: only "very low" fires, fully.  Its triangle
    # peaks at the universe's lower end, so the shape is a right triangle on
    # [1.0, 1.25] with centroid 1.0 + 0.25 / 3.
    assert fz.ratio(0.0, 1.0, 300.0) == pytest.approx(1.0 + 0.25 / 3, abs=1e-4)
    # normal, safe, receding: "very high" alone: 3.0 - 0.25 / 3
    assert fz.ratio(200.0, 0.0, -300.0) == pytest.approx(3.0 - 0.25 / 3, abs=1e-4)
    # close, safe, still: "mid", a whole symmetric triangle around 2.0 (Table I's alpha)
    assert fz.ratio(100.0, 0.1, 0.0) == pytest.approx(2.0, abs=1e-9)


def test_two_rules_half_each(fz: F.FuzzyDamping) -> None:
    # obstacle speed 50 mm/s is half "still", half "approaching": rules (close, safe,
    # still) -> mid and (close, safe, approaching) -> mid-minus, both at 0.5.  The
    # aggregate is symmetric about the midpoint of their peaks, 1.875.
    assert fz.ratio(100.0, 0.0, 50.0) == pytest.approx(1.875, abs=1e-9)


def test_activations_by_hand(fz: F.FuzzyDamping) -> None:
    # d = 60: very close 0.5, close 0.5; r = 0.375: safe 0.5, dangerous 0.5;
    # o = -50: receding 0.5, still 0.5.  Every rule over these fires at 0.5.
    act = fz.activations(60.0, 0.375, -50.0)
    fired = {F.OUTPUT_TERMS.index(out) for dn, rn, on, out in F.rules()
             if dn in ("very_close", "close") and rn in ("safe", "dangerous")
             and on in ("receding", "still")}
    for c in range(9):
        assert act[c] == pytest.approx(0.5 if c in fired else 0.0)


# --- structure and properties ------------------------------------------------------

def test_rule_base_is_the_complete_18_rule_table() -> None:
    rs = F.rules()
    assert len(rs) == 18
    assert len({r[:3] for r in rs}) == 18          # every combination exactly once
    assert {r[3] for r in rs} == set(F.OUTPUT_TERMS)  # all 9 categories used
    lookup = {r[:3]: F.OUTPUT_TERMS.index(r[3]) for r in rs}
    assert lookup[("very_close", "dangerous", "approaching")] == 0
    assert lookup[("normal", "safe", "receding")] == 8


def test_each_input_partitions_unity() -> None:
    for terms, lo, hi in ((F.DISTANCE_TERMS, *F.DISTANCE_MM),
                          (F.ROBOT_SPEED_TERMS, *F.ROBOT_SPEED_M_S),
                          (F.OBSTACLE_SPEED_TERMS, *F.OBSTACLE_SPEED_MM_S)):
        x = np.linspace(lo, hi, 997)
        total = sum(F.trapezoid(x, t) for t in terms.values())
        assert np.allclose(total, 1.0)


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e3, 1e3), st.floats(-5, 5), st.floats(-5e3, 5e3))
def test_output_always_in_range(d: float, r: float, o: float) -> None:
    a = F.FuzzyDamping().ratio(d, r, o)
    assert F.ALPHA[0] <= a <= F.ALPHA[1]


@settings(max_examples=100, deadline=None)
@given(st.floats(0, 200), st.floats(0, 200), st.floats(0, 1.2), st.floats(-500, 500))
def test_closer_obstacle_never_raises_damping(d1: float, d2: float, r: float,
                                              o: float) -> None:
    fz = F.FuzzyDamping()
    lo, hi = sorted((d1, d2))
    # within the centroid's resolution (test_faster_approach_never_raises_damping)
    assert fz.ratio(lo, r, o) <= fz.ratio(hi, r, o) + 1e-5


@settings(max_examples=100, deadline=None)
@given(st.floats(0, 200), st.floats(0, 1.2), st.floats(-500, 500), st.floats(-500, 500))
@example(41.0, 1.0, 0.0, 1.0)   # found by CI: +8.6e-6 from 0 to 1 mm/s
def test_faster_approach_never_raises_damping(d: float, r: float, o1: float,
                                              o2: float) -> None:
    # within the centroid's resolution on its output grid: the 1e-5 to which it agrees
    # with scikit-fuzzy's (above); a real rise of the damping is far larger than that
    fz = F.FuzzyDamping()
    lo, hi = sorted((o1, o2))
    assert fz.ratio(d, r, hi) <= fz.ratio(d, r, lo) + 1e-5


def test_inputs_outside_the_universe_are_clipped(fz: F.FuzzyDamping) -> None:
    assert fz.ratio(1e6, -3.0, -1e6) == fz.ratio(200.0, 0.0, -500.0)
    assert fz.ratio(-5.0, 9.0, 1e6) == fz.ratio(0.0, 1.2, 500.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_is_an_error(fz: F.FuzzyDamping, bad: float) -> None:
    for args in ((bad, 0.1, 0.0), (50.0, bad, 0.0), (50.0, 0.1, bad)):
        with pytest.raises(ValueError):
            fz.ratio(*args)


def test_grid_size_validated() -> None:
    with pytest.raises(ValueError):
        F.FuzzyDamping(grid_points=2)
