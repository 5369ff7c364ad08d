"""The compiled kernels (controller/kernels.py) against the readable laws
(controller/laws.py), and the readable laws against hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from controller import kernels as K
from controller import laws
from controller import qp as qpmod

URDF_QD_MAX = np.array([2.16, 2.16, 3.15, 3.2, 3.2, 3.2])
Q_LOWER = np.array([-2, -2, -1, -2, -2, -2]) * np.pi
Q_UPPER = -Q_LOWER


def vec(n: int, lo: float, hi: float) -> st.SearchStrategy:
    return hnp.arrays(np.float64, n, elements=st.floats(lo, hi))


# --- the last stage: eq. 15 box with braking, eq. 18, velocity limit -----------------

@settings(max_examples=100, deadline=None)
@given(q=vec(6, -7.0, 7.0), prev=vec(6, -3.2, 3.2), qd=vec(6, -10.0, 10.0),
       a=st.floats(0.5, 20.0), dt=st.sampled_from([0.002, 0.008, 0.016]),
       J=hnp.arrays(np.float64, (3, 6), elements=st.floats(-1.5, 1.5)),
       dv=st.one_of(st.just(np.inf), st.floats(0.0, 0.1)))
def test_command_limits_kernel_matches_the_readable_law(q, prev, qd, a, dt, J, dv) -> None:
    prev = np.clip(prev, -URDF_QD_MAX, URDF_QD_MAX)
    a6 = np.full(6, a)
    out = np.empty(6)
    K.command_limits_into(q, prev, qd, Q_LOWER, Q_UPPER, URDF_QD_MAX, a6, dt, J, dv, out)
    ref = laws.command_limits(q=q, qd_prev=prev, qd=qd, q_lower=Q_LOWER, q_upper=Q_UPPER,
                              qd_max=URDF_QD_MAX, a_max=a6, dt=dt, J_tcp=J, dv_max=dv)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12)


def test_command_limits_by_hand() -> None:
    a, dt = np.full(6, 8.0), 0.008
    q = np.array([0.0, 2 * np.pi - 0.01, 0.0, 0.0, 2 * np.pi + 0.1, 0.0])
    prev = np.array([0.0, 0.3, 3.2, 0.0, 0.0, -1.0])
    qd = np.array([5.0, 0.3, 3.2, np.nan, 1.0, -3.0])
    out = laws.command_limits(q=q, qd_prev=prev, qd=qd, q_lower=Q_LOWER, q_upper=Q_UPPER,
                              qd_max=URDF_QD_MAX, a_max=a, dt=dt)
    # joint 0: velocity limit 2.16, but only 8 * 0.008 = 0.064 more than the last tick
    assert out[0] == 0.064
    # joint 1: 10 mrad from its limit: sqrt(2 * 8 * 0.01) - 0.032 = 0.368 allowed, so 0.3
    # passes; joint 2 keeps 3.15 (its URDF limit: 3.2 is over it)
    assert out[1] == 0.3
    assert out[2] == 3.15
    # a NaN is a 0 target, reached within the acceleration limit (prev 0: 0)
    assert out[3] == 0.0
    # joint 4 past its upper limit may not move up; joint 5 ramps within a dt
    assert out[4] == 0.0
    assert out[5] == -1.064


def test_command_limits_tcp_acceleration_by_hand() -> None:
    # J maps joint 0 to x at 1 m/rad: a 0.064 rad/s change is 0.064 m/s, more than a
    # 0.04 m/s budget, so the change shrinks to 0.04 (direction kept)
    J = np.zeros((3, 6))
    J[0, 0] = 1.0
    a, dt = np.full(6, 8.0), 0.008
    zero = np.zeros(6)
    qd = np.array([1.0, 0, 0, 0, 0, 0])
    out = laws.command_limits(q=zero, qd_prev=zero, qd=qd, q_lower=Q_LOWER,
                              q_upper=Q_UPPER, qd_max=URDF_QD_MAX, a_max=a, dt=dt,
                              J_tcp=J, dv_max=0.04)
    np.testing.assert_allclose(out, [0.04, 0, 0, 0, 0, 0], atol=1e-15)
    # 0.1 mrad from the limit the braking bound is 0 (sqrt(2 * 8 * 1e-4) < 0.032): the
    # joint brakes at a, even though the TCP then changes speed by more than 0.04 m/s
    q = zero.copy()
    q[0] = Q_UPPER[0] - 1e-4
    prev = np.array([0.5, 0, 0, 0, 0, 0])
    out = laws.command_limits(q=q, qd_prev=prev, qd=prev, q_lower=Q_LOWER,
                              q_upper=Q_UPPER, qd_max=URDF_QD_MAX, a_max=a, dt=dt,
                              J_tcp=J, dv_max=0.04)
    assert out[0] == 0.5 - 0.064


# --- eq. 15 ---------------------------------------------------------------------------

@settings(max_examples=100, deadline=None)
@given(q=vec(6, -7.0, 7.0), a=st.one_of(st.none(), st.floats(0.1, 20.0)),
       dt=st.sampled_from([0.002, 0.008]))
def test_eq15_kernel_matches_the_readable_law(q, a, dt) -> None:
    lb, ub = np.empty(6), np.empty(6)
    a6 = np.full(6, 0.0 if a is None else a)
    K.joint_limit_bounds_into(q, Q_LOWER, Q_UPPER, URDF_QD_MAX, a6, a is not None, dt, lb,
                              ub)
    rlb, rub = laws.braking_bounds(q=q, q_lower=Q_LOWER, q_upper=Q_UPPER,
                                   qd_max=URDF_QD_MAX, a_max=None if a is None else a6,
                                   dt=dt)
    np.testing.assert_allclose(lb, rlb, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ub, rub, rtol=0, atol=1e-12)


def test_eq15_braking_bound_by_hand() -> None:
    # 0.25 rad from the upper limit at a = 8, dt = 0.008: sqrt(2 * 8 * 0.25) - 0.032 = 1.968
    q = np.zeros(6)
    q[0] = Q_UPPER[0] - 0.25
    lb, ub = laws.braking_bounds(q=q, q_lower=Q_LOWER, q_upper=Q_UPPER, qd_max=URDF_QD_MAX,
                                 a_max=np.full(6, 8.0), dt=0.008)
    assert ub[0] == pytest.approx(1.968, abs=1e-12) and lb[0] == -2.16
    assert ub[1] == 2.16 and lb[2] == -3.15
    # eq. 15 alone: at the limit no motion further out, full speed back
    q[0] = Q_UPPER[0]
    lb, ub = laws.braking_bounds(q=q, q_lower=Q_LOWER, q_upper=Q_UPPER, qd_max=URDF_QD_MAX)
    assert ub[0] == 0.0 and lb[0] == -2.16


# --- eq. 16 ---------------------------------------------------------------------------

@settings(max_examples=100, deadline=None)
@given(J=hnp.arrays(np.float64, (3, 6), elements=st.floats(-2.0, 2.0)),
       v=st.floats(0.0, 2.0))
def test_eq16_kernel_matches_the_readable_law(J, v) -> None:
    G, h = np.empty((14, 6)), np.empty(14)
    assert K.cartesian_rows_into(J, v, qpmod.FACES, qpmod.FACE_BOUNDS, G, h, 0) == 14
    rG, rh = laws.cartesian_polytope_rows(J=J, v=v)
    # the same 14 half-spaces, in whatever order
    ours = sorted(map(tuple, np.round(np.column_stack([G, h]), 12).tolist()))
    ref = sorted(map(tuple, np.round(np.column_stack([rG, rh]), 12).tolist()))
    assert ours == ref


def test_eq16_polytope_by_hand() -> None:
    # J = I on the first three joints: along x the speed allowed is c v = 0.807 v (a cube
    # face, active); (c, c, c), of length sqrt(3) c = 1.4 v, is outside the ball and cut
    J = np.hstack([np.eye(3), np.zeros((3, 3))])
    G, h = laws.cartesian_polytope_rows(J=J, v=1.0)
    c = 1.0 / np.sqrt(1.0 + (np.sqrt(3.0) - 1.0) ** 2)
    assert c == pytest.approx(0.8069, abs=1e-4)
    x = np.zeros(6)
    x[0] = c
    assert np.all(G @ x <= h + 1e-12) and np.max(G @ x - h) == pytest.approx(0.0, abs=1e-12)
    diag = np.zeros(6)
    diag[:3] = c
    assert np.any(G @ diag > h)


# --- eq. 18 ---------------------------------------------------------------------------

@settings(max_examples=100, deadline=None)
@given(prev=vec(6, -3.0, 3.0), qd=vec(6, -5.0, 5.0), a=vec(6, 0.1, 20.0),
       dt=st.sampled_from([0.002, 0.008]))
def test_eq18_kernel_matches_the_readable_law(prev, qd, a, dt) -> None:
    out = np.empty(6)
    K.acceleration_limit_into(prev, qd, a, dt, out)
    ref = laws.acceleration_limit(qd_prev=prev, qd=qd, a_max=a, dt=dt)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12)


def test_eq18_by_hand() -> None:
    # joint 0 wants +1.0, joint 1 +0.1 in one 8 ms tick at 8 rad/s^2 (0.064 allowed):
    # both scaled by 0.064
    out = laws.acceleration_limit(qd_prev=np.zeros(6), qd=np.array([1.0, 0.1, 0, 0, 0, 0]),
                                  a_max=np.full(6, 8.0), dt=0.008)
    np.testing.assert_allclose(out, [0.064, 0.0064, 0, 0, 0, 0], atol=1e-15)


# --- eq. 2 ----------------------------------------------------------------------------

@settings(max_examples=100, deadline=None)
@given(z=vec(14, -0.5, 0.5), zd=vec(14, -2.0, 2.0), f=vec(14, -100.0, 100.0),
       m=st.floats(0.5, 50.0), k=st.floats(10.0, 5000.0), alpha=st.floats(0.0, 4.0),
       dt=st.sampled_from([0.002, 0.008, 0.1]))
def test_eq2_kernel_matches_the_readable_law(z, zd, f, m, k, alpha, dt) -> None:
    d = alpha * np.sqrt(m * k)
    z1, zd1 = z.copy(), zd.copy()
    port, diss = K.admittance_integrate(z1, zd1, f, m, k, d, dt)
    rz, rzd, rport, rdiss = laws.admittance_midpoint(z=z, zd=zd, f=f, m=m, k=k, d=d, dt=dt)
    np.testing.assert_allclose(z1, rz, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(zd1, rzd, rtol=1e-9, atol=1e-11)
    assert port == pytest.approx(rport, rel=1e-9, abs=1e-12)
    assert diss == pytest.approx(rdiss, rel=1e-9, abs=1e-12)


def test_eq2_midpoint_energy_balance() -> None:
    # physics, not code: V(1) - V(0) = port - dissipated, exactly, for the midpoint rule
    rng = np.random.default_rng(3)
    z, zd, f = rng.normal(size=5) * 0.1, rng.normal(size=5), rng.normal(size=5) * 10
    m, k, d, dt = 10.0, 1000.0, 200.0, 0.008
    z1, zd1, port, diss = laws.admittance_midpoint(z=z, zd=zd, f=f, m=m, k=k, d=d, dt=dt)
    def energy(a, b):
        return 0.5 * k * a @ a + 0.5 * m * b @ b
    assert energy(z1, zd1) - energy(z, zd) == pytest.approx(port - diss, abs=1e-12)


# --- the tick glue: obstacle forces and the stacked tasks ---------------------------

def _unit_rows(n: int, seed: int) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@settings(max_examples=100, deadline=None)
@given(F=vec(11, 0.0, 100.0), coupling=hnp.arrays(np.float64, 11,
                                                  elements=st.sampled_from([0.0, 1.0])),
       dist=hnp.arrays(np.float64, 11, elements=st.one_of(st.just(np.inf),
                                                          st.floats(0.0, 0.3))),
       J=hnp.arrays(np.float64, (3, 6), elements=st.floats(-1.5, 1.5)),
       qd=vec(6, -3.0, 3.0), seed=st.integers(0, 100))
def test_obstacle_forces_kernel_matches_the_readable_law(F, coupling, dist, J, qd,
                                                         seed) -> None:
    N = _unit_rows(11, seed)
    force = np.empty(14)
    i, d, peak, speed = K.obstacle_forces(-coupling, F, N, dist, 0.2, J, qd, force)
    rforce, ri, rd, rpeak, rspeed = laws.obstacle_forces(
        coupling=coupling, F=F, N=N, dist=dist, d_lim=0.2, J_tcp=J, qd_meas=qd)
    np.testing.assert_allclose(force, rforce, rtol=1e-12, atol=1e-12)
    assert (i, d) == (ri, rd)
    assert peak == pytest.approx(rpeak, rel=1e-12, abs=1e-12)
    assert speed == pytest.approx(rspeed, rel=1e-12, abs=1e-12)


def test_obstacle_forces_by_hand() -> None:
    # two boards: 0 on the TCP's link (c = 1) facing +x with 30 N, 1 elsewhere facing +y
    # with 50 N.  The TCP admittance is pushed along -x by 30 N only; board 1 drives its
    # own component; nearest is board 1 at 0.05 m; peak max(30, 50) = 50 N.
    N = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    J = np.zeros((3, 6))
    J[2, 0] = 2.0
    force, i, d, peak, speed = laws.obstacle_forces(
        coupling=np.array([1.0, 0.0]), F=np.array([30.0, 50.0]), N=N,
        dist=np.array([0.08, 0.05]), d_lim=0.2, J_tcp=J,
        qd_meas=np.array([0.5, 0, 0, 0, 0, 0]))
    np.testing.assert_allclose(force, [-30.0, 0, 0, 30.0, 50.0])
    assert (i, d, peak, speed) == (1, 0.05, 50.0, 1.0)
    # nothing within the detection limit: no nearest obstacle
    _, i, d, _, _ = laws.obstacle_forces(coupling=np.zeros(2), F=np.zeros(2), N=N,
                                         dist=np.array([np.inf, 0.25]), d_lim=0.2,
                                         J_tcp=J, qd_meas=np.zeros(6))
    assert (i, d) == (-1, np.inf)


def _task_inputs(seed: int, n: int = 11) -> dict:
    rng = np.random.default_rng(seed)
    z = rng.normal(size=3 + n) * 1e-3
    zd = rng.normal(size=3 + n) * 1e-2
    rest = rng.random(n) < 0.4            # some sensors' admittance at rest
    z[3:][rest] = rng.normal(size=rest.sum()) * 1e-5
    zd[3:][rest] = rng.normal(size=rest.sum()) * 1e-4
    F = np.where(rng.random(n) < 0.3, rng.random(n) * 50.0, 0.0)
    return dict(gain=4.0, w_sensor=10.0, rest_pos=1e-4, rest_speed=1e-3, F=F, z=z, zd=zd,
                J_tcp=rng.normal(size=(3, 6)), x_tcp=rng.normal(size=3),
                P=rng.normal(size=(n, 3)), N=_unit_rows(n, seed + 1),
                Js=rng.normal(size=(n, 3, 6)), ref_pts=rng.normal(size=(n + 1, 3)),
                ref_vel=rng.normal(size=(n + 1, 3)), q=rng.normal(size=6),
                ref_q=rng.normal(size=6), ref_qd=rng.normal(size=6))


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_stack_tasks_kernel_matches_the_readable_law(seed: int) -> None:
    a = _task_inputs(seed)
    n = a["F"].shape[0]
    k = 3 + n + 6
    Jst, x, w = np.zeros((k, 6)), np.zeros(k), np.full(k, -1.0)
    Jst[3 + n:] = np.eye(6)        # the posture rows' Jacobian: constant, the caller's
    z, zd = a["z"].copy(), a["zd"].copy()
    n_act = K.stack_tasks(a["gain"], a["w_sensor"], a["rest_pos"], a["rest_speed"], a["F"],
                          z, zd, a["J_tcp"], a["x_tcp"], a["P"], a["N"], a["Js"],
                          a["ref_pts"], a["ref_vel"], a["q"], a["ref_q"], a["ref_qd"],
                          Jst, x, w)
    rJ, rx, rw, rz, rzd = laws.stacked_tasks(**a)
    np.testing.assert_allclose(Jst, rJ, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(x, rx, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(w[3:3 + n], rw[3:3 + n])   # TCP, posture: the caller's
    np.testing.assert_array_equal(z, rz)
    np.testing.assert_array_equal(zd, rzd)
    assert n_act == int(np.count_nonzero(rw))


def test_stacked_tasks_by_hand() -> None:
    # One sensor facing +x (u = -x) on a point moving with joint 0 along x at 1 m/rad.
    # Reference: TCP at (1, 0, 0) moving (0.1, 0, 0); the TCP is at (0.99, 0, 0) and its
    # admittance is displaced by (0, 0.002, 0) moving (0, 0.01, 0).  Gain 4.
    z = np.array([0.0, 0.002, 0.0, 0.005])
    zd = np.array([0.0, 0.01, 0.0, 0.02])
    Js = np.zeros((1, 3, 6))
    Js[0, 0, 0] = 1.0
    args = dict(gain=4.0, w_sensor=10.0, rest_pos=1e-4, rest_speed=1e-3, F=np.array([0.0]),
                J_tcp=np.eye(3, 6), x_tcp=np.array([0.99, 0.0, 0.0]),
                P=np.array([[0.5, 0.0, 0.0]]), N=np.array([[1.0, 0.0, 0.0]]), Js=Js,
                ref_pts=np.array([[1.0, 0, 0], [0.51, 0, 0]]),
                ref_vel=np.array([[0.1, 0, 0], [0.2, 0, 0]]), q=np.zeros(6),
                ref_q=np.full(6, 0.1), ref_qd=np.full(6, 0.5))
    J, x, w, z1, zd1 = laws.stacked_tasks(z=z, zd=zd, **args)
    # TCP: (0.1, 0, 0) + (0, 0.01, 0) + 4 ((1, 0.002, 0) - (0.99, 0, 0)) = (0.14, 0.018, 0)
    np.testing.assert_allclose(x[:3], [0.14, 0.018, 0.0], atol=1e-15)
    # sensor: row u^T J_s = -e_x J = (-1, 0, ..); target u.p_ref' + y' + 4 (y - u.(p -
    # p_ref)) = -0.2 + 0.02 + 4 (0.005 - 0.01) = -0.2 (the point keeps 5 mm further
    # away along u than the reference... its error closes at the gain)
    np.testing.assert_allclose(J[3], [-1.0, 0, 0, 0, 0, 0])
    assert x[3] == pytest.approx(-0.2 + 0.02 + 4 * (0.005 - 0.01), abs=1e-15)
    assert w[3] == 10.0            # not at rest: takes part although F = 0
    # posture: 0.5 + 4 (0.1 - 0) = 0.9 per joint, rows I
    np.testing.assert_allclose(x[4:], 0.9)
    np.testing.assert_allclose(J[4:], np.eye(6))
    # at rest (|y| <= 0.1 mm, |y'| <= 1 mm/s, no force): weight 0 and its state cleared
    z[3], zd[3] = 5e-5, 5e-4
    _, x, w, z1, zd1 = laws.stacked_tasks(z=z, zd=zd, **args)
    assert w[3] == 0.0 and z1[3] == 0.0 and zd1[3] == 0.0
    assert x[3] == pytest.approx(-0.2 + 4 * (-0.01), abs=1e-15)
