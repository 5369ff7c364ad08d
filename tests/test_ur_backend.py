"""The ur-cb2 backend: lock-step against the fake controller's model, then over TCP and zenoh.

Lock-step tests run :class:`UrCb2Core` against :class:`FakeUrModel` on simulated time
(exact tick counts).  The loopback tests run the backend as its own process against
:class:`FakeUrServer` (port 0) and a zenoh router on a free port, with this test playing
the controller: it answers every ``state/joints`` with a ``cmd/joint_velocity``.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import Proc, ProcessManager, Router, proxgate_argv
from hypothesis import given, settings
from hypothesis import strategies as st

from common import bus, config, topics
from common.config import ConfigError
from robot_iface import ur_rt, ur_script
from robot_iface.command_guard import UR10_QD_MAX, CommandGuard
from robot_iface.fake_ur import FakeUrModel, FakeUrServer
from robot_iface.ur_base import Backoff, UrSettings, add_ur_arguments, settings_from
from robot_iface.ur_cb2 import UrCb2Core
from robot_iface.ur_rtde import UrRtdeCore, run_rtde

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable
DT = 1.0 / 125.0
NUM = r"-?\d+\.\d{6}"
SPEEDJ_RE = re.compile(rf"^speedj\(\[({NUM}), ({NUM}), ({NUM}), ({NUM}), ({NUM}), ({NUM})\], "
                       rf"({NUM}), ({NUM})\)$")
STOPJ_RE = re.compile(rf"^stopj\(({NUM})\)$")


def speedj_values(text: str) -> tuple[list[float], float, float]:
    m = SPEEDJ_RE.match(text)
    assert m, f"not a well-formed speedj line: {text!r}"
    v = [float(x) for x in m.groups()]
    return v[:6], v[6], v[7]


# ---------------------------------------------------------------------------
# Lock-step: the pure core against the fake's pure model


class LockStep:
    """Core and model on simulated time; the test decides each tick's command."""

    def __init__(self, version: str = "1.8", timeout_ticks: int = 3) -> None:
        self.model = FakeUrModel(version=version, t0=0.0)
        self.guard = CommandGuard(UR10_QD_MAX, DT, timeout_ticks, 8.0)
        self.core = UrCb2Core(self.guard, UrSettings(speedj_t=(timeout_ticks + 2) * DT,
                                                     accel=8.0, stop_accel=8.0))
        self.t = 0.0
        self.seq = 0
        self.sent: list[tuple[int, str]] = []  # (tick, line)
        self.states: list[dict] = []
        self.n = 0
        for line in self.core.on_connect(self.t):
            self.model.on_line(line, self.t)

    def command(self, qd: list[float], mode: str = "run", t_state: float | None = None,
                seq: int | None = None) -> bool:
        msg = {"v": 1, "seq": self.seq if seq is None else seq, "t_pub": self.t + 0.001,
               "qd": qd, "algorithm": "test", "mode": mode, "reason": "",
               "t_state": self.states[-1]["t_meas"] if t_state is None else t_state}
        self.seq += 1
        return self.core.on_command(msg, self.t + 0.002)

    def tick(self, data: bytes | None = None) -> list[str]:
        self.n += 1
        self.t = self.n * DT
        pkt = self.model.packet(self.t) if data is None else data
        out = self.core.on_bytes(pkt, self.t + 0.0005)
        self.states += out.states
        for line in out.lines:
            self.model.on_line(line, self.t + 0.001)
            self.sent.append((self.n, line.strip()))
        return [x.strip() for x in out.lines]


@pytest.mark.parametrize("version", ur_rt.SUPPORTED_VERSIONS)
def test_lockstep_streams_one_speedj_per_tick_and_the_arm_follows(version: str) -> None:
    ls = LockStep(version)
    q0 = list(ls.model.q)
    ls.tick()
    qd = [0.2, -0.1, 0.0, 0.05, 0.0, -0.3]
    for _ in range(100):
        assert ls.command(qd)
        lines = ls.tick()
        assert len(lines) == 1
        v, a, t = speedj_values(lines[0])
        assert v == pytest.approx(qd, abs=1e-6) and a == 8.0 and t == pytest.approx(0.04)
    # every tick published one state with the controller's joint state
    assert len(ls.states) == 101
    assert [s["seq"] for s in ls.states] == list(range(101))
    assert all(s["source"] == "ur-cb2" and s["ur_version"] == version for s in ls.states)
    moved = np.array(ls.states[-1]["q"]) - np.array(q0)
    assert moved == pytest.approx(np.array(qd) * 100 * DT, abs=0.02)
    assert ls.states[-1]["qd"] == pytest.approx(qd, abs=1e-9)
    assert ls.model.stats.program_end_stops == 0
    assert ls.model.stats.speedj == 100


def test_lockstep_no_command_no_script() -> None:
    ls = LockStep()
    for _ in range(20):
        assert ls.tick() == []
    assert len(ls.model.lines) == 0 and len(ls.states) == 20


def test_lockstep_stopj_three_ticks_after_the_last_command_and_the_arm_stops() -> None:
    ls = LockStep()
    ls.tick()
    for _ in range(30):
        ls.command([0.5, 0.0, 0.0, 0.0, 0.0, -0.5])
        ls.tick()
    cmd_tick = ls.n - 1  # the last command arrived just after this tick's packet
    after = [ls.tick() for _ in range(30)]
    # the first tick after the command forwarded it, the second still holds it; the
    # third is past the watchdog (3 ticks): one stopj, then silence
    assert len(after[0]) == 1 and after[0][0].startswith("speedj")
    assert STOPJ_RE.match(after[1][0]) and float(STOPJ_RE.match(after[1][0])[1]) == 8.0
    assert all(x == [] for x in after[2:])
    stop_tick = next(n for n, line in ls.sent if line.startswith("stopj"))
    assert stop_tick - cmd_tick == 3
    # the stopj came before the last speedj's t ran out: no abrupt program-end halt
    assert ls.model.stats.program_end_stops == 0
    assert ls.model.stats.stopj == 1
    assert ls.states[-1]["qd"] == [0.0] * 6
    assert ls.guard.stats["timeouts"] == 1


def test_lockstep_without_stopj_the_fake_would_halt_hard() -> None:
    # the fake's program-end check is live: a speedj left to run out is counted
    m = FakeUrModel(t0=0.0)
    m.on_line("speedj([0.5, 0, 0, 0, 0, 0], 8.0, 0.04)", 0.0)
    m.packet(0.2)
    assert m.stats.program_end_stops == 1 and not m.moving


def test_fake_model_ramps_with_a_and_stopj_decelerates() -> None:
    m = FakeUrModel(q0=[0.0] * 6, t0=0.0)
    m.on_line("speedj([0.5, -0.2, 0, 0, 0, 0], 2.0, 1.0)", 0.0)
    m.step(0.1)
    assert m.qd[:2] == pytest.approx([0.2, -0.2])  # joint 0 still ramping at 2 rad/s^2
    assert m.q[0] == pytest.approx(0.5 * 2.0 * 0.1**2)
    m.step(0.5)
    assert m.qd[0] == pytest.approx(0.5)
    m.on_line("stopj(1.0)", 0.5)
    m.step(0.8)
    assert m.qd[0] == pytest.approx(0.2) and m.qd[1] == pytest.approx(0.0)
    m.step(2.0)
    assert not m.moving and m.stats.program_end_stops == 0
    m.on_line("speedj([9.0, 0, 0, 0, 0, 0], 2.0, 0.1)", 2.0)  # over the UR10 limit
    m.on_line("movej([0,0,0,0,0,0])", 2.0)
    assert m.stats.limit_violations == 1 and m.stats.unknown == 1
    assert [r.cmd.kind for r in m.lines][-2:] == ["speedj", "unknown"]


def test_fake_ur_command_line_streams_and_obeys_speedj(procs: ProcessManager) -> None:
    proc = procs.start("fake-ur", [PY, "-m", "robot_iface.fake_ur", "--version", "3.2",
                                   "--port", "0", "--rate", "500"])
    m = proc.wait_for(r"fake UR 3\.2 \(1060-byte packets, 500 Hz\) listening on "
                      r"127\.0\.0\.1:(\d+)", timeout=30)
    with socket.create_connection(("127.0.0.1", int(m[1])), timeout=5) as s:
        s.settimeout(5)
        parser = ur_rt.RTStreamParser()
        pkts: list[ur_rt.RTPacket] = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            pkts += parser.feed(s.recv(65536))
        assert all(p.version == "3.2" for p in pkts)
        assert 300 <= len(pkts) <= 520, len(pkts)  # 500 Hz, less on a loaded machine
        assert float(np.median(np.diff([p.time for p in pkts]))) == pytest.approx(
            0.002, abs=5e-4)
        q0 = pkts[-1].q_actual[5]
        s.sendall(ur_script.speedj([0, 0, 0, 0, 0, 0.5], 8.0, 0.2).encode())
        pkts = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.1:
            pkts += parser.feed(s.recv(65536))
        assert max(p.qd_actual[5] for p in pkts) == pytest.approx(0.5)
        assert pkts[-1].q_actual[5] > q0 + 0.02
        s.sendall(b"stopj(8.0)\n")
        time.sleep(0.2)
    proc.signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0
    assert ("1 connections, 1 speedj, 1 stopj, 0 unknown lines, 0 script errors, "
            "0 program-end stops" in proc.log())


def test_fake_ur_command_line_rejects_bad_options() -> None:
    r = subprocess.run([PY, "-m", "robot_iface.fake_ur", "--q0", "1,2,3"], cwd=REPO,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--q0: expected 6 finite comma-separated numbers" in r.stderr
    r = subprocess.run([PY, "-m", "robot_iface.fake_ur", "--rate", "0"], cwd=REPO,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--rate" in r.stderr


def test_lockstep_stopped_mode_sends_one_stopj() -> None:
    ls = LockStep()
    ls.tick()
    for _ in range(5):
        ls.command([0.3, 0, 0, 0, 0, 0])
        ls.tick()
    ls.command([0.0] * 6, mode="stopped")
    assert ls.tick() == ["stopj(8.000000)"]
    ls.command([0.0] * 6, mode="stopped")
    assert ls.tick() == []


def test_lockstep_bad_commands_never_reach_the_arm() -> None:
    ls = LockStep()
    ls.tick()
    good = [0.1, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert ls.command(good)
    ls.tick()
    t_state = ls.states[-1]["t_meas"]
    raw_nan = (b'{"v":1,"seq":99,"t_pub":0,"qd":[NaN,0,0,0,0,0],"algorithm":"x",'
               b'"mode":"run","reason":"","t_state":' + repr(t_state).encode() + b"}")
    assert not ls.core.on_command(raw_nan, ls.t + 0.002)
    assert not ls.core.on_command(b"not json", ls.t + 0.002)
    assert not ls.command([0.1, 0.0, 0.0], seq=100)  # shape
    assert not ls.command([10.0, 0, 0, 0, 0, 0], seq=101)  # far over the limit: rejected
    assert ls.command([2.5, 1.0, 0, 0, 0, 0], seq=102)  # a little over: scaled into limits
    lines = ls.tick()
    v, _, _ = speedj_values(lines[0])
    assert max(abs(x) / m for x, m in zip(v, UR10_QD_MAX, strict=True)) <= 1.0 + 1e-6
    assert v[0] == pytest.approx(2.16, abs=1e-6) and v[1] == pytest.approx(2.16 / 2.5, abs=1e-6)
    assert not ls.command([0.3, 0, 0, 0, 0, 0], seq=50)  # out of order
    v, _, _ = speedj_values(ls.tick()[0])
    assert v[0] == pytest.approx(2.16, abs=1e-6)
    rej = ls.guard.stats["rejected"]
    assert rej["non_finite"] == 1 and rej["malformed"] == 1 and rej["shape"] == 1
    assert rej["over_limit"] == 1 and rej["out_of_order"] == 1
    assert ls.guard.stats["clamped"] == 1
    assert all("nan" not in line.lower() and "inf" not in line.lower() for _, line in ls.sent)
    assert ls.model.stats.limit_violations == 0


def test_lockstep_reconnection_stops_first_and_refuses_old_commands() -> None:
    ls = LockStep()
    ls.tick()
    for _ in range(10):
        ls.command([0.4, 0, 0, 0, 0, 0])
        ls.tick()
    old_t_state = ls.states[-1]["t_meas"]
    n_states = len(ls.states)
    ls.core.on_disconnect(ls.t, "test")
    # while disconnected: bytes are ignored, nothing is published, commands are dropped
    assert ls.tick() == []
    assert len(ls.states) == n_states
    assert not ls.command([0.4, 0, 0, 0, 0, 0], t_state=old_t_state)
    assert ls.core.counts["cmd_while_disconnected"] == 1
    # the controller's speedj ran out meanwhile (the fake halts it)
    for _ in range(10):
        ls.model.packet(ls.t + 0.1)
    t_conn = ls.t + 0.1
    lines = ls.core.on_connect(t_conn)
    assert lines == ["stopj(8.000000)\n"]
    assert ls.core.on_connect(t_conn + 0.01) == []  # stop is sent once
    ls.t = t_conn + 0.02
    ls.n = int(round(ls.t / DT))
    ls.tick()
    # a command computed from a state of the old connection is refused ...
    assert not ls.command([0.4, 0, 0, 0, 0, 0], t_state=old_t_state)
    assert ls.core.counts["cmd_before_connection"] == 1
    assert ls.tick() == []
    # ... and one from the new connection's state is obeyed
    assert ls.command([0.4, 0, 0, 0, 0, 0])
    assert ls.tick()[0].startswith("speedj([0.400000")


def test_lockstep_fast_reconnection_still_refuses_commands_from_the_old_link() -> None:
    # reconnected within the guard's state-age limit: only the connection epoch check
    # tells that the command answers a state of the old link
    ls = LockStep()
    ls.tick()
    ls.command([0.4, 0, 0, 0, 0, 0])
    ls.tick()
    old_t_state = ls.states[-1]["t_meas"]
    ls.core.on_disconnect(ls.t + 0.001, "test")
    assert ls.core.on_connect(ls.t + 0.002) == ["stopj(8.000000)\n"]
    assert ls.guard.max_state_age_s > 0.004
    assert not ls.core.on_command(
        {"v": 1, "seq": 50, "t_pub": 0.0, "qd": [0.4, 0, 0, 0, 0, 0], "algorithm": "x",
         "mode": "run", "reason": "", "t_state": old_t_state}, ls.t + 0.004)
    assert ls.core.counts["cmd_before_connection"] == 1


def test_lockstep_shutdown_sends_stopj_only_when_motion_was_commanded() -> None:
    ls = LockStep()
    ls.tick()
    assert ls.core.on_shutdown(ls.t) == []
    ls.command([0.2, 0, 0, 0, 0, 0])
    ls.tick()
    assert ls.core.on_shutdown(ls.t) == ["stopj(8.000000)\n"]


def test_lockstep_link_expires_without_valid_packets() -> None:
    ls = LockStep()
    ls.tick()
    timeout = ls.core.s.state_timeout_s
    assert not ls.core.expired(ls.t + timeout - 0.01)
    assert ls.core.expired(ls.t + timeout + 0.01)
    ls.tick(b"\x00\x00\x03\x2b" * 400)  # garbage with near-miss headers is no packet
    assert ls.core.expired(ls.t + timeout + 0.001)


@settings(max_examples=30, deadline=None)
@given(cuts=st.lists(st.integers(min_value=1, max_value=811), min_size=1, max_size=6),
       garbage=st.binary(max_size=40))
def test_lockstep_chunked_stream_with_garbage_publishes_every_packet(
        cuts: list[int], garbage: bytes) -> None:
    ls = LockStep()
    ls.tick()
    pkts = [ls.model.packet((ls.n + 1 + i) * DT) for i in range(4)]
    blob = pkts[0] + pkts[1] + garbage + pkts[2] + pkts[3]
    edges = sorted({0, len(blob), *(c for c in cuts if c < len(blob))})
    before = len(ls.states)
    for a, b in zip(edges, edges[1:], strict=False):
        ls.tick(blob[a:b])
    got = ls.states[before:]
    robot_t = [s["t_robot"] for s in got]
    times = [ur_rt.parse(p).time for p in pkts]
    # garbage can hide at most the packet right after it
    assert set(robot_t) <= set(times)
    assert {times[0], times[1], times[3]} <= set(robot_t)
    assert robot_t == sorted(robot_t)
    assert all(math.isfinite(x) for s in got for x in s["q"] + s["qd"])


def test_lockstep_backlog_keeps_the_controller_spacing_in_t_meas() -> None:
    ls = LockStep()
    ls.tick()
    blob = b"".join(ls.model.packet((ls.n + i) * DT) for i in range(1, 4))
    out = ls.core.on_bytes(blob, 10.0)
    assert [s["t_meas"] for s in out.states] == pytest.approx([10.0 - 2 * DT, 10.0 - DT, 10.0])
    assert len(out.lines) == 0  # one tick per chunk: no command yet
    assert len(out.states) == 3


def test_lockstep_stalled_stream_sends_stopj_before_the_speedj_runs_out() -> None:
    ls = LockStep()
    ls.tick()
    for _ in range(10):
        ls.command([0.5, 0, 0, 0, 0, -0.5])
        ls.tick()
    t_last = ls.core.t_last_state
    assert t_last is not None
    # the packets stop, TCP stays up: nothing before speedj_t - 1 tick ...
    speedj_t = ls.core.s.speedj_t
    assert ls.core.on_idle(t_last + speedj_t - DT - 0.001) == []
    # ... then one stopj on the link, while the last speedj still runs on the controller
    t_stop = t_last + speedj_t - DT + 0.001
    lines = ls.core.on_idle(t_stop)
    assert lines == ["stopj(8.000000)\n"]
    ls.model.on_line(lines[0], t_stop)
    assert ls.core.on_idle(t_stop + 0.01) == []
    ls.model.step(t_stop + 0.5)
    assert not ls.model.moving and ls.model.stats.program_end_stops == 0
    assert ls.core.counts["stall_stops"] == 1
    # the link expires: one more stopj on it before it is closed, and on reconnection
    assert ls.core.expired(t_last + ls.core.s.state_timeout_s + 0.001)
    assert ls.core.on_expire(t_last + 0.3) == ["stopj(8.000000)\n"]
    ls.core.on_disconnect(t_last + 0.3, "stalled")
    assert ls.core.on_connect(t_last + 0.4) == ["stopj(8.000000)\n"]


def test_lockstep_no_stall_stop_without_motion_or_with_packets() -> None:
    ls = LockStep()
    ls.tick()
    assert ls.core.on_idle(ls.t + 1.0) == [] and ls.core.on_expire(ls.t + 1.0) == []
    for _ in range(10):
        ls.command([0.5, 0, 0, 0, 0, 0])
        ls.tick()
        assert ls.core.on_idle(ls.t + 0.001) == []


# Byte offsets from UR's realtime client-interface tables (header included), written out
# here independently of robot_iface.ur_rt.
RT_OFFSETS = {
    "1.8": {"length": 812, "time": 4, "i_target": 156, "m_target": 204, "q_actual": 252,
            "qd_actual": 300, "i_actual": 348, "tcp_force": 540, "tcp_speed_actual": 636,
            "motor_temperatures": 692, "robot_mode": 756, "joint_modes": 764},
    "3.2": {"length": 1060, "time": 4, "i_target": 156, "m_target": 204, "q_actual": 252,
            "qd_actual": 300, "i_actual": 348, "i_control": 396, "tcp_speed_actual": 492,
            "tcp_force": 540, "motor_temperatures": 692, "robot_mode": 756,
            "joint_modes": 764, "safety_mode": 812, "speed_scaling": 940},
}


def packet_at_offsets(version: str, values: dict[str, Any]) -> bytes:
    offs = RT_OFFSETS[version]
    buf = bytearray(offs["length"])
    struct.pack_into(">i", buf, 0, offs["length"])
    for name, v in values.items():
        seq = v if isinstance(v, (list, tuple)) else [v]
        struct.pack_into(f">{len(seq)}d", buf, offs[name], *seq)
    return bytes(buf)


@pytest.mark.parametrize("version, modes", [
    ("1.8", {"robot_mode": 0.0}), ("3.2", {"robot_mode": 7.0, "safety_mode": 1.0})])
def test_status_has_tcp_speed_and_joint_currents_from_the_packet(
        version: str, modes: dict[str, float]) -> None:
    ls = LockStep(version)
    vals = {"time": 12.5, "q_actual": [0.1] * 6, "qd_actual": [0.1, -0.2, 0, 0, 0, 0.3],
            "i_actual": [1.5, -2.0, 0.5, 0.1, 0.2, 0.3],
            "i_target": [1.4, -1.9, 0.4, 0.1, 0.2, 0.3],
            "m_target": [3.0, 32.3, -5.4, 0.18, 0.0, 0.0],
            "tcp_speed_actual": [0.3, -0.4, 0.0, 0.1, 0.2, 0.3],
            "tcp_force": [1, 2, 3, 4, 5, 6], "motor_temperatures": [30.0] * 6,
            "joint_modes": [253.0] * 6, **modes}
    if version == "3.2":
        vals.update({"i_control": [0.9] * 6, "speed_scaling": 0.5})
    ls.tick(packet_at_offsets(version, vals))
    st = ls.core.status(ls.t)
    assert st["tcp_speed_m_s"] == pytest.approx(0.5)  # |(0.3, -0.4, 0)|
    assert st["tcp_speed_actual"] == pytest.approx(vals["tcp_speed_actual"])
    assert st["qd"] == pytest.approx(vals["qd_actual"])
    for name in ("i_actual", "i_target", "m_target", "tcp_force", "motor_temperatures",
                 "joint_modes"):
        assert st[name] == pytest.approx(vals[name]), name
    if version == "3.2":
        assert st["i_control"] == pytest.approx([0.9] * 6) and st["speed_scaling"] == 0.5
    else:  # CB2 has neither
        assert st["i_control"] is None and st["speed_scaling"] is None
    topics.dumps(st)  # valid JSON
    # a non-finite value of a field the backend does not steer by becomes null
    vals["i_actual"] = [math.nan] * 6
    ls.tick(packet_at_offsets(version, {**vals, "time": 12.508}))
    st = ls.core.status(ls.t)
    assert st["i_actual"] == [None] * 6
    topics.dumps(st)


def test_rtde_status_has_tcp_speed_and_currents() -> None:
    core = UrRtdeCore(CommandGuard(UR10_QD_MAX, DT, 3, 8.0), UrSettings())
    core.on_connect(1.0)
    q = [0.0] * 6
    core.on_sample(q, q, 1.0, 1.0, 7, 1, [0.0, 0.6, 0.8, 0, 0, 0], [1.0] * 6)
    st = core.status(1.0)
    assert st["tcp_speed_m_s"] == pytest.approx(1.0) and st["i_actual"] == [1.0] * 6
    core.on_sample(q, q, 1.008, 1.008, 7, 1, [math.nan] * 6, None)
    st = core.status(1.01)
    assert st["tcp_speed_m_s"] is None and st["i_actual"] is None


def test_lockstep_untabled_longer_layout_is_read_by_its_prefix_and_streams() -> None:
    ls = LockStep("3.10")
    base = [ls.model.packet((i + 1) * DT) for i in range(3)]
    # a controller newer than the tables: 3 more doubles after the 3.10 fields
    longer = [struct.pack(">i", len(b) + 24) + b[4:] + bytes(24) for b in base]
    ls.t = DT
    out = ls.core.on_bytes(longer[0] + longer[1], 2 * DT)
    assert [s["ur_version"] for s in out.states] == ["3.10+", "3.10+"]
    assert out.states[-1]["motion_allowed"] is True
    assert ls.core.on_command({"v": 1, "seq": 0, "t_pub": 2 * DT, "qd": [0.1] + [0.0] * 5,
                               "algorithm": "x", "mode": "run", "reason": "",
                               "t_state": out.states[-1]["t_meas"]}, 2 * DT + 0.001)
    out = ls.core.on_bytes(longer[2], 3 * DT)
    assert out.lines[0].startswith("speedj([0.100000")
    assert ls.core.status(3 * DT)["stream"]["prefix_packets"] == 3


# ---------------------------------------------------------------------------
# Robot safety state: protective / emergency stops, modes, re-arm


def rearm(ls: LockStep, rid: str = "r1", t: float | None = None) -> dict:
    t = ls.t + 0.003 if t is None else t
    return ls.core.on_rearm({"v": 1, "seq": 0, "t_pub": t, "id": rid}, t)


def moving_then(ls: LockStep, qd: list[float], ticks: int) -> None:
    for _ in range(ticks):
        assert ls.command(qd)
        assert ls.tick()[0].startswith("speedj")


@pytest.mark.parametrize("version, stop, reason", [
    ("1.8", "protective_stop", "robot mode security_stopped (4)"),
    ("1.8", "emergency_stop", "robot mode emergency_stopped (5)"),
    ("3.0", "protective_stop", "safety mode protective_stop (3)"),
    ("3.2", "emergency_stop", "safety mode robot_emergency_stop (7)"),
])
def test_lockstep_robot_stop_ends_the_stream_within_one_tick_until_rearmed(
        version: str, stop: str, reason: str) -> None:
    ls = LockStep(version)
    ls.tick()
    qd = [0.3, 0.0, -0.2, 0.0, 0.0, 0.1]
    moving_then(ls, qd, 10)
    assert ls.states[-1]["motion_allowed"] is True and ls.states[-1]["robot_reason"] == ""
    speedj_before = ls.model.stats.speedj
    getattr(ls.model, stop)(ls.t + 0.004)  # between two packets
    ls.command(qd)  # the controller's answer to the last state, already on its way
    # the very next packet shows the stop: that tick sends stopj, not speedj
    assert ls.tick() == ["stopj(8.000000)"]
    st = ls.states[-1]
    assert st["motion_allowed"] is False and reason in st["robot_reason"]
    assert ls.core.latched == reason
    # commands keep coming: none reaches the arm, nothing is sent
    for _ in range(20):
        assert not ls.command(qd)
        assert ls.tick() == []
    assert ls.core.counts["cmd_while_latched"] == 21 - 1  # the one before the tick counted
    # the operator clears the stop on the pendant: the robot would obey a new line now,
    # but none comes until the re-arm, and the arm stays where it stopped
    ls.model.clear_stop(ls.t + 0.004)
    q_stopped = list(ls.model.q)
    for _ in range(20):
        assert not ls.command(qd)
        assert ls.tick() == []
    assert ls.model.q == q_stopped and not ls.model.moving
    assert ls.model.stats.speedj == speedj_before
    assert ls.states[-1]["motion_allowed"] is False
    assert "waiting for a re-arm" in ls.states[-1]["robot_reason"]
    # re-armed: commands answering states from after the re-arm move the arm again
    r = rearm(ls)
    assert r["ok"] and r["result"] == "armed" and r["id"] == "r1"
    old = ls.states[-1]["t_meas"]
    assert not ls.command(qd, t_state=old)  # computed before the re-arm
    assert ls.core.counts["cmd_before_rearm"] == 1
    assert ls.tick() == []
    assert ls.states[-1]["motion_allowed"] is True
    assert ls.command(qd)
    assert ls.tick()[0].startswith("speedj([0.300000")
    for _ in range(10):
        ls.command(qd)
        ls.tick()
    assert ls.model.q != q_stopped


def test_lockstep_rearm_is_refused_while_the_robot_is_still_stopped() -> None:
    ls = LockStep("3.2")
    ls.tick()
    moving_then(ls, [0.2, 0, 0, 0, 0, 0], 5)
    ls.model.protective_stop(ls.t + 0.004)
    assert ls.command([0.2, 0, 0, 0, 0, 0])  # arrived before the packet with the stop
    ls.tick()
    r = rearm(ls, "early")
    assert not r["ok"] and "safety mode protective_stop (3)" in r["result"]
    assert "expected robot mode running (7) and safety mode normal (1) or reduced (2)" \
        in r["result"]
    # a flicker: cleared at once, but the guard still holds the command from before the
    # stop: refused until the guard's watchdog has let go of it (3 ticks)
    ls.model.clear_stop(ls.t + 0.004)
    ls.tick()
    r = rearm(ls, "flicker")
    assert not r["ok"] and "still in force" in r["result"]
    for _ in range(3):
        ls.tick()
    assert rearm(ls, "late")["ok"]
    assert ls.core.counts["rearm_refused"] == 2 and ls.core.counts["rearms"] == 1
    st = ls.core.status(ls.t)
    assert st["safety"]["last_rearm"]["id"] == "late" and st["safety"]["latched"] is None


@pytest.mark.parametrize("req, why", [
    ({"v": 1, "seq": 0, "t_pub": 0.0}, "id"),
    ({"v": 2, "seq": 0, "t_pub": 0.0, "id": "x"}, "schema version"),
    ({"v": 1, "seq": 0, "t_pub": "now", "id": "x"}, "t_pub"),
    (b"not json", "malformed"),
])
def test_lockstep_malformed_rearm_requests_are_refused(req: object, why: str) -> None:
    ls = LockStep("3.2")
    ls.tick()
    ls.model.protective_stop(ls.t)
    ls.tick()
    ls.model.clear_stop(ls.t)
    for _ in range(4):
        ls.tick()
    if isinstance(req, dict):
        req = dict(req, t_pub=ls.t) if req.get("t_pub") == 0.0 else req
    r = ls.core.on_rearm(req, ls.t)  # type: ignore[arg-type]
    assert not r["ok"] and why in r["result"]
    # a request from 5 s ago (delayed, replayed) is no permission either
    r = ls.core.on_rearm({"v": 1, "seq": 0, "t_pub": ls.t - 5.0, "id": "old"}, ls.t)
    assert not r["ok"] and "old" in r["result"]
    assert ls.core.latched is not None


# The allowlist as UR documents it (ur_modern_driver robot_state.h, Universal_Robots_
# Client_Library datatypes.h / safetyModeAllowsExecution): written out here, not taken
# from robot_iface.ur_modes.
CB2_RUNNING = 0
CB3_RUNNING, CB3_NORMAL, CB3_REDUCED = 7, 1, 2


@pytest.mark.parametrize("version", ["1.7", "1.8"])
@pytest.mark.parametrize("robot_mode", [*range(0, 11), -1, 0.5, math.nan])
def test_cb2_only_running_mode_streams(version: str, robot_mode: float) -> None:
    ls = LockStep(version)
    ls.model.robot_mode = robot_mode
    ls.tick()
    ok = robot_mode == CB2_RUNNING
    assert ls.states[-1]["motion_allowed"] is ok
    assert ls.command([0.1, 0, 0, 0, 0, 0]) is ok
    assert (len(ls.tick()) == 1) is ok


@pytest.mark.parametrize("robot_mode", [0, 3, 4, 5, 6, 7, 8])
@pytest.mark.parametrize("safety_mode", [*range(1, 14), 7.5])
def test_cb3_streams_only_running_and_normal_or_reduced(robot_mode: int,
                                                        safety_mode: float) -> None:
    ls = LockStep("3.2")
    ls.model.robot_mode, ls.model.safety_mode = robot_mode, safety_mode
    ls.tick()
    ok = robot_mode == CB3_RUNNING and safety_mode in (CB3_NORMAL, CB3_REDUCED)
    st = ls.states[-1]
    assert st["motion_allowed"] is ok
    assert (st["robot_mode"], st["safety_mode"]) == (
        robot_mode, safety_mode if safety_mode == int(safety_mode) else None)
    assert ls.command([0.1, 0, 0, 0, 0, 0]) is ok


def test_cb2_1_6_has_no_robot_mode_and_never_streams() -> None:
    ls = LockStep("1.6")
    ls.tick()
    assert ls.states[-1]["motion_allowed"] is False
    assert "robot mode missing" in ls.states[-1]["robot_reason"]
    assert not ls.command([0.1, 0, 0, 0, 0, 0])


def test_lockstep_a_stop_seen_only_in_a_backlog_still_latches() -> None:
    ls = LockStep("3.2")
    ls.tick()
    moving_then(ls, [0.2, 0, 0, 0, 0, 0], 3)
    ls.command([0.2, 0, 0, 0, 0, 0])
    ls.model.protective_stop(ls.t + 0.001)
    p1 = ls.model.packet(ls.t + DT)
    ls.model.clear_stop(ls.t + 1.5 * DT)
    p2 = ls.model.packet(ls.t + 2 * DT)  # normal again, read in the same chunk
    out = ls.core.on_bytes(p1 + p2, ls.t + 2 * DT + 0.0005)
    assert [s["motion_allowed"] for s in out.states] == [False, False]
    assert out.lines == ["stopj(8.000000)\n"]


def test_rtde_core_latches_on_its_modes_too() -> None:
    core = UrRtdeCore(CommandGuard(UR10_QD_MAX, DT, 3, 8.0), UrSettings())
    q = [0.0] * 6
    core.on_connect(1.0)
    st, _ = core.on_sample(q, q, 1.0, 1.0, 7, 1)
    assert st is not None and st["motion_allowed"]
    st, _ = core.on_sample(q, q, 1.008, 1.008, 7, 3)
    assert st is not None and not st["motion_allowed"]
    st, _ = core.on_sample(q, q, 1.016, 1.016)  # modes not read: no motion
    assert st is not None and "safety mode missing" in st["robot_reason"]


# ---------------------------------------------------------------------------
# ur-rtde (optional backend): its core in lock-step; the library itself is not installed


def test_rtde_core_streams_and_stops_like_cb2() -> None:
    model = FakeUrModel(t0=0.0)
    guard = CommandGuard(UR10_QD_MAX, DT, 3, 8.0)
    core = UrRtdeCore(guard, UrSettings(speedj_t=0.04, accel=8.0, stop_accel=8.0))
    assert core.on_connect(0.0) == []
    seq = 0
    actions = []
    for n in range(1, 40):
        t = n * DT
        model.step(t)
        state, action = core.on_sample(model.q, model.qd, t, t + 0.0005, 7, 1)
        assert state is not None and state["source"] == "ur-rtde"
        assert state["q"] == pytest.approx(model.q)
        actions.append(action)
        if action is not None and action[0] == "speedj":
            model.on_line(ur_script.speedj(action[1], 8.0, 0.04), t + 0.001)
        elif action is not None:
            model.on_line(ur_script.stopj(8.0), t + 0.001)
        if n < 20:
            core.on_command({"v": 1, "seq": seq, "t_pub": t, "qd": [0.3, 0, 0, 0, 0, 0],
                             "algorithm": "x", "mode": "run", "reason": "",
                             "t_state": state["t_meas"]}, t + 0.002)
            seq += 1
    kinds = [a[0] if a else None for a in actions]
    assert kinds[0] is None and kinds[1:20] == ["speedj"] * 19
    assert kinds[20:22] == ["speedj", "stopj"]  # 3 ticks after the last command
    assert set(kinds[22:]) == {None}
    assert actions[5][1] == pytest.approx((0.3, 0, 0, 0, 0, 0))
    assert model.stats.program_end_stops == 0


def test_rtde_core_publishes_only_fresh_finite_samples() -> None:
    core = UrRtdeCore(CommandGuard(UR10_QD_MAX, DT, 3, 8.0), UrSettings())
    q = [0.0] * 6
    assert core.on_sample(q, q, 1.0, 1.0) == (None, None)  # not connected
    core.on_connect(1.0)
    assert core.on_sample(q, q, 1.0, 1.0)[0] is not None
    assert core.on_sample(q, q, 1.0, 1.008) == (None, None)  # the robot clock stood still
    assert core.on_sample([0.0, math.nan, 0, 0, 0, 0], q, 1.016, 1.016) == (None, None)
    assert core.on_sample([0.0] * 5, q, 1.016, 1.016) == (None, None)
    assert core.counts["stale_samples"] == 1 and core.counts["malformed_samples"] == 2
    assert core.expired(1.0 + core.s.state_timeout_s + 0.01)


def test_rtde_backend_without_the_library_says_how_to_install_it(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # import fails
    args = parse_ur_args([])
    args.backend = "ur-rtde"
    assert run_rtde(config.load(), args) == 2
    assert "pip install ur-rtde" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# Settings


def parse_ur_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_ur_arguments(p)
    return p.parse_args(argv)


def test_settings_defaults_follow_the_config() -> None:
    cfg = config.load()
    core, link = settings_from(cfg, parse_ur_args([]))
    ticks = cfg.robot_iface.command_timeout_ticks
    assert core.speedj_t == pytest.approx((ticks + 2) / cfg.controller.rate_hz)
    assert core.accel == cfg.controller.max_joint_acceleration_rad_s2
    assert core.version is None
    assert (link.host, link.port, link.script_port) == (cfg.robot_iface.host, 30003, None)
    core, link = settings_from(cfg, parse_ur_args(
        ["--ur-port", "30013", "--ur-script-port", "30002", "--ur-version", "3.1",
         "--speedj-t", "0.05"]))
    assert (link.port, link.script_port, core.version, core.speedj_t) == (
        30013, 30002, "3.1", 0.05)


@pytest.mark.parametrize("argv, key, expected", [
    (["--speedj-t", "0.004"], "--speedj-t", "> 0.008"),  # not longer than a tick
    (["--speedj-t", "0.5"], "--speedj-t", "<= 0.2"),
    (["--ur-accel", "0"], "--ur-accel", "> 0"),
    (["--ur-stop-accel", "nan"], "--ur-stop-accel", "a number"),
    (["--ur-state-timeout", "0.01"], "--ur-state-timeout", "> 0.016"),
    (["--ur-port", "70000"], "--ur-port", "a TCP port"),
])
def test_settings_errors_name_the_option(argv: list[str], key: str, expected: str) -> None:
    with pytest.raises(ConfigError) as e:
        settings_from(config.load(), parse_ur_args(argv))
    assert e.value.key == key and expected in e.value.expected


def test_backoff_doubles_to_the_maximum_and_resets() -> None:
    b = Backoff(0.05, 0.3)
    assert [b.next() for _ in range(5)] == [0.05, 0.1, 0.2, 0.3, 0.3]
    b.reset()
    assert b.next() == 0.05


# ---------------------------------------------------------------------------
# Over loopback: fake controller + zenoh router + the backend as its own process


class Cell:
    """The test's side of a running backend: zenoh client + a scripted controller."""

    def __init__(self, router: str, fake: FakeUrServer, procs: ProcessManager,
                 extra: list[str] | None = None, robot: str = "ur10",
                 standalone: bool = False) -> None:
        self.fake = fake
        self.robot = robot
        self.session = bus.open_session(config.ZenohConfig(router=router))
        self.states: list[tuple[float, dict]] = []  # (monotonic receive time, payload)
        self.status: list[dict] = []
        self._q: queue.SimpleQueue[dict] = queue.SimpleQueue()
        self.qd: list[float] | None = None
        self.raw_next: bytes | None = None
        self.last_cmd_mono: float | None = None
        self.seq = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.subs = [
            self.session.declare_subscriber(topics.joint_state(robot), self._on_state),
            self.session.declare_subscriber(topics.robot_status(robot), self._on_status),
        ]
        self.pub = self.session.declare_publisher(topics.joint_velocity_cmd(robot))
        self.ctl = threading.Thread(target=self._control, daemon=True)
        self.ctl.start()
        opts = ["--router", router, "--ur-host", "127.0.0.1", "--ur-port", str(fake.port),
                "--ur-backoff-max", "0.2", *(extra or [])]
        argv = ([PY, "-m", "robot_iface.ur_cb2", *opts] if standalone
                else proxgate_argv("robot", "--backend", "ur-cb2", *opts))
        self.proc: Proc = procs.start("robot-ur-cb2", argv)

    def _on_state(self, sample: Any) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self._lock:
            self.states.append((time.monotonic(), msg))
        self._q.put(msg)

    def _on_status(self, sample: Any) -> None:
        with self._lock:
            self.status.append(json.loads(sample.payload.to_bytes()))

    def _control(self) -> None:
        """Answer each joint state with the current command, like the controller."""
        while not self._stop.is_set():
            try:
                st_msg = self._q.get(timeout=0.05)
            except queue.Empty:
                continue
            if self.raw_next is not None:
                self.pub.put(self.raw_next.replace(b"T_STATE", repr(st_msg["t_meas"]).encode()))
                self.raw_next = None
            qd = self.qd
            if qd is None:
                continue
            msg = {"v": 1, "seq": self.seq, "t_pub": time.time(), "qd": qd,
                   "algorithm": "test", "mode": "run", "reason": "",
                   "t_state": st_msg["t_meas"]}
            self.seq += 1
            self.pub.put(topics.dumps(msg))
            self.last_cmd_mono = time.monotonic()

    def wait_for(self, pred, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if pred():
                return
            time.sleep(0.01)
        raise AssertionError(f"timed out waiting for {what}; backend log so far:\n"
                             f"{self.proc.log()[-3000:]}")

    def n_states(self) -> int:
        with self._lock:
            return len(self.states)

    def states_between(self, t0: float, t1: float) -> list[dict]:
        with self._lock:
            return [m for t, m in self.states if t0 <= t <= t1]

    def last_status(self) -> dict:
        with self._lock:
            return self.status[-1]

    def terminate(self) -> tuple[int, str]:
        """SIGTERM the backend; its exit code and log."""
        self.proc.signal(signal.SIGTERM)
        rc = self.proc.wait(timeout=10)
        return rc, self.proc.log()

    def close(self) -> None:
        self._stop.set()
        self.ctl.join(timeout=2)
        self.proc.stop()
        for s in self.subs:
            s.undeclare()
        self.pub.undeclare()
        self.session.close()


@pytest.fixture
def cell(zenoh_router: Router, procs: ProcessManager, request: pytest.FixtureRequest
         ) -> Iterator[Cell]:
    opts = getattr(request, "param", {})
    with FakeUrServer(version=opts.get("version", "1.8"), port=0,
                      read_only=opts.get("read_only", False),
                      script_port=opts.get("script_port", False)) as fake:
        extra = list(opts.get("extra", []))
        if opts.get("script_port"):
            extra += ["--ur-script-port", str(fake.script_port)]
        # `proxgate robot --backend ur-cb2`, or the module alone (same code path)
        c = Cell(zenoh_router.endpoint, fake, procs, extra,
                 standalone=opts.get("standalone", False))
        try:
            yield c
        finally:
            c.close()


def test_backend_streams_stops_reconnects_and_stops_on_shutdown(cell: Cell) -> None:
    fake = cell.fake
    # 1. connects and publishes the controller's joint state at the packet rate
    cell.wait_for(lambda: cell.n_states() >= 20, 15.0, "joint state")
    t0 = time.monotonic()
    sent0 = fake.packets_sent
    time.sleep(1.0)
    sent = fake.packets_sent - sent0
    time.sleep(0.1)
    burst = cell.states_between(t0, t0 + 1.0)
    # one state per packet: the publisher's seq advanced once per packet sent (a loaded
    # machine may delay states or zenoh drop some on the way; none is invented)
    assert sent >= 50  # 125 from the fake's thread, fewer if this process is starved
    assert abs((burst[-1]["seq"] - burst[0]["seq"] + 1) - sent) <= 10
    assert len(burst) >= 0.5 * sent
    s = burst[-1]
    assert s["source"] == "ur-cb2" and s["v"] == 1 and s["ur_version"] == "1.8"
    q, _ = fake.snapshot()
    assert s["q"] == pytest.approx(q, abs=1e-6)  # the fake is at rest
    seqs = [m["seq"] for m in burst]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert fake.received() == []  # nothing is sent before a command comes

    # 2. commands become well-formed speedj lines, one per tick
    qd = [0.1, -0.05, 0.0, 0.0, 0.02, -0.1]
    q_start, _ = fake.snapshot()
    t_cmd = time.monotonic()
    cell.qd = qd
    time.sleep(1.0)
    cell.qd = None
    t_last = time.monotonic()
    time.sleep(0.02)  # the controller thread may be publishing its last command
    last_cmd = cell.last_cmd_mono
    assert last_cmd is not None
    cell.wait_for(lambda: fake.received("stopj", since=last_cmd), 2.0, "stopj")
    lines = fake.received("speedj", since=t_cmd)
    assert len(lines) >= 25, len(lines)  # (fewer than 125 when the machine is loaded)
    for r in lines:
        v, a, t = speedj_values(r.text)
        assert v == pytest.approx(qd, abs=1e-6)
        assert a == 8.0 and t == pytest.approx(0.04)
    gaps = np.diff([r.t for r in lines])
    assert float(np.median(gaps)) == pytest.approx(DT, abs=0.002)  # the tick rate
    q_end, _ = fake.snapshot()
    moved = np.array(q_end) - q_start
    for i, v in enumerate(qd):  # qd for as long as the speedj lines held it, at most 1 s
        if v == 0.0:
            assert moved[i] == 0.0
        else:
            assert 0.5 * len(lines) * DT <= moved[i] / v <= 1.2, (i, moved[i], v)

    # 3. commands stopped: stopj within 3 ticks (+ scheduling margin) of the last one
    # (a loaded machine can delay commands by more than 3 ticks mid-stream: each such
    # gap correctly ends in a stopj too, so take the one after the last command)
    stop = fake.received("stopj", since=last_cmd)[0]
    assert stop.t - last_cmd <= 3 * DT + 0.08, stop.t - last_cmd
    assert stop.t - lines[-1].t < 0.04  # before the last speedj's t ran out
    assert stop.t <= t_last + 3 * DT + 0.08
    assert float(STOPJ_RE.match(stop.text)[1]) == 8.0
    assert fake.received("speedj", since=stop.t) == []
    cell.wait_for(lambda: not fake.model.moving, 1.0, "the arm at rest")
    st = cell.last_status()
    assert st["backend"] == "ur-cb2" and st["connected"] and st["guard"]["timeouts"] >= 1

    # 4. the controller drops the connection while the arm moves: no state while down,
    #    stopj first on reconnection, then the stream resumes
    cell.qd = [0.05, 0, 0, 0, 0, 0]
    cell.wait_for(lambda: len(fake.received("speedj", since=stop.t)) > 20, 3.0, "motion")
    conns = fake.connections
    old_conn = max(r.conn for r in fake.received())
    t_drop = time.monotonic()
    fake.drop_connections(down_for=0.6)
    cell.wait_for(lambda: fake.connections > conns, 10.0, "reconnection")
    t_back = time.monotonic()
    assert t_back - t_drop >= 0.55
    during = cell.states_between(t_drop + 0.05, t_drop + 0.55)
    assert during == [], f"{len(during)} joint states published while disconnected"
    cell.wait_for(lambda: len(fake.received("speedj", since=t_back)) > 20, 5.0,
                  "speedj after reconnection")
    # lines on the new connection (the old one may have carried one more before closing)
    after_conn = [r for r in fake.received(since=t_drop) if r.conn > old_conn]
    assert after_conn[0].cmd.kind == "stopj", [r.text for r in after_conn[:3]]
    assert cell.states_between(t_back, time.monotonic())
    st = cell.last_status()
    assert st["counts"]["disconnects"] >= 1 and st["counts"]["connects"] >= 2

    # 5. shutdown while moving: stopj, clean exit
    t_term = time.monotonic()
    rc, err = cell.terminate()
    assert rc == 0, err
    stops = fake.received("stopj", since=t_term)
    assert stops, err
    assert "connection lost" in err and "reconnect" in err
    assert "Traceback" not in err


def test_backend_survives_stalls_and_garbage(cell: Cell) -> None:
    fake = cell.fake
    cell.wait_for(lambda: cell.n_states() >= 20, 15.0, "joint state")
    # garbage in the stream: resynchronised, state keeps coming on the same connection
    conns = fake.connections
    fake.inject(b"\x00\x00\x03\x2c" + b"\xff" * 50 + b"junk" * 100)
    time.sleep(0.5)
    t = time.monotonic()
    time.sleep(0.3)
    assert len(cell.states_between(t, t + 0.3)) >= 25
    cell.wait_for(lambda: cell.last_status()["stream"]["resyncs"] >= 1, 2.0, "resync count")
    assert fake.connections == conns
    assert all(math.isfinite(x) for m in cell.states_between(0, time.monotonic())
               for x in m["q"] + m["qd"])
    # the controller stalls with the connection open: timeout, no state, reconnect
    t_stall = time.monotonic()
    fake.stall(0.5)
    cell.wait_for(lambda: fake.connections > conns, 5.0, "reconnection after the stall")
    assert cell.states_between(t_stall + 0.05, t_stall + 0.45) == []
    cell.wait_for(lambda: cell.states_between(t_stall + 0.5, time.monotonic()), 5.0,
                  "state after the stall")
    # malformed commands over zenoh are counted, never sent
    cell.raw_next = (b'{"v":1,"seq":5,"t_pub":0,"qd":[NaN,0,0,0,0,0],"algorithm":"x",'
                     b'"mode":"run","reason":"","t_state":T_STATE}')
    cell.wait_for(lambda: cell.last_status()["guard"]["rejected"]["non_finite"] >= 1, 3.0,
                  "the NaN command counted")
    assert fake.received() == []
    rc, err = cell.terminate()
    assert rc == 0 and "Traceback" not in err
    assert "no valid packet" in err


@pytest.mark.parametrize("cell", [
    {"version": "3.2", "read_only": True, "script_port": True},
    {"version": "3.0", "extra": ["--ur-version", "3.1"], "standalone": True},
], indirect=True, ids=["cb3-3.2-read-only-port+script-port", "cb3-3.0"])
def test_backend_cb3_layouts_and_separate_script_port(cell: Cell) -> None:
    fake = cell.fake
    version = fake.model.layout.version
    cell.wait_for(lambda: cell.n_states() >= 10, 15.0, "joint state")
    assert cell.states[-1][1]["ur_version"] == version
    t0 = time.monotonic()
    cell.qd = [0.0, 0.0, 0.1, 0.0, 0.0, 0.0]
    cell.wait_for(lambda: len(fake.received("speedj", since=t0)) >= 30, 5.0, "speedj")
    cell.qd = None
    cell.wait_for(lambda: fake.received("stopj", since=t0), 2.0, "stopj")
    ports = {r.port for r in fake.received(since=t0)}
    assert ports == ({"script"} if fake.read_only else {"state"})
    assert fake.model.stats.ignored == 0
    qs = [m["q"][2] for m in cell.states_between(t0, time.monotonic())]
    assert max(qs) - min(qs) > 0.01  # the backend saw the motion it commanded


def run_rearm(router: str, timeout: float = 3.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(proxgate_argv("robot-rearm", "--router", router, "--timeout",
                                        str(timeout)),
                          cwd=REPO, capture_output=True, text=True, timeout=60)


def test_backend_protective_stop_ends_the_stream_until_rearmed(
        cell: Cell, zenoh_router: Router) -> None:
    fake = cell.fake
    cell.wait_for(lambda: cell.n_states() >= 10, 15.0, "joint state")
    # this "controller" answers every state with a run command and ignores motion_allowed:
    # the worst case, only the robot interface keeps the arm still
    cell.qd = [0.1, 0.0, 0.0, 0.0, 0.0, 0.0]
    t_go = time.monotonic()
    cell.wait_for(lambda: len(fake.received("speedj", since=t_go)) > 20, 5.0, "motion")
    t_stop = time.monotonic()
    fake.protective_stop()
    cell.wait_for(lambda: fake.received("stopj", since=t_stop), 2.0, "stopj after the stop")
    after = fake.received(since=t_stop)
    stop_at = next(i for i, r in enumerate(after) if r.cmd.kind == "stopj")
    # at most the line answering the packet before the stop was still on its way: the
    # backend's answer to the first packet with the stop is stopj, then silence
    assert stop_at <= 1, [r.text for r in after[:4]]
    assert after[stop_at].t - t_stop <= DT + 0.08
    cell.wait_for(lambda: cell.states[-1][1]["motion_allowed"] is False, 2.0,
                  "motion_allowed false")
    # CB2 1.8 (the paper's UR10): the protective stop is robot mode SECURITY_STOPPED (4)
    assert "security_stopped (4)" in cell.states[-1][1]["robot_reason"]
    st = cell.last_status()
    assert "security_stopped (4)" in st["safety"]["latched"]
    # the re-arm is refused while the robot is stopped
    r = run_rearm(zenoh_router.endpoint, 2.0)
    assert r.returncode == 1 and "refused" in r.stderr and "security_stopped" in r.stderr
    # the pendant clears the stop: commands keep coming, nothing is sent, nothing moves
    fake.clear_stop()
    t_clear = time.monotonic()
    q0, _ = fake.snapshot()
    time.sleep(0.6)
    assert fake.received("speedj", since=t_stop + 0.1) == []
    q1, _ = fake.snapshot()
    assert q1 == q0
    assert cell.last_status()["counts"]["cmd_while_latched"] > 20
    assert cell.states[-1][1]["motion_allowed"] is False
    # re-armed: the stream resumes and the arm moves
    r = run_rearm(zenoh_router.endpoint)
    assert r.returncode == 0, r.stderr
    assert "armed" in r.stderr
    cell.wait_for(lambda: len(fake.received("speedj", since=t_clear)) > 20, 5.0,
                  "speedj after the re-arm")
    cell.wait_for(lambda: fake.snapshot()[0][0] > q1[0] + 0.005, 5.0, "the arm moving")
    assert cell.states[-1][1]["motion_allowed"] is True
    cell.qd = None
    rc, err = cell.terminate()
    assert rc == 0 and "Traceback" not in err
    assert "robot not ready to move" in err and "re-arm request" in err


def test_rearm_without_a_robot_interface_says_so(zenoh_router: Router) -> None:
    r = run_rearm(zenoh_router.endpoint, 0.5)
    assert r.returncode == 1 and "no answer from the robot interface" in r.stderr


def test_backend_stalled_stream_gets_stopj_on_the_open_link(cell: Cell) -> None:
    fake = cell.fake
    cell.wait_for(lambda: cell.n_states() >= 10, 15.0, "joint state")
    cell.qd = [0.1, 0.0, 0.0, 0.0, 0.0, 0.0]
    t_go = time.monotonic()
    cell.wait_for(lambda: len(fake.received("speedj", since=t_go)) > 20, 5.0, "motion")
    conns = fake.connections
    old_conn = max(r.conn for r in fake.received())
    t_stall = time.monotonic()
    fake.stall(0.6)
    cell.wait_for(lambda: fake.received("stopj", since=t_stall), 2.0, "stopj on the stall")
    stop = fake.received("stopj", since=t_stall)[0]
    assert stop.conn == old_conn  # on the connection that stalled, before it was closed
    assert fake.connections == conns
    # speedj_t - 1 tick after the last packet, plus scheduling on a loaded machine
    assert stop.t - t_stall <= 0.04 - DT + 0.08, stop.t - t_stall
    cell.wait_for(lambda: fake.connections > conns, 5.0, "reconnection after the stall")
    cell.qd = None
    rc, err = cell.terminate()
    assert rc == 0 and "stalled with the link up: sent stopj" in err


def test_rearm_option_errors_name_the_option() -> None:
    r = subprocess.run(proxgate_argv("robot-rearm", "--timeout", "0"), cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "--timeout: expected a number of seconds in (0, 60], got 0.0" in r.stderr


def test_fake_ur_command_line_protective_stop_on_sigusr1(procs: ProcessManager) -> None:
    proc = procs.start("fake-ur", [PY, "-m", "robot_iface.fake_ur", "--version", "3.2",
                                   "--port", "0"])
    m = proc.wait_for(r"listening on 127\.0\.0\.1:(\d+); SIGUSR1: protective stop", 30)
    with socket.create_connection(("127.0.0.1", int(m[1])), timeout=5) as s:
        s.settimeout(5)
        parser = ur_rt.RTStreamParser()

        def modes() -> set[float]:
            pkts: list[ur_rt.RTPacket] = []
            while len(pkts) < 5:
                pkts += parser.feed(s.recv(65536))
            return {float(p.values["safety_mode"]) for p in pkts[-3:]}

        assert modes() == {1.0}  # normal
        proc.signal(signal.SIGUSR1)
        deadline = time.monotonic() + 5
        while modes() != {3.0} and time.monotonic() < deadline:
            pass
        assert modes() == {3.0}  # protective stop
        proc.signal(signal.SIGUSR2)
        deadline = time.monotonic() + 5
        while modes() != {1.0} and time.monotonic() < deadline:
            pass
        assert modes() == {1.0}
    proc.signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0
