"""UR robot mode and safety mode: the codes per controller generation and the one
allowlist that lets proxgate stream motion (pure).

The realtime packet carries the modes as doubles (:mod:`robot_iface.ur_rt`):

* CB2 (software 1.x): ``robot_mode`` (1.7+) is the only state; its protective stop is
  ``SECURITY_STOPPED`` (4), the emergency stop ``EMERGENCY_STOPPED`` (5), the safeguard
  stop 10.  There is no ``safety_mode`` field.  Codes: ur_modern_driver
  ``robot_state.h``, ``robot_state_type_v18``.
* CB3 and e-Series (3.x, 5.x): ``robot_mode`` says whether the arm is powered and its
  brakes released (``RUNNING`` = 7), ``safety_mode`` whether the safety system lets it
  move.  Codes: ``robot_state_type_v30`` (ur_modern_driver) and ``urcl::RobotMode`` /
  ``urcl::SafetyMode`` (Universal_Robots_Client_Library ``ur/datatypes.h``).

Motion is allowed only in an allowlisted state (anything else, an unknown code or a
missing field included, stops the stream):

* CB2: ``robot_mode`` RUNNING (0), as ur_modern_driver requires before it streams;
* CB3/e-Series: ``robot_mode`` RUNNING (7) and ``safety_mode`` NORMAL (1) or REDUCED (2).
  That is the UR client library's ``safetyModeAllowsExecution`` without RECOVERY (the
  arm is outside a safety limit and only the pendant may jog it back) and without
  UNDEFINED (that library's placeholder until the primary interface reports a mode; the
  realtime packet carries the mode in every packet).  REDUCED is the normal mode with the
  robot's own tighter limits in force (a safety plane or input), which docs/ur.md asks for
  at commissioning.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

CB2_ROBOT_MODES: Mapping[int, str] = MappingProxyType({
    0: "running", 1: "freedrive", 2: "ready", 3: "initializing",
    4: "security_stopped", 5: "emergency_stopped", 6: "fatal_error", 7: "no_power",
    8: "not_connected", 9: "shutdown", 10: "safeguard_stop",
})
CB3_ROBOT_MODES: Mapping[int, str] = MappingProxyType({
    -1: "no_controller", 0: "disconnected", 1: "confirm_safety", 2: "booting",
    3: "power_off", 4: "power_on", 5: "idle", 6: "backdrive", 7: "running",
    8: "updating_firmware",
})
SAFETY_MODES: Mapping[int, str] = MappingProxyType({
    1: "normal", 2: "reduced", 3: "protective_stop", 4: "recovery", 5: "safeguard_stop",
    6: "system_emergency_stop", 7: "robot_emergency_stop", 8: "violation", 9: "fault",
    10: "validate_joint_id", 11: "undefined", 12: "automatic_mode_safeguard_stop",
    13: "system_three_position_enabling_stop", 14: "tp_three_position_enabling_stop",
    15: "immi_emergency_stop", 16: "immi_safeguard_stop",
})

# The allowlist, per generation: (robot modes, safety modes or None if the packet has none)
ALLOWED: Mapping[str, tuple[frozenset[int], frozenset[int] | None]] = MappingProxyType({
    "cb2": (frozenset({0}), None),
    "cb3": (frozenset({7}), frozenset({1, 2})),
})


def generation(version: str) -> str:
    """``"cb2"`` for a 1.x layout, ``"cb3"`` for 3.x and later (e-Series included)."""
    return "cb2" if version.startswith("1.") else "cb3"


@dataclass(frozen=True)
class RobotModes:
    """The modes of one packet and what they allow."""

    generation: str
    robot_mode: int | None
    safety_mode: int | None
    allowed: bool
    reason: str  # "" when allowed, else why not (names and codes)

    @property
    def robot_mode_name(self) -> str | None:
        table = CB2_ROBOT_MODES if self.generation == "cb2" else CB3_ROBOT_MODES
        return None if self.robot_mode is None else table.get(self.robot_mode, "unknown")

    @property
    def safety_mode_name(self) -> str | None:
        if self.safety_mode is None:
            return None
        return SAFETY_MODES.get(self.safety_mode, "unknown")

    def as_dict(self) -> dict[str, object]:
        return {"robot_mode": self.robot_mode, "robot_mode_name": self.robot_mode_name,
                "safety_mode": self.safety_mode, "safety_mode_name": self.safety_mode_name,
                "allowed": self.allowed, "reason": self.reason}


def _code(x: object) -> int | None:
    """A mode field's double as an int code; None if absent, not finite or fractional."""
    if not isinstance(x, (int, float)) or isinstance(x, bool):
        return None
    if not math.isfinite(x) or x != int(x):
        return None
    return int(x)


def evaluate(version: str, robot_mode: object, safety_mode: object = None) -> RobotModes:
    """The modes of a packet of layout ``version`` and whether they allow motion."""
    gen = generation(version)
    robots, safeties = ALLOWED[gen]
    rm = _code(robot_mode)
    sm = _code(safety_mode) if safeties is not None else None
    probs = []
    if rm is None:
        probs.append("robot mode missing or invalid"
                     + (f" ({robot_mode!r})" if robot_mode is not None else ""))
    elif rm not in robots:
        table = CB2_ROBOT_MODES if gen == "cb2" else CB3_ROBOT_MODES
        probs.append(f"robot mode {table.get(rm, 'unknown')} ({rm})")
    if safeties is not None:
        if sm is None:
            probs.append("safety mode missing or invalid"
                         + (f" ({safety_mode!r})" if safety_mode is not None else ""))
        elif sm not in safeties:
            probs.append(f"safety mode {SAFETY_MODES.get(sm, 'unknown')} ({sm})")
    return RobotModes(gen, rm, sm, not probs, "; ".join(probs))


def expected(gen: str) -> str:
    """The allowlist of a generation in words (for logs and refusals)."""
    robots, safeties = ALLOWED[gen]
    table = CB2_ROBOT_MODES if gen == "cb2" else CB3_ROBOT_MODES
    s = "robot mode " + " or ".join(f"{table[c]} ({c})" for c in sorted(robots))
    if safeties is not None:
        s += " and safety mode " + " or ".join(f"{SAFETY_MODES[c]} ({c})"
                                                for c in sorted(safeties))
    return s
