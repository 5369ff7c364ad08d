"""``proxgate robot-rearm``: let the UR backend stream motion again after a robot stop.

After a protective stop, an emergency stop or any robot/safety mode outside the
allowlist (:mod:`robot_iface.ur_modes`), the UR backend latches: it sends no motion until
this request, and accepts it only once the robot is back in an allowed mode (cleared on
the pendant).  The request goes to ``proxgate/<robot>/robot/rearm`` (docs/topics.md); the
answer comes back in ``robot/status`` (``safety.last_rearm`` with the request's ``id``).

Exit status: 0 armed, 1 refused or no answer within ``--timeout``, 2 config error.
Under the ACL, run it as user ``calibrate`` on the robot PC (loopback only).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
import uuid
from typing import Any

from common import topics
from common.config import ConfigError
from common.process import add_config_args, load_config

RESEND_S = 0.2  # the request is repeated (same id) until answered: zenoh may drop the first


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_args(p)
    p.add_argument("--timeout", metavar="S", type=float, default=3.0,
                   help="how long to wait for the robot interface's answer [3]")


def request(rid: str, t: float, seq: int = 0) -> dict[str, Any]:
    """The ``robot/rearm`` payload."""
    return {"v": topics.SCHEMA_VERSION, "seq": seq, "t_pub": t, "id": rid,
            "by": "proxgate robot-rearm"}


def run(args: argparse.Namespace) -> int:
    if not (args.timeout > 0 and args.timeout <= 60):
        raise ConfigError("command line", "--timeout", "a number of seconds in (0, 60]",
                          args.timeout)
    cfg = load_config(args)
    from common import bus

    rid = uuid.uuid4().hex[:16]
    answer: dict[str, Any] = {}
    got = threading.Event()

    def on_status(sample: Any) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
            last = (msg.get("safety") or {}).get("last_rearm") or {}
        except (ValueError, AttributeError):
            return
        if last.get("id") == rid and not got.is_set():
            answer.update(last)
            if last.get("ok"):
                got.set()

    with bus.open_session(cfg.zenoh) as session:
        sub = session.declare_subscriber(topics.robot_status(cfg.robot), on_status)
        pub = session.declare_publisher(topics.robot_rearm(cfg.robot))
        deadline = time.monotonic() + args.timeout
        seq = 0
        while time.monotonic() < deadline and not got.is_set():
            pub.put(topics.dumps(request(rid, time.time(), seq)))
            seq += 1
            got.wait(min(RESEND_S, max(0.0, deadline - time.monotonic())))
        sub.undeclare()
    if answer.get("ok"):
        print(f"proxgate robot-rearm: {answer.get('result')}", file=sys.stderr)
        return 0
    if answer:
        print(f"proxgate robot-rearm: {answer.get('result')}", file=sys.stderr)
    else:
        print(f"proxgate robot-rearm: no answer from the robot interface within "
              f"{args.timeout:g} s (is `proxgate robot` running with a UR backend?)",
              file=sys.stderr)
    return 1
