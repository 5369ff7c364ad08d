"""Arguments and helpers shared by the subcommands."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from typing import Any

from common import config as cfgmod


def add_config_args(p: argparse.ArgumentParser, can: bool = False) -> None:
    p.add_argument("--config", metavar="PATH", default=None,
                   help="config file (default: configs/default.yaml of this checkout)")
    p.add_argument("--router", metavar="ENDPOINT", default=None,
                   help="zenoh router endpoint to connect to, overriding zenoh.router "
                   "(such as tcp/127.0.0.1:7447)")
    if can:
        p.add_argument("--can", metavar="INTERFACE:CHANNEL", default=None,
                       help="CAN bus, overriding can.interface and can.channel "
                       "(such as socketcan:vcan0 or virtual:hil)")


# dotted config key -> the option of add_config_args that overrides it
OPTIONS = {"can.interface": "--can", "can.channel": "--can", "zenoh.router": "--router"}


def config_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The overrides of ``--can`` and ``--router`` as a nested mapping for ``config.load``."""
    over: dict[str, Any] = {}
    if getattr(args, "can", None):
        over["can"] = cfgmod.parse_can_spec(args.can)
    if getattr(args, "router", None):
        over.setdefault("zenoh", {})["router"] = args.router
    return over


def load_config(args: argparse.Namespace, extra: dict[str, Any] | None = None) -> cfgmod.Config:
    """Load ``--config`` with the overrides given on the command line, validated; an error
    in a value that came from an option names the option."""
    over = config_overrides(args)
    if extra:
        over = cfgmod.merge(over, extra)
    return cfgmod.load(args.config, over, OPTIONS)


class StopFlag:
    """Set by SIGTERM/SIGINT; loops poll ``is_set()`` or ``wait(timeout)``."""

    def __init__(self) -> None:
        self._ev = threading.Event()

    def install(self) -> StopFlag:
        for s in (signal.SIGTERM, signal.SIGINT):
            signal.signal(s, lambda *_: self._ev.set())
        return self

    def set(self) -> None:
        self._ev.set()

    def is_set(self) -> bool:
        return self._ev.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._ev.wait(timeout)


# Set by a supervisor (``proxgate sim --realtime``'s stack) in its children's environment:
# the supervisor's pid, so that a child it can no longer stop stops by itself.
PARENT_ENV = "PROXGATE_DIE_WITH_PARENT"


def die_with_parent() -> None:
    """When ``PROXGATE_DIE_WITH_PARENT`` names this process's parent: have the kernel send
    SIGTERM when the parent dies (Linux ``PR_SET_PDEATHSIG``), so that a supervisor that
    is killed (SIGKILL, a crash) leaves no process behind that could go on commanding the
    arm.  Parent already gone: exit at once.

    The kernel sends the signal when the *thread* that started the child ends, so a
    supervisor starts its children from a thread that lives as long as they do (the
    real-time stack: its caller's thread, the main thread of ``proxgate sim`` and of the
    tests)."""
    want = os.environ.pop(PARENT_ENV, None)  # not for our own children
    if not want or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    libc = ctypes.CDLL(None, use_errno=True)
    args = [ctypes.c_ulong(x) for x in (signal.SIGTERM, 0, 0, 0)]
    if libc.prctl(ctypes.c_int(pr_set_pdeathsig), *args) != 0:
        print(f"proxgate: PR_SET_PDEATHSIG refused (errno {ctypes.get_errno()}): this "
              "process will outlive a killed supervisor", file=sys.stderr)
        return  # the supervisor's own close still stops us
    if str(os.getppid()) != want:  # it died before the call: nobody is left to stop us
        os.kill(os.getpid(), signal.SIGTERM)
