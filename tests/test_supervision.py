"""A supervisor that dies leaves no proxgate process behind (common/process.py,
``die_with_parent``): the stack of ``proxgate sim --realtime`` starts its processes in
their own sessions, so without the kernel's parent-death signal a killed supervisor
would leave a robot and a controller running on their own.

Independent reference: the kernel's process table (/proc), not the code's own account.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

from conftest import free_port, proxgate_argv

from common.process import PARENT_ENV


def gone(pid: int) -> bool:
    """No such process, or a zombie waiting for init (it has exited)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def wait_gone(pid: int, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if gone(pid):
            return True
        time.sleep(0.05)
    return gone(pid)


def test_children_of_a_killed_supervisor_stop() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    child = proxgate_argv("router", "--router", ep, "--listen", ep)
    # a supervisor as the stack is one: the child in its own session, the variable set
    sup = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import os, subprocess, sys, time
        env = {{**os.environ, {PARENT_ENV!r}: str(os.getpid())}}
        p = subprocess.Popen({child!r}, env=env, start_new_session=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        print(p.pid, flush=True)
        time.sleep(600)
        """)], stdout=subprocess.PIPE, text=True)
    pid = int(sup.stdout.readline())
    try:
        time.sleep(1.0)
        assert not gone(pid), "the child should run while its supervisor does"
        sup.kill()                          # SIGKILL: no clean-up of its own
        sup.wait(10)
        assert wait_gone(pid, 15.0), "the child outlived its killed supervisor"
    finally:
        if not gone(pid):
            os.kill(pid, signal.SIGKILL)
        if sup.poll() is None:
            sup.kill()


def test_a_child_whose_supervisor_is_already_gone_exits_at_once() -> None:
    # the variable names a pid that is not the parent (the supervisor died before the
    # child could ask for the signal): nobody is left to stop it, so it does not start
    ep = f"tcp/127.0.0.1:{free_port()}"
    r = subprocess.run(proxgate_argv("router", "--router", ep, "--listen", ep),
                       env={**os.environ, PARENT_ENV: "1"}, capture_output=True,
                       timeout=60)
    assert r.returncode == -signal.SIGTERM, (r.returncode, r.stderr[-2000:])
