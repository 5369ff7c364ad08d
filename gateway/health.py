"""Per-board health state machine (pure; time is an argument).

States (docs/gateway.md, docs/topics.md ``health/<board>``), in order of precedence:

- ``lost``: the CAN link is down or the controller bus-off (reason ``link_down`` /
  ``bus_off``), or no heartbeat for ``heartbeat_timeout_s`` (counted from start-up, or
  from the link's return, until the first heartbeat, like a CANopen heartbeat consumer);
- ``fault``: the board reports state fault, a data frame carries sensor error flags
  (held for ``fault_window_s`` after the last one), ``fault_bad_frames`` bad frames of
  this board arrived within ``fault_window_s`` (the newest reason is reported), or the
  readings at start disagreed with the stored baseline (``baseline``);
- ``unknown``: no data frame yet, the board rebooted (a ``boot`` heartbeat after it had
  been operational, until it is operational again), or no verified baseline (none
  stored, or the first samples are still being compared with it);
- ``stale``: the last valid data frame is older than ``stale_periods`` data periods;
- ``ok``: otherwise.

``evaluate(t)`` recomputes the state and returns True when (state, reason) changed, so the
caller publishes at once.
"""

from __future__ import annotations

from collections import deque

UNKNOWN, OK, STALE, LOST, FAULT = "unknown", "ok", "stale", "lost", "fault"
STATES = (UNKNOWN, OK, STALE, LOST, FAULT)

R_NONE = ""
R_NO_DATA = "no_data"
R_NO_HEARTBEAT = "no_heartbeat"
R_BOARD_FAULT = "board_fault"
R_SENSOR_ERROR = "sensor_error"  # + ":" + flag names
R_BAD_FRAMES = "bad_frames"  # + ":" + newest reason
R_BABBLE = "babble"
R_REBOOT = "reboot"
R_BASELINE = "baseline"


class BoardHealth:
    __slots__ = ("board", "stale_s", "heartbeat_timeout_s", "fault_bad_frames",
                 "fault_window_s", "state", "reason", "since", "t_start", "t_last_data",
                 "t_last_heartbeat", "board_state", "fw_version", "temperature_c",
                 "board_errors", "baseline_ready", "baseline_mismatch", "link_down",
                 "rebooting",
                 "reboots", "bad_frames",
                 "_seen_operational", "_bad_times", "_bad_reason", "_sensor_error",
                 "_t_sensor_error")

    def __init__(self, board: int, t0: float, *, stale_s: float, heartbeat_timeout_s: float,
                 fault_bad_frames: int, fault_window_s: float):
        self.board = board
        self.stale_s = stale_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.fault_bad_frames = fault_bad_frames
        self.fault_window_s = fault_window_s
        self.state = UNKNOWN
        self.reason = R_NO_DATA
        self.since = t0
        self.t_start = t0
        self.t_last_data: float | None = None
        self.t_last_heartbeat: float | None = None
        self.board_state: str | None = None
        self.fw_version: str | None = None
        self.temperature_c: float | None = None
        self.board_errors: int | None = None
        self.baseline_ready = False
        self.baseline_mismatch = False
        self.link_down = ""  # "link_down" / "bus_off" while the CAN link is gone
        self.rebooting = False
        self.reboots = 0
        self.bad_frames = 0
        self._seen_operational = False
        self._bad_times: deque[float] = deque(maxlen=fault_bad_frames)
        self._bad_reason = ""
        self._sensor_error = ""
        self._t_sensor_error = float("-inf")

    # -- facts --------------------------------------------------------------------------

    def on_data(self, t: float, error_flags: list[str] | None = None) -> None:
        """A valid data frame received at ``t`` (its sensor error flags, if any)."""
        if self.t_last_data is None or t > self.t_last_data:
            self.t_last_data = t
        if error_flags:
            self._sensor_error = ",".join(error_flags)
            self._t_sensor_error = t

    def on_bad_frame(self, t: float, reason: str) -> None:
        """A frame of this board was dropped (crc, dlc, counter, rate, ...)."""
        self.bad_frames += 1
        self._bad_times.append(t)
        self._bad_reason = reason

    def on_status(self, t: float, state: str, fw_version: str | None = None,
                  temperature_c: float | None = None, error_count: int | None = None) -> None:
        """A heartbeat; a ``boot`` after ``operational`` is a reboot."""
        if self.t_last_heartbeat is None or t > self.t_last_heartbeat:
            self.t_last_heartbeat = t
        if state == "boot":
            if self._seen_operational and not self.rebooting:
                self.rebooting = True
                self.reboots += 1
        elif state == "operational":
            self._seen_operational = True
            self.rebooting = False
        self.board_state = state
        if fw_version is not None:
            self.fw_version = fw_version
        if temperature_c is not None:
            self.temperature_c = temperature_c
        if error_count is not None:
            self.board_errors = error_count

    # -- state --------------------------------------------------------------------------

    def _target(self, t: float) -> tuple[str, str]:
        if self.link_down:
            return LOST, self.link_down
        hb = self.t_last_heartbeat if self.t_last_heartbeat is not None else self.t_start
        if t - hb > self.heartbeat_timeout_s:
            return LOST, R_NO_HEARTBEAT
        if self.board_state == "fault":
            return FAULT, R_BOARD_FAULT
        if self._sensor_error and t - self._t_sensor_error <= self.fault_window_s:
            return FAULT, f"{R_SENSOR_ERROR}:{self._sensor_error}"
        bt = self._bad_times
        if len(bt) == self.fault_bad_frames and t - bt[0] <= self.fault_window_s:
            r = self._bad_reason
            return FAULT, (R_BABBLE if r == "rate" else f"{R_BAD_FRAMES}:{r}")
        if self.baseline_mismatch:
            return FAULT, R_BASELINE
        if self.rebooting:
            return UNKNOWN, R_REBOOT
        if self.t_last_data is None:
            return UNKNOWN, R_NO_DATA
        if t - self.t_last_data > self.stale_s:
            return STALE, R_NO_DATA
        if not self.baseline_ready:
            return UNKNOWN, R_BASELINE
        return OK, R_NONE

    def evaluate(self, t: float) -> bool:
        """Recompute the state at ``t``; True when state or reason changed."""
        state, reason = self._target(t)
        if state == self.state and reason == self.reason:
            return False
        if state != self.state:
            self.since = t
        self.state = state
        self.reason = reason
        return True

    def next_deadline(self) -> float:
        """Earliest time at which the state may change without a new frame."""
        cands = []
        hb = self.t_last_heartbeat if self.t_last_heartbeat is not None else self.t_start
        cands.append(hb + self.heartbeat_timeout_s)
        if self.t_last_data is not None:
            cands.append(self.t_last_data + self.stale_s)
        if self._sensor_error:
            cands.append(self._t_sensor_error + self.fault_window_s)
        if self._bad_times:
            cands.append(self._bad_times[0] + self.fault_window_s)
        return min(cands)
