"""``proxgate gateway``, the daemon shell, natively (no SocketCAN needed).

- as a subprocess: --help, config and CAN errors, the systemd notify protocol (READY,
  WATCHDOG, STOPPING), the liveliness token and a clean exit on SIGTERM;
- in this process over python-can's ``virtual`` bus (in-process only), against the
  firmware simulator's board core: proximity, health, stats and a command round trip on
  a real zenoh router.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import socket
import threading
import time
from pathlib import Path

import pytest
from conftest import SLOWDOWN, Collector, FirmwareThread, ProcessManager, Router, proxgate_argv

from common import config, topics
from firmware_sim.board import Firmware
from firmware_sim.faults import Fault
from gateway import baselines
from gateway import cli as gwcli

CFG = config.load()
ROBOT = CFG.robot


def test_help_is_complete(procs: ProcessManager) -> None:
    p = procs.start("help", proxgate_argv("gateway", "--help"))
    assert p.wait(60 * SLOWDOWN) == 0
    out = p.log()
    for opt in ("--config", "--router", "--can", "--duration", "--status-every"):
        assert opt in out
    assert "gateway/command/<board>" in out and "systemd" in out


def test_config_error_names_the_option(procs: ProcessManager) -> None:
    p = procs.start("bad-can", proxgate_argv("gateway", "--can", "vcan0"))
    assert p.wait(60 * SLOWDOWN) == 2
    assert "config error" in p.log() and "INTERFACE:CHANNEL" in p.log()


def test_can_open_failure_exits_1_with_reason(procs: ProcessManager,
                                              zenoh_router: Router) -> None:
    p = procs.start("no-can", proxgate_argv("gateway", "--can", "socketcan:nosuchcan0",
                                            "--router", zenoh_router.endpoint))
    assert p.wait(60 * SLOWDOWN) == 1
    assert "cannot open CAN socketcan:nosuchcan0" in p.log()


def test_systemd_ready_watchdog_stopping_and_sigterm(procs: ProcessManager,
                                                    zenoh_router: Router, zenoh_session,
                                                    tmp_path: Path) -> None:
    sock_path = str(tmp_path / "notify.sock")
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(sock_path)
    ns.settimeout(60 * SLOWDOWN)
    p = procs.start("gateway", proxgate_argv(
        "gateway", "--can", "virtual:idle", "--router", zenoh_router.endpoint,
        "--state-dir", str(tmp_path)),
        env={"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "200000"})
    try:
        got: list[str] = []
        while not any(m.startswith("READY=1") for m in got):
            got.append(ns.recv(4096).decode())
        # the liveliness token is declared before READY; the router may learn of it a
        # moment after that, so an empty first answer is asked again (about 1 run in 10)
        keys: list[str] = []
        end = time.monotonic() + 10.0 * SLOWDOWN
        while not keys and time.monotonic() < end:
            replies = zenoh_session.liveliness().get(topics.alive(ROBOT, "gateway"),
                                                     timeout=2.0)
            keys = [str(r.ok.key_expr) for r in replies if r.ok is not None]
            if not keys:
                time.sleep(0.1)
        assert keys == [topics.alive(ROBOT, "gateway")]
        # WatchdogSec: pinged from the receive loop, at least every half interval
        t0 = time.monotonic()
        pings = 0
        while pings < 5:
            if ns.recv(4096).decode() == "WATCHDOG=1":
                pings += 1
        assert time.monotonic() - t0 < 5.0 * SLOWDOWN
        p.signal(signal.SIGTERM)
        rest = []
        while "STOPPING=1" not in rest:
            rest.append(ns.recv(4096).decode())
        assert p.wait(30 * SLOWDOWN) == 0
        assert "proxgate gateway: stopped" in p.log()
    finally:
        ns.close()


def test_shell_over_virtual_bus_with_the_firmware_core(zenoh_router: Router,
                                                       zenoh_session, tmp_path: Path) -> None:
    channel = f"gw-shell-{zenoh_router.port}"
    fw = Firmware(CFG, seed=3, boards=[3, 4], faults=[Fault(4, "silent", 1.5, None)])
    # the boards' baselines, stored as a calibration stores them, loaded by the shell
    baselines.save(tmp_path / baselines.FILE_NAME, ROBOT, {
        b: baselines.StoredBaseline(*fw.boards[b].factory_baseline()) for b in (3, 4)})
    fwt = FirmwareThread(fw, channel)
    fwt.fw.boards[3].truth_source = lambda t: (None, "none") if t < 1.0 else (100.0, "human")
    col = Collector(zenoh_session, f"proxgate/{ROBOT}/**")
    args = argparse.Namespace(config=None, router=zenoh_router.endpoint,
                              can=f"virtual:{channel}", duration=4.5, status_every=1.0,
                              state_dir=str(tmp_path))
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}

    def operator() -> None:
        # a command request once the board has been seen, like `proxgate calibrate` would
        col.wait_for(lambda k, p: k == topics.proximity(ROBOT, 3) and p.get("health") == "ok",
                     timeout=10.0, what="an ok proximity message of board 3")
        zenoh_session.put(topics.gateway_command(ROBOT, 3), json.dumps(
            {"v": 1, "seq": 11, "t_pub": time.time(), "command": "set_rate", "value": 50}))
        zenoh_session.put(topics.gateway_command(ROBOT, 3), b"{broken")

    op = threading.Thread(target=operator, daemon=True)
    try:
        fwt.thread.start()
        op.start()
        assert gwcli.run(args) == 0
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
        fwt.close()
        time.sleep(0.3)
        col.close()
    op.join(5)
    prox3 = [p for p in col.payloads(topics.proximity(ROBOT, 3))]
    assert len(prox3) > 100
    assert [p["seq"] for p in prox3] == list(range(prox3[0]["seq"],
                                                   prox3[0]["seq"] + len(prox3)))
    seen = [p for p in prox3 if p["health"] == "ok" and p["distance_mm"] is not None]
    assert seen, "board 3 never saw its object"
    tail = seen[-50:]
    assert all(p["material"] == "human" for p in tail)
    assert all(abs(p["distance_mm"] - 100.0) < 3.0 for p in tail)
    for p in prox3:
        assert p["t_pub"] >= p["t_rx"] - 1e-3
        assert set(p) >= {"v", "seq", "t_pub", "board", "t_rx", "counter", "distance_mm",
                          "material", "approach_speed_mm_s", "cap_ff", "ind_shift_ppm",
                          "sensor_flags", "health"}
    # board 4 falls silent at 1.5 s: stale at once, lost 1.5 s after its last heartbeat
    states4 = [p["state"] for p in col.payloads(topics.health(ROBOT, 4))]
    assert "ok" in states4
    i_ok = states4.index("ok")
    assert "stale" in states4[i_ok:] and "lost" in states4[i_ok:]
    assert states4.index("stale", i_ok) < states4.index("lost", i_ok)
    stats = col.payloads(topics.gateway_stats(ROBOT))
    assert len(stats) >= 3
    assert stats[-1]["frames_per_s"]["3"] == pytest.approx(50.0, abs=15.0)  # after set_rate
    acks = col.payloads(topics.key(ROBOT, "gateway", "command_ack", 3))
    results = sorted((a["result"], a["request_seq"]) for a in acks)
    assert ("ok", 11) in results and ("rejected", None) in results
    ok = next(a for a in acks if a["result"] == "ok")
    assert ok["command"] == "set_rate" and ok["value"] == 50
    assert math.isfinite(ok["latency_s"]) and ok["latency_s"] >= 0
