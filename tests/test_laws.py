"""The compiled kernels (controller/kernels.py) against the readable laws
(controller/laws.py), and the readable laws against hand-worked cases."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from controller import kernels as K
from controller import laws

URDF_QD_MAX = np.array([2.16, 2.16, 3.15, 3.2, 3.2, 3.2])
Q_LOWER = np.array([-2, -2, -1, -2, -2, -2]) * np.pi
Q_UPPER = -Q_LOWER


def vec(n: int, lo: float, hi: float) -> st.SearchStrategy:
    return hnp.arrays(np.float64, n, elements=st.floats(lo, hi))


# --- the last stage: eq. 15 box with braking, eq. 18, velocity limit -----------------

@settings(max_examples=300, deadline=None)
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
