"""``proxgate gateway``: the daemon between the boards' CAN bus and zenoh.

The I/O shell around ``gateway.core.Gateway``: reads frames (``gateway.canio``), feeds the
core, publishes what it returns on zenoh, forwards command requests from
``gateway/command/<board>`` to the bus, and speaks systemd's notify protocol (READY once
CAN and zenoh are up, WATCHDOG from the receive loop, STOPPING on SIGTERM).
"""

from __future__ import annotations

import argparse
import errno
import queue
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import zenoh

from common import bus, realtime, sdnotify, topics
from common.config import Config
from common.process import StopFlag, add_config_args, load_config
from gateway import baselines
from gateway.canio import PythonCanIO, SocketCanIO, link_is_up, open_can
from gateway.core import REBASELINE_HOWTO, FrameClock, Gateway
from protocol import codec

CanIO = SocketCanIO | PythonCanIO

#: The loop runs the core's timeouts (and answers commands, SIGTERM) this often: a fine
#: enough grain for the 30 ms stale timeout, and cheap.
POLL_PERIOD_S = 0.005
#: Under a backlog, run the timeouts and periodic publications at least this often.
BACKLOG_POLL_S = 0.02
#: Frames of one receive batch are decoded this many at a time and their messages then
#: put back to back (``publish_batch``): puts in a row cost zenoh far less than puts
#: between other work (under the VM's emulation 0.39 against 0.82 ms a put, and groups of
#: 64 let the gateway catch up where 16 did not; docs/firmware_sim.md "Full rate on
#: vcan0"). A batch holds only what queued while the loop was busy: natively, at the bus's
#: 1.1 frames/ms, one frame, so nothing waits; behind by a group, the first message of it
#: waits for the other 63 decodes (about 0.5 ms natively).
PUT_GROUP = 64
#: The put thread's queue holds at most this many groups; a full queue makes the receive
#: loop wait (frames then queue in the kernel, where an overflow is counted as kernel
#: drops), so a stalled zenoh never grows the gateway's memory.
PUT_QUEUE_GROUPS = 256
#: A put that has not returned after this long counts as failed (the daemon exits and is
#: restarted): no longer than the unit's WatchdogSec (2 s), which the receive loop keeps
#: feeding while the put thread is stuck.
PUT_STALL_S = 1.0
#: While the CAN link is down the socket is reopened after this long, doubling up to
#: REOPEN_MAX_S (and back to the start once it is up again).
REOPEN_MIN_S = 0.1
REOPEN_MAX_S = 2.0
#: recv errors that mean the link is gone (interface down, removed), not a bug
LINK_ERRNOS = frozenset({errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.ENETUNREACH})


def link_lost(e: BaseException) -> bool:
    """Whether a receive error means the CAN link went away (survived in-process)."""
    if isinstance(e, OSError) and e.errno in LINK_ERRNOS:
        return True
    return isinstance(e, can.CanOperationError)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Decode the proximity boards' CAN frames (DLC, CRC, alive counter), turn them into "
        "distance, material and approach speed with each board's calibration, track each "
        "board's health, and publish proxgate/<robot>/proximity/<board>, health/<board> and "
        "gateway/stats on zenoh (docs/topics.md). Command requests on "
        "gateway/command/<board> are sent to the board; the result is published on "
        "gateway/command_ack/<board>. Under systemd (Type=notify) it reports READY once CAN "
        "and zenoh are up and feeds the watchdog from its receive loop (docs/gateway.md).")
    add_config_args(p, can=True)
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="exit 0 after S seconds (default: run until SIGTERM/SIGINT)")
    p.add_argument("--state-dir", metavar="DIR", default=None,
                   help="where the boards' stored baselines are (baselines.json), overriding "
                   "gateway.state_dir (default: $STATE_DIRECTORY, else /var/lib/proxgate)")
    p.add_argument("--status-every", metavar="S", type=float, default=10.0,
                   help="print a one-line summary to stderr every S seconds (0: never; "
                   "default 10)")


class Publishers:
    """One declared zenoh publisher per key, declared on first use."""

    def __init__(self, session: zenoh.Session, robot: str):
        self.session = session
        self._pubs: dict[str, Any] = {}
        self._prox = topics.proximity(robot, "")
        self._health = topics.health(robot, "")
        self.errors = 0

    def get(self, key: str) -> Any:
        pub = self._pubs.get(key)
        if pub is None:
            if key.startswith(self._prox):
                # one message per frame: under congestion the next frame (10 ms) replaces it
                pub = self.session.declare_publisher(
                    key, priority=zenoh.Priority.INTERACTIVE_HIGH,
                    congestion_control=zenoh.CongestionControl.DROP)
            elif key.startswith(self._health):
                pub = self.session.declare_publisher(
                    key, priority=zenoh.Priority.INTERACTIVE_HIGH,
                    congestion_control=zenoh.CongestionControl.BLOCK)
            else:
                pub = self.session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._pubs[key] = pub
        return pub

    def undeclare(self) -> None:
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001 - best effort at shutdown
                pass
        self._pubs.clear()


def load_baselines(cfg: Config, file: Path) -> tuple[dict[int, tuple[float, float]], list[str]]:
    """The stored baselines for ``Gateway(baselines=...)`` and what to tell the operator.
    Raises ``BaselineFileError`` for a malformed file."""
    stored = baselines.load(file, cfg.robot)
    out = {b: (s.cap_baseline_ff, s.ind_baseline_raw) for b, s in stored.items()
           if b in cfg.board_ids}
    notes = []
    missing = [b for b in cfg.board_ids if b not in out
               and not (cfg.board(b).calibration.cap_baseline_ff
                        and cfg.board(b).calibration.ind_baseline)]
    if missing:
        notes.append(
            f"boards {missing} have no stored baseline in {file}: they stay not ok (reason "
            f"baseline) until re-baselined with nothing within {cfg.sensors.max_range_mm:g} "
            f"mm of them: {REBASELINE_HOWTO}")
    return out, notes


def store_baseline_updates(gw: Gateway, file: Path, robot: str) -> str | None:
    """Write what the core adopted from its own re-baselines; a line for the log."""
    if not gw.baseline_updates:
        return None
    changes = dict(gw.baseline_updates)
    gw.baseline_updates.clear()
    try:
        baselines.update(file, robot, changes, source="rebaseline")
    except (OSError, baselines.BaselineFileError) as e:
        return (f"cannot store the new baselines of boards {sorted(changes)} in {file}: {e} "
                f"(in use until the gateway restarts)")
    return f"stored the new baselines of boards {sorted(changes)} in {file}"


def run(args: argparse.Namespace) -> int:
    extra = {"gateway": {"state_dir": args.state_dir}} if getattr(args, "state_dir", None) \
        else None
    cfg = load_config(args, extra)
    robot = cfg.robot
    bfile = baselines.path(cfg)
    try:
        stored, notes = load_baselines(cfg, bfile)
    except baselines.BaselineFileError as e:
        print(f"proxgate gateway: {e}", file=sys.stderr)
        return 1
    for n in notes:
        print(f"proxgate gateway: {n}", file=sys.stderr, flush=True)
    ids = [base + b for b in cfg.board_ids
           for base in (codec.DATA_BASE, codec.STATUS_BASE, codec.ACK_BASE)]
    args.reopen = lambda: open_can(cfg.can, ids)
    try:
        io = open_can(cfg.can, ids)
    except (OSError, ValueError, ImportError) as e:
        print(f"proxgate gateway: cannot open CAN {cfg.can.interface}:{cfg.can.channel}: {e}",
              file=sys.stderr)
        return 1
    try:
        return _serve(args, cfg, io, robot, stored, bfile)
    finally:
        io.close()


Messages = list[tuple[str, bytes]]


def publish_batch(msgs: list[can.Message],
                  on_message: Callable[[can.Message], Messages],
                  submit: Callable[[Messages], None]) -> None:
    """Decode ``msgs`` (one receive batch, in order) ``PUT_GROUP`` at a time with
    ``on_message`` (the core's ``on_message_encoded``, stamped) and ``submit`` each
    group's messages, in order, to be put back to back."""
    for i in range(0, len(msgs), PUT_GROUP):
        out = [o for m in msgs[i:i + PUT_GROUP] for o in on_message(m)]
        if out:
            submit(out)


def put_now(get_pub: Callable[[str], Any]) -> Callable[[Messages], None]:
    """A ``submit`` that puts each message in the caller's thread, in order."""
    cache: dict[str, Any] = {}

    def submit(msgs: Messages) -> None:
        for key, raw in msgs:
            pub = cache.get(key)
            if pub is None:
                pub = cache[key] = get_pub(key)
            pub.put(raw)
    return submit


class PutFailed(RuntimeError):
    """A zenoh put raised or stalled (``PutThread``): the daemon must not run on."""


class PutThread:
    """The daemon's zenoh puts, made by a thread of their own in the order submitted.

    Under the VM's emulation a put costs about 0.8 ms when made between other work and
    0.4 ms after another put; from their own thread the puts follow each other while the
    receive loop decodes the next frames, and every board's 100 messages/s reach a
    subscriber where grouped puts in the loop's thread delivered 88-128
    (docs/firmware_sim.md "Full rate on vcan0"). Natively the hand-over costs a thread
    wake-up (docs/gateway.md).

    A put that raises stops the thread, and one that has not returned after
    ``stall_s`` counts as failed: the next ``submit`` (at least the periodic health,
    every second) raises either, so the daemon exits non-zero and systemd restarts it,
    while its subscribers see the boards stale, instead of running on unpublished.
    """

    def __init__(self, get_pub: Callable[[str], Any], maxsize: int = PUT_QUEUE_GROUPS,
                 stall_s: float = PUT_STALL_S, clock: Callable[[], float] = time.monotonic):
        self._queue: queue.Queue[Messages | None] = queue.Queue(maxsize)
        self._put = put_now(get_pub)
        self._stall_s = stall_s
        self._clock = clock
        #: when the group being put was taken from the queue (None: waiting for one)
        self._busy_since: float | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="gateway zenoh put",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            msgs = self._queue.get()
            if msgs is None:
                return
            self._busy_since = self._clock()
            try:
                self._put(msgs)
            except BaseException as e:  # noqa: BLE001 - handed to the receive loop
                self.error = e
                return
            self._busy_since = None

    def _check(self) -> None:
        if self.error is not None:
            raise PutFailed(f"a zenoh put failed: {self.error!r}") from self.error
        since = self._busy_since
        if since is not None and self._clock() - since > self._stall_s:
            raise PutFailed(f"a zenoh put has not returned for {self._clock() - since:.1f} "
                               f"s (limit {self._stall_s:g} s)")

    def submit(self, msgs: Messages) -> None:
        """Queue ``msgs`` to be put in order; waits while the queue is full. Raises if
        the thread has failed or a put has stalled."""
        while True:
            self._check()
            try:
                self._queue.put(msgs, timeout=0.1)
                return
            except queue.Full:
                continue

    def close(self, timeout: float = 2.0) -> str | None:
        """Put what is queued, then stop the thread (waiting at most ``timeout`` s for
        each); what went wrong, if anything: a put's error, or a thread that is still
        putting (then its publishers must not be undeclared under it)."""
        if self._thread.is_alive():
            try:
                self._queue.put(None, timeout=timeout)
            except queue.Full:
                pass
            self._thread.join(timeout)
        if self.error is not None:
            return f"a zenoh put failed: {self.error!r}"
        if self._thread.is_alive():
            return (f"the zenoh put thread did not finish within {timeout:g} s; "
                    f"{self._queue.qsize()} groups of messages were not put")
        return None

    @property
    def running(self) -> bool:
        return self._thread.is_alive()


def _serve(args: argparse.Namespace, cfg: Config, io: CanIO, robot: str,
           stored: dict[int, tuple[float, float]] | None = None,
           bfile: Path | None = None) -> int:
    print(f"proxgate gateway: CAN {io.describe()}; connecting to zenoh {cfg.zenoh.router}",
          file=sys.stderr, flush=True)
    with bus.open_session(cfg.zenoh) as session:  # blocks until the router answers
        stop = StopFlag().install()
        token = session.liveliness().declare_token(topics.alive(robot, "gateway"))
        requests: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()

        def on_request(sample: zenoh.Sample) -> None:
            # zenoh's thread: hand over only, the core is single-threaded
            requests.put((str(sample.key_expr), sample.payload.to_bytes()))

        sub = session.declare_subscriber(topics.gateway_command(robot, "*"), on_request)
        pubs = Publishers(session, robot)
        # frames that queued while the router was awaited are old: not published as new
        stale = io.discard_pending()
        if stale:
            print(f"proxgate gateway: discarded {stale} frames received before zenoh was up",
                  file=sys.stderr, flush=True)
        t_start = time.monotonic()
        gw = Gateway(cfg, t0=t_start, baselines=stored)
        gw.wall_offset = time.time() - t_start
        rt = realtime.make_this_thread_realtime("gateway receive loop")  # not zenoh's
        if rt:
            print(f"proxgate gateway: {rt}", file=sys.stderr, flush=True)
        sdnotify.ready(f"CAN {io.describe()}, zenoh {cfg.zenoh.router}")
        print(f"proxgate gateway: up, {len(cfg.boards)} boards, publishing "
              f"{topics.proximity(robot)}", file=sys.stderr, flush=True)
        putter = PutThread(pubs.get)
        problem = None
        try:
            _loop(args, gw, io, pubs, requests, stop, t_start, bfile=bfile,
                  reopen=getattr(args, "reopen", None), submit=putter.submit)
        except PutFailed as e:
            problem = f"{e}; stopping (the boards' topics go stale)"
        finally:
            sdnotify.stopping()
            closing = putter.close(timeout=2.0 if problem is None else 0.5)
            problem = problem or closing
            if problem is not None:
                print(f"proxgate gateway: {problem}", file=sys.stderr, flush=True)
            sub.undeclare()
            if not putter.running:  # else the session's close takes them down
                pubs.undeclare()
            token.undeclare()
    print("proxgate gateway: stopped", file=sys.stderr, flush=True)
    return 0 if problem is None else 1


def _loop(args: argparse.Namespace, gw: Gateway, io: CanIO, pubs: Publishers,
          requests: queue.SimpleQueue, stop: StopFlag, t_start: float,
          clock: Any = time.monotonic, wall: Any = time.time,
          bfile: Path | None = None, reopen: Any = None, sleep: Any = time.sleep,
          submit: Callable[[Messages], None] | None = None) -> None:
    """The receive loop. Every timeout runs on ``clock`` (monotonic); ``wall`` only gives
    the payloads' epoch times and maps the kernel's (wall-clock) receive stamps onto
    ``clock`` (``FrameClock``), so a step of the wall clock hides nothing.

    When the CAN link goes away (``link_lost``), every board is published ``lost`` at
    once and ``reopen()`` is tried with backoff (REOPEN_MIN_S doubling to REOPEN_MAX_S)
    until a socket is open on an interface that is up; the boards return to ok on their
    own fresh frames (``Gateway.on_link_up``). Without ``reopen`` a link error ends the
    loop (raised).

    Every message goes to ``submit`` (a list at a time, in order): the daemon's
    ``PutThread.submit``; by default ``put_now``, in this thread."""
    cur: CanIO | None = io
    backoff = REOPEN_MIN_S
    next_try = float("inf")
    drops_base = 0
    wd = sdnotify.watchdog_period()
    now = clock()
    frame_clock = FrameClock()
    next_wd = now
    end = t_start + args.duration if args.duration is not None else float("inf")
    every = args.status_every
    next_status = now + every if every and every > 0 else float("inf")
    on_message = gw.on_message_encoded
    encode = gw.encode
    if submit is None:
        submit = put_now(pubs.get)

    def publish(out: list[tuple[str, dict]]) -> None:
        if out:
            submit([(k, encode(k, p)) for k, p in out])
    # Health timeouts are judged only when the receive queue is drained: a board whose
    # frames wait in the kernel's queue while this loop is busy is late, not stale.  Under
    # a sustained backlog they are judged at the receive time of the newest frame handled.
    drained = True
    t_poll = now
    t_last_rx = now
    last_poll_wall = now
    while not stop.is_set() and now < end:
        if drained:
            wait = last_poll_wall + POLL_PERIOD_S - now
            wait = wait if wait > 0.0 else 0.0
        else:
            wait = 0.0
        if cur is None:
            msgs = []
            if clock() >= next_try:
                cur, backoff, next_try = _reopen(gw, reopen, publish, clock, backoff)
            else:
                sleep(min(wait if wait > 0 else POLL_PERIOD_S, max(0.0, next_try - clock())))
        else:
            try:
                msgs = cur.recv(wait)
            except Exception as e:  # noqa: BLE001 - sorted by link_lost
                if reopen is None or not link_lost(e):
                    raise
                print(f"proxgate gateway: CAN link lost ({e}): every board lost; reopening "
                      f"every {REOPEN_MIN_S:g}..{REOPEN_MAX_S:g} s", file=sys.stderr,
                      flush=True)
                publish(gw.on_link_down(clock(), "link_down"))
                drops_base += cur.kernel_drops
                try:
                    cur.close()
                except Exception:  # noqa: BLE001 - the socket is gone anyway
                    pass
                cur = None
                backoff = REOPEN_MIN_S
                next_try = clock() + backoff
                msgs = []
        if msgs:
            t_now = clock()
            off = wall() - t_now
            gw.wall_offset = off
            publish_batch(msgs, lambda m, off=off, t_now=t_now: on_message(
                m, frame_clock(m.timestamp, off, t_now)), submit)
            t_last_rx = frame_clock.last
            drained = False
        else:
            drained = True
        now = clock()
        gw.wall_offset = wall() - now
        while True:
            try:
                key, raw = requests.get_nowait()
            except queue.Empty:
                break
            frame, out = gw.on_command_request(key.rsplit("/", 1)[-1], raw, now)
            if frame is not None:
                try:
                    if cur is None:
                        raise OSError(errno.ENETDOWN, "the CAN link is down")
                    cur.send(frame)
                except Exception as e:  # noqa: BLE001 - a failed send is reported, not fatal
                    print(f"proxgate gateway: cannot send {frame}: {e}", file=sys.stderr)
            publish(out)
        if now - last_poll_wall >= (POLL_PERIOD_S if drained else BACKLOG_POLL_S):
            t = now if drained else min(now, t_last_rx)
            if t > t_poll:
                t_poll = t
            last_poll_wall = now
            gw.set_kernel_drops(drops_base + (cur.kernel_drops if cur is not None else 0))
            publish(gw.poll(t_poll))
        if gw.baseline_updates and bfile is not None:
            line = store_baseline_updates(gw, bfile, gw.robot)
            print(f"proxgate gateway: {line}", file=sys.stderr, flush=True)
        if gw.notices:
            for n in gw.notices:
                print(f"proxgate gateway: {n}", file=sys.stderr, flush=True)
            gw.notices.clear()
        if wd is not None and now >= next_wd:
            sdnotify.watchdog()
            next_wd = now + wd
        if now >= next_status:
            next_status = now + every
            c = gw.counts()
            dropped = {r: n for r, n in c["dropped"].items() if n}
            states = " ".join(f"{b}:{gw.health_state(b)}" for b in gw.board_ids)
            print(f"proxgate gateway: frames {c['total']} decoded {c['decoded']} dropped "
                  f"{dropped} kernel_drops {gw.kernel_drops} link {gw.link_state} health "
                  f"{states}", file=sys.stderr, flush=True)
    if cur is not None and cur is not io:
        cur.close()


def _reopen(gw: Gateway, reopen: Any, publish: Any, clock: Any,
            backoff: float) -> tuple[CanIO | None, float, float]:
    """One try at reopening the CAN link: (io or None, next backoff, next try time)."""
    try:
        new = reopen()
    except (OSError, ValueError, can.CanError):
        new = None  # not there (yet): removed, or its driver not loaded
    else:
        if link_is_up(getattr(new, "channel", "")) is False:
            new.close()
            new = None
    if new is None:
        backoff = min(2 * backoff, REOPEN_MAX_S)
        return None, backoff, clock() + backoff
    print(f"proxgate gateway: CAN link back ({new.describe()}); boards ok again on their "
          f"fresh frames", file=sys.stderr, flush=True)
    publish(gw.on_link_up(clock(), "link_down"))
    return new, REOPEN_MIN_S, float("inf")
