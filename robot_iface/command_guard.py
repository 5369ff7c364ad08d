"""Joint-velocity command validation and watchdog (pure; shared by every robot backend).

The robot side of ``proxgate/<robot>/cmd/joint_velocity`` (docs/topics.md).  A backend
calls ``accept(payload, t)`` for every message that arrives and ``output(t)`` once per
control tick for the velocity to apply.  ``t`` is the robot's own clock (wall seconds in a
real-time shell, simulated seconds in lock-step); nothing here reads a clock.

Checks, each counted under its reason in ``stats["rejected"]``:

- ``malformed``: not JSON / not an object / a required field missing or of the wrong type;
- ``version``: ``v`` is not 1;
- ``shape``: ``qd`` is not a list of 6 numbers;
- ``non_finite``: a NaN or infinite value in ``qd``;
- ``mode``: ``mode`` is not ``run``, ``stopping`` or ``stopped``;
- ``over_limit``: a joint speed above ``reject_ratio`` times its limit (a broken sender);
- ``out_of_order``: ``seq`` not greater than the last accepted one (a repeat or a late
  message).  Once the watchdog has fired, a lower ``seq`` with a newer ``t_state`` than the
  last command in force is taken as a restarted controller (counted in ``seq_resets``);
- ``future``: ``t_state`` later than ``t`` plus one tick: not a state this robot published;
- ``stale``: ``t_state`` (the ``t_meas`` of the joint state the command was computed from,
  on this robot's clock) older than ``max_state_age_s``: the command answers an old arm
  state, so following it would be motion on old data.

The checks run in this order (what the message is, then whether it is current); a
message failing several is counted once, under the first.

A command with a joint above its limit but within ``reject_ratio`` is scaled down as a
whole so that every joint is within its limit (the direction of motion is kept; counted
in ``clamped``).

Watchdog: while valid commands arrive, ``output`` is the last one.  When none has come for
``timeout_ticks`` ticks, the output decelerates to zero with at most ``accel_max`` per
joint (all joints scaled together, so the arm stops along its path) and then stays zero
until a new valid command arrives.  A ``stopping`` command is obeyed as sent (it is the
controller's own ramp); a ``stopped`` command ramps the output to zero the same way.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from common import topics

# UR10 joint speed limits [rad/s] (example-robot-data ur10_robot.urdf, UR10 data sheet).
UR10_QD_MAX = (2.16, 2.16, 3.15, 3.2, 3.2, 3.2)
MODES = ("run", "stopping", "stopped")
REJECT_REASONS = ("malformed", "version", "shape", "non_finite", "mode", "over_limit",
                  "out_of_order", "future", "stale")
# Watchdog states reported in robot/status.
WAITING, ACTIVE, DECELERATING, STOPPED = "waiting", "active", "decelerating", "stopped"


class CommandGuard:
    """Validate velocity commands and stop the arm when they stop coming.

    ``qd_max``: per-joint speed limits [rad/s]; ``dt``: control tick [s];
    ``timeout_ticks``: ticks without a valid command before the watchdog decelerates;
    ``accel_max``: per-joint deceleration used by the watchdog [rad/s^2];
    ``max_state_age_s``: oldest ``t_state`` accepted (default ``timeout_ticks * dt``);
    ``reject_ratio``: commands above this multiple of a limit are rejected, not clamped.
    """

    def __init__(self, qd_max: Sequence[float], dt: float, timeout_ticks: int = 3,
                 accel_max: Sequence[float] | float = 8.0,
                 max_state_age_s: float | None = None, reject_ratio: float = 1.5):
        self.qd_max = np.asarray(qd_max, dtype=float).reshape(-1)
        self.n = self.qd_max.size
        if self.n == 0 or not np.all(self.qd_max > 0) or not np.all(np.isfinite(self.qd_max)):
            raise ValueError(f"qd_max must be positive finite limits, got {qd_max!r}")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        if int(timeout_ticks) < 1:
            raise ValueError(f"timeout_ticks must be >= 1, got {timeout_ticks!r}")
        acc = np.broadcast_to(np.asarray(accel_max, dtype=float), (self.n,)).copy()
        if not np.all(acc > 0) or not np.all(np.isfinite(acc)):
            raise ValueError(f"accel_max must be positive, got {accel_max!r}")
        if reject_ratio < 1.0:
            raise ValueError(f"reject_ratio must be >= 1, got {reject_ratio!r}")
        self.dt = float(dt)
        self.timeout_ticks = int(timeout_ticks)
        self.accel_max = acc
        self.max_state_age_s = (self.timeout_ticks * self.dt if max_state_age_s is None
                                else float(max_state_age_s))
        self.reject_ratio = float(reject_ratio)

        self._cmd = np.zeros(self.n)  # last valid command (after clamping)
        self._mode = "stopped"
        self._out = np.zeros(self.n)  # last output
        self._t_out: float | None = None
        self._t_valid: float | None = None  # robot time of the last valid command
        self._last_seq: int | None = None
        self._last_t_state = -math.inf
        self._state = WAITING
        self._accepted = 0
        self._clamped = 0
        self._rejected = dict.fromkeys(REJECT_REASONS, 0)
        self._timeouts = 0
        self._seq_resets = 0
        self._last_reject: str | None = None

    @classmethod
    def from_config(cls, cfg: Any, qd_max: Sequence[float] = UR10_QD_MAX) -> CommandGuard:
        """The guard for a ``common.config.Config``: tick from ``controller.rate_hz``,
        timeout from ``robot_iface.command_timeout_ticks``, deceleration from
        ``controller.max_joint_acceleration_rad_s2``."""
        return cls(qd_max, 1.0 / cfg.controller.rate_hz,
                   cfg.robot_iface.command_timeout_ticks,
                   cfg.controller.max_joint_acceleration_rad_s2)

    # -- input -------------------------------------------------------------------------

    def _reject(self, reason: str) -> bool:
        self._rejected[reason] += 1
        self._last_reject = reason
        return False

    def accept(self, payload: dict[str, Any] | bytes | bytearray | memoryview | str,
               t: float) -> bool:
        """Check one command received at robot time ``t``; True if it is now in force.

        ``payload`` is the decoded JSON object, or the raw message bytes (decoded here so
        that unparsable messages are counted in the same place).
        """
        if not isinstance(payload, dict):
            try:
                payload = topics.loads(payload, version=topics.SCHEMA_VERSION)
            except topics.PayloadError as e:
                return self._reject("version" if str(e).startswith("schema version")
                                    else "malformed")
        if payload.get("v") != topics.SCHEMA_VERSION:
            return self._reject("version")
        seq = payload.get("seq")
        t_state = payload.get("t_state")
        if (isinstance(seq, bool) or not isinstance(seq, int)
                or isinstance(t_state, bool) or not isinstance(t_state, (int, float))
                or not math.isfinite(t_state)):
            return self._reject("malformed")
        qd_raw = payload.get("qd")
        if not isinstance(qd_raw, list) or len(qd_raw) != self.n:
            return self._reject("shape")
        if any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in qd_raw):
            return self._reject("shape")
        qd = np.array(qd_raw, dtype=float)
        if not np.all(np.isfinite(qd)):
            return self._reject("non_finite")
        mode = payload.get("mode")
        if mode not in MODES:
            return self._reject("mode")
        ratio = float(np.max(np.abs(qd) / self.qd_max))
        if ratio > self.reject_ratio:
            return self._reject("over_limit")
        reset = False
        if self._last_seq is not None and seq <= self._last_seq:
            # A restarted controller (seq from 0 again) is taken only once the watchdog
            # has fired and only with a newer arm state than the last command in force,
            # which a delayed old message cannot have.
            if not (self.timed_out(t) and t_state > self._last_t_state):
                return self._reject("out_of_order")
            reset = True
        if t_state > t + self.dt:
            return self._reject("future")
        if t - t_state > self.max_state_age_s:
            return self._reject("stale")
        if ratio > 1.0:
            qd = qd / ratio
            self._clamped += 1
        if reset:
            self._seq_resets += 1
        self._last_seq = seq
        self._last_t_state = float(t_state)
        self._cmd = qd
        self._mode = mode
        self._t_valid = float(t)
        self._accepted += 1
        return True

    # -- output ------------------------------------------------------------------------

    def timed_out(self, t: float) -> bool:
        """True when no valid command has come for ``timeout_ticks`` ticks at time ``t``.

        Half a tick of slack absorbs jitter in when commands arrive within a tick.
        """
        if self._t_valid is None:
            return True
        return t - self._t_valid > (self.timeout_ticks - 0.5) * self.dt

    def _ramp_down(self, t: float) -> np.ndarray:
        """One deceleration step from the last output, all joints scaled together."""
        step = self.dt if self._t_out is None else max(0.0, t - self._t_out)
        if step == 0.0:
            return self._out.copy()
        ticks_left = float(np.max(np.abs(self._out) / (self.accel_max * step)))
        if ticks_left <= 1.0:
            return np.zeros(self.n)
        return self._out * (1.0 - 1.0 / ticks_left)

    def output(self, t: float) -> np.ndarray:
        """The joint velocity to apply at robot time ``t`` (call once per tick)."""
        if self._t_valid is None:
            out = np.zeros(self.n)
            self._state = WAITING
        elif self.timed_out(t) or self._mode == "stopped":
            if self._state == ACTIVE and self._mode != "stopped":
                self._timeouts += 1
            out = self._ramp_down(t)
            self._state = STOPPED if not np.any(out) else DECELERATING
        else:
            out = self._cmd.copy()
            self._state = ACTIVE
        self._out = out
        self._t_out = float(t)
        return out.copy()

    # -- reporting ---------------------------------------------------------------------

    @property
    def state(self) -> str:
        """``waiting`` (no command yet), ``active``, ``decelerating`` or ``stopped``."""
        return self._state

    @property
    def stats(self) -> dict[str, Any]:
        """Counts for robot/status: accepted, rejected per reason, clamped, timeouts; the
        seq and arrival time of the command in force."""
        return {
            "state": self._state,
            "accepted": self._accepted,
            "rejected": dict(self._rejected),
            "rejected_total": sum(self._rejected.values()),
            "clamped": self._clamped,
            "timeouts": self._timeouts,
            "seq_resets": self._seq_resets,
            "last_seq": self._last_seq,
            "last_mode": self._mode if self._t_valid is not None else None,
            "last_reject": self._last_reject,
            # robot time at which the command in force arrived (end-to-end latency, the
            # watchdog's reference)
            "t_last_valid": self._t_valid,
        }
