"""The one command-line entry point: ``proxgate <subcommand> ...``.

Each subcommand lives in its component's package as a module with
``add_arguments(parser)`` and ``run(args) -> int``; it is imported only when chosen, so
``proxgate gateway`` does not load pybullet.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from common.config import ConfigError
from common.process import die_with_parent
from proxgate import __version__

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "router": ("proxgate.router", "run the robot's zenoh router, where its processes meet"),
    "firmware-sim": ("firmware_sim.cli", "simulate the 11 sensor boards' firmware on CAN"),
    "gateway": ("gateway.cli", "decode the boards' CAN frames and publish proximity and health"),
    "controller": ("controller.cli", "run the constrained variable admittance controller"),
    "robot": ("robot_iface.cli", "drive a pybullet UR10 or a real UR controller from the commands"),
    "robot-rearm": ("robot_iface.rearm", "let a UR arm move again after a robot safety stop"),
    "sim": ("proxgate.sim.cli", "run the whole simulated stack on a scenario (the main job)"),
    "eval": ("proxgate.eval.cli", "randomized campaign: generated scenes x algorithms, summary"),
    "coverage": ("proxgate.eval.coverage_cli", "how much of the arm the boards see, a layout"),
    "monitor": ("proxgate.monitor", "live terminal view of the cell, from zenoh alone"),
    "record": ("proxgate.record", "record CAN frames and every proxgate topic into MCAP"),
    "replay": ("proxgate.replay", "replay a recorded CAN log through gateway and controller"),
    "calibrate": ("proxgate.calibrate", "commission a board: baseline and distance-curve fit"),
    "ros2": ("proxgate.ros2", "republish proxgate's topics for ROS 2 (rmw_zenoh format)"),
    "foxglove": ("proxgate.foxglove", "live Foxglove 3D view and plots (WebSocket on 127.0.0.1)"),
    "can-hub": ("proxgate.canhub", "a userspace CAN bus for the processes of one host (no vcan)"),
    "goal": ("proxgate.goal", "send the arm a joint-space goal (and wait for its outcome)"),
    "cancel": ("proxgate.cancel", "cancel a goal, or every goal and the reference stream"),
}


def build_parser(chosen: str | None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="proxgate",
        description="proxgate: proximity-sensor safety for a UR10. "
        "Run `proxgate SUBCOMMAND --help` for each subcommand's options.",
    )
    p.add_argument("--version", action="version", version=f"proxgate {__version__}")
    sub = p.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
    sub.required = True
    for name, (module, help_) in SUBCOMMANDS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        if name == chosen:
            mod = importlib.import_module(module)
            mod.add_arguments(sp)
            sp.set_defaults(_run=mod.run)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    if chosen not in SUBCOMMANDS:
        chosen = None
    parser = build_parser(chosen)
    args = parser.parse_args(argv)
    die_with_parent()
    try:
        return int(args._run(args) or 0)
    except ConfigError as e:
        print(f"proxgate {args.subcommand}: config error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as e:  # noqa: BLE001 - the expected failures of the I/O shells
        import can

        if isinstance(e, can.CanError):
            print(f"proxgate {args.subcommand}: CAN error: {e} (check --can / can.interface "
                  "and can.channel; `ip link` lists this host's CAN interfaces)",
                  file=sys.stderr)
            return 1
        if isinstance(e, OSError):
            print(f"proxgate {args.subcommand}: error: {e}", file=sys.stderr)
            return 1
        raise


if __name__ == "__main__":
    sys.exit(main())
