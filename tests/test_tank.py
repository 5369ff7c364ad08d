"""Energy tank (eqs. 7-12): hand-computed cases, bounds and the clamp-before-apply rule."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.tank import EnergyTank


def tank(e: float = 1.0) -> EnergyTank:
    return EnergyTank(0.1, 2.0, e)


def test_increase_paid_in_full_when_affordable() -> None:
    tk = tank(1.0)
    # 1/2 dK |x~|^2 = 0.5 * 100 * 0.01 = 0.5 J
    k, paid, back, gamma, limited = tk.pay_stiffness(500.0, 600.0, 0.01)
    assert (k, paid, back, gamma, limited) == (600.0, pytest.approx(0.5), 0.0, 1.0, False)
    assert tk.energy == pytest.approx(0.5)


def test_increase_clamped_to_what_the_tank_can_pay() -> None:
    tk = tank(0.3)
    # needs 0.5 J, only 0.3 - 0.1 = 0.2 J above t_min: dK = 2 * 0.2 / 0.01 = 40 N/m
    k, paid, _, _, limited = tk.pay_stiffness(500.0, 600.0, 0.01)
    assert limited
    assert k == pytest.approx(540.0)
    assert paid == pytest.approx(0.2)
    assert tk.energy == pytest.approx(0.1)
    # an empty tank pays nothing more: the stiffness stays where it is
    k2, paid2, _, _, limited2 = tk.pay_stiffness(k, 600.0, 0.01)
    assert limited2 and k2 == pytest.approx(540.0) and paid2 == 0.0
    assert tk.energy == pytest.approx(0.1)


def test_increase_at_zero_error_is_free() -> None:
    tk = tank(0.1)
    k, paid, _, _, limited = tk.pay_stiffness(100.0, 1000.0, 0.0)
    assert (k, paid, limited) == (1000.0, 0.0, False)
    assert tk.energy == 0.1


def test_decrease_returns_its_energy() -> None:
    tk = tank(1.0)
    k, paid, back, gamma, _ = tk.pay_stiffness(600.0, 500.0, 0.01)
    assert k == 500.0 and paid == 0.0 and gamma == 1.0
    assert back == pytest.approx(0.5)
    assert tk.energy == pytest.approx(1.5)


def test_decrease_with_full_tank_returns_nothing() -> None:
    tk = tank(2.0)
    assert tk.sigma == 0.0
    k, _, back, gamma, _ = tk.pay_stiffness(600.0, 500.0, 0.01)
    assert k == 500.0 and back == 0.0 and gamma == 0.0   # eq. 9: gamma = sigma
    assert tk.energy == 2.0


def test_return_and_storage_clamped_at_the_top() -> None:
    tk = tank(1.8)
    _, _, back, _, _ = tk.pay_stiffness(600.0, 500.0, 0.01)   # 0.5 J offered
    assert back == pytest.approx(0.2)
    assert tk.energy == pytest.approx(2.0)
    tk = tank(1.9)
    assert tk.store(0.5) == pytest.approx(0.1)
    assert tk.energy == pytest.approx(2.0)
    assert tk.store(0.5) == 0.0            # sigma = 0: no more storage


def test_step_stores_before_paying() -> None:
    tk = tank(0.15)
    # alone the tank could pay 0.05 J; with the 0.45 J just dissipated it pays 0.5 J
    s = tk.step(500.0, 600.0, 0.01, dissipated_j=0.45)
    assert s.stored == pytest.approx(0.45)
    assert s.paid == pytest.approx(0.5)
    assert s.k == 600.0 and not s.limited
    assert s.energy == pytest.approx(0.1)


def test_state_is_sqrt_two_t() -> None:
    assert tank(1.28).state == pytest.approx(math.sqrt(2 * 1.28))   # eq. 7


@pytest.mark.parametrize("args", [(0.0, 2.0, 1.0), (0.1, 0.1, 0.1), (0.5, 2.0, 0.2),
                                  (0.1, 2.0, 2.5), (0.1, math.inf, 1.0),
                                  (math.nan, 2.0, 1.0)])
def test_bad_bounds_rejected(args: tuple[float, float, float]) -> None:
    with pytest.raises(ValueError):
        EnergyTank(*args)


def test_non_finite_inputs_rejected() -> None:
    tk = tank()
    with pytest.raises(ValueError):
        tk.store(math.nan)
    with pytest.raises(ValueError):
        tk.pay_stiffness(100.0, math.inf, 0.1)
    assert tk.energy == 1.0


ops = st.lists(st.tuples(st.floats(0.0, 5.0),            # dissipated energy [J]
                         st.floats(10.0, 3000.0),        # desired stiffness
                         st.floats(0.0, 1.0)),           # |x~|^2
               min_size=1, max_size=60)


@settings(max_examples=300, deadline=None)
@given(st.floats(0.1, 2.0), st.floats(10.0, 3000.0), ops)
def test_bounds_and_accounting_hold_for_any_sequence(e0: float, k0: float, seq) -> None:
    tk = EnergyTank(0.1, 2.0, e0)
    k = k0
    for diss, k_des, xsq in seq:
        before = tk.energy
        s = tk.step(k, k_des, xsq, diss)
        # eq. 9 bounds, checked after every tick (never corrected a tick late)
        assert 0.1 - 1e-12 <= tk.energy <= 2.0 + 1e-12
        # the applied stiffness lies between the old and the requested one
        assert min(k, k_des) - 1e-9 <= s.k <= max(k, k_des) + 1e-9
        # energy accounting: what came in minus what went out
        assert tk.energy == pytest.approx(before + s.stored + s.returned - s.paid, abs=1e-9)
        # the tank pays exactly the spring energy of the applied increase
        if s.k > k:
            assert s.paid == pytest.approx(0.5 * (s.k - k) * xsq, rel=1e-9, abs=1e-12)
        if s.limited:
            assert s.k < k_des and tk.energy == pytest.approx(0.1)
        else:
            assert s.k == k_des
        k = s.k
