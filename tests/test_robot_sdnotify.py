"""The robot unit's systemd path, as the gateway's and controller's are tested: READY=1
after the liveliness token, WATCHDOG=1 from the loop at least every half interval (also
while the UR controller is unreachable: the loop still turns), STOPPING=1 and exit 0 on
SIGTERM; and SCHED_FIFO only on the loop thread when the real-time drop-in asks for it."""

from __future__ import annotations

import os
import resource
import signal
import socket
import time
from pathlib import Path

import pytest
from conftest import SLOWDOWN, ProcessManager, Router, free_port, proxgate_argv

from common import realtime, topics
from robot_iface.fake_ur import FakeUrServer

ROBOT = "ur10"


def notify_socket(tmp_path: Path) -> tuple[socket.socket, str]:
    path = str(tmp_path / "notify.sock")
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(path)
    ns.settimeout(60 * SLOWDOWN)
    return ns, path


def check_notify_path(p, ns: socket.socket, zenoh_session, interval_s: float) -> None:
    got: list[str] = []
    while not any(m.startswith("READY=1") for m in got):
        got.append(ns.recv(4096).decode())
    replies = list(zenoh_session.liveliness().get(topics.alive(ROBOT, "robot"), timeout=10.0))
    assert [str(r.ok.key_expr) for r in replies if r.ok is not None] == [
        topics.alive(ROBOT, "robot")]
    # WATCHDOG_USEC = interval: a ping at least every half interval (a loaded machine may
    # delay some; 10 pings in well under 10 intervals)
    t0 = time.monotonic()
    pings = 0
    while pings < 10:
        if ns.recv(4096).decode() == "WATCHDOG=1":
            pings += 1
    assert time.monotonic() - t0 < 10 * interval_s * SLOWDOWN
    p.signal(signal.SIGTERM)
    rest: list[str] = []
    while "STOPPING=1" not in rest:
        rest.append(ns.recv(4096).decode())
    assert p.wait(30 * SLOWDOWN) == 0
    assert "Traceback" not in p.log()


def test_ur_cb2_ready_watchdog_stopping_while_the_arm_is_unreachable(
        procs: ProcessManager, zenoh_router: Router, zenoh_session, tmp_path: Path) -> None:
    ns, path = notify_socket(tmp_path)
    port = free_port()  # nothing listens there: the backend keeps retrying
    try:
        p = procs.start("robot-ur-cb2", proxgate_argv(
            "robot", "--backend", "ur-cb2", "--router", zenoh_router.endpoint,
            "--ur-host", "127.0.0.1", "--ur-port", str(port), "--ur-backoff-max", "0.2"),
            env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
        check_notify_path(p, ns, zenoh_session, 0.2)
        assert "cannot connect" in p.log()
    finally:
        ns.close()


def test_ur_cb2_watchdog_keeps_pinging_while_streaming(
        procs: ProcessManager, zenoh_router: Router, zenoh_session, tmp_path: Path) -> None:
    ns, path = notify_socket(tmp_path)
    try:
        with FakeUrServer(port=0) as fake:
            p = procs.start("robot-ur-cb2", proxgate_argv(
                "robot", "--backend", "ur-cb2", "--router", zenoh_router.endpoint,
                "--ur-host", "127.0.0.1", "--ur-port", str(fake.port)),
                env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
            check_notify_path(p, ns, zenoh_session, 0.2)
            assert "connected to 127.0.0.1" in p.log()
    finally:
        ns.close()


def test_pybullet_ready_watchdog_stopping(procs: ProcessManager, zenoh_router: Router,
                                          zenoh_session, tmp_path: Path) -> None:
    ns, path = notify_socket(tmp_path)
    try:
        p = procs.start("robot-pybullet", proxgate_argv(
            "robot", "--backend", "pybullet", "--router", zenoh_router.endpoint),
            env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000"})
        check_notify_path(p, ns, zenoh_session, 0.4)
    finally:
        ns.close()


# -- real-time priority for the loop thread only ---------------------------------------


def policies(pid: int) -> dict[int, int]:
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(tid)] = os.sched_getscheduler(int(tid))
        except OSError:
            pass  # the thread ended meanwhile
    return out


def thread_names(pid: int) -> dict[int, str]:
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(tid)] = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
        except OSError:
            pass
    return out


@pytest.mark.skipif(os.geteuid() != 0 and resource.getrlimit(resource.RLIMIT_RTPRIO)[0] < 1,
                    reason="taking SCHED_FIFO needs root or an RLIMIT_RTPRIO >= 1")
@pytest.mark.parametrize("who", ["robot", "gateway"])
def test_only_the_loop_thread_gets_sched_fifo(who: str, procs: ProcessManager,
                                              zenoh_router: Router) -> None:
    env = {realtime.ENV: "1"}  # the lowest FIFO priority: harmless on a shared machine
    with FakeUrServer(port=0) as fake:
        if who == "robot":
            argv = proxgate_argv("robot", "--backend", "ur-cb2", "--router",
                                 zenoh_router.endpoint, "--ur-host", "127.0.0.1",
                                 "--ur-port", str(fake.port))
            pattern = r"robot loop thread \(tid (\d+)\) is SCHED_FIFO 1"
        else:
            argv = proxgate_argv("gateway", "--can", "virtual:idle", "--router",
                                 zenoh_router.endpoint)
            pattern = r"gateway receive loop thread \(tid (\d+)\) is SCHED_FIFO 1"
        p = procs.start(who, argv, env=env)
        tid = int(p.wait_for(pattern, timeout=60 * SLOWDOWN)[1])
        time.sleep(0.5 * SLOWDOWN)  # the loop runs; zenoh's threads exist
        pol = policies(p.pid)
        assert tid == p.pid  # the loop is the main thread
        fifo = {t for t, x in pol.items() if x & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
                == os.SCHED_FIFO}
        assert fifo == {tid}, (fifo, thread_names(p.pid))
        others = [t for t in pol if t != tid]
        assert len(others) >= 2, thread_names(p.pid)  # zenoh's runtime threads
        assert all(pol[t] == os.SCHED_OTHER for t in others), (pol, thread_names(p.pid))
        p.signal(signal.SIGTERM)
        assert p.wait(30 * SLOWDOWN) == 0


@pytest.mark.parametrize("raw, want", [("", None), ("85", 85), (" 1 ", 1)])
def test_rt_priority_from_env(raw: str, want: int | None) -> None:
    assert realtime.priority_from_env({realtime.ENV: raw}) == want


@pytest.mark.parametrize("raw", ["0", "100", "fifo", "-5", "8.5"])
def test_rt_priority_from_env_refuses_nonsense(raw: str) -> None:
    with pytest.raises(ValueError, match=r"PROXGATE_RT_PRIORITY: expected an integer in "
                       r"\[1, 99\]"):
        realtime.priority_from_env({realtime.ENV: raw})
