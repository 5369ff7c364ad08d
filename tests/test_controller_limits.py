"""Every command leaving ControllerCore respects the joint limits, in every variant.

The loops below run the real ``ControllerCore.step`` and integrate its commands as a
velocity-controlled robot does (q += qd dt, the joint state reported back at once).
Limits are checked against numbers that do not come from the code under test: the
URDF's velocity limits (NOTES.md section 7: 2.16, 2.16, 3.15, 3.2, 3.2, 3.2 rad/s), the
config's joint acceleration, and the position box the test itself sets.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from common import config
from common.config import ALGORITHMS
from controller.core import ControllerCore
from controller.kinematics import Kinematics

HOME = np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0])
URDF_QD_MAX = np.array([2.16, 2.16, 3.15, 3.2, 3.2, 3.2])
URDF_Q_UPPER = np.array([2.0, 2.0, 1.0, 2.0, 2.0, 2.0]) * np.pi   # elbow +-pi
URDF_Q_LOWER = -URDF_Q_UPPER
_CFG = config.load()
DT = 1.0 / _CFG.controller.rate_hz
A_JOINT = _CFG.controller.max_joint_acceleration_rad_s2
A_TCP = _CFG.controller.max_acceleration_m_s2
_KIN = Kinematics(_CFG)       # the test's own model of the arm (for the TCP Jacobian)


def _joints(q: np.ndarray, qd: np.ndarray, t: float) -> dict[str, Any]:
    return {"v": 1, "seq": 0, "t_pub": t, "t_meas": t, "q": q.tolist(), "qd": qd.tolist(),
            "source": "test"}


def _prox(board: int, d: float | None, mat: str, app: float, t: float,
          health: str = "ok") -> dict[str, Any]:
    return {"v": 1, "seq": 0, "t_pub": t, "board": board, "t_rx": t, "counter": 0,
            "distance_mm": d, "material": mat if d is not None else "none",
            "approach_speed_mm_s": app, "cap_ff": 0.0, "ind_shift_ppm": 0.0,
            "sensor_flags": [], "health": health}


def _assert_rate_limits(qd: np.ndarray, prev: np.ndarray) -> None:
    assert np.all(np.isfinite(qd))
    assert np.all(np.abs(qd) <= URDF_QD_MAX + 1e-9), qd
    assert np.abs(qd - prev).max() <= A_JOINT * DT * (1 + 1e-9) + 1e-12, (qd, prev)


# --- position limits: eq. 18 must not defeat eq. 15's braking ----------------------

reading = st.one_of(st.none(), st.tuples(st.floats(5.0, 190.0),
                                         st.sampled_from(["human", "metal"]),
                                         st.floats(-300.0, 300.0)))


@st.composite
def scenario(draw: st.DrawFn) -> dict[str, Any]:
    """A position box around HOME, joint targets beyond it that reverse, obstacle
    readings that flip every few ticks (sudden large changes of the desired motion), and
    from some tick on perhaps a fault that stops the arm: a board lost, the joint state
    silent (the core brakes on its own estimate of where the arm is), or the shell's
    shutdown stop."""
    margin = np.array(draw(st.lists(st.floats(0.05, 0.4), min_size=6, max_size=6)))
    lo = HOME - margin
    hi = HOME + np.array(draw(st.lists(st.floats(0.05, 0.4), min_size=6, max_size=6)))
    sign = np.array(draw(st.lists(st.sampled_from([-1.0, 1.0]), min_size=6, max_size=6)))
    reach = np.array(draw(st.lists(st.floats(0.3, 1.5), min_size=6, max_size=6)))
    n_wp = draw(st.integers(2, 4))
    wps = [HOME.tolist()] + [(HOME + sign * reach * (1 if k % 2 == 0 else -1)).tolist()
                            for k in range(n_wp)]
    flips = draw(st.lists(st.tuples(st.integers(2, 15),
                                    st.lists(reading, min_size=11, max_size=11)),
                          min_size=1, max_size=8))
    return {"lo": lo, "hi": hi, "wps": wps, "flips": flips,
            "speed": draw(st.sampled_from([0.3, 1.0])),
            "fault": (draw(st.sampled_from(["none", "lost", "silent", "shutdown"])),
                      draw(st.integers(20, 140)))}


def _overshoot(algorithm: str, sc: dict[str, Any], ticks: int) -> tuple[float, int]:
    """(largest excursion past a position limit [rad], <= 0 when none; ticks on which
    the controller reported a joint braking for its limit)."""
    cfg = config.load(overrides={"trajectory": {"waypoints": sc["wps"],
                                                "max_tcp_speed_m_s": sc["speed"]}})
    kin = Kinematics(cfg)
    # A cell's configured joint position limits (UR safety settings allow tighter ones
    # than the URDF's +-2 pi): the box the test drew.
    kin.q_lower = sc["lo"].copy()
    kin.q_upper = sc["hi"].copy()
    core = ControllerCore(cfg, kin=kin, algorithm=algorithm)
    q, qd, prev = HOME.copy(), np.zeros(6), np.zeros(6)
    schedule = [r for n, readings in sc["flips"] for r in [readings] * n]
    worst, braking = -np.inf, 0
    kind, k_fault = sc["fault"]
    for k in range(ticks):
        t = k * DT
        faulty = k >= k_fault
        if faulty and kind == "shutdown":
            qd = core.stop_tick(t, DT)
        else:
            if not (faulty and kind == "silent"):
                core.on_joint_state(_joints(q, qd, t), t)
            readings = schedule[k % len(schedule)]
            for b, r in zip(cfg.board_ids, readings, strict=True):
                health = "lost" if faulty and kind == "lost" and b == cfg.board_ids[0] \
                    else "ok"
                core.on_proximity(_prox(b, *(r or (None, "none", 0.0)), t, health), t)
            cmd, status = core.step(t)
            braking += bool(status["braking_joints"])
            qd = np.array(cmd["qd"])
            assert not faulty or cmd["mode"] in ("stopping", "stopped") or kind == "none" \
                or (kind == "silent" and k < k_fault + 3)
        _assert_rate_limits(qd, prev)
        prev = qd
        q = q + qd * DT
        worst = max(worst, float(np.max(q - sc["hi"])), float(np.max(sc["lo"] - q)))
    return worst, braking


def _check_no_overshoot(algorithm: str) -> None:
    braked: list[int] = []   # per draw: 1 if it reached a limit (braking or near)

    def check(sc: dict[str, Any]) -> None:
        worst, braking = _overshoot(algorithm, sc, 150)
        assert worst <= 1e-9, f"a joint went {worst} rad past its position limit"
        # test power: the core braked for a limit, or a joint came within 0.02 rad of one
        # (neo brakes with its own joint-limit dampers, which the core does not report)
        braked.append(int(braking > 0 or worst >= -0.02))

    # six random draws (new ones every run) for the property, then six fixed ones
    # (derandomize) whose test-power check judges the law, not the luck of the draw
    common = {"max_examples": 6, "deadline": None, "database": None,
              "suppress_health_check": [HealthCheck.too_slow]}
    settings(**common)(given(sc=scenario())(check))()
    braked.clear()
    settings(**common, derandomize=True)(given(sc=scenario())(check))()
    # the fixed draws did drive joints into their limits (else the property says nothing);
    # the `stop` baseline stops at the first near reading, `ssm` scales its speed to the
    # separation (to zero within its protective distance) and `neo`'s obstacle dampers
    # hold it back from these draws' targets (1 of the 6 reaches a limit), so their runs
    # rarely reach one (the zero-overshoot assertion above still holds for them)
    if algorithm not in ("stop", "ssm", "neo"):
        assert sum(b > 0 for b in braked) >= len(braked) // 2, braked


@pytest.mark.parametrize("algorithm", ALGORITHMS)  # every variant, baselines included
def test_no_joint_overshoots_its_position_limit(algorithm: str) -> None:
    _check_no_overshoot(algorithm)


# --- velocity, position and acceleration limits over random sensor inputs ------------

HUMAN_10MM = [[(10.0, "human", 0.0)] * 11] * 40


@settings(max_examples=25, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(algorithm=st.sampled_from(ALGORITHMS),
       q0=st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6),
       ticks=st.lists(st.lists(reading, min_size=11, max_size=11), min_size=5,
                      max_size=40))
@example(algorithm="vac", q0=[0.0] * 6, ticks=HUMAN_10MM)
@example(algorithm="vac+fuzzy", q0=[0.0] * 6, ticks=HUMAN_10MM)
@example(algorithm="vac+qp", q0=[0.0] * 6, ticks=HUMAN_10MM)
@example(algorithm="vac+qp+fuzzy", q0=[0.0] * 6, ticks=HUMAN_10MM)
@example(algorithm="vac+qp+fuzzy+vlim", q0=[0.0] * 6, ticks=HUMAN_10MM)
@example(algorithm="vac", q0=[0.999, 0.0, 0.999, 0.0, 0.0, 0.0], ticks=HUMAN_10MM)
def test_every_command_within_the_urdf_and_acceleration_limits(
        algorithm: str, q0: list[float], ticks: list[list[Any]]) -> None:
    """Random poses anywhere in the joint range (fractions of the URDF limits, so also
    right at them) and random readings on every board, each tick: every command is
    within the URDF's velocity limits and eq. 18's joint acceleration, the arm never
    passes a URDF position limit, and while no joint brakes for its position limit the
    TCP's acceleration is within controller.max_acceleration_m_s2."""
    cfg = _CFG
    core = ControllerCore(cfg, kin=Kinematics(cfg), algorithm=algorithm)
    q = np.array(q0) * URDF_Q_UPPER
    qd, prev = np.zeros(6), np.zeros(6)
    ran = False
    for k, readings in enumerate(ticks):
        t = k * DT
        core.on_joint_state(_joints(q, qd, t), t)
        for b, r in zip(cfg.board_ids, readings, strict=True):
            core.on_proximity(_prox(b, *(r or (None, "none", 0.0)), t), t)
        cmd, status = core.step(t)
        qd = np.array(cmd["qd"])
        _assert_rate_limits(qd, prev)
        if cmd["mode"] == "run" and not status["braking_joints"]:
            _KIN.update(q)
            dv = float(np.linalg.norm(_KIN.tcp_jacobian() @ (qd - prev)))
            assert dv <= A_TCP * DT * (1 + 1e-9) + 1e-12, (k, dv / DT)
        ran |= cmd["mode"] == "run"
        prev = qd
        q = q + qd * DT
        assert np.all(q <= URDF_Q_UPPER + 1e-9) and np.all(q >= URDF_Q_LOWER - 1e-9), q
    # the protective-stop baselines may rightly stay stopped through readings all near;
    # so may neo: with a person inside its dampers' stopping distance its QP can have no
    # feasible velocity, a controlled stop (5 mm on boards 9 and 10 from the first tick at
    # q = 0: qp primal_infeasible on every tick)
    assert ran or algorithm in ("stop", "ssm", "neo")
