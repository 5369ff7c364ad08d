"""The CAN link going away and coming back, and the controller's error frames, without
SocketCAN: the core's reaction, and the receive loop's reopen with backoff over a fake
interface that fails as a raw socket does (ENETDOWN). tests/test_gateway_link_vcan.py
does the same on vcan0 with `ip link set vcan0 down/up` and injected error frames."""

from __future__ import annotations

import argparse
import errno
import json
import queue

import can
import pytest

from common import config, topics
from gateway import canerr
from gateway.cli import REOPEN_MAX_S, REOPEN_MIN_S, _loop
from gateway.core import Gateway
from protocol import codec, units

CFG = config.load()
BOARDS = (3, 4)
BASE = (units.cap_raw_to_ff(units.cap_ff_to_raw(8000.0)), float(units.NOMINAL_IND_RAW))
CAN_ERR_FLAG = 0x20000000


class Boards:
    """Data at 100 Hz, heartbeats at 2 Hz, of BOARDS, from t0 on."""

    def __init__(self) -> None:
        self.cnt = dict.fromkeys(BOARDS, 0)
        self.scnt = dict.fromkeys(BOARDS, 0)

    def frames(self, t0: float, t1: float) -> list[tuple[float, int, bytes]]:
        out = []
        k = 0
        while t0 + 0.01 * k < t1 - 1e-9:
            t = t0 + 0.01 * k
            for b in BOARDS:
                if k % 50 == 0:
                    out.append((t, *codec.encode_status(b, "operational", "1.0.0", 25.0, 0,
                                                        self.scnt[b])))
                    self.scnt[b] = (self.scnt[b] + 1) % 15
                out.append((t + 0.001, *codec.encode_data(b, units.cap_ff_to_raw(8000.0),
                                                          units.NOMINAL_IND_RAW, 0,
                                                          self.cnt[b])))
                self.cnt[b] = (self.cnt[b] + 1) % 15
            k += 1
        return out


def msgs(frames: list[tuple[float, int, bytes]]) -> list[can.Message]:
    return [can.Message(timestamp=t, arbitration_id=a, data=d, is_extended_id=False)
            for t, a, d in frames]


def error_frame(t: float, class_bits: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=class_bits, is_error_frame=True,
                       data=data, is_extended_id=False)


def health(out: list, board: int) -> list[dict]:
    return [p for k, p in out if k == topics.health(CFG.robot, board)]


def started() -> tuple[Gateway, Boards]:
    gw = Gateway(CFG, t0=0.0, baselines=dict.fromkeys(BOARDS, BASE))
    src = Boards()
    for m in msgs(src.frames(0.0, 1.0)):
        gw.on_message(m)
    gw.poll(1.0)
    assert all(gw.health_state(b) == "ok" for b in BOARDS)
    return gw, src


# --------------------------------------------------------------------------- the core


def test_link_down_makes_every_board_lost_at_once_and_only_fresh_frames_bring_them_back():
    gw, src = started()
    out = gw.on_link_down(1.0, "link_down")
    for b in CFG.board_ids:
        (h,) = health(out, b)
        assert (h["state"], h["reason"], h["link"]) == ("lost", "link_down", "link_down")
    out = gw.on_link_up(1.5, "link_down")
    assert all(health(out, b)[0]["state"] != "ok" for b in BOARDS)
    # nothing from before the loss counts: not ok until a fresh data frame
    assert all(gw.health_state(b) != "ok" for b in BOARDS)
    assert all(p["state"] != "ok" for k, p in gw.poll(1.52) if "/health/" in k)
    first_ok: dict[int, dict] = {}
    for m in msgs(src.frames(1.52, 2.5)):
        for k, p in gw.on_message(m) + gw.poll(m.timestamp):
            if "/health/" in k and p["state"] == "ok":
                first_ok.setdefault(p["board"], p)
    gw.poll(2.5)
    assert all(gw.health_state(b) == "ok" for b in BOARDS)
    # the health that says ok again names a frame received after the link's return
    assert set(first_ok) == set(BOARDS)
    assert all(p["t_last_frame"] is not None and p["t_last_frame"] >= 1.52
               for p in first_ok.values()), first_ok
    # and the heartbeat consumer restarted at the link's return: no heartbeat, lost
    for m in msgs(src.frames(2.5, 4.5)):
        if m.arbitration_id < codec.STATUS_BASE:
            gw.on_message(m)
    gw.poll(4.5)
    assert gw.health_state(3) == "lost"
    s = gw.stats(2.5)["can"]
    assert s["link"] == "up" and s["link_downs"] == {"link_down": 1}


@pytest.mark.parametrize("restart", ["restarted", "fresh_frame"])
def test_bus_off_makes_every_board_lost_until_the_controller_is_back(restart: str):
    gw, src = started()
    out = gw.on_message(error_frame(1.0, canerr.CAN_ERR_BUSOFF))
    for b in CFG.board_ids:
        (h,) = health(out, b)
        assert (h["state"], h["reason"], h["bus_state"]) == ("lost", "bus_off", "bus_off")
    st = gw.stats(1.0)
    assert st["can"]["errors"] == {"bus_off": 1} and st["can"]["link"] == "bus_off"
    assert st["dropped"]["error_frame"] == 1
    # nothing reads ok while bus-off, whatever the timeouts
    assert all(p["state"] == "lost" for _, p in gw.poll(1.2) if "/health/" in _)
    if restart == "restarted":  # ip link set can0 type can restart-ms N: the kernel says so
        out = gw.on_message(error_frame(1.3, canerr.CAN_ERR_RESTARTED))
    else:  # a valid frame: the controller is back on the bus
        out = gw.on_message(msgs(src.frames(1.3, 1.31))[0])
    assert gw.link_state == "up" and gw.bus_state == "error_active"
    assert all(gw.health_state(b) != "ok" for b in BOARDS)
    for m in msgs(src.frames(1.31, 2.0)):
        gw.on_message(m)
    gw.poll(2.0)
    assert all(gw.health_state(b) == "ok" for b in BOARDS)
    c = gw.counts()
    assert c["total"] == sum(c["decoded"].values()) + sum(c["dropped"].values())


def test_error_classes_are_decoded_and_error_passive_is_published_in_health():
    gw, src = started()
    crtl = bytes((0, canerr.CAN_ERR_CRTL_RX_PASSIVE | canerr.CAN_ERR_CRTL_RX_OVERFLOW,
                  0, 0, 0, 0, 0, 0))
    out = gw.on_message(error_frame(1.0, canerr.CAN_ERR_CRTL | canerr.CAN_ERR_CNT,
                                    crtl[:6] + bytes((12, 130))))
    assert {p["bus_state"] for p in health(out, 3)} == {"error_passive"}
    assert gw.health_state(3) == "ok"  # error passive: frames still arrive, boards judged by them
    gw.on_message(error_frame(1.1, canerr.CAN_ERR_PROT | canerr.CAN_ERR_BUSERROR))
    gw.on_message(error_frame(1.2, canerr.CAN_ERR_CRTL,
                              bytes((0, canerr.CAN_ERR_CRTL_ACTIVE, 0, 0, 0, 0, 0, 0))))
    s = gw.stats(1.2)["can"]
    assert s["errors"] == {"controller_problem": 2, "error_passive": 1,
                           "controller_rx_overflow": 1, "protocol_violation": 1,
                           "bus_error": 1, "error_active": 1}
    assert s["error_counters"] == {"tx": 12, "rx": 130}
    assert s["bus_state"] == "error_active"


def test_error_frame_classes_follow_linux_can_error_h():
    # values from linux/can/error.h (an independent table)
    assert canerr.classify(0x040, bytes(8)) == ["bus_off"]
    assert canerr.classify(0x100, bytes(8)) == ["restarted"]
    assert canerr.classify(0x004, bytes((0, 0x20, 0, 0, 0, 0, 0, 0))) == [
        "controller_problem", "error_passive"]
    assert canerr.classify(0x004, bytes((0, 0x08, 0, 0, 0, 0, 0, 0))) == [
        "controller_problem", "error_warning"]
    assert canerr.classify(0x020 | 0x001, bytes(8)) == ["tx_timeout", "no_ack"]


# --------------------------------------------------------------------------- the shell


class Clock:
    def __init__(self) -> None:
        self.t = 10.0

    def mono(self) -> float:
        return self.t

    def wall(self) -> float:
        return 1.7e9 + self.t

    def sleep(self, s: float) -> None:
        self.t += max(s, 1e-4)


class FakeIO:
    """Frames from a schedule; raises ENETDOWN at ``down_at`` as a raw CAN socket does."""

    kernel_drops = 0
    channel = "fake0"  # no /sys/class/net entry: link_is_up -> None

    def __init__(self, clk: Clock, frames: list, down_at: float = float("inf")):
        self.clk, self.frames, self.down_at = clk, sorted(frames), down_at
        self.closed = False

    def describe(self) -> str:
        return "fake"

    def recv(self, timeout: float) -> list[can.Message]:
        clk = self.clk
        if clk.t >= self.down_at:
            raise OSError(errno.ENETDOWN, "Network is down")
        if not self.frames or self.frames[0][0] > clk.t:
            nxt = self.frames[0][0] if self.frames else float("inf")
            clk.t = min(clk.t + max(timeout, 1e-4), nxt, self.down_at)
        out = []
        while self.frames and self.frames[0][0] <= clk.t:
            out.append(self.frames.pop(0))
        return msgs([(clk.wall() - clk.t + t, a, d) for t, a, d in out])

    def send(self, msg: can.Message) -> None:
        pass

    def close(self) -> None:
        self.closed = True


class Rec:
    def __init__(self, clk: Clock) -> None:
        self.clk = clk
        self.got: list[tuple[float, str, dict]] = []

    def get(self, key: str) -> Rec:
        self._key = key
        rec = self

        class P:
            def put(self, raw: bytes) -> None:
                rec.got.append((rec.clk.t, key, json.loads(raw)))
        return P()  # type: ignore[return-value]


class Never:
    def is_set(self) -> bool:
        return False


def test_the_receive_loop_survives_the_link_going_down_and_reopens_with_backoff():
    clk = Clock()
    src = Boards()
    first = FakeIO(clk, src.frames(10.0, 11.0), down_at=11.0)
    attempts: list[float] = []
    # the interface comes back after 2 s: reopen fails until then (ENODEV at bind)

    def reopen() -> FakeIO:
        attempts.append(clk.t)
        if clk.t < 13.0:
            raise OSError(errno.ENODEV, "No such device")
        return FakeIO(clk, src.frames(clk.t, clk.t + 1.5))

    gw = Gateway(CFG, t0=10.0, baselines=dict.fromkeys(BOARDS, BASE))
    rec = Rec(clk)
    _loop(argparse.Namespace(duration=5.0, status_every=0), gw, first, rec,  # type: ignore[arg-type]
          queue.SimpleQueue(), Never(), 10.0, clock=clk.mono, wall=clk.wall, reopen=reopen,
          sleep=clk.sleep)
    assert first.closed
    h3 = [(t, p) for t, k, p in rec.got if k == topics.health(CFG.robot, 3)]
    down = [t for t, p in h3 if p["reason"] == "link_down"]
    assert down and 11.0 <= down[0] <= 11.0 + 0.006  # lost at once, published
    assert all(p["state"] == "lost" for t, p in h3 if down[0] <= t < attempts[-1])
    # backoff: 0.1 s doubling to 2 s
    gaps = [b - a for a, b in zip(attempts, attempts[1:], strict=False)]
    assert gaps[0] == pytest.approx(2 * REOPEN_MIN_S, abs=0.01)
    assert all(g <= REOPEN_MAX_S + 0.01 for g in gaps)
    assert all(b >= a - 0.01 for a, b in zip(gaps, gaps[1:], strict=False))
    # back: ok again only after fresh frames, within a heartbeat period of the reopen
    t_up = attempts[-1]
    ok_after = [t for t, p in h3 if t >= t_up and p["state"] == "ok"]
    assert ok_after and ok_after[0] <= t_up + 0.6
    prox = [p for t, k, p in rec.got if k == topics.proximity(CFG.robot, 3) and t >= down[0]]
    assert all(p["health"] != "ok" for p in prox if p["t_pub"] < 1.7e9 + t_up)


def test_the_gateway_unit_restarts_whatever_the_reason_and_never_gives_up() -> None:
    """systemd.unit(5): StartLimitIntervalSec=0 disables the start rate limit (in [Unit]);
    systemd.service(5): Restart=always restarts on any exit."""
    from pathlib import Path

    unit = Path(__file__).resolve().parent.parent / "deploy/systemd/proxgate-gateway.service"
    section, seen = "", {}
    for line in unit.read_text().splitlines():
        line = line.strip()
        if line.startswith("["):
            section = line
        elif "=" in line and not line.startswith("#"):
            k, v = line.split("=", 1)
            seen[(section, k)] = v
    assert seen[("[Unit]", "StartLimitIntervalSec")] == "0"
    assert seen[("[Service]", "Restart")] == "always"
    assert float(seen[("[Service]", "RestartSec")]) <= 1.0
