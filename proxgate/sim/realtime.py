"""The whole stack in real time, every component its own process (``proxgate sim --realtime``).

Processes, all ``proxgate`` subcommands started with this interpreter, all given one
config file (the base config merged with the scenario's ``config:`` overrides and the
command line's, written to a temporary YAML and validated by loading it back), so every
process follows the same trajectory with the same algorithm:

    proxgate router                    zenoh router on a free port of 127.0.0.1
    proxgate can-hub --channel NAME    the CAN bus (unless SocketCAN: then vcan0 itself)
    proxgate robot --backend pybullet --scenario FILE
                                       physics; state/joints, world/truth, contacts, status
    proxgate firmware-sim --seed N     the 11 boards, truth from zenoh world/truth
    proxgate gateway                   CAN -> proximity/health
    proxgate controller                proximity/health/state -> cmd/joint_velocity

The runner subscribes to ``proxgate/<robot>/**`` and builds a :class:`RunLog` row per
``state/joints`` message (truth distance, distance of the TCP to the last waypoint's TCP
position, TCP speed, tank energy, mode, peak contact force), stops when the controller
says ``done`` and the TCP is within 1 cm of the goal (plus 0.5 s, as the lock-step run)
or after the duration, SIGTERMs every process (SIGKILL after a timeout), and returns
``summarise``'s :class:`RunResult` with the log.  A process that dies early fails the run
with every process' log.  docs/realtime.md describes the layout.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import yaml

from common import config as cfgmod
from common import realtime as rtmod
from common import topics
from common.config import Config
from common.process import PARENT_ENV
from proxgate.sim.metrics import TOUCH_FORCE_N, RunLog, RunResult, summarise

#: Processes in start order (stopped in the reverse order).
ORDER = ("router", "can-hub", "robot", "firmware-sim", "gateway", "controller")
# SCHED_FIFO of each process's loop thread, as scripts/install-robot-pc --realtime sets
# them on the robot PC (the robot highest: it holds the arm's watchdog)
RT_PRIORITIES = {"robot": 85, "gateway": 80, "controller": 75}
STOP_TIMEOUT_S = 10.0
START_TIMEOUT_S = 60.0
SETTLE_AFTER_DONE_S = 0.5  # as run_lockstep: the run goes on this long after completion
GOAL_TOLERANCE_M = 0.01


class RealtimeError(RuntimeError):
    """A process of the real-time stack failed; the message carries every process' log."""


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (never zenoh's default 7447)."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port != 7447:
            return port


def _plain(x: Any) -> Any:
    """A config dataclass tree as plain YAML-able data."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def config_data(cfg: Config) -> dict[str, Any]:
    """The mapping that ``common.config`` parses back into ``cfg`` (without ``path``)."""
    d = _plain(dataclasses.asdict(cfg))
    d.pop("path", None)
    d["schema"] = cfgmod.SCHEMA_VERSION
    return d


def _close(a: Any, b: Any, key: str = "") -> list[str]:
    """Where two plain config trees differ (floats to 1e-12)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{key}.{k}".lstrip(".") for k in set(a) ^ set(b)]
        for k in set(a) & set(b):
            out += _close(a[k], b[k], f"{key}.{k}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [key]
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True))
                for d in _close(x, y, f"{key}[{i}]")]
    if isinstance(a, float) or isinstance(b, float):
        ok = isinstance(a, (int, float)) and isinstance(b, (int, float)) and \
            math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)
        return [] if ok else [key]
    return [] if a == b else [key]


def write_config(cfg: Config, path: Path, overrides: dict[str, Any]) -> Config:
    """Write ``cfg`` merged with ``overrides`` (``common.config.merge``) to ``path`` and
    load it back; ``ConfigError`` if it does not validate or does not round-trip."""
    data = cfgmod.merge(config_data(cfg), overrides)
    path.write_text("# written by proxgate.sim.realtime: the config every process of the "
                    "run loads\n" + yaml.safe_dump(data, sort_keys=False))
    loaded = cfgmod.load(path)
    diff = _close(config_data(loaded), data)
    if diff:
        raise cfgmod.ConfigError(path, diff[0], "the value written", "a different value")
    return loaded


def scenario_file(scenario: Any, path: Path) -> Path:
    """The scenario's file without its ``config:`` (already merged into the run's config),
    so the robot's config is exactly the run's."""
    data = yaml.safe_load(Path(scenario.path).read_text()) or {}
    data.pop("config", None)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def socketcan_available(channel: str) -> bool:
    return Path("/sys/class/net", channel).exists()


def cpu_times() -> dict[str, float]:
    """This machine's CPU time so far, in seconds summed over its cores (``/proc/stat``):
    busy, idle, and steal (taken by the hypervisor for other guests), for reports of how
    loaded the machine was during a run; empty where there is no ``/proc/stat``."""
    try:
        f = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return {}
    hz = os.sysconf("SC_CLK_TCK")
    idle = f[3] + f[4]
    steal = f[7] if len(f) > 7 else 0
    return {"busy": (sum(f[:8]) - idle - steal) / hz, "idle": idle / hz, "steal": steal / hz}


def machine_load(before: dict[str, float], after: dict[str, float]) -> str:
    """``loadavg 3.1, cores busy 1.7 of 2, steal 0.2`` over a span between two
    ``cpu_times()``."""
    if not before or not after:
        return f"loadavg {os.getloadavg()[0]:.1f}"
    d = {k: after[k] - before[k] for k in before}
    span = sum(d.values()) / (os.cpu_count() or 1)
    if span <= 0:
        return f"loadavg {os.getloadavg()[0]:.1f}"
    return (f"loadavg {os.getloadavg()[0]:.1f}, cores busy {d['busy'] / span:.2f} of "
            f"{os.cpu_count()}, stolen by the hypervisor {d['steal'] / span:.2f}")


# ---------------------------------------------------------------------------------------
# Capture: every sample on proxgate/<robot>/**


class Capture:
    """Every sample on ``proxgate/<robot>/**``, parsed, with its receive time.

    The zenoh callback only parses and appends; ``items(kind)`` returns
    ``[(t_recv, key, payload)]`` in arrival order for a key's first two parts (such as
    ``"proximity"``, ``"state/joints"``); payloads that are not JSON objects are kept as
    ``{"_raw": bytes}``.
    """

    def __init__(self, session: Any, robot: str):
        self.prefix = topics.key(robot, "")
        self._lock = threading.Lock()
        self._all: list[tuple[float, str, dict[str, Any]]] = []
        self._by: dict[str, list[tuple[float, str, dict[str, Any]]]] = defaultdict(list)
        self._sub = session.declare_subscriber(topics.key(robot, "**"), self._on)

    def _on(self, sample: Any) -> None:
        t = time.time()
        key = str(sample.key_expr)
        rel = key[len(self.prefix):] if key.startswith(self.prefix) else key
        try:
            p = topics.loads(sample.payload.to_bytes())
        except topics.PayloadError:
            p = {"_raw": sample.payload.to_bytes()}
        kind = rel.split("/", 1)[0]
        if kind in ("state", "cmd", "controller", "robot", "world", "gateway"):
            kind = "/".join(rel.split("/", 2)[:2])
        item = (t, rel, p)
        with self._lock:
            self._all.append(item)
            self._by[kind].append(item)

    def items(self, kind: str | None = None, since: int = 0) -> list[tuple[float, str, dict]]:
        with self._lock:
            src = self._all if kind is None else self._by.get(kind, [])
            return src[since:]

    def count(self, kind: str | None = None) -> int:
        with self._lock:
            return len(self._all if kind is None else self._by.get(kind, []))

    def latest(self, kind: str) -> dict[str, Any] | None:
        with self._lock:
            lst = self._by.get(kind)
            return lst[-1][2] if lst else None

    def wait_for(self, kind: str, pred: Any, timeout: float, what: str = "",
                 since: int = 0, stack: Stack | None = None) -> tuple[float, str, dict]:
        """The first item of ``kind`` (from index ``since``) with ``pred(key, payload)``."""
        end = time.monotonic() + timeout
        seen = since
        while True:
            items = self.items(kind, seen)
            for it in items:
                if pred(it[1], it[2]):
                    return it
            seen += len(items)
            if stack is not None:
                stack.check_alive()
            if time.monotonic() > end:
                msg = f"no {what or kind} within {timeout} s ({seen - since} {kind} seen)"
                if stack is not None:
                    msg += "\n" + stack.logs()
                raise TimeoutError(msg)
            time.sleep(0.02)

    def close(self) -> None:
        self._sub.undeclare()


# ---------------------------------------------------------------------------------------
# The processes


@dataclasses.dataclass
class Proc:
    name: str
    argv: list[str]
    log_path: Path
    popen: subprocess.Popen
    expected_exit: bool = False

    def alive(self) -> bool:
        return self.popen.poll() is None

    def log(self, tail: int | None = None) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return text if tail is None else text[-tail:]


class Stack:
    """The real-time stack's processes (see the module docstring), for runs and tests.

    ``firmware_args``: extra ``proxgate firmware-sim`` arguments (``--fault ...``);
    ``can``: ``"hub"`` (default unless the config is on SocketCAN and the channel exists)
    or ``"socketcan"``; ``workdir``: where the config, scenario and logs go (default a new
    temporary directory, removed by ``close()`` unless a process failed or ``keep``);
    ``nice``: run every process at this niceness (negative ones only as root);
    ``router``: the endpoint of a zenoh router that is already running (``--router``): the
    stack uses it and starts none, so that tools connected to it (``proxgate monitor``)
    see the run; default: a router of the stack's own on a free port;
    ``rt_priority``: give the loop threads of robot, gateway and controller SCHED_FIFO at
    the robot PC's priorities (``RT_PRIORITIES``, scripts/install-robot-pc --realtime), where
    this process may (root or RLIMIT_RTPRIO); elsewhere each process says it could not.
    """

    def __init__(self, cfg: Config, scenario: Any | None, *, seed: int = 0,
                 gui: bool = False, firmware_args: list[str] | tuple[str, ...] = (),
                 can: str | None = None, workdir: str | Path | None = None,
                 keep: bool = False, log: Any = None, nice: int | None = None,
                 router: str | None = None, rt_priority: bool = False):
        self.t_created = time.time()
        self.rt_priority = rt_priority
        # a higher priority for every process (negative: needs root), as the robot PC's
        # real-time drop-ins give them; ignored where not allowed
        self.nice = nice if nice is not None and (nice >= 0 or os.geteuid() == 0) \
            and shutil.which("nice") else None
        self.log_stream = log if log is not None else sys.stderr
        self.own_workdir = workdir is None
        self.workdir = Path(workdir) if workdir is not None else \
            Path(tempfile.mkdtemp(prefix="proxgate-rt-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.keep = keep
        self.failed = False
        self.seed = seed
        self.gui = gui
        self.firmware_args = list(firmware_args)
        self.own_router = router is None
        if router is None:
            self.port = free_port()
            self.endpoint = f"tcp/127.0.0.1:{self.port}"
        else:
            cfgmod.check_endpoint("--router", "zenoh.router", router)
            host, _, port = router.partition("/")[2].rpartition(":")
            if not router.startswith("tcp/") or host not in ("127.0.0.1", "localhost"):
                raise cfgmod.ConfigError("--router", "zenoh.router", "a router of this host "
                                         "(tcp/127.0.0.1:PORT) for a real-time run", router)
            self.port = int(port)
            self.endpoint = router
        if can is None:
            can = "socketcan" if (cfg.can.interface == "socketcan"
                                  and socketcan_available(cfg.can.channel)) else "hub"
            if cfg.can.interface == "socketcan" and can == "hub":
                self._say(f"no SocketCAN interface {cfg.can.channel} on this host: "
                          "the processes meet on a can-hub instead")
            elif cfg.can.interface not in ("socketcan", "hub"):
                self._say(f"CAN interface {cfg.can.interface} cannot join separate "
                          "processes here: they meet on a can-hub instead")
        if can not in ("hub", "socketcan"):
            raise cfgmod.ConfigError("--can", "can.interface", "hub or socketcan for a "
                                     "real-time run (separate processes)", can)
        self.can_kind = can
        self.start_hub = True
        if can == "hub" and cfg.can.interface == "hub":
            # the config's own channel, where other tools can join it; a hub already
            # serving it is used as it is
            self.hub_dir = None
            self.channel = cfg.can.channel
            self.start_hub = not _hub_up(self.channel, None)
            can_over = {"interface": "hub", "channel": self.channel}
        elif can == "hub":
            self.hub_dir = self.workdir / "hubs"
            self.channel = f"rt-{os.getpid()}"
            can_over = {"interface": "hub", "channel": self.channel}
        else:
            self.hub_dir = None
            self.channel = cfg.can.channel if cfg.can.interface == "socketcan" else "vcan0"
            can_over = {"interface": "socketcan", "channel": self.channel}
        self.config_path = self.workdir / "config.yaml"
        try:
            # the gateway is given the simulated boards' baselines (the firmware-sim process
            # simulates the same boards from them), never left to read them off the bus
            from firmware_sim.board import with_factory_baselines

            self.cfg = write_config(with_factory_baselines(cfg, seed), self.config_path, {
                "zenoh": {"router": self.endpoint, "listen": []}, "can": can_over,
                "gateway": {"state_dir": str(self.workdir / "state")}})
            self.scenario = scenario
            self.scenario_path = (scenario_file(scenario, self.workdir / "scenario.yaml")
                                  if scenario is not None else None)
        except BaseException:
            if self.own_workdir:
                shutil.rmtree(self.workdir, ignore_errors=True)
            raise
        self.procs: dict[str, Proc] = {}
        self.history: list[Proc] = []
        self.session: Any = None
        self.capture: Capture | None = None
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        if self.hub_dir is not None:
            self.env["PROXGATE_CANHUB_DIR"] = str(self.hub_dir)

    def _say(self, msg: str) -> None:
        print(f"proxgate sim --realtime: {msg}", file=self.log_stream, flush=True)

    # -- command lines ------------------------------------------------------------------

    def argv(self, name: str, extra: list[str] | tuple[str, ...] = ()) -> list[str]:
        base = [sys.executable, "-m", "proxgate.cli", name]
        cfg = ["--config", str(self.config_path), "--router", self.endpoint]
        can = ["--can", f"{self.cfg.can.interface}:{self.cfg.can.channel}"]
        if name == "router":
            return [*base, *cfg, "--listen", self.endpoint, *extra]
        if name == "can-hub":
            return [*base, "--config", str(self.config_path), "--channel", self.channel,
                    "--status-every", "0", *extra]
        if name == "robot":
            sc = ["--scenario", str(self.scenario_path)] if self.scenario_path else []
            return [*base, *cfg, "--backend", "pybullet", *sc,
                    *(["--gui"] if self.gui else []), *extra]
        if name == "firmware-sim":
            return [*base, *cfg, *can, "--seed", str(self.seed), *self.firmware_args, *extra]
        if name in ("gateway", "controller"):
            return [*base, *cfg, *(can if name == "gateway" else []), *extra]
        raise ValueError(f"unknown process {name!r}")

    # -- life cycle ---------------------------------------------------------------------

    def start_process(self, name: str, extra: list[str] | tuple[str, ...] = (),
                      expect_exit: bool = False) -> Proc:
        """Start (or restart) one process; does not wait for it to be up.
        ``expect_exit``: it may exit by itself (``--duration``) without failing the stack."""
        old = self.procs.get(name)
        if old is not None and old.alive():
            raise RuntimeError(f"{name} is already running (pid {old.popen.pid})")
        n = sum(1 for p in self.history if p.name == name)
        log_path = self.workdir / f"{name}{'.' + str(n) if n else ''}.log"
        argv = self.argv(name, extra)
        if self.nice is not None:
            argv = ["nice", "-n", str(self.nice), *argv]
        with open(log_path, "wb") as f:
            # killed without closing the stack: the processes stop by themselves
            env = {**self.env, PARENT_ENV: str(os.getpid())}
            if self.rt_priority and name in RT_PRIORITIES:
                env[rtmod.ENV] = str(RT_PRIORITIES[name])
            popen = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=env,
                                     cwd=str(cfgmod.REPO_ROOT), start_new_session=True)
        p = Proc(name, argv, log_path, popen, expected_exit=expect_exit)
        self.procs[name] = p
        self.history.append(p)
        return p

    def start(self, timeout: float = START_TIMEOUT_S, controller: bool = True) -> Stack:
        """Start every process in order and wait until each is up (the controller last,
        once every board is ``ok``)."""
        from common import bus
        from common.config import ZenohConfig

        end = time.monotonic() + timeout
        try:
            if self.own_router:
                self.start_process("router")
                _wait_port(self.port, end, self)
                self._say(f"zenoh router at {self.endpoint} (watch the run with: "
                          f"proxgate monitor --router {self.endpoint})")
            else:
                try:
                    _wait_port(self.port, min(end, time.monotonic() + 3.0), self)
                except TimeoutError:
                    raise cfgmod.ConfigError(
                        "--router", "zenoh.router", "a running zenoh router (start "
                        "`proxgate router` first, or leave --router out and the run starts "
                        "its own)", self.endpoint) from None
                self._say(f"using the zenoh router at {self.endpoint}")
            if self.can_kind == "hub" and self.start_hub:
                self.start_process("can-hub")
                self._until(end, lambda: _hub_up(self.channel, self.hub_dir), "the can-hub")
            self.session = bus.open_session(ZenohConfig(router=self.endpoint))
            self.capture = Capture(self.session, self.cfg.robot)
            self.start_process("robot")
            self.start_process("firmware-sim")
            self.start_process("gateway")
            self.wait_state(end)
            self.wait_boards_ok(end)
            if controller:
                self.start_controller(end)
        except BaseException:
            self.failed = True
            self.close()
            raise
        return self

    def start_controller(self, end: float | None = None, extra: list[str] = ()) -> Proc:
        end = end if end is not None else time.monotonic() + START_TIMEOUT_S
        assert self.capture is not None
        since = self.capture.count("controller/status")
        p = self.start_process("controller", extra)
        self.capture.wait_for("controller/status", lambda k, m: True,
                              max(1.0, end - time.monotonic()), "controller status",
                              since=since, stack=self)
        return p

    def wait_state(self, end: float) -> None:
        assert self.capture is not None
        self.capture.wait_for("state/joints", lambda k, m: "q" in m,
                              max(1.0, end - time.monotonic()), "joint state", stack=self)

    def wait_boards_ok(self, end: float, since: dict[str, int] | None = None) -> None:
        """Wait until every board's proximity says health ``ok``."""
        assert self.capture is not None
        want = set(self.cfg.board_ids)
        seen: set[int] = set()
        idx = 0 if since is None else since.get("proximity", 0)
        while True:
            items = self.capture.items("proximity", idx)
            idx += len(items)
            for _, _, m in items:
                if m.get("health") == "ok" and isinstance(m.get("board"), int):
                    seen.add(m["board"])
            if seen >= want:
                return
            self.check_alive()
            if time.monotonic() > end:
                raise TimeoutError(f"boards {sorted(want - seen)} not ok within the start "
                                   f"timeout\n{self.logs()}")
            time.sleep(0.05)

    def _until(self, end: float, pred: Any, what: str) -> None:
        while not pred():
            self.check_alive()
            if time.monotonic() > end:
                raise TimeoutError(f"{what} did not come up\n{self.logs()}")
            time.sleep(0.05)

    def check_alive(self) -> None:
        """``RealtimeError`` (with the logs) if a process exited that should not have."""
        for p in self.procs.values():
            if not p.alive() and not p.expected_exit:
                self.failed = True
                raise RealtimeError(f"{p.name} exited with {p.popen.returncode}\n"
                                    f"{self.logs()}")

    def stop_process(self, name: str, sig: int = signal.SIGTERM,
                     timeout: float = STOP_TIMEOUT_S) -> int | None:
        """Signal one process and wait for it (SIGKILL of its group after ``timeout``)."""
        p = self.procs.get(name)
        if p is None:
            return None
        p.expected_exit = True
        if p.alive():
            with contextlib.suppress(OSError):
                if sig == signal.SIGKILL:
                    os.killpg(p.popen.pid, sig)
                else:
                    p.popen.send_signal(sig)
            try:
                return p.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(OSError):
                    os.killpg(p.popen.pid, signal.SIGKILL)
                return p.popen.wait(timeout=30)
        return p.popen.returncode

    def close(self) -> dict[str, int | None]:
        """SIGTERM every process (controller first), SIGKILL after a timeout; exit codes."""
        codes: dict[str, int | None] = {}
        for name in reversed(ORDER):
            if name in self.procs:
                codes[name] = self.stop_process(name)
        for p in self.history:  # earlier instances (restarts), in case
            if p.alive():
                with contextlib.suppress(OSError):
                    os.killpg(p.popen.pid, signal.SIGKILL)
                p.popen.wait(timeout=30)
        if self.capture is not None:
            with contextlib.suppress(Exception):  # zenoh errors at teardown change nothing
                self.capture.close()
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None
        if self.failed or self.keep or not self.own_workdir:
            if self.failed:
                self._say(f"logs kept in {self.workdir}")
        else:
            shutil.rmtree(self.workdir, ignore_errors=True)
        return codes

    def __enter__(self) -> Stack:
        return self

    def __exit__(self, et: Any, *exc: object) -> None:
        if et is not None:
            self.failed = True
        self.close()

    def logs(self, tail: int = 4000) -> str:
        out = []
        for p in self.history:
            rc = p.popen.poll()
            out.append(f"----- {p.name} (pid {p.popen.pid}, exit {rc}): {' '.join(p.argv)}\n"
                       f"{p.log(tail)}")
        return "\n".join(out)


def _hub_up(channel: str, directory: Path | None) -> bool:
    from proxgate.canhub import query_stats

    try:
        query_stats(channel, directory / channel if directory is not None else None, 0.3)
    except (OSError, TimeoutError):
        return False
    return True


def _wait_port(port: int, end: float, stack: Stack) -> None:
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            stack.check_alive()
            if time.monotonic() > end:
                raise TimeoutError(f"no router listens on {port}\n"
                                   f"{stack.logs()}") from None
            time.sleep(0.05)


# ---------------------------------------------------------------------------------------
# One run


_LOGGED = frozenset(("state/joints", "controller/status", "cmd/joint_velocity", "world/truth",
                     "world/contacts", "world/clearance"))


_MODES = ("run", "stopping", "stopped")
_MATERIALS = (*cfgmod.MATERIALS, "none")


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


class TickLogger:
    """Builds the RunLog from the captured messages, one row per ``state/joints``."""

    def __init__(self, cfg: Config, t0: float):
        from controller.kinematics import Kinematics

        self.kin = Kinematics(cfg)
        self.kin.update(cfg.trajectory.waypoints[-1])
        self.goal = self.kin.tcp_position()
        self.t0 = t0
        self.log = RunLog()
        self.t_meas: list[float] = []
        self._row_of: dict[float, int] = {}
        self.truth: dict[str, Any] | None = None
        self.status: dict[str, Any] | None = None
        self.cmd: dict[str, Any] | None = None
        self.idx: dict[str, int] = defaultdict(int)
        self.malformed: dict[str, int] = {}

    @staticmethod
    def min_truth_mm(truth: dict[str, Any] | None) -> float | None:
        sensors = (truth or {}).get("sensors")
        if not isinstance(sensors, dict):
            return None
        ds = [s.get("distance_mm") for s in sensors.values() if isinstance(s, dict)]
        ds = [d for d in ds if isinstance(d, (int, float))]
        return min(ds) if ds else None

    def _bad(self, key: str) -> None:
        self.malformed[key] = self.malformed.get(key, 0) + 1

    def feed(self, cap: Capture) -> None:
        """Take everything captured since the last call (in arrival order); malformed
        messages are counted in ``malformed`` (per key) and ignored."""
        items = cap.items(None, self.idx["all"])
        self.idx["all"] += len(items)
        for _, key, m in items:
            if key not in _LOGGED:
                continue
            if "_raw" in m:
                self._bad(key)
            elif key == "state/joints":
                self._state(m)
            elif key == "controller/status":
                if _finite(m.get("tank_energy_j")) and isinstance(m.get("done"), bool) \
                        and m.get("mode") in _MODES:
                    self.status = m
                else:
                    self._bad(key)
            elif key == "cmd/joint_velocity":
                qd = m.get("qd")
                if m.get("mode") in _MODES and _int(m.get("seq")) and isinstance(qd, list) \
                        and len(qd) == 6 and all(map(_finite, qd)):
                    self.cmd = m
                else:
                    self._bad(key)
            elif key == "world/truth":
                self._truth(m)
            elif key == "world/contacts":
                self._contacts(m)
            elif key == "world/clearance":
                self._clearance(m)

    def _truth(self, m: dict[str, Any]) -> None:
        sensors = m.get("sensors")
        if not isinstance(sensors, dict) or not all(
                isinstance(s, dict) and s.get("material") in _MATERIALS
                and (s.get("distance_mm") is None or _finite(s.get("distance_mm")))
                for s in sensors.values()):
            self._bad("world/truth")
            return
        self.truth = m
        i = self._row_of.get(m.get("t_pub"))
        if i is not None:  # the truth of that very tick, published after it
            self.log.min_sensor_distance_mm[i] = self.min_truth_mm(m)

    def _contacts(self, m: dict[str, Any]) -> None:
        cs = m.get("contacts")
        if not isinstance(cs, list) or not all(
                isinstance(c, dict) and _finite(c.get("normal_force_n")) for c in cs):
            self._bad("world/contacts")
            return
        i = self._row_of.get(m.get("t_pub"))
        if i is not None and cs:
            strongest = max(cs, key=lambda c: c["normal_force_n"])
            if strongest["normal_force_n"] >= self.log.peak_force_n[i]:
                self.log.peak_force_n[i] = float(strongest["normal_force_n"])
            self.log.contacts[i] = list(cs)

    def _clearance(self, m: dict[str, Any]) -> None:
        cs = m.get("clearance")
        if not isinstance(cs, list) or not all(
                isinstance(c, dict) and isinstance(c.get("obstacle"), str)
                and (c.get("clearance_m") is None or _finite(c.get("clearance_m")))
                and (c.get("link") is None or isinstance(c.get("link"), str)) for c in cs):
            self._bad("world/clearance")
            return
        i = self._row_of.get(m.get("t_pub"))
        if i is not None:  # the geometry at the end of that very tick
            self.log.clearance[i] = {
                c["obstacle"]: (math.inf if c["clearance_m"] is None
                                else float(c["clearance_m"]), c["link"]) for c in cs}

    def _state(self, m: dict[str, Any]) -> None:
        import numpy as np

        try:
            q = np.array(topics.finite_vector(m, "q", 6))
            qd = np.array(topics.finite_vector(m, "qd", 6))
            t_meas = float(m["t_meas"])
        except (topics.PayloadError, KeyError, TypeError, ValueError):
            self._bad("state/joints")
            return
        if not math.isfinite(t_meas):
            self._bad("state/joints")
            return
        if t_meas < self.t0:
            return
        self.kin.update(q)
        tcp = self.kin.tcp_position()
        log = self.log
        self._row_of[t_meas] = len(log.t)
        if len(self._row_of) > 64:
            self._row_of.pop(next(iter(self._row_of)))
        self.t_meas.append(t_meas)
        log.t.append(t_meas - self.t0)
        log.min_sensor_distance_mm.append(self.min_truth_mm(self.truth))
        log.target_distance_m.append(float(np.linalg.norm(tcp - self.goal)))
        log.tcp_speed_m_s.append(float(np.linalg.norm(self.kin.tcp_jacobian() @ qd)))
        log.tcp_xyz.append((float(tcp[0]), float(tcp[1]), float(tcp[2])))
        if self.status is not None:
            log.tank_energy_j.append(float(self.status["tank_energy_j"]))
        log.mode.append(str((self.cmd or {}).get("mode", "stopped")))
        log.reason.append(str((self.cmd or {}).get("reason", "")))
        log.peak_force_n.append(0.0)
        log.contacts.append([])
        log.clearance.append({})


@dataclasses.dataclass
class RealtimeRun:
    result: RunResult
    log: RunLog
    t0: float                   # wall time of the controller's first status (log t = 0)
    t_end: float
    capture: Capture | None     # closed; items() still readable
    stack: Stack
    malformed: dict[str, int]   # messages the runner could not use, per key
    load: str = ""              # how loaded the machine was meanwhile (machine_load)


def run_stack(stack: Stack, duration_s: float, touch_force_n: float = TOUCH_FORCE_N,
              scenario_name: str = "none") -> RealtimeRun:
    """Run a started stack for ``duration_s`` s from the controller's first status, or
    until the trajectory is complete (done, TCP within 1 cm of the goal) plus 0.5 s."""
    cap = stack.capture
    assert cap is not None, "start the stack first"
    first = cap.items("controller/status")
    if not first:
        raise RealtimeError("the controller has not published yet")
    t0 = float(first[0][2].get("t_pub", first[0][0]))
    ticks = TickLogger(stack.cfg, t0)
    if stack.scenario is not None:
        ticks.log.obstacles = [o.name for o in stack.scenario.obstacles]
    cpu0 = cpu_times()
    completion: float | None = None
    deadline = t0 + duration_s
    while True:
        stack.check_alive()
        ticks.feed(cap)
        log = ticks.log
        st = ticks.status
        # trajectory.source goals: an application drives the arm (docs/client.md); the
        # run lasts its duration
        if completion is None and log.t and st is not None and st.get("done") \
                and stack.cfg.trajectory.source != "goals" \
                and log.target_distance_m[-1] < GOAL_TOLERANCE_M:
            completion = log.t[-1]
            deadline = min(deadline, t0 + completion + SETTLE_AFTER_DONE_S)
        if time.time() >= deadline and (not log.t or log.t[-1] >= deadline - t0 - 0.05):
            break
        if time.time() >= deadline + 2.0:  # no joint state for 2 s: stop anyway
            break
        time.sleep(0.02)
    t_end = time.time()
    time.sleep(0.05)  # contacts and truth of the last ticks
    ticks.feed(cap)
    log = _trim(ticks.log, deadline - t0)
    result = summarise(log, scenario=scenario_name, algorithm=stack.cfg.controller.algorithm,
                       speed=stack.cfg.trajectory.max_tcp_speed_m_s, seed=stack.seed,
                       completion_time_s=completion,
                       wall_time_s=t_end - t0, touch_force_n=touch_force_n)
    return RealtimeRun(result, log, t0, t_end, cap, stack, dict(ticks.malformed),
                       machine_load(cpu0, cpu_times()))


def _trim(log: RunLog, t_max: float) -> RunLog:
    n = sum(1 for t in log.t if t <= t_max + 1e-9)
    if n == len(log.t):
        return log
    out = RunLog()
    per_run = ("tank_energy_j", "first_seen", "obstacles")  # not one entry per tick
    for f in dataclasses.fields(RunLog):
        seq = getattr(log, f.name)
        setattr(out, f.name, list(seq[:n]) if f.name not in per_run else type(seq)(seq))
    return out


def realtime_run(cfg: Config, scenario: Any, seed: int = 0, duration_s: float | None = None,
                 gui: bool = False, touch_force_n: float = TOUCH_FORCE_N,
                 **stack_kw: Any) -> RealtimeRun:
    """Start the stack, run it (see :func:`run_stack`), stop every process."""
    duration = duration_s if duration_s is not None else (
        scenario.duration_s if scenario is not None else 10.0)
    stack = Stack(cfg, scenario, seed=seed, gui=gui, **stack_kw)
    with stack:
        stack.start()
        run = run_stack(stack, duration, touch_force_n,
                        scenario.name if scenario is not None else "none")
    codes = {p.name: p.popen.returncode for p in stack.history}
    bad = {n: c for n, c in codes.items() if c not in (0, None)}
    if bad:
        raise RealtimeError(f"processes exited with {bad} at the end of the run\n"
                            f"{stack.logs()}")
    return run


def run_realtime(cfg: Config, scenario: Any, seed: int = 0, duration_s: float | None = None,
                 gui: bool = False, touch_force_n: float = TOUCH_FORCE_N,
                 router: str | None = None, firmware: str = "python",
                 rt_priority: bool = False) -> tuple[RunResult, RunLog]:
    """``proxgate sim --realtime``: the whole stack as separate processes, on the wall
    clock; the same (RunResult, RunLog) as ``run_lockstep``.  ``router``: use this running
    router instead of starting one (``--router``); ``firmware``: ``"python"`` or ``"c"``,
    the firmware-sim process's ``--impl``; ``rt_priority``: see :class:`Stack`."""
    run = realtime_run(cfg, scenario, seed=seed, duration_s=duration_s, gui=gui,
                       touch_force_n=touch_force_n, router=router,
                       firmware_args=["--impl", firmware], rt_priority=rt_priority)
    return run.result, run.log
