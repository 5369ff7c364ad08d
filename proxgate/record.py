"""``proxgate record``: CAN frames and every proxgate zenoh topic into MCAP files.

Subscribes to ``proxgate/<robot>/**`` at the robot's router (and to the liveliness tokens
``proxgate/<robot>/alive/*``), optionally reads a CAN bus (``--can``: python-can, or for
socketcan the gateway's tuned raw socket that also counts kernel drops), and
writes everything through ``proxgate.mcap_io.McapRecorder`` (file layout there), rotating
by size or time.  zenoh callbacks and the CAN reader only enqueue; the main thread writes.
SIGTERM / SIGINT (or ``--duration``) end the recording cleanly: the queue is drained and
every file gets its summary, so it is readable by any MCAP reader.  Chunks are flushed
every ``--flush-seconds``, so a crash (SIGKILL, power loss) loses at most that much.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from common import bus, sdnotify, topics
from common.config import Config
from common.process import StopFlag, add_config_args, load_config
from proxgate import __version__, mcap_io

ZENOH, ALIVE, CAN = "zenoh", "alive", "can"


def _positive_int(s: str) -> int:
    v = int(s)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s}")
    return v


def _positive_float(s: str) -> float:
    v = float(s)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {s}")
    return v


def _size(s: str) -> int:
    """``1000000``, ``64k``, ``100M``, ``2G`` (powers of 1024)."""
    mult = {"k": 1 << 10, "m": 1 << 20, "g": 1 << 30}.get(s[-1:].lower(), 1)
    try:
        v = int(float(s[:-1] if mult > 1 else s) * mult)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a size such as 100M, got {s}") from None
    if v < 4096:
        raise argparse.ArgumentTypeError(f"expected at least 4096 bytes, got {s}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_args(p, can=True)
    p.epilog = ("Without --can only zenoh is recorded. Files: DIR/NAME-<UTC start>-<index>"
                ".mcap; read them with proxgate.mcap_io (iter_can_frames, "
                "iter_zenoh_messages) or any MCAP tool. SIGTERM closes the files cleanly.")
    p.add_argument("-d", "--output-dir", metavar="DIR", default=".",
                   help="directory for the rotated files (default: current directory)")
    p.add_argument("--name", metavar="NAME", default=None,
                   help="file name prefix (default: proxgate-<robot>)")
    p.add_argument("-o", "--output", metavar="FILE", default=None,
                   help="write exactly this one file instead (no rotation)")
    p.add_argument("--max-bytes", metavar="SIZE", type=_size, default=None,
                   help="start a new file before one would exceed SIZE bytes (k/M/G suffixes)")
    p.add_argument("--max-seconds", metavar="S", type=_positive_float, default=None,
                   help="start a new file when the current one spans S seconds")
    p.add_argument("--key", metavar="KEYEXPR", action="append", default=None,
                   help="zenoh key expression to record (repeatable; default "
                   "proxgate/<robot>/**)")
    p.add_argument("--no-liveliness", action="store_true",
                   help="do not record the processes' liveliness changes")
    p.add_argument("--profile", choices=("proxgate", "ros2"), default="proxgate",
                   help="proxgate: JSON messages and CAN frames (default); ros2: a rosbag2 "
                   "bag (MCAP storage, CDR) of the ROS 2 messages of docs/ros2.md, written "
                   "into the directory --output (required)")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                   help="chunk compression (default zstd)")
    p.add_argument("--flush-seconds", metavar="S", type=_positive_float, default=1.0,
                   help="write the open chunk to disk this often (default 1 s): what a crash "
                   "can lose")
    p.add_argument("--duration", metavar="S", type=_positive_float, default=None,
                   help="stop after S seconds (default: until SIGTERM/SIGINT)")
    p.add_argument("--queue-size", metavar="N", type=_positive_int, default=100_000,
                   help="messages buffered between receiving and writing; beyond it "
                   "messages are counted as dropped (default 100000)")


class _Inbox:
    """Bounded queue fed by zenoh/CAN threads; overflow is counted, never blocks them."""

    def __init__(self, size: int) -> None:
        self.q: queue.Queue[tuple[Any, ...]] = queue.Queue(maxsize=size)
        self.dropped = 0

    def put(self, item: tuple[Any, ...]) -> None:
        try:
            self.q.put_nowait(item)
        except queue.Full:
            self.dropped += 1


class _ZenohSide:
    """The recorder's zenoh session: subscribers and liveliness, all feeding the inbox."""

    def __init__(self, cfg: Config, keys: list[str], liveliness: bool, inbox: _Inbox):
        self.cfg, self.keys, self.liveliness, self.inbox = cfg, keys, liveliness, inbox
        self.session: zenoh.Session | None = None
        self._decls: list[Any] = []

    def connect(self, stop: Any) -> bool:
        self.session = bus.open_client_until(self.cfg.zenoh, stop, deadline=0.0)
        if self.session is None:
            return False
        put = self.inbox.put
        for k in self.keys:
            self._decls.append(self.session.declare_subscriber(
                k, lambda s: put((ZENOH, str(s.key_expr), s.payload.to_bytes(),
                                  time.time_ns()))))
        robot = self.cfg.robot
        if self.liveliness:
            self._decls.append(self.session.liveliness().declare_subscriber(
                topics.alive(robot, "*"),
                lambda s: put((ALIVE, str(s.key_expr), s.kind == zenoh.SampleKind.PUT,
                               time.time_ns())),
                history=True))
        self._decls.append(self.session.liveliness().declare_token(
            topics.alive(robot, "record")))
        return True

    def close(self) -> None:
        for d in reversed(self._decls):
            d.undeclare()
        self._decls.clear()
        if self.session is not None:
            self.session.close()
            self.session = None


def _can_reader(io: Any, inbox: _Inbox, stop: threading.Event, errors: list[str]) -> None:
    import can

    while not stop.is_set():
        try:
            frames = io.recv(0.2)
        except (can.CanError, OSError) as e:
            errors.append(str(e))
            return
        t = time.time_ns()
        for msg in frames:
            # interfaces that stamp frames on the epoch (socketcan, virtual) keep their
            # stamp as log time; others (device-relative clocks) get the receive time
            inbox.put((CAN, msg, int(msg.timestamp * 1e9) if msg.timestamp > 1e9 else t))


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    return record(cfg, args, StopFlag().install())


def record(cfg: Config, args: argparse.Namespace, stop: StopFlag | threading.Event) -> int:
    """Record until ``stop`` is set (or ``args.duration``); returns the exit code."""
    robot = cfg.robot
    keys = args.key or [topics.key(robot, "**")]
    if args.output and (args.max_bytes or args.max_seconds):
        print("proxgate record: --output writes one file; use --output-dir to rotate",
              file=sys.stderr)
        return 2
    if args.output and Path(args.output).exists():
        print(f"proxgate record: {args.output} exists; a recording is never overwritten",
              file=sys.stderr)
        return 2
    out_dir = Path(args.output).parent if args.output else Path(args.output_dir)
    try:  # before waiting for the router: a bad place to write is known at once
        out_dir.mkdir(parents=True, exist_ok=True)
        if not os.access(out_dir, os.W_OK):
            raise PermissionError(f"{out_dir}: not writable")
    except OSError as e:
        print(f"proxgate record: cannot write recordings into {out_dir} ({e}); give "
              "--output-dir DIR or --output FILE somewhere writable", file=sys.stderr)
        return 2
    config_blob = Path(cfg.path).read_bytes() if Path(cfg.path).is_file() else b""
    meta = {"robot": robot, "proxgate_version": __version__, "host": socket.gethostname(),
            "config": str(cfg.path), "keys": json.dumps(keys),
            "can": f"{cfg.can.interface}:{cfg.can.channel}" if args.can else "",
            "argv": json.dumps(sys.argv)}
    try:
        if args.profile == "ros2":
            if not args.output or args.can:
                print("proxgate record: --profile ros2 writes one bag directory --output DIR "
                      "and records no CAN", file=sys.stderr)
                return 2
            from proxgate.ros2_bag import Ros2BagRecorder

            rec = Ros2BagRecorder(cfg, args.output)
        else:
            rec = mcap_io.McapRecorder(
                args.output_dir, args.name or f"proxgate-{robot}", single_file=args.output,
                max_bytes=args.max_bytes, max_seconds=args.max_seconds,
                compression=args.compression, metadata=meta,
                attachments=[("config.yaml", "application/yaml", config_blob)] if config_blob
                else [])
    except ValueError as e:
        print(f"proxgate record: {e}", file=sys.stderr)
        return 2
    inbox = _Inbox(args.queue_size)
    reader_stop = threading.Event()
    can_bus = None
    can_errors: list[str] = []
    can_thread = None
    if args.can:
        import can

        from gateway.canio import open_can

        try:
            # socketcan: a raw socket with a large receive buffer and the kernel's drop
            # count (the default buffer drops bursts silently); other interfaces: python-can
            can_bus = open_can(cfg.can, ids=())
        except (can.CanError, OSError, ValueError, ImportError) as e:
            print(f"proxgate record: cannot open CAN {args.can}: {e}", file=sys.stderr)
            return 1
        can_thread = threading.Thread(target=_can_reader, name="record-can",
                                      args=(can_bus, inbox, reader_stop, can_errors),
                                      daemon=True)
    bus_name = str(cfg.can.channel)
    zen = _ZenohSide(cfg, keys, not args.no_liveliness, inbox)
    where = args.output or f"{args.output_dir}/"
    write_error = None
    try:
        if can_thread:
            can_thread.start()
        t_end = time.monotonic() + args.duration if args.duration else None
        next_flush = time.monotonic() + args.flush_seconds
        ready = False
        while not stop.is_set():
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                break
            if zen.session is None:
                # one attempt (about 1 s) per pass; CAN keeps being queued meanwhile
                if zen.connect(stop):
                    print(f"proxgate record: recording {', '.join(keys)}"
                          f"{' and CAN ' + args.can if args.can else ''} into {where}",
                          file=sys.stderr, flush=True)
                elif not ready:
                    print(f"proxgate record: waiting for the zenoh router at "
                          f"{cfg.zenoh.router}", file=sys.stderr, flush=True)
                if not ready:
                    sdnotify.ready()
                    ready = True
            try:
                _drain(inbox, rec, bus_name, max_items=10_000, timeout=0.1)
                if now >= next_flush:
                    rec.flush()
                    next_flush = now + args.flush_seconds
                    sdnotify.watchdog()
            except OSError as e:  # disk full, file system gone: stop, keep what is written
                write_error = e
                break
            if can_errors:
                print(f"proxgate record: CAN error: {can_errors[0]}", file=sys.stderr)
                break
        sdnotify.stopping()
    finally:
        reader_stop.set()
        zen.close()
        if can_thread and can_thread.is_alive():
            can_thread.join(2.0)
        if can_bus is not None:
            can_bus.close()
        try:
            if write_error is None:
                _drain(inbox, rec, bus_name, max_items=None, timeout=0.0)
        except OSError as e:
            write_error = e
        try:
            files = rec.close()
        except OSError as e:
            write_error = write_error or e
            files = list(rec.files)
    if write_error is not None:
        print(f"proxgate record: write error, recording stopped: {write_error}",
              file=sys.stderr)
    total = sum(rec.counts.values())
    notes = []
    if inbox.dropped:
        notes.append(f"{inbox.dropped} dropped (queue full)")
    if rec.raw_payloads:
        notes.append(f"{rec.raw_payloads} non-JSON payloads kept raw")
    if can_bus is not None and can_bus.kernel_drops:
        notes.append(f"{can_bus.kernel_drops} CAN frames dropped by the kernel")
    print(f"proxgate record: {total} messages in {len(files)} file(s)"
          + "".join(f", {n}" for n in notes), file=sys.stderr)
    for f in files:
        print(f"  {f} ({os.path.getsize(f) if f.exists() else 0} bytes)", file=sys.stderr)
    return 1 if can_errors or write_error is not None else 0


def _drain(inbox: _Inbox, rec: mcap_io.McapRecorder, bus_name: str,
           max_items: int | None, timeout: float) -> None:
    n = 0
    block = timeout > 0
    while max_items is None or n < max_items:
        try:
            item = inbox.q.get(timeout=timeout) if block else inbox.q.get_nowait()
        except queue.Empty:
            return
        block = False
        n += 1
        kind = item[0]
        if kind == ZENOH:
            rec.write_zenoh(item[1], item[2], item[3])
        elif kind == ALIVE:
            rec.write_liveliness(item[1], item[2], item[3])
        else:
            rec.write_can(item[1], bus_name, item[2])
