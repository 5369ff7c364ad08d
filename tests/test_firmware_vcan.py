"""firmware-sim on SocketCAN vcan0 (HIL): run with
``scripts/vcan-run .venv/bin/python -m pytest -q -m vcan tests/test_firmware_vcan.py``.

In the VM Python is ~17x slower, so rates are checked loosely; ids, CRCs, counters,
heartbeats, a command's ack and a reboot are checked exactly.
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

from protocol import codec

REPO = Path(__file__).resolve().parent.parent
TIMELINE = REPO / "configs" / "timelines" / "vcan_test.yaml"
BOARDS = range(1, 12)
DURATION_S = 6.0
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


@pytest.mark.vcan
def test_firmware_sim_on_vcan0():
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
         "--timeline", str(TIMELINE), "--duration", str(DURATION_S)],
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
