"""Clocks: the gateway's receive loop (gateway.cli._loop) with a wall clock that steps.

The loop runs on fake clocks and a fake CAN interface that delivers frames stamped, as
the kernel does, with the wall clock at their arrival. The wall clock steps backwards by
10 s (an NTP correction, an operator's `date -s`) while board 3 is sending; then board 3
falls silent. Every timeout must still fire on time, measured on the monotonic clock.
"""

from __future__ import annotations

import argparse
import json
import queue

import can
import pytest

from common import config, topics
from gateway.cli import _loop
from gateway.core import FrameClock, Gateway
from protocol import codec, units

CFG = config.load()
BOARD = 3
T_START = 100.0
T_SILENT = 101.0  # board 3's last frame
WALL0 = 1.7e9


class Clocks:
    def __init__(self, step_at: float, step_s: float):
        self.mono = T_START
        self.step_at, self.step_s = step_at, step_s

    def wall_at(self, m: float) -> float:
        return WALL0 + m + (self.step_s if m >= self.step_at else 0.0)

    def monotonic(self) -> float:
        return self.mono

    def wall(self) -> float:
        return self.wall_at(self.mono)


class FakeIO:
    """Board 3 at 100 Hz with 2 Hz heartbeats until T_SILENT, stamped with the wall clock."""

    kernel_drops = 0

    def __init__(self, clk: Clocks):
        self.clk = clk
        cap = units.cap_ff_to_raw(8000.0)
        ind = units.NOMINAL_IND_RAW
        self.frames: list[tuple[float, int, bytes]] = []
        k = 0
        while T_START + 0.01 * k <= T_SILENT + 1e-9:
            t = T_START + 0.01 * k
            if k % 50 == 0:
                self.frames.append((t, *codec.encode_status(BOARD, "operational", "1.0.0",
                                                            25.0, 0, (k // 50) % 15)))
            self.frames.append((t + 0.001, *codec.encode_data(BOARD, cap, ind, 0, k % 15)))
            k += 1
        self.frames.sort()

    def recv(self, timeout: float) -> list[can.Message]:
        clk = self.clk
        if not self.frames or self.frames[0][0] > clk.mono:
            nxt = self.frames[0][0] if self.frames else float("inf")
            clk.mono = min(clk.mono + max(timeout, 1e-4), nxt)
        out = []
        while self.frames and self.frames[0][0] <= clk.mono:
            t, aid, data = self.frames.pop(0)
            out.append(can.Message(timestamp=clk.wall_at(t), arbitration_id=aid, data=data,
                                   is_extended_id=False))
        return out

    def send(self, msg: can.Message) -> None:
        pass


class Recorder:
    def __init__(self, clk: Clocks):
        self.clk = clk
        self.got: list[tuple[float, str, dict]] = []

    def get(self, key: str) -> Recorder._Pub:
        return Recorder._Pub(self, key)

    class _Pub:
        def __init__(self, rec: Recorder, key: str):
            self.rec, self.key = rec, key

        def put(self, raw: bytes) -> None:
            self.rec.got.append((self.rec.clk.mono, self.key, json.loads(raw)))


class NeverStop:
    def is_set(self) -> bool:
        return False


def run_loop(step_at: float, step_s: float) -> list[tuple[float, str, dict]]:
    clk = Clocks(step_at, step_s)
    stored = {BOARD: (units.cap_raw_to_ff(units.cap_ff_to_raw(8000.0)),
                      float(units.NOMINAL_IND_RAW))}
    gw = Gateway(CFG, t0=T_START, baselines=stored)
    rec = Recorder(clk)
    args = argparse.Namespace(duration=3.0, status_every=0)
    _loop(args, gw, FakeIO(clk), rec, queue.SimpleQueue(), NeverStop(), T_START,  # type: ignore[arg-type]
          clock=clk.monotonic, wall=clk.wall)
    return rec.got


@pytest.mark.parametrize("step_s", [-10.0, +10.0])
def test_a_wall_clock_step_hides_no_stale_or_lost_board(step_s: float) -> None:
    got = run_loop(T_START + 0.5, step_s)
    health = [(m, p) for m, k, p in got if k == topics.health(CFG.robot, BOARD)]
    first = {}
    for m, p in health:
        first.setdefault(p["state"], m)
    assert "ok" in first
    # the last data frame arrived at T_SILENT + 1 ms: stale after 3 periods (30 ms) and a
    # poll period (5 ms), lost 1.5 s after the last heartbeat (at T_SILENT), both on the
    # monotonic clock whatever the wall clock did
    assert T_SILENT + 0.001 + 0.03 <= first["stale"] <= T_SILENT + 0.001 + 0.03 + 0.006
    assert T_SILENT + 1.5 <= first["lost"] <= T_SILENT + 1.5 + 0.006
    # nothing says ok once the board is stale
    prox = [(m, p) for m, k, p in got if k == topics.proximity(CFG.robot, BOARD)]
    assert prox and all(m <= T_SILENT + 0.002 for m, _ in prox)
    assert all(p["state"] != "ok" for m, p in health if m >= first["stale"])
    # the payloads' times are the wall clock's (data): the step shows there, and only there
    late = [p for m, p in prox if m > T_START + 0.6]
    assert late[0]["t_pub"] == pytest.approx(WALL0 + T_START + step_s + 0.6, abs=0.02)
    assert late[0]["t_rx"] == pytest.approx(late[0]["t_pub"], abs=0.01)


def test_frame_clock_keeps_kernel_intervals_and_never_runs_ahead_or_back() -> None:
    fc = FrameClock()
    off = WALL0
    assert fc(WALL0 + 5.000, off, 5.01) == pytest.approx(5.000)
    assert fc(WALL0 + 5.010, off, 5.02) == pytest.approx(5.010)
    # a frame stamped before a backwards step, read after it: not in the future
    assert fc(WALL0 + 5.020, off - 10.0, 5.021) == pytest.approx(5.021)
    # a frame stamped before a forward step, read after it: not before the previous one
    assert fc(WALL0 + 5.030, off + 10.0, 5.031) == pytest.approx(5.021)
