"""The task interface against the real processes: router, can-hub, robot (pybullet),
firmware-sim, gateway and controller (``proxgate sim --realtime``'s stack), driven with
``proxgate.client`` and the ``proxgate goal`` / ``cancel`` command lines.

Outcomes are checked against the robot process's measured joints (``state/joints`` from
pybullet), not against what the controller says about itself.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest

from common.config import REPO_ROOT, load
from proxgate.client import Client, Goal, GoalRejected
from proxgate.sim import realtime

Q0 = [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]
QA = [0.5, -1.9, 1.9, -1.571, -1.571, 0.0]
QB = [-0.4, -1.8, 1.9, -1.671, -1.571, 0.0]
TOL = 0.01  # trajectory.goal_tolerance_rad


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[realtime.Stack]:
    # On this shared 2-core test machine other jobs starve a process for 50-150 ms now
    # and then: the input age limits are widened (as in test_controller_process.py) so
    # that the stops seen are the ones the tests cause.
    cfg = load(None, {"trajectory": {"source": "goals", "waypoints": [Q0, Q0],
                                     "stuck_timeout_s": 10.0},
                      "controller": {"joint_state_max_age_ticks": 12},
                      "sensors": {"stale_periods": 10}})
    st = realtime.Stack(cfg, None, workdir=tmp_path_factory.mktemp("task-rt"))
    try:
        st.start(timeout=240.0)
        yield st
    except BaseException:
        st.failed = True
        raise
    finally:
        st.close()


@pytest.fixture(scope="module")
def client(stack: realtime.Stack) -> Iterator[Client]:
    with Client(stack.endpoint, stack.cfg.robot) as c:
        c.wait_ready(30.0)
        yield c


def measured_q(c: Client) -> np.ndarray:
    js = c.joint_state()
    assert js is not None and js["source"] == "pybullet"
    return np.asarray(js["q"])


def cli(stack: realtime.Stack, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "proxgate.cli", *args, "--config",
                           str(stack.config_path), "--router", stack.endpoint],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO_ROOT)


def cli_goal(stack: realtime.Stack, client: Client, *args: str,
             timeout: float = 60.0) -> subprocess.CompletedProcess:
    """``proxgate goal``; tried again (up to 3 times) only when refused because the
    controller was stopped at that moment: on this shared machine its inputs go stale
    now and then for seconds (the rejection itself is tests/test_tasks.py's subject)."""
    for _ in range(3):
        client.wait_ready(30.0)
        r = cli(stack, "goal", "--ack-timeout", "20", *args, timeout=timeout)
        if "controller not ready" not in r.stderr:
            break
    return r


def send(client: Client, *a: object, **kw: object) -> Goal:
    """``client.send_goal``, tried again when the controller was not ready or a starved
    machine delayed robot/status past its 0.5 s (as cli_goal); transient, not what the
    tests here are about (test_robot_not_running_rejects_goals and test_tasks.py are)."""
    for i in range(3):
        client.wait_ready(30.0)
        try:
            return client.send_goal(*a, timeout=10.0, **kw)
        except GoalRejected as e:
            transient = "controller not ready" in e.reason or \
                "robot/status stale" in e.reason
            if not transient or i == 2:
                raise
            time.sleep(0.2)
    raise AssertionError("unreachable")


def test_goal_succeeds_at_the_measured_pose(stack: realtime.Stack, client: Client) -> None:
    out = send(client, [QA], speed=0.3).wait(90.0)
    assert out.status == "succeeded", out
    assert np.max(np.abs(measured_q(client) - QA)) <= TOL + 0.002
    # the command line: two waypoints, waits, prints the outcome
    r = cli_goal(stack, client, "--to=" + ",".join(map(str, QB)),
                 "--to=" + ",".join(map(str, Q0)), "--speed", "0.4", "--wait", "--timeout", "90",
                 timeout=150.0)
    assert r.returncode == 0, r.stderr
    assert " succeeded after " in r.stdout
    assert np.max(np.abs(measured_q(client) - Q0)) <= TOL + 0.002


def test_goal_outside_joint_limits_rejected(stack: realtime.Stack, client: Client) -> None:
    # UR10 elbow range +-180 deg (the URDF's limit): 3.3 rad is outside
    r = cli_goal(stack, client, "--to=0,-1.9,3.3,-1.571,-1.571,0")
    assert r.returncode == 1
    assert "rejected: outside joint limits: waypoints[0] joint 2 = 3.3000 rad" in r.stderr
    with pytest.raises(GoalRejected, match="outside joint limits"):
        send(client, [[7.0, -1.9, 1.9, -1.571, -1.571, 0.0]])


def test_busy_preempt_queue_and_cancel(stack: realtime.Stack, client: Client) -> None:
    slow = send(client, [QA], speed=0.05)
    with pytest.raises(GoalRejected, match="busy: goal .* is active"):
        client.send_goal([QB])
    queued = send(client, [Q0], on_busy="queue")
    time.sleep(0.5)
    pre = send(client, [QB], speed=0.1, on_busy="preempt")
    out_slow = slow.wait(5.0)
    assert (out_slow.status, out_slow.reason) == ("aborted", f"preempted by {pre.goal_id!r}")
    assert queued.wait(5.0).status == "aborted"
    time.sleep(0.5)
    assert pre.cancel()["accepted"]
    out = pre.wait(5.0)
    assert (out.status, out.reason) == ("aborted", "cancelled")
    # cancelled: the arm comes to rest short of QB (a controlled stop, then it holds)
    time.sleep(1.0)
    q1 = measured_q(client)
    time.sleep(0.5)
    q2 = measured_q(client)
    assert np.max(np.abs(q2 - q1)) < 0.005
    assert np.max(np.abs(q2 - QB)) > 0.05
    # the command line: cancel everything (nothing runs now: accepted all the same)
    r = cli(stack, "cancel")
    assert r.returncode == 0 and "cancelled every goal" in r.stdout, r.stderr
    js = client.joint_state()
    assert js is not None and np.max(np.abs(js["qd"])) < 0.01


def test_stream_then_stale_stream_stops(stack: realtime.Stack, client: Client) -> None:
    assert client.cancel()["accepted"]   # nothing left over: a stream waits for no goal
    client.wait_ready(30.0)
    q0 = measured_q(client)
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:      # 50 Hz, the client's own rate
        client.stream([0.2, 0, 0, 0, 0, 0])
        time.sleep(0.02)
    s = client.stream_status()
    assert s is not None and s.get("stream") and s["status"] in ("active", "slowed"), s
    assert client.task_status()["goal_id"] == "stream"
    moved = measured_q(client)[0] - q0[0]
    assert 0.1 < moved < 0.25, moved
    time.sleep(1.0)                      # no more references: controlled stop
    s = client.stream_status()
    assert s["status"] == "stopped" and s["reason"].startswith("reference stale"), s
    js = client.joint_state()
    assert np.max(np.abs(js["qd"])) < 0.01
    assert client.cancel()["accepted"]


def test_twist_stream_moves_the_tcp_then_stale_stream_stops(stack: realtime.Stack,
                                                             client: Client) -> None:
    # 1 s of 5 cm/s up in world axes; the oracle is tool0's placement from pinocchio's
    # forward kinematics of the URDF at the measured joints (pybullet).
    import pinocchio as pin

    from common.robot_model import ur10_urdf_path

    model = pin.buildModelFromUrdf(str(ur10_urdf_path()))
    data, fid = model.createData(), model.getFrameId("tool0")

    def tcp() -> np.ndarray:
        pin.framesForwardKinematics(model, data, measured_q(client))
        return data.oMf[fid].translation.copy()

    assert client.cancel()["accepted"]
    client.wait_ready(30.0)
    p0 = tcp()
    t_end = time.monotonic() + 1.0
    seen = set()
    while time.monotonic() < t_end:      # 50 Hz, the client's own rate
        client.stream_twist([0.0, 0.0, 0.05, 0.0, 0.0, 0.0])
        time.sleep(0.02)
        s = client.stream_status()
        if s is not None and s.get("stream"):
            seen.add(s["status"])
    # followed while streaming (a starved machine may also show a moment's stale stop)
    assert seen & {"active", "slowed"}, seen
    time.sleep(1.0)                      # no more references: controlled stop
    # up, and only up: at least 40% of the 50 mm asked (as the joint stream's test, the
    # admittance lags and a starved 2-core machine runs fewer ticks), at most 140%
    d = tcp() - p0
    assert 0.02 < d[2] < 0.07 and np.hypot(d[0], d[1]) < 0.2 * d[2], d
    s = client.stream_status()
    assert s["status"] == "stopped" and s["reason"].startswith("reference stale"), s
    assert np.max(np.abs(client.joint_state()["qd"])) < 0.01
    assert client.cancel()["accepted"]


def test_robot_not_running_rejects_goals(stack: realtime.Stack, client: Client) -> None:
    stack.stop_process("robot")
    time.sleep(1.0)
    with pytest.raises(GoalRejected, match="robot not running"):
        client.send_goal([QA])
    st = client.latest("robot/status")
    assert st is not None  # the last one; older than 0.5 s now
