"""Shared fixtures for proxgate's process-level tests (reusable by every component).

- ``free_port()``: a free TCP port on 127.0.0.1 (never 7447).
- ``procs`` / ``module_procs``: a :class:`ProcessManager` that starts subprocesses with
  their output captured to files, always kills what it started (SIGTERM, then SIGKILL of
  the whole process group) and prints the captured logs when a test failed.
- ``zenoh_router`` (module scope): ``proxgate router`` listening on a free port; its
  ``endpoint`` goes to ``--router`` of the processes under test.
- ``zenoh_session`` (module scope): a client session of the test itself on that router.
- :class:`Collector`: records every sample on a key expression (parsed JSON, receive time).

Sessions are opened only in this process, never before a fork that does not exec
(NOTES.md section 9); subprocesses are started with ``subprocess`` (fork + exec).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent
IN_VM = os.environ.get("PROXGATE_IN_VM") == "1"
#: How much slower than the host the tests may run (the vcan VM: ~17x for Python).
SLOWDOWN = 17.0 if IN_VM else 1.0
#: Bytecode cache shared by the host and the vcan VM (the VM sees the host's /tmp).  The
#: venv ships without .pyc files and the VM's root is a throw-away overlay, so without
#: it every Python process in the VM compiles numpy, python-can, cantools... from source
#: at TCG speed (minutes per process).  Only in the VM; the paths are the same on both.
PYCACHE_PREFIX = "/tmp/proxgate-pycache"
if IN_VM:
    os.environ["PYTHONPYCACHEPREFIX"] = PYCACHE_PREFIX
    os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
    sys.pycache_prefix = PYCACHE_PREFIX
    sys.dont_write_bytecode = False


def free_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    if port == 7447:  # the robot's default router port: never in tests
        return free_port()
    return port


def wait_port(port: int, timeout: float) -> None:
    """Wait until something accepts TCP connections on 127.0.0.1:port."""
    end = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            if time.monotonic() > end:
                raise TimeoutError(
                    f"nothing listens on 127.0.0.1:{port} after {timeout} s") from None
            time.sleep(0.05)


def proxgate_argv(*args: str) -> list[str]:
    """Command line of ``proxgate ARGS`` with this interpreter (venv or VM alike)."""
    return [sys.executable, "-m", "proxgate.cli", *args]


class Proc:
    """One subprocess started by a :class:`ProcessManager`."""

    def __init__(self, name: str, argv: list[str], log_path: Path, popen: subprocess.Popen):
        self.name = name
        self.argv = argv
        self.log_path = log_path
        self.popen = popen

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_for(self, pattern: str, timeout: float) -> re.Match[str]:
        """Wait until the process' output matches ``pattern`` (regex); fail if it exits."""
        rx = re.compile(pattern)
        end = time.monotonic() + timeout
        while True:
            m = rx.search(self.log())
            if m:
                return m
            if not self.alive():
                raise AssertionError(f"{self.name} exited with {self.popen.returncode} "
                                     f"before printing {pattern!r}:\n{self.log()[-4000:]}")
            if time.monotonic() > end:
                raise AssertionError(f"{self.name} did not print {pattern!r} within "
                                     f"{timeout} s:\n{self.log()[-4000:]}")
            time.sleep(0.05)

    def wait(self, timeout: float) -> int:
        """Wait for the process to exit by itself; its exit code."""
        return self.popen.wait(timeout=timeout)

    def signal(self, sig: int) -> None:
        if self.alive():
            self.popen.send_signal(sig)

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait up to ``timeout``, then SIGKILL the process group; exit code."""
        if self.alive():
            self.popen.send_signal(signal.SIGTERM)
            try:
                return self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                pass
        return self.kill()

    def kill(self) -> int:
        if self.popen.poll() is None:
            try:
                os.killpg(self.popen.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                self.popen.kill()
        return self.popen.wait(timeout=30)


class ProcessManager:
    """Starts subprocesses and guarantees they are gone when the fixture ends."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.procs: list[Proc] = []

    def start(self, name: str, argv: list[str], env: dict[str, str] | None = None,
              cwd: Path | str | None = None) -> Proc:
        safe = re.sub(r"[^A-Za-z0-9_.-]", "_", name)
        log_path = self.log_dir / f"{len(self.procs):02d}-{safe}.log"
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        with open(log_path, "wb") as log:
            popen = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=full_env,
                                     cwd=str(cwd or REPO), start_new_session=True)
        p = Proc(name, argv, log_path, popen)
        self.procs.append(p)
        return p

    def stop_all(self, timeout: float = 10.0) -> None:
        # the newest first: clients before the router they talk to
        for p in reversed(self.procs):
            try:
                p.stop(timeout)
            except Exception as e:  # noqa: BLE001 - keep killing the others
                print(f"could not stop {p.name}: {e}", file=sys.stderr)

    def dump_logs(self, tail: int = 6000, file: Any = None) -> None:
        out = file or sys.stderr
        for p in self.procs:
            rc = p.popen.poll()
            print(f"\n----- {p.name} (pid {p.pid}, exit {rc}) {' '.join(p.argv)}\n"
                  f"{p.log()[-tail:]}", file=out)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Iterator[None]:
    outcome = yield
    rep = outcome.get_result()
    if rep.failed:
        item.session.__dict__.setdefault("_proxgate_failed", set()).add(item.nodeid)
        setattr(item, f"rep_{rep.when}", rep)


def _failed_in(request: pytest.FixtureRequest, prefix: str) -> bool:
    return any(n.startswith(prefix) for n in request.session.__dict__.get("_proxgate_failed",
                                                                          ()))


def _log_dir(name: str) -> Path:
    # not under pytest's basetemp: concurrent pytest runs on the host prune old basetemps,
    # which a long run in the VM (same /tmp) would lose its logs to
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", name)[-60:]
    return Path(tempfile.mkdtemp(prefix=f"proxgate-logs-{safe}-"))


def _finish(pm: ProcessManager, failed: bool) -> None:
    pm.stop_all()
    if failed:
        pm.dump_logs()
        print(f"(logs kept in {pm.log_dir})", file=sys.stderr)
    else:
        shutil.rmtree(pm.log_dir, ignore_errors=True)


@pytest.fixture
def procs(request: pytest.FixtureRequest) -> Iterator[ProcessManager]:
    """Subprocesses of one test; their logs are printed if the test failed."""
    pm = ProcessManager(_log_dir(request.node.nodeid))
    try:
        yield pm
    finally:
        _finish(pm, _failed_in(request, request.node.nodeid))


@pytest.fixture(scope="module")
def module_procs(request: pytest.FixtureRequest) -> Iterator[ProcessManager]:
    """Subprocesses shared by a module's tests; logs printed if any of them failed."""
    pm = ProcessManager(_log_dir(request.node.nodeid))
    try:
        yield pm
    finally:
        _finish(pm, _failed_in(request, request.node.nodeid))


class FirmwareThread:
    """A ``firmware_sim.board.Firmware`` on a python-can ``virtual`` bus, stepped every
    millisecond in a thread (start it with ``.thread.start()``, stop with ``close()``)."""

    def __init__(self, fw: Any, channel: str):
        import can

        self.fw = fw
        self.channel = channel
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.stop = threading.Event()
        self.start_mono: float | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        start = self.start_mono = time.monotonic()
        while not self.stop.is_set():
            t = time.monotonic() - start
            out = []
            while (m := self.bus.recv(0)) is not None:
                out += self.fw.receive(m, t)
            out += self.fw.step(t)
            for m in out:
                self.bus.send(m)
            time.sleep(0.001)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.bus.shutdown()


class Router:
    def __init__(self, proc: Proc, port: int):
        self.proc = proc
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"


def start_router(pm: ProcessManager) -> Router:
    """``proxgate router`` on a free port of 127.0.0.1, started by ``pm``, listening."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = pm.start("router", proxgate_argv("router", "--router", ep, "--listen", ep))
    proc.wait_for(r"listening on", timeout=30 * SLOWDOWN)
    wait_port(port, timeout=10 * SLOWDOWN)
    return Router(proc, port)


@pytest.fixture(scope="module")
def zenoh_router(module_procs: ProcessManager) -> Router:
    """``proxgate router`` on a free port of 127.0.0.1, for one test module."""
    return start_router(module_procs)


@pytest.fixture
def router(procs: ProcessManager) -> str:
    """``proxgate router`` on a free port of 127.0.0.1 for one test: its endpoint."""
    return start_router(procs).endpoint


@pytest.fixture(scope="module")
def zenoh_session(zenoh_router: Router) -> Iterator[Any]:
    """A client session of the test process on ``zenoh_router``."""
    from common import bus
    from common.config import ZenohConfig

    s = bus.open_session(ZenohConfig(router=zenoh_router.endpoint))
    try:
        yield s
    finally:
        s.close()


class Collector:
    """Every sample on ``keyexpr``: ``(t_recv, key, payload)``, the JSON parsed lazily.

    The zenoh callback only appends the raw bytes (it runs on zenoh's thread and must
    keep up with the publishers even in the slow VM); read with ``items()``.  Payloads
    that are not JSON come back as ``{"_raw": bytes}``.
    """

    def __init__(self, session: Any, keyexpr: str):
        self.keyexpr = keyexpr
        self._lock = threading.Lock()
        self._raw: list[tuple[float, Any, bytes]] = []
        self._items: list[tuple[float, str, dict[str, Any]]] = []
        self._sub = session.declare_subscriber(keyexpr, self._on)

    def _on(self, sample: Any) -> None:
        self._raw.append((time.time(), sample.key_expr, sample.payload.to_bytes()))

    def items(self, key_prefix: str = "") -> list[tuple[float, str, dict[str, Any]]]:
        with self._lock:
            n = len(self._raw)
            for t, k, raw in self._raw[len(self._items):n]:
                try:
                    p = json.loads(raw)
                except ValueError:
                    p = {"_raw": raw}
                self._items.append((t, str(k), p))
            return [it for it in self._items[:n] if it[1].startswith(key_prefix)]

    def payloads(self, key_prefix: str = "") -> list[dict[str, Any]]:
        return [p for _, _, p in self.items(key_prefix)]

    def wait_for(self, pred: Any, timeout: float, what: str = "a sample") -> dict[str, Any]:
        """The first payload (in arrival order) for which ``pred(key, payload)`` holds."""
        end = time.monotonic() + timeout
        seen = 0
        while True:
            items = self.items()
            for _, k, p in items[seen:]:
                if pred(k, p):
                    return p
            seen = len(items)
            if time.monotonic() > end:
                raise AssertionError(f"no {what} on {self.keyexpr} within {timeout} s "
                                     f"({seen} samples seen)")
            time.sleep(0.02)

    def close(self) -> None:
        self._sub.undeclare()


_CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame


def open_raw_can(channel: str) -> socket.socket:
    """A raw CAN socket on ``channel`` of its own (not the gateway's code): a forced 64 MB
    receive buffer, kernel receive timestamps (SO_TIMESTAMPNS) and the kernel's drop count
    for this socket (SO_RXQ_OVFL)."""
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        s.setsockopt(socket.SOL_SOCKET, 33, 64 << 20)  # SO_RCVBUFFORCE (root)
    except PermissionError:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 64 << 20)
    s.setsockopt(socket.SOL_SOCKET, 35, 1)  # SO_TIMESTAMPNS
    s.setsockopt(socket.SOL_SOCKET, 40, 1)  # SO_RXQ_OVFL
    s.bind((channel,))
    return s


def read_raw_can(sock: socket.socket) -> tuple[Any, int | None]:
    """One frame from an ``open_raw_can`` socket, as a python-can Message stamped with its
    kernel receive time, and the socket's drop count if the kernel sent one."""
    import can

    buf, anc, _, _ = sock.recvmsg(16, 256)
    can_id, dlc, data = _CAN_FRAME.unpack(buf)
    ts, drops = 0.0, None
    for level, typ, cdata in anc:
        if level == socket.SOL_SOCKET and typ == 35:
            sec, nsec = struct.unpack("@qq", cdata[:16])
            ts = sec + nsec * 1e-9
        elif level == socket.SOL_SOCKET and typ == 40:
            drops = struct.unpack("=I", cdata[:4])[0]
    return can.Message(timestamp=ts, arbitration_id=can_id & 0x1FFFFFFF,
                       is_extended_id=bool(can_id & 0x80000000),
                       data=data[:min(dlc, 8)]), drops


class DrainObserver:
    """A raw CAN socket opened before the run and read after it: the kernel timestamps
    each frame on arrival (SO_TIMESTAMPNS) and holds it in a forced 64 MB receive buffer,
    so the observer takes no CPU from the boards while they run (in the VM the CPU is
    scarce); SO_RXQ_OVFL reports any frame the kernel dropped for this socket."""

    def __init__(self, channel: str):
        self.sock = open_raw_can(channel)
        self.sock.setblocking(False)

    def drain(self) -> tuple[list[Any], int]:
        """Every frame received (python-can Messages) and the kernel's drop count."""

        frames, drops = [], 0
        while True:
            try:
                msg, dropped = read_raw_can(self.sock)
            except BlockingIOError:
                break
            drops = dropped if dropped is not None else drops
            frames.append(msg)
        self.sock.close()
        return frames, drops
