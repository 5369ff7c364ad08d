"""``proxgate sim``: the whole simulated stack on a scenario (the main job)."""

from __future__ import annotations

import argparse
import json
import math
import sys

from common import process
from common.config import ALGORITHMS, ConfigError
from common.process import add_config_args
from proxgate.sim.metrics import TOUCH_FORCE_N, RunResult, format_result

DEFAULT_SCENARIO = "static-metal"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = (
        "Run the whole stack on a scenario: pybullet world -> simulated board firmware -> "
        "CAN frames -> gateway -> controller -> robot.\n\n"
        "Lock-step (default): one deterministic simulated clock, as fast as the machine "
        "allows; the same seed gives the same result.\n"
        "--realtime: every component its own process on the wall clock, over zenoh and "
        "the can-hub (or SocketCAN with --can socketcan:vcan0); docs/realtime.md.\n\n"
        "Reports: outcome (clear, touch or collision: each contact judged against "
        "ISO/TS 15066's limits for its body region, or 10 N for metal and plastic), the "
        "lowest board reading, the true clearance to each obstacle and when a board first "
        "reported it, each contact's force and lead time, time to complete the trajectory, "
        "TCP speed at the first contact and the tank energy's range.")
    add_config_args(p, can=True)
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="NAME_OR_PATH",
                   help="a scenario of configs/scenarios (static-metal, dynamic-human, "
                   "two-metals-one-link, two-humans-one-link, two-hands-two-links, "
                   "hand-touch) or the path of a scenario file (docs/scenarios.md); "
                   f"default {DEFAULT_SCENARIO}")
    p.add_argument("--algorithm", choices=ALGORITHMS, default=None,
                   help="controller variant (default: the config's controller.algorithm, "
                   "vac+qp+fuzzy+vlim)")
    p.add_argument("--speed", type=float, default=None, metavar="M_PER_S",
                   help="maximum TCP speed of the reference trajectory (default: the "
                   "scenario's)")
    p.add_argument("--seed", type=int, default=0, metavar="N",
                   help="seed of the sensor noise (default 0)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds at most (default: the scenario's duration_s)")
    p.add_argument("--touch-force", type=float, default=TOUCH_FORCE_N, metavar="N",
                   help="peak force up to which a contact with metal or plastic counts as a "
                   f"touch rather than a collision (default {TOUCH_FORCE_N} N; humans are "
                   "judged by their body region's ISO/TS 15066 limits)")
    p.add_argument("--json", action="store_true",
                   help="print the result as one JSON object (format version 2, "
                   "docs/scenarios.md: keys outcome, min_sensor_distance_mm, "
                   "min_clearance_mm, clearance, first_seen, contacts, completion_time_s, "
                   "peak_contact_force_n, ...)")
    p.add_argument("--table", action="store_true",
                   help="reproduce the paper's Table II: static-metal at 0.3 and 1.0 m/s "
                   "under vac, vac+fuzzy, vac+qp and vac+qp+fuzzy, beside the paper's values")
    p.add_argument("--plot", metavar="DIR", default=None,
                   help="write PNG figures like the paper's Fig. 11 (paths), 13 (minimum "
                   "distance and distance to target) and 15 (velocity at contact) to DIR")
    p.add_argument("--gui", action="store_true", help="open pybullet's window")
    p.add_argument("--realtime", action="store_true",
                   help="run on the wall clock, each component its own process (router, "
                   "can-hub or vcan0, robot, firmware-sim, gateway, controller)")
    p.add_argument("--rt-priority", action="store_true",
                   help="with --realtime: SCHED_FIFO for the loop threads of robot, gateway "
                   "and controller at the robot PC's priorities (85, 80, 75; "
                   "scripts/install-robot-pc --realtime); needs root or RLIMIT_RTPRIO, else "
                   "each process says so and runs under the normal scheduler")
    p.add_argument("--firmware", choices=("python", "c"), default="python",
                   help="with --realtime: the boards' firmware of the firmware-sim process, "
                   "the Python core (default) or the C firmware (firmware/, `firmware-sim "
                   "--impl c`); a lock-step run always steps the Python core")


# dotted config key -> the option that overrides it, so that errors name the option
OPTIONS = {**process.OPTIONS, "trajectory.max_tcp_speed_m_s": "--speed",
           "controller.algorithm": "--algorithm"}


def _overrides(args: argparse.Namespace) -> dict:
    over: dict = process.config_overrides(args)
    if args.speed is not None:
        over.setdefault("trajectory", {})["max_tcp_speed_m_s"] = args.speed
    if args.algorithm is not None:
        over.setdefault("controller", {})["algorithm"] = args.algorithm
    return over


def _check_args(args: argparse.Namespace) -> None:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError("--duration", "duration", "a positive number of seconds",
                          args.duration)
    if getattr(args, "rt_priority", False) and not args.realtime:
        raise ConfigError("--rt-priority", "rt_priority", "--realtime beside it (a lock-step "
                          "run has no loop threads)", True)
    if getattr(args, "firmware", "python") != "python" and not args.realtime:
        raise ConfigError("--firmware", "firmware", "python without --realtime (lock-step "
                          "steps the Python core in-process; add --realtime for the C "
                          "firmware)", args.firmware)
    if not (math.isfinite(args.touch_force) and args.touch_force >= 0):
        raise ConfigError("--touch-force", "touch_force", "a force >= 0 N", args.touch_force)


def _close_stack_on_sigterm() -> None:
    """SIGTERM ends a real-time run as Ctrl-C does: the stack's ``close`` stops every
    process (controller first) instead of the default action leaving them running."""
    import signal

    def on_term(*_: object) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # let the close finish
        raise SystemExit(128 + signal.SIGTERM)

    signal.signal(signal.SIGTERM, on_term)


def run_one(args: argparse.Namespace, scenario_ref: str, algorithm: str | None,
            speed: float | None, plot_dir: str | None = None) -> RunResult:
    from robot_iface.world import load_scenario, scenario_config

    scenario = load_scenario(scenario_ref)
    ns = argparse.Namespace(**{**vars(args), "speed": speed, "algorithm": algorithm})
    cfg = scenario_config(scenario, args.config, _overrides(ns), OPTIONS)
    # pybullet (and its banner) only once the inputs are known to be good
    from proxgate.sim.lockstep import run_lockstep
    if args.realtime:
        from proxgate.sim.realtime import run_realtime

        _close_stack_on_sigterm()

        result, log = run_realtime(cfg, scenario, seed=args.seed, duration_s=args.duration,
                                   gui=args.gui, touch_force_n=args.touch_force,
                                   router=getattr(args, "router", None),
                                   firmware=getattr(args, "firmware", "python"),
                                   rt_priority=getattr(args, "rt_priority", False))
    else:
        result, log = run_lockstep(cfg, scenario, seed=args.seed,
                                   duration_s=args.duration, gui=args.gui,
                                   touch_force_n=args.touch_force)
    if plot_dir:
        from proxgate.sim.plots import write_plots

        for path in write_plots(plot_dir, result, log, scenario):
            print(f"wrote {path}", file=sys.stderr)
    return result


def run(args: argparse.Namespace) -> int:
    _check_args(args)
    if args.table:
        from proxgate.sim.table import format_table, run_table, table_json

        def one(v: float, a: str) -> RunResult:
            r = run_one(args, "static-metal", a, v)
            print(f"  {a:<14} {v} m/s: {r.outcome}, completion "
                  f"{r.completion_time_s}", file=sys.stderr, flush=True)
            return r

        results = run_table(one)
        print(json.dumps(table_json(results)) if args.json else format_table(results))
        return 0
    r = run_one(args, args.scenario, args.algorithm, args.speed, args.plot)
    print(json.dumps(r.as_json()) if args.json else format_result(r))
    return 0
