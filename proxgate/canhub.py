"""A CAN bus for processes on one host, over AF_UNIX datagram sockets (``proxgate can-hub``).

This kernel has no CAN, and python-can's ``virtual`` bus only joins buses inside one
process, so the real-time stack's processes (firmware-sim, gateway, recorder, tests) meet
on a *hub*: ``proxgate can-hub --channel NAME`` binds ``<dir>/NAME/hub.sock`` and
forwards every frame a client sends to every other client of that channel, like vcan: no
arbitration, no bitrate limit, no error states, no network (AF_UNIX only; docs/realtime.md).

Clients are python-can buses: :class:`HubBus`, registered with python-can as interface
``hub`` (entry point in pyproject.toml), so ``can.Bus(interface="hub", channel=NAME)`` and
``--can hub:NAME`` work in every proxgate shell.

Sockets.  A client binds an unnamed (autobound, abstract) datagram socket and sends HELLO
to ``hub.sock``; the hub answers from a socket of its own for that client, and both
connect to each other.  Linux limits a datagram socket's receive queue to
``net.unix.max_dgram_qlen`` (10 here) *unless* the receiver is connected to the sender, so
the pairwise connection is what lets bursts through; what bounds the queue is then the
*sender's* SO_SNDBUF (the datagrams are charged to it until read; SO_RCVBUF has no effect
on AF_UNIX datagrams, measured).  So a client's ``receive_buffer_bytes`` (its "SO_RCVBUF")
becomes the SO_SNDBUF (SO_SNDBUFFORCE when allowed) of the hub's socket for it, and its own
SO_SNDBUF bounds what waits for the hub.  Client to hub: a full queue blocks the sender up
to its send timeout (then ``can.CanOperationError``, as a full SocketCAN tx queue).  Hub to
client: the hub never blocks; a client that does not read loses frames, counted per client
in the hub's stats (as SO_RXQ_OVFL counts them on SocketCAN).

Frames (little endian, 16 bytes + data): kind ``F``, flags (extended, remote, error, FD,
BRS, ESI, echo), dlc, pad, timestamp (double), arbitration id (uint32), data.  The hub
sets the timestamp to the kernel's receive time of the datagram at the hub (SO_TIMESTAMPNS:
the moment the sender sent it, even when the hub is late to read it); it is the frame's
time on the bus, and the receivers' ``Message.timestamp`` (as on vcan, which delivers
while sending).  ``HubBus(timestamps="local")`` stamps with the receiving socket's own
kernel receive time instead (after the hub's forwarding).
A malformed datagram is counted (by reason, and per client) and dropped, never forwarded.

Control datagrams: HELLO/WELCOME/REFUSE/READY (registration: a bus's constructor returns
once the hub forwards to it, so every frame sent after that reaches it), FILTERS (the
client's python-can filters, applied in the hub so unwanted frames never cross; error
frames always pass, as on SocketCAN), PING (an idle client checks its hub; a dead hub's
socket answers ECONNREFUSED and the client registers again), BYE (either side leaves),
QUERY/STATS (a JSON snapshot of the hub's counters, :func:`query_stats`).  A client whose
socket is gone (process killed) is dropped at the next frame the hub sends it.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import errno
import fcntl
import json
import math
import os
import select
import selectors
import socket
import struct
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can

from common import sdnotify
from common.canhub_path import (  # noqa: F401  (re-exported: the hub's API)
    CHANNEL_RE,
    ENV_DIR,
    SOCKET_NAME,
    base_dir,
    channel_dir,
    check_channel,
    hub_socket,
)

PROTOCOL_VERSION = 1
LOCK_NAME = "hub.lock"
DEFAULT_BUFFER_BYTES = 4 * 1024 * 1024
MIN_BUFFER_BYTES = 4096
MAX_BUFFER_BYTES = 1 << 30

# datagram kinds
K_FRAME = ord("F")
K_HELLO = ord("H")
K_WELCOME = ord("W")
K_READY = ord("R")
K_REFUSE = ord("X")
K_FILTERS = ord("S")
K_PING = ord("P")
K_BYE = ord("B")
K_QUERY = ord("Q")
K_STATS = ord("J")

# frame flags
F_EXT, F_RTR, F_ERR, F_FD, F_BRS, F_ESI, F_ECHO = 1, 2, 4, 8, 16, 32, 64
F_ALL = F_EXT | F_RTR | F_ERR | F_FD | F_BRS | F_ESI | F_ECHO
FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))

FRAME = struct.Struct("<BBBxdI")   # kind, flags, dlc, pad, timestamp, arbitration id
TS = struct.Struct("<d")
TS_OFFSET = 4
HELLO = struct.Struct("<BBBxII")   # kind, version, options, pad, pid, receive buffer; name
HELLO_OWN = 1                      # option: receive own messages (echoed with F_ECHO)
WELCOME = struct.Struct("<BBxxI")  # kind, version, client id
FILTERS = struct.Struct("<BxH")    # kind, pad, count; then count x FILTER
FILTER = struct.Struct("<IIb3x")   # can_id, can_mask, extended (-1: either)
TIMESPEC = struct.Struct("@qq")
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SO_SNDBUFFORCE = 32
SO_RCVBUFFORCE = 33
ANC_SIZE = socket.CMSG_SPACE(TIMESPEC.size)
MAX_FRAME = FRAME.size + 64
RECV_SIZE = 4096                   # larger than any valid datagram: longer ones are malformed
MAX_IDS = 4096                     # distinct ids counted in the stats; the rest as "other"
PING_IDLE_S = 0.5                  # an idle client checks its hub this often
POLL_SLICE_S = 0.25
PENDING_TIMEOUT_S = 5.0            # a HELLO never followed by the client's first datagram
RETRY_S = 0.1                      # a send waits this long after a failed registration


class HubError(RuntimeError):
    """The hub cannot start (channel in use, bad channel name, path too long...)."""


# ---------------------------------------------------------------------------------------
# Paths


def socket_path(channel: str, directory: str | Path | None = None) -> Path:
    """Where the hub of ``channel`` listens (``directory``: the channel's own directory)."""
    p = hub_socket(channel, directory)
    if len(os.fsencode(p)) > 107:
        raise HubError(f"can-hub socket path too long for AF_UNIX (max 107 bytes): {p}")
    return p


# ---------------------------------------------------------------------------------------
# Frame codec


def encode_frame(msg: can.Message, timestamp: float = 0.0, echo: bool = False) -> bytes:
    """The datagram of a python-can Message; ``ValueError`` if it is not a valid frame."""
    data = bytes(msg.data) if not msg.is_remote_frame else b""
    flags = ((F_EXT if msg.is_extended_id else 0) | (F_RTR if msg.is_remote_frame else 0)
             | (F_ERR if msg.is_error_frame else 0) | (F_FD if msg.is_fd else 0)
             | (F_BRS if msg.bitrate_switch else 0)
             | (F_ESI if msg.error_state_indicator else 0) | (F_ECHO if echo else 0))
    dlc = msg.dlc if msg.is_remote_frame else len(data)
    buf = FRAME.pack(K_FRAME, flags, dlc & 0xFF, timestamp, msg.arbitration_id & 0xFFFFFFFF)
    buf += data
    reason = frame_error(buf)
    if reason is not None or msg.arbitration_id < 0 or dlc > 0xFF:
        raise ValueError(f"not a valid CAN frame ({reason or 'id/dlc'}): {msg}")
    return buf


def frame_error(buf: bytes | bytearray | memoryview) -> str | None:
    """Why a frame datagram is malformed, or None if it is valid."""
    n = len(buf)
    if n < FRAME.size:
        return "short"
    if n > MAX_FRAME:
        return "long"
    kind, flags, dlc, ts, can_id = FRAME.unpack_from(buf)
    if kind != K_FRAME:
        return "kind"
    if flags & ~F_ALL:
        return "flags"
    if can_id > (0x1FFFFFFF if flags & (F_EXT | F_ERR) else 0x7FF):
        return "id"
    size = n - FRAME.size
    if flags & F_FD:
        if flags & F_RTR:
            return "fd_remote"
        if size != dlc or size not in FD_LENGTHS:
            return "dlc"
    elif flags & F_RTR:
        if size or dlc > 8 or flags & (F_BRS | F_ESI):
            return "dlc" if size or dlc > 8 else "flags"
    elif size != dlc or dlc > 8 or flags & (F_BRS | F_ESI):
        return "dlc" if size != dlc or dlc > 8 else "flags"
    if not math.isfinite(ts):
        return "timestamp"
    return None


def decode_frame(buf: bytes, timestamp: float | None = None,
                 channel: str | None = None) -> can.Message:
    """A valid frame datagram -> Message (``timestamp`` overrides the wire stamp)."""
    _, flags, dlc, ts, can_id = FRAME.unpack_from(buf)
    return can.Message(
        timestamp=ts if timestamp is None else timestamp, arbitration_id=can_id,
        is_extended_id=bool(flags & F_EXT), is_remote_frame=bool(flags & F_RTR),
        is_error_frame=bool(flags & F_ERR), is_fd=bool(flags & F_FD),
        bitrate_switch=bool(flags & F_BRS), error_state_indicator=bool(flags & F_ESI),
        is_rx=not flags & F_ECHO, dlc=dlc, data=buf[FRAME.size:], channel=channel)


def encode_filters(filters: Sequence[dict[str, Any]] | None) -> bytes:
    fl = list(filters or ())
    out = [FILTERS.pack(K_FILTERS, len(fl))]
    for f in fl:
        ext = f.get("extended")
        out.append(FILTER.pack(int(f["can_id"]) & 0xFFFFFFFF, int(f["can_mask"]) & 0xFFFFFFFF,
                               -1 if ext is None else int(bool(ext))))
    return b"".join(out)


def decode_filters(buf: bytes) -> list[tuple[int, int, int]] | None:
    """FILTERS datagram -> [(can_id, mask, extended)], or None if malformed."""
    if len(buf) < FILTERS.size:
        return None
    _, count = FILTERS.unpack_from(buf)
    if len(buf) != FILTERS.size + count * FILTER.size:
        return None
    out = []
    for i in range(count):
        fid, mask, ext = FILTER.unpack_from(buf, FILTERS.size + i * FILTER.size)
        if ext not in (-1, 0, 1):
            return None
        out.append((fid, mask, ext))
    return out


def _set_buffers(s: socket.socket, nbytes: int) -> tuple[int, int]:
    """Raise SO_SNDBUF and SO_RCVBUF (forced when allowed); the values the kernel took."""
    for force, plain in ((SO_SNDBUFFORCE, socket.SO_SNDBUF), (SO_RCVBUFFORCE, socket.SO_RCVBUF)):
        try:
            s.setsockopt(socket.SOL_SOCKET, force, nbytes)
        except OSError:
            with contextlib.suppress(OSError):
                s.setsockopt(socket.SOL_SOCKET, plain, nbytes)
    return (s.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF),
            s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


def _unix_dgram() -> socket.socket:
    return socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)


def _kernel_stamp(ancdata: list) -> float | None:
    """The SO_TIMESTAMPNS receive time in a recvmsg's ancillary data, if there."""
    for level, typ, data in ancdata:
        if level == socket.SOL_SOCKET and typ == SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = TIMESPEC.unpack_from(data)
            return sec + nsec * 1e-9
    return None


def _wait(sock: socket.socket, events: int, timeout: float) -> None:
    """Wait up to ``timeout`` s for ``events`` (select.POLLIN/POLLOUT) on ``sock``."""
    try:
        p = select.poll()
        p.register(sock.fileno(), events)
        p.poll(max(0, int(math.ceil(timeout * 1000))))
    except (OSError, ValueError):  # closed under us: the caller looks again
        time.sleep(min(timeout, 0.001))


# ---------------------------------------------------------------------------------------
# The hub


class _Client:
    __slots__ = ("cid", "name", "pid", "sock", "send", "own", "active", "filters",
                 "t_hello", "rx", "tx", "dropped", "filtered", "malformed", "sndbuf")

    def __init__(self, cid: int, name: str, pid: int, sock: socket.socket, own: bool,
                 t: float, sndbuf: int):
        self.cid, self.name, self.pid, self.sock, self.own = cid, name, pid, sock, own
        self.send = sock.send
        self.active = False
        self.filters: list[tuple[int, int, int]] | None = None
        self.t_hello = t
        self.rx = self.tx = self.dropped = self.filtered = self.malformed = 0
        self.sndbuf = sndbuf

    def wants(self, flags: int, can_id: int) -> bool:
        if self.filters is None or flags & F_ERR:
            return True
        ext = 1 if flags & F_EXT else 0
        for fid, mask, fext in self.filters:
            if (fext < 0 or fext == ext) and (fid ^ can_id) & mask == 0:
                return True
        return False

    def as_dict(self) -> dict[str, Any]:
        return {"id": self.cid, "name": self.name, "pid": self.pid, "active": self.active,
                "rx": self.rx, "tx": self.tx, "dropped": self.dropped,
                "filtered": self.filtered, "malformed": self.malformed,
                "filters": None if self.filters is None else len(self.filters),
                "receive_own": self.own, "sndbuf": self.sndbuf}


class Hub:
    """The hub of one channel: ``open()``, then ``serve(stop)`` (or ``start()`` a thread).

    ``directory``: the channel's directory (default ``base_dir()/channel``);
    ``buffer_bytes``: SO_SNDBUF/SO_RCVBUF of the hub's own socket (each client's socket
    gets the receive buffer that client asked for).
    """

    def __init__(self, channel: str, directory: str | Path | None = None,
                 buffer_bytes: int = DEFAULT_BUFFER_BYTES, log: Any = None):
        self.channel = check_channel(channel)
        self.dir = channel_dir(channel, directory)
        self.path = socket_path(channel, directory)
        self.buffer_bytes = int(buffer_bytes)
        self.log = log
        self.sock: socket.socket | None = None
        self._lock_fd: int | None = None
        self._sel: selectors.BaseSelector | None = None
        self._clients: dict[int, _Client] = {}   # by fileno of the hub's socket for it
        self._active: list[_Client] = []
        self._next_cid = 1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t_start = time.time()
        self.frames_in = 0
        self.frames_out = 0
        self.dropped = 0
        self.malformed: dict[str, int] = {}
        self.ids: dict[str, int] = {}
        self.clients_total = 0
        self.clients_gone = 0
        self.control = 0

    # -- life cycle -----------------------------------------------------------------

    def open(self) -> Hub:
        """Take the channel (a lock file: one hub per channel) and bind its socket."""
        self.dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd = os.open(self.dir / LOCK_NAME, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            other = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise HubError(f"a can-hub already serves channel {self.channel!r} "
                           f"(pid {other}, {self.path})") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock_fd = fd
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()  # left by a hub that was killed: we hold the lock now
        s = _unix_dgram()
        try:
            s.bind(str(self.path))
            os.chmod(self.path, 0o600)
            _set_buffers(s, self.buffer_bytes)
            s.setblocking(False)
        except BaseException:
            s.close()
            self._release()
            raise
        self.sock = s
        self._sel = selectors.DefaultSelector()
        self._sel.register(s, selectors.EVENT_READ, None)
        self.t_start = time.time()
        return self

    def start(self) -> Hub:
        """Open (if needed) and serve on a daemon thread (tests, in-process use)."""
        if self.sock is None:
            self.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self.serve, args=(self._stop,),
                                        name=f"can-hub-{self.channel}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread started by ``start()`` and close everything."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.close()

    def __enter__(self) -> Hub:
        return self.start() if self._thread is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def close(self) -> None:
        """Say BYE to every client, close the sockets, remove hub.sock, free the channel."""
        for c in list(self._clients.values()):
            with contextlib.suppress(OSError):
                c.send(bytes((K_BYE,)))
            self._remove(c, gone=False)
        if self._sel is not None:
            self._sel.close()
            self._sel = None
        if self.sock is not None:
            self.sock.close()
            self.sock = None
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
        self._release()

    def _release(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    # -- serving ----------------------------------------------------------------------

    def serve(self, stop: Any, status_every: float | None = None,
              duration: float | None = None) -> None:
        """Forward frames until ``stop.is_set()`` (an Event or StopFlag) or ``duration``."""
        if self.sock is None:
            self.open()
        assert self._sel is not None
        select_ = self._sel.select
        t0 = time.monotonic()
        next_house = t0 + 1.0
        next_status = t0 + status_every if status_every else math.inf
        end = t0 + duration if duration is not None else math.inf
        while not stop.is_set():
            for key, _ in select_(POLL_SLICE_S):
                c = key.data
                if c is None:
                    self._on_main()
                elif c.sock.fileno() in self._clients:
                    self._on_client(c)
            now = time.monotonic()
            if now >= next_house:
                next_house = now + 1.0
                self._housekeeping()
                sdnotify.watchdog()
            if now >= next_status:
                next_status = now + status_every
                self._print(self.status_line())
            if now >= end:
                break

    def _print(self, line: str) -> None:
        print(line, file=self.log or sys.stderr, flush=True)

    def _count_malformed(self, reason: str, c: _Client | None = None) -> None:
        self.malformed[reason] = self.malformed.get(reason, 0) + 1
        if c is not None:
            c.malformed += 1

    def _on_main(self) -> None:
        assert self.sock is not None
        for _ in range(64):
            try:
                buf, addr = self.sock.recvfrom(RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                return
            kind = buf[0] if buf else -1
            if kind == K_HELLO and len(buf) >= HELLO.size:
                self._on_hello(buf, addr)
            elif kind == K_QUERY and len(buf) == 1 and addr:
                with contextlib.suppress(OSError):
                    self.sock.sendto(bytes((K_STATS,)) + json.dumps(self.stats()).encode(),
                                     addr)
                self.control += 1
            else:
                self._count_malformed("main:" + ("hello" if kind == K_HELLO else
                                                 "frame" if kind == K_FRAME else "kind"))

    def _on_hello(self, buf: bytes, addr: Any) -> None:
        version = buf[1]
        if not addr:
            self._count_malformed("main:hello_unbound")
            return
        if version != PROTOCOL_VERSION:
            with contextlib.suppress(OSError):
                self.sock.sendto(bytes((K_REFUSE,)) + f"can-hub protocol version "
                                 f"{PROTOCOL_VERSION}, client {version}".encode(), addr)
            self._count_malformed("main:version")
            return
        _, version, opts, pid, rcvbuf = HELLO.unpack_from(buf)
        name = buf[HELLO.size:HELLO.size + 64].decode("utf-8", "replace")
        s = _unix_dgram()
        try:
            s.bind("")
            # the client's receive queue is charged to this socket: its SO_SNDBUF is the
            # client's receive buffer
            sndbuf, _ = _set_buffers(s, max(MIN_BUFFER_BYTES, min(rcvbuf, MAX_BUFFER_BYTES)))
            s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            s.connect(addr)
            s.setblocking(False)
            cid = self._next_cid
            s.send(WELCOME.pack(K_WELCOME, PROTOCOL_VERSION, cid))
        except OSError:
            s.close()
            self._count_malformed("main:hello_unreachable")
            return
        self._next_cid += 1
        self.clients_total += 1
        c = _Client(cid, name, pid, s, bool(opts & HELLO_OWN), time.monotonic(), sndbuf)
        self._clients[s.fileno()] = c
        assert self._sel is not None
        self._sel.register(s, selectors.EVENT_READ, c)

    def _activate(self, c: _Client) -> None:
        """From now on ``c`` gets the frames; READY tells it so (its constructor waits for
        it, so a frame sent after a bus was created always reaches that bus)."""
        c.active = True
        self._active = [x for x in self._clients.values() if x.active]
        with contextlib.suppress(OSError):
            c.send(bytes((K_READY,)))

    def _remove(self, c: _Client, gone: bool = True) -> None:
        fd = c.sock.fileno()
        if fd >= 0 and self._clients.pop(fd, None) is not None:
            if self._sel is not None:
                with contextlib.suppress(KeyError, ValueError):
                    self._sel.unregister(c.sock)
            if gone:
                self.clients_gone += 1
        c.sock.close()
        c.active = False
        self._active = [x for x in self._clients.values() if x.active]

    def _on_client(self, c: _Client) -> None:
        recvmsg = c.sock.recvmsg
        for _ in range(256):  # then the others get their turn
            try:
                buf, anc, _, _ = recvmsg(RECV_SIZE, ANC_SIZE)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._remove(c)
                return
            kind = buf[0] if buf else -1
            if kind == K_FRAME:
                reason = frame_error(buf)
                if reason is not None:
                    self._count_malformed(reason, c)
                    continue
                if not c.active:
                    self._activate(c)
                c.rx += 1
                # the bus time: when the sender's datagram reached this socket (the
                # kernel's stamp, not delayed by this process being late to read it)
                t_bus = _kernel_stamp(anc)
                self._forward(c, buf, t_bus if t_bus is not None else time.time())
            elif kind == K_FILTERS:
                fl = decode_filters(buf)
                if fl is None:
                    self._count_malformed("filters", c)
                    continue
                c.filters = fl or None
                self.control += 1
                if not c.active:
                    self._activate(c)
            elif kind == K_PING and len(buf) == 1:
                self.control += 1
                if not c.active:
                    self._activate(c)
            elif kind == K_BYE and len(buf) == 1:
                self._remove(c, gone=False)
                return
            else:
                self._count_malformed("kind", c)

    def _forward(self, src: _Client, buf: bytes, t_bus: float) -> None:
        b = bytearray(buf)
        TS.pack_into(b, TS_OFFSET, t_bus)
        flags = b[1]
        can_id = FRAME.unpack_from(b)[4]
        key = f"{can_id:x}x" if flags & F_EXT else f"{can_id:x}"
        if flags & F_ERR:
            key = "error"
        ids = self.ids
        if key in ids:
            ids[key] += 1
        elif len(ids) < MAX_IDS:
            ids[key] = 1
        else:
            ids["other"] = ids.get("other", 0) + 1
        self.frames_in += 1
        data = bytes(b)
        dead = None
        for c in self._active:
            if c is src:
                if not c.own:
                    continue
                b[1] = flags | F_ECHO
                out = bytes(b)
            else:
                out = data
            if c.filters is not None and not c.wants(flags, can_id):
                c.filtered += 1
                continue
            try:
                c.send(out)
            except (BlockingIOError, InterruptedError):
                c.dropped += 1
                self.dropped += 1
                continue
            except OSError:  # the client's socket is gone (ECONNREFUSED): it died
                dead = [*(dead or ()), c]
                continue
            c.tx += 1
            self.frames_out += 1
        if dead:
            for c in dead:
                self._remove(c)

    def _housekeeping(self) -> None:
        now = time.monotonic()
        for c in list(self._clients.values()):
            if not c.active and now - c.t_hello > PENDING_TIMEOUT_S:
                self._remove(c)

    # -- reporting --------------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        """A JSON-able snapshot of the counters (also answered to QUERY datagrams)."""
        return {
            "channel": self.channel, "path": str(self.path), "pid": os.getpid(),
            "uptime_s": round(time.time() - self.t_start, 3),
            "clients": [c.as_dict() for c in list(self._clients.values())],
            "clients_total": self.clients_total, "clients_gone": self.clients_gone,
            "frames_in": self.frames_in, "frames_out": self.frames_out,
            "dropped": self.dropped, "malformed": dict(self.malformed),
            "malformed_total": sum(self.malformed.values()),
            "control": self.control, "ids": dict(self.ids),
        }

    def status_line(self) -> str:
        n = sum(1 for c in list(self._clients.values()) if c.active)
        return (f"proxgate can-hub: {self.channel}: {n} clients, frames in {self.frames_in} "
                f"out {self.frames_out} dropped {self.dropped} malformed "
                f"{sum(self.malformed.values())}")


def query_stats(channel: str, directory: str | Path | None = None,
                timeout: float = 1.0) -> dict[str, Any]:
    """The stats of the hub serving ``channel``; ``OSError``/``TimeoutError`` if none."""
    path = str(socket_path(channel, directory))
    with _unix_dgram() as s:
        s.bind("")
        s.settimeout(timeout)
        s.sendto(bytes((K_QUERY,)), path)
        end = time.monotonic() + timeout
        while True:
            s.settimeout(max(0.001, end - time.monotonic()))
            try:
                buf = s.recv(1 << 20)
            except TimeoutError:
                raise TimeoutError(f"no answer from the can-hub at {path}") from None
            if buf[:1] == bytes((K_STATS,)):
                return json.loads(buf[1:])


def wait_for_hub(channel: str, directory: str | Path | None = None,
                 timeout: float = 10.0) -> dict[str, Any]:
    """Wait until a hub answers on ``channel``; its stats."""
    end = time.monotonic() + timeout
    while True:
        try:
            return query_stats(channel, directory, timeout=0.5)
        except (OSError, TimeoutError):
            if time.monotonic() > end:
                raise TimeoutError(f"no can-hub on channel {channel!r} "
                                   f"({socket_path(channel, directory)}) after {timeout} s"
                                   ) from None
            time.sleep(0.05)


# ---------------------------------------------------------------------------------------
# The python-can bus


class HubBus(can.BusABC):
    """python-can bus on a can-hub channel (interface ``hub``).

    ``channel``: the hub's channel name; ``receive_own_messages``: also get the frames
    this bus sends (``is_rx`` False); ``connect_timeout``: how long to wait for the hub at
    start-up; ``directory``: the channel's directory (default ``base_dir()/channel``);
    ``receive_buffer_bytes``: how many bytes of frames may wait for this bus to read them
    (the hub's SO_SNDBUF for this client; each frame takes about 768 bytes of kernel
    memory) and this bus's own SO_SNDBUF; ``timestamps``: ``"bus"`` (default) stamps each
    received frame with the time it reached the hub (the kernel's receive stamp at the
    hub: when it was sent, whatever the hub's own delay; as vcan, which delivers while
    sending), ``"local"`` with this socket's kernel receive time (after the hub's
    forwarding); ``bitrate`` and other python-can options are accepted and ignored (the
    hub has no bitrate).
    """

    def __init__(self, channel: Any = None, can_filters: Any = None,
                 receive_own_messages: bool = False, connect_timeout: float = 5.0,
                 directory: str | None = None,
                 receive_buffer_bytes: int = DEFAULT_BUFFER_BYTES,
                 name: str | None = None, timestamps: str = "bus", **kwargs: Any):
        if channel is None:
            raise can.CanInitializationError("interface hub: a channel name is required")
        try:
            self.channel_name = check_channel(str(channel))
            self._path = str(socket_path(self.channel_name, directory))
        except (ValueError, HubError) as e:
            raise can.CanInitializationError(str(e)) from None
        self.channel_info = f"can-hub {self.channel_name}"
        self._own = bool(receive_own_messages)
        if timestamps not in ("bus", "local"):
            raise can.CanInitializationError(
                f"interface hub: timestamps: expected 'bus' or 'local', got {timestamps!r}")
        self._local_ts = timestamps == "local"
        self._buffer = max(MIN_BUFFER_BYTES, min(int(receive_buffer_bytes), MAX_BUFFER_BYTES))
        self._name = (name or os.path.basename(sys.argv[0] or "python"))[:64]
        self._lock = threading.RLock()
        self._hub_filters = can_filters
        self._sock: socket.socket | None = None
        self._old: list[socket.socket] = []
        self._stash: collections.deque[can.Message] = collections.deque()
        self._last_rx = self._last_ping = self._last_try = time.monotonic()
        self._last_fail = -math.inf
        self.client_id: int | None = None
        self.reconnects = 0
        self.malformed = 0
        self.sndbuf = self.rcvbuf = 0
        self._closed = False
        self._sock = self._register(time.monotonic() + max(0.0, float(connect_timeout)))
        if self._sock is None:
            raise can.CanInitializationError(
                f"no can-hub on channel {self.channel_name!r} ({self._path}) after "
                f"{connect_timeout} s: start one with `proxgate can-hub --channel "
                f"{self.channel_name}`")
        super().__init__(channel=self.channel_name, can_filters=can_filters, **kwargs)

    # -- registration -------------------------------------------------------------------

    def _register(self, deadline: float) -> socket.socket | None:
        """A fresh socket registered with the hub, or None once ``deadline`` passes."""
        hello = HELLO.pack(K_HELLO, PROTOCOL_VERSION, HELLO_OWN if self._own else 0,
                           os.getpid(), self._buffer) + self._name.encode()[:64]
        while True:
            s = _unix_dgram()
            try:
                s.bind("")
                self.sndbuf, self.rcvbuf = _set_buffers(s, self._buffer)
                if self._local_ts:
                    s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                s.settimeout(max(0.01, min(1.0, deadline - time.monotonic())))
                s.sendto(hello, self._path)
                while True:
                    buf, addr = s.recvfrom(RECV_SIZE)
                    if buf[:1] == bytes((K_REFUSE,)):
                        s.close()
                        raise can.CanInitializationError(
                            f"can-hub {self.channel_name!r} refused: "
                            f"{buf[1:].decode(errors='replace')}")
                    if len(buf) == WELCOME.size and buf[0] == K_WELCOME:
                        break
                s.connect(addr)
                s.send(encode_filters(self._hub_filters))
                stash = []
                while True:  # frames may come before READY: kept for recv()
                    buf2, anc, mflags, _ = s.recvmsg(RECV_SIZE, ANC_SIZE)
                    if buf2[:1] == bytes((K_READY,)):
                        break
                    if buf2[:1] == bytes((K_FRAME,)):
                        m = self._message(buf2, anc, mflags)
                        if m is not None:
                            stash.append(m)
                s.setblocking(False)
                self._stash.extend(stash)
                self.client_id = WELCOME.unpack(buf)[2]
                self._last_rx = time.monotonic()
                return s
            except (OSError, TimeoutError):
                s.close()
            if time.monotonic() >= deadline:
                return None
            time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))

    def _reconnect(self, dead: socket.socket | None, wait_s: float) -> socket.socket | None:
        """Replace the socket ``dead`` (the hub went away), trying for ``wait_s``."""
        with self._lock:
            if self._closed:
                return None
            if self._sock is not None and self._sock is not dead:
                return self._sock  # another thread did it already
            if self._sock is not None:
                self._old.append(self._sock)  # closed at shutdown: another thread may poll it
                self._sock = None
            now = time.monotonic()
            self._last_try = now
            s = self._register(now + wait_s)
            if s is not None:
                self._sock = s
                self.reconnects += 1
            else:
                self._last_fail = time.monotonic()
            return s

    # -- python-can API ------------------------------------------------------------------

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._stash:
            with contextlib.suppress(IndexError):
                msg = self._stash.popleft()
                return msg, self._filters is None or msg.is_error_frame
        end = math.inf if timeout is None else time.monotonic() + timeout
        anc = ANC_SIZE
        while True:
            sock = self._sock
            if sock is None:
                if self._closed:
                    raise can.CanOperationError("the bus is shut down")
                now = time.monotonic()
                if now - self._last_try >= PING_IDLE_S:
                    sock = self._reconnect(None, min(POLL_SLICE_S, max(0.0, end - now)))
                if sock is None:
                    left = end - time.monotonic()
                    if left <= 0:
                        return None, True
                    time.sleep(min(left, PING_IDLE_S, POLL_SLICE_S))
                    continue
            try:
                buf, ancdata, mflags, _ = sock.recvmsg(RECV_SIZE, anc)
            except (BlockingIOError, InterruptedError):
                now = time.monotonic()
                if now - self._last_rx >= PING_IDLE_S and now - self._last_ping >= PING_IDLE_S:
                    self._last_ping = now
                    self._ping(sock)
                    continue
                left = end - now
                if left <= 0:
                    return None, True
                _wait(sock, select.POLLIN, min(left, POLL_SLICE_S))
                continue
            except OSError:
                if self._closed:
                    raise can.CanOperationError("the bus is shut down") from None
                continue  # the socket was replaced under us
            self._last_rx = time.monotonic()
            kind = buf[0] if buf else -1
            if kind == K_FRAME:
                msg = self._message(buf, ancdata, mflags)
                if msg is not None:
                    return msg, self._filters is None or msg.is_error_frame
                continue
            if kind == K_BYE:  # the hub is going away: register again (with a new one)
                self._reconnect(sock, 0.0)
            elif kind in (K_WELCOME, K_READY):
                pass  # a late answer to an earlier attempt
            else:
                self.malformed += 1

    def _message(self, buf: bytes, ancdata: list, mflags: int) -> can.Message | None:
        """A received frame datagram -> Message stamped with its kernel receive time."""
        if mflags & socket.MSG_TRUNC or frame_error(buf) is not None:
            self.malformed += 1
            return None
        return decode_frame(buf, _kernel_stamp(ancdata) if self._local_ts else None,
                            self.channel_name)

    def _ping(self, sock: socket.socket) -> None:
        try:
            sock.send(bytes((K_PING,)))
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self._reconnect(sock, 0.0)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            buf = encode_frame(msg)
        except ValueError as e:
            raise can.CanOperationError(str(e)) from None
        end = math.inf if timeout is None else time.monotonic() + timeout
        retried = False
        while True:
            sock = self._sock
            if sock is None:
                if self._closed:
                    raise can.CanOperationError("the bus is shut down")
                if time.monotonic() - self._last_fail >= RETRY_S:
                    sock = self._reconnect(None, max(0.0, min(end - time.monotonic(), 0.2)))
                if sock is None:
                    raise can.CanOperationError(
                        f"no can-hub on channel {self.channel_name!r} ({self._path})")
            try:
                sock.send(buf)
                return
            except (BlockingIOError, InterruptedError):
                left = end - time.monotonic()
                if left <= 0:
                    raise can.CanOperationError(
                        f"can-hub {self.channel_name}: transmit buffer full") from None
                _wait(sock, select.POLLOUT, min(left, POLL_SLICE_S))
            except OSError as e:
                if self._closed:
                    raise can.CanOperationError("the bus is shut down") from None
                if retried or e.errno not in (errno.ECONNREFUSED, errno.ENOTCONN,
                                              errno.ECONNRESET, errno.EBADF, errno.ENOENT):
                    raise can.CanOperationError(
                        f"can-hub {self.channel_name}: send failed: {e}") from None
                retried = True
                self._reconnect(sock, max(0.0, min(end - time.monotonic(), 0.2)))

    def _apply_filters(self, filters: Any) -> None:
        self._hub_filters = filters
        sock = self._sock
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.send(encode_filters(filters))

    def fileno(self) -> int:
        sock = self._sock
        return sock.fileno() if sock is not None else -1

    def shutdown(self) -> None:
        if self._closed:
            return
        with self._lock:
            self._closed = True
            sock, self._sock = self._sock, None
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.send(bytes((K_BYE,)))
                sock.close()
            for s in self._old:
                s.close()
            self._old.clear()
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[dict[str, Any]]:
        base = base_dir()
        try:
            names = sorted(p.name for p in base.iterdir() if (p / SOCKET_NAME).exists())
        except OSError:
            return []
        return [{"interface": "hub", "channel": n} for n in names if CHANNEL_RE.match(n)]


# ---------------------------------------------------------------------------------------
# proxgate can-hub


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = (
        "A userspace CAN bus for the processes of one host (tests and demos where the "
        "kernel has no vcan): every frame a client sends reaches every other client of "
        "the channel, like vcan (no arbitration, no bitrate limit, no error states). "
        "Clients use python-can's interface `hub` (`--can hub:NAME` in every proxgate "
        "process). AF_UNIX sockets only, no network, no zenoh.")
    p.epilog = (
        f"socket: <dir>/NAME/{SOCKET_NAME}; <dir> is ${ENV_DIR}, else "
        "$XDG_RUNTIME_DIR/proxgate-canhub, else /tmp/proxgate-canhub-<uid>.\n"
        "One hub per channel (a lock file); a socket left by a killed hub is replaced.\n"
        "Exits 0 on SIGTERM/SIGINT or after --duration; 1 if the channel is taken.\n"
        "docs/realtime.md describes the protocol and the process layout.")
    p.add_argument("--channel", metavar="NAME", default=None,
                   help="channel name (default: can.channel of --config when can.interface "
                   "is hub)")
    p.add_argument("--config", metavar="PATH", default=None,
                   help="config file, for the default channel and can.receive_buffer_bytes "
                   "(default configs/default.yaml)")
    p.add_argument("--dir", metavar="DIR", default=None,
                   help="the channel's directory, overriding <dir>/NAME (clients need the "
                   "same: HubBus(directory=...))")
    p.add_argument("--buffer-bytes", metavar="N", type=int, default=None,
                   help="SO_SNDBUF/SO_RCVBUF of the hub's own socket (registrations, "
                   "queries; default can.receive_buffer_bytes, 4 MiB); what may wait for "
                   "each client is that client's receive_buffer_bytes (a HubBus option, "
                   "default 4 MiB)")
    p.add_argument("--status-every", metavar="S", type=float, default=10.0,
                   help="print a one-line summary to stderr every S seconds (0: never; "
                   "default 10)")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="exit 0 after S seconds (default: run until SIGTERM/SIGINT)")
    p.add_argument("--stats", action="store_true",
                   help="print the stats of the hub serving the channel as JSON and exit "
                   "(1 if none answers)")


def run(args: argparse.Namespace) -> int:
    from common import config as cfgmod
    from common.process import StopFlag

    cfg = cfgmod.load(args.config)
    channel = args.channel
    if channel is None:
        if cfg.can.interface != "hub":
            raise cfgmod.ConfigError("--channel", "channel", "a channel name (the config's "
                                     "can.interface is not hub)", None)
        channel = cfg.can.channel
    try:
        check_channel(channel)
    except ValueError as e:
        raise cfgmod.ConfigError("--channel", "channel", str(e), channel) from None
    if args.stats:
        try:
            print(json.dumps(query_stats(channel, args.dir)))
        except (OSError, TimeoutError) as e:
            print(f"proxgate can-hub: no hub answers on channel {channel!r}: {e}",
                  file=sys.stderr)
            return 1
        return 0
    buf = args.buffer_bytes if args.buffer_bytes is not None else cfg.can.receive_buffer_bytes
    if buf < 4096:
        raise cfgmod.ConfigError("--buffer-bytes", "buffer_bytes", "at least 4096", buf)
    stop = StopFlag().install()
    hub = Hub(channel, args.dir, buf)
    try:
        hub.open()
    except (HubError, OSError) as e:
        print(f"proxgate can-hub: {e}", file=sys.stderr)
        return 1
    print(f"proxgate can-hub: channel {channel} at {hub.path}", file=sys.stderr, flush=True)
    sdnotify.ready(f"channel {channel}")
    try:
        hub.serve(stop, args.status_every if args.status_every > 0 else None, args.duration)
    finally:
        sdnotify.stopping()
        line = hub.status_line()
        clients = " ".join(f"{c['name']}[{c['pid']}]:rx={c['rx']},tx={c['tx']},"
                           f"dropped={c['dropped']}" for c in hub.stats()["clients"])
        hub.close()
        print(f"{line}; stopped. clients: {clients or 'none'}", file=sys.stderr, flush=True)
    return 0


