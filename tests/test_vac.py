"""Variable admittance (eq. 2), eq. 13's force, the stiffness schedule, passivity (eq. 12)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller import vac
from controller.tank import EnergyTank
from controller.vac import VariableAdmittance

M, K0, D0 = 10.0, 1000.0, 200.0
ALPHA0 = D0 / math.sqrt(M * K0)


def make(n: int = 1, e0: float = 1.0) -> VariableAdmittance:
    return VariableAdmittance(n, M, K0, EnergyTank(0.1, 2.0, e0), ALPHA0)


# --- eq. 2 integration ------------------------------------------------------------

def test_table_one_alpha_is_two() -> None:
    assert ALPHA0 == pytest.approx(2.0)
    assert make().d == pytest.approx(200.0)


def test_one_step_by_hand() -> None:
    a = make()
    s = a.step(np.array([10.0]), K0, ALPHA0, 0.01)
    # implicit midpoint: zd1 = (F - K z0 + (M/dt - D/2 - K dt/4) zd0) / (M/dt + D/2 + K dt/4)
    zd1 = 10.0 / (1000.0 + 100.0 + 2.5)
    assert a.zd[0] == pytest.approx(zd1, rel=1e-12)
    assert a.z[0] == pytest.approx(0.01 * zd1 / 2, rel=1e-12)
    assert s.k == K0 and s.d == pytest.approx(200.0)
    # the next tick reports the port and dissipated power of this one
    s2 = a.step(np.array([10.0]), K0, ALPHA0, 0.01)
    assert s2.port_power == pytest.approx(10.0 * zd1 / 2, rel=1e-12)
    assert s2.dissipated_power == pytest.approx(200.0 * (zd1 / 2) ** 2, rel=1e-12)


def test_constant_force_settles_at_f_over_k() -> None:
    a = make(3)
    f = np.array([50.0, -20.0, 5.0])
    for _ in range(1000):
        a.step(f, K0, ALPHA0, 0.008)
    assert np.allclose(a.z, f / K0, atol=1e-9)
    assert np.allclose(a.zd, 0.0, atol=1e-9)


def test_undamped_free_motion_conserves_energy_exactly() -> None:
    # The midpoint rule's discrete energy balance: with D = 0 and F = 0, V stays put to
    # rounding (semi-implicit Euler would drift by O(dt) every period).
    a = make(2)
    a.z[:] = [0.05, -0.02]
    a.zd[:] = [0.3, 0.1]
    v0 = a.energy()
    for _ in range(2000):
        a.step(np.zeros(2), K0, 0.0, 0.008)
        assert a.energy() == pytest.approx(v0, rel=1e-10)


def test_stable_at_any_rate_and_stiffness() -> None:
    for dt in (0.002, 0.008, 0.1):
        a = make()
        a.z[:] = 0.1
        for _ in range(int(5.0 / dt)):
            a.step(np.zeros(1), 5000.0 if dt < 0.05 else K0, 0.2, dt)
        assert abs(a.z[0]) < 0.1


# --- eq. 13 and the buffer distance -----------------------------------------------

def test_repulsive_force_by_hand() -> None:
    d = np.array([0.05, 0.1, 0.15, 0.0, np.inf, 0.19])
    delta = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.1])
    f = vac.repulsive_force(d, delta, 1000.0, 0.1, 0.2)
    # 1000 * (0.1 - 0.05) = 50 N; none at or beyond d_desired; 100 N at contact;
    # nothing in range -> 0; 0.19 m with a 0.1 m buffer: 1000 * (0.2 - 0.19) = 10 N
    assert f == pytest.approx([50.0, 0.0, 0.0, 100.0, 0.0, 10.0])


def test_beyond_detection_limit_no_force_whatever_the_buffer() -> None:
    f = vac.repulsive_force(np.array([0.2, 0.25]), np.array([0.5, 0.5]), 1000.0, 0.1, 0.2)
    assert f.tolist() == [0.0, 0.0]


def test_buffer_grows_only_for_an_approaching_human() -> None:
    mat = np.array([vac.HUMAN, vac.HUMAN, vac.HUMAN, vac.METAL, vac.PLASTIC, vac.NONE])
    app = np.array([0.1, -0.3, 2.0, 0.5, 0.5, 0.5])
    b = vac.buffer_distance(mat, app)
    assert b == pytest.approx([0.1 * vac.BUFFER_TIME_S, 0.0, vac.BUFFER_MAX_M, 0.0, 0.0, 0.0])


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.floats(0.0, 0.4), st.just(math.inf)),
       st.sampled_from([vac.NONE, vac.HUMAN, vac.METAL, vac.PLASTIC]), st.floats(-2.0, 2.0))
def test_scalar_eq13_is_the_vectorised_law(d: float, mat: int, v: float) -> None:
    delta, f = vac.eq13(d, mat, v, 1000.0, 0.1, 0.2)
    vd = vac.buffer_distance(np.array([mat]), np.array([v]))
    assert delta == pytest.approx(float(vd[0]), abs=1e-15)
    assert f == pytest.approx(float(vac.repulsive_force(np.array([d]), vd, 1000.0, 0.1,
                                                        0.2)[0]), abs=1e-12)


# --- stiffness schedule -----------------------------------------------------------

def test_stiffness_schedule_by_hand() -> None:
    sched = vac.stiffness_schedule
    kmin = vac.K_MIN_RATIO * K0
    assert sched(math.inf, 0.0, K0, 0.1, 0.2) == K0
    assert sched(0.2, 0.0, K0, 0.1, 0.2) == K0
    assert sched(0.15, 0.0, K0, 0.1, 0.2) == pytest.approx(kmin + 0.5 * (K0 - kmin))
    assert sched(0.1, 0.0, K0, 0.1, 0.2) == pytest.approx(kmin)
    assert sched(0.0, 0.0, K0, 0.1, 0.2) == pytest.approx(kmin)
    # a strong push keeps K high enough that |F| / K <= MAX_EXCURSION_M
    assert sched(0.0, 150.0, K0, 0.1, 0.2) == pytest.approx(150.0 / vac.MAX_EXCURSION_M)
    assert sched(0.0, 1e6, K0, 0.1, 0.2) == K0


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 0.3), st.floats(0.0, 0.3))
def test_stiffness_falls_as_the_obstacle_nears(d1: float, d2: float) -> None:
    lo, hi = sorted((d1, d2))
    assert vac.stiffness_schedule(lo, 0.0, K0, 0.1, 0.2) <= \
        vac.stiffness_schedule(hi, 0.0, K0, 0.1, 0.2) + 1e-9


# --- passivity (eqs. 4, 11, 12) ---------------------------------------------------

def test_stiffness_restore_limited_by_the_tank() -> None:
    a = make(1, e0=0.2)
    a.k = 100.0
    a.z[:] = 0.1
    s = a.step(np.zeros(1), K0, ALPHA0, 0.008)
    # 0.1 J above t_min pays 1/2 dK 0.01 = 0.1 -> dK = 20 N/m, not 900
    assert s.tank.limited and s.k == pytest.approx(120.0)
    assert a.tank.energy == pytest.approx(0.1)


def test_monitor_flags_energy_created_outside_the_tank() -> None:
    a = make(1)
    a.z[:] = 0.05
    a.step(np.zeros(1), K0, ALPHA0, 0.008)
    a.k = 5000.0          # a stiffness jump that bypasses the tank: not passive
    s = a.step(np.zeros(1), 5000.0, ALPHA0, 0.008)
    assert not s.passive
    assert s.dw > 0.0


tick = st.tuples(
    st.lists(st.floats(-200.0, 200.0), min_size=4, max_size=4),   # forces [N]
    st.floats(50.0, 2000.0),                                       # desired stiffness
    st.floats(0.0, 3.0),                                           # alpha
    st.sampled_from([0.002, 0.004, 0.008, 0.016]),                 # dt
    st.booleans(),                                                 # reset a component
)


@settings(max_examples=200, deadline=None)
@given(st.floats(0.1, 2.0), st.lists(tick, min_size=2, max_size=80))
def test_w_never_grows_faster_than_the_port_power(e0: float, ticks) -> None:
    """Eq. 12 tick by tick: W(k+1) - W(k) <= port energy of tick k (W, port from the
    public state, independently of the monitor's bookkeeping)."""
    a = VariableAdmittance(4, M, K0, EnergyTank(0.1, 2.0, e0), ALPHA0)
    w_prev = port_prev = None
    for f, k_des, alpha, dt, reset in ticks:
        f = np.array(f)
        z0, zd0 = a.z.copy(), a.zd.copy()
        s = a.step(f, k_des, alpha, dt)
        # W at this tick boundary: the new stiffness, the state before integrating
        w = 0.5 * s.k * float(z0 @ z0) + 0.5 * M * float(zd0 @ zd0) + a.tank.energy
        assert s.w == pytest.approx(w, rel=1e-12, abs=1e-12)
        assert 0.1 - 1e-12 <= a.tank.energy <= 2.0 + 1e-12
        if w_prev is not None:
            assert w - w_prev <= port_prev + 1e-9 * (1.0 + abs(w) + abs(port_prev))
            assert s.passive
        w_prev = w
        port_prev = dt * float(0.5 * (zd0 + a.zd) @ f)   # dt zm^T F_ext of this tick
        if reset:
            a.reset(slice(2, 4))


def test_bad_arguments_rejected() -> None:
    a = make(2)
    for args in ((np.zeros(2), K0, ALPHA0, 0.0), (np.zeros(2), -1.0, ALPHA0, 0.008),
                 (np.zeros(2), K0, math.nan, 0.008), (np.array([1.0, math.inf]), K0, 2.0, 0.008),
                 (np.zeros(3), K0, 2.0, 0.008)):
        with pytest.raises(ValueError):
            a.step(*args)
    with pytest.raises(ValueError):
        VariableAdmittance(0, M, K0, EnergyTank(0.1, 2.0, 1.0))
