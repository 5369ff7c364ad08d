"""What the UR backends share: settings, the command-guard-driven core, options, the
link's backoff and the zenoh side.

:class:`UrCoreBase` decides, per state packet, whether to stream ``speedj`` or send one
``stopj`` (the guard's rule, the connection epoch, shutdown); the backends add the wire:
:mod:`robot_iface.ur_cb2` (realtime port, URScript lines) and :mod:`robot_iface.ur_rtde`
(ur_rtde calls).  Which backend runs is chosen in :mod:`robot_iface.cli` alone.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import queue
import select
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common import sdnotify, topics
from common.config import Config, ConfigError
from robot_iface import ur_modes, ur_rt
from robot_iface.command_guard import ACTIVE, CommandGuard

SOURCE = "ur-cb2"  # the default backend name in logs and payloads
SPEEDJ_T_MAX = 0.2  # s: never let a lost stream keep the arm moving longer than this
REARM_MAX_AGE_S = 2.0  # a re-arm request older (or newer) than this is refused


@dataclass(frozen=True)
class UrSettings:
    """What the core needs beyond the guard (all validated by :func:`settings_from`)."""

    speedj_t: float = 0.04       # s, the t of every speedj
    accel: float = 8.0           # rad/s^2, the a of speedj
    stop_accel: float = 8.0      # rad/s^2, the a of stopj
    # no valid packet this long: the link is considered lost.  Not part of the stop path
    # (a speedj ends on the controller after speedj_t anyway), so long enough not to
    # reconnect on a scheduling hiccup of a loaded PC.
    state_timeout_s: float = 0.25
    version: str | None = None   # expected realtime layout, None = take it from the stream
    # no packet this long while a speedj is in force (the stream stalled with TCP up):
    # stopj on the link, before that speedj's t runs out on the controller.  Default
    # speedj_t - 1 tick (32 ms at 125 Hz), at least 1.5 ticks.
    stall_stop_s: float = 0.032


@dataclass
class Tick:
    """What one chunk of received bytes produced: state payloads and script lines."""

    states: list[dict[str, Any]] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)


# An arm action decided by the core: ("speedj", qd) or ("stopj", ()).
Action = tuple[str, tuple[float, ...]]
STOP: Action = ("stopj", ())


class UrCoreBase:
    """What every UR backend shares, without I/O: the connection epoch, the command
    path through the guard, the stream/stop rule, the state and status payloads.

    Stream/stop rule, once per received state (one tick): while the guard is ``active``
    send its output as a speed command; after that, once, a stop (watchdog fired or a
    ``stopped`` command); nothing while idle.

    Robot safety state (:mod:`robot_iface.ur_modes`): the first state whose robot or
    safety mode is not on the allowlist *latches* the backend: in that same tick it sends
    a stop instead of a speed command (once, if motion may be in force), and from then on
    no speed command and no command reaches the guard until :meth:`on_rearm` accepts an
    explicit re-arm, which it does only while the robot is back in an allowed mode, the
    guard no longer holds a command from before the stop, and then only for commands
    computed from a state measured after the re-arm.  Every state carries
    ``motion_allowed`` (and why not) so the controller goes to a controlled stop.
    """

    def __init__(self, guard: CommandGuard, settings: UrSettings, source: str):
        self.guard = guard
        self.s = settings
        self.source = source
        self.connected = False
        self.t_connected: float | None = None
        self.t_last_state: float | None = None
        self.last_q: tuple[float, ...] | None = None
        self.last_qd: tuple[float, ...] | None = None
        self.last_version: str | None = None
        self._dirty = False         # a speed command is (or may be) in force on the arm
        self._stop_pending = False  # motion was in force when the link went
        self._stall_stopped = False  # a stall stop was sent on this connection
        self._seq_state = 0
        self._seq_status = 0
        self.counts = {
            "connects": 0, "disconnects": 0, "packets": 0, "states": 0,
            "speedj": 0, "stopj": 0, "format_errors": 0,
            "cmd_while_disconnected": 0, "cmd_before_connection": 0, "stall_stops": 0,
        }
        self.counts.update({"cmd_while_latched": 0, "cmd_before_rearm": 0, "latches": 0,
                            "rearms": 0, "rearm_refused": 0})
        self.last_disconnect: str | None = None
        self.modes: ur_modes.RobotModes | None = None  # of the newest state
        self.latched: str | None = None  # why motion is latched off (None: armed)
        self.t_latched: float | None = None
        self.t_armed: float | None = None
        self.last_rearm: dict[str, Any] | None = None

    # -- connection events

    def _connect(self, t: float) -> list[Action]:
        self.connected = True
        self.t_connected = t
        self.t_last_state = t
        self.last_q = self.last_qd = None
        self._stall_stopped = False
        self.counts["connects"] += 1
        if self._stop_pending:
            self._stop_pending = False
            return [self._stop()]
        return []

    def on_disconnect(self, t: float, reason: str) -> None:
        if not self.connected:
            return
        self.connected = False
        self._stop_pending = self._stop_pending or self._dirty
        self._dirty = False
        self.counts["disconnects"] += 1
        self.last_disconnect = reason

    def stall_due(self) -> float | None:
        """When :meth:`on_idle` would send a stall stop (None: nothing in force)."""
        if not (self.connected and self._dirty) or self.t_last_state is None:
            return None
        return self.t_last_state + self.s.stall_stop_s

    def on_idle(self, t: float) -> list[Action]:
        """No packet yet at ``t``: a stop if the stream stalled with motion in force
        (sent on the link, which is still up), once."""
        if (self.connected and self._dirty and self.t_last_state is not None
                and t - self.t_last_state > self.s.stall_stop_s):
            self._stall_stopped = True
            self.counts["stall_stops"] += 1
            return [self._stop()]
        return []

    def on_expire(self, t: float) -> list[Action]:
        """The link is about to be closed for want of packets while TCP is up: a last stop
        on it if this connection may have motion in force (and again on reconnection)."""
        if self.connected and (self._dirty or self._stall_stopped):
            self._stop_pending = True
            return [self._stop()]
        return []

    def expired(self, t: float) -> bool:
        """True when a connected link has brought no valid state for the state timeout."""
        return (self.connected and self.t_last_state is not None
                and t - self.t_last_state > self.s.state_timeout_s)

    # -- commands

    def on_command(self, payload: dict[str, Any] | bytes | str, t: float) -> bool:
        """A ``cmd/joint_velocity`` message received at time ``t``; True if in force."""
        if not self.connected:
            self.counts["cmd_while_disconnected"] += 1
            return False
        if self.latched is not None:
            self.counts["cmd_while_latched"] += 1
            return False
        if not isinstance(payload, dict):
            try:
                payload = topics.loads(payload)
            except topics.PayloadError:
                return self.guard.accept(payload, t)  # counted there as malformed/version
        ts = payload.get("t_state")
        if (isinstance(ts, (int, float)) and not isinstance(ts, bool)
                and self.t_connected is not None and ts < self.t_connected):
            # computed from a state of an earlier connection: motion on old data
            self.counts["cmd_before_connection"] += 1
            return False
        if (isinstance(ts, (int, float)) and not isinstance(ts, bool)
                and self.t_armed is not None and ts < self.t_armed):
            # answers a state from before the re-arm (the robot was stopped then)
            self.counts["cmd_before_rearm"] += 1
            return False
        return self.guard.accept(payload, t)

    # -- robot safety state and re-arm

    def on_modes(self, modes: ur_modes.RobotModes, t: float) -> None:
        """The modes of the newest state; latches on the first one not allowed."""
        self.modes = modes
        if not modes.allowed and self.latched is None:
            self.latched = modes.reason
            self.t_latched = t
            self.counts["latches"] += 1

    @property
    def motion_allowed(self) -> bool:
        return self.latched is None and self.modes is not None and self.modes.allowed

    def _robot_reason(self) -> str:
        if self.modes is None:
            return "robot modes not known yet"
        if not self.modes.allowed:
            return self.modes.reason
        if self.latched is not None:
            return f"stopped ({self.latched}); waiting for a re-arm"
        return ""

    def on_rearm(self, payload: dict[str, Any] | bytes | str, t: float) -> dict[str, Any]:
        """A ``robot/rearm`` request received at ``t``: the result (also in status)."""
        rid: object = None
        try:
            msg = payload if isinstance(payload, dict) else topics.loads(payload)
            if msg.get("v") != topics.SCHEMA_VERSION:
                raise topics.PayloadError(f"schema version {msg.get('v')!r}, expected 1")
            rid = msg.get("id")
            t_pub = msg.get("t_pub")
            if not isinstance(rid, str) or not 0 < len(rid) <= 64:
                raise topics.PayloadError("id: expected a string of 1 to 64 characters")
            if (isinstance(t_pub, bool) or not isinstance(t_pub, (int, float))
                    or not math.isfinite(t_pub)):
                raise topics.PayloadError("t_pub: expected a finite number")
        except topics.PayloadError as e:
            return self._rearm_result(rid, t, False, f"refused: malformed request ({e})")
        if abs(t - t_pub) > REARM_MAX_AGE_S:
            return self._rearm_result(rid, t, False, f"refused: request {t - t_pub:+.1f} s "
                                      f"old (at most {REARM_MAX_AGE_S:g} s)")
        if not self.connected or self.modes is None:
            return self._rearm_result(rid, t, False, "refused: no state from the robot")
        if not self.modes.allowed:
            return self._rearm_result(
                rid, t, False, f"refused: {self.modes.reason}; expected "
                f"{ur_modes.expected(self.modes.generation)} (clear it on the pendant)")
        if self.latched is None:
            return self._rearm_result(rid, t, True, "armed (was not stopped)")
        if self.guard.state == ACTIVE:
            # a command accepted before the stop is still in force: wait for the guard's
            # timeout (commands are not accepted while latched)
            return self._rearm_result(rid, t, False, "refused: a command from before the "
                                      "stop is still in force; retry")
        self.latched = None
        self.t_armed = t
        self.counts["rearms"] += 1
        return self._rearm_result(rid, t, True, "armed")

    def _rearm_result(self, rid: object, t: float, ok: bool, result: str) -> dict[str, Any]:
        if not ok:
            self.counts["rearm_refused"] += 1
        self.last_rearm = {"id": rid if isinstance(rid, str) else None, "t": t, "ok": ok,
                           "result": result}
        return self.last_rearm

    # -- states and the tick

    def _state(self, q: tuple[float, ...], qd: tuple[float, ...], t_robot: float,
               version: str | None, t_meas: float, t: float) -> dict[str, Any]:
        m = self.modes
        msg = {
            "v": topics.SCHEMA_VERSION, "seq": self._seq_state, "t_pub": t,
            "t_meas": t_meas, "q": list(q), "qd": list(qd), "source": self.source,
            "t_robot": t_robot, "ur_version": version,
            "robot_mode": None if m is None else m.robot_mode,
            "safety_mode": None if m is None else m.safety_mode,
            "motion_allowed": self.motion_allowed, "robot_reason": self._robot_reason(),
        }
        self._seq_state += 1
        self.counts["states"] += 1
        self.t_last_state = t
        self.last_q, self.last_qd, self.last_version = q, qd, version
        return msg

    def _stop(self) -> Action:
        self.counts["stopj"] += 1
        self._dirty = False
        return STOP

    def _decide(self, t: float) -> Action | None:
        out = self.guard.output(t)
        if self.latched is not None:
            return self._stop() if self._dirty else None
        if self.guard.state == ACTIVE:
            self.counts["speedj"] += 1
            self._dirty = True
            return ("speedj", tuple(float(x) for x in out))
        if self._dirty:
            return self._stop()
        return None

    def _shutdown(self) -> list[Action]:
        moving = (self.last_qd is not None and self.counts["speedj"] > 0
                  and bool(np.any(np.abs(self.last_qd) > 1e-4)))
        if self.connected and (self._dirty or moving):
            return [self._stop()]
        return []

    # -- reporting

    def status(self, t: float, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """The ``robot/status`` payload of this backend."""
        msg: dict[str, Any] = {
            "v": topics.SCHEMA_VERSION, "seq": self._seq_status, "t_pub": t,
            "backend": self.source,
            "connected": self.connected,
            "ur_version": self.last_version,
            "watchdog": self.guard.state,
            "guard": self.guard.stats,
            "counts": dict(self.counts),
            "last_disconnect": self.last_disconnect,
            "safety": {
                **(self.modes.as_dict() if self.modes is not None else
                   {"robot_mode": None, "safety_mode": None, "allowed": False,
                    "reason": "no state yet"}),
                "motion_allowed": self.motion_allowed,
                "latched": self.latched,
                "t_latched": self.t_latched,
                "t_armed": self.t_armed,
                "last_rearm": self.last_rearm,
            },
        }
        if extra:
            msg.update(extra)
        self._seq_status += 1
        return msg




# ---------------------------------------------------------------------------
# Shared shell: arguments, TCP link, backoff, zenoh


def add_ur_arguments(p: argparse.ArgumentParser) -> None:
    """Options of the real-arm backends (``--backend ur-cb2``)."""
    g = p.add_argument_group(
        "UR controller (--backend ur-cb2)",
        "Streams speedj to a CB2/CB3 controller over its realtime port. Run it against a "
        "real arm only at reduced speed with the emergency stop within reach (docs/ur.md); "
        "`python -m robot_iface.fake_ur` is a fake controller for trying it out.")
    g.add_argument("--ur-host", metavar="HOST", default=None,
                   help="controller address (default: robot_iface.host of the config)")
    g.add_argument("--ur-port", metavar="PORT", type=int, default=None,
                   help="realtime port to read state from (default: robot_iface.port, "
                   "30003; 30013 is the read-only realtime port of CB3 3.x and "
                   "e-Series, which then needs --ur-script-port)")
    g.add_argument("--ur-script-port", metavar="PORT", type=int, default=None,
                   help="send script lines on this port instead of on the realtime "
                   "connection (such as 30002, the secondary interface)")
    g.add_argument("--ur-version", default="auto",
                   choices=["auto", *sorted({*ur_rt.SUPPORTED_VERSIONS, *ur_rt.VERSION_ALIASES})],
                   help="controller software version: fixes the expected packet layout "
                   "(1.8 = CB2, 812 bytes; 3.0/3.1 = 1044; 3.2-3.4 = 1060; 3.5-3.9 and "
                   "5.0-5.3 = 1108; 3.10+ and 5.4-5.8 = 1116); auto takes it from the "
                   "first packet's length, and reads a longer, untabled layout by its "
                   "3.10 prefix [auto]")
    g.add_argument("--speedj-t", metavar="S", type=float, default=None,
                   help="the t argument of each speedj, in seconds: how long the "
                   "controller keeps the last speed if no further line comes; longer than "
                   f"one tick and at most {SPEEDJ_T_MAX} s (default: "
                   "(robot_iface.command_timeout_ticks + 2) ticks, 0.04 s at 125 Hz)")
    g.add_argument("--ur-accel", metavar="RAD_S2", type=float, default=None,
                   help="the a argument of speedj (default: "
                   "controller.max_joint_acceleration_rad_s2)")
    g.add_argument("--ur-stop-accel", metavar="RAD_S2", type=float, default=None,
                   help="the deceleration of stopj when commands stop or on shutdown "
                   "(default: controller.max_joint_acceleration_rad_s2)")
    g.add_argument("--ur-state-timeout", metavar="S", type=float, default=0.25,
                   help="no valid packet for this long: drop the connection and "
                   "reconnect; the arm does not depend on it to stop (each speedj ends "
                   "after --speedj-t on the controller) [0.25]")
    g.add_argument("--ur-backoff-max", metavar="S", type=float, default=2.0,
                   help="longest wait between reconnection attempts; the wait starts "
                   "at 0.05 s and doubles [2.0]")
    g.add_argument("--ur-connect-timeout", metavar="S", type=float, default=1.0,
                   help="TCP connect timeout per attempt [1.0]")
    r = p.add_argument_group(
        "UR controller via ur_rtde (--backend ur-rtde)",
        "CB3 3.3+ and e-Series through the optional ur_rtde library (`pip install "
        "ur-rtde`, not installed by proxgate; this backend is untested against a robot). "
        "It also uses --ur-host, --speedj-t (its watchdog period), --ur-accel, "
        "--ur-stop-accel, --ur-state-timeout and --ur-backoff-max.")
    r.add_argument("--ur-rtde-hz", metavar="HZ", type=float, default=None,
                   help="RTDE and loop frequency in Hz, 10 to 500 (default: "
                   "controller.rate_hz; e-Series can run 500)")


def _arg_num(args: argparse.Namespace, name: str, default: float, lo: float,
             hi: float = math.inf, lo_open: bool = True) -> float:
    v = getattr(args, name, None)
    if v is None:
        v = default
    opt = "--" + name.replace("_", "-")
    bad = (not math.isfinite(v) or v < lo or (lo_open and v == lo) or v > hi)
    if bad:
        lo_s = f"> {lo}" if lo_open else f">= {lo}"
        hi_s = f" and <= {hi}" if math.isfinite(hi) else ""
        raise ConfigError("command line", opt, f"a number {lo_s}{hi_s}", v)
    return float(v)


@dataclass(frozen=True)
class LinkSettings:
    host: str
    port: int
    script_port: int | None
    connect_timeout_s: float
    backoff_max_s: float


def settings_from(cfg: Config, args: argparse.Namespace) -> tuple[UrSettings, LinkSettings]:
    """Core and link settings from the config and the ``--ur-*`` options, validated."""
    ri = cfg.robot_iface
    dt = 1.0 / cfg.controller.rate_hz
    acc = cfg.controller.max_joint_acceleration_rad_s2
    speedj_t = _arg_num(args, "speedj_t", min((ri.command_timeout_ticks + 2) * dt,
                                               SPEEDJ_T_MAX), dt, SPEEDJ_T_MAX)
    version = getattr(args, "ur_version", "auto") or "auto"
    core = UrSettings(
        speedj_t=speedj_t,
        accel=_arg_num(args, "ur_accel", acc, 0.0, 40.0),
        stop_accel=_arg_num(args, "ur_stop_accel", acc, 0.0, 40.0),
        state_timeout_s=_arg_num(args, "ur_state_timeout", 0.25, 2 * dt, 10.0),
        version=None if version == "auto" else version,
        stall_stop_s=max(speedj_t - dt, 1.5 * dt),
    )
    port = getattr(args, "ur_port", None)
    port = ri.port if port is None else port
    sport = getattr(args, "ur_script_port", None)
    for opt, v in (("--ur-port", port), ("--ur-script-port", sport)):
        if v is not None and not 1 <= v <= 65535:
            raise ConfigError("command line", opt, "a TCP port in [1, 65535]", v)
    link = LinkSettings(
        host=getattr(args, "ur_host", None) or ri.host,
        port=port,
        script_port=None if sport in (None, port) else sport,
        connect_timeout_s=_arg_num(args, "ur_connect_timeout", 1.0, 0.0, 30.0),
        backoff_max_s=_arg_num(args, "ur_backoff_max", 2.0, 0.05, 60.0, lo_open=False),
    )
    return core, link


class UrLink:
    """The TCP connection(s) to one controller: realtime state in, script lines out."""

    def __init__(self, ls: LinkSettings) -> None:
        self.ls = ls
        self.state: socket.socket | None = None
        self.script: socket.socket | None = None

    def _open(self, port: int) -> socket.socket:
        s = socket.create_connection((self.ls.host, port), timeout=self.ls.connect_timeout_s)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # sends must never stall the loop: a full send buffer counts as a lost link
        s.settimeout(0.05)
        return s

    def connect(self) -> None:
        self.close()
        try:
            self.state = self._open(self.ls.port)
            self.script = (self._open(self.ls.script_port) if self.ls.script_port
                           else self.state)
        except OSError:
            self.close()
            raise

    def send(self, lines: list[str]) -> None:
        if lines:
            assert self.script is not None
            self.script.sendall("".join(lines).encode("ascii"))

    def wait_readable(self, timeout: float) -> bool:
        assert self.state is not None
        socks = [self.state] + ([self.script] if self.script is not self.state else [])
        r, _, _ = select.select(socks, [], [], max(0.0, timeout))
        if self.script is not self.state and self.script in r:
            # the script port may send its own stream (secondary interface): discard it,
            # but notice when it closes
            if not self.script.recv(65536):
                raise ConnectionError("script connection closed by the controller")
        return self.state in r

    def recv(self) -> bytes:
        assert self.state is not None
        return self.state.recv(65536)

    def close(self) -> None:
        for s in {id(x): x for x in (self.state, self.script) if x is not None}.values():
            with contextlib.suppress(OSError):
                s.close()
        self.state = self.script = None


class Backoff:
    """Exponential backoff between reconnection attempts: 0.05 s doubling to a maximum."""

    def __init__(self, first: float = 0.05, maximum: float = 2.0) -> None:
        self.first = first
        self.maximum = max(first, maximum)
        self._next = first

    def next(self) -> float:
        d = self._next
        self._next = min(self._next * 2.0, self.maximum)
        return d

    def reset(self) -> None:
        self._next = self.first


def _log(msg: str, backend: str = SOURCE) -> None:
    print(f"proxgate robot ({backend}): {msg}", file=sys.stderr, flush=True)


class RobotBus:
    """The zenoh side of a UR backend: liveliness token, state and status publishers,
    commands queued with their arrival time (the subscriber callback only stamps and
    queues), status at 10 Hz and at once when the link or the watchdog state changes,
    and the systemd watchdog."""

    STATUS_PERIOD_S = 0.1

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self._cmds: queue.SimpleQueue[tuple[float, bytes]] = queue.SimpleQueue()
        self._rearms: queue.SimpleQueue[tuple[float, bytes]] = queue.SimpleQueue()
        self._next_status = 0.0
        self._wd_period = sdnotify.watchdog_period()
        self._next_wd = 0.0
        self._last_key: tuple[object, ...] | None = None
        self._last_latched: str | None = None

    def __enter__(self) -> RobotBus:
        from common import bus  # zenoh only when actually running

        robot = self.cfg.robot
        self.session = bus.open_session(self.cfg.zenoh)
        self.token = self.session.liveliness().declare_token(topics.alive(robot, "robot"))
        self.pub_state = self.session.declare_publisher(topics.joint_state(robot))
        self.pub_status = self.session.declare_publisher(topics.robot_status(robot))
        self.sub = self.session.declare_subscriber(topics.joint_velocity_cmd(robot),
                                                   self._on_cmd)
        self.sub_rearm = self.session.declare_subscriber(topics.robot_rearm(robot),
                                                         self._on_rearm)
        return self

    def __exit__(self, *exc: object) -> None:
        for x in (self.sub, self.sub_rearm, self.token):
            with contextlib.suppress(Exception):
                x.undeclare()
        self.session.close()

    def _on_cmd(self, sample: Any) -> None:
        self._cmds.put((time.time(), sample.payload.to_bytes()))

    def _on_rearm(self, sample: Any) -> None:
        self._rearms.put((time.time(), sample.payload.to_bytes()))

    def drain(self, core: UrCoreBase) -> None:
        """Hand every queued re-arm request and command to the core, with its arrival
        time."""
        while True:
            try:
                t_rx, raw = self._rearms.get_nowait()
            except queue.Empty:
                break
            r = core.on_rearm(raw, t_rx)
            _log(f"re-arm request {r['id']!r}: {r['result']}", core.source)
        while True:
            try:
                t_rx, raw = self._cmds.get_nowait()
            except queue.Empty:
                return
            core.on_command(raw, t_rx)

    def publish_states(self, states: list[dict[str, Any]]) -> None:
        for st in states:
            self.pub_state.put(topics.dumps(st))

    def housekeeping(self, core: UrCoreBase, extra: dict[str, Any], force: bool = False
                     ) -> None:
        now = time.time()
        rid = None if core.last_rearm is None else (core.last_rearm["id"],
                                                    core.last_rearm["t"])
        key = (core.connected, core.guard.state, core.latched, core.motion_allowed, rid)
        if core.latched != self._last_latched:
            if core.latched is not None:
                _log(f"robot not ready to move: {core.latched}; streaming stopped until a "
                     "re-arm (proxgate robot-rearm) once it is normal again", core.source)
            self._last_latched = core.latched
        if force or now >= self._next_status or key != self._last_key:
            self.pub_status.put(topics.dumps(core.status(now, extra)))
            self._next_status = now + self.STATUS_PERIOD_S
            self._last_key = key
        if self._wd_period is not None and now >= self._next_wd:
            sdnotify.watchdog()
            self._next_wd = now + self._wd_period


