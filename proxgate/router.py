"""``proxgate router``: a zenoh session in router mode where the robot's processes meet."""

from __future__ import annotations

import argparse
import sys

from common import bus, sdnotify
from common import config as cfgmod
from common.process import StopFlag, add_config_args, load_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_args(p)
    p.add_argument("--listen", metavar="ENDPOINT", action="append", default=None,
                   help="endpoint to listen on (repeatable; default: zenoh.router and "
                   "zenoh.listen of the config)")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    stop = StopFlag().install()
    listen = ([cfgmod.check_endpoint("--listen", "listen", e) for e in args.listen]
              if args.listen else [cfg.zenoh.router, *cfg.zenoh.listen])
    with bus.open_session(cfg.zenoh, mode="router", listen=listen) as session:
        token = session.liveliness().declare_token(f"proxgate/{cfg.robot}/alive/router")
        print(f"proxgate router: listening on {', '.join(listen)}", file=sys.stderr, flush=True)
        sdnotify.ready()
        while not stop.wait(sdnotify.watchdog_period() or 1.0):
            sdnotify.watchdog()
        sdnotify.stopping()
        token.undeclare()
    return 0
