"""``proxgate goal`` and ``proxgate cancel``: send a goal to the controller, or cancel.

A thin command line over :mod:`proxgate.client` (docs/client.md).  Exit status of
``goal``: 0 accepted (with ``--wait``: succeeded), 1 rejected, aborted or stuck, 3 no
answer within the timeout.
"""

from __future__ import annotations

import argparse
import math
import sys

from common.process import add_config_args, load_config


def _joints(s: str) -> list[float]:
    try:
        q = [float(x) for x in s.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 6 comma-separated joint angles [rad], "
                                         f"got {s!r}") from None
    if len(q) != 6 or not all(math.isfinite(x) for x in q):
        raise argparse.ArgumentTypeError(f"expected 6 comma-separated finite joint angles "
                                         f"[rad], got {s!r}")
    return q


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ("Send a joint-space goal to the controller (task/goal) and print its "
                     "acknowledgement; with --wait, follow its status to the outcome.")
    add_config_args(p)
    p.add_argument("--to", metavar="Q1,...,Q6", type=_joints, action="append", required=True,
                   help="a waypoint, 6 joint angles in rad (UR order); repeat for several; "
                   "write --to=-0.4,... when the first angle is negative")
    p.add_argument("--speed", metavar="M_PER_S", type=float, default=None,
                   help="maximum TCP speed (default: trajectory.max_tcp_speed_m_s)")
    p.add_argument("--dwell", metavar="S", type=float, default=None,
                   help="dwell at each waypoint (default: trajectory.dwell_s)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--preempt", action="store_true", help="abort the goal that runs")
    g.add_argument("--queue", action="store_true", help="run after the goals before it")
    p.add_argument("--id", default=None, help="goal id (default: a random one)")
    p.add_argument("--wait", action="store_true", help="wait for the outcome")
    p.add_argument("--ack-timeout", metavar="S", type=float, default=5.0,
                   help="longest wait for the controller's task/ack (default 5)")
    p.add_argument("--timeout", metavar="S", type=float, default=120.0,
                   help="longest wait for the outcome with --wait (default 120)")


def run(args: argparse.Namespace) -> int:
    from proxgate.client import Client, GoalRejected, NoAnswer

    cfg = load_config(args)
    on_busy = "preempt" if args.preempt else "queue" if args.queue else "reject"
    with Client(config=cfg) as c:
        try:
            goal = c.send_goal(args.to, speed=args.speed, dwell=args.dwell, on_busy=on_busy,
                               goal_id=args.id, timeout=args.ack_timeout)
        except GoalRejected as e:
            print(f"proxgate goal: rejected: {e.reason}", file=sys.stderr)
            return 1
        except NoAnswer as e:
            print(f"proxgate goal: {e}", file=sys.stderr)
            return 3
        print(f"goal {goal.goal_id} accepted", flush=True)
        if not args.wait:
            return 0
        try:
            out = goal.wait(args.timeout)
        except NoAnswer as e:
            print(f"proxgate goal: {e}", file=sys.stderr)
            return 3
        rest = "" if out.remaining_rad is None else f", {out.remaining_rad:.3f} rad to go"
        t = "" if out.elapsed_s is None else f" after {out.elapsed_s:.2f} s"
        print(f"goal {out.goal_id} {out.status}{t}{rest}"
              + (f": {out.reason}" if out.reason else ""), flush=True)
        return 0 if out.ok else 1


def add_cancel_arguments(p: argparse.ArgumentParser) -> None:
    p.description = "Cancel a goal (or every goal and the reference stream): task/cancel."
    add_config_args(p)
    p.add_argument("goal_id", nargs="?", default=None, help="the goal (default: all)")


def run_cancel(args: argparse.Namespace) -> int:
    from proxgate.client import Client, NoAnswer

    cfg = load_config(args)
    with Client(config=cfg) as c:
        try:
            ack = c.cancel(args.goal_id)
        except NoAnswer as e:
            print(f"proxgate cancel: {e}", file=sys.stderr)
            return 3
    if not ack.get("accepted"):
        print(f"proxgate cancel: rejected: {ack.get('reason')}", file=sys.stderr)
        return 1
    print("cancelled " + (args.goal_id or "every goal"), flush=True)
    return 0
