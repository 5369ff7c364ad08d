"""proxgate firmware-sim: the real-time shell on python-can's virtual bus, in-process and
as a subprocess; ground truth from zenoh through a test router."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import defaultdict
from pathlib import Path

import can
import pytest

from common import bus as pbus
from common import config, topics
from firmware_sim import cli as fcli
from firmware_sim.board import Board
from protocol import codec, units
from proxgate.cli import build_parser

REPO = Path(__file__).resolve().parent.parent
CFG = config.load()
PROXGATE = [sys.executable, "-m", "proxgate.cli", "firmware-sim"]
TIMELINE = """
duration_s: 30
boards:
  3:
    - {t: 0.0, distance_mm: 15, material: human}
faults:
  - {board: 5, kind: bad-crc, at_s: 0.0}
"""


def args_for(*argv: str):
    return build_parser("firmware-sim").parse_args(["firmware-sim", *argv])


class Collector(threading.Thread):
    """Reads a virtual bus on its own thread; runs ``actions`` when their trigger holds."""

    def __init__(self, channel: str, actions=()):
        super().__init__(daemon=True)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.frames: list[can.Message] = []
        self.stop = threading.Event()
        self.actions = list(actions)

    def count(self, arb: int) -> int:
        return sum(1 for m in self.frames if m.arbitration_id == arb)

    def run(self) -> None:
        while not self.stop.is_set():
            m = self.bus.recv(timeout=0.05)
            if m is not None:
                self.frames.append(m)
            for a in list(self.actions):
                trigger, msg = a  # msg: one can.Message or a list sent back to back
                if trigger(self):
                    for m in msg if isinstance(msg, list) else [msg]:
                        self.bus.send(m)
                    self.actions.remove(a)

    def close(self) -> None:
        self.stop.set()
        self.join(5)
        self.bus.shutdown()


def command(bid: int, name: str, value: int, token: int) -> can.Message:
    arb, data = codec.encode_command(bid, name, value, token)
    return can.Message(arbitration_id=arb, data=data, is_extended_id=False)


def check_stream(frames: list[can.Message], boards, bad_crc_boards=()) -> dict:
    """Every board present with data and heartbeats, CRCs valid, counters +1."""
    data = defaultdict(list)
    status = defaultdict(list)
    acks = []
    for m in frames:
        b = m.arbitration_id & 0xF
        if b in bad_crc_boards and m.arbitration_id == codec.DATA_BASE + b:
            with pytest.raises(codec.DecodeError, match="crc"):
                codec.decode_message(m)
            data[b].append(None)
            continue
        f = codec.decode_message(m)
        if isinstance(f, codec.DataFrame):
            data[b].append(f)
        elif isinstance(f, codec.StatusFrame):
            status[b].append(f)
        elif isinstance(f, codec.AckFrame):
            acks.append(f)
    assert set(data) == set(boards) and set(status) == set(boards)
    for b in boards:
        if b in bad_crc_boards:
            continue
        cs = [f.counter for f in data[b]]
        assert all(codec.counter_delta(x, y) == 1 for x, y in zip(cs, cs[1:], strict=False)), b
        assert status[b][0].state == "boot"
        assert status[b][-1].state == "operational"
    return {"data": data, "status": status, "acks": acks}


def test_in_process_on_virtual_bus_with_commands(tmp_path, capsys):
    chan = f"fw-{uuid.uuid4().hex}"
    tl = tmp_path / "tl.yaml"
    tl.write_text(TIMELINE)
    col = Collector(chan, actions=[
        (lambda c: c.count(codec.DATA_BASE + 2) >= 30, command(2, "set_rate", 20, 11)),
        (lambda c: c.count(codec.DATA_BASE + 4) >= 30, command(4, "rebaseline", 0, 12)),
        # back to back: handled in the order sent
        (lambda c: c.count(codec.DATA_BASE + 6) >= 50,
         [command(6, "set_rate", 30, 13), command(6, "set_rate", 40, 14)]),
    ])
    col.start()
    try:
        rc = fcli.run(args_for("--can", f"virtual:{chan}", "--timeline", str(tl),
                               "--duration", "2.0", "--seed", "3"))
    finally:
        col.close()
    assert rc == 0
    res = check_stream(col.frames, range(1, 12), bad_crc_boards=(5,))
    acks = {a.token: a for a in res["acks"]}
    assert acks[11].result == "ok" and acks[11].value == 20 and acks[11].board == 2
    assert acks[12].command == "rebaseline" and acks[12].board == 4 and acks[12].value > 0
    order6 = [a.token for a in res["acks"] if a.board == 6]
    assert order6 == [13, 14]
    assert [s.rate_hz for s in res["status"][6]][-1] == 40
    n = {b: len(v) for b, v in res["data"].items()}
    # 100 Hz for ~1.9 s (loose: shared machine); board 2 at 20 Hz after ~0.4 s
    assert all(140 <= n[b] <= 200 for b in n if b not in (2, 6)), n
    assert n[2] < 100
    # the timeline's human at 15 mm on board 3, against that board's own baseline (same seed)
    base3 = Board(CFG.board(3), CFG.sensors, 3).model.baseline_raw(25.0)[0]
    cap3 = sum(f.cap_raw for f in res["data"][3]) / n[3]
    shift = units.cap_raw_to_ff(cap3) - units.cap_raw_to_ff(base3)
    assert shift == pytest.approx(420 * math.exp(-15 / 45), abs=3.0)
    err = capsys.readouterr().err
    assert "firmware-sim t=1s frames/s 1:" in err and "truth=timeline" in err


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_truth_from_zenoh_and_liveliness(capsys):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    zc = config.load(overrides={"zenoh": {"router": ep}}).zenoh
    chan = f"fw-{uuid.uuid4().hex}"
    router = pbus.open_session(zc, mode="router")
    pub_session = pbus.open_session(zc)
    pub = pub_session.declare_publisher(topics.world_truth("ur10"))
    alive = []
    col = Collector(chan)
    stop = threading.Event()

    def publisher():
        seq = 0
        while not stop.is_set():
            if col.count(codec.DATA_BASE + 3) >= 40:
                pub.put(topics.dumps({"v": 1, "seq": seq, "t_pub": time.time(), "sensors": {
                    "3": {"distance_mm": 10.0, "material": "human"},
                    "4": {"distance_mm": None, "material": "none"}}}))
                pub.put(b"not json")
                seq += 1
                if not alive:
                    alive.extend(str(r.ok.key_expr) for r in router.liveliness().get(
                        topics.alive("ur10", "*"), timeout=2.0) if r.ok is not None)
            time.sleep(0.02)

    col.start()
    th = threading.Thread(target=publisher, daemon=True)
    th.start()
    try:
        rc = fcli.run(args_for("--can", f"virtual:{chan}", "--router", ep, "--boards", "3,4",
                               "--duration", "2.5"))
    finally:
        stop.set()
        th.join(5)
        col.close()
        pub.undeclare()
        pub_session.close()
        router.close()
    assert rc == 0
    res = check_stream(col.frames, (3, 4))
    d3 = [f.cap_raw for f in res["data"][3]]
    before, after = d3[:30], d3[-30:]
    assert max(after) < min(before) - 1000  # 336 fF more: ~2500 counts fewer
    d4 = [f.cap_raw for f in res["data"][4]]
    assert abs(sum(d4[:30]) / 30 - sum(d4[-30:]) / 30) < 5
    assert topics.alive("ur10", "firmware-sim") in alive
    err = capsys.readouterr().err
    last = [ln for ln in err.splitlines() if "truth_bad=" in ln][-1]
    assert "truth=zenoh" in last
    stats = dict(kv.split("=") for kv in last.split() if kv.startswith("truth_"))
    assert int(stats["truth_msgs"]) > 10 and int(stats["truth_bad"]) > 10  # counted, dropped


def _run(*argv: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*PROXGATE, *argv], capture_output=True, text=True, timeout=timeout,
                          cwd=REPO)


def test_help_is_complete():
    r = _run("--help")
    assert r.returncode == 0
    for word in ("--timeline", "--boards", "--seed", "--duration", "--fault", "--can",
                 "--router", "--config", "silent", "freeze-counter", "bad-crc", "bad-dlc",
                 "babble", "sensor-error", "reboot", "world/truth", "SIGTERM"):
        assert word in r.stdout, word


@pytest.mark.parametrize("argv,needle", [
    (["--fault", "3:explode:1"], "--fault"),
    (["--fault", "12:silent:1"], "fault.board"),
    (["--boards", "1,99"], "--boards"),
    (["--duration", "0"], "--duration"),
    (["--config", "/nonexistent.yaml"], "/nonexistent.yaml"),
])
def test_bad_arguments_exit_2_with_the_key(argv, needle, tmp_path):
    r = _run("--can", "virtual:x", "--timeline", str(REPO / "configs/timelines/example.yaml"),
             *argv)
    assert r.returncode == 2, r.stderr
    assert "config error" in r.stderr and needle in r.stderr


def test_bad_timeline_exits_2_naming_file_and_key(tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text("boards: {3: [{t: 0, distance_mm: 10, material: wood}]}\n")
    r = _run("--can", "virtual:x", "--timeline", str(p))
    assert r.returncode == 2
    assert str(p) in r.stderr and "boards.3[0].material" in r.stderr


def test_unknown_can_interface_is_a_config_error_listing_the_interfaces():
    r = _run("--can", "nosuchiface:x", "--timeline",
             str(REPO / "configs/timelines/example.yaml"))
    assert r.returncode == 2 and "--can" in r.stderr and "nosuchiface:x" in r.stderr
    assert "socketcan" in r.stderr and "virtual" in r.stderr  # python-can's interfaces


def test_subprocess_duration_and_sigterm(tmp_path):
    tl = tmp_path / "tl.yaml"
    tl.write_text("boards: {3: [{t: 0, distance_mm: 50, material: metal}]}\n")
    r = _run("--can", "virtual:x", "--timeline", str(tl), "--duration", "1.5")
    assert r.returncode == 0
    assert "frames/s 1:" in r.stderr
    p = subprocess.Popen([*PROXGATE, "--can", "virtual:x", "--timeline", str(tl)], cwd=REPO,
                         stderr=subprocess.PIPE, text=True, env={**os.environ})
    try:
        line = ""
        deadline = time.monotonic() + 60
        while "frames/s" not in line and time.monotonic() < deadline:
            line = p.stderr.readline()
        assert "frames/s" in line
        # ~100 frames per board per second also in a subprocess alone on its bus
        counts = dict(kv.split(":") for kv in line.split("frames/s ")[1].split()
                      if kv[0].isdigit())
        assert all(int(v) >= 60 for v in counts.values()), line
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=10) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stderr.close()
