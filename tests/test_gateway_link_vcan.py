"""The CAN link on vcan0 (in the VM: ``scripts/vcan-run .venv/bin/python -m pytest -q -m vcan
-p no:cacheprovider tests/test_gateway_link_vcan.py``): the gateway's receive loop (in
this process, on its own raw socket, publishing into a recorder) and ``proxgate
firmware-sim`` (a process) run while the interface is taken down and up with `ip link`,
then while error frames are injected on it. Never skipped: no vcan0 is a failure."""

from __future__ import annotations

import argparse
import json
import queue
import socket
import struct
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import SLOWDOWN, proxgate_argv

from common import config, topics
from firmware_sim.board import with_factory_baselines
from gateway import canerr
from gateway.canio import open_can
from gateway.cli import _loop
from gateway.core import Gateway
from protocol import codec

BOARDS = (3,)  # one board: the VM runs Python ~17-180x slower than the host
SEED = 5
CAN_ERR_FLAG = 0x20000000


class Recorder:
    def __init__(self) -> None:
        self.got: list[tuple[float, str, dict]] = []
        self.lock = threading.Lock()

    def get(self, key: str) -> Any:
        rec = self

        class P:
            def put(self, raw: bytes) -> None:
                with rec.lock:
                    rec.got.append((time.monotonic(), key, json.loads(raw)))
        return P()

    def health(self, board: int, since: float = 0.0) -> list[tuple[float, dict]]:
        k = topics.health(ROBOT, board)
        with self.lock:
            return [(t, p) for t, kk, p in self.got if kk == k and t >= since]

    def prox(self, board: int, since: float = 0.0) -> list[tuple[float, dict]]:
        k = topics.proximity(ROBOT, board)
        with self.lock:
            return [(t, p) for t, kk, p in self.got if kk == k and t >= since]

    def wait(self, pred: Any, timeout: float, what: str) -> float:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return time.monotonic()
            time.sleep(0.02)
        raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


class Stop:
    def __init__(self) -> None:
        self.ev = threading.Event()

    def is_set(self) -> bool:
        return self.ev.is_set()


ROBOT = config.load().robot


def ip_link(state: str) -> None:
    subprocess.run(["ip", "link", "set", "vcan0", state], check=True)


def inject_error_frame(class_bits: int, data: bytes = bytes(8)) -> None:
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
        s.bind(("vcan0",))
        s.send(struct.pack("=IB3x8s", CAN_ERR_FLAG | class_bits, 8, data))


@pytest.fixture
def stack(tmp_path: Path) -> Any:
    if not Path("/sys/class/net/vcan0").exists():
        pytest.fail("no vcan0 here: run in the VM via scripts/vcan-run")
    ip_link("up")
    cfg0 = config.load(overrides={"can": {"interface": "socketcan", "channel": "vcan0"}})
    given = with_factory_baselines(cfg0, SEED)
    data = yaml.safe_load(Path(cfg0.path).read_text())
    for b in data["boards"]:
        cal = given.board(b["id"]).calibration
        b.setdefault("calibration", {}).update(cap_baseline_ff=cal.cap_baseline_ff,
                                               ind_baseline=cal.ind_baseline)
    data["can"] = {"interface": "socketcan", "channel": "vcan0"}
    cfg_path = tmp_path / "config.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    cfg = config.load(cfg_path)
    ids = [base + b for b in cfg.board_ids
           for base in (codec.DATA_BASE, codec.STATUS_BASE, codec.ACK_BASE)]
    io = open_can(cfg.can, ids)
    gw = Gateway(cfg, t0=time.monotonic())
    gw.wall_offset = time.time() - time.monotonic()
    rec = Recorder()
    stop = Stop()
    args = argparse.Namespace(duration=None, status_every=0)
    errors: list[BaseException] = []

    def loop() -> None:
        try:
            _loop(args, gw, io, rec, queue.SimpleQueue(), stop, time.monotonic(),
                  reopen=lambda: open_can(cfg.can, ids))
        except BaseException as e:  # noqa: BLE001 - reported by the test
            errors.append(e)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    print("link test: gateway loop started", flush=True)
    log = (tmp_path / "fw.log").open("w")
    fw = subprocess.Popen(proxgate_argv("firmware-sim", "--config", str(cfg_path),
                                        "--boards", ",".join(map(str, BOARDS)),
                                        "--seed", str(SEED)),
                          stdout=log, stderr=subprocess.STDOUT)
    try:
        yield gw, rec, fw, errors, th
    finally:
        stop.ev.set()
        fw.terminate()
        try:
            fw.wait(30 * SLOWDOWN)
        except subprocess.TimeoutExpired:
            fw.kill()
        th.join(30 * SLOWDOWN)
        io.close()
        log.close()
        ip_link("up")


def all_ok(rec: Recorder, since: float) -> bool:
    return all(any(p["state"] == "ok" for _, p in rec.health(b, since)) for b in BOARDS)


@pytest.mark.vcan
def test_link_down_and_up_on_vcan0_while_the_firmware_runs(stack: Any) -> None:
    gw, rec, fw, errors, th = stack
    rec.wait(lambda: all_ok(rec, 0.0), 120 * SLOWDOWN, "the boards ok")
    print("link test: boards ok; ip link set vcan0 down", flush=True)
    t_down = time.monotonic()
    ip_link("down")
    rec.wait(lambda: all(any(p["reason"] == "link_down" for _, p in rec.health(b, t_down))
                         for b in BOARDS), 10 * SLOWDOWN, "every board lost (link_down)")
    t_lost = max(min(t for t, p in rec.health(b, t_down) if p["reason"] == "link_down")
                 for b in BOARDS)
    time.sleep(2.0)
    assert gw.link_state == "link_down" and th.is_alive() and not errors
    # nothing ok while the link is down
    assert all(p["state"] != "ok" for b in BOARDS for _, p in rec.health(b, t_lost))
    assert all(p["health"] != "ok" for b in BOARDS for _, p in rec.prox(b, t_lost))
    t_up = time.monotonic()
    print("link test: lost published; ip link set vcan0 up", flush=True)
    ip_link("up")
    rec.wait(lambda: all_ok(rec, t_up), 60 * SLOWDOWN, "the boards ok after the link is up")
    assert th.is_alive() and not errors, errors
    assert fw.poll() is None, "the firmware simulator did not survive the link loss"
    wall_up = t_up + (time.time() - time.monotonic())
    for b in BOARDS:
        t_ok, h = next((t, p) for t, p in rec.health(b, t_up) if p["state"] == "ok")
        # ok on fresh frames: the last valid frame it names came after the link was back
        assert h["t_last_frame"] is not None and h["t_last_frame"] >= wall_up
    s = gw.stats(time.monotonic())["can"]
    assert s["link"] == "up" and s["link_downs"] == {"link_down": 1}
    # the reaction's bound: lost within a receive-loop turn of the kernel's report (the VM
    # is slow: SLOWDOWN x the host's 5 ms poll period, plus the ip command)
    assert t_lost - t_down < 1.0 * SLOWDOWN


@pytest.mark.vcan
def test_injected_error_frames_on_vcan0(stack: Any) -> None:
    gw, rec, fw, errors, th = stack
    rec.wait(lambda: all_ok(rec, 0.0), 120 * SLOWDOWN, "the boards ok")
    print("error frame test: boards ok; injecting", flush=True)
    t0 = time.monotonic()
    inject_error_frame(canerr.CAN_ERR_CRTL, bytes((0, canerr.CAN_ERR_CRTL_TX_PASSIVE, 0, 0,
                                                   0, 0, 0, 0)))
    rec.wait(lambda: any(p["bus_state"] == "error_passive" for _, p in rec.health(3, t0)),
             10 * SLOWDOWN, "error_passive in health")
    t1 = time.monotonic()
    inject_error_frame(canerr.CAN_ERR_BUSOFF)
    rec.wait(lambda: all(any(p["reason"] == "bus_off" for _, p in rec.health(b, t1))
                         for b in BOARDS), 10 * SLOWDOWN, "every board lost (bus_off)")
    # vcan keeps delivering the boards' frames (a real controller would be off the bus):
    # the first valid one ends the bus-off, the restart frame too; boards ok on fresh frames
    inject_error_frame(canerr.CAN_ERR_RESTARTED)
    t2 = time.monotonic()
    rec.wait(lambda: all_ok(rec, t2), 60 * SLOWDOWN, "the boards ok after the restart")
    # the boards may be ok again (a valid frame ends the bus-off) before the gateway has
    # read the restart frame itself: wait for its count too
    end = time.monotonic() + 10 * SLOWDOWN
    while "restarted" not in gw.stats(time.monotonic())["can"]["errors"] \
            and time.monotonic() < end:
        time.sleep(0.05)
    s = gw.stats(time.monotonic())["can"]
    assert s["errors"]["bus_off"] == 1 and s["errors"]["error_passive"] == 1
    assert s["errors"].get("restarted") == 1 and s["errors"]["controller_problem"] == 1, s
    assert s["link_downs"] == {"bus_off": 1}
    assert th.is_alive() and not errors
