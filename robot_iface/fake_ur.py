"""A packet-level fake UR controller: streams realtime packets, obeys speedj/stopj.

For tests and demos of the ``ur-cb2`` backend without a robot.  Two layers:

* :class:`FakeUrModel` (pure; time is an argument): joint state integrated from the
  received script lines, realtime packets built with :func:`robot_iface.ur_rt.build`,
  every line recorded.  Semantics mimic a CB2: ``speedj(qd, a, t)`` ramps towards ``qd``
  with acceleration ``a`` and lasts ``t`` seconds; if no new line replaces it by then the
  "program" ends and the arm is halted hard (counted in ``program_end_stops``: on a real
  arm that is the abrupt stop that can end in a protective stop).  ``stopj(a)`` ramps
  every joint to rest with ``a``.  Speeds over the UR10 joint limits are counted.
  Robot and safety modes (:mod:`robot_iface.ur_modes` codes of the layout's generation)
  go into every packet; :meth:`FakeUrModel.protective_stop`,
  :meth:`~FakeUrModel.emergency_stop` and :meth:`~FakeUrModel.set_modes` inject a stop:
  the arm halts, the running ``speedj`` is aborted and script lines do not move it until
  :meth:`~FakeUrModel.clear_stop` (the operator on the pendant); after that a new line
  moves it again at once, as a real controller does.
* :class:`FakeUrServer`: a threaded TCP server on 127.0.0.1, port 0 by default, that runs
  the model on the wall clock at 125 Hz (or 500), sends each packet to every client,
  reads script lines from them, and can drop the connections or stall the stream on
  demand to test reconnection.

Run as a demo controller: ``python -m robot_iface.fake_ur --version 1.8 --port 30003``.
Times recorded by the server are ``time.monotonic()`` seconds.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

from robot_iface import ur_modes, ur_rt

UR10_QD_MAX = (2.16, 2.16, 3.15, 3.2, 3.2, 3.2)
DEFAULT_Q0 = (0.0, -1.9, 1.9, -1.571, -1.571, 0.0)
# What the fake does when a speedj's time runs out with no successor: a hard halt.
PROGRAM_END_DECEL = 40.0  # rad/s^2
# Mode codes (robot_iface.ur_modes): normal operation, protective and emergency stop.
NORMAL_MODES = {"cb2": (0.0, None), "cb3": (7.0, 1.0)}
PROTECTIVE_STOP = {"cb2": (4.0, None), "cb3": (7.0, 3.0)}  # CB2: SECURITY_STOPPED
EMERGENCY_STOP = {"cb2": (5.0, None), "cb3": (7.0, 7.0)}  # CB3: ROBOT_EMERGENCY_STOP


# ---------------------------------------------------------------------------
# URScript, as the fake controller reads it: a small grammar of its own for the calls the
# backend sends, written from UR's script manual (not from robot_iface.ur_script, whose
# output it checks), with the manual's signatures:
#
#   speedj(qd, a, t)   qd: joint speeds [rad/s] (6), a: joint acceleration of the leading
#                      axis [rad/s^2], t: time [s] before the function returns (CB2 1.x:
#                      t_min; optional from CB3 3.x on)
#   stopj(a)           a: joint deceleration of the leading axis [rad/s^2]
#
#   line   := call                          (one statement per line)
#   call   := NAME "(" [expr ("," expr)*] ")"
#   expr   := number | "[" [expr ("," expr)*] "]"
#   number := ["-"] DIGITS ["." DIGITS*] | ["-"] "." DIGITS    (no exponent, no nan/inf)
#   NAME   := [A-Za-z_][A-Za-z0-9_]*         blanks allowed between tokens

_SIGNATURES = {"speedj": (2, 3), "stopj": (1, 1)}  # min, max number of arguments


class ScriptError(ValueError):
    """A line that is not valid URScript for this grammar."""


@dataclass(frozen=True)
class Call:
    """One received line: ``kind`` is ``speedj``, ``stopj``, ``unknown`` (a valid call the
    fake does not implement) or ``error`` (invalid URScript, or a wrong argument)."""

    kind: str
    qd: tuple[float, ...] = ()
    a: float = 0.0
    t: float | None = None
    text: str = ""
    error: str = ""


class _Reader:
    def __init__(self, text: str) -> None:
        self.s = text
        self.i = 0

    def blanks(self) -> None:
        while self.i < len(self.s) and self.s[self.i] in " \t\r":
            self.i += 1

    def peek(self) -> str:
        self.blanks()
        return self.s[self.i] if self.i < len(self.s) else ""

    def take(self, ch: str) -> None:
        if self.peek() != ch:
            got = self.s[self.i:self.i + 10] or "end of line"
            raise ScriptError(f"expected {ch!r} at column {self.i + 1}, got {got!r}")
        self.i += 1

    def name(self) -> str:
        self.blanks()
        j = self.i
        if j < len(self.s) and (self.s[j].isalpha() or self.s[j] == "_"):
            j += 1
            while j < len(self.s) and (self.s[j].isalnum() or self.s[j] == "_"):
                j += 1
        if j == self.i or not self.s[self.i:j].isascii():
            raise ScriptError(f"expected a function name at column {self.i + 1}")
        out, self.i = self.s[self.i:j], j
        return out

    def number(self) -> float:
        self.blanks()
        j = self.i
        if j < len(self.s) and self.s[j] == "-":
            j += 1
        k = j
        while k < len(self.s) and self.s[k] in "0123456789":
            k += 1
        int_digits = k - j
        frac_digits = 0
        if k < len(self.s) and self.s[k] == ".":
            k += 1
            f0 = k
            while k < len(self.s) and self.s[k] in "0123456789":
                k += 1
            frac_digits = k - f0
        if int_digits == 0 and frac_digits == 0:
            raise ScriptError(f"expected a number at column {self.i + 1}, got "
                              f"{self.s[self.i:self.i + 10]!r}")
        out, self.i = float(self.s[self.i:k]), k
        return out

    def expr(self) -> float | list:
        if self.peek() == "[":
            self.take("[")
            items: list = []
            if self.peek() != "]":
                items.append(self.expr())
                while self.peek() == ",":
                    self.take(",")
                    items.append(self.expr())
            self.take("]")
            return items
        return self.number()


def parse_urscript(text: str) -> Call:
    """Check one received line against the grammar and the manual's signatures."""
    s = text.strip()
    try:
        r = _Reader(s)
        name = r.name()
        r.take("(")
        args: list = []
        if r.peek() != ")":
            args.append(r.expr())
            while r.peek() == ",":
                r.take(",")
                args.append(r.expr())
        r.take(")")
        if r.peek():
            raise ScriptError(f"unexpected {s[r.i:r.i + 10]!r} after the call")
    except ScriptError as e:
        return Call("error", text=s, error=f"syntax: {e}")
    if name not in _SIGNATURES:
        return Call("unknown", text=s)
    lo, hi = _SIGNATURES[name]
    if not lo <= len(args) <= hi:
        return Call("error", text=s, error=f"{name} takes {lo} to {hi} arguments, "
                    f"got {len(args)}")
    if name == "speedj":
        qd, rest = args[0], args[1:]
        if not (isinstance(qd, list) and len(qd) == 6
                and all(isinstance(x, float) for x in qd)):
            return Call("error", text=s, error="speedj: qd must be a list of 6 numbers")
    else:
        qd, rest = [], args
    if not all(isinstance(x, float) for x in rest):
        return Call("error", text=s, error=f"{name}: a and t must be numbers")
    if rest[0] <= 0 or (len(rest) > 1 and rest[1] < 0):
        return Call("error", text=s, error=f"{name}: a must be > 0 and t >= 0")
    return Call(name, tuple(qd), rest[0], rest[1] if len(rest) > 1 else None, s)


@dataclass(frozen=True)
class Received:
    """One script line as the fake received it."""

    t: float
    text: str
    cmd: Call
    conn: int
    port: str = "state"  # "state" or "script"


@dataclass
class ModelStats:
    speedj: int = 0
    stopj: int = 0
    unknown: int = 0  # valid calls of functions the fake does not implement
    errors: int = 0  # invalid URScript or arguments: a real controller runs nothing
    ignored: int = 0  # lines on a read-only port
    program_end_stops: int = 0  # speedj ran out while moving, no stopj: abrupt halt
    limit_violations: int = 0  # speedj over the joint velocity limits
    packets: int = 0
    safety_stops: int = 0  # stops injected (protective, emergency, other modes)
    refused: int = 0  # script lines received while stopped: not executed


@dataclass
class FakeUrModel:
    """The controller's joint state and script interpreter (pure)."""

    version: str = "1.8"
    q0: Sequence[float] = DEFAULT_Q0
    qd_max: Sequence[float] = UR10_QD_MAX
    t0: float = 0.0
    max_records: int = 200_000  # received lines kept (about 27 min at 125 Hz)
    q: list[float] = field(init=False)
    qd: list[float] = field(init=False)
    target: list[float] = field(init=False)
    accel: float = field(init=False, default=1.0)
    deadline: float | None = field(init=False, default=None)
    stopping: bool = field(init=False, default=False)
    t_last: float = field(init=False)
    lines: deque[Received] = field(init=False)
    stats: ModelStats = field(init=False, default_factory=ModelStats)
    robot_mode: float | None = field(init=False, default=None)
    safety_mode: float | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.layout = ur_rt.layout(self.version)
        self.generation = ur_modes.generation(self.layout.version)
        self.robot_mode, self.safety_mode = NORMAL_MODES[self.generation]
        self.q = [float(x) for x in self.q0]
        self.qd = [0.0] * 6
        self.target = [0.0] * 6
        self.t_last = self.t0
        self.lines = deque(maxlen=self.max_records)

    def on_line(self, text: str, t: float, conn: int = 0, read_only: bool = False,
                port: str = "state") -> Received:
        self.step(t)
        cmd = parse_urscript(text)
        rec = Received(t, text.strip(), cmd, conn, port)
        self.lines.append(rec)
        if read_only:
            self.stats.ignored += 1
            return rec
        if not self.normal:
            self.stats.refused += 1
            return rec
        if cmd.kind == "speedj":
            self.stats.speedj += 1
            if any(abs(v) > m + 1e-9 for v, m in zip(cmd.qd, self.qd_max, strict=True)):
                self.stats.limit_violations += 1
            self.target = list(cmd.qd)
            self.accel = cmd.a
            self.deadline = None if cmd.t is None else t + cmd.t
            self.stopping = False
        elif cmd.kind == "stopj":
            self.stats.stopj += 1
            self.target = [0.0] * 6
            self.accel = cmd.a
            self.deadline = None
            self.stopping = True
        elif cmd.kind == "unknown":
            self.stats.unknown += 1
        else:
            self.stats.errors += 1
        return rec

    def _advance(self, dt: float, accel: float) -> None:
        dv = accel * dt
        for i in range(6):
            v0 = self.qd[i]
            err = self.target[i] - v0
            v1 = self.target[i] if abs(err) <= dv else v0 + math.copysign(dv, err)
            self.q[i] += 0.5 * (v0 + v1) * dt
            self.qd[i] = v1

    def step(self, t: float) -> None:
        """Advance the joint state to time ``t`` (monotonic; earlier times are ignored)."""
        if t <= self.t_last:
            return
        if self.deadline is not None and t >= self.deadline:
            # the speedj ran out: integrate up to its end, then halt hard
            self._advance(self.deadline - self.t_last, self.accel)
            self.t_last = self.deadline
            self.deadline = None
            if any(abs(v) > 1e-9 for v in self.qd) or any(v != 0.0 for v in self.target):
                self.stats.program_end_stops += 1
            self.target = [0.0] * 6
            self.accel = PROGRAM_END_DECEL
        self._advance(t - self.t_last, self.accel)
        self.t_last = t

    @property
    def moving(self) -> bool:
        return any(abs(v) > 1e-9 for v in self.qd)

    # -- robot safety state

    @property
    def normal(self) -> bool:
        return (self.robot_mode, self.safety_mode) == NORMAL_MODES[self.generation]

    def set_modes(self, t: float, robot_mode: float | None,
                  safety_mode: float | None = None) -> None:
        """Put the controller into these modes at ``t``; any but the normal ones stop
        the arm (the running speedj is aborted, the arm halts hard)."""
        self.step(t)
        was_normal = self.normal
        self.robot_mode = robot_mode
        self.safety_mode = safety_mode if self.generation == "cb3" else None
        if was_normal and not self.normal:
            self.stats.safety_stops += 1
            self.target = [0.0] * 6
            self.accel = PROGRAM_END_DECEL
            self.deadline = None
            self.stopping = True

    def protective_stop(self, t: float) -> None:
        self.set_modes(t, *PROTECTIVE_STOP[self.generation])

    def emergency_stop(self, t: float) -> None:
        self.set_modes(t, *EMERGENCY_STOP[self.generation])

    def clear_stop(self, t: float) -> None:
        """What the operator does on the pendant: back to normal; nothing moves until
        a new script line comes."""
        self.set_modes(t, *NORMAL_MODES[self.generation])

    def packet(self, t: float) -> bytes:
        """The realtime packet for time ``t`` (the state is advanced to ``t`` first)."""
        self.step(t)
        self.stats.packets += 1
        vals: dict[str, float | Sequence[float]] = {
            "time": t - self.t0,
            "q_target": self.q, "qd_target": self.target,
            "q_actual": self.q, "qd_actual": self.qd,
            "motor_temperatures": [30.0] * 6,
            "controller_timer": t - self.t0,
        }
        if "robot_mode" in self.layout.offsets and self.robot_mode is not None:
            vals["robot_mode"] = self.robot_mode
        if "safety_mode" in self.layout.offsets and self.safety_mode is not None:
            vals["safety_mode"] = self.safety_mode
        if "joint_modes" in self.layout.offsets:
            vals["joint_modes"] = [253.0] * 6
        if "speed_scaling" in self.layout.offsets:
            vals["speed_scaling"] = 1.0
        return ur_rt.build(self.layout, vals)


# ---------------------------------------------------------------------------
# The TCP server


class _Client:
    def __init__(self, sock: socket.socket, cid: int, port: str) -> None:
        self.sock = sock
        self.cid = cid
        self.port = port
        self.alive = True


class FakeUrServer:
    """Threaded fake controller on loopback.

    ``port`` is the realtime port (state out, script in unless ``read_only``);
    ``script_port=True`` opens a second port that only takes script lines (like a
    secondary interface next to a read-only realtime port).
    """

    def __init__(self, version: str = "1.8", rate_hz: float = 125.0, host: str = "127.0.0.1",
                 port: int = 0, q0: Sequence[float] = DEFAULT_Q0, read_only: bool = False,
                 script_port: bool = False) -> None:
        self.rate_hz = float(rate_hz)
        self.host = host
        self.read_only = read_only
        self.model = FakeUrModel(version=version, q0=q0, t0=time.monotonic())
        self._lock = threading.RLock()
        self._clients: list[_Client] = []
        self._next_cid = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._listeners: dict[str, socket.socket | None] = {}
        self._want_port = {"state": port, "script": 0}
        self.ports: dict[str, int] = {}
        self._script_port = script_port
        self._down_until = 0.0
        self._stall_until = 0.0
        self._inject: list[bytes] = []
        self.connections = 0
        self.drops = 0
        self.packets_sent = 0

    # -- lifecycle

    def start(self) -> FakeUrServer:
        self._open_listener("state")
        if self._script_port:
            self._open_listener("script")
        self._spawn(self._stream_loop, "fake-ur-stream")
        return self

    def __enter__(self) -> FakeUrServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            for name in list(self._listeners):
                self._close_listener(name)
            for c in self._clients:
                self._close_client(c)
        for th in self._threads:
            th.join(timeout=2.0)

    @property
    def port(self) -> int:
        return self.ports["state"]

    @property
    def script_port(self) -> int:
        return self.ports["script"]

    def _spawn(self, target, name: str, *args: object) -> None:
        th = threading.Thread(target=target, args=args, name=name, daemon=True)
        th.start()
        self._threads.append(th)

    def _open_listener(self, name: str) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, self.ports.get(name, self._want_port[name])))
        s.listen(4)
        s.settimeout(0.05)
        self.ports[name] = s.getsockname()[1]
        self._listeners[name] = s
        self._spawn(self._accept_loop, f"fake-ur-accept-{name}", name, s)

    def _close_listener(self, name: str) -> None:
        s = self._listeners.get(name)
        self._listeners[name] = None
        if s is not None:
            with contextlib.suppress(OSError):
                s.close()

    # -- fault injection

    def drop_connections(self, down_for: float = 0.0) -> None:
        """Close every client; with ``down_for`` > 0 also refuse connections that long."""
        with self._lock:
            self.drops += 1
            for c in self._clients:
                self._close_client(c)
            if down_for > 0:
                self._down_until = time.monotonic() + down_for
                for name in list(self._listeners):
                    self._close_listener(name)

    def stall(self, seconds: float) -> None:
        """Keep the connections open but send no packets for ``seconds``."""
        self._stall_until = time.monotonic() + seconds

    def protective_stop(self) -> None:
        """A protective stop now (the arm halts; lines are refused until cleared)."""
        with self._lock:
            self.model.protective_stop(time.monotonic())

    def emergency_stop(self) -> None:
        with self._lock:
            self.model.emergency_stop(time.monotonic())

    def set_modes(self, robot_mode: float | None, safety_mode: float | None = None) -> None:
        with self._lock:
            self.model.set_modes(time.monotonic(), robot_mode, safety_mode)

    def clear_stop(self) -> None:
        """The operator clears the stop on the pendant."""
        with self._lock:
            self.model.clear_stop(time.monotonic())

    def inject(self, data: bytes) -> None:
        """Send raw bytes (such as garbage) to every client before the next packet."""
        with self._lock:
            self._inject.append(bytes(data))

    # -- records

    def received(self, kind: str | None = None, since: float | None = None) -> list[Received]:
        with self._lock:
            return [r for r in self.model.lines
                    if (kind is None or r.cmd.kind == kind) and (since is None or r.t >= since)]

    @property
    def client_count(self) -> int:
        with self._lock:
            return sum(1 for c in self._clients if c.alive)

    def snapshot(self) -> tuple[list[float], list[float]]:
        with self._lock:
            return list(self.model.q), list(self.model.qd)

    # -- threads

    def _close_client(self, c: _Client) -> None:
        c.alive = False
        with contextlib.suppress(OSError):
            c.sock.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(OSError):
            c.sock.close()

    def _accept_loop(self, name: str, lsock: socket.socket) -> None:
        while not self._stop.is_set() and self._listeners.get(name) is lsock:
            try:
                sock, _ = lsock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(None)
            with self._lock:
                c = _Client(sock, self._next_cid, name)
                self._next_cid += 1
                self.connections += 1
                self._clients.append(c)
            self._spawn(self._read_loop, f"fake-ur-read-{c.cid}", c)

    def _read_loop(self, c: _Client) -> None:
        buf = b""
        while c.alive and not self._stop.is_set():
            try:
                data = c.sock.recv(4096)
            except OSError:
                data = b""
            if not data:
                break
            now = time.monotonic()
            buf += data
            *lines, buf = buf.split(b"\n")
            with self._lock:
                for raw in lines:
                    text = raw.decode("utf-8", "replace")
                    if text.strip():
                        self.model.on_line(text, now, c.cid, port=c.port,
                                           read_only=self.read_only and c.port == "state")
        with self._lock:
            self._close_client(c)
            if c in self._clients:
                self._clients.remove(c)

    def _stream_loop(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                if self._stop.wait(delay):
                    break
            elif delay < -period:
                nxt = time.monotonic()
            now = time.monotonic()
            with self._lock:
                if self._down_until and now >= self._down_until:
                    self._down_until = 0.0
                    self._open_listener("state")
                    if self._script_port:
                        self._open_listener("script")
                pkt = self.model.packet(now)
                if now < self._stall_until:
                    continue
                data = b"".join(self._inject) + pkt
                self._inject.clear()
                targets = [c for c in self._clients if c.alive and c.port == "state"]
            for c in targets:
                try:
                    c.sock.sendall(data)
                    self.packets_sent += 1
                except OSError:
                    with self._lock:
                        self._close_client(c)


# ---------------------------------------------------------------------------
# Demo entry point


def _q0(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 6 comma-separated numbers, got {text!r}") \
            from None
    if len(vals) != 6 or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected 6 finite comma-separated numbers, "
                                         f"got {text!r}")
    return vals


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m robot_iface.fake_ur",
        description="A packet-level fake UR controller: streams realtime-interface packets "
        "and integrates received speedj/stopj lines into its joint state. For demos and "
        "tests of `proxgate robot --backend ur-cb2`. Binds 127.0.0.1 unless told otherwise; it has "
        "no authentication and is no robot.")
    p.add_argument("--version", default="1.8",
                   choices=sorted({*ur_rt.LAYOUTS, *ur_rt.VERSION_ALIASES}),
                   help="controller software version whose packet layout to stream "
                   "(1.8 = CB2, 812 bytes; 3.0/3.1 = 1044; 3.2 = 1060; 3.5 = 1108; "
                   "3.10 = 1116) [1.8]")
    p.add_argument("--host", default="127.0.0.1", help="address to bind [127.0.0.1]")
    p.add_argument("--port", type=int, default=30003,
                   help="realtime port to listen on (0 = any free port) [30003]")
    p.add_argument("--rate", type=float, default=125.0,
                   help="packet rate in Hz: 125 (CB2/CB3) or 500 (e-Series) [125]")
    p.add_argument("--q0", type=_q0, default=DEFAULT_Q0, metavar="Q1,...,Q6",
                   help="initial joint positions in rad "
                   f"[{','.join(f'{x:g}' for x in DEFAULT_Q0)}]")
    args = p.parse_args(argv)
    if not 1.0 <= args.rate <= 1000.0:
        p.error(f"--rate: expected a rate in [1, 1000] Hz, got {args.rate}")
    stop = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: stop.set())
    srv = FakeUrServer(version=args.version, rate_hz=args.rate, host=args.host,
                       port=args.port, q0=args.q0).start()
    # practice the robot-stop path: SIGUSR1 = protective stop, SIGUSR2 = cleared on the pendant
    signal.signal(signal.SIGUSR1, lambda *_: srv.protective_stop())
    signal.signal(signal.SIGUSR2, lambda *_: srv.clear_stop())
    print(f"fake UR {args.version} ({srv.model.layout.length}-byte packets, {args.rate:g} Hz) "
          f"listening on {args.host}:{srv.port}; SIGUSR1: protective stop, SIGUSR2: clear it",
          file=sys.stderr, flush=True)
    try:
        while not stop.wait(1.0):
            pass
    finally:
        srv.stop()
        st = srv.model.stats
        print(f"fake UR: {srv.connections} connections, {st.speedj} speedj, {st.stopj} stopj, "
              f"{st.unknown} unknown lines, {st.errors} script errors, "
              f"{st.program_end_stops} program-end stops, "
              f"{st.limit_violations} over-limit speedj", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
