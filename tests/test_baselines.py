"""Peer baselines (controller/baselines.py) against values computed by hand from their
sources: ISO/TS 15066 5.5.4.2.3 eq. 1 (ssm), roboticstoolbox-python's
link_collision_damper (neo), and the stop/resume rule of a proximity skin (stop)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common import config
from controller.baselines import (
    RESUME_HOLD_S,
    neo_damper_row,
    protective_separation,
    ssm_allowed_speed,
)
from controller.core import ControllerCore
from controller.kinematics import Kinematics

BOARD = 6  # forearm +y: leads in the default sweep (shoulder pan 0 -> 1.2 rad)


def test_ssm_speed_is_the_root_of_iso_ts_15066_eq_1():
    # S = 0.16 m, v_h = 1.6 m/s, T_r = 0.026 s, a = 5 m/s^2, C = 0, Z = 0.02 m:
    # b = 0.026 + 1.6 / 5 = 0.346, c = 1.6 * 0.026 + 0.02 - 0.16 = -0.0984,
    # v = 5 (-0.346 + sqrt(0.346^2 + 2 * 0.0984 / 5)) = 5 (0.398844 - 0.346) = 0.26422
    v = ssm_allowed_speed(0.16, 1.6, 0.026, 5.0)
    assert v == pytest.approx(0.26422, abs=1e-4)
    # eq. 1 written out here: S_p = v_h (T_r + T_s) + v_r T_r + v_r^2 / 2a + C + Z
    s_p = 1.6 * (0.026 + v / 5.0) + v * 0.026 + v * v / 10.0 + 0.0 + 0.02
    assert s_p == pytest.approx(0.16, abs=1e-9)
    assert protective_separation(v, 1.6, 0.026, 5.0) == pytest.approx(0.16, abs=1e-9)
    # at rest S_p = v_h T_r + Z = 0.0616 m: closer than that is a protective stop
    assert ssm_allowed_speed(0.0615, 1.6, 0.026, 5.0) == 0.0
    assert ssm_allowed_speed(0.0617, 1.6, 0.026, 5.0) > 0.0
    # a fixture (v_h = 0) at 0.2 m: 5 (-0.026 + sqrt(0.026^2 + 2 * 0.18 / 5)) = 1.21793
    assert ssm_allowed_speed(0.2, 0.0, 0.026, 5.0) == pytest.approx(1.21793, abs=1e-4)


def test_neo_damper_row_is_the_toolbox_formula():
    J = np.arange(18.0).reshape(3, 6)
    n = np.array([0.0, 1.0, 0.0])
    a, b = neo_damper_row(n, J, d=0.1, di=0.2, ds=0.05, xi=1.0)
    assert a == pytest.approx(J[1])
    assert b == pytest.approx(1.0 * (0.1 - 0.05) / (0.2 - 0.05))  # 1/3 m/s
    assert neo_damper_row(n, J, 0.05, 0.2, 0.05, 1.0)[1] == pytest.approx(0.0)
    assert neo_damper_row(n, J, 0.2, 0.2, 0.05, 1.0)[1] == pytest.approx(1.0)
    # an obstacle coming at 0.1 m/s (n^T v_obstacle = -0.1) tightens it by as much
    assert neo_damper_row(n, J, 0.1, 0.2, 0.05, 1.0, -0.1)[1] == pytest.approx(1 / 3 - 0.1)


class Loop:
    """A core, a kinematic arm (q += qd dt) and one board reading what the test says."""

    def __init__(self, algorithm: str):
        self.cfg = config.load()
        self.core = ControllerCore(self.cfg, algorithm=algorithm)
        self.kin = Kinematics(self.cfg)
        self.dt = 1.0 / self.cfg.controller.rate_hz
        self.q = np.array(self.cfg.trajectory.waypoints[0], dtype=float)
        self.qd = np.zeros(6)
        self.t = 0.0
        self.reading: tuple[float | None, str] = (None, "none")

    def tick(self) -> dict:
        c = self.core
        c.on_joint_state({"v": 1, "seq": 0, "t_pub": self.t, "t_meas": self.t,
                          "q": self.q.tolist(), "qd": self.qd.tolist()}, self.t)
        for b in self.cfg.board_ids:
            d, mat = self.reading if b == BOARD else (None, "none")
            c.on_proximity({"v": 1, "seq": 0, "t_pub": self.t, "board": b, "t_rx": self.t,
                            "distance_mm": d, "material": mat, "approach_speed_mm_s": 0.0,
                            "health": "ok"}, self.t)
        cmd, status = c.step(self.t)
        self.qd = np.array(cmd["qd"])
        self.q_cmd = self.q.copy()  # the pose the command was computed at
        self.q = self.q + self.qd * self.dt
        self.t = round(self.t + self.dt, 9)
        return status

    def directed_speed(self) -> float:
        """The board's speed towards what it sees (along its normal) [m/s], commanded, at
        the pose the command was computed at."""
        self.kin.update(self.q_cmd)
        i = self.kin.board_index[BOARD]
        return float(self.kin.sensor_normals()[i] @ (self.kin.sensor_jacobians()[i] @ self.qd))

    def until(self, t: float) -> list[dict]:
        out = []
        while self.t < t - 1e-9:
            out.append(self.tick())
        return out


@pytest.mark.parametrize("algorithm", ["stop", "ssm", "neo"])
def test_tracks_the_trajectory_to_the_end_without_obstacles(algorithm):
    lp = Loop(algorithm)
    goal = np.array(lp.cfg.trajectory.waypoints[-1])
    x, sts = [], []
    while not lp.core.done and lp.t < 10.0:
        sts.append(lp.tick())
        lp.kin.update(lp.q)
        x.append(lp.kin.tcp_position())
    assert lp.core.done
    lp.until(lp.t + 0.5)
    assert np.abs(lp.q - goal).max() < 1e-3
    assert all(s["mode"] == "run" for s in sts[1:])
    assert max(s["tcp_error_m"] for s in sts[1:]) < 5e-3
    v = np.linalg.norm(np.diff(np.array(x), axis=0), axis=1) / lp.dt
    assert v.max() <= lp.cfg.trajectory.max_tcp_speed_m_s * 1.03


def test_stop_stops_within_the_acceleration_limit_and_resumes_after_the_hold():
    lp = Loop("stop")
    lp.until(1.5)
    assert lp.directed_speed() > 0.05  # sweeping towards where the board looks
    lp.reading = (90.0, "human")      # below the 100 mm threshold (desired distance)
    a_dt = lp.cfg.controller.max_joint_acceleration_rad_s2 * lp.dt
    prev = lp.qd.copy()
    sts = lp.until(2.5)
    for s in sts:
        assert s["mode"] in ("stopping", "stopped")
        qd = np.array(s["qd_cmd"])
        assert np.max(np.abs(qd - prev)) <= a_dt + 1e-9
        prev = qd
    assert sts[-1]["mode"] == "stopped"
    lp.reading = (110.0, "human")  # above the threshold, inside the hysteresis: stays
    assert all(s["mode"] == "stopped" for s in lp.until(3.5))
    lp.reading = (125.0, "human")  # clear: resumes after RESUME_HOLD_S
    sts = lp.until(3.5 + RESUME_HOLD_S + 0.1)
    first_run = next(k for k, s in enumerate(sts) if s["mode"] == "run")
    assert first_run * lp.dt == pytest.approx(RESUME_HOLD_S, abs=2 * lp.dt)


def test_ssm_keeps_the_directed_speed_below_the_iso_speed():
    lp = Loop("ssm")
    lp.until(1.5)
    v_free = lp.directed_speed()
    d = 0.07
    lp.reading = (1000 * d, "human")
    lp.until(2.5)
    c = lp.cfg
    v_iso = ssm_allowed_speed(d, 1.6, 1.0 / c.sensors.rate_hz + 2.0 / c.controller.rate_hz,
                              c.controller.max_acceleration_m_s2)
    assert v_iso < v_free
    for _ in range(50):
        s = lp.tick()
        assert s["mode"] == "run"
        assert lp.directed_speed() <= v_iso * 1.05 + 1e-3
    lp.reading = (55.0, "human")  # inside v_h T_r + Z: protective stop
    assert lp.until(3.5)[-1]["mode"] == "stopped"


def test_neo_keeps_the_damper_row():
    lp = Loop("neo")
    lp.until(1.5)
    v_free = lp.directed_speed()
    d = 0.055
    lp.reading = (1000 * d, "metal")
    lp.until(2.0)
    bound = 1.0 * (d - 0.05) / (lp.cfg.controller.detection_limit_mm / 1000.0 - 0.05)
    assert bound < v_free  # the row binds
    for _ in range(40):
        s = lp.tick()
        assert s["mode"] == "run"
        assert lp.directed_speed() <= bound + 1e-6
    assert not math.isnan(lp.directed_speed())
