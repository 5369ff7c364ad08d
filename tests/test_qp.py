"""controller.qp: eq. 14 objective, eqs. 15-19 constraints, eq. 18 after the solve."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from common import config
from controller import qp
from controller.kinematics import Kinematics

LIM = qp.SafetyLimits()
I6 = np.eye(6)
BIG = np.full(6, 10.0)


def objective(J, xdot, w, mu, x):
    r = xdot - J @ x
    return 0.5 * float(r @ (w * r)) + 0.5 * mu * float(x @ x)


# ---------------------------------------------------------------------------
# Fixed cases, solved by hand


def test_unconstrained_is_damped_least_squares() -> None:
    s = qp.SafetyQP(mu=0.25)
    xdot = np.array([1.0, -0.5, 0.2, 0.0, 0.3, -0.1])
    r = s.solve(I6, xdot, np.ones(6), -BIG, BIG)
    # (I + mu I) qd = xdot
    assert r.ok and r.status == "solved"
    assert np.allclose(r.qd, xdot / 1.25, atol=1e-7)
    assert r.active == [] and r.active_bounds == []
    assert np.allclose(qp.damped_least_squares(I6, xdot, np.ones(6), 0.25), xdot / 1.25)


def test_weights_trade_off_conflicting_tasks() -> None:
    # Two tasks ask joint 0 for 1 and for 0 with weights 3 and 1: qd0 = 3/4 (mu = 0).
    J = np.array([[1.0, 0, 0, 0, 0, 0], [1.0, 0, 0, 0, 0, 0]])
    r = qp.SafetyQP(mu=0.0).solve(J, np.array([1.0, 0.0]), np.array([3.0, 1.0]), -BIG, BIG)
    assert r.ok
    assert r.qd[0] == pytest.approx(0.75, abs=1e-7)
    assert np.allclose(r.qd[1:], 0.0, atol=1e-7)


def test_velocity_box_clips_a_separable_problem() -> None:
    xdot = np.array([2.0, -3.0, 0.5, 0.0, 0.0, 0.0])
    ub = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    r = qp.SafetyQP(mu=0.0).solve(I6, xdot, np.ones(6), -2 * ub, ub)
    assert r.ok
    assert np.allclose(r.qd, [1.0, -2.0, 0.5, 0.0, 0.0, 0.0], atol=1e-7)
    assert r.active_bounds == [0, 1]


def test_inequality_row_projects_onto_the_halfspace() -> None:
    # min |qd - (1, 1, 0..)|^2 s.t. qd0 + qd1 <= 1  ->  (0.5, 0.5)
    G = np.array([[1.0, 1.0, 0, 0, 0, 0]])
    r = qp.SafetyQP(mu=0.0).solve(I6, np.array([1.0, 1, 0, 0, 0, 0]), np.ones(6), -BIG, BIG,
                                  G, np.array([1.0]))
    assert r.ok
    assert np.allclose(r.qd, [0.5, 0.5, 0, 0, 0, 0], atol=1e-7)
    assert r.active == [0]


def test_inactive_rows_do_not_change_the_answer_and_rows_may_shrink() -> None:
    s = qp.SafetyQP(mu=0.0, max_rows=8)
    xdot = np.array([0.2, 0.1, 0, 0, 0, 0])
    many = s.solve(I6, xdot, np.ones(6), -BIG, BIG, np.eye(6), np.ones(6))
    none = s.solve(I6, xdot, np.ones(6), -BIG, BIG)
    assert many.ok and none.ok and many.active == []
    assert np.allclose(many.qd, xdot, atol=1e-7) and np.allclose(none.qd, xdot, atol=1e-7)
    # after a solve with 6 rows, a solve with 1 row must not keep the 5 others
    one = s.solve(I6, np.array([2.0, 2, 2, 2, 2, 2]), np.ones(6), -BIG, BIG,
                  np.array([[1.0, 0, 0, 0, 0, 0]]), np.array([1.0]))
    assert one.ok and np.allclose(one.qd, [1, 2, 2, 2, 2, 2], atol=1e-6)


def test_infeasible_is_not_ok_and_counted() -> None:
    s = qp.SafetyQP()
    # qd0 <= -2 but qd0 >= -1 from the box
    G = np.array([[1.0, 0, 0, 0, 0, 0]])
    r = s.solve(I6, np.zeros(6), np.ones(6), -np.ones(6), np.ones(6), G, np.array([-2.0]))
    assert not r.ok and r.status == "primal_infeasible"
    assert np.array_equal(r.qd, np.zeros(6))
    assert s.failures == 1 and s.failures_by_status == {"primal_infeasible": 1}
    # contradictory rows
    G2 = np.array([[1.0, 1, 0, 0, 0, 0], [-1.0, -1, 0, 0, 0, 0]])
    r2 = s.solve(I6, np.zeros(6), np.ones(6), -BIG, BIG, G2, np.array([-1.0, -1.0]))
    assert not r2.ok and s.failures == 2
    # and the solver recovers on the next, feasible tick
    r3 = s.solve(I6, np.full(6, 0.1), np.ones(6), -BIG, BIG, G2, np.array([1.0, 1.0]))
    assert r3.ok and s.solves == 3 and s.failures == 2


def test_bad_input_is_not_ok_and_counted() -> None:
    s = qp.SafetyQP(max_rows=2)
    x = np.zeros(6)
    bad = [
        dict(J=I6, xdot=np.full(6, np.nan), weights=np.ones(6), qd_lb=-BIG, qd_ub=BIG),
        dict(J=I6, xdot=x, weights=np.ones(6), qd_lb=-BIG, qd_ub=np.full(6, np.inf)),
        dict(J=I6, xdot=x, weights=-np.ones(6), qd_lb=-BIG, qd_ub=BIG),
        dict(J=I6[:5], xdot=x, weights=np.ones(6), qd_lb=-BIG, qd_ub=BIG),
        dict(J=I6, xdot=x, weights=np.ones(6), qd_lb=-BIG, qd_ub=BIG, G=np.eye(6)[:2],
             h=np.array([np.nan, 1.0])),
    ]
    for kw in bad:
        r = s.solve(**kw)
        assert not r.ok and r.status == "bad_input", kw
    r = s.solve(I6, x, np.ones(6), -BIG, BIG, np.eye(6)[:3], np.ones(3))
    assert not r.ok and r.status == "too_many_rows"
    r = s.solve(I6, x, np.ones(6), np.ones(6), -np.ones(6))
    assert not r.ok and r.status == "primal_infeasible"
    assert s.failures == len(bad) + 2


# ---------------------------------------------------------------------------
# Eq. 15


def test_eq15_bounds_at_the_position_limits() -> None:
    lo, hi, vmax = -np.ones(6), np.ones(6), np.full(6, 2.0)
    q = np.array([-1.0, -1.5, 1.0, 1.2, 0.0, 0.999])
    lb, ub = qp.joint_limit_bounds(q, lo, hi, vmax)
    assert lb.tolist() == [0.0, 0.0, -2.0, -2.0, -2.0, -2.0]
    assert ub.tolist() == [2.0, 2.0, 0.0, 0.0, 2.0, 2.0]


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-8.0, 8.0), min_size=6, max_size=6),
       st.one_of(st.none(), st.floats(0.5, 20.0)), st.sampled_from([0.0, 0.002, 0.008]))
def test_eq15_bounds_property(q: list[float], a: float | None, dt: float) -> None:
    kin_lo = np.array([-2 * math.pi] * 2 + [-math.pi] + [-2 * math.pi] * 3)
    vmax = np.array([2.16, 2.16, 3.15, 3.2, 3.2, 3.2])
    qa = np.array(q)
    lb, ub = qp.joint_limit_bounds(qa, kin_lo, -kin_lo, vmax, a, dt)
    assert np.all(lb <= 0.0) and np.all(ub >= 0.0)
    assert np.all(lb >= -vmax) and np.all(ub <= vmax)
    assert np.all(ub[qa >= -kin_lo] == 0.0) and np.all(lb[qa <= kin_lo] == 0.0)


@pytest.mark.parametrize("dt", [0.008, 0.002])
def test_braking_bound_stops_at_the_limit(dt: float) -> None:
    # A joint driven at full speed toward its upper limit, each tick clipped by the
    # eq. 15 bounds with braking and then by the acceleration limit, never passes it.
    a, vmax = 8.0, np.full(6, 3.2)
    lo, hi = np.full(6, -1.0), np.full(6, 1.0)
    q = np.zeros(6)
    qd = np.zeros(6)
    for _ in range(int(3.0 / dt)):
        lb, ub = qp.joint_limit_bounds(q, lo, hi, vmax, a, dt)
        qd = qp.acceleration_limit(qd, np.clip(vmax, lb, ub), a, dt)
        q = q + qd * dt
        assert np.all(q <= hi + 1e-9)
    assert np.all(q > hi - 0.01)  # and it got there


# ---------------------------------------------------------------------------
# Eqs. 16-17


def test_eq17_speed_from_distance_and_material() -> None:
    assert qp.cartesian_speed_limit(100.0, "human") == pytest.approx(0.1)
    assert qp.cartesian_speed_limit(150.0, "human") == pytest.approx(0.15)
    assert qp.cartesian_speed_limit(100.0, "metal") == pytest.approx(0.3)
    assert qp.cartesian_speed_limit(10.0, "human") == pytest.approx(0.05)  # floor
    assert qp.cartesian_speed_limit(10.0, "metal") == pytest.approx(0.1)
    # unclassified counts as human; nothing near: no limit
    assert qp.cartesian_speed_limit(100.0, "none") == pytest.approx(0.1)
    assert qp.cartesian_speed_limit(100.0, None) == pytest.approx(0.1)
    assert qp.cartesian_speed_limit(None, "human") == math.inf
    assert qp.cartesian_speed_limit(250.0, "metal") == math.inf
    assert qp.cartesian_velocity_rows(np.ones((3, 6)), math.inf)[0].shape == (0, 6)
    # slower near a human than near metal, at every distance
    for d in np.linspace(0.0, 199.0, 50):
        assert qp.cartesian_speed_limit(d, "human") < qp.cartesian_speed_limit(d, "metal")


def _face_vertices(A: np.ndarray, h: np.ndarray) -> np.ndarray:
    """The vertices of {v : A v <= h} found from its faces alone: the meeting points of
    three face planes that satisfy every face."""
    out = set()
    for i, j, k in itertools.combinations(range(len(A)), 3):
        M = A[[i, j, k]]
        if abs(np.linalg.det(M)) < 1e-9:
            continue
        v = np.linalg.solve(M, h[[i, j, k]])
        if np.all(A @ v <= h + 1e-9):
            out.add(tuple(np.round(v, 12) + 0.0))
    return np.array(sorted(out))


def test_cartesian_polytope_lies_inside_the_ball() -> None:
    # Every vertex (intersection of 3 face planes that satisfies all faces) has |v| <= 1,
    # so the polytope (their convex hull) lies in the unit ball; its inradius is 0.807.
    G, h = qp.cartesian_velocity_rows(np.hstack([np.eye(3), np.zeros((3, 3))]), 1.0)
    A = G[:, :3]
    norms = np.linalg.norm(_face_vertices(A, h), axis=1)
    assert len(norms) > 0 and max(norms) <= 1.0 + 1e-9
    assert min(norms) >= 1.0 - 1e-9  # all vertices on the sphere
    inradius = min(h / np.linalg.norm(A, axis=1))
    assert inradius == pytest.approx(qp.CARTESIAN_INRADIUS) and inradius > 0.8


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3), st.floats(0.01, 1.0))
def test_qp_tcp_speed_within_the_limit(u: list[float], v: float) -> None:
    d = np.array(u)
    assume(np.linalg.norm(d) > 1e-3)
    d /= np.linalg.norm(d)
    J = np.hstack([np.eye(3), np.zeros((3, 3))])
    G, h = qp.cartesian_velocity_rows(J, v)
    r = qp.SafetyQP(mu=0.0).solve(J, 5.0 * d, np.ones(3), -BIG, BIG, G, h)
    assert r.ok
    speed = np.linalg.norm(J @ r.qd)
    assert speed <= v * (1 + 1e-6)
    assert speed >= qp.CARTESIAN_INRADIUS * v * (1 - 1e-5)


# ---------------------------------------------------------------------------
# Eq. 19, Fig. 9


def test_eq19_velocity_damper_values() -> None:
    assert qp.obstacle_speed_limit(200.0, "human") == pytest.approx(1.0)
    assert qp.obstacle_speed_limit(300.0, "human") == pytest.approx(1.0)
    assert qp.obstacle_speed_limit(50.0, "human") == pytest.approx(0.0)   # d_s: hemisphere
    assert qp.obstacle_speed_limit(125.0, "human") == pytest.approx(0.5)
    assert qp.obstacle_speed_limit(20.0, "metal") == pytest.approx(0.0)
    assert qp.obstacle_speed_limit(40.0, "human") == pytest.approx(-1.0 * 10 / 150)
    assert qp.obstacle_speed_limit(0.0, "human") == pytest.approx(-0.1)  # retreat clip
    # a human's zone is wider than metal's at the same distance
    assert qp.obstacle_speed_limit(60.0, "human") < qp.obstacle_speed_limit(60.0, "metal")


def test_sphere_centre_and_relative_speed_by_hand() -> None:
    dt = 0.008  # a dt = 5 * 0.008 = 0.04 m/s per tick
    assert np.array_equal(qp.sphere_center(np.array([0.03, 0.0, 0.0]), dt), np.zeros(3))
    assert np.allclose(qp.sphere_center(np.array([0.5, 0.0, 0.0]), dt), [0.46, 0, 0])
    n = np.array([1.0, 0.0, 0.0])
    J = np.hstack([np.eye(3), np.zeros((3, 3))])
    # at rest: the damper value itself
    G, h = qp.obstacle_rows(n, J, 0.3, np.zeros(3))
    assert np.allclose(G, [[1, 0, 0, 0, 0, 0]]) and h[0] == pytest.approx(0.3)
    # approaching at 0.5 m/s: relaxed to the approach speed reachable by the next tick
    rv = qp.sphere_center(np.array([0.5, 0, 0]), dt)
    G, h = qp.obstacle_rows(n, J, qp.relative_allowed_speed(0.3, n, rv), rv)
    assert h[0] == pytest.approx(0.46)
    # approaching slower than v_a: no relaxation beyond v_a
    rv = qp.sphere_center(np.array([0.2, 0, 0]), dt)
    G, h = qp.obstacle_rows(n, J, qp.relative_allowed_speed(0.3, n, rv), rv)
    assert h[0] == pytest.approx(0.3)
    # retreating at 0.5 m/s: tightened, the point keeps moving away
    rv = qp.sphere_center(np.array([-0.5, 0, 0]), dt)
    G, h = qp.obstacle_rows(n, J, qp.relative_allowed_speed(0.3, n, rv), rv)
    assert h[0] == pytest.approx(0.3 - 0.46)
    # sideways motion neither relaxes nor tightens
    rv = qp.sphere_center(np.array([0.0, 0.5, 0]), dt)
    G, h = qp.obstacle_rows(n, J, qp.relative_allowed_speed(0.3, n, rv), rv)
    assert h[0] == pytest.approx(0.3)


def test_qp_stops_approach_at_the_stop_distance() -> None:
    # The task pushes the point straight at an obstacle at d_s: the QP allows no approach.
    n = np.array([0.0, 0.0, 1.0])
    J = np.hstack([np.eye(3), np.zeros((3, 3))])
    G, h = qp.sensor_obstacle_rows(n, J, 50.0, "human", np.zeros(6), 0.008)
    r = qp.SafetyQP(mu=0.0).solve(J, np.array([0.1, 0.0, 0.4]), np.ones(3), -BIG, BIG, G, h)
    assert r.ok and r.active == [0]
    assert np.allclose(J @ r.qd, [0.1, 0.0, 0.0], atol=1e-7)


def test_batch_rows_equal_per_sensor_rows() -> None:
    rng = np.random.default_rng(7)
    for _ in range(100):
        k = 11
        N = rng.normal(size=(k, 3))
        N /= np.linalg.norm(N, axis=1)[:, None]
        Js = rng.normal(size=(k, 3, 6))
        d = rng.uniform(0.0, 260.0, k)
        metal = rng.random(k) < 0.5
        qd = rng.normal(size=6) * rng.choice([0.001, 0.05, 0.5])
        G, h = qp.obstacle_rows_batch(N, Js, d, metal, qd, 0.008, LIM)
        for i in range(k):
            g1, h1 = qp.sensor_obstacle_rows(N[i], Js[i], d[i], "metal" if metal[i] else "human",
                                             qd, 0.008, LIM)
            assert np.allclose(g1[0], G[i]) and h1[0] == pytest.approx(h[i])


# ---------------------------------------------------------------------------
# Eq. 18


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6),
       st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6),
       st.floats(0.1, 20.0), st.sampled_from([0.002, 0.004, 0.008]))
def test_acceleration_limit_holds(prev: list[float], want: list[float], a: float,
                                  dt: float) -> None:
    p, w = np.array(prev), np.array(want)
    out = qp.acceleration_limit(p, w, a, dt)
    assert np.all(np.abs(out - p) / dt <= a * (1 + 1e-9))
    # on the segment from prev to want: the direction of the change is kept
    d = w - p
    if np.linalg.norm(d) > 1e-12:
        s = float((out - p) @ d / (d @ d))
        assert 0.0 <= s <= 1.0 + 1e-12
        assert np.allclose(out, p + s * d, atol=1e-12)
    if np.all(np.abs(d) <= a * dt):
        assert np.array_equal(out, w)


def test_per_joint_acceleration_and_controlled_stop() -> None:
    a = np.array([1.0, 1, 1, 1, 1, 10.0])
    out = qp.acceleration_limit(np.zeros(6), np.array([0, 0, 0, 0, 0, 1.0]), a, 0.01)
    assert out[5] == pytest.approx(0.1)
    qd = np.array([1.0, -0.5, 0, 0, 0, 0])
    steps = 0
    while np.any(qd != 0.0):
        nxt = qp.controlled_stop(qd, 8.0, 0.008)
        assert np.all(np.abs(nxt - qd) <= 8.0 * 0.008 + 1e-12)
        assert np.all(np.abs(nxt) <= np.abs(qd))  # decelerating, never reversing
        qd = nxt
        steps += 1
    assert steps == math.ceil(1.0 / (8.0 * 0.008))


# ---------------------------------------------------------------------------
# Property: the full constraint set over random arm states

_KIN = Kinematics(config.load())
_QP = qp.SafetyQP(max_rows=32, mu=0.01)


@settings(max_examples=150, deadline=None)
@given(
    q=st.lists(st.floats(-math.pi, math.pi), min_size=6, max_size=6),
    qd_now=st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6),
    d=st.lists(st.one_of(st.none(), st.floats(0.0, 199.0)), min_size=11, max_size=11),
    metal=st.lists(st.booleans(), min_size=11, max_size=11),
    v_tcp=st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3),
    push=st.floats(0.0, 0.5),
    vlim=st.booleans(),
)
def test_every_returned_solution_satisfies_every_constraint(q, qd_now, d, metal, v_tcp, push,
                                                            vlim) -> None:
    kin = _KIN
    qa, qn = np.array(q), np.array(qd_now)
    kin.update(qa)
    Jt, Js, N = kin.tcp_jacobian(), kin.sensor_jacobians(), kin.sensor_normals()
    seen = [i for i in range(11) if d[i] is not None]
    # tasks: the TCP velocity and, for each sensor seeing something, move away along -n
    J = np.vstack([Jt] + [(N[i] @ Js[i])[None] for i in seen])
    xdot = np.concatenate([v_tcp, -push * np.ones(len(seen))])
    w = np.concatenate([np.ones(3), 0.5 * np.ones(len(seen))])
    lb, ub = qp.joint_limit_bounds(qa, kin.q_lower, kin.q_upper, kin.qd_max, 8.0, 0.008)
    Gs, hs = [np.zeros((0, 6))], [np.zeros(0)]
    if seen:
        dd = np.array([d[i] for i in seen])
        G, h = qp.obstacle_rows_batch(N[seen], Js[seen], dd, np.array(metal)[seen], qn, 0.008)
        Gs.append(G)
        hs.append(h)
        if vlim:
            i0 = int(np.argmin(dd))
            G, h = qp.cartesian_velocity_rows(
                Jt, qp.cartesian_speed_limit(dd[i0], "metal" if metal[seen[i0]] else "human"))
            Gs.append(G)
            hs.append(h)
    G, h = np.vstack(Gs), np.concatenate(hs)
    fails = _QP.failures
    r = _QP.solve(J, xdot, w, lb, ub, G, h)
    if r.ok:
        assert np.all(r.qd >= lb) and np.all(r.qd <= ub)
        assert np.all(G @ r.qd <= h + qp.FEAS_TOL * (1 + np.abs(h)))
        # optimal: no worse than standing still or any shorter step along the answer
        f = objective(J, xdot, w, 0.01, r.qd)
        for t in (0.0, 0.5, 0.9):
            if np.all(G @ (t * r.qd) <= h):
                assert f <= objective(J, xdot, w, 0.01, t * r.qd) + 1e-7
        # the acceleration limit after the solve holds
        out = qp.acceleration_limit(qn, r.qd, 8.0, 0.008)
        assert np.all(np.abs(out - qn) <= 8.0 * 0.008 + 1e-12)
    else:
        assert r.status != "solved" and np.array_equal(r.qd, np.zeros(6))
        assert _QP.failures == fails + 1
    # qd = 0 satisfies every row with h >= 0: then the problem is feasible and must solve
    if np.all(h >= 0.0):
        assert r.ok, r.status


def test_polytope_vertices_are_where_its_faces_meet() -> None:
    ours = {tuple(np.round(v, 12) + 0.0) for v in qp.POLYTOPE_VERTICES}
    assert len(ours) == 24 and ours == {tuple(v) for v in _face_vertices(qp.FACES, qp.FACE_BOUNDS)}


@settings(max_examples=150, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3), st.floats(0.02, 1.0),
       st.floats(-1.5, 0.2))
def test_a_row_beyond_the_polytope_is_one_the_solver_finds_infeasible(
        u: list[float], v: float, h_over_v: float) -> None:
    """beyond_polytope against piqp: w in eq. 16's polytope at speed v and u . w <= h,
    as a QP on w; the certificate must say infeasible exactly when piqp does (outside a
    band of 1e-4 v around the boundary, the polytope's least u . w from its faces)."""
    d = np.array(u)
    assume(np.linalg.norm(d) > 1e-3)
    d /= np.linalg.norm(d)
    h_row = h_over_v * v
    least = v * float(np.min(_face_vertices(qp.FACES, qp.FACE_BOUNDS) @ d))
    assume(abs(h_row - least) > 1e-4 * v)
    J = np.hstack([np.eye(3), np.zeros((3, 3))])
    G, h = qp.cartesian_velocity_rows(J, v)
    G = np.vstack([G, d @ J])
    h = np.append(h, h_row)
    r = qp.SafetyQP(mu=0.01).solve(J, np.zeros(3), np.ones(3), -BIG, BIG, G, h)
    assert r.status in ("solved", "primal_infeasible")
    assert qp.beyond_polytope(h_row, d, v) == (r.status == "primal_infeasible")
    assert qp.beyond_polytope(h_row, d, v) == (h_row < least)


def test_no_certificate_from_non_finite_data() -> None:
    u = np.array([0.0, 0.0, 1.0])
    assert qp.beyond_polytope(-1.0, u, 0.05)
    assert not qp.beyond_polytope(-1.0, np.array([math.nan, 0.0, 1.0]), 0.05)
    assert not qp.beyond_polytope(math.nan, u, 0.05)
    assert not qp.beyond_polytope(-1.0, u, math.inf)
