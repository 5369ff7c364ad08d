#!/usr/bin/env python3
"""A pick-and-place cycle driven through ``proxgate.client`` (docs/client.md).

Against the simulated cell (a router of your own, then the stack on it):

    proxgate router --listen tcp/127.0.0.1:7447 &
    proxgate sim --realtime --router tcp/127.0.0.1:7447 \\
        --scenario examples/pick_and_place.yaml --duration 300 &
    python examples/pick_and_place.py --router tcp/127.0.0.1:7447 --cycles 2

Each move is one goal; the script prints its outcome (succeeded, aborted, stuck) with
the time it took and the statuses it went through (``slowed`` where the metal box on
the way made the controller hold back), and exits 1 at the first goal that does not
succeed.
"""

from __future__ import annotations

import argparse
import sys

from proxgate.client import Client, GoalRejected, NoAnswer

PICK = [-0.5, -1.4, 2.2, -2.371, -1.571, 0.0]
LIFT = [-0.5, -1.6, 1.9, -1.871, -1.571, 0.0]
OVER = [0.9, -1.6, 1.9, -1.871, -1.571, 0.0]
PLACE = [0.9, -1.4, 2.2, -2.371, -1.571, 0.0]

CYCLE = (
    ("lift", [LIFT], 0.3, 0.0),
    ("carry over", [OVER], 0.3, 0.0),
    ("place", [PLACE], 0.15, 0.3),           # slower down to the table, dwell to release
    ("back", [OVER, LIFT], 0.3, 0.0),         # two waypoints in one goal
    ("pick", [PICK], 0.15, 0.3),
)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--router", default="tcp/127.0.0.1:7447")
    p.add_argument("--robot", default="ur10")
    p.add_argument("--cycles", type=int, default=1)
    p.add_argument("--timeout", type=float, default=60.0, help="per move [s]")
    args = p.parse_args(argv)
    with Client(args.router, args.robot) as arm:
        try:
            arm.wait_ready(120.0)
        except NoAnswer as e:
            print(f"pick_and_place: {e}", file=sys.stderr)
            return 3
        for cycle in range(1, args.cycles + 1):
            for name, wps, speed, dwell in CYCLE:
                try:
                    out = arm.move(wps, speed=speed, dwell=dwell, timeout=args.timeout)
                except GoalRejected as e:
                    print(f"cycle {cycle} {name}: rejected: {e.reason}", flush=True)
                    return 1
                took = "" if out.elapsed_s is None else f" in {out.elapsed_s:.2f} s"
                print(f"cycle {cycle} {name}: {out.status}{took} "
                      f"({' > '.join(out.history)})"
                      + (f": {out.reason}" if out.reason else ""), flush=True)
                if not out.ok:
                    return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
