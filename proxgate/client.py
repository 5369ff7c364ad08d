"""``proxgate.client``: drive a proxgate robot from a Python program (docs/client.md).

Connects to the robot's zenoh router, sends goals (``task/goal``) and waits for their
outcome on ``task/status``, streams a joint-velocity or TCP-twist reference
(``task/reference``), cancels (``task/cancel``), re-arms (``robot/rearm``), and keeps the
latest proximity, health, joint state, robot status and controller status.  Every payload
is the public interface of docs/topics.md; this module only packs and waits.

    from proxgate.client import Client

    with Client("tcp/127.0.0.1:7447") as arm:
        outcome = arm.move([[0.6, -1.9, 1.9, -1.571, -1.571, 0.0]], speed=0.25)
        print(outcome.status, outcome.reason)
"""

from __future__ import annotations

import asyncio
import itertools
import secrets
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from common import bus, topics
from common.config import AuthConfig, Config, ZenohConfig
from controller.tasks import robot_running

TERMINAL = ("succeeded", "aborted", "stuck")
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


class GoalRejected(RuntimeError):
    """The controller refused a goal; ``reason`` says why (docs/topics.md, task/ack)."""

    def __init__(self, goal_id: str | None, reason: str) -> None:
        super().__init__(f"goal {goal_id!r} rejected: {reason}")
        self.goal_id = goal_id
        self.reason = reason


class NoAnswer(TimeoutError):
    """No acknowledgement or outcome within the timeout (is the controller running?)."""


@dataclass(frozen=True)
class Outcome:
    """The final status of a goal: ``succeeded``, ``aborted`` or ``stuck``."""

    goal_id: str
    status: str
    reason: str
    elapsed_s: float | None
    remaining_rad: float | None
    # the statuses it was seen in, in order (task/status is published without blocking the
    # control loop: on a congested link a short-lived one may be missing)
    history: tuple[str, ...] = field(default=())

    @property
    def ok(self) -> bool:
        return self.status == "succeeded"


class Goal:
    """A goal the controller accepted: its latest status, waiting, cancelling."""

    def __init__(self, client: Client, goal_id: str) -> None:
        self.client = client
        self.goal_id = goal_id

    @property
    def status(self) -> dict[str, Any] | None:
        """The latest ``task/status`` payload of this goal (None: none yet)."""
        return self.client._goal_status(self.goal_id)

    def done(self) -> bool:
        s = self.status
        return bool(s and s.get("terminal"))

    def wait(self, timeout: float | None = None) -> Outcome:
        """Block until the goal ends; ``NoAnswer`` after ``timeout`` seconds."""
        return self.client._wait_outcome(self.goal_id, timeout)

    async def wait_async(self, timeout: float | None = None, poll_s: float = 0.02) -> Outcome:
        """``wait`` for asyncio: polls the status the zenoh thread keeps, never blocks."""
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            out = self.client._outcome(self.goal_id)
            if out is not None:
                return out
            if end is not None and time.monotonic() >= end:
                raise NoAnswer(f"goal {self.goal_id!r}: no outcome within {timeout} s")
            await asyncio.sleep(poll_s)

    def cancel(self, timeout: float = 5.0) -> dict[str, Any]:
        return self.client.cancel(self.goal_id, timeout=timeout)


class Client:
    """A session on one robot's router (``proxgate/<robot>/...``).

    ``user``/``password_file``: the zenoh identity when the router enforces the ACL
    (configs/zenoh-acl.json5 lets the ``task`` user send goals and references).
    """

    def __init__(self, router: str = DEFAULT_ROUTER, robot: str = "ur10", *,
                 config: Config | None = None, user: str | None = None,
                 password_file: str | None = None) -> None:
        if config is not None:
            zc, robot = config.zenoh, config.robot
        else:
            zc = ZenohConfig(router=router)
        if user is not None:
            zc = ZenohConfig(router=zc.router, tls=zc.tls,
                             auth=AuthConfig(user=user, password_file=password_file))
        self.robot = robot
        self.session: Any = bus.open_session(zc)
        self._lock = threading.Condition()
        self._latest: dict[str, dict[str, Any]] = {}
        self._goals: dict[str, list[dict[str, Any]]] = {}
        self._acks: dict[tuple[str, int], dict[str, Any]] = {}
        # Requests are matched to their task/ack by seq: start each client somewhere else.
        self._seq = itertools.count(secrets.randbelow(1 << 40))
        self._ref_seq = itertools.count()
        prefix = topics.key(robot, "")
        self._prefix = prefix
        self._subs = [self.session.declare_subscriber(k, self._on) for k in (
            topics.proximity(robot), topics.health(robot), topics.joint_state(robot),
            topics.robot_status(robot), topics.controller_status(robot),
            topics.task_status(robot), topics.task_ack(robot))]
        self._pub_goal = self.session.declare_publisher(topics.task_goal(robot))
        self._pub_cancel = self.session.declare_publisher(topics.task_cancel(robot))
        self._pub_ref = self.session.declare_publisher(topics.task_reference(robot))

    # -- receiving ------------------------------------------------------------------

    def _on(self, sample: Any) -> None:
        key = str(sample.key_expr)[len(self._prefix):]
        try:
            msg = topics.loads(sample.payload.to_bytes())
        except topics.PayloadError:
            return
        with self._lock:
            self._latest[key] = msg
            if key == "task/status" and isinstance(msg.get("goal_id"), str):
                hist = self._goals.setdefault(msg["goal_id"], [])
                hist.append(msg)
                del hist[:-200]
            elif key == "task/ack" and isinstance(msg.get("request_seq"), int):
                self._acks[(str(msg.get("request")), msg["request_seq"])] = msg
            self._lock.notify_all()

    def latest(self, key: str) -> dict[str, Any] | None:
        """The latest payload on ``proxgate/<robot>/<key>`` (e.g. ``"robot/status"``)."""
        with self._lock:
            return self._latest.get(key)

    def proximity(self) -> dict[int, dict[str, Any]]:
        """The latest ``proximity/<board>`` payload of every board heard from."""
        with self._lock:
            return {int(k.split("/")[1]): v for k, v in self._latest.items()
                    if k.startswith("proximity/")}

    def health(self) -> dict[int, dict[str, Any]]:
        with self._lock:
            return {int(k.split("/")[1]): v for k, v in self._latest.items()
                    if k.startswith("health/")}

    def joint_state(self) -> dict[str, Any] | None:
        return self.latest("state/joints")

    def robot_status(self) -> dict[str, Any] | None:
        return self.latest("robot/status")

    def controller_status(self) -> dict[str, Any] | None:
        return self.latest("controller/status")

    def task_status(self) -> dict[str, Any] | None:
        """The latest ``task/status`` (the current or the last goal, or the stream)."""
        return self.latest("task/status")

    def stream_status(self) -> dict[str, Any] | None:
        """The latest ``task/status`` of the streamed reference (``goal_id`` ``stream``)."""
        return self._goal_status("stream")

    def wait_ready(self, timeout: float = 30.0) -> dict[str, Any]:
        """Until the controller runs (``controller/status`` mode ``run``) and the robot
        reports running (a ``robot/status`` that the controller's task manager accepts:
        before one arrives it rejects every goal); the controller's status."""
        def why() -> str:
            s = self._latest.get("controller/status")
            if (s or {}).get("mode") != "run":
                return (f"controller not running (last status: "
                        f"{None if s is None else (s.get('mode'), s.get('reason'))})")
            return robot_running(self._latest.get("robot/status"), 0.0, 0.0)

        with self._lock:
            if not self._lock.wait_for(lambda: not why(), timeout):
                raise NoAnswer(f"not ready within {timeout} s: {why()}")
            return self._latest["controller/status"]

    # -- goals ----------------------------------------------------------------------

    def _request(self, pub: Any, request: str, body: dict[str, Any],
                 timeout: float) -> dict[str, Any]:
        seq = next(self._seq)
        msg = {"v": topics.SCHEMA_VERSION, "seq": seq, "t_pub": time.time(), **body}
        gid = body.get("goal_id") if request == "goal" else None
        pub.put(topics.dumps(msg))

        def answered() -> bool:
            # the controller publishes without blocking its loop: an ack lost on a congested
            # link is made up for by the goal's own task/status (10 Hz)
            return (request, seq) in self._acks or (gid is not None and gid in self._goals)

        with self._lock:
            if not self._lock.wait_for(answered, timeout):
                raise NoAnswer(f"{request}: no task/ack within {timeout} s (is the "
                               "controller running, and this session allowed to send?)")
            if (request, seq) in self._acks:
                return self._acks.pop((request, seq))
            return {"request": request, "goal_id": gid, "accepted": True, "reason": "",
                    "request_seq": seq}

    def send_goal(self, waypoints: Sequence[Sequence[float]], *, speed: float | None = None,
                  dwell: float | None = None, on_busy: str = "reject",
                  goal_id: str | None = None, timeout: float = 5.0) -> Goal:
        """Send a joint-space goal; returns it once accepted, else ``GoalRejected``.

        ``on_busy``: ``reject`` (default), ``preempt`` (abort what runs) or ``queue``."""
        gid = goal_id or uuid.uuid4().hex[:12]
        body: dict[str, Any] = {"goal_id": gid, "waypoints": [list(map(float, w))
                                                              for w in waypoints],
                                "on_busy": on_busy}
        if speed is not None:
            body["max_tcp_speed_m_s"] = float(speed)
        if dwell is not None:
            body["dwell_s"] = float(dwell)
        ack = self._request(self._pub_goal, "goal", body, timeout)
        if not ack.get("accepted"):
            raise GoalRejected(gid, str(ack.get("reason")))
        return Goal(self, gid)

    def move(self, waypoints: Sequence[Sequence[float]], *, speed: float | None = None,
             dwell: float | None = None, on_busy: str = "reject",
             timeout: float | None = 60.0) -> Outcome:
        """``send_goal`` and wait for its outcome."""
        return self.send_goal(waypoints, speed=speed, dwell=dwell,
                              on_busy=on_busy).wait(timeout)

    async def move_async(self, waypoints: Sequence[Sequence[float]], *,
                         speed: float | None = None, dwell: float | None = None,
                         on_busy: str = "reject", timeout: float | None = 60.0) -> Outcome:
        goal = await asyncio.to_thread(self.send_goal, waypoints, speed=speed, dwell=dwell,
                                       on_busy=on_busy)
        return await goal.wait_async(timeout)

    def cancel(self, goal_id: str | None = None, timeout: float = 5.0) -> dict[str, Any]:
        """Cancel one goal, or (None) every goal and the stream; returns the ack."""
        return self._request(self._pub_cancel, "cancel", {"goal_id": goal_id}, timeout)

    def _goal_status(self, gid: str) -> dict[str, Any] | None:
        with self._lock:
            h = self._goals.get(gid)
            return h[-1] if h else None

    def _outcome(self, gid: str) -> Outcome | None:
        with self._lock:
            h = self._goals.get(gid) or []
            end = next((m for m in h if m.get("terminal")), None)
            if end is None:
                return None
            hist: list[str] = []
            for m in h:
                if not hist or hist[-1] != m["status"]:
                    hist.append(m["status"])
            return Outcome(gid, end["status"], str(end.get("reason", "")),
                           end.get("elapsed_s"), end.get("remaining_rad"), tuple(hist))

    def _wait_outcome(self, gid: str, timeout: float | None) -> Outcome:
        with self._lock:
            if not self._lock.wait_for(lambda: any(m.get("terminal") for m in
                                                   self._goals.get(gid, ())), timeout):
                h = self._goals.get(gid) or [{}]
                raise NoAnswer(f"goal {gid!r}: no outcome within {timeout} s (last status "
                               f"{h[-1].get('status')!r} {h[-1].get('reason', '')!r}, "
                               f"{h[-1].get('remaining_rad')} rad to go)")
        out = self._outcome(gid)
        assert out is not None
        return out

    # -- streaming and the rest ----------------------------------------------------

    def stream(self, qd: Sequence[float]) -> None:
        """One joint-velocity reference [rad/s] of a stream (``task/reference``); send
        them at your own rate, faster than ``trajectory.reference_timeout_s`` (0.1 s)."""
        self._pub_ref.put(topics.dumps({
            "v": topics.SCHEMA_VERSION, "seq": next(self._ref_seq), "t_pub": time.time(),
            "qd": [float(x) for x in qd]}))

    def stream_twist(self, twist: Sequence[float], frame: str = "world") -> None:
        """One TCP-twist reference of a stream (``task/reference``): ``(vx, vy, vz)`` [m/s]
        of the TCP frame's origin and ``(wx, wy, wz)`` [rad/s], in world axes or, with
        ``frame="tool"``, the TCP's own; send them at your own rate, faster than
        ``trajectory.reference_timeout_s`` (0.1 s)."""
        self._pub_ref.put(topics.dumps({
            "v": topics.SCHEMA_VERSION, "seq": next(self._ref_seq), "t_pub": time.time(),
            "twist": [float(x) for x in twist], "frame": frame}))

    def rearm(self) -> None:
        """Ask the robot to re-arm (``robot/rearm``; UR backends): after a protective
        stop. Whether it may is the robot process's decision (docs/ur.md)."""
        self.session.put(topics.key(self.robot, "robot", "rearm"), topics.dumps({
            "v": topics.SCHEMA_VERSION, "seq": next(self._seq), "t_pub": time.time()}))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        for p in (self._pub_goal, self._pub_cancel, self._pub_ref):
            p.undeclare()
        self.session.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
