"""Goals, their queue and their status: the task interface's pure core (docs/tasks.md).

``TaskManager`` takes goal and cancel requests (``task/goal``, ``task/cancel`` payloads),
the robot's status and, every tick, what ``ControllerCore`` reports (its status payload
and the measured joints), and returns acknowledgements, task status payloads and the
reference the core should follow (``Plan``).  No clock, no zenoh: ``t`` is an argument,
so the same manager runs in the controller process and in lock-step simulation.

A goal is a joint-space motion: one or more waypoints, a maximum TCP speed and a dwell
at each waypoint.  It is rejected, with a reason, when a waypoint is outside the joint
limits (or malformed), when the controller is not ready (its inputs do not allow motion),
when the robot is not running, or when another goal is active (or queued) and the request
asked neither to pre-empt nor to queue.  Statuses (one per goal):

``accepted`` (queued, or active before its first tick) -> ``active`` (following) <->
``slowed`` (a proximity or velocity constraint is in force) <-> ``stopped`` (the core is in
a controlled stop: stale data, robot not running, operator) -> one of the terminal
``succeeded`` (the reference finished and every joint is within ``goal_tolerance_rad`` of
the last waypoint), ``aborted`` (cancelled, pre-empted, controller shut down) or ``stuck``
(no progress toward the goal for ``stuck_timeout_s`` of running time: a local minimum, the
limit the paper names for its method).  After a terminal status the arm holds its pose
until the next goal.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common import topics

ON_BUSY = ("reject", "preempt", "queue")
TERMINAL = ("succeeded", "aborted", "stuck")
STATUSES = ("accepted", "active", "slowed", "stopped", *TERMINAL)
MAX_WAYPOINTS = 64
MAX_QUEUE = 16
MAX_GOAL_ID = 64
MAX_TCP_SPEED_M_S = 2.0   # as trajectory.max_tcp_speed_m_s's bound (common/config.py)
# A robot/status older than this (5 of its 10 Hz periods) means the robot is not running.
ROBOT_STATUS_MAX_AGE_S = 0.5
STATUS_PERIOD_S = 0.1     # steady task/status rate of the current goal (10 Hz)
# The controller counts as ready if it ran within this long: a goal that comes during a
# short controlled stop (a stale message) is accepted and waits in ``stopped``.
READY_GRACE_S = 1.0


class GoalRejected(ValueError):
    """A goal request that cannot be accepted; the message is the reason."""


@dataclass(frozen=True)
class TaskLimits:
    """What goals are checked against (from the config and the kinematics)."""

    q_lower: tuple[float, ...]
    q_upper: tuple[float, ...]
    default_speed_m_s: float
    default_dwell_s: float = 0.0
    goal_tolerance_rad: float = 0.01
    stuck_timeout_s: float = 5.0
    stuck_progress_rad: float = 0.01


@dataclass
class Goal:
    goal_id: str
    waypoints: np.ndarray          # (W, 6)
    speed_m_s: float
    dwell_s: float
    t_accepted: float
    status: str = "accepted"
    reason: str = ""
    t_active: float | None = None
    t_end: float | None = None
    best_remaining: float = math.inf
    t_progress: float = 0.0        # running time at the last progress
    run_time: float = 0.0          # time in active/slowed since activation
    remaining_rad: float | None = None
    waypoint_next: int = 0
    seq_changes: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Plan:
    """What the core should follow from now: waypoints (empty: hold the pose)."""

    waypoints: tuple[tuple[float, ...], ...]
    speed_m_s: float
    dwell_s: float
    goal_id: str | None


def _num(msg: dict[str, Any], key: str, default: float, lo: float, hi: float,
         lo_open: bool = False) -> float:
    x = msg.get(key, default)
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise GoalRejected(f"malformed: {key}: expected a number, got {x!r}")
    x = float(x)
    if x < lo or (lo_open and x <= lo) or x > hi:
        bound = f"({lo:g}, {hi:g}]" if lo_open else f"[{lo:g}, {hi:g}]"
        raise GoalRejected(f"malformed: {key}: expected a number in {bound}, got {x:g}")
    return x


def parse_goal(msg: Any, limits: TaskLimits, t: float) -> Goal:
    """A ``task/goal`` payload as a ``Goal``; ``GoalRejected`` with the reason if invalid."""
    if not isinstance(msg, dict) or msg.get("v") != topics.SCHEMA_VERSION:
        raise GoalRejected("malformed: not a version 1 payload")
    gid = msg.get("goal_id")
    if not isinstance(gid, str) or not 0 < len(gid) <= MAX_GOAL_ID:
        raise GoalRejected(f"malformed: goal_id: expected a string of 1..{MAX_GOAL_ID} "
                           f"characters, got {gid!r}")
    wps = msg.get("waypoints")
    if not isinstance(wps, list) or not 0 < len(wps) <= MAX_WAYPOINTS:
        raise GoalRejected(f"malformed: waypoints: expected a list of 1..{MAX_WAYPOINTS} "
                           "joint vectors")
    rows = []
    for i, w in enumerate(wps):
        try:
            rows.append(topics.finite_vector({"w": w}, "w", 6))
        except topics.PayloadError:
            raise GoalRejected(f"malformed: waypoints[{i}]: expected 6 finite numbers "
                               "[rad]") from None
    arr = np.asarray(rows, float)
    lo, hi = np.asarray(limits.q_lower), np.asarray(limits.q_upper)
    for i, row in enumerate(arr):
        for j in range(6):
            if not lo[j] <= row[j] <= hi[j]:
                raise GoalRejected(
                    f"outside joint limits: waypoints[{i}] joint {j} = {row[j]:.4f} rad, "
                    f"limits [{lo[j]:.4f}, {hi[j]:.4f}]")
    speed = _num(msg, "max_tcp_speed_m_s", limits.default_speed_m_s, 0.0, MAX_TCP_SPEED_M_S,
                 lo_open=True)
    dwell = _num(msg, "dwell_s", limits.default_dwell_s, 0.0, 3600.0)
    return Goal(gid, arr, speed, dwell, float(t))


def remaining_rad(q: np.ndarray, waypoints: np.ndarray, first: int) -> float:
    """Joint-space path length (Euclidean, rad) from ``q`` through ``waypoints[first:]``."""
    rest = waypoints[min(first, len(waypoints) - 1):]
    d = float(np.linalg.norm(rest[0] - q))
    if len(rest) > 1:
        d += float(np.linalg.norm(np.diff(rest, axis=0), axis=1).sum())
    return d


def robot_running(status: dict[str, Any] | None, t_rx: float | None, t: float) -> str:
    """Why the robot is not running at ``t`` ("" when it is), from its ``robot/status``."""
    if status is None or t_rx is None:
        return "robot not running: no robot/status"
    if t - t_rx > ROBOT_STATUS_MAX_AGE_S:
        return f"robot not running: robot/status stale ({t - t_rx:.2f} s)"
    if status.get("connected") is False:
        return "robot not running: not connected to the controller"
    mode = status.get("robot_mode")
    if isinstance(mode, str) and mode.lower() != "running":
        return f"robot not running: robot mode {mode}"
    return ""


class TaskManager:
    """Goal queue, pre-emption, cancel and per-goal status (see module docstring)."""

    def __init__(self, limits: TaskLimits) -> None:
        self.limits = limits
        self.active: Goal | None = None
        self.queue: deque[Goal] = deque()
        self.finished: deque[Goal] = deque(maxlen=32)
        self.rejected = 0
        self._seq_ack = 0
        self._seq_status = 0
        self._t_status = -math.inf
        self._plan: Plan | None = None
        self._out: list[dict[str, Any]] = []
        self._robot: dict[str, Any] | None = None
        self._t_robot: float | None = None
        self._t_update: float | None = None

    # -- inputs ----------------------------------------------------------------

    def on_robot_status(self, msg: dict[str, Any], t: float) -> None:
        self._robot, self._t_robot = msg, float(t)

    def _ack(self, t: float, request: str, goal_id: Any, accepted: bool, reason: str,
             request_seq: Any) -> dict[str, Any]:
        msg = {"v": topics.SCHEMA_VERSION, "seq": self._seq_ack, "t_pub": t,
               "request": request, "goal_id": goal_id if isinstance(goal_id, str) else None,
               "accepted": accepted, "reason": reason,
               "request_seq": request_seq if isinstance(request_seq, int) else None}
        self._seq_ack += 1
        return msg

    def submit(self, msg: Any, t: float, core_mode: str, core_reason: str) -> dict[str, Any]:
        """A ``task/goal`` request at ``t``; returns its ``task/ack`` payload."""
        rq = msg.get("seq") if isinstance(msg, dict) else None
        gid = msg.get("goal_id") if isinstance(msg, dict) else None
        try:
            goal = parse_goal(msg, self.limits, t)
            on_busy = msg.get("on_busy", "reject")
            if on_busy not in ON_BUSY:
                raise GoalRejected(f"malformed: on_busy: expected one of {list(ON_BUSY)}, "
                                   f"got {on_busy!r}")
            if self._known(goal.goal_id):
                raise GoalRejected(f"malformed: goal_id {goal.goal_id!r} already used")
            why = robot_running(self._robot, self._t_robot, t)
            if why:
                raise GoalRejected(why)
            if core_mode != "run":
                raise GoalRejected(f"controller not ready: {core_reason or core_mode}")
            busy = self.active is not None or bool(self.queue)
            if busy and on_busy == "reject":
                cur = self.active.goal_id if self.active else self.queue[0].goal_id
                raise GoalRejected(f"busy: goal {cur!r} is active (ask to preempt or queue)")
            if busy and on_busy == "queue" and len(self.queue) >= MAX_QUEUE:
                raise GoalRejected(f"busy: the queue is full ({MAX_QUEUE} goals)")
        except GoalRejected as e:
            self.rejected += 1
            return self._ack(t, "goal", gid, False, str(e), rq)
        self._emit(goal, t)
        if not busy:
            self._start(goal, t)
        elif on_busy == "queue":
            self.queue.append(goal)
        else:
            for g in list(self.queue):
                self._finish(g, "aborted", f"preempted by {goal.goal_id!r}", t)
            self.queue.clear()
            if self.active is not None:
                self._finish(self.active, "aborted", f"preempted by {goal.goal_id!r}", t)
            self._start(goal, t)
        return self._ack(t, "goal", goal.goal_id, True, "", rq)

    def cancel(self, msg: Any, t: float) -> dict[str, Any]:
        """A ``task/cancel`` request: ``goal_id`` (one goal) or null/absent (all)."""
        rq = msg.get("seq") if isinstance(msg, dict) else None
        if not isinstance(msg, dict) or msg.get("v") != topics.SCHEMA_VERSION:
            return self._ack(t, "cancel", None, False, "malformed: not a version 1 payload", rq)
        gid = msg.get("goal_id")
        if gid is not None and not isinstance(gid, str):
            return self._ack(t, "cancel", None, False, "malformed: goal_id: expected a "
                             "string or null", rq)
        hit = False
        for g in list(self.queue):
            if gid is None or g.goal_id == gid:
                self.queue.remove(g)
                self._finish(g, "aborted", "cancelled", t)
                hit = True
        if self.active is not None and (gid is None or self.active.goal_id == gid):
            self._finish(self.active, "aborted", "cancelled", t)
            self.active = None
            self._hold()
            hit = True
            self._next(t)
        if not hit and gid is not None:
            return self._ack(t, "cancel", gid, False, f"no such goal: {gid!r} is not active "
                             "or queued", rq)
        return self._ack(t, "cancel", gid, True, "", rq)

    def shutdown(self, t: float) -> list[dict[str, Any]]:
        """The controller stops: every goal aborted; their last status payloads."""
        for g in list(self.queue):
            self._finish(g, "aborted", "controller shut down", t)
        self.queue.clear()
        if self.active is not None:
            self._finish(self.active, "aborted", "controller shut down", t)
            self.active = None
        out, self._out = self._out, []
        return out

    # -- the tick --------------------------------------------------------------

    def take_plan(self) -> Plan | None:
        """The reference to hand the core, once, when it changed (``None``: no change)."""
        p, self._plan = self._plan, None
        return p

    def update(self, t: float, q: Sequence[float] | None, core: dict[str, Any],
               steady: bool = True) -> list[dict[str, Any]]:
        """After the core's tick at ``t``: its status payload ``core`` and the measured
        ``q``. Returns the ``task/status`` payloads to publish (changes, and the current
        goal every ``STATUS_PERIOD_S``)."""
        dt = 0.0 if self._t_update is None else min(max(t - self._t_update, 0.0), 0.1)
        self._t_update = t
        g = self.active
        if g is not None and q is not None and self._plan is None:
            self._track(g, np.asarray(q, float), core, t, dt)
        out, self._out = self._out, []
        cur = self.active or (self.finished[-1] if self.finished else None)
        if steady and cur is not None and not out and t - self._t_status >= STATUS_PERIOD_S:
            out.append(self._payload(cur, t))
        if out:
            self._t_status = t
        return out

    def _track(self, g: Goal, q: np.ndarray, core: dict[str, Any], t: float,
               dt: float) -> None:
        lim = self.limits
        wp_next = core.get("waypoint_next", 0)
        g.waypoint_next = int(wp_next) if isinstance(wp_next, int) else 0
        rem = remaining_rad(q, g.waypoints, g.waypoint_next)
        g.remaining_rad = rem
        final_err = float(np.max(np.abs(q - g.waypoints[-1])))
        mode = core.get("mode")
        if core.get("done") and final_err <= lim.goal_tolerance_rad:
            self._finish(g, "succeeded", "", t)
            self.active = None
            self._hold()
            self._next(t)
            return
        if mode != "run":
            self._set(g, "stopped", str(core.get("reason", "")), t)
            return
        active = core.get("qp_active") or []
        limited = (core.get("v_allowed_m_s") is not None or bool(core.get("sensor_force_n"))
                   or any(a.startswith(("obstacle:", "vlim_")) for a in active))
        self._set(g, "slowed" if limited else "active", "", t)
        g.run_time += dt
        at_waypoint = bool(np.any(np.max(np.abs(g.waypoints - q), axis=1)
                                  <= lim.goal_tolerance_rad))
        if rem < g.best_remaining - lim.stuck_progress_rad or at_waypoint:
            g.best_remaining = min(rem, g.best_remaining)
            g.t_progress = g.run_time
        elif g.run_time - g.t_progress >= lim.stuck_timeout_s:
            self._finish(g, "stuck", f"no progress toward the goal for "
                         f"{lim.stuck_timeout_s:g} s ({rem:.3f} rad to go)", t)
            self.active = None
            self._hold()
            self._next(t)

    # -- bookkeeping -----------------------------------------------------------

    def _known(self, gid: str) -> bool:
        return any(g.goal_id == gid for g in (*self.queue, *self.finished,
                                              *([self.active] if self.active else [])))

    def _start(self, g: Goal, t: float) -> None:
        self.active = g
        g.t_active = t
        g.best_remaining = math.inf
        g.t_progress = g.run_time = 0.0
        self._plan = Plan(tuple(tuple(w) for w in g.waypoints.tolist()), g.speed_m_s,
                          g.dwell_s, g.goal_id)

    def _hold(self) -> None:
        self._plan = Plan((), self.limits.default_speed_m_s, 0.0, None)

    def _next(self, t: float) -> None:
        if self.queue:
            self._start(self.queue.popleft(), t)

    def _set(self, g: Goal, status: str, reason: str, t: float) -> None:
        if g.status != status or g.reason != reason:
            g.status, g.reason = status, reason
            self._emit(g, t)

    def _finish(self, g: Goal, status: str, reason: str, t: float) -> None:
        g.t_end = t
        self._set(g, status, reason, t)
        self.finished.append(g)

    def _emit(self, g: Goal, t: float) -> None:
        self._out.append(self._payload(g, t))

    def _payload(self, g: Goal, t: float) -> dict[str, Any]:
        t_ref = g.t_end if g.t_end is not None else t
        msg = {"v": topics.SCHEMA_VERSION, "seq": self._seq_status, "t_pub": t,
               "goal_id": g.goal_id, "status": g.status, "reason": g.reason,
               "terminal": g.status in TERMINAL,
               "remaining_rad": g.remaining_rad, "waypoint_next": g.waypoint_next,
               "waypoints": len(g.waypoints),
               "elapsed_s": None if g.t_active is None else t_ref - g.t_active,
               "queued": [q.goal_id for q in self.queue]}
        self._seq_status += 1
        return msg


def damped_pinv_apply(J: np.ndarray, x: np.ndarray, eps: float, lam_max: float) -> np.ndarray:
    """J^+ x by damped least squares, damped only below the singular value ``eps``
    (StreamedReference)."""
    U, sv, Vt = np.linalg.svd(J)
    s_min = float(sv[-1])
    lam2 = (1.0 - (s_min / eps) ** 2) * lam_max ** 2 if s_min < eps else 0.0
    return Vt.T @ ((sv / (sv * sv + lam2)) * (U.T @ x))


class StreamedReference:
    """A reference streamed by an external program (``task/reference``): a joint velocity
    ``qd`` or a TCP twist ``twist`` (as MoveIt Servo's users stream either), integrated
    into the admittance's equilibrium ``x0(t)`` (eq. 2): the core samples it as it
    samples a planned ``JointTrajectory``, so the same admittance, tank, fuzzy damping
    and QP act on it.

    A twist (v [m/s], omega [rad/s] of the TCP frame's origin, in world axes or, with
    ``frame: tool``, the TCP's own) becomes a joint velocity at the reference's pose by
    damped least squares with the damping only near a singularity (Nakamura and
    Hanafusa 1986; Chiaverini 1997): qd = sum_i s_i / (s_i^2 + l^2) v_i u_i^T twist over
    the singular values s_i of the 6-D Jacobian, l^2 = (1 - (s_min / eps)^2) l_max^2
    below s_min = ``TWIST_EPS``, else 0.  Exact away from singularities (the UR10's
    smallest singular value is 0.3-0.4 over its usual poses); near one the TCP follows
    the twist only approximately, and the joint velocity is at most |twist| / eps (l_max
    = eps: the gain s / (s^2 + l^2) peaks at 1 / eps, at s = eps).
    The velocity is followed within ``a_max`` per joint (eq. 18's limit) and ``qd_max``
    (scaled into it, direction kept); a joint's reference stops at its limit.  No
    message for ``timeout_s`` (``trajectory.reference_timeout_s``): the target becomes
    zero and the reference decelerates to rest at ``a_max`` (a controlled stop), until
    messages come again.
    """

    FRAMES = ("world", "tool")
    # smallest singular value below which damping sets in, and the damping at a
    # singularity (l_max); with l_max >= eps the gain s / (s^2 + l^2) is at most 1 / eps
    TWIST_EPS = 0.2
    TWIST_LAMBDA = 0.2

    def __init__(self, points_fn: Any, q_lower: Sequence[float], q_upper: Sequence[float],
                 qd_max: Sequence[float], a_max: float, timeout_s: float,
                 stream_id: str = "stream", twist_jacobian_fn: Any = None) -> None:
        self._points_fn = points_fn
        self._twist_jacobian_fn = twist_jacobian_fn
        self.q_lower = np.asarray(q_lower, float)
        self.q_upper = np.asarray(q_upper, float)
        self.qd_max = np.asarray(qd_max, float)
        self.a_max = float(a_max)
        self.timeout_s = float(timeout_s)
        self.stream_id = stream_id
        self.duration = math.inf
        self.arrivals = (0.0, math.inf)
        self.target = np.zeros(6)
        self.qd_in = np.zeros(6)       # latest streamed joint velocity
        self.twist_in: np.ndarray | None = None  # or latest streamed twist
        self.twist_local = False
        self.t_msg: float | None = None
        self.stale = True
        self.q = np.zeros(6)
        self.qd = np.zeros(6)
        self._tau = 0.0
        self._pts: np.ndarray | None = None
        self.received = 0

    def on_message(self, msg: Any, t: float) -> str:
        """A ``task/reference`` payload at ``t``; returns "" or why it was dropped."""
        try:
            if not isinstance(msg, dict) or msg.get("v") != topics.SCHEMA_VERSION:
                raise topics.PayloadError("not a version 1 payload")
            if ("qd" in msg) == ("twist" in msg):
                raise topics.PayloadError("expected exactly one of qd and twist")
            twist = None
            if "twist" in msg:
                if self._twist_jacobian_fn is None:
                    raise topics.PayloadError("twist: not supported here")
                twist = np.asarray(topics.finite_vector(msg, "twist", 6))
                frame = msg.get("frame", "world")
                if frame not in self.FRAMES:
                    raise topics.PayloadError(f"frame: expected one of {self.FRAMES}, "
                                              f"got {frame!r}")
            else:
                if "frame" in msg:
                    raise topics.PayloadError("frame: only with twist")
                qd = np.asarray(topics.finite_vector(msg, "qd", 6))
        except topics.PayloadError as e:
            return str(e)
        if twist is None:
            self.twist_in = None
            self.qd_in = self._scaled(qd)
        else:
            self.twist_in, self.twist_local = twist, frame == "tool"
        self.t_msg = float(t)
        self.received += 1
        return ""

    def _scaled(self, qd: np.ndarray) -> np.ndarray:
        """Over the joint speed limit: scaled into it, direction kept."""
        s = float(np.max(np.abs(qd) / self.qd_max))
        return qd / s if s > 1.0 else qd

    def joint_velocity_for_twist(self, q: np.ndarray) -> np.ndarray:
        """The latest twist as a joint velocity at ``q`` (damped least squares)."""
        J = np.asarray(self._twist_jacobian_fn(np.asarray(q, float).copy(), self.twist_local))
        return self._scaled(damped_pinv_apply(J, self.twist_in, self.TWIST_EPS,
                                              self.TWIST_LAMBDA))

    def tick(self, t: float) -> None:
        """Before the core's tick at ``t``: the target velocity (zero when stale)."""
        self.stale = self.t_msg is None or t - self.t_msg > self.timeout_s
        if self.stale:
            self.target = np.zeros(6)
        elif self.twist_in is None:
            self.target = self.qd_in
        else:
            self.target = self.joint_velocity_for_twist(self.q)

    def age(self, t: float) -> float | None:
        return None if self.t_msg is None else t - self.t_msg

    def reset(self, q: np.ndarray) -> None:
        """Start from rest at the arm's pose (the core re-plans after every stop)."""
        self.q = np.asarray(q, float).copy()
        self.qd = np.zeros(6)
        if self.twist_in is not None and not self.stale:  # the twist at the new pose
            self.target = self.joint_velocity_for_twist(self.q)
        self._tau = 0.0
        self._pts = np.asarray(self._points_fn(self.q.copy()), float)

    def sample(self, tau: float) -> Any:
        from controller.trajectory import RefSample

        dt = max(float(tau) - self._tau, 0.0)
        self._tau = float(tau)
        dv = np.clip(self.target - self.qd, -self.a_max * dt, self.a_max * dt)
        qd = np.clip(self.qd + dv, -self.qd_max, self.qd_max)
        q = self.q + qd * dt
        out = (q < self.q_lower) | (q > self.q_upper)
        qd[out] = 0.0
        q = np.clip(q, self.q_lower, self.q_upper)
        qdd = (qd - self.qd) / dt if dt > 0 else np.zeros(6)
        pts = np.asarray(self._points_fn(q.copy()), float)
        prev = pts if self._pts is None else self._pts
        vel = (pts - prev) / dt if dt > 0 else np.zeros_like(pts)
        self.q, self.qd, self._pts = q, qd, pts
        return RefSample(self._tau, q.copy(), qd.copy(), qdd, pts, vel, 0, False)

    def waypoints_reached(self, t: float) -> int:
        return 0


class TaskRunner:
    """Binds a ``TaskManager`` (and a ``StreamedReference``) to a ``ControllerCore``:
    the process shell and lock-step runs call ``before_step`` and ``after_step`` around
    each ``core.step``, and hand it the requests."""

    def __init__(self, core: Any, limits: TaskLimits, reference_timeout_s: float,
                 hold_at_start: bool) -> None:
        self.core = core
        self.mgr = TaskManager(limits)
        self.stream = StreamedReference(core._points, core.q_lower, core.q_upper,
                                        core.qd_max, core.a_joint, reference_timeout_s,
                                        twist_jacobian_fn=getattr(core, "_tcp_twist_jacobian",
                                                                  None))
        self.streaming = False
        self.stream_dropped = 0
        self._stream_status: tuple[str, str] | None = None
        self._seq_status = 0
        self._t_stream_pub = -math.inf
        self.acks: list[dict[str, Any]] = []
        self._t_run: float | None = None
        if hold_at_start:
            core.set_reference([], limits.default_speed_m_s, 0.0)

    @classmethod
    def from_config(cls, core: Any, cfg: Any) -> TaskRunner:
        tr = cfg.trajectory
        limits = TaskLimits(tuple(core.q_lower.tolist()), tuple(core.q_upper.tolist()),
                            tr.max_tcp_speed_m_s, tr.dwell_s, tr.goal_tolerance_rad,
                            tr.stuck_timeout_s)
        return cls(core, limits, tr.reference_timeout_s, tr.source == "goals")

    def _busy_stream(self, t: float) -> bool:
        self.stream.tick(t)
        return self.streaming and not self.stream.stale

    def on_goal(self, msg: Any, t: float) -> None:
        core = self.core
        if self._busy_stream(t) and not (isinstance(msg, dict)
                                         and msg.get("on_busy") == "preempt"):
            self.mgr.rejected += 1
            gid = msg.get("goal_id") if isinstance(msg, dict) else None
            rq = msg.get("seq") if isinstance(msg, dict) else None
            self.acks.append(self.mgr._ack(t, "goal", gid, False, "busy: a reference "
                                           "stream is active (ask to preempt)", rq))
            return
        ran = self._t_run is not None and t - self._t_run <= READY_GRACE_S
        ack = self.mgr.submit(msg, t, "run" if ran else core.mode, core.reason)
        if ack["accepted"]:
            self.streaming = False
        self.acks.append(ack)

    def on_malformed_goal(self, reason: str, t: float) -> None:
        self.mgr.rejected += 1
        self.acks.append(self.mgr._ack(t, "goal", None, False, f"malformed: {reason}", None))

    def on_cancel(self, msg: Any, t: float) -> None:
        ack = self.mgr.cancel(msg, t)
        if self.streaming and ack["accepted"] and isinstance(msg, dict) \
                and msg.get("goal_id") is None:
            self.streaming = False
            self.core.set_reference([], self.mgr.limits.default_speed_m_s, 0.0)
        self.acks.append(ack)

    def on_reference(self, msg: Any, t: float) -> str:
        """A ``task/reference`` message; taken only while no goal is active or queued."""
        if self.mgr.active is not None or self.mgr.queue:
            self.stream_dropped += 1
            return "a goal is active"
        why = self.stream.on_message(msg, t)
        if why:
            return why
        if not self.streaming:
            self.streaming = True
            self.stream.tick(t)
            self.core.set_reference([], self.mgr.limits.default_speed_m_s, 0.0,
                                    stream=self.stream)
        return ""

    def on_robot_status(self, msg: Any, t: float) -> None:
        if isinstance(msg, dict):
            self.mgr.on_robot_status(msg, t)

    def before_step(self, t: float) -> None:
        plan = self.mgr.take_plan()
        # a goal that ended just before a stream began leaves a "hold": the stream wins
        if plan is not None and not (self.streaming and plan.goal_id is None):
            self.core.set_reference(list(plan.waypoints), plan.speed_m_s, plan.dwell_s)
        self.stream.tick(t)

    def after_step(self, t: float, status: dict[str, Any]) -> list[dict[str, Any]]:
        """The ``task/status`` payloads to publish after the core's tick at ``t``."""
        if status.get("mode") == "run":
            self._t_run = t
        q = self.core.q_meas
        # while streaming, the stream's status is the steady one (not the last goal's)
        out = self.mgr.update(t, None if q is None else q.tolist(), status,
                              steady=not self.streaming)
        if self.streaming:
            out += self._stream_payloads(t, status)
        for m in out:  # one sequence on task/status for goals and the stream
            m["seq"] = self._seq_status
            self._seq_status += 1
        return out

    def take_acks(self) -> list[dict[str, Any]]:
        a, self.acks = self.acks, []
        return a

    def shutdown(self, t: float) -> list[dict[str, Any]]:
        out = self.mgr.shutdown(t)
        for m in out:
            m["seq"] = self._seq_status
            self._seq_status += 1
        return out

    def _stream_payloads(self, t: float, core: dict[str, Any]) -> list[dict[str, Any]]:
        st = self.stream
        if st.stale:
            age = st.age(t)
            status = "stopped"
            reason = "reference stale" + ("" if age is None else f" ({age:.3f} s)")
        elif core.get("mode") != "run":
            status, reason = "stopped", str(core.get("reason", ""))
        else:
            active = core.get("qp_active") or []
            limited = (core.get("v_allowed_m_s") is not None
                       or bool(core.get("sensor_force_n"))
                       or any(a.startswith(("obstacle:", "vlim_")) for a in active))
            status, reason = ("slowed" if limited else "active"), ""
        key = (status, reason.split(" (")[0])
        if key == self._stream_status and t - self._t_stream_pub < STATUS_PERIOD_S:
            return []
        self._stream_status = key
        self._t_stream_pub = t
        msg = {"v": topics.SCHEMA_VERSION, "seq": 0, "t_pub": t,
               "goal_id": st.stream_id, "status": status, "reason": reason,
               "terminal": False, "stream": True, "reference_age_s": st.age(t),
               "references": st.received}
        return [msg]
