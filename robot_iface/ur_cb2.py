"""``proxgate robot --backend ur-cb2``: a real UR arm over its realtime TCP interface.

The paper's UR10 has a CB2 controller (software 1.8), which has no RTDE.  This backend
connects to the realtime port (30003), reads the 125 Hz state packets
(:mod:`robot_iface.ur_rt`), publishes each one as ``state/joints`` (``source: "ur-cb2"``)
and answers it with one URScript line (:mod:`robot_iface.ur_script`) on the same
connection (or ``--ur-script-port``):

* while the :class:`~robot_iface.command_guard.CommandGuard` has a valid command in force:
  ``speedj(qd, a, t)`` with ``t`` a few ticks long (default ``(timeout_ticks + 2)`` ticks,
  40 ms at 125 Hz), so one lost line does not end the motion abruptly, yet the
  controller halts by itself soon after the stream stops;
* when commands stop (the guard's watchdog, ``timeout_ticks`` ticks) or say ``stopped``:
  one ``stopj(a)``, so the controller decelerates the arm under its own control; nothing
  more is sent until a new valid command arrives;
* on shutdown (SIGTERM): ``stopj(a)`` if this connection ever commanded motion.

If the connection drops or no valid packet arrives within ``--ur-state-timeout``, no
joint state is published (so the controller sees stale state and stops too), and the
backend reconnects with exponential backoff.  On reconnection it sends ``stopj`` first if
motion was in force when the link went, and accepts only commands computed from a state
measured on the new connection.

:class:`UrCb2Core` is the pure core (bytes and payloads in, payloads and script lines out;
time is an argument); :func:`run_ur` is the shell (TCP, zenoh, signals, systemd).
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

from proxgate import sdnotify, topics
from proxgate.common import StopFlag
from proxgate.config import Config, ConfigError
from robot_iface import ur_rt, ur_script
from robot_iface.command_guard import ACTIVE, CommandGuard

SOURCE = "ur-cb2"
SPEEDJ_T_MAX = 0.2  # s: never let a lost stream keep the arm moving longer than this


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
        self._seq_state = 0
        self._seq_status = 0
        self.counts = {
            "connects": 0, "disconnects": 0, "packets": 0, "states": 0,
            "speedj": 0, "stopj": 0, "format_errors": 0,
            "cmd_while_disconnected": 0, "cmd_before_connection": 0,
        }
        self.last_disconnect: str | None = None

    # -- connection events

    def _connect(self, t: float) -> list[Action]:
        self.connected = True
        self.t_connected = t
        self.t_last_state = t
        self.last_q = self.last_qd = None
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
        return self.guard.accept(payload, t)

    # -- states and the tick

    def _state(self, q: tuple[float, ...], qd: tuple[float, ...], t_robot: float,
               version: str | None, t_meas: float, t: float) -> dict[str, Any]:
        msg = {
            "v": topics.SCHEMA_VERSION, "seq": self._seq_state, "t_pub": t,
            "t_meas": t_meas, "q": list(q), "qd": list(qd), "source": self.source,
            "t_robot": t_robot, "ur_version": version,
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
        }
        if extra:
            msg.update(extra)
        self._seq_status += 1
        return msg


class UrCb2Core(UrCoreBase):
    """The ur-cb2 backend's logic: realtime bytes in; state payloads and URScript lines
    out (no sockets, no clock: lock-step testable)."""

    def __init__(self, guard: CommandGuard, settings: UrSettings, source: str = SOURCE):
        super().__init__(guard, settings, source)
        expected = ur_rt.layout(settings.version) if settings.version else None
        self.parser = ur_rt.RTStreamParser(expected)
        self.last_packet: ur_rt.RTPacket | None = None

    def _line(self, a: Action) -> str:
        if a[0] == "speedj":
            try:
                return ur_script.speedj(a[1], self.s.accel, self.s.speedj_t)
            except ValueError:
                # cannot happen after the guard's checks; if it does, stop rather than go on
                self.counts["format_errors"] += 1
                return ur_script.stopj(self.s.stop_accel)
        return ur_script.stopj(self.s.stop_accel)

    def on_connect(self, t: float) -> list[str]:
        """A new TCP connection is up; returns lines to send at once."""
        self.parser.reset()
        self.last_packet = None
        return [self._line(a) for a in self._connect(t)]

    def on_bytes(self, data: bytes | bytearray | memoryview, t: float) -> Tick:
        """Bytes from the realtime port received at ``t``: one state per packet, and one
        script line for the newest packet (the tick)."""
        tick = Tick()
        if not self.connected:
            return tick
        pkts = self.parser.feed(data)
        if not pkts:
            return tick
        newest = pkts[-1].time
        for p in pkts:
            # a backlog of packets read at once keeps the controller's spacing
            t_meas = t - min(max(newest - p.time, 0.0), self.s.state_timeout_s)
            tick.states.append(self._state(p.q_actual, p.qd_actual, p.time, p.version,
                                           t_meas, t))
        self.counts["packets"] += len(pkts)
        self.last_packet = pkts[-1]
        a = self._decide(t)
        if a is not None:
            tick.lines.append(self._line(a))
        return tick

    def on_shutdown(self, t: float) -> list[str]:
        """Lines to send before closing: ``stopj`` if motion may be in force."""
        return [self._line(a) for a in self._shutdown()]

    def status(self, t: float, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        msg = super().status(t, extra)
        msg["stream"] = self.parser.stats.as_dict()
        return msg


# ---------------------------------------------------------------------------
# Shell: arguments, TCP link, main loop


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
                   "(1.8 = CB2, 812 bytes; 3.0/3.1 = 1044; 3.2 = 1060); auto takes it "
                   "from the first packet's length [auto]")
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
        self._next_status = 0.0
        self._wd_period = sdnotify.watchdog_period()
        self._next_wd = 0.0
        self._last_key: tuple[bool, str] | None = None

    def __enter__(self) -> RobotBus:
        from proxgate import bus  # zenoh only when actually running

        robot = self.cfg.robot
        self.session = bus.open_session(self.cfg.zenoh)
        self.token = self.session.liveliness().declare_token(topics.alive(robot, "robot"))
        self.pub_state = self.session.declare_publisher(topics.joint_state(robot))
        self.pub_status = self.session.declare_publisher(topics.robot_status(robot))
        self.sub = self.session.declare_subscriber(topics.joint_velocity_cmd(robot),
                                                   self._on_cmd)
        return self

    def __exit__(self, *exc: object) -> None:
        for x in (self.sub, self.token):
            with contextlib.suppress(Exception):
                x.undeclare()
        self.session.close()

    def _on_cmd(self, sample: Any) -> None:
        self._cmds.put((time.time(), sample.payload.to_bytes()))

    def drain(self, core: UrCoreBase) -> None:
        """Hand every queued command to the core, with its arrival time."""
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
        key = (core.connected, core.guard.state)
        if force or now >= self._next_status or key != self._last_key:
            self.pub_status.put(topics.dumps(core.status(now, extra)))
            self._next_status = now + self.STATUS_PERIOD_S
            self._last_key = key
        if self._wd_period is not None and now >= self._next_wd:
            sdnotify.watchdog()
            self._next_wd = now + self._wd_period


def run_ur(cfg: Config, args: argparse.Namespace) -> int:
    """Run the UR backend until SIGTERM/SIGINT; returns the exit status.

    ``ur-cb2`` (this module) unless the backend chosen (``args.backend`` or
    ``robot_iface.backend``) is ``ur-rtde``, which goes to :mod:`robot_iface.ur_rtde`.
    """
    backend = getattr(args, "backend", None) or cfg.robot_iface.backend
    if backend == "ur-rtde":
        from robot_iface import ur_rtde

        return ur_rtde.run_rtde(cfg, args)
    core_s, link_s = settings_from(cfg, args)
    core = UrCb2Core(CommandGuard.from_config(cfg), core_s)
    link = UrLink(link_s)
    backoff = Backoff(maximum=link_s.backoff_max_s)
    stop = StopFlag().install()
    where = f"{link_s.host}:{link_s.port}" + (
        f" (script port {link_s.script_port})" if link_s.script_port else "")
    extra = {"host": link_s.host, "port": link_s.port, "script_port": link_s.script_port,
             "speedj_t": core_s.speedj_t}
    next_connect = 0.0
    had_packet = False
    reported_refusal = False

    def lost(reason: str) -> None:
        nonlocal next_connect
        now = time.time()
        core.on_disconnect(now, reason)
        link.close()
        delay = backoff.next()
        next_connect = now + delay
        _log(f"connection lost ({reason}); no joint state published; "
             f"reconnecting in {delay:.2f} s")

    with RobotBus(cfg) as rb:
        _log(f"controller {where}; speedj t={core_s.speedj_t:g} s, a={core_s.accel:g}, "
             f"stopj a={core_s.stop_accel:g}; command timeout "
             f"{cfg.robot_iface.command_timeout_ticks} ticks")
        sdnotify.ready(f"connecting to {where}")
        try:
            while not stop.is_set():
                if not core.connected and time.time() >= next_connect:
                    try:
                        link.connect()
                    except OSError as e:
                        next_connect = time.time() + backoff.next()
                        if not reported_refusal:
                            _log(f"cannot connect to {where}: {e}; retrying with backoff "
                                 f"up to {link_s.backoff_max_s:g} s")
                            reported_refusal = True
                    else:
                        had_packet = False
                        reported_refusal = False
                        try:
                            link.send(core.on_connect(time.time()))
                        except OSError as e:
                            lost(f"send failed: {e}")
                if core.connected:
                    try:
                        readable = link.wait_readable(0.02)
                        rb.drain(core)
                        if readable:
                            data = link.recv()
                            if not data:
                                raise ConnectionError("closed by the controller")
                            tick = core.on_bytes(data, time.time())
                            rb.publish_states(tick.states)
                            link.send(tick.lines)
                            if tick.states and not had_packet:
                                had_packet = True
                                backoff.reset()
                                p = core.last_packet
                                assert p is not None
                                _log(f"connected to {where}: realtime version {p.version} "
                                     f"({p.layout.length}-byte packets)")
                        if core.expired(time.time()):
                            bad = core.parser.stats.last_bad_header
                            hint = (f"; last length header {bad}, known lengths "
                                    f"{sorted(ur_rt.BY_LENGTH)} (see docs/ur.md)"
                                    if bad is not None else "")
                            raise TimeoutError(f"no valid packet for "
                                               f"{core_s.state_timeout_s:g} s{hint}")
                    except (OSError, ConnectionError) as e:
                        lost(str(e) or type(e).__name__)
                else:
                    rb.drain(core)
                    stop.wait(max(0.0, min(0.02, next_connect - time.time())))
                rb.housekeeping(core, extra)
        finally:
            sdnotify.stopping()
            lines = core.on_shutdown(time.time())
            if lines:
                try:
                    link.send(lines)
                    _log("sent stopj on shutdown")
                except OSError as e:
                    _log(f"could not send stopj on shutdown: {e}")
            link.close()
            with contextlib.suppress(Exception):
                rb.housekeeping(core, extra, force=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m robot_iface.ur_cb2``: the backend alone (same as ``proxgate robot
    --backend ur-cb2``), for bring-up without the rest of the robot subcommand."""
    from proxgate.common import add_config_args, load_config

    p = argparse.ArgumentParser(
        prog="python -m robot_iface.ur_cb2",
        description="Drive a UR CB2/CB3 controller from proxgate/<robot>/cmd/joint_velocity "
        "and publish its state on proxgate/<robot>/state/joints (see docs/ur.md).")
    add_config_args(p)
    add_ur_arguments(p)
    args = p.parse_args(argv)
    try:
        return run_ur(load_config(args), args)
    except ConfigError as e:
        print(f"proxgate robot (ur-cb2): config error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
