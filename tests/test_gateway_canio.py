"""The gateway's CAN I/O: frame and ancillary-data parsing (natively), python-can
interfaces over the virtual bus, and the raw SocketCAN socket on vcan0 (marker vcan: the
receive buffer, the kernel filter, kernel timestamps and the SO_RXQ_OVFL drop count)."""

from __future__ import annotations

import socket
import struct
import time
from pathlib import Path

import can
import pytest

from common.config import CanConfig
from gateway import canio
from protocol import codec


def anc(ts: float | None = None, drops: int | None = None) -> list[tuple[int, int, bytes]]:
    out = []
    if ts is not None:
        sec = int(ts)
        out.append((socket.SOL_SOCKET, canio.SO_TIMESTAMPNS,
                    canio.TIMESPEC.pack(sec, int(round((ts - sec) * 1e9)))))
    if drops is not None:
        out.append((socket.SOL_SOCKET, canio.SO_RXQ_OVFL, canio.U32.pack(drops)))
    return out


def test_parse_frame_with_timestamp_and_drop_count() -> None:
    aid, data = codec.encode_data(3, 1000, 2000, 0, 5)
    buf = canio.CAN_FRAME.pack(aid, 8, data)
    msg, drops = canio.parse_frame(buf, anc(1765530000.123456789, 17), "vcan0")
    assert (msg.arbitration_id, bytes(msg.data), msg.dlc) == (aid, data, 8)
    assert not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame)
    assert msg.timestamp == pytest.approx(1765530000.123456789, abs=1e-6)
    assert drops == 17 and msg.channel == "vcan0"
    assert isinstance(codec.decode_message(msg), codec.DataFrame)


def test_parse_frame_flags_short_dlc_and_missing_ancillary_data() -> None:
    ext = canio.CAN_FRAME.pack(0x1234567 | canio.CAN_EFF_FLAG, 3, b"abc".ljust(8, b"\0"))
    m, drops = canio.parse_frame(ext, [])
    assert m.is_extended_id and m.arbitration_id == 0x1234567 and bytes(m.data) == b"abc"
    assert drops is None and m.timestamp == 0.0
    rtr = canio.CAN_FRAME.pack(0x103 | canio.CAN_RTR_FLAG, 8, bytes(8))
    assert canio.parse_frame(rtr, [])[0].is_remote_frame
    err = canio.CAN_FRAME.pack(0x004 | canio.CAN_ERR_FLAG, 8, bytes(8))
    m, _ = canio.parse_frame(err, [])
    assert m.is_error_frame and m.arbitration_id == 0x004
    # a classic-CAN DLC above 8 still carries 8 bytes
    big = canio.CAN_FRAME.pack(0x105, 12, bytes(range(8)))
    assert len(canio.parse_frame(big, [])[0].data) == 8


def test_pack_frame_round_trip_and_filters() -> None:
    for m in (can.Message(arbitration_id=0x603, data=bytes(range(8)), is_extended_id=False),
              can.Message(arbitration_id=0x1ABCDEF, data=b"\x01\x02", is_extended_id=True)):
        back, _ = canio.parse_frame(canio.pack_frame(m), [])
        assert (back.arbitration_id, bytes(back.data), back.is_extended_id) == (
            m.arbitration_id, bytes(m.data), m.is_extended_id)
    f = canio.pack_filters([0x701, 0x101, 0x101])
    pairs = [struct.unpack("=II", f[i:i + 8]) for i in range(0, len(f), 8)]
    mask = canio.CAN_EFF_FLAG | canio.CAN_SFF_MASK
    assert pairs == [(0x101, mask), (0x701, mask)]


def test_python_can_interface_batches_and_sends() -> None:
    io = canio.open_can(CanConfig(interface="virtual", channel="canio-test"), [])
    peer = can.Bus(interface="virtual", channel="canio-test")
    try:
        assert isinstance(io, canio.PythonCanIO) and io.kernel_drops == 0
        assert io.recv(0.0) == []
        for i in range(5):
            peer.send(can.Message(arbitration_id=0x100 + i, data=bytes(8), is_extended_id=False))
        got = io.recv(0.5)
        assert [m.arbitration_id for m in got] == [0x100 + i for i in range(5)]
        peer.send(can.Message(arbitration_id=0x1, data=bytes(8), is_extended_id=False))
        time.sleep(0.05)
        assert io.discard_pending() == 1 and io.recv(0.0) == []
        io.send(can.Message(arbitration_id=0x603, data=bytes(8), is_extended_id=False))
        assert peer.recv(1.0).arbitration_id == 0x603
    finally:
        peer.shutdown()
        io.close()


# --------------------------------------------------------------------------- vcan0


def need_vcan0() -> str:
    if not Path("/sys/class/net/vcan0").exists():
        pytest.fail("no vcan0 here: run natively after `sudo modprobe vcan` and "
                    "`ip link add vcan0 type vcan`, or in the VM via scripts/vcan-run")
    return "vcan0"


def drain(io: canio.SocketCanIO, quiet_s: float = 0.5) -> list[can.Message]:
    out: list[can.Message] = []
    while True:
        got = io.recv(quiet_s)
        if not got:
            return out
        out += got


@pytest.mark.vcan
def test_socketcan_filter_timestamps_and_send() -> None:
    ch = need_vcan0()
    io = canio.SocketCanIO(ch, [0x101, 0x701], 1 << 20)
    peer = can.Bus(interface="socketcan", channel=ch)
    try:
        assert io.rcvbuf >= 1 << 20  # the kernel reports double what was set
        assert "raw socket" in io.describe()
        t0 = time.time()
        for aid, ext in ((0x101, False), (0x102, False), (0x701, False), (0x101, True),
                         (0x601, False)):
            peer.send(can.Message(arbitration_id=aid, data=bytes([aid & 0xFF] * 8),
                                  is_extended_id=ext))
        got = drain(io)
        assert [(m.arbitration_id, m.is_extended_id) for m in got] == [(0x101, False),
                                                                      (0x701, False)]
        for m in got:
            assert t0 - 0.5 < m.timestamp < time.time() + 0.5  # kernel stamps, epoch
            assert bytes(m.data) == bytes([m.arbitration_id & 0xFF] * 8)
        io.send(can.Message(arbitration_id=0x603, data=b"\x11" * 8, is_extended_id=False))
        m = peer.recv(2.0)
        assert m is not None and (m.arbitration_id, bytes(m.data)) == (0x603, b"\x11" * 8)
    finally:
        peer.shutdown()
        io.close()


@pytest.mark.vcan
def test_socketcan_counts_kernel_drops() -> None:
    ch = need_vcan0()
    # the smallest buffer the kernel allows: a burst overflows it
    io = canio.SocketCanIO(ch, [0x105], 1024)
    peer = can.Bus(interface="socketcan", channel=ch)
    try:
        n = 400
        for i in range(n):
            peer.send(can.Message(arbitration_id=0x105, data=i.to_bytes(2, "little") * 4,
                                  is_extended_id=False))
        got = drain(io)
        # the count rides on each frame: one more after the burst carries the total
        peer.send(can.Message(arbitration_id=0x105, data=bytes(8), is_extended_id=False))
        got += drain(io)
        assert 0 < len(got) < n + 1
        assert io.kernel_drops > 0
        assert len(got) + io.kernel_drops == n + 1
        # discard_pending forgets what queued before (the daemon does it once zenoh is up)
        for _ in range(n):
            peer.send(can.Message(arbitration_id=0x105, data=bytes(8), is_extended_id=False))
        time.sleep(0.2)
        assert io.discard_pending() > 0 and io.kernel_drops == 0
        peer.send(can.Message(arbitration_id=0x105, data=bytes(8), is_extended_id=False))
        assert len(drain(io)) == 1 and io.kernel_drops == 0
    finally:
        peer.shutdown()
        io.close()
