"""The controller's reaction to a robot that stopped by itself (state/joints says
``motion_allowed: false``, as the UR backends do on a protective or emergency stop):
a controlled stop within the acceleration limit, and motion again only once the robot
interface allows it."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from common import config
from controller.core import ControllerCore


def prox(board: int, t: float, k: int) -> dict[str, Any]:
    return {"v": 1, "seq": k, "t_pub": t, "board": board, "t_rx": t, "counter": k % 16,
            "distance_mm": None, "material": "none", "approach_speed_mm_s": 0.0,
            "cap_ff": 0.0, "ind_shift_ppm": 0.0, "sensor_flags": [], "health": "ok"}


def test_controller_stops_under_control_while_the_robot_does_not_allow_motion() -> None:
    cfg = config.load()
    core = ControllerCore(cfg)
    dt = 1.0 / cfg.controller.rate_hz
    a_max = cfg.controller.max_joint_acceleration_rad_s2
    q = np.array(cfg.trajectory.waypoints[0], dtype=float)
    qd = np.zeros(6)
    cmds: list[dict[str, Any]] = []
    allowed = True

    def tick(k: int) -> dict[str, Any]:
        nonlocal q, qd
        t = k * dt
        js = {"v": 1, "seq": k, "t_pub": t, "t_meas": t, "q": q.tolist(),
              "qd": qd.tolist(), "source": "ur-cb2", "motion_allowed": allowed,
              "robot_reason": "" if allowed else "safety mode protective_stop (3)"}
        core.on_joint_state(js, t)
        for b in cfg.board_ids:
            core.on_proximity(prox(b, t, k), t)
        cmd, _ = core.step(t)
        cmds.append(cmd)
        qd = np.array(cmd["qd"])
        q = q + qd * dt
        return cmd

    ticks = iter(range(1, 10**6))
    for _ in range(250):  # 2 s along the trajectory
        tick(next(ticks))
    assert cmds[-1]["mode"] == "run"
    v0 = float(np.max(np.abs(cmds[-1]["qd"])))
    assert v0 > 0.01  # moving when the stop comes
    allowed = False
    n_stop = len(cmds)
    for _ in range(125):
        tick(next(ticks))
    stop = cmds[n_stop:]
    assert all(c["mode"] != "run" for c in stop)
    assert "robot: safety mode protective_stop (3)" in stop[0]["reason"]
    speeds = np.array([c["qd"] for c in cmds[n_stop - 1:]])
    acc = np.abs(np.diff(speeds, axis=0)) / dt
    assert acc.max() <= a_max * (1 + 1e-9)
    # at rest within v0 / a_max plus a tick, and it stays there
    n_rest = int(np.ceil(v0 / (a_max * dt))) + 1
    assert np.all(speeds[n_rest + 1:] == 0.0)
    # the robot interface allows motion again (re-armed): the controller moves again
    allowed = True
    for _ in range(60):
        tick(next(ticks))
    assert cmds[-1]["mode"] == "run" and cmds[-1]["reason"] == ""
    assert float(np.max(np.abs(cmds[-1]["qd"]))) > 0.0


@pytest.mark.parametrize("bad", ["no", 0, None, [True]])
def test_a_malformed_motion_allowed_is_counted_and_the_state_dropped(bad: object) -> None:
    core = ControllerCore(config.load())
    js = {"v": 1, "seq": 0, "t_pub": 0.0, "t_meas": 0.0, "q": [0.0] * 6, "qd": [0.0] * 6,
          "source": "ur-cb2", "motion_allowed": bad}
    core.on_joint_state(js, 0.0)
    assert "motion_allowed" in (core.last_malformed or "")
    assert "no joint state" in core.input_problems(0.0)
