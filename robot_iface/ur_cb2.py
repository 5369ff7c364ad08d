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
* on shutdown (SIGTERM): ``stopj(a)`` if this connection ever commanded motion;
* when a packet's robot or safety mode is not on the allowlist
  (:mod:`robot_iface.ur_modes`: a protective or emergency stop, freedrive, power off
  ...): ``stopj`` in that tick instead of ``speedj``, then nothing until an explicit
  re-arm (``robot/rearm``, ``proxgate robot-rearm``) once the robot is normal again.

If the connection drops or no valid packet arrives within ``--ur-state-timeout``, no
joint state is published (so the controller sees stale state and stops too), and the
backend reconnects with exponential backoff.  On reconnection it sends ``stopj`` first if
motion was in force when the link went, and accepts only commands computed from a state
measured on the new connection.

:class:`UrCb2Core` is the pure core (bytes and payloads in, payloads and script lines out;
time is an argument); :func:`run_cb2` is the shell (TCP, zenoh, signals, systemd).
"""


from __future__ import annotations

import argparse
import contextlib
import math
import sys
import time
from typing import Any

from common import realtime, sdnotify
from common.config import Config, ConfigError
from common.process import StopFlag
from robot_iface import ur_modes, ur_rt, ur_script
from robot_iface.command_guard import CommandGuard
from robot_iface.ur_base import (
    SOURCE,
    Action,
    Backoff,
    RobotBus,
    Tick,
    UrCoreBase,
    UrLink,
    UrSettings,
    _log,
    add_ur_arguments,
    settings_from,
)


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
        self._stall_stopped = False
        newest = pkts[-1].time
        for p in pkts:
            # every packet's modes count: a stop seen only in a backlog still latches
            self.on_modes(ur_modes.evaluate(p.version, p.get("robot_mode"),
                                            p.get("safety_mode")), t)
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

    def on_idle(self, t: float) -> list[str]:  # type: ignore[override]
        """Lines to send when no packet came by ``t``: stopj if the stream stalled."""
        return [self._line(a) for a in super().on_idle(t)]

    def on_expire(self, t: float) -> list[str]:  # type: ignore[override]
        """Lines to send on the still-open link before it is closed for a stall."""
        return [self._line(a) for a in super().on_expire(t)]

    def on_shutdown(self, t: float) -> list[str]:
        """Lines to send before closing: ``stopj`` if motion may be in force."""
        return [self._line(a) for a in self._shutdown()]

    def status(self, t: float, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        msg = super().status(t, extra)
        msg["stream"] = self.parser.stats.as_dict()
        msg.update(packet_measurements(self.last_packet))
        return msg


# Fields of the newest packet published in robot/status (where its layout has them):
# the realtime interface has joint currents and target moments, no measured torques.
STATUS_FIELDS = ("qd", "i_actual", "i_target", "m_target", "i_control",
                 "tcp_speed_actual", "tcp_force", "motor_temperatures", "speed_scaling",
                 "joint_modes")


def _clean(v: object) -> object:
    """A packet value as JSON: tuples as lists, non-finite numbers as null."""
    if isinstance(v, tuple):
        return [_clean(x) for x in v]
    return v if isinstance(v, float) and math.isfinite(v) else None


def packet_measurements(p: ur_rt.RTPacket | None) -> dict[str, Any]:
    """robot/status fields from a packet: ``tcp_speed_m_s`` (norm of the TCP's linear
    speed), and the :data:`STATUS_FIELDS` it has (null where it has not)."""
    out: dict[str, Any] = {name: None for name in STATUS_FIELDS}
    out["tcp_speed_m_s"] = None
    if p is None:
        return out
    for name in STATUS_FIELDS:
        src = "qd_actual" if name == "qd" else name
        if src in p.values:
            out[name] = _clean(p.values[src])
    lin = out["tcp_speed_actual"]
    if lin is not None and all(x is not None for x in lin[:3]):
        out["tcp_speed_m_s"] = math.sqrt(sum(x * x for x in lin[:3]))
    return out


# ---------------------------------------------------------------------------
# Shell: arguments, TCP link, main loop


def run_cb2(cfg: Config, args: argparse.Namespace) -> int:
    """Run the ur-cb2 backend until SIGTERM/SIGINT; returns the exit status."""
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
        rt = realtime.make_this_thread_realtime("robot loop")  # after zenoh's threads
        if rt:
            _log(rt)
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
                        wait = 0.02
                        due = core.stall_due()
                        if due is not None:  # wake up in time for a stall stop
                            wait = min(wait, max(0.001, due - time.time()))
                        readable = link.wait_readable(wait)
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
                        lines = core.on_idle(time.time())  # no valid packet for a while?
                        if lines:
                            link.send(lines)
                            _log("realtime stream stalled with the link up: sent stopj")
                        if core.expired(time.time()):
                            with contextlib.suppress(OSError):
                                link.send(core.on_expire(time.time()))
                            bad = core.parser.stats.last_bad_header
                            hint = (f"; last length header {bad}, known lengths "
                                    f"{sorted(ur_rt.BY_LENGTH)} or longer ones with "
                                    "--ur-version auto (docs/ur.md); a CB3 3.3+ or "
                                    "e-Series controller can use --backend ur-rtde"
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
    from common.process import add_config_args, load_config

    p = argparse.ArgumentParser(
        prog="python -m robot_iface.ur_cb2",
        description="Drive a UR CB2/CB3 controller from proxgate/<robot>/cmd/joint_velocity "
        "and publish its state on proxgate/<robot>/state/joints (see docs/ur.md).")
    add_config_args(p)
    add_ur_arguments(p)
    args = p.parse_args(argv)
    try:
        return run_cb2(load_config(args), args)
    except ConfigError as e:
        print(f"proxgate robot (ur-cb2): config error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
