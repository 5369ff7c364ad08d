"""firmware-sim on SocketCAN vcan0 (HIL), the Python and the C firmware: run with
``scripts/vcan-run .venv/bin/python -m pytest -q -m vcan tests/test_firmware_vcan.py``.

In the VM Python is ~17x slower, so rates of the shared test are checked loosely; ids,
CRCs, counters, heartbeats, a command's ack and a reboot are checked exactly. The C
firmware's own test holds it to 11 boards x 100 Hz, measured by a raw socket.
"""

from __future__ import annotations

import math
import socket
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import can
import pytest
import yaml
from conftest import DrainObserver

from protocol import codec

REPO = Path(__file__).resolve().parent.parent
TIMELINE = REPO / "configs" / "timelines" / "vcan_test.yaml"
BOARDS = range(1, 12)
DURATION_S = 6.0
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


@pytest.mark.vcan
@pytest.mark.parametrize("impl", ["python", "c"])
def test_firmware_sim_on_vcan0(impl: str):
    t_start = time.monotonic()
    reader = can.Bus(interface="socketcan", channel="vcan0")
    # room for the whole run, so a slow reader in the VM loses nothing (FORCE: as root,
    # past net.core.rmem_max)
    try:
        reader.socket.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 16 * 1024 * 1024)
    except PermissionError:
        reader.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 * 1024 * 1024)
    proc = subprocess.Popen(
        [sys.executable, "-m", "proxgate.cli", "firmware-sim", "--can", "socketcan:vcan0",
         "--timeline", str(TIMELINE), "--duration", str(DURATION_S), "--impl", impl],
        cwd=REPO, stderr=subprocess.PIPE, text=True)
    frames: list[can.Message] = []
    n_board1 = 0
    sent_cmd = False
    t_first = math.nan
    deadline = time.monotonic() + 600
    try:
        while time.monotonic() < deadline:
            m = reader.recv(timeout=0.2)
            if m is not None:
                if not frames:
                    t_first = time.monotonic()
                frames.append(m)
                n_board1 += m.arbitration_id == codec.DATA_BASE + 1
                if not sent_cmd and n_board1 >= 20:
                    arb, data = codec.encode_command(1, "set_rate", 50, 77)
                    reader.send(can.Message(arbitration_id=arb, data=data,
                                            is_extended_id=False))
                    sent_cmd = True
            elif proc.poll() is not None:
                break
        rc = proc.wait(timeout=60)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.shutdown()
    t_end = time.monotonic()
    print(f"vcan: first frame after {t_first - t_start:.1f} s, {len(frames)} frames in "
          f"{t_end - t_first:.1f} s; firmware-sim said:\n{err}")
    assert rc == 0, err
    assert sent_cmd, err
    # what the firmware says it sent, per board (its last stderr line)
    last = [ln for ln in err.splitlines() if "frames sent" in ln][-1]
    sent = {int(k): int(v) for k, v in (kv.split(":") for kv in
                                        last.split("frames sent ")[1].split() if kv[0].isdigit())}

    data: dict[int, list] = defaultdict(list)
    status: dict[int, list] = defaultdict(list)
    acks = []
    bad = defaultdict(int)
    for m in frames:
        assert not m.is_extended_id and not m.is_error_frame
        assert codec.frame_kind(m.arbitration_id) is not None, hex(m.arbitration_id)
        try:
            f = codec.decode_message(m)
        except codec.DecodeError as e:
            bad[(m.arbitration_id, e.reason)] += 1
            continue
        if isinstance(f, codec.DataFrame):
            data[f.board].append(f)
        elif isinstance(f, codec.StatusFrame):
            status[f.board].append(f)
        elif isinstance(f, codec.AckFrame):
            acks.append(f)
    # only board 5's data frames fail, and only with a CRC error (its bad-crc fault)
    assert set(bad) == {(codec.DATA_BASE + 5, "crc")}, bad
    assert set(data) == set(BOARDS) and set(status) == set(BOARDS)
    peers_median = statistics.median(len(data[b]) for b in BOARDS if b not in (1, 5, 9))
    for b in BOARDS:
        cs = [f.counter for f in data[b]]
        if b == 9:  # rebooted: counting restarts at 0 once
            resets = [i for i, (x, y) in enumerate(zip(cs, cs[1:], strict=False))
                      if codec.counter_delta(x, y) != 1]
            assert len(resets) == 1 and cs[resets[0] + 1] == 0, cs
        elif b != 5:
            assert all(codec.counter_delta(x, y) == 1 for x, y in zip(cs, cs[1:],
                                                                       strict=False)), (b, cs)
        states = [s.state for s in status[b]]
        assert states[0] == "boot" and states[-1] == "operational", (b, states)
        # nothing lost between the firmware and the reader
        got = (len(data[b]) + len(status[b]) + bad[(codec.DATA_BASE + b, "crc")]
               + sum(1 for a in acks if a.board == b))
        assert got == sent[b], (b, got, sent[b], err)
        # rates only loosely (the VM is ~17x slower and the host may be busy; board 1 runs
        # at 50 Hz after the command, board 9 is silent while it reboots), heartbeats at 2 Hz
        # (TCG: NOTES.md section 1): an absolute floor of a tenth of each board's rate, and
        # each board at least half as fast as the others, scaled by its rate
        nominal_hz = 50.0 if b == 1 else 100.0
        n = len(data[b]) + bad[(codec.DATA_BASE + b, "crc")]
        assert n >= nominal_hz / 10 * DURATION_S, (b, n, err)
        assert n >= 0.5 * peers_median * nominal_hz / 100.0, (b, n, peers_median, err)
        assert len(status[b]) >= DURATION_S, (b, err)
    assert [s.state for s in status[9]].count("boot") == 2
    assert [(a.board, a.command, a.result, a.value, a.token) for a in acks] == [
        (1, "set_rate", "ok", 50, 77)]
    assert all(s.rate_hz == 50 for s in status[1][-2:])
    # the physics made it through: metal lowers board 7's inductance (higher word)
    assert sum(f.ind_raw for f in data[7]) / len(data[7]) > 1.02 * (
        sum(f.ind_raw for f in data[6]) / len(data[6]))
    assert "frames/s" in err


FULL_RATE_S = 14.0  # the boards' run; measured from 2 s to 13.5 s (11.5 s)
FULL_RATE_WINDOW = (2.0, 13.5)


@pytest.mark.vcan
def test_c_firmware_keeps_11_boards_at_100_hz_on_vcan0(tmp_path: Path) -> None:
    """The C firmware (``--impl c``), all 11 boards at their nominal 100 Hz on vcan0, as a
    raw socket with kernel timestamps sees them: every board within 2 % of 100 frames/s
    over 11.5 s, no gap between two data frames of a board over 30 ms, every frame valid
    with an unbroken alive counter, and the kernel dropped nothing for the observer."""
    tl = tmp_path / "full_rate.yaml"
    boards = {b: [{"t": 0.0, "distance_mm": None, "material": "none"},
                  {"t": 1.0, "distance_mm": 40.0 + 10 * b, "material": "human"}]
              for b in BOARDS}
    tl.write_text(yaml.safe_dump({"duration_s": FULL_RATE_S, "boards": boards}))
    obs = DrainObserver("vcan0")
    proc = subprocess.Popen(
        [sys.executable, "-m", "proxgate.cli", "firmware-sim", "--impl", "c", "--can",
         "socketcan:vcan0", "--timeline", str(tl)], cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        err = proc.communicate(timeout=900)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    frames, drops = obs.drain()
    print(f"full rate: firmware-sim exit {proc.returncode}, {len(frames)} frames, "
          f"{drops} dropped for the observer; it said:\n{err[-2500:]}")
    assert proc.returncode == 0, err
    assert drops == 0, f"the observer's socket dropped {drops} frames"
    assert frames, err
    t0 = frames[0].timestamp  # the boot heartbeats at the boards' t = 0
    lo, hi = FULL_RATE_WINDOW
    per: dict[int, list[tuple[float, int]]] = defaultdict(list)
    for m in frames:
        f = codec.decode_message(m)  # every frame on the bus is valid: no faults here
        if isinstance(f, codec.DataFrame) and lo <= m.timestamp - t0 <= hi:
            per[f.board].append((m.timestamp, f.counter))
    figures = {}
    for b in sorted(per):
        ts = [t for t, _ in per[b]]
        cs = [c for _, c in per[b]]
        rate = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 else 0.0
        gap = max((y - x for x, y in zip(ts, ts[1:], strict=False)), default=math.inf)
        lost = sum(1 for x, y in zip(cs, cs[1:], strict=False) if codec.counter_delta(x, y) != 1)
        figures[b] = (round(rate, 2), round(gap * 1e3, 1), len(ts), lost)
    print(f"C firmware on vcan0, {hi - lo:.1f} s window: board: (frames/s, max gap ms, "
          f"frames, counter breaks) {figures}")
    assert set(per) == set(BOARDS), sorted(per)
    for b, (rate, gap_ms, _, lost) in figures.items():
        assert abs(rate - 100.0) <= 2.0, (b, figures)
        assert gap_ms <= 30.0, (b, figures)
        assert lost == 0, (b, figures)
