"""``proxgate controller``: the controller process (the thin shell around ControllerCore).

zenoh callbacks (background threads) only parse, stamp and queue; every tick the loop
hands the core everything that arrived, in arrival order (the latest value wins; a
short-lived ``lost`` or a malformed message is never overwritten unseen); malformed
payloads go to ``core.count_malformed``.  The loop runs on absolute ``time.monotonic``
deadlines (no drift; missed ticks are skipped, not caught up), steps the core with the
wall-clock time, and publishes the command and the status.  SIGTERM, SIGINT,
``--duration`` or ``--exit-when-done``: the shell decelerates from the last command
within the acceleration limit (eq. 18), then a last zero-velocity ``stopped`` command
goes out.  docs/controller.md, "The process".
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import threading
import time
from typing import Any

import numpy as np

from common import bus, realtime, sdnotify, topics
from common.config import ALGORITHMS, Config
from common.process import StopFlag, add_config_args, load_config

# Longest the shutdown deceleration may take before the final zero command.
STOP_TIMEOUT_S = 2.0
# Ticks in the rolling window of the jitter and compute-time percentiles.
TIMING_WINDOW = 1024
# At most this many messages wait for the next tick (normally ~15); beyond: counted, dropped.
MAX_QUEUE = 10_000


def _positive_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {s!r}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Run the constrained variable admittance controller (the paper's algorithm): "
        "subscribe to proxgate/<robot>/proximity/*, health/* and state/joints, follow the "
        "config's reference trajectory, and publish cmd/joint_velocity and "
        "controller/status every tick. Any stale or lost input stops the arm under the "
        "acceleration limit until every input is fresh again. Exits cleanly on SIGTERM "
        "with a last zero-velocity command (mode stopped).")
    add_config_args(p)
    p.add_argument("--algorithm", choices=ALGORITHMS, default=None,
                   help="control law variant, overriding controller.algorithm: vac, "
                   "vac+fuzzy (damped least squares, no constraints), vac+qp, vac+qp+fuzzy "
                   "(QP with joint and obstacle constraints), vac+qp+fuzzy+vlim (and the "
                   "Cartesian velocity limit); +fuzzy = fuzzy damping ratio")
    p.add_argument("--rate", metavar="HZ", type=_positive_float, default=None,
                   help="control rate, overriding controller.rate_hz (default 125 as a "
                   "UR CB2/CB3; up to 500 as a UR e-Series)")
    p.add_argument("--speed", metavar="M_PER_S", type=_positive_float, default=None,
                   help="maximum TCP speed of the reference trajectory, overriding "
                   "trajectory.max_tcp_speed_m_s (the paper uses 0.3 and 1.0)")
    p.add_argument("--duration", metavar="S", type=_positive_float, default=None,
                   help="stop the arm and exit after S seconds (default: run until SIGTERM)")
    p.add_argument("--exit-when-done", action="store_true",
                   help="stop and exit once the reference trajectory has finished")


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    over: dict[str, Any] = {}
    if args.algorithm is not None:
        over.setdefault("controller", {})["algorithm"] = args.algorithm
    if args.rate is not None:
        over.setdefault("controller", {})["rate_hz"] = args.rate
    if args.speed is not None:
        over.setdefault("trajectory", {})["max_tcp_speed_m_s"] = args.speed
    return over


class Inbox:
    """Hand-over from the zenoh callback threads to the control loop (lock-protected).

    ``put`` runs in a callback: parse (JSON and envelope only; the core checks the
    fields), stamp, append; nothing that blocks.  Every message is kept, in arrival
    order, until the next tick: the core then takes them all (the latest wins, and a
    malformed one is counted even if a good one followed within the same tick).  Keys
    are kept relative to ``proxgate/<robot>/`` (``proximity/3``), as the core counts them.
    """

    def __init__(self, robot: str) -> None:
        self._lock = threading.Lock()
        self._prefix = topics.key(robot, "")
        self._items: list[tuple[str, str, float, dict | None, str]] = []
        self.overflow = 0  # messages dropped because MAX_QUEUE were already waiting
        self.received = 0

    def put(self, key: str, raw: bytes, t_rx: float) -> None:
        rel = key[len(self._prefix):] if key.startswith(self._prefix) else key
        kind, _, board = rel.partition("/")
        msg: dict | None = None
        reason = ""
        try:
            msg = topics.loads(raw)
            if kind in ("proximity", "health") and (
                    not board.isdigit() or msg.get("board") != int(board)):
                raise topics.PayloadError(f"board {msg.get('board')!r} does not match the key")
        except topics.PayloadError as e:
            msg, reason = None, str(e)
        with self._lock:
            self.received += 1
            if len(self._items) < MAX_QUEUE:
                self._items.append((kind, rel, t_rx, msg, reason))
            else:
                self.overflow += 1

    def take(self) -> list[tuple[str, str, float, dict | None, str]]:
        """Everything since the last call, in arrival order: (kind, key, t_rx, msg or None
        if malformed, reason)."""
        with self._lock:
            items, self._items = self._items, []
        return items


class LoopTiming:
    """Tick jitter (wake-up after the deadline) and compute time, over a rolling window."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.ticks = 0
        self.missed = 0      # deadlines skipped because a tick ran past the next one
        self.overruns = 0    # ticks whose compute time exceeded the period
        self._jit = np.zeros(TIMING_WINDOW)
        self._cmp = np.zeros(TIMING_WINDOW)
        self.jitter_us = 0.0
        self.compute_us = 0.0
        self.jitter_max_us = 0.0
        self.compute_max_us = 0.0
        self._summary: dict[str, float] = {}

    def record(self, jitter_s: float, compute_s: float) -> None:
        i = self.ticks % TIMING_WINDOW
        self.ticks += 1
        self.jitter_us = jitter_s * 1e6
        self.compute_us = compute_s * 1e6
        self._jit[i] = self.jitter_us
        self._cmp[i] = self.compute_us
        self.jitter_max_us = max(self.jitter_max_us, self.jitter_us)
        self.compute_max_us = max(self.compute_max_us, self.compute_us)
        if compute_s > self.period:
            self.overruns += 1
        if self.ticks % 125 == 0 or not self._summary:  # percentiles about once a second
            n = min(self.ticks, TIMING_WINDOW)
            j50, j99 = np.percentile(self._jit[:n], [50, 99]).tolist()
            c50, c99 = np.percentile(self._cmp[:n], [50, 99]).tolist()
            self._summary = {"jitter_p50_us": round(j50, 1), "jitter_p99_us": round(j99, 1),
                             "compute_p50_us": round(c50, 1), "compute_p99_us": round(c99, 1)}

    def status(self) -> dict[str, Any]:
        return {
            "rate_hz": round(1.0 / self.period, 3), "ticks": self.ticks,
            "missed_deadlines": self.missed, "overruns": self.overruns,
            "jitter_us": round(self.jitter_us, 1), "compute_us": round(self.compute_us, 1),
            "jitter_max_us": round(self.jitter_max_us, 1),
            "compute_max_us": round(self.compute_max_us, 1),
            **self._summary,
        }


def _feed(core: Any, inbox: Inbox, overflow_seen: list[int], tasks: Any = None) -> None:
    """Hand everything that arrived to the core (and the task runner: goals, cancels,
    references, robot status), in order; malformed ones are counted."""
    handlers = {"proximity": core.on_proximity, "health": core.on_health,
                "state": core.on_joint_state}
    if tasks is not None:
        handlers.update({"task/goal": tasks.on_goal, "task/cancel": tasks.on_cancel,
                         "robot/status": tasks.on_robot_status})
    for kind, key, t_rx, msg, reason in inbox.take():
        if key == "task/reference" and tasks is not None:
            why = reason if msg is None else tasks.on_reference(msg, t_rx)
            if why and msg is None:
                core.count_malformed(key, why)
            continue
        if msg is None:
            core.count_malformed(key, reason)
            if key == "task/goal" and tasks is not None:
                tasks.on_malformed_goal(reason, t_rx)
        elif kind in handlers:
            _deliver(core, handlers[kind], key, msg, t_rx)
        elif key in handlers:
            _deliver(core, handlers[key], key, msg, t_rx)
    extra = inbox.overflow - overflow_seen[0]
    if extra > 0:
        overflow_seen[0] += extra
        for _ in range(extra):
            core.count_malformed("(overflow)", "controller input queue full: message dropped")


def _deliver(core: Any, handler: Any, key: str, msg: dict, t_rx: float) -> None:
    try:
        handler(msg, t_rx)
    except (topics.PayloadError, KeyError, TypeError, ValueError) as e:
        core.count_malformed(key, f"{type(e).__name__}: {e}")


def _stop_command(cmd: dict | None, qd: list[float], t: float, mode: str,
                  algorithm: str) -> dict:
    """A command of the shutdown stop, continuing the core's ``seq`` on that key."""
    out = dict(cmd) if cmd else {"v": topics.SCHEMA_VERSION, "seq": -1,
                                 "algorithm": algorithm, "t_state": None}
    out.update(seq=int(out["seq"]) + 1, t_pub=t, qd=qd, mode=mode, reason="shutdown")
    return out


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args, _overrides(args))
    # Imported here so that `proxgate controller --help` does not load pinocchio.
    from controller.core import ControllerCore
    from controller.kinematics import Kinematics

    kin = Kinematics(cfg)
    core = ControllerCore(cfg, kin, cfg.controller.algorithm)
    stop = StopFlag().install()
    return _serve(cfg, core, stop, args.duration, args.exit_when_done)


def _log(msg: str) -> None:
    print(f"proxgate controller: {msg}", file=sys.stderr, flush=True)


def _serve(cfg: Config, core: Any, stop: StopFlag, duration: float | None,
           exit_when_done: bool) -> int:
    import zenoh

    robot = cfg.robot
    period = 1.0 / cfg.controller.rate_hz
    inbox = Inbox(robot)
    algorithm = cfg.controller.algorithm

    # Wall-clock stamps (the payloads' t_rx / t_meas are epoch seconds) that a step of the
    # system clock cannot move: a backward step must never make old inputs look fresh.
    t0_wall, t0_mono = time.time(), time.monotonic()

    def clock() -> float:
        return t0_wall + (time.monotonic() - t0_mono)

    def on_sample(sample: zenoh.Sample) -> None:  # zenoh thread: parse, stamp, store only
        inbox.put(str(sample.key_expr), sample.payload.to_bytes(), clock())

    from controller.tasks import TaskRunner

    tasks = TaskRunner.from_config(core, cfg) if hasattr(core, "set_reference") else None
    goals_only = cfg.trajectory.source == "goals"

    with bus.open_session(cfg.zenoh) as session:
        token = session.liveliness().declare_token(topics.alive(robot, "controller"))
        pub_cmd = session.declare_publisher(
            topics.joint_velocity_cmd(robot), congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME, express=True)
        pub_status = session.declare_publisher(
            topics.controller_status(robot), congestion_control=zenoh.CongestionControl.DROP)
        pub_ack = session.declare_publisher(topics.task_ack(robot))
        pub_task = session.declare_publisher(topics.task_status(robot))
        subs = [session.declare_subscriber(k, on_sample) for k in (
            topics.proximity(robot), topics.health(robot), topics.joint_state(robot),
            topics.task_goal(robot), topics.task_cancel(robot), topics.task_reference(robot),
            topics.robot_status(robot))]
        timing = LoopTiming(period)
        wd_period = sdnotify.watchdog_period()
        _log(f"{cfg.controller.algorithm} at {cfg.controller.rate_hz:g} Hz, "
             f"max TCP speed {cfg.trajectory.max_tcp_speed_m_s:g} m/s, "
             f"router {cfg.zenoh.router}")
        gc.collect()
        gc.freeze()  # start-up objects out of the collector's way: shorter GC pauses
        rt = realtime.make_this_thread_realtime("control loop")  # zenoh's threads stay
        if rt:
            _log(rt)
        sdnotify.ready(f"{cfg.controller.algorithm} at {cfg.controller.rate_hz:g} Hz")

        overflow_seen = [0]
        qp = getattr(core, "qp", None)
        cmd: dict | None = None
        t_start = time.monotonic()
        t_wd = t_start
        k = 0
        try:
            while True:
                k += 1
                deadline = t_start + k * period
                now = time.monotonic()
                if now < deadline:
                    time.sleep(deadline - now)
                    now = time.monotonic()
                elif now - deadline >= period:  # late by a whole tick: skip, don't burst
                    skip = int((now - deadline) / period)
                    timing.missed += skip
                    k += skip
                    deadline += skip * period
                jitter = now - deadline

                _feed(core, inbox, overflow_seen, tasks)
                t_tick = clock()
                if tasks is not None:
                    tasks.before_step(t_tick)
                cmd, status = core.step(t_tick)
                status["loop"] = timing.status()
                if qp is not None:  # eq. 14-19 solves that failed (each a controlled stop)
                    status.setdefault("qp_solves", qp.solves)
                    status.setdefault("qp_failures", qp.failures)
                    status.setdefault("qp_failures_by_status", dict(qp.failures_by_status))
                pub_cmd.put(topics.dumps(cmd))
                pub_status.put(topics.dumps(status))
                if tasks is not None:
                    for m in tasks.take_acks():
                        pub_ack.put(topics.dumps(m))
                    for m in tasks.after_step(t_tick, status):
                        pub_task.put(topics.dumps(m))
                timing.record(jitter, time.monotonic() - now)

                if wd_period is not None and now - t_wd >= wd_period:
                    sdnotify.watchdog()
                    t_wd = now
                if (stop.is_set() or (duration is not None and now - t_start >= duration)
                        or (exit_when_done and not goals_only
                            and bool(getattr(core, "done", False)))):
                    break
            sdnotify.stopping()
            # Shutdown: decelerate from the last command within the acceleration limit
            # (eq. 18), on the same deadlines, then the final zero command.
            qd = np.asarray(cmd["qd"] if cmd else np.zeros(6), dtype=float)
            t_stop = time.monotonic()
            while np.any(qd) and time.monotonic() - t_stop < STOP_TIMEOUT_S:
                k += 1
                deadline = t_start + k * period
                now = time.monotonic()
                if now < deadline:
                    time.sleep(deadline - now)
                qd = core.stop_tick(clock(), period)   # through the core's last stage
                cmd = _stop_command(cmd, qd.tolist(), clock(), "stopping", algorithm)
                pub_cmd.put(topics.dumps(cmd))
        finally:
            # Always (also after an exception in the loop): zero velocity, mode stopped.
            pub_cmd.put(topics.dumps(_stop_command(cmd, [0.0] * 6, clock(), "stopped",
                                                   algorithm)))
            if tasks is not None:
                for m in tasks.take_acks():
                    pub_ack.put(topics.dumps(m))
                for m in tasks.shutdown(clock()):
                    pub_task.put(topics.dumps(m))
            for s in subs:
                s.undeclare()
            token.undeclare()
            pub_cmd.undeclare()
            pub_status.undeclare()
            pub_ack.undeclare()
            pub_task.undeclare()
    _log(f"stopped after {timing.ticks} ticks ({timing.missed} missed deadlines)")
    return 0
