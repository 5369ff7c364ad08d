"""Stuck detection and the escape planner (issue 11), unit and core level.

The planner's detours are checked against the UR10's collision meshes with coal (through
pinocchio's GeometryModel), not against the capsules the planner itself uses.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from common import config
from common.robot_model import ur10_urdf_path
from controller.core import ControllerCore
from controller.escape import CLEARANCE_M, STUCK_S, DetourPlanner, StuckMonitor
from controller.kinematics import Kinematics
from controller.links import LinkConstraints
from controller.memory import METAL, ObstacleMemory

CFG = config.load()
KIN = Kinematics(CFG)
START = np.array([-0.5, -1.6, 1.9, -1.871, -1.571, 0.0])
GOAL = np.array([0.9, -1.6, 1.9, -1.871, -1.571, 0.0])


def test_stuck_monitor_reports_no_progress_while_constrained():
    m = StuckMonitor()
    q = START.copy()
    t = 0.0
    # progress: never stuck, constrained or not
    while t < 4.0:
        q[0] += 0.003   # toward the goal, 1.2 of its 1.4 rad
        assert not m.update(t, q, GOAL, True)
        t += 0.01
    # no progress while unconstrained: not stuck
    t0 = t
    while t < t0 + 3.0:
        assert not m.update(t, q, GOAL, False)
        t += 0.01
    # no progress while constrained: stuck after STUCK_S, not before
    t1 = t
    while t < t1 + STUCK_S - 0.02:
        assert not m.update(t, q + 0.005 * np.sin(7 * t), GOAL, True)
        t += 0.01
    t += 0.03
    assert m.update(t, q, GOAL, True)


def _point_memory(point: np.ndarray) -> ObstacleMemory:
    """One remembered metal obstacle, a cap of 1 mm (i.e. a point) at ``point``."""
    mem = ObstacleMemory(1, capacity=4)
    n = np.array([[0.0, 0.0, 1.0]])
    mem.update(0.0, (point - np.array([0.0, 0.0, 0.001]))[None, :], n, np.array([0.001]),
               np.array([METAL], dtype=np.int64), np.zeros(1))
    return mem


def _mesh_distance_fn():
    model = KIN.model
    pkg = str(ur10_urdf_path().parents[4])  # the share dir holding example-robot-data
    geom = pin.buildGeomFromUrdf(model, str(ur10_urdf_path()), pin.GeometryType.COLLISION,
                                 package_dirs=[pkg])
    data, gdata = model.createData(), None
    import coal

    gdata = pin.GeometryData(geom)

    def dist(q: np.ndarray, point: np.ndarray) -> float:
        pin.updateGeometryPlacements(model, data, geom, gdata, q)
        best = np.inf
        sphere = coal.Sphere(1e-4)
        tf = coal.Transform3s(np.eye(3), point)
        for k, go in enumerate(geom.geometryObjects):
            if go.parentJoint == 0:
                continue  # the base does not move
            req, res = coal.DistanceRequest(), coal.DistanceResult()
            M = gdata.oMg[k]
            coal.distance(go.geometry, coal.Transform3s(M.rotation, M.translation), sphere,
                          tf, req, res)
            best = min(best, res.min_distance)
        return best
    return dist


def test_detour_planner_finds_a_path_clear_of_the_meshes():
    # a remembered point where the wrist passes half-way through the sweep
    pin.framesForwardKinematics(KIN.model, KIN.data, 0.5 * (START + GOAL))
    fid = KIN.model.getFrameId("wrist_2_link", pin.FrameType.BODY)
    point = KIN.data.oMf[fid].translation.copy()
    mem = _point_memory(point)
    lc = LinkConstraints(KIN.model, mem)
    planner = DetourPlanner(KIN.model, lc, KIN.q_lower, KIN.q_upper)
    assert not planner.valid(0.5 * (START + GOAL))   # the straight path is blocked
    via = planner.plan(START, GOAL)
    assert via is not None
    np.testing.assert_allclose(via[-1], GOAL, atol=1e-9)
    dist = _mesh_distance_fn()
    path = [START, *via]
    worst = np.inf
    for a, b in zip(path[:-1], path[1:], strict=True):
        n = max(2, int(np.max(np.abs(b - a)) / 0.01))
        for s in np.linspace(0.0, 1.0, n + 1):
            worst = min(worst, dist(a + s * (b - a), point))
    # the capsules contain the meshes: the meshes keep at least the planner's clearance
    # (less the 1 mm cap and the 0.02 rad edge-check resolution: ~1.5 mm of wrist travel)
    assert worst >= CLEARANCE_M - 0.005


def test_no_detour_when_the_goal_is_blocked():
    pin.framesForwardKinematics(KIN.model, KIN.data, GOAL)
    fid = KIN.model.getFrameId("wrist_3_link", pin.FrameType.BODY)
    mem = _point_memory(KIN.data.oMf[fid].translation.copy())
    planner = DetourPlanner(KIN.model, LinkConstraints(KIN.model, mem), KIN.q_lower,
                            KIN.q_upper)
    assert planner.plan(START, GOAL) is None


def _prox(b: int, t: float, d: float | None, mat: str = "metal") -> dict:
    return {"v": 1, "seq": 0, "t_pub": t, "board": b, "t_rx": t, "counter": 0,
            "distance_mm": d, "material": mat if d is not None else "none",
            "approach_speed_mm_s": 0.0, "cap_ff": 0.0, "ind_shift_ppm": 0.0,
            "sensor_flags": [], "health": "ok"}


@pytest.mark.parametrize("blocked_goal", [False, True])
def test_core_reports_stuck_then_escapes_or_holds(blocked_goal):
    """A board reads an obstacle 60 mm ahead whatever the arm does (a wall it cannot
    pass): no progress while constrained -> ``stuck`` after STUCK_S; with a detour the
    reference is re-planned (``escaping``); with the goal blocked it holds (a controlled
    stop, ``holding``)."""
    cfg = config.load(overrides={"trajectory": {"waypoints": [START.tolist(),
                                                               GOAL.tolist()]},
                                 "controller": {"obstacle_memory": True}})
    core = ControllerCore(cfg, KIN)
    q = START.copy()
    dt = core.period
    seen: list[str] = []
    modes: list[str] = []
    for k in range(int(6.0 / dt)):
        t = 100.0 + k * dt
        core.on_joint_state({"v": 1, "seq": k, "t_pub": t, "t_meas": t, "q": q.tolist(),
                             "qd": core.qd_cmd.tolist(), "source": "test"}, t)
        for b in CFG.board_ids:
            d = 60.0 if b == 10 else None   # the wrist board leading the sweep
            core.on_proximity(_prox(b, t, d), t)
            core.on_health({"v": 1, "board": b, "state": "ok"}, t)
        if blocked_goal and core.planner is not None:
            core.planner.valid = lambda q: False    # type: ignore[method-assign]
        cmd, st = core.step(t)
        q = q + np.asarray(cmd["qd"]) * dt
        seen.append(st["task_status"])
        modes.append(cmd["mode"])
    assert "stuck" in seen or "holding" in seen or "escaping" in seen
    first = next(i for i, s in enumerate(seen) if s != "running")
    assert first * dt >= STUCK_S
    if blocked_goal:
        assert seen[-1] == "holding" and modes[-1] in ("stopping", "stopped")
        assert np.allclose(core.qd_cmd, 0.0, atol=1e-9)
        assert core.escapes == 0 and core.stuck_events >= 1
    else:
        assert core.escapes >= 1


def test_no_motion_keeps_the_constraints_controlled_stop():
    """When the QP has no solution even after the relaxation (here: every solve fails),
    the full method brakes to zero within the joint acceleration limit (eq. 18)."""
    from controller.qp import QPResult

    cfg = config.load(overrides={"trajectory": {"waypoints": [START.tolist(),
                                                               GOAL.tolist()]},
                                 "controller": {"obstacle_memory": True}})
    core = ControllerCore(cfg, KIN)
    q = START.copy()
    dt = core.period
    a_max = cfg.controller.max_joint_acceleration_rad_s2
    prev = np.zeros(6)
    failing = False
    modes = []
    for k in range(int(2.5 / dt)):
        t = 100.0 + k * dt
        if k == int(1.5 / dt):   # moving by now; from here on no motion keeps the rows
            assert np.max(np.abs(core.qd_cmd)) > 0.05
            core.qp.solve_rows = lambda *a, **kw: QPResult(  # type: ignore[union-attr]
                np.zeros(6), False, "primal_infeasible", [], 0)
            failing = True
        core.on_joint_state({"v": 1, "seq": k, "t_pub": t, "t_meas": t, "q": q.tolist(),
                             "qd": core.qd_cmd.tolist(), "source": "test"}, t)
        for b in CFG.board_ids:
            core.on_proximity(_prox(b, t, 120.0 if b == 10 else None), t)
            core.on_health({"v": 1, "board": b, "state": "ok"}, t)
        cmd, _ = core.step(t)
        qd = np.asarray(cmd["qd"])
        if failing:
            modes.append(cmd["mode"])
            assert np.all(np.abs(qd - prev) <= a_max * dt + 1e-9)
            assert np.all(np.abs(qd) <= np.abs(prev) + 1e-12)   # never speeds up
        prev = qd
        q = q + qd * dt
    assert modes[0] == "stopping" and modes[-1] == "stopped"
    assert np.allclose(prev, 0.0)
