"""proxgate monitor: the pure MonitorState (staleness, liveliness, malformed counting,
rendering) and one `proxgate monitor --once --json` run against a real router."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from conftest import free_port
from hypothesis import given, settings
from hypothesis import strategies as st
from rich.console import Console

from common import bus, topics
from common.config import ZenohConfig
from proxgate.monitor import STALE_AFTER_S, MonitorState, render_snapshot

R = "ur10"
BOARDS = [(1, "upper_arm_px"), (2, "upper_arm_py"), (3, "upper_arm_nx")]


def prox(board: int, seq: int, t: float, d: float | None = 80.0, mat: str = "human") -> bytes:
    return topics.dumps({"v": 1, "seq": seq, "t_pub": t, "board": board, "t_rx": t,
                         "counter": seq % 16, "distance_mm": d, "material": mat,
                         "approach_speed_mm_s": 12.0, "cap_ff": 30.0, "ind_shift_ppm": 1.0,
                         "sensor_flags": [], "health": "ok"})


def health(board: int, state: str, t: float, reason: str = "") -> bytes:
    return topics.dumps({"v": 1, "seq": 0, "t_pub": t, "board": board, "state": state,
                         "reason": reason, "since": t, "t_last_frame": t,
                         "board_state": "operational", "fw_version": "1.0",
                         "temperature_c": 30.0, "board_errors": 0})


def ctrl_status(t: float, mode: str = "run") -> bytes:
    return topics.dumps({"v": 1, "seq": 0, "t_pub": t, "mode": mode, "reason": "",
                         "algorithm": "vac+qp+fuzzy+vlim", "tank_energy_j": 1.25,
                         "stiffness_n_m": 1000.0, "damping_ns_m": 180.0,
                         "damping_ratio": 0.9, "qp_status": "solved", "qp_ok": True,
                         "qp_active": ["obstacle:3"], "nearest_mm": 80.0,
                         "nearest_material": "human", "nearest_board": 3})


def joints(t: float) -> bytes:
    return topics.dumps({"v": 1, "seq": 0, "t_pub": t, "t_meas": t, "q": [0.0] * 6,
                         "qd": [0.1, -0.2, 0.0, 0.0, 0.05, 0.0], "source": "pybullet"})


def robot_status(t: float) -> bytes:
    return topics.dumps({"v": 1, "seq": 0, "t_pub": t, "backend": "pybullet",
                         "watchdog": "active", "tcp_speed_m_s": 0.21})


def cmd(t: float) -> bytes:
    return topics.dumps({"v": 1, "seq": 0, "t_pub": t, "qd": [0.1] * 6, "algorithm": "vac",
                         "mode": "run", "reason": "", "t_state": t})


def text(state: MonitorState, t: float) -> str:
    c = Console(width=140, height=60, record=True, color_system=None)  # the full layout
    c.print(state.render(t))
    return c.export_text()


def line_with(out: str, needle: str) -> str:
    return next(line for line in out.splitlines() if needle in line)


def test_board_data_rate_and_staleness_when_the_publisher_stops():
    s = MonitorState(R, BOARDS, rate_window_s=2.0)
    for i in range(50):  # a young stream: the rate is over its life so far
        t = 8.0 + i * 0.01
        s.ingest(topics.proximity(R, 1), prox(1, i, t), t)
    assert s.snapshot(8.5)["boards"]["1"]["rate_hz"] == pytest.approx(100.0, rel=0.02)
    for i in range(50, 301):  # 100 Hz until t = 11.0 on board 1, then it stops
        t = 8.0 + i * 0.01
        assert s.ingest(topics.proximity(R, 1), prox(1, i, t), t)
    snap = s.snapshot(11.0)
    b1 = snap["boards"]["1"]
    assert b1["seen"] and not b1["stale"] and b1["distance_mm"] == 80.0
    assert b1["material"] == "human" and b1["health"] == "ok"
    assert b1["rate_hz"] == pytest.approx(100.0, abs=0.6)
    assert s.snapshot(12.0)["boards"]["1"]["rate_hz"] == pytest.approx(50.0, abs=0.6)
    assert snap["boards"]["2"] == {**snap["boards"]["2"], "seen": False, "stale": True}
    assert "STALE" not in line_with(text(s, 11.05), "upper_arm_px")
    limit = STALE_AFTER_S["proximity"]
    assert not s.snapshot(11.0 + limit - 0.01)["boards"]["1"]["stale"]
    late = s.snapshot(11.0 + limit + 0.01)["boards"]["1"]
    assert late["stale"] and late["age_s"] == pytest.approx(limit + 0.01)
    assert s.snapshot(20.0)["boards"]["1"]["rate_hz"] == 0.0
    out = text(s, 20.0)
    row1 = line_with(out, "upper_arm_px")
    assert "STALE" in row1 and "80.0" in row1  # last value kept, clearly marked
    assert "no data" in line_with(out, "upper_arm_py")


def test_health_topic_wins_and_goes_stale_on_its_own_period():
    s = MonitorState(R, BOARDS)
    s.ingest(topics.proximity(R, 2), prox(2, 0, 1.0), 1.0)
    s.ingest(topics.health(R, 2), health(2, "fault", 1.0, "crc"), 1.0)
    b = s.snapshot(1.1)["boards"]["2"]
    assert b["health"] == "fault" and b["health_reason"] == "crc" and not b["health_stale"]
    assert "crc" in text(s, 1.1)
    assert s.snapshot(1.0 + STALE_AFTER_S["health"] + 0.1)["boards"]["2"]["health_stale"]


def test_controller_command_and_robot_sections():
    s = MonitorState(R, BOARDS)
    for i in range(10):
        t = 5.0 + i * 0.008
        s.ingest(topics.controller_status(R), ctrl_status(t), t)
        s.ingest(topics.joint_velocity_cmd(R), cmd(t), t)
        s.ingest(topics.joint_state(R), joints(t), t)
    s.ingest(topics.robot_status(R), robot_status(5.05), 5.05)
    s.ingest(topics.gateway_stats(R), topics.dumps({"v": 1, "seq": 0, "t_pub": 5.0,
                                                     "frames_total": 12345,
                                                     "kernel_drops": 7}), 5.0)
    snap = s.snapshot(5.1)
    assert snap["gateway"]["frames_total"] == 12345 and not snap["gateway"]["stale"]
    assert "12345 frames, kernel drops 7" in text(s, 5.1)
    c = snap["controller"]
    assert (c["mode"], c["algorithm"], c["tank_energy_j"], c["stiffness_n_m"],
            c["damping_ns_m"], c["qp_status"]) == ("run", "vac+qp+fuzzy+vlim", 1.25, 1000.0,
                                                  180.0, "solved")
    assert not c["stale"] and snap["command"]["mode"] == "run"
    r = snap["robot"]
    assert r["qd"] == [0.1, -0.2, 0.0, 0.0, 0.05, 0.0] and r["tcp_speed_m_s"] == 0.21
    assert r["watchdog"] == "active" and not r["stale"] and not r["status_stale"]
    out = text(s, 5.1)
    for needle in ("1.250", "1000.0", "180.0", "solved", "obstacle:3", "active", "0.210",
                   "+0.100 -0.200"):
        assert needle in out, needle
    later = s.snapshot(5.1 + 2.0)
    assert later["controller"]["stale"] and later["robot"]["stale"]
    assert later["robot"]["status_stale"]
    assert "STALE (last run)" in line_with(text(s, 7.1), "mode / algorithm")
    assert "STALE (last active)" in line_with(text(s, 7.1), "watchdog")
    assert "STALE" not in line_with(text(s, 5.1), "mode / algorithm")


def test_task_status_shows_the_current_goal():
    s = MonitorState(R, BOARDS)
    assert s.snapshot(1.0)["task"]["seen"] is False
    s.ingest(topics.task_status(R), topics.dumps({
        "v": 1, "seq": 3, "t_pub": 1.0, "goal_id": "place-2", "status": "stopped",
        "reason": "board 6 lost", "remaining_rad": 1.25, "queued": ["x"]}), 1.0)
    t = s.snapshot(1.1)["task"]
    assert (t["goal_id"], t["status"], t["reason"], t["remaining_rad"], t["queued"]) == \
        ("place-2", "stopped", "board 6 lost", 1.25, ["x"])
    assert "place-2 stopped 1.25 rad  board 6 lost" in line_with(text(s, 1.1), "goal")
    # a status without its goal id is malformed: counted, not shown
    assert not s.ingest(topics.task_status(R), topics.dumps({"v": 1, "seq": 4, "t_pub": 1.2,
                                                              "status": "active"}), 1.2)
    assert s.snapshot(1.3)["task"]["goal_id"] == "place-2"


def test_liveliness_appear_disappear_marks_that_publishers_data_stale_at_once():
    s = MonitorState(R, BOARDS)
    snap = s.snapshot(0.0)
    assert snap["processes"]["gateway"] == {"alive": False, "since": None, "seen": False}
    s.liveliness(topics.alive(R, "gateway"), True, 1.0)
    s.liveliness(topics.alive(R, "router"), True, 1.0)
    s.liveliness(topics.alive(R, "monitor"), True, 1.0)
    s.liveliness(topics.alive("other-robot", "controller"), True, 1.0)  # not ours
    s.ingest(topics.proximity(R, 3), prox(3, 0, 1.9), 1.9)
    snap = s.snapshot(2.0)
    assert snap["processes"]["gateway"] == {"alive": True, "since": 1.0, "seen": True}
    assert snap["processes"]["monitor"]["alive"]
    assert not snap["processes"]["controller"]["seen"]
    assert not snap["boards"]["3"]["stale"]
    s.liveliness(topics.alive(R, "gateway"), False, 2.01)
    snap = s.snapshot(2.02)  # age 0.12 s, well within the limit, but the gateway is gone
    assert snap["processes"]["gateway"] == {"alive": False, "since": 2.01, "seen": True}
    assert snap["boards"]["3"]["stale"]
    out = text(s, 2.02)
    assert re.search(r"gateway\s+GONE", out) and re.search(r"controller\s+not seen", out)
    s.liveliness(topics.alive(R, "gateway"), True, 3.0)  # back: fresh data counts again
    s.ingest(topics.proximity(R, 3), prox(3, 1, 3.0), 3.0)
    assert not s.snapshot(3.01)["boards"]["3"]["stale"]


@pytest.mark.parametrize("key,payload,kind", [
    (topics.proximity(R, 1), b"not json", "proximity"),
    (topics.proximity(R, 1), b"[1, 2]", "proximity"),
    (topics.proximity(R, 1), json.dumps({"v": 2, "seq": 0, "t_pub": 0, "board": 1}).encode(),
     "proximity"),
    (topics.proximity(R, 1), prox(2, 0, 0.0), "proximity"),  # board does not match the key
    (topics.proximity(R, "x"), prox(1, 0, 0.0), "proximity"),
    (topics.proximity(R, 1), prox(1, 0, 0.0).replace(b'"distance_mm":80.0',
                                                      b'"distance_mm":"near"'), "proximity"),
    (topics.proximity(R, 1), prox(1, 0, 0.0, d=-5.0), "proximity"),
    (topics.health(R, 1), health(1, "great", 0.0), "health"),
    (topics.joint_state(R), topics.dumps({"v": 1, "seq": 0, "t_pub": 0, "qd": [0.0] * 5}),
     "state"),
    (topics.joint_state(R), b'{"v":1,"seq":0,"t_pub":0,"qd":[NaN,0,0,0,0,0]}', "state"),
    (topics.controller_status(R), topics.dumps({"v": 1, "seq": 0, "t_pub": 0}), "controller"),
    (topics.controller_status(R), topics.dumps({"v": 1, "seq": 0, "t_pub": 0, "mode": "run",
                                                 "tank_energy_j": "full"}), "controller"),
    (topics.robot_status(R), topics.dumps({"v": 1, "seq": 0, "t_pub": 0,
                                            "tcp_speed_m_s": [1]}), "robot"),
])
def test_malformed_messages_are_counted_never_trusted(key, payload, kind):
    s = MonitorState(R, BOARDS)
    good = s.ingest(topics.proximity(R, 1), prox(1, 0, 1.0, d=150.0), 1.0)
    assert good
    assert s.ingest(key, payload, 1.01) is False
    snap = s.snapshot(1.02)
    assert snap["malformed"]["total"] == 1 and snap["malformed"]["by_topic"] == {kind: 1}
    assert snap["malformed"]["last"]["key"] == key
    assert snap["boards"]["1"]["distance_mm"] == 150.0  # the last good value, untouched
    assert snap["controller"]["seen"] is False and snap["robot"]["seen"] is False
    out = text(s, 1.02)
    assert "malformed 1" in out.splitlines()[0] and f"last on {key}" in out


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=5),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=5),
    max_leaves=12)
keys = st.sampled_from([topics.proximity(R, 1), topics.proximity(R, 99), topics.health(R, 2),
                        topics.controller_status(R), topics.joint_state(R),
                        topics.robot_status(R), topics.joint_velocity_cmd(R),
                        topics.gateway_stats(R), topics.key(R, "x", "y"), "elsewhere/a"])
fields = st.fixed_dictionaries({"v": st.sampled_from([1, 1, 2, "1"]),
                                "seq": st.integers(0, 5), "t_pub": st.floats(0, 10)},
                               optional={"board": st.sampled_from([1, 2, 99, "1", True]),
                                         "distance_mm": json_values, "material": json_values,
                                         "state": st.sampled_from(["ok", "lost", "bad", 3]),
                                         "mode": json_values, "qd": json_values,
                                         "tank_energy_j": json_values,
                                         "tcp_speed_m_s": json_values})


@settings(max_examples=120, deadline=None)
@given(st.lists(st.tuples(keys, st.one_of(fields.map(lambda d: json.dumps(d).encode()),
                                          st.binary(max_size=40)),
                          st.floats(0, 0.5)), max_size=30))
def test_property_never_crashes_and_every_sample_is_accounted_for(samples):
    s = MonitorState(R, BOARDS)
    t = 0.0
    ok = 0
    for key, payload, dt in samples:
        t += dt
        ok += s.ingest(key, payload, t)
    snap = s.snapshot(t + 0.1)
    foreign = sum(1 for k, _, _ in samples if not k.startswith("proxgate/"))
    assert snap["messages"] == ok
    assert snap["messages"] + snap["malformed"]["total"] + snap["foreign"] == len(samples)
    assert snap["foreign"] == foreign
    json.dumps(snap, allow_nan=False)  # the --json output is always valid JSON
    render_snapshot(snap)
    for b in snap["boards"].values():  # whatever got in is a trustworthy value
        d = b["distance_mm"]
        assert d is None or (isinstance(d, float) and math.isfinite(d) and d >= 0)


# ---------------------------------------------------------------------------
# one real run


def test_monitor_once_json_against_a_router(router):
    mon = subprocess.Popen([sys.executable, "-m", "proxgate.cli", "monitor", "--router",
                            router, "--once", "4", "--json"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with bus.open_session(ZenohConfig(router=router)) as s:
            up = threading.Event()
            lsub = s.liveliness().declare_subscriber(
                topics.alive(R, "monitor"),
                lambda x: up.set() if x.kind == zenoh.SampleKind.PUT else None, history=True)
            assert up.wait(20), "the monitor never declared its liveliness token"
            gw = s.liveliness().declare_token(topics.alive(R, "gateway"))
            s.put(topics.key(R, "proximity", 4), b"{broken")
            i = 0
            t_start = time.monotonic()
            while mon.poll() is None and time.monotonic() - t_start < 10:
                t = time.time()
                s.put(topics.proximity(R, 1), prox(1, i, t, d=55.5))
                if time.monotonic() - t_start < 0.3:  # board 2's publisher stops early
                    s.put(topics.proximity(R, 2), prox(2, i, t, d=None, mat="none"))
                if i % 10 == 0:
                    s.put(topics.controller_status(R), ctrl_status(t))
                    s.put(topics.joint_state(R), joints(t))
                    s.put(topics.robot_status(R), robot_status(t))
                i += 1
                time.sleep(0.01)
            lsub.undeclare()
            gw.undeclare()
        out, err = mon.communicate(timeout=20)
    finally:
        if mon.poll() is None:
            mon.kill()
            mon.wait()
    assert mon.returncode == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1
    snap = json.loads(lines[0])
    assert snap["router"]["connected"] is True
    b1, b2 = snap["boards"]["1"], snap["boards"]["2"]
    assert b1["distance_mm"] == 55.5 and not b1["stale"] and b1["rate_hz"] > 20
    assert b1["name"] == "upper_arm_px"  # from the config's boards
    assert b2["seen"] and b2["stale"] and b2["material"] == "none"
    assert not snap["boards"]["5"]["seen"]
    assert snap["controller"]["mode"] == "run" and snap["controller"]["tank_energy_j"] == 1.25
    assert snap["robot"]["watchdog"] == "active"
    assert snap["robot"]["qd"] == [0.1, -0.2, 0.0, 0.0, 0.05, 0.0]
    procs = snap["processes"]
    assert procs["router"]["alive"] and procs["gateway"]["alive"] and procs["monitor"]["alive"]
    assert not procs["controller"]["seen"]
    assert snap["malformed"] == {"total": 1, "by_topic": {"proximity": 1},
                                 "last": {**snap["malformed"]["last"],
                                          "key": topics.key(R, "proximity", 4)}}


def test_monitor_once_without_router_says_so_and_fails():
    r = subprocess.run([sys.executable, "-m", "proxgate.cli", "monitor", "--router",
                        f"tcp/127.0.0.1:{free_port()}", "--once", "0.5"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert "NOT CONNECTED" in r.stdout and "no data" in r.stdout
