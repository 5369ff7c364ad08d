"""zenoh key expressions and payload envelope: a public interface (docs/topics.md).

Every payload is a JSON object with at least ``v`` (schema version of that topic),
``seq`` (per-publisher sequence number) and ``t_pub`` (publish time, seconds since the
epoch on the publisher's clock, or simulated seconds in lock-step runs).
"""

from __future__ import annotations

import json
import math
from typing import Any

SCHEMA_VERSION = 1
_DECODER = json.JSONDecoder()
PREFIX = "proxgate"


def key(robot: str, *parts: object) -> str:
    """``key("ur10", "proximity", 3)`` -> ``proxgate/ur10/proximity/3``."""
    return "/".join([PREFIX, robot, *(str(p) for p in parts)])


def proximity(robot: str, board: int | str = "*") -> str:
    return key(robot, "proximity", board)


def health(robot: str, board: int | str = "*") -> str:
    return key(robot, "health", board)


def gateway_stats(robot: str) -> str:
    return key(robot, "gateway", "stats")


def gateway_command(robot: str, board: int | str = "*") -> str:
    """Requests to the gateway to send a command frame to a board (re-baseline, ...)."""
    return key(robot, "gateway", "command", board)


def joint_state(robot: str) -> str:
    return key(robot, "state", "joints")


def joint_velocity_cmd(robot: str) -> str:
    return key(robot, "cmd", "joint_velocity")


def controller_status(robot: str) -> str:
    return key(robot, "controller", "status")


def robot_status(robot: str) -> str:
    return key(robot, "robot", "status")


def robot_rearm(robot: str) -> str:
    """Operator requests to re-arm the robot interface after a robot safety stop."""
    return key(robot, "robot", "rearm")


def world_truth(robot: str) -> str:
    """Ground truth per sensor from the simulated world, consumed by firmware-sim."""
    return key(robot, "world", "truth")


def contacts(robot: str) -> str:
    return key(robot, "world", "contacts")


def world_clearance(robot: str) -> str:
    """True clearance of each obstacle to the arm, every tick (pybullet backend)."""
    return key(robot, "world", "clearance")


def world_obstacles(robot: str) -> str:
    """The simulated world's obstacles (shape, pose), for viewers (pybullet backend)."""
    return key(robot, "world", "obstacles")


def task_goal(robot: str) -> str:
    """Goal requests to the controller (docs/topics.md, task interface)."""
    return key(robot, "task", "goal")


def task_cancel(robot: str) -> str:
    return key(robot, "task", "cancel")


def task_ack(robot: str) -> str:
    """The controller's answer to each goal and cancel request."""
    return key(robot, "task", "ack")


def task_status(robot: str) -> str:
    return key(robot, "task", "status")


def task_reference(robot: str) -> str:
    """A streamed joint-velocity reference from an external program."""
    return key(robot, "task", "reference")


def alive(robot: str, process: str = "*") -> str:
    """Liveliness token of each running proxgate process."""
    return key(robot, "alive", process)


class PayloadError(ValueError):
    """A message on a proxgate key is malformed (bad JSON, wrong version, missing field)."""


def dumps(msg: dict[str, Any]) -> bytes:
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


def _parse(raw: bytes | bytearray | memoryview | str) -> Any:
    if type(raw) is bytes and raw[:1] == b"{" and raw[-1:] == b"}" and raw[1:2] != b"\0":
        # what json.loads does with such bytes (its encoding guess is utf-8 for them),
        # without the guess and the whitespace scans around an object that has none
        text = raw.decode("utf-8", "surrogatepass")
        obj, end = _DECODER.raw_decode(text)
        if end == len(text):
            return obj
    return json.loads(bytes(raw) if not isinstance(raw, str) else raw)


def loads(raw: bytes | bytearray | memoryview | str, version: int = SCHEMA_VERSION,
          required: tuple[str, ...] = ()) -> dict[str, Any]:
    """Parse and check a payload; raise ``PayloadError`` with the reason if malformed."""
    try:
        msg = _parse(raw)
    except (ValueError, UnicodeDecodeError) as e:
        raise PayloadError(f"not JSON: {e}") from None
    if not isinstance(msg, dict):
        raise PayloadError("not a JSON object")
    if msg.get("v") != version:
        raise PayloadError(f"schema version {msg.get('v')!r}, expected {version}")
    for f in required:
        if f not in msg:
            raise PayloadError(f"missing field {f!r}")
    return msg


def finite_vector(msg: dict[str, Any], field: str, n: int) -> list[float]:
    """Field ``field`` as a list of ``n`` finite floats, else ``PayloadError``."""
    x = msg.get(field)
    if not isinstance(x, list) or len(x) != n:
        raise PayloadError(f"{field}: expected a list of {n} numbers")
    out = []
    for v in x:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise PayloadError(f"{field}: expected finite numbers, got {v!r}")
        out.append(float(v))
    return out
