"""``proxgate robot --backend ur-rtde``: CB3 3.3+ and e-Series arms through ur_rtde.

OPTIONAL and UNTESTED against a robot or URSim: it needs the ur_rtde library
(``pip install ur-rtde``), which is not a proxgate dependency and is not installed in
proxgate's development environment.  The logic it shares with ``ur-cb2`` (command guard,
connection epoch, stream/stop rule, payloads) is :class:`robot_iface.ur_base.UrCoreBase`
and is tested there; :class:`UrRtdeCore` is tested in lock-step; the calls into ur_rtde
(``RTDEReceiveInterface.getActualQ/getActualQd/getTimestamp/getRobotMode/getSafetyMode``,
``RTDEControlInterface.speedJ/speedStop/setWatchdog/kickWatchdog/initPeriod/waitPeriod``)
are not.

Per period (``--ur-rtde-hz``, default the controller's rate): read q, qd; publish
``state/joints`` (``source: "ur-rtde"``); ``speedJ(qd, a, period)`` while the guard is
active, one ``speedStop(a)`` when it stops; kick ur_rtde's watchdog, which makes the
robot's control script stop the arm by itself if this process stops kicking for longer
than ``--speedj-t``.  A lost connection: no state published, reconnect with backoff.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import time
from collections.abc import Sequence
from typing import Any

from common import realtime, sdnotify
from common.config import Config
from common.process import StopFlag
from robot_iface import ur_modes
from robot_iface.command_guard import CommandGuard
from robot_iface.ur_base import (
    Action,
    Backoff,
    RobotBus,
    UrCoreBase,
    UrSettings,
    _log,
    settings_from,
)

SOURCE = "ur-rtde"
INSTALL_HINT = ("the ur-rtde backend needs the ur_rtde library, which proxgate does not "
                "install: `pip install ur-rtde` (CB3 3.3+ or e-Series only; for CB2 use "
                "--backend ur-cb2)")


class UrRtdeCore(UrCoreBase):
    """ur-rtde logic without the library: joint samples in, state payloads and actions
    (``("speedj", qd)`` / ``("stopj", ())``) out."""

    def __init__(self, guard: CommandGuard, settings: UrSettings, source: str = SOURCE):
        super().__init__(guard, settings, source)
        self.counts["malformed_samples"] = 0
        self.counts["stale_samples"] = 0
        self._t_robot: float | None = None
        self.measurements: dict[str, Any] = {"qd": None, "tcp_speed_actual": None,
                                             "i_actual": None, "tcp_speed_m_s": None}

    def on_connect(self, t: float) -> list[Action]:
        self._t_robot = None
        return self._connect(t)

    def on_sample(self, q: Sequence[float], qd: Sequence[float], t_robot: float, t: float,
                  robot_mode: object = None, safety_mode: object = None,
                  tcp_speed: Sequence[float] | None = None,
                  currents: Sequence[float] | None = None,
                  ) -> tuple[dict[str, Any] | None, Action | None]:
        """One joint sample read at ``t``: the state to publish and the action to take.

        ``robot_mode``/``safety_mode``: ``getRobotMode()``/``getSafetyMode()`` (CB3
        codes); missing ones do not allow motion (:mod:`robot_iface.ur_modes`)."""
        if not self.connected:
            return None, None
        try:
            qt = tuple(float(x) for x in q)
            qdt = tuple(float(x) for x in qd)
            tr = float(t_robot)
        except (TypeError, ValueError):
            qt = qdt = ()
            tr = math.nan
        if (len(qt) != 6 or len(qdt) != 6 or not math.isfinite(tr)
                or not all(math.isfinite(x) for x in qt + qdt)):
            self.counts["malformed_samples"] += 1
            return None, None
        if self._t_robot is not None and tr <= self._t_robot:
            # the receive interface has nothing new: not a fresh state (the link
            # expires after the state timeout if this goes on)
            self.counts["stale_samples"] += 1
            return None, None
        self._t_robot = tr
        self.counts["packets"] += 1
        self.measurements = {"qd": list(qdt), "tcp_speed_actual": _finite_list(tcp_speed, 6),
                             "i_actual": _finite_list(currents, 6)}
        lin = self.measurements["tcp_speed_actual"]
        self.measurements["tcp_speed_m_s"] = (None if lin is None else
                                              math.sqrt(sum(x * x for x in lin[:3])))
        self.on_modes(ur_modes.evaluate("rtde", robot_mode, safety_mode), t)
        return self._state(qt, qdt, tr, "rtde", t, t), self._decide(t)

    def on_shutdown(self, t: float) -> list[Action]:
        return self._shutdown()

    def status(self, t: float, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        msg = super().status(t, extra)
        msg.update(self.measurements)
        return msg


def _finite_list(x: Sequence[float] | None, n: int) -> list[float] | None:
    try:
        v = [float(a) for a in x]  # type: ignore[union-attr]
    except (TypeError, ValueError):
        return None
    return v if len(v) == n and all(math.isfinite(a) for a in v) else None


def _import_rtde() -> tuple[Any, Any] | None:
    try:
        import rtde_control  # type: ignore[import-not-found]
        import rtde_receive  # type: ignore[import-not-found]
    except ImportError:
        return None
    return rtde_control, rtde_receive


def run_rtde(cfg: Config, args: argparse.Namespace) -> int:
    """Run the ur-rtde backend until SIGTERM/SIGINT (exit 2 if ur_rtde is missing)."""
    core_s, link_s = settings_from(cfg, args)
    hz = getattr(args, "ur_rtde_hz", None) or cfg.controller.rate_hz
    if not (math.isfinite(hz) and 10.0 <= hz <= 500.0):
        from common.config import ConfigError

        raise ConfigError("command line", "--ur-rtde-hz", "a frequency in [10, 500] Hz", hz)
    mods = _import_rtde()
    if mods is None:
        _log(INSTALL_HINT, SOURCE)
        return 2
    rtde_control, rtde_receive = mods
    period = 1.0 / hz
    core = UrRtdeCore(CommandGuard.from_config(cfg), core_s)
    backoff = Backoff(maximum=link_s.backoff_max_s)
    stop = StopFlag().install()
    host = link_s.host
    extra = {"host": host, "rtde_hz": hz, "untested": True}
    ctl: Any = None
    rcv: Any = None
    next_connect = 0.0

    def close() -> None:
        nonlocal ctl, rcv
        for obj, meth in ((ctl, "stopScript"), (ctl, "disconnect"), (rcv, "disconnect")):
            if obj is not None:
                with contextlib.suppress(Exception):
                    getattr(obj, meth)()
        ctl = rcv = None

    def act(actions: list[Action]) -> None:
        for kind, qd in actions:
            if kind == "speedj":
                ctl.speedJ(list(qd), core_s.accel, period)
            else:
                ctl.speedStop(core_s.stop_accel)

    with RobotBus(cfg) as rb:
        _log(f"controller {host} via ur_rtde at {hz:g} Hz (UNTESTED backend)", SOURCE)
        rt = realtime.make_this_thread_realtime("robot loop")
        if rt:
            _log(rt, SOURCE)
        sdnotify.ready(f"connecting to {host}")
        try:
            while not stop.is_set():
                if ctl is None:
                    if time.time() < next_connect:
                        rb.drain(core)
                        rb.housekeeping(core, extra)
                        stop.wait(min(0.02, max(0.0, next_connect - time.time())))
                        continue
                    try:
                        rcv = rtde_receive.RTDEReceiveInterface(host, hz)
                        ctl = rtde_control.RTDEControlInterface(host, hz)
                        ctl.setWatchdog(1.0 / core_s.speedj_t)
                        act(core.on_connect(time.time()))
                        backoff.reset()
                        _log(f"connected to {host}", SOURCE)
                    except Exception as e:  # ur_rtde raises RuntimeError and others
                        close()
                        delay = backoff.next()
                        next_connect = time.time() + delay
                        _log(f"cannot connect to {host}: {e}; retrying in {delay:.2f} s",
                             SOURCE)
                        continue
                try:
                    t_start = ctl.initPeriod()
                    if not (rcv.isConnected() and ctl.isConnected()):
                        raise ConnectionError("ur_rtde reports the connection lost")
                    q, qd, ts = rcv.getActualQ(), rcv.getActualQd(), rcv.getTimestamp()
                    modes = rcv.getRobotMode(), rcv.getSafetyMode()
                    meas = rcv.getActualTCPSpeed(), rcv.getActualCurrent()
                    now = time.time()
                    rb.drain(core)
                    state, action = core.on_sample(q, qd, ts, now, *modes, *meas)
                    if state is not None:
                        rb.publish_states([state])
                    if action is not None:
                        act([action])
                    act(core.on_idle(now))  # samples stopped coming: speedStop
                    if core.expired(now):
                        raise TimeoutError(f"no fresh sample for {core_s.state_timeout_s:g} s")
                    ctl.kickWatchdog()
                    rb.housekeeping(core, extra)
                    ctl.waitPeriod(t_start)
                except Exception as e:
                    with contextlib.suppress(Exception):  # a link still up gets its stop
                        act(core.on_expire(time.time()))
                    core.on_disconnect(time.time(), str(e) or type(e).__name__)
                    close()
                    delay = backoff.next()
                    next_connect = time.time() + delay
                    _log(f"connection lost ({e}); no joint state published; reconnecting "
                         f"in {delay:.2f} s", SOURCE)
        finally:
            sdnotify.stopping()
            if ctl is not None:
                with contextlib.suppress(Exception):
                    act(core.on_shutdown(time.time()))
            close()
            with contextlib.suppress(Exception):
                rb.housekeeping(core, extra, force=True)
    return 0
