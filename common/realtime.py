"""SCHED_FIFO for a process's own deadline threads only (the control or receive loop).

The real-time systemd drop-in (``scripts/install-robot-pc --realtime``) does not put the
whole process under ``CPUSchedulingPolicy=fifo``: that would give every thread FIFO
priority, zenoh's runtime threads and the subscriber callbacks included.  It sets
``PROXGATE_RT_PRIORITY`` (and ``LimitRTPRIO`` to that priority, so an unprivileged
process may take it), and the loop thread calls :func:`make_this_thread_realtime` once
its zenoh session is open: only that thread becomes ``SCHED_FIFO``, with
``SCHED_RESET_ON_FORK`` so that threads it starts later do not inherit it.

Memory is not locked (no ``mlockall``, no ``LimitMEMLOCK``): in these Python processes it
would pin every thread stack of zenoh's runtime for little gain next to the garbage
collector and the GIL; the loops use absolute deadlines and the watchdogs stop the arm
when a tick is missed by far (docs/operations.md#real-time-scheduling).
"""

from __future__ import annotations

import os
import threading

ENV = "PROXGATE_RT_PRIORITY"


def priority_from_env(env: dict[str, str] | None = None) -> int | None:
    """The FIFO priority asked for (1-99), None if not set; ``ValueError`` if invalid."""
    raw = (os.environ if env is None else env).get(ENV, "").strip()
    if not raw:
        return None
    try:
        prio = int(raw)
    except ValueError:
        prio = 0
    if not 1 <= prio <= 99:
        raise ValueError(f"environment {ENV}: expected an integer in [1, 99], got {raw!r}")
    return prio


def make_this_thread_realtime(what: str) -> str | None:
    """Make the calling thread SCHED_FIFO at ``PROXGATE_RT_PRIORITY`` (no-op if unset).

    Returns a line for the log (None if not asked for).  Never raises: real time is a
    latency measure, not a safety function, so a refusal (no ``LimitRTPRIO``, no
    privilege) is reported and the loop runs on under the normal scheduler.
    """
    try:
        prio = priority_from_env()
    except ValueError as e:
        return f"real time not set for the {what}: {e}"
    if prio is None:
        return None
    policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        os.sched_setscheduler(0, policy, os.sched_param(prio))  # 0: this thread (Linux)
    except OSError as e:
        return (f"could not make the {what} SCHED_FIFO {prio}: {e} (LimitRTPRIO= of the "
                "unit, docs/operations.md); running under the normal scheduler")
    return f"{what} thread (tid {threading.get_native_id()}) is SCHED_FIFO {prio}"
