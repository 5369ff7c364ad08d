"""``proxgate firmware-sim``: the simulated boards on a real (or virtual) CAN bus.

The shell around ``firmware_sim.board.Firmware``: opens the python-can bus of the config,
runs the boards on ``time.monotonic`` deadlines, feeds them command frames read by a
receive thread (without blocking the send schedule), and takes the ground truth from a
timeline file or from zenoh ``proxgate/<robot>/world/truth``.
"""

from __future__ import annotations

import argparse
import functools
import queue
import socket
import struct
import sys
import threading
import time
from typing import Any, TextIO

import can

from common import sdnotify, topics
from common.config import Config, ConfigError
from common.process import StopFlag, add_config_args, load_config
from firmware_sim import cboard
from firmware_sim.board import Firmware
from firmware_sim.faults import FAULT_KINDS, Fault, parse_fault_spec
from firmware_sim.timeline import Timeline, load_timeline, parse_world_truth
from protocol import codec

PROCESS = "firmware-sim"
RX_POLL_S = 0.1
WAKE_TICK_S = 0.002  # the loop's finest granularity: frames are sent at most this late
MAX_SLEEP_S = 0.02  # bound on a command's wait when no frame is due (standby, silent)
SEND_TIMEOUT_S = 0.01

EPILOG = f"""\
fault kinds (--fault BOARD:KIND:AT_S[:DURATION_S], or the timeline's faults: list;
DURATION_S omitted = until the end):
  silent          no frames at all
  freeze-counter  data frames keep one alive counter value
  bad-crc         data frames with a wrong CRC
  bad-dlc         data frames 7 bytes long
  babble          floods its data id (the latest data frame again) at ~2000 frames/s
  sensor-error    raises the cap_watchdog flag (timeline: any flag with flag:), state fault
  reboot          silent 0.5 s, then heartbeat boot, counters reset, then operational

ground truth: without --timeline, from zenoh {topics.world_truth("<robot>")}
(boards with no truth yet see nothing). With --timeline FILE (YAML; docs/firmware_sim.md):
  duration_s: 10
  boards:
    3: [{{t: 0.0, distance_mm: null, material: none}},
        {{t: 1.0, distance_mm: 180, material: human}}]
  faults: [{{board: 5, kind: silent, at_s: 2.0, duration_s: 3.0}}]
a timeline run opens no zenoh session unless --router is given.

Prints one line per second to stderr (frames sent per board); exits 0 after --duration
or on SIGTERM/SIGINT. Kinds: {", ".join(FAULT_KINDS)}.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ("Simulate the proximity boards: each sends its data frames (100 Hz) "
                     "and heartbeats on the CAN bus, from ground truth per sensor, obeys "
                     "command frames and acknowledges them, and shows faults on demand.")
    p.epilog = EPILOG
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    add_config_args(p, can=True)
    p.add_argument("--timeline", metavar="FILE", default=None,
                   help="scripted ground truth and faults (YAML) instead of zenoh world/truth")
    p.add_argument("--boards", metavar="1,2,...", default=None,
                   help="simulate only these board ids (default: every board of the config)")
    p.add_argument("--seed", metavar="N", type=int, default=0,
                   help="seed of the sensor noise and board spreads (default 0)")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="exit 0 after S seconds (default: the timeline's duration_s, "
                   "else run until SIGTERM/SIGINT)")
    p.add_argument("--fault", metavar="BOARD:KIND:AT_S[:DURATION_S]", action="append",
                   default=[], help="inject a fault (repeatable); kinds below")
    p.add_argument("--impl", choices=("python", "c"), default="python",
                   help="the boards' firmware: this Python core (default) or the C firmware "
                   "(firmware/build/proxgate-board, on SocketCAN or a can-hub), the sensor physics "
                   "from Python either way")


def parse_boards(spec: str | None, cfg: Config) -> list[int]:
    if spec is None:
        return list(cfg.board_ids)
    expected = f"a comma-separated list of board ids of the config {list(cfg.board_ids)}"
    try:
        ids = [int(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise ConfigError("--boards", "boards", expected, spec) from None
    if not ids or any(b not in cfg.board_ids for b in ids) or len(set(ids)) != len(ids):
        raise ConfigError("--boards", "boards", expected, spec)
    return ids


class TruthFeed:
    """Latest world/truth from zenoh; written by the zenoh callback thread only."""

    def __init__(self) -> None:
        self.latest: dict[int, tuple[float | None, str]] = {}
        self.version = 0
        self.received = 0
        self.bad = 0

    def on_sample(self, sample: Any) -> None:
        try:
            msg = topics.loads(sample.payload.to_bytes(), required=("sensors",))
            truth = parse_world_truth(msg)
        except topics.PayloadError:
            self.bad += 1
            return
        self.received += 1
        self.latest = {**self.latest, **truth}
        self.version += 1


class ZenohLink:
    """Session, liveliness token and (optionally) the truth subscriber.

    ``common.bus`` keeps retrying the router, so the session is opened on a thread:
    the boards start sending at once (seeing nothing) and SIGTERM is never stuck behind
    a router that is not up yet.
    """

    def __init__(self, cfg: Config, feed: TruthFeed | None):
        self.cfg, self.feed = cfg, feed
        self.session: Any = None
        self._handles: list[Any] = []
        self._lock = threading.Lock()
        self._closed = False
        threading.Thread(target=self._open, name="zenoh-open", daemon=True).start()

    def _open(self) -> None:
        from common import bus

        s = bus.open_session(self.cfg.zenoh)
        with self._lock:
            if self._closed:
                s.close()
                return
            self.session = s
            self._handles.append(s.liveliness().declare_token(
                topics.alive(self.cfg.robot, PROCESS)))
            if self.feed is not None:
                self._handles.append(s.declare_subscriber(
                    topics.world_truth(self.cfg.robot), self.feed.on_sample))

    def close(self) -> None:
        with self._lock:
            self._closed = True
            for h in reversed(self._handles):
                h.undeclare()
            self._handles.clear()
            if self.session is not None:
                self.session.close()
                self.session = None


_CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame: id, len, pad, res0, res1, data[8]


def _raw_socketcan_sender(bus: can.BusABC) -> Any:
    """A non-blocking write of a classic frame to a SocketCAN bus' socket, or None.

    python-can's ``SocketcanBus.send`` runs a select(), logging and a generic frame
    builder per frame (~95 us each inside the VM); the boards' schedule must never block
    on a full transmit queue either, so the shell packs the standard-id frame itself
    and writes with MSG_DONTWAIT; a refused frame counts as a transmit error.
    """
    try:
        from can.interfaces.socketcan.socketcan import SocketcanBus
    except ImportError:  # not on Linux
        return None
    if not isinstance(bus, SocketcanBus):
        return None
    sock = bus.socket
    flags = socket.MSG_DONTWAIT
    pack = _CAN_FRAME.pack

    def send(msg: can.Message) -> None:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_fd or msg.is_error_frame:
            raise OSError("the boards send classic standard-id data frames only")
        sock.send(pack(msg.arbitration_id, len(msg.data), bytes(msg.data)), flags)

    return send


def open_bus(cfg: Config) -> can.BusABC:
    """The config's bus, receiving command frames only (kernel filter on SocketCAN)."""
    return can.Bus(interface=cfg.can.interface, channel=cfg.can.channel,
                   can_filters=[{"can_id": codec.CMD_BASE, "can_mask": 0x7F0,
                                 "extended": False}])


class Shell:
    """Runs a Firmware on the wall clock against a python-can bus."""

    def __init__(self, fw: Firmware, bus: can.BusABC, *, feed: TruthFeed | None = None,
                 log: TextIO | None = None, truth_name: str = "timeline"):
        self.fw, self.bus, self.feed = fw, bus, feed
        self.log = log if log is not None else sys.stderr
        self.truth_name = truth_name
        self.rx: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self.tx_errors = 0
        self.commands = 0
        self.sent_total: dict[int, int] = {}
        self._rx_stop = threading.Event()
        self._feed_version = 0
        self._raw_send = _raw_socketcan_sender(bus)

    def _rx_loop(self) -> None:
        while not self._rx_stop.is_set():
            try:
                msg = self.bus.recv(timeout=RX_POLL_S)
            except can.CanError:
                continue
            except Exception:  # noqa: BLE001 - bus closed under us at shutdown
                if self._rx_stop.is_set():
                    return
                raise
            if msg is not None and not msg.is_error_frame:
                self.rx.put(msg)

    def _send(self, msgs: list[can.Message], counts: dict[int, int]) -> None:
        raw = self._raw_send
        for m in msgs:
            try:
                if raw is not None:
                    raw(m)
                else:
                    self.bus.send(m, timeout=SEND_TIMEOUT_S)
            except (can.CanError, OSError):
                self.tx_errors += 1
                continue
            b = m.arbitration_id & 0xF
            counts[b] = counts.get(b, 0) + 1
            self.sent_total[b] = self.sent_total.get(b, 0) + 1

    def run(self, stop: StopFlag, duration: float | None = None) -> int:
        rx = threading.Thread(target=self._rx_loop, name="can-rx", daemon=True)
        rx.start()
        fw = self.fw
        start = time.monotonic()
        next_log = 1.0
        counts: dict[int, int] = {}
        sdnotify.ready(f"{len(fw.boards)} boards on {self.bus.channel_info}")
        rxq = self.rx
        try:
            while not stop.is_set():
                t = time.monotonic() - start
                if duration is not None and t >= duration:
                    break
                feed = self.feed
                if feed is not None and feed.version != self._feed_version:
                    self._feed_version = feed.version
                    fw.set_truth(feed.latest)
                out: list[can.Message] = []
                while not rxq.empty():  # this thread is the only consumer
                    self.commands += 1
                    out += fw.receive(rxq.get_nowait(), t)
                out += fw.step(t)
                if out:
                    self._send(out, counts)
                if t >= next_log:
                    self._log(t, counts)
                    counts = {}
                    next_log += 1.0
                    if next_log <= t:
                        next_log = t + 1.0
                    sdnotify.watchdog()
                # wake for the next frame due, but not more often than every WAKE_TICK_S:
                # boards due within a tick share one wake (frames up to a tick late)
                wake = min(max(fw.next_wake, t + WAKE_TICK_S), next_log, t + MAX_SLEEP_S)
                if duration is not None:
                    wake = min(wake, duration)
                dt = wake - (time.monotonic() - start)
                if dt > 0:
                    time.sleep(dt)
        finally:
            sdnotify.stopping()
            self._rx_stop.set()
            rx.join(timeout=2 * RX_POLL_S + 1.0)
            t = time.monotonic() - start
            per = " ".join(f"{b}:{self.sent_total.get(b, 0)}" for b in fw.boards)
            print(f"firmware-sim: stopped after {t:.1f}s; frames sent {per} "
                  f"commands={self.commands} tx_errors={self.tx_errors}", file=self.log,
                  flush=True)
        return 0

    def _log(self, t: float, counts: dict[int, int]) -> None:
        per = " ".join(f"{b}:{counts.get(b, 0)}" for b in self.fw.boards)
        extra = ""
        if self.feed is not None:
            extra = f" truth_msgs={self.feed.received} truth_bad={self.feed.bad}"
        print(f"firmware-sim t={t:.0f}s frames/s {per} commands={self.commands} "
              f"tx_errors={self.tx_errors} truth={self.truth_name}{extra}",
              file=self.log, flush=True)


def build_firmware(cfg: Config, board_ids: list[int], seed: int, faults: list[Fault],
                   timeline: Timeline | None) -> Firmware:
    fw = Firmware(cfg, seed=seed, boards=board_ids, faults=faults)
    if timeline is not None:
        for b, board in fw.boards.items():
            board.truth_source = functools.partial(timeline.truth, b)
            if timeline.temperature:
                board.temperature_source = functools.partial(timeline.temperature_c, b)
    return fw


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    board_ids = parse_boards(args.boards, cfg)
    timeline = load_timeline(args.timeline, cfg.board_ids) if args.timeline else None
    faults = [parse_fault_spec(s) for s in args.fault]
    for f in faults:
        if f.board not in board_ids:
            raise ConfigError("--fault", "fault.board", f"a simulated board {board_ids}",
                              f.board)
    if timeline is not None:  # a timeline may script boards this run does not simulate
        faults += [f for f in timeline.faults if f.board in board_ids]
    duration = args.duration if args.duration is not None else (
        timeline.duration_s if timeline is not None else None)
    if duration is not None and duration <= 0:
        raise ConfigError("--duration", "duration", "a duration > 0 s", duration)
    fw = build_firmware(cfg, board_ids, args.seed, faults, timeline)
    impl = getattr(args, "impl", "python")
    if impl == "c":
        if cfg.can.interface not in ("socketcan", "hub"):
            raise ConfigError("--impl", "impl", "c runs on SocketCAN or a can-hub (--can "
                              "socketcan:CHANNEL or hub:NAME)",
                              f"{cfg.can.interface}:{cfg.can.channel}")
        try:
            cboard.binary()
        except FileNotFoundError as e:
            print(f"proxgate firmware-sim: {e}", file=sys.stderr)
            return 1

    stop = StopFlag()
    if threading.current_thread() is threading.main_thread():
        stop.install()
    feed = TruthFeed() if timeline is None else None
    link = ZenohLink(cfg, feed) if (timeline is None or args.router) else None
    if impl == "c":
        print(f"firmware-sim: boards {board_ids} on {cfg.can.interface}:{cfg.can.channel} "
              f"(C firmware), "
              f"truth from {'timeline ' + timeline.path if timeline else 'zenoh'}, "
              f"{len(faults)} faults, seed {args.seed}", file=sys.stderr, flush=True)
        sdnotify.ready(f"{len(board_ids)} C boards on {cfg.can.channel}")
        try:
            return cboard.CShell(fw, faults, cfg.can.channel, duration=duration,
                                 feed=feed, interface=cfg.can.interface).run(stop)
        finally:
            sdnotify.stopping()
            if link is not None:
                link.close()
    try:
        bus = open_bus(cfg)
    except (can.CanError, OSError, ValueError) as e:
        print(f"proxgate firmware-sim: cannot open CAN {cfg.can.interface}:{cfg.can.channel}: "
              f"{e}", file=sys.stderr)
        if link is not None:
            link.close()
        return 1
    print(f"firmware-sim: boards {board_ids} on {cfg.can.interface}:{cfg.can.channel}, "
          f"truth from {'timeline ' + timeline.path if timeline else 'zenoh'}, "
          f"{len(faults)} faults, seed {args.seed}", file=sys.stderr, flush=True)
    shell = Shell(fw, bus, feed=feed, truth_name="timeline" if timeline else "zenoh")
    try:
        return shell.run(stop, duration)
    finally:
        bus.shutdown()
        if link is not None:
            link.close()
