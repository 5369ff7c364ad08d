"""The gateway's CAN I/O: a tuned raw SocketCAN socket, or any python-can interface.

python-can's socketcan bus neither reads the kernel's drop counter (SO_RXQ_OVFL ancillary
data) nor enlarges the receive buffer (default ~320 frames: NOTES.md section 3), so for
interface ``socketcan`` this module opens its own raw AF_CAN socket:

- SO_RCVBUFFORCE (as root / CAP_NET_ADMIN), else SO_RCVBUF, to ``can.receive_buffer_bytes``;
- CAN_RAW_FILTER with exactly the ids the gateway reads (data, status, ack of the
  configured boards) plus all error frames (CAN_RAW_ERR_FILTER);
- SO_TIMESTAMPNS for the kernel receive time of each frame and SO_RXQ_OVFL for the
  number of frames the kernel dropped on this socket (reported in gateway/stats).

Every other interface (``virtual`` in tests, vendor adapters) goes through python-can.
Both expose the same small API: ``recv(timeout) -> list[can.Message]`` (waits up to
``timeout`` for the first frame, then drains what is already queued), ``send(msg)``,
``discard_pending()`` (drops what queued up before the caller was ready, e.g. while
waiting for the zenoh router), ``kernel_drops``, ``close()``.
"""

from __future__ import annotations

import errno
import select
import socket
import struct
import time
from collections.abc import Iterable
from pathlib import Path

import can

from common.config import CanConfig

# linux/can.h, linux/can/raw.h, asm-generic/socket.h
SOL_CAN_RAW = 101
CAN_RAW_FILTER = 1
CAN_RAW_ERR_FILTER = 2
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x000007FF
CAN_EFF_MASK = 0x1FFFFFFF
CAN_ERR_MASK = 0x1FFFFFFF
SO_RCVBUFFORCE = 33
SO_TIMESTAMPNS = 35
SO_RXQ_OVFL = 40

CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame (classic CAN, 16 bytes)
TIMESPEC = struct.Struct("@qq")
U32 = struct.Struct("=I")
ANC_SIZE = socket.CMSG_SPACE(TIMESPEC.size) + socket.CMSG_SPACE(U32.size)
MAX_BATCH = 512


def pack_filters(ids: Iterable[int]) -> bytes:
    """CAN_RAW_FILTER value: one exact-match (standard id, data or remote) per id."""
    mask = CAN_EFF_FLAG | CAN_SFF_MASK
    return b"".join(struct.pack("=II", i & CAN_SFF_MASK, mask) for i in sorted(set(ids)))


def parse_frame(buf: bytes, ancdata: list[tuple[int, int, bytes]],
                channel: str | None = None) -> tuple[can.Message, int | None]:
    """A received ``struct can_frame`` and its ancillary data -> (Message, drop count).

    The drop count is the socket's cumulative SO_RXQ_OVFL value when the kernel sent it.
    """
    can_id, dlc, data = CAN_FRAME.unpack_from(buf)
    ts = 0.0
    drops = None
    for level, typ, cdata in ancdata:
        if level != socket.SOL_SOCKET:
            continue
        if typ == SO_TIMESTAMPNS and len(cdata) >= TIMESPEC.size:
            sec, nsec = TIMESPEC.unpack_from(cdata)
            ts = sec + nsec * 1e-9
        elif typ == SO_RXQ_OVFL and len(cdata) >= U32.size:
            drops = U32.unpack_from(cdata)[0]
    err = bool(can_id & CAN_ERR_FLAG)
    ext = bool(can_id & CAN_EFF_FLAG)
    n = dlc if dlc <= 8 else 8
    msg = can.Message(timestamp=ts, arbitration_id=can_id & (CAN_EFF_MASK if ext or err
                                                               else CAN_SFF_MASK),
                      is_extended_id=ext, is_remote_frame=bool(can_id & CAN_RTR_FLAG),
                      is_error_frame=err, dlc=dlc, data=data[:n], channel=channel,
                      check=False)
    return msg, drops


def pack_frame(msg: can.Message) -> bytes:
    """``struct can_frame`` bytes of a python-can Message (classic CAN)."""
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    data = bytes(msg.data)
    return CAN_FRAME.pack(can_id, len(data) if not msg.is_remote_frame else msg.dlc,
                          data.ljust(8, b"\0"))


class SocketCanIO:
    """A raw AF_CAN socket, tuned for the gateway (see the module docstring)."""

    def __init__(self, channel: str, ids: Iterable[int], receive_buffer_bytes: int,
                 error_frames: bool = True):
        self.channel = channel
        self.kernel_drops = 0  # since discard_pending (the socket counts from its opening)
        self._drops_offset = 0
        self._rebase = False
        self.sock = s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        try:
            try:
                s.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, receive_buffer_bytes)
                self.rcvbuf_forced = True
            except OSError:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer_bytes)
                self.rcvbuf_forced = False
            # the kernel doubles the value for its bookkeeping and reports that
            self.rcvbuf = s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            s.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            ids = sorted(set(ids))
            if ids:
                s.setsockopt(SOL_CAN_RAW, CAN_RAW_FILTER, pack_filters(ids))
            s.setsockopt(SOL_CAN_RAW, CAN_RAW_ERR_FILTER,
                         U32.pack(CAN_ERR_MASK if error_frames else 0))
            s.bind((channel,))
            s.setblocking(False)
        except BaseException:
            s.close()
            raise
        self._recvmsg = s.recvmsg
        self._poll = select.poll()
        self._poll.register(s.fileno(), select.POLLIN)

    def describe(self) -> str:
        how = "SO_RCVBUFFORCE" if self.rcvbuf_forced else "SO_RCVBUF (not root: capped by " \
            "net.core.rmem_max)"
        return f"socketcan:{self.channel} (raw socket, rcvbuf {self.rcvbuf} B via {how})"

    def fileno(self) -> int:
        return self.sock.fileno()

    def recv(self, timeout: float) -> list[can.Message]:
        out: list[can.Message] = []
        rm = self._recvmsg
        ch = self.channel
        for _ in range(MAX_BATCH):
            try:
                buf, anc, _flags, _addr = rm(CAN_FRAME.size, ANC_SIZE)
            except BlockingIOError:
                if out or timeout <= 0:
                    break
                if not self._poll.poll(max(0, int(timeout * 1000))):
                    break
                timeout = 0
                continue
            except InterruptedError:
                break
            if len(buf) < CAN_FRAME.size:
                continue
            msg, drops = parse_frame(buf, anc, ch)
            if msg.timestamp == 0.0:  # no SO_TIMESTAMPNS (never seen): stamp it here
                msg.timestamp = time.time()
            if self._rebase:
                # the first frame into the emptied queue carries every earlier drop (the
                # kernel sends the count only when it is not zero)
                self._drops_offset = drops if drops is not None else 0
                self._rebase = False
            if drops is not None:
                self.kernel_drops = drops - self._drops_offset
            out.append(msg)
        return out

    def discard_pending(self) -> int:
        """Drop every frame queued so far (and the drops counted so far); how many."""
        n = 0
        while True:
            got = self.recv(0.0)
            if not got:
                break
            n += len(got)
        self._rebase = True
        self.kernel_drops = 0
        return n

    def send(self, msg: can.Message) -> None:
        try:
            self.sock.send(pack_frame(msg))
        except OSError as e:
            if e.errno in (errno.ENOBUFS, errno.EAGAIN):
                # the interface's tx queue is full: retry once, blocking briefly
                select.select([], [self.sock], [], 0.05)
                self.sock.send(pack_frame(msg))
            else:
                raise

    def close(self) -> None:
        self.sock.close()


class PythonCanIO:
    """Any python-can interface (virtual, ...); no kernel drop count (reported as 0)."""

    def __init__(self, interface: str, channel: str, bitrate: int | None = None,
                 **kwargs: object):
        self.channel = channel
        self.interface = interface
        self.kernel_drops = 0
        kw = dict(kwargs)
        if bitrate and interface not in ("virtual",):
            kw["bitrate"] = bitrate
        self.bus = can.Bus(interface=interface, channel=channel, **kw)

    def describe(self) -> str:
        return f"{self.interface}:{self.channel} (python-can)"

    def recv(self, timeout: float) -> list[can.Message]:
        m = self.bus.recv(timeout=max(0.0, timeout))
        if m is None:
            return []
        out = [m]
        rcv = self.bus.recv
        for _ in range(MAX_BATCH - 1):
            m = rcv(timeout=0)
            if m is None:
                break
            out.append(m)
        return out

    def send(self, msg: can.Message) -> None:
        self.bus.send(msg)

    def discard_pending(self) -> int:
        n = 0
        while self.bus.recv(timeout=0) is not None:
            n += 1
        return n

    def close(self) -> None:
        self.bus.shutdown()


def link_is_up(channel: str) -> bool | None:
    """Whether the network interface ``channel`` is up (IFF_UP in /sys/class/net/*/flags);
    None when it is no network interface (python-can's virtual bus, the can-hub)."""
    try:
        flags = int((Path("/sys/class/net") / channel / "flags").read_text(), 16)
    except (OSError, ValueError):
        return None
    return bool(flags & 0x1)


def open_can(cc: CanConfig, ids: Iterable[int]) -> SocketCanIO | PythonCanIO:
    """The gateway's CAN I/O for the config's interface (raw socket for socketcan)."""
    if cc.interface == "socketcan":
        return SocketCanIO(cc.channel, ids, cc.receive_buffer_bytes)
    return PythonCanIO(cc.interface, cc.channel, cc.bitrate)
