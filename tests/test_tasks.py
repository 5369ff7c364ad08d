"""The task interface's core (controller/tasks.py): goals checked against the UR10's
joint ranges, queue / pre-emption / cancel, and, in lock-step with the real controller
core and the pybullet arm, the outcomes ``succeeded`` and ``stuck`` and the streamed
reference.

Independent references: the UR10's joint ranges (UR10 technical specification: +-360 deg
on every joint; the URDF the project uses narrows the elbow to +-180 deg), the arm's
measured joint positions (pybullet physics) and its ground-truth clearances.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from common import topics
from common.config import load
from controller.tasks import TaskLimits, TaskManager, parse_goal, remaining_rad

Q0 = [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]
Q1 = [0.6, -1.9, 1.9, -1.571, -1.571, 0.0]
TWO_PI = 2.0 * math.pi
LIMITS = TaskLimits((-TWO_PI, -TWO_PI, -math.pi, -TWO_PI, -TWO_PI, -TWO_PI),
                    (TWO_PI, TWO_PI, math.pi, TWO_PI, TWO_PI, TWO_PI), 0.3,
                    stuck_timeout_s=1.0)
RUN = {"mode": "run", "reason": "", "done": False, "waypoint_next": 0, "qp_active": []}
ROBOT_OK = {"v": 1, "seq": 0, "t_pub": 0.0, "backend": "pybullet", "watchdog": "active"}


def goal(gid: str, *wps: list[float], **kw: Any) -> dict[str, Any]:
    return {"v": 1, "seq": 1, "t_pub": 0.0, "goal_id": gid,
            "waypoints": [list(w) for w in wps] or [Q1], **kw}


def manager(t: float = 0.0) -> TaskManager:
    m = TaskManager(LIMITS)
    m.on_robot_status(ROBOT_OK, t)
    return m


# -- validation ------------------------------------------------------------------------

def test_goal_outside_the_ur10_joint_range_is_rejected_with_the_joint_named() -> None:
    # +-360 deg (6.283 rad) on the base: 6.2 is inside, 6.4 outside; elbow +-180 deg.
    m = manager()
    ok = m.submit(goal("in", [6.2, -1.9, 1.9, -1.571, -1.571, 0.0]), 0.0, "run", "")
    assert ok["accepted"], ok
    bad = m.submit(goal("out", Q0, [6.4, -1.9, 1.9, -1.571, -1.571, 0.0], on_busy="queue"),
                   0.0, "run", "")
    assert not bad["accepted"]
    assert bad["reason"].startswith("outside joint limits: waypoints[1] joint 0 = 6.4000")
    elbow = m.submit(goal("elbow", [0.0, -1.9, 3.3, -1.571, -1.571, 0.0], on_busy="queue"),
                     0.0, "run", "")
    assert "joint 2" in elbow["reason"] and "[-3.1416, 3.1416]" in elbow["reason"]


@pytest.mark.parametrize(("patch", "expect"), [
    ({"waypoints": []}, "malformed: waypoints"),
    ({"waypoints": [[0.0] * 5]}, "malformed: waypoints[0]"),
    ({"waypoints": [[0.0, 0.0, float("nan"), 0.0, 0.0, 0.0]]}, "malformed: waypoints[0]"),
    ({"goal_id": ""}, "malformed: goal_id"),
    ({"max_tcp_speed_m_s": 0.0}, "malformed: max_tcp_speed_m_s"),
    ({"max_tcp_speed_m_s": 5.0}, "malformed: max_tcp_speed_m_s"),
    ({"dwell_s": -1.0}, "malformed: dwell_s"),
    ({"v": 2}, "malformed: not a version 1"),
    ({"on_busy": "maybe"}, "malformed: on_busy"),
])
def test_malformed_goal_is_rejected_with_the_field(patch: dict, expect: str) -> None:
    ack = manager().submit({**goal("g"), **patch}, 0.0, "run", "")
    assert not ack["accepted"] and ack["reason"].startswith(expect), ack


def test_goal_rejected_when_the_robot_or_the_controller_is_not_ready() -> None:
    m = TaskManager(LIMITS)
    assert m.submit(goal("a"), 0.0, "run", "")["reason"] == \
        "robot not running: no robot/status"
    m.on_robot_status(ROBOT_OK, 0.0)
    # robot/status comes at 10 Hz: 0.5 s without one is 5 missed periods
    assert m.submit(goal("b"), 0.6, "run", "")["reason"].startswith(
        "robot not running: robot/status stale")
    m.on_robot_status({**ROBOT_OK, "backend": "ur-rtde", "connected": False}, 1.0)
    assert "not connected" in m.submit(goal("c"), 1.0, "run", "")["reason"]
    m.on_robot_status(ROBOT_OK, 1.0)
    ack = m.submit(goal("d"), 1.0, "stopped", "board 6 lost")
    assert ack["reason"] == "controller not ready: board 6 lost"
    assert m.submit(goal("e"), 1.0, "run", "")["accepted"]
    assert m.rejected == 4


# -- queue, pre-emption, cancel ---------------------------------------------------------

def test_busy_reject_queue_preempt_and_cancel() -> None:
    m = manager()
    assert m.submit(goal("a"), 0.0, "run", "")["accepted"]
    plan = m.take_plan()
    assert plan is not None and plan.goal_id == "a" and plan.waypoints == (tuple(Q1),)
    busy = m.submit(goal("b"), 0.0, "run", "")
    assert not busy["accepted"] and busy["reason"].startswith("busy: goal 'a' is active")
    assert m.submit(goal("c", on_busy="queue"), 0.0, "run", "")["accepted"]
    assert m.take_plan() is None          # queued: a keeps running
    out = m.update(0.01, Q0, RUN)
    assert [(s["goal_id"], s["status"]) for s in out][-1] == ("a", "active")
    assert out[-1]["queued"] == ["c"]
    # d pre-empts: a and the queued c are aborted, d starts at once
    assert m.submit(goal("d", on_busy="preempt"), 0.02, "run", "")["accepted"]
    assert m.take_plan().goal_id == "d"
    ends = {s["goal_id"]: (s["status"], s["reason"]) for s in m.update(0.03, Q0, RUN)}
    assert ends["a"] == ("aborted", "preempted by 'd'")
    assert ends["c"] == ("aborted", "preempted by 'd'")
    # cancel: d aborted, the reference becomes "hold the pose"
    assert m.cancel({"v": 1, "seq": 3, "goal_id": "d"}, 0.04)["accepted"]
    hold = m.take_plan()
    assert hold is not None and hold.waypoints == () and hold.goal_id is None
    last = m.update(0.05, Q0, RUN)[-1]
    assert (last["goal_id"], last["status"], last["reason"], last["terminal"]) == \
        ("d", "aborted", "cancelled", True)
    miss = m.cancel({"v": 1, "seq": 4, "goal_id": "zz"}, 0.06)
    assert not miss["accepted"] and "no such goal" in miss["reason"]
    # a used id is refused: outcomes stay unambiguous
    assert "already used" in m.submit(goal("d"), 0.07, "run", "")["reason"]


def test_queued_goal_starts_when_the_active_one_succeeds() -> None:
    m = manager()
    m.submit(goal("a"), 0.0, "run", "")
    m.submit(goal("b", Q0, on_busy="queue"), 0.0, "run", "")
    m.take_plan()
    m.update(0.01, Q0, RUN)
    near = [Q1[0] + 0.005, *Q1[1:]]   # within 0.01 rad of the last waypoint
    out = m.update(0.02, near, {**RUN, "done": True, "waypoint_next": 1})
    assert ("a", "succeeded") in [(s["goal_id"], s["status"]) for s in out]
    assert m.take_plan().goal_id == "b"
    # not near enough: the reference may be done but the goal is not
    m2 = manager()
    m2.submit(goal("a"), 0.0, "run", "")
    m2.take_plan()
    out = m2.update(0.1, [Q1[0] - 0.05, *Q1[1:]], {**RUN, "done": True})
    assert out[-1]["status"] == "active"


def test_status_slowed_stopped_and_stuck() -> None:
    m = manager()
    m.submit(goal("a"), 0.0, "run", "")
    m.take_plan()
    assert m.update(0.0, Q0, {**RUN, "qp_active": ["obstacle:10"]})[-1]["status"] == "slowed"
    assert m.update(0.01, Q0, {**RUN, "v_allowed_m_s": 0.25}) == []   # no change: quiet
    s = m.update(0.02, Q0, {**RUN, "mode": "stopping", "reason": "board 6 lost"})[-1]
    assert (s["status"], s["reason"]) == ("stopped", "board 6 lost")
    assert m.update(0.03, Q0, RUN)[-1]["status"] == "active"
    # held still while running for stuck_timeout_s (1 s): stuck, remaining distance given
    t, last = 0.03, None
    while t < 1.2 and last is None:
        t += 0.008
        last = next((x for x in m.update(t, Q0, RUN) if x["status"] == "stuck"), None)
    assert last is not None and last["terminal"]
    assert last["remaining_rad"] == pytest.approx(0.6)
    # 1 s of running time (the 0.01 s spent stopped not counted), to a tick
    assert 1.01 <= t <= 1.01 + 0.008 + 1e-9
    # time stopped does not count towards stuck
    m2 = manager()
    m2.submit(goal("a"), 0.0, "run", "")
    m2.take_plan()
    for i in range(300):
        out = m2.update(0.008 * i, Q0, {**RUN, "mode": "stopped", "reason": "x"})
    assert all(o["status"] == "stopped" for o in out)


def test_steady_status_rate() -> None:
    m = manager()
    m.submit(goal("a"), 0.0, "run", "")
    m.take_plan()
    n = sum(len(m.update(0.008 * i, Q0, RUN)) for i in range(1, 126))  # 1 s at 125 Hz
    assert 10 <= n <= 12  # 10 Hz, plus the change accepted -> active


def test_remaining_distance_is_the_joint_path_length() -> None:
    wps = np.array([Q1, Q0])
    assert remaining_rad(np.array(Q0), wps, 0) == pytest.approx(1.2)
    assert remaining_rad(np.array(Q0), wps, 1) == pytest.approx(0.0)
    g = parse_goal(goal("x", Q0, Q1, dwell_s=0.5, max_tcp_speed_m_s=0.2), LIMITS, 0.0)
    assert (g.dwell_s, g.speed_m_s, g.waypoints.shape) == (0.5, 0.2, (2, 6))


# -- lock-step: the real core and the pybullet arm ---------------------------------------

class Cell:
    """LockstepStack plus a TaskRunner, ticked as the controller process does."""

    def __init__(self, obstacles: tuple = (), scenario: Any = None,
                 **traj: Any) -> None:
        from common.config import merge
        from controller.tasks import TaskRunner
        from proxgate.sim.lockstep import LockstepStack
        from robot_iface.world import Scenario, load_scenario

        if scenario is not None:
            sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
            self.cfg = load(None, merge(sc.config, {"trajectory": {"source": "goals",
                                                                   **traj}}))
        else:
            sc = Scenario("tasks", "", obstacles=obstacles)
            self.cfg = load(None, {"trajectory": {"source": "goals", "waypoints": [Q0, Q0],
                                                  **traj}})
        self.stack = LockstepStack(self.cfg, sc)
        self.runner = TaskRunner.from_config(self.stack.controller, self.cfg)
        self.statuses: list[dict[str, Any]] = []
        self.min_clear_mm = math.inf
        self.contacts = 0
        self.pan: list[float] = []

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            st = self.stack
            t = st.t
            self.runner.on_robot_status({**ROBOT_OK, "watchdog": st.guard.state}, t)
            self.runner.before_step(t)
            st.step()
            topics.dumps(st.last_status or {})   # what the process publishes: valid JSON
            self.statuses += self.runner.after_step(t, st.last_status or {})
            ds = [s["distance_mm"] for s in (st.last_truth or {"sensors": {}})["sensors"]
                  .values() if s.get("distance_mm") is not None]
            self.min_clear_mm = min([self.min_clear_mm, *ds])
            self.contacts += len(st.arm.contacts())
            self.pan.append(float(st.arm.joint_positions()[0]))

    def until(self, pred: Any, limit_s: float) -> None:
        end = self.stack.t + limit_s
        while not pred() and self.stack.t < end:
            self.tick()
        assert pred(), f"not within {limit_s} s; last status {self.statuses[-1:]}"

    def ready(self) -> None:
        self.until(lambda: self.stack.controller.mode == "run", 5.0)

    def send(self, msg: dict[str, Any]) -> dict[str, Any]:
        self.runner.on_goal(msg, self.stack.t)
        return self.runner.take_acks()[-1]

    def outcome(self, gid: str) -> dict[str, Any] | None:
        return next((s for s in self.statuses if s["goal_id"] == gid and s["terminal"]),
                    None)

    def close(self) -> None:
        self.stack.close()


def test_lockstep_goal_succeeds_where_the_arm_really_is() -> None:
    cell = Cell()
    try:
        early = cell.send(goal("early"))
        assert early["reason"] == "robot not running: no robot/status"
        # the robot runs, the controller has not ticked yet (no joint state): not ready
        cell.runner.on_robot_status({**ROBOT_OK, "watchdog": cell.stack.guard.state},
                                    cell.stack.t)
        early = cell.send(goal("early"))
        assert not early["accepted"] and early["reason"].startswith("controller not ready")
        cell.ready()
        ack = cell.send(goal("g1", Q1, max_tcp_speed_m_s=0.3))
        assert ack["accepted"], ack
        cell.until(lambda: cell.outcome("g1") is not None, 15.0)
        out = cell.outcome("g1")
        assert out["status"] == "succeeded"
        # pybullet's measured joints at the goal (physics, not the controller's reference)
        q = cell.stack.arm.joint_positions()
        assert np.max(np.abs(np.asarray(q) - Q1)) <= 0.01
        seen = [s["status"] for s in cell.statuses if s["goal_id"] == "g1"]
        assert seen[0] == "accepted" and "active" in seen
        # and then it holds the pose
        cell.tick(60)
        assert np.max(np.abs(np.asarray(cell.stack.arm.joint_positions()) - Q1)) <= 0.01
    finally:
        cell.close()


def _wall() -> Any:
    """A metal wall across the base-pan sweep from Q0 to Q2 (half-way: on the TCP's bearing
    at pan 0.6), from 0.35 m to 1.2 m out and 1.5 m high: neither the TCP nor the wrist
    can get past it."""
    from robot_iface.world import Obstacle

    bearing = math.atan2(0.41205914, 0.31199365)  # the TCP at pan 0.6 (kinematics)
    r = (0.35 + 1.2) / 2
    return Obstacle(name="wall", material="metal", shape="box", key="wall",
                    size=(0.85, 0.04, 1.5),
                    pos=(r * math.cos(bearing), r * math.sin(bearing), 0.75),
                    rpy=(0.0, 0.0, bearing))


def test_lockstep_arm_trapped_by_a_wall_is_reported_stuck() -> None:
    cell = Cell(obstacles=(_wall(),), stuck_timeout_s=2.0)
    try:
        cell.ready()
        assert cell.send(goal("trap", [1.2, *Q1[1:]]))["accepted"]
        cell.until(lambda: cell.outcome("trap") is not None, 25.0)
        out = cell.outcome("trap")
        assert out["status"] == "stuck", out
        assert out["remaining_rad"] > 0.3
        seen = {s["status"] for s in cell.statuses if s["goal_id"] == "trap"}
        assert "slowed" in seen           # the constraints acted on the way in
        # pybullet's arm: short of the wall's bearing, and in the last 2 s it got no nearer
        # to the goal (the wall's admittance force even pushed it back)
        pan = np.array(cell.pan[-250:])
        assert pan.max() < 0.6 and pan.max() - pan[0] < 0.01
        # after stuck, the reference is no longer the goal: it does not go on pushing
        n = len(cell.pan)
        cell.tick(125)
        assert max(cell.pan[n:]) <= pan[-1] + 0.01
    finally:
        cell.close()


def test_lockstep_streamed_reference_then_stale_stream_stops() -> None:
    cell = Cell(reference_timeout_s=0.1)
    try:
        cell.ready()
        runner, st = cell.runner, cell.stack
        qd = [0.2, 0.0, 0.0, 0.0, 0.0, 0.0]
        for _ in range(125):   # 1 s of 0.2 rad/s on the base, one message per tick
            assert runner.on_reference({"v": 1, "seq": 0, "t_pub": st.t, "qd": qd}, st.t) == ""
            cell.tick()
        q = np.asarray(st.arm.joint_positions())
        assert 0.12 < q[0] < 0.22, q       # followed the stream (ramp-up within eq. 18)
        assert abs(st.arm.joint_velocities()[0] - 0.2) < 0.03
        # the stream stops: a controlled stop, reported with the reason
        cell.tick(int(0.1 * 125) + 40)
        assert abs(st.arm.joint_velocities()[0]) < 1e-3
        s = [m for m in cell.statuses if m.get("stream")][-1]
        assert s["status"] == "stopped" and s["reason"].startswith("reference stale")
        q_stop = np.asarray(st.arm.joint_positions())
        cell.tick(60)
        assert np.max(np.abs(np.asarray(st.arm.joint_positions()) - q_stop)) < 2e-3
        # a goal is accepted once the stream is stale, and takes over
        assert cell.send(goal("after", Q0))["accepted"]
    finally:
        cell.close()


def test_reference_payloads_checked() -> None:
    from controller.tasks import StreamedReference

    s = StreamedReference(lambda q: np.zeros((1, 3)), [-1] * 6, [1] * 6, [2.0] * 6, 8.0, 0.1)
    assert "qd" in s.on_message({"v": 1, "qd": [0.0] * 5}, 0.0)
    assert s.on_message({"v": 1, "qd": [4.0, 0, 0, 0, 0, 0]}, 0.0) == ""
    assert s.qd_in.tolist() == [2.0, 0, 0, 0, 0, 0]   # scaled into qd_max, direction kept
    s.tick(0.05)
    assert not s.stale
    s.tick(0.11)
    assert s.stale and s.target.tolist() == [0.0] * 6
    assert topics.SCHEMA_VERSION == 1


def _twist_stream() -> tuple[Any, Any]:
    """A StreamedReference wired to the controller core's TCP Jacobian, as TaskRunner does
    it, and the UR10's tool0 placement from pinocchio on the URDF itself (the oracle)."""
    import pinocchio as pin

    from common.robot_model import ur10_urdf_path
    from controller.core import ControllerCore
    from controller.tasks import StreamedReference

    cfg = load(None, {"trajectory": {"waypoints": [Q0, Q0]}})
    core = ControllerCore(cfg)
    s = StreamedReference(core._points, core.q_lower, core.q_upper, core.qd_max,
                          core.a_joint, 0.1, twist_jacobian_fn=core._tcp_twist_jacobian)
    model = pin.buildModelFromUrdf(str(ur10_urdf_path()))
    data = model.createData()
    fid = model.getFrameId("tool0")

    def tool0(q: np.ndarray) -> Any:
        pin.framesForwardKinematics(model, data, np.asarray(q, float))
        return data.oMf[fid].copy()
    return s, tool0


def _run_stream(s: Any, msg: dict, q0: list[float], seconds: float) -> np.ndarray:
    s.reset(np.array(q0))
    t = 0.0
    for _ in range(round(seconds / 0.008)):
        assert s.on_message(msg, t) == ""
        t += 0.008
        s.tick(t)
        s.sample(t)
    return s.q.copy()


@pytest.mark.parametrize("twist", [
    [0.0, 0.0, 0.05, 0.0, 0.0, 0.0],        # 5 cm/s up
    [0.04, -0.03, 0.0, 0.0, 0.0, 0.0],      # across, in the plane
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.2],         # turn about the world z, TCP origin fixed
])
def test_world_twist_moves_the_tcp_as_asked(twist: list[float]) -> None:
    # The oracle is rigid-body kinematics: tool0's displacement, from pinocchio's forward
    # kinematics of the URDF, after 1 s of a constant twist at a pose far from singular.
    import pinocchio as pin

    s, tool0 = _twist_stream()
    q = _run_stream(s, {"v": 1, "twist": twist}, Q0, 1.0)
    a, b = tool0(np.array(Q0)), tool0(q)
    v, w = np.array(twist[:3]), np.array(twist[3:])
    # 1 s at the twist, less the ramp-up within eq. 18's 8 rad/s^2 (a few ms)
    assert np.linalg.norm(b.translation - a.translation - v) < 0.02 * max(
        np.linalg.norm(v), 0.05) + 0.5e-3
    rot = pin.log3(b.rotation @ a.rotation.T)      # world-axes rotation taken
    assert np.linalg.norm(rot - w) < 0.02 * max(np.linalg.norm(w), 0.1) + 1e-3


def test_tool_twist_is_in_the_tcp_axes() -> None:
    import pinocchio as pin

    s, tool0 = _twist_stream()
    # 3 cm/s along the tool's own z (the approach axis), and 0.2 rad/s about it
    q = _run_stream(s, {"v": 1, "twist": [0, 0, 0.03, 0, 0, 0.2], "frame": "tool"}, Q0, 1.0)
    a, b = tool0(np.array(Q0)), tool0(q)
    z0 = a.rotation[:, 2]
    moved = b.translation - a.translation
    assert abs(moved @ z0 - 0.03) < 1e-3 and np.linalg.norm(moved - (moved @ z0) * z0) < 1e-3
    rot = pin.log3(a.rotation.T @ b.rotation)      # tool-axes rotation taken
    assert np.linalg.norm(rot - [0, 0, 0.2]) < 4e-3


def test_twist_near_and_at_a_wrist_singularity_stays_bounded() -> None:
    # wrist 2 at 0: wrist 1's and wrist 3's axes align, the 6-D Jacobian loses rank; near
    # it (wrist 2 at 0.02-0.3 rad) its smallest singular value passes through the damping
    # band.  With eps = l_max = 0.2 the gain s / (s^2 + l^2) is at most 1 / 0.2: no joint
    # velocity above 5 |twist|, however the twist points (checked along the weakest
    # direction too, where the gain is largest).
    from controller.tasks import damped_pinv_apply

    s, _ = _twist_stream()
    assert s.TWIST_EPS == s.TWIST_LAMBDA == 0.2
    rng = np.random.default_rng(3)
    band = []
    for q5 in (0.0, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3):
        J = s._twist_jacobian_fn(np.array([0.0, -1.9, 1.9, -1.571, q5, 0.0]), False)
        U, sv, _ = np.linalg.svd(J)
        band.append(sv[-1])
        for tw in [U[:, -1], *rng.normal(size=(20, 6))]:
            qd = damped_pinv_apply(J, tw, s.TWIST_EPS, s.TWIST_LAMBDA)
            assert np.all(np.isfinite(qd))
            assert np.linalg.norm(qd) <= np.linalg.norm(tw) / 0.2 + 1e-9, (q5, sv[-1])
    assert band[0] < 1e-9 and any(0.05 < b < 0.2 for b in band)  # through the band
    # far from a singularity it is the exact inverse: J qd = twist
    J0 = s._twist_jacobian_fn(np.array(Q0), False)
    tw = rng.normal(size=6)
    assert np.allclose(J0 @ damped_pinv_apply(J0, tw, s.TWIST_EPS, s.TWIST_LAMBDA), tw)


def test_twist_payloads_checked() -> None:
    s, _ = _twist_stream()
    assert "exactly one of qd and twist" in s.on_message(
        {"v": 1, "qd": [0.0] * 6, "twist": [0.0] * 6}, 0.0)
    assert "exactly one" in s.on_message({"v": 1}, 0.0)
    assert "twist" in s.on_message({"v": 1, "twist": [0.0, float("nan"), 0, 0, 0, 0]}, 0.0)
    assert "frame" in s.on_message({"v": 1, "twist": [0.0] * 6, "frame": "base"}, 0.0)
    assert "frame: only with twist" in s.on_message({"v": 1, "qd": [0.0] * 6,
                                                     "frame": "tool"}, 0.0)
    assert s.received == 0


LIFT = [-0.5, -1.6, 1.9, -1.871, -1.571, 0.0]
OVER = [0.9, -1.6, 1.9, -1.871, -1.571, 0.0]


def _carry_past_the_box(streamed: str) -> tuple[float, int, set[str], float]:
    """static-metal's carry from LIFT to OVER past the metal box, as a planned goal
    (``streamed`` "") or as a streamed base pan at about the same TCP speed: a joint
    velocity ("qd") or the TCP twist of that pan ("twist"); (minimum ground-truth
    clearance [mm] during the carry, contacts, constraints seen active, final pan).

    The box stands where static-metal had it before it moved onto the TCP's path (Fig.
    10 (1)): just outside the TCP's path, under the wrist's, so that a constrained carry
    gets past it (on the path, the planned goal rightly ends ``stuck``)."""
    import dataclasses

    from robot_iface.world import load_scenario

    sc = load_scenario("static-metal")
    box = dataclasses.replace(sc.obstacles[0], pos=(0.700, 0.296, 0.265), rpy=(0.0, 0.0, 0.4))
    cell = Cell(scenario=dataclasses.replace(sc, obstacles=(box,)))
    try:
        cell.ready()
        assert cell.send(goal("lift", LIFT))["accepted"]
        cell.until(lambda: cell.outcome("lift") is not None, 20.0)
        assert cell.outcome("lift")["status"] == "succeeded"
        cell.min_clear_mm, cell.contacts = math.inf, 0
        active: set[str] = set()
        st = cell.stack
        if streamed:
            # the twist's application knows the path it asks for: the TCP's arc about the
            # base axis from where the stream starts (the reference starts at the arm's
            # pose and follows the twist, whatever the constraints do to the arm)
            t0 = st.t
            r0 = st.arm.tcp_position() - st.arm.link_position("shoulder_link")
            end = st.t + 12.0
            while st.arm.joint_positions()[0] < OVER[0] - 0.02 and st.t < end:
                # the TCP is ~0.85 m from the base axis here: 0.35 rad/s ~ 0.3 m/s
                if streamed == "qd":
                    ref: dict[str, Any] = {"qd": [0.35, 0, 0, 0, 0, 0]}
                else:   # the pan's twist: omega = 0.35 z, v = omega x (p(t) - the base axis)
                    c, sn = math.cos(0.35 * (st.t - t0)), math.sin(0.35 * (st.t - t0))
                    r = (c * r0[0] - sn * r0[1], sn * r0[0] + c * r0[1])
                    ref = {"twist": [-0.35 * r[1], 0.35 * r[0], 0.0, 0.0, 0.0, 0.35]}
                assert cell.runner.on_reference({"v": 1, "seq": 0, "t_pub": st.t, **ref},
                                                st.t) == ""
                cell.tick()
                active |= {a.split(":")[0] for a in st.last_status.get("qp_active", [])}
            cell.tick(60)   # the stream stops: controlled stop
        else:
            assert cell.send(goal("carry", OVER, max_tcp_speed_m_s=0.3))["accepted"]
            end = st.t + 12.0
            while cell.outcome("carry") is None and st.t < end:
                cell.tick()
                active |= {a.split(":")[0] for a in st.last_status.get("qp_active", [])}
            assert cell.outcome("carry")["status"] == "succeeded"
        return cell.min_clear_mm, cell.contacts, active, float(st.arm.joint_positions()[0])
    finally:
        cell.close()


@pytest.mark.parametrize("streamed", ["qd", "twist"])
def test_lockstep_streamed_reference_is_constrained_as_a_planned_motion(streamed: str) -> None:
    plan_mm, plan_contacts, plan_active, _ = _carry_past_the_box(streamed="")
    stream_mm, stream_contacts, stream_active, pan = _carry_past_the_box(streamed=streamed)
    assert plan_contacts == 0 and stream_contacts == 0
    assert pan > OVER[0] - 0.05              # the stream got past the box
    # the constraints acted on both: eqs. 16-17's speed limit near the box (the planned
    # carry also met eq. 19's obstacle rows at their bound)
    assert {"obstacle", "vlim_tcp"} <= plan_active, plan_active
    assert "vlim_tcp" in stream_active, stream_active
    # and kept the arm as far from the box: within 25 mm (the real-time vs lock-step
    # agreement bound of tests/test_sim_agreement.py)
    assert abs(stream_mm - plan_mm) <= 25.0, (stream_mm, plan_mm, plan_active, stream_active)
    print(f"minimum clearance: planned {plan_mm:.1f} mm, streamed {stream_mm:.1f} mm")
