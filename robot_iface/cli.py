"""``proxgate robot``: drive the pybullet UR10 (a scenario's world) or a real UR arm.

pybullet backend: the real-time shell around :class:`robot_iface.pybullet_arm.SimArm`.
Every 1/``controller.rate_hz`` s (absolute deadlines on the monotonic clock) it applies
the command guard's output, steps the physics one tick, and publishes ``state/joints``;
``world/truth`` at ``sensors.rate_hz``, ``world/contacts`` on every tick with a contact,
``world/clearance`` (the true clearance, for evaluation) on every tick of a scene with
obstacles, ``robot/status`` at 10 Hz and at once when the watchdog state changes,
``world/obstacles`` (for viewers) at 10 Hz.  Commands from ``cmd/joint_velocity`` are
stamped on arrival and go through the :class:`~robot_iface.command_guard.CommandGuard`
(bad ones counted and dropped; no valid command for ``robot_iface.command_timeout_ticks``
ticks: the arm decelerates and stops).

ur-cb2 backend: :func:`robot_iface.ur_cb2.run_cb2` (the real arm's realtime interface).
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from typing import Any

from common import realtime, sdnotify, topics
from common.config import Config, ConfigError
from common.process import StopFlag, add_config_args, load_config

BACKENDS = ("pybullet", "ur-cb2", "ur-rtde")
UR_BACKENDS = ("ur-cb2", "ur-rtde")
STATUS_HZ = 10.0
QUEUE_MAX = 1024  # commands waiting for the next tick; more in one tick is a flood


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_args(p)
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="pybullet (a simulated UR10 in a scenario's world), ur-cb2 "
                   "(a real UR over its realtime port) or ur-rtde (CB3/e-Series over RTDE); "
                   "default robot_iface.backend")
    g = p.add_argument_group("pybullet backend")
    g.add_argument("--scenario", metavar="NAME_OR_PATH", default=None,
                   help="obstacles and config overrides: a name from configs/scenarios/ "
                   "(static-metal, dynamic-human, two-metals-one-link, two-humans-one-link, "
                   "two-hands-two-links, hand-touch) or a scenario file's path (format: "
                   "docs/scenarios.md); default: no obstacles")
    g.add_argument("--gui", action="store_true",
                   help="open pybullet's window (needs a display)")
    g.add_argument("--truth-hz", metavar="HZ", type=float, default=None,
                   help="world/truth rate (default sensors.rate_hz)")
    g.add_argument("--duration", metavar="S", type=float, default=None,
                   help="stop after S seconds (default: run until SIGTERM/SIGINT)")
    from robot_iface.ur_base import add_ur_arguments

    add_ur_arguments(p)


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    over: dict[str, Any] = {}
    if getattr(args, "router", None):
        over["zenoh"] = {"router": args.router}
    return over


def run(args: argparse.Namespace) -> int:
    if args.duration is not None and not args.duration > 0:
        raise ConfigError("--duration", "duration", "a positive number of seconds",
                          args.duration)
    if args.scenario is not None:
        from robot_iface.world import load_scenario, scenario_config

        scenario = load_scenario(args.scenario)
        cfg = scenario_config(scenario, args.config, _overrides(args))
    else:
        scenario = None
        cfg = load_config(args)
    backend = args.backend or cfg.robot_iface.backend
    if backend in UR_BACKENDS:
        if args.scenario is not None or args.gui or args.duration is not None:
            raise ConfigError("--scenario", "backend", "--scenario, --gui and --duration "
                              "only with --backend pybullet", backend)
        # the one place where the UR backend is chosen
        if backend == "ur-rtde":
            from robot_iface import ur_rtde

            return int(ur_rtde.run_rtde(cfg, args) or 0)
        from robot_iface import ur_cb2

        return int(ur_cb2.run_cb2(cfg, args) or 0)
    if backend != "pybullet":
        raise ConfigError(cfg.path, "robot_iface.backend",
                          f"one of {list(BACKENDS)} for proxgate robot", backend)
    if args.truth_hz is not None and not 0 < args.truth_hz <= 1000:
        raise ConfigError("--truth-hz", "truth_hz", "a rate in (0, 1000] Hz", args.truth_hz)
    return run_pybullet(cfg, scenario, gui=args.gui, duration_s=args.duration,
                        truth_hz=args.truth_hz or cfg.sensors.rate_hz)


def _log(msg: str) -> None:
    print(f"proxgate robot (pybullet): {msg}", file=sys.stderr, flush=True)


def run_pybullet(cfg: Config, scenario: Any, gui: bool = False,
                 duration_s: float | None = None, truth_hz: float = 100.0) -> int:
    """The real-time loop of the pybullet backend, until SIGTERM/SIGINT or ``duration_s``."""
    from common import bus
    from robot_iface.command_guard import CommandGuard
    from robot_iface.pybullet_arm import SimArm

    stop = StopFlag().install()
    try:
        arm = SimArm(cfg, scenario, gui=gui)
    except RuntimeError as e:
        _log(str(e))
        return 2
    guard = CommandGuard.from_config(cfg, qd_max=arm.qd_max)
    robot = cfg.robot
    dt = arm.dt
    inbox: collections.deque[tuple[float, bytes]] = collections.deque()
    dropped = [0]

    def on_cmd(sample: Any) -> None:  # zenoh thread: stamp and queue only
        if len(inbox) >= QUEUE_MAX:
            dropped[0] += 1
            return
        inbox.append((time.time(), sample.payload.to_bytes()))

    loop = {"ticks": 0, "overruns": 0, "skipped_ticks": 0, "max_late_ms": 0.0,
            "queue_dropped": 0}
    status_seq = 0
    try:
        with bus.open_session(cfg.zenoh) as session:
            token = session.liveliness().declare_token(topics.alive(robot, "robot"))
            pub_state = session.declare_publisher(topics.joint_state(robot))
            pub_truth = session.declare_publisher(topics.world_truth(robot))
            pub_contacts = session.declare_publisher(topics.contacts(robot))
            pub_obstacles = session.declare_publisher(topics.world_obstacles(robot))
            pub_clearance = (session.declare_publisher(topics.world_clearance(robot))
                             if arm.obstacles else None)
            pub_status = session.declare_publisher(topics.robot_status(robot))
            sub = session.declare_subscriber(topics.joint_velocity_cmd(robot), on_cmd)

            def status(t: float) -> None:
                nonlocal status_seq
                loop["queue_dropped"] = dropped[0]
                msg = {
                    "v": topics.SCHEMA_VERSION, "seq": status_seq, "t_pub": t,
                    "backend": "pybullet",
                    "scenario": scenario.name if scenario is not None else None,
                    "t_sim": round(arm.time, 6),
                    "watchdog": guard.state,
                    "guard": guard.stats,
                    "qd": [round(float(x), 6) for x in arm.joint_velocities()],
                    "qd_cmd": [round(float(x), 6) for x in qd_out],
                    "tcp_speed_m_s": round(arm.tcp_speed(), 6),
                    "contacts": len(arm.contacts()),
                    "contact_ticks": contact_ticks,
                    "loop": dict(loop),
                }
                status_seq += 1
                pub_status.put(topics.dumps(msg))

            _log(f"{'scenario ' + scenario.name if scenario else 'no obstacles'}; "
                 f"{1 / dt:g} Hz ticks of {arm.substeps} x {arm.physics_dt * 1e3:g} ms physics; "
                 f"command timeout {guard.timeout_ticks} ticks")
            qd_out = guard.output(time.time())
            contact_ticks = 0
            wd_period = sdnotify.watchdog_period()
            mono0 = time.monotonic()
            wall_end = None if duration_s is None else mono0 + duration_s
            next_truth = 0.0
            next_status = next_obstacles = mono0
            next_wd = mono0
            last_wd_state = guard.state
            k = 0
            pub_state.put(topics.dumps(arm.joint_state(time.time())))
            pub_truth.put(topics.dumps(arm.truth(time.time())))
            rt = realtime.make_this_thread_realtime("robot loop")  # after zenoh's threads
            if rt:
                _log(rt)
            sdnotify.ready(f"pybullet UR10, {scenario.name if scenario else 'no obstacles'}")
            while not stop.is_set():
                deadline = mono0 + (k + 1) * dt
                wait = deadline - time.monotonic()
                if wait > 0 and stop.wait(wait):
                    break
                now_m = time.monotonic()
                if wall_end is not None and now_m >= wall_end:
                    break
                late = now_m - deadline
                loop["max_late_ms"] = max(loop["max_late_ms"], round(late * 1e3, 3))
                if late > dt:
                    # behind by more than a tick: do not run ticks back to back to catch up
                    skip = int(late / dt)
                    loop["overruns"] += 1
                    loop["skipped_ticks"] += skip
                    k += skip
                k += 1
                while inbox:
                    t_rx, raw = inbox.popleft()
                    guard.accept(raw, t_rx)
                now = time.time()
                qd_out = guard.output(now)
                arm.apply_velocity(qd_out)
                arm.step_tick()
                loop["ticks"] += 1
                t_meas = time.time()
                pub_state.put(topics.dumps(arm.joint_state(t_meas)))
                if arm.contacts():
                    contact_ticks += 1
                    pub_contacts.put(topics.dumps(arm.contacts_payload(t_meas)))
                if pub_clearance is not None:
                    pub_clearance.put(topics.dumps(arm.clearance_payload(t_meas)))
                if arm.time + 1e-9 >= next_truth:
                    pub_truth.put(topics.dumps(arm.truth(t_meas)))
                    next_truth += 1.0 / truth_hz
                    if next_truth < arm.time:
                        next_truth = arm.time + 1.0 / truth_hz
                if now_m >= next_status or guard.state != last_wd_state:
                    last_wd_state = guard.state
                    status(t_meas)
                    next_status = max(next_status + 1.0 / STATUS_HZ, now_m)
                if now_m >= next_obstacles:
                    next_obstacles = max(next_obstacles + 1.0 / STATUS_HZ, now_m)
                    pub_obstacles.put(topics.dumps(arm.obstacles_payload(t_meas)))
                if wd_period is not None and now_m >= next_wd:
                    sdnotify.watchdog()
                    next_wd = now_m + wd_period
            sdnotify.stopping()
            status(time.time())
            sub.undeclare()
            token.undeclare()
    finally:
        arm.close()
    _log(f"stopped after {loop['ticks']} ticks ({loop['overruns']} overruns, "
         f"max late {loop['max_late_ms']:.1f} ms); commands: {guard.stats['accepted']} "
         f"accepted, {guard.stats['rejected_total']} rejected")
    return 0
