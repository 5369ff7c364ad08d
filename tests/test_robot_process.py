"""`proxgate robot --backend pybullet` as a process over zenoh (router on a free port):
state every tick, truth, status, motion on command, the watchdog stop, bad commands
counted and dropped, contacts, liveliness and SIGTERM."""

from __future__ import annotations

import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import SLOWDOWN, Collector, proxgate_argv

from common import topics

ROBOT = "ur10"
Q0 = [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory) -> Path:
    # a metal block beside the forearm's outer half: hit when the shoulder pans 0.12 rad
    # positive from Q0, clear of the whole arm when it pans negative
    f = tmp_path_factory.mktemp("scn") / "block.yaml"
    f.write_text(yaml.safe_dump({
        "name": "block-test", "duration_s": 60, "arm": {"q0": Q0},
        "obstacles": [{"name": "block", "material": "metal", "shape": "box",
                       "size": [0.1, 0.1, 0.3], "pos": [0.279, 0.287, 0.70],
                       "rpy": [0.0, 0.0, 0.8]}],
    }))
    return f


@pytest.fixture(scope="module")
def robot(module_procs, zenoh_router, zenoh_session, scenario_file):
    cols = {name: Collector(zenoh_session, key) for name, key in (
        ("state", topics.joint_state(ROBOT)), ("truth", topics.world_truth(ROBOT)),
        ("status", topics.robot_status(ROBOT)), ("contacts", topics.contacts(ROBOT)),
        ("obstacles", topics.world_obstacles(ROBOT)),
        ("clearance", topics.world_clearance(ROBOT)))}
    proc = module_procs.start("robot", proxgate_argv(
        "robot", "--backend", "pybullet", "--router", zenoh_router.endpoint,
        "--scenario", str(scenario_file)))
    cols["state"].wait_for(lambda k, p: True, timeout=60 * SLOWDOWN, what="joint state")
    pub = zenoh_session.declare_publisher(topics.joint_velocity_cmd(ROBOT))
    r = {"proc": proc, "pub": pub, "session": zenoh_session, **cols}
    r["sender"] = Sender(r)
    yield r
    pub.undeclare()
    for c in cols.values():
        c.close()


class Sender:
    """Commands the way the controller does: one per received state, answering it."""

    def __init__(self, robot):
        self.r = robot
        self.seq = 0
        self.last_seq = None
        self.last_t_state = None

    def put(self, payload: dict | bytes) -> None:
        self.r["pub"].put(payload if isinstance(payload, bytes) else topics.dumps(payload))

    def cmd(self, qd, t_state: float, seq: int | None = None, mode: str = "run") -> dict:
        if seq is None:
            seq = self.seq
            self.seq += 1
        return {"v": 1, "seq": seq, "t_pub": time.time(), "qd": list(qd),
                "algorithm": "test", "mode": mode, "reason": "", "t_state": t_state}

    def stream(self, qd, seconds: float, until=None) -> None:
        """Answer every new state with ``qd`` for ``seconds`` (or until ``until()``)."""
        end = time.monotonic() + seconds
        seen = None
        while time.monotonic() < end and not (until and until()):
            js = self.r["state"].payloads()[-1]
            if js["seq"] != seen:
                seen = js["seq"]
                c = self.cmd(qd, js["t_meas"])
                self.put(c)
                self.last_seq, self.last_t_state = c["seq"], js["t_meas"]
            time.sleep(0.002)


def _latest(col: Collector) -> dict:
    return col.payloads()[-1]


def _status_after(robot, t: float, timeout: float = 5.0) -> dict:
    return robot["status"].wait_for(lambda k, p: p["t_pub"] > t, timeout * SLOWDOWN,
                                    "a robot/status")


def test_1_liveliness_token_while_running(robot):
    replies = list(robot["session"].liveliness().get(topics.alive(ROBOT, "robot"),
                                                     timeout=5.0))
    keys = [str(r.ok.key_expr) for r in replies if r.ok is not None]
    assert keys == [topics.alive(ROBOT, "robot")]


def test_2_state_every_tick_truth_and_status(robot):
    t0 = time.time()
    time.sleep(1.5)
    states = [p for t, _, p in robot["state"].items() if t > t0 + 0.2]
    seqs = [p["seq"] for p in states]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "a tick without its state"
    span = states[-1]["t_meas"] - states[0]["t_meas"]
    rate = (len(states) - 1) / span
    assert 110 < rate < 130, rate  # 125 Hz
    dts = np.diff([p["t_meas"] for p in states])
    assert np.median(dts) == pytest.approx(0.008, abs=0.001)
    js = states[-1]
    assert js["source"] == "pybullet" and len(js["q"]) == 6 and len(js["qd"]) == 6
    assert np.allclose(js["q"], Q0, atol=2e-3)  # at rest where the scenario put it

    truths = [p for t, _, p in robot["truth"].items() if t > t0 + 0.2]
    trate = (len(truths) - 1) / (truths[-1]["t_pub"] - truths[0]["t_pub"])
    assert 85 < trate < 110, trate  # sensors.rate_hz = 100
    tr = truths[-1]
    assert set(tr["sensors"]) == {str(i) for i in range(1, 12)}
    for s in tr["sensors"].values():
        assert s["material"] in ("metal", "none")
        assert s["distance_mm"] is None or 0 <= s["distance_mm"] <= 200

    status = [p for t, _, p in robot["status"].items() if t > t0 + 0.2]
    srate = (len(status) - 1) / (status[-1]["t_pub"] - status[0]["t_pub"])
    assert 7 < srate < 13, srate
    st = status[-1]
    assert st["backend"] == "pybullet" and st["scenario"] == "block-test"
    assert st["watchdog"] == "waiting" and st["guard"]["accepted"] == 0
    assert st["loop"]["ticks"] > 100

    # world/obstacles at 10 Hz: the scenario's block as the file placed it
    obs = [p for t, _, p in robot["obstacles"].items() if t > t0 + 0.2]
    orate = (len(obs) - 1) / (obs[-1]["t_pub"] - obs[0]["t_pub"])
    assert 7 < orate < 13, orate
    (block,) = obs[-1]["obstacles"]
    assert (block["name"], block["shape"], block["size_m"]) == ("block", "box", [0.1, 0.1, 0.3])
    assert np.allclose(block["position"], [0.279, 0.287, 0.70], atol=1e-6)
    # rpy (0, 0, 0.8): a turn of 0.8 rad about z
    assert np.allclose(block["orientation"], [0.0, 0.0, np.sin(0.4), np.cos(0.4)], atol=1e-6)


def test_3_moves_when_commanded(robot):
    s: Sender = robot["sender"]
    before = _status_after(robot, time.time())["guard"]
    q_start = _latest(robot["state"])["q"][0]
    t0 = time.time()
    s.stream([-0.5, 0, 0, 0, 0, 0], 1.0)
    states = [p for t, _, p in robot["state"].items() if t > t0]
    # at the commanded speed (the arm follows within a tick or two), the other joints still
    at_speed = [p for p in states if abs(p["qd"][0] + 0.5) < 0.01]
    assert len(at_speed) > 25
    assert all(abs(p["qd"][i]) < 0.01 for p in states for i in range(1, 6))
    # moved by what its speed over those ticks adds up to (one state per 8 ms tick; on a
    # loaded machine the loop may skip ticks and the watchdog may slow the arm between
    # late commands, which is its job, so the distance is not checked against wall time)
    moved = q_start - states[-1]["q"][0]
    ticks = states[-1]["seq"] - states[0]["seq"] + 1
    assert ticks == len(states)
    assert moved > 0.1
    assert moved == pytest.approx(-sum(p["qd"][0] for p in states) * 0.008, abs=0.01)
    st = _status_after(robot, t0 + 0.5)
    assert st["guard"]["accepted"] - before["accepted"] > 50
    # the only commands dropped, if any, answered a state that was too old on arrival
    grew = {k for k, v in st["guard"]["rejected"].items() if v > before["rejected"][k]}
    assert grew <= {"stale"}
    assert any(p["watchdog"] == "active" and p["qd_cmd"][0] == pytest.approx(-0.5)
               and p["tcp_speed_m_s"] > 0.1 for t, _, p in robot["status"].items() if t > t0)


def test_4_stops_by_the_watchdog_when_commands_stop(robot):
    s: Sender = robot["sender"]
    before = _status_after(robot, time.time())["guard"]
    s.stream([0.3, 0, 0, 0, 0, 0], 0.3)
    t_last = time.time()
    q_at_stop = _latest(robot["state"])["q"][0]
    stopped = robot["state"].wait_for(
        lambda k, p: p["t_meas"] > t_last and abs(p["qd"][0]) < 1e-3, 2.0 * SLOWDOWN,
        "a state at rest")
    # 3 ticks at speed, then 0.3 rad/s shed at 8 rad/s^2: ~0.06 s; allow scheduling slack
    assert stopped["t_meas"] - t_last < 0.5 * SLOWDOWN
    assert stopped["q"][0] - q_at_stop < 0.06
    st = _status_after(robot, stopped["t_pub"])
    assert st["watchdog"] == "stopped" and st["qd_cmd"] == [0.0] * 6
    assert st["guard"]["timeouts"] > before["timeouts"]
    time.sleep(0.3)
    assert abs(_latest(robot["state"])["q"][0] - stopped["q"][0]) < 2e-3  # stays put


def test_5_malformed_commands_are_counted_and_do_not_move_the_arm(robot):
    s: Sender = robot["sender"]
    before = _status_after(robot, time.time())["guard"]
    q0 = _latest(robot["state"])["q"]
    def fresh() -> float:
        return _latest(robot["state"])["t_meas"]
    first_state = robot["state"].payloads()[0]["t_meas"]

    bad = [
        lambda: b"\x00\x01 not json",
        lambda: (b'{"v": 1, "seq": 100000, "t_pub": 0, "qd": [NaN, 0, 0, 0, 0, 0], '
                 b'"mode": "run", "t_state": ' + repr(fresh()).encode() + b"}"),
        lambda: s.cmd([0.5, 0, 0], fresh()),                               # shape
        # a repeat of an early, accepted command (seq 0, its old state): not the newest
        # sent one, which the guard may itself have rejected on a loaded machine
        lambda: s.cmd([0.5, 0, 0, 0, 0, 0], first_state, seq=0),          # repeated
        lambda: s.cmd([0.5, 0, 0, 0, 0, 0], fresh() - 1.0),   # answers an old state
        lambda: s.cmd([50.0, 0, 0, 0, 0, 0], fresh()),        # far over the limit
        lambda: {**s.cmd([0.5, 0, 0, 0, 0, 0], fresh()), "v": 7},  # unknown version
        lambda: {**s.cmd([0.5, 0, 0, 0, 0, 0], fresh()), "mode": "turbo"},
    ]
    for b in bad:
        s.put(b())
    time.sleep(0.3)
    after = _status_after(robot, time.time())["guard"]
    diff = {k: after["rejected"][k] - before["rejected"][k] for k in after["rejected"]}
    assert diff == {"malformed": 1, "version": 1, "shape": 1, "non_finite": 1, "mode": 1,
                    "out_of_order": 1, "stale": 1, "future": 0, "over_limit": 1}
    assert after["accepted"] == before["accepted"]
    assert after["state"] == "stopped"
    assert np.allclose(_latest(robot["state"])["q"], q0, atol=2e-3)
    assert robot["proc"].alive()


def test_6_contacts_are_published_with_force(robot):
    s: Sender = robot["sender"]
    t0 = time.time()

    def touching() -> bool:
        return any(t > t0 for t, _, _ in robot["contacts"].items())

    s.stream([0.6, 0, 0, 0, 0, 0], 4.0 * SLOWDOWN, until=touching)
    assert touching(), "the arm never reached the block"
    msg = [p for t, _, p in robot["contacts"].items() if t > t0][0]
    assert msg["v"] == 1 and msg["contacts"]
    c = msg["contacts"][0]
    assert c["obstacle"] == "block" and c["material"] == "metal"
    assert c["link"].endswith("_link") and c["normal_force_n"] >= 0.0
    assert math.isfinite(c["position"][0])
    s.stream([0.6, 0, 0, 0, 0, 0], 0.3)  # keep pushing
    forces = [ct["normal_force_n"] for t, _, p in robot["contacts"].items() if t > t0
              for ct in p["contacts"]]
    assert max(forces) > 1.0
    st = _status_after(robot, time.time())
    assert st["contact_ticks"] > 0
    # world/clearance: one per tick (the joint state's t_pub), the block's gap to the arm;
    # the contact's link, at no clearance, on the contact's ticks
    clear = {p["t_pub"]: p for _, _, p in robot["clearance"].items()}
    states = [p["t_meas"] for t, _, p in robot["state"].items() if t > t0]
    assert sum(ts in clear for ts in states) >= 0.9 * len(states)
    touched = {p["t_pub"]: {ct["link"] for ct in p["contacts"]}
               for t, _, p in robot["contacts"].items() if t > t0}
    both = [ts for ts in touched if ts in clear]
    assert both
    for ts in both:
        (c,) = clear[ts]["clearance"]
        assert c["obstacle"] == "block" and c["link"] in touched[ts]
        assert c["clearance_m"] <= 1e-3, c
    first = robot["clearance"].items()[0][2]["clearance"][0]  # at q0, clear of it
    assert first["clearance_m"] > 0.01, first


def test_7_sigterm_exits_cleanly_and_the_token_goes(robot):
    proc = robot["proc"]
    proc.signal(signal.SIGTERM)
    assert proc.wait(timeout=10 * SLOWDOWN) == 0
    assert "stopped after" in proc.log()
    time.sleep(0.3)
    replies = list(robot["session"].liveliness().get(topics.alive(ROBOT, "robot"),
                                                     timeout=2.0))
    assert not [r for r in replies if r.ok is not None]
