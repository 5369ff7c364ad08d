"""Faults a simulated board can be told to show (CLI ``--fault`` and the timeline's list).

While active:

- ``silent``: sends nothing at all (transceiver off); the firmware keeps running, so its
  counters have moved on when it comes back.
- ``freeze-counter``: data frames keep the alive counter of the moment the fault began
  (CRC valid).
- ``bad-crc``: data frames carry a wrong CRC byte.
- ``bad-dlc``: data frames are sent 7 bytes long.
- ``babble``: besides its normal frames, re-sends its latest data frame at ``BABBLE_HZ``
  (a stuck transmit loop: same bytes, same counter).
- ``sensor-error``: raises a sensor error flag (default ``cap_watchdog``) in every data
  frame; heartbeat state ``fault``.
- ``reboot``: at ``at_s``, silent for ``REBOOT_SILENT_S``, then boots (heartbeat
  ``boot``; counters, mode, rate and error count reset), then ``operational``;
  ``duration_s`` is ignored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.config import ConfigError
from protocol import codec

FAULT_KINDS = ("silent", "freeze-counter", "bad-crc", "bad-dlc", "babble", "sensor-error",
               "reboot")
BABBLE_HZ = 2000.0
REBOOT_SILENT_S = 0.5
DEFAULT_SENSOR_FLAG = "cap_watchdog"


@dataclass(frozen=True)
class Fault:
    board: int
    kind: str
    at_s: float
    duration_s: float | None = None  # None: until the end of the run
    flag: str = DEFAULT_SENSOR_FLAG  # sensor-error only

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind: expected one of {list(FAULT_KINDS)}, got {self.kind!r}")
        if not math.isfinite(self.at_s) or self.at_s < 0:
            raise ValueError(f"fault at_s: expected a time >= 0, got {self.at_s!r}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s)
                                                and self.duration_s > 0):
            raise ValueError(f"fault duration_s: expected > 0, got {self.duration_s!r}")
        if self.flag not in codec.FLAG_BITS:
            raise ValueError(f"fault flag: expected one of {list(codec.FLAG_BITS)}, "
                             f"got {self.flag!r}")

    @property
    def end_s(self) -> float:
        if self.kind == "reboot":
            return self.at_s + REBOOT_SILENT_S
        return math.inf if self.duration_s is None else self.at_s + self.duration_s


def parse_fault_spec(spec: str) -> Fault:
    """``BOARD:KIND:AT_S[:DURATION_S]`` (the ``--fault`` option) -> Fault."""
    expected = ("BOARD:KIND:AT_S[:DURATION_S] with KIND one of " + ", ".join(FAULT_KINDS)
                + ", such as 5:silent:2.0:3.0")
    parts = spec.split(":")
    if len(parts) not in (3, 4):
        raise ConfigError("--fault", "fault", expected, spec)
    try:
        board = int(parts[0])
        at_s = float(parts[2])
        dur = float(parts[3]) if len(parts) == 4 and parts[3] != "" else None
    except ValueError:
        raise ConfigError("--fault", "fault", expected, spec) from None
    if not codec.BOARD_MIN <= board <= codec.BOARD_MAX:
        raise ConfigError("--fault", "fault.board", "a board id 1..15", spec)
    try:
        return Fault(board, parts[1], at_s, dur)
    except ValueError as e:
        raise ConfigError("--fault", "fault", str(e), spec) from None
