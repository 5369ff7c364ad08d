"""``proxgate replay``: a recorded CAN log through the gateway and controller cores.

The log's CAN frames go through ``gateway.core.Gateway`` exactly as in the lock-step
simulation (frames at their receive stamps, the core's timeouts polled on a 1 ms grid,
every proximity/health payload encoded to JSON and parsed again before
``controller.core.ControllerCore`` sees it), the controller ticks at the recorded command
times, and the commands it computes are compared with the recorded ones.  The same log
gives the same commands (nothing here reads a clock or draws a random number), so a
recorded incident becomes a regression test.

Inputs:

- an MCAP recording (``proxgate record``, or ``record_lockstep`` below): its CAN frames,
  its ``state/joints`` messages (fed to the controller at their log time), its
  ``cmd/joint_velocity`` messages (the reference: the controller ticks at their
  ``t_pub``) and the config attached to it (``config.yaml``) unless ``--config`` is given;
- a python-can log (candump ``.log``, ``.blf``, ``.asc``, ... anything ``can.LogReader``
  reads) with the joint state from ``--joint-state FILE`` (JSON lines of ``state/joints``
  payloads, fed at their ``t_pub``) or a fixed ``--q`` pose at zero velocity (a fresh
  state before every tick).  Ticks: the ``t_pub`` of ``--compare FILE`` commands if given,
  else the config's ``controller.rate_hz`` from the first frame to the last.

Health is never taken from the log: the gateway core recomputes it from the frames.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import yaml

from common import config as cfgmod
from common import topics
from common.config import ALGORITHMS, Config
from proxgate import __version__, mcap_io

#: The gateway core's timeouts are polled on this grid (the lock-step simulation's).
POLL_S = 0.001
#: Default comparison tolerance on joint velocities [rad/s]: a lock-step log replays
#: bit for bit, so anything above rounding is a difference.
DEFAULT_TOLERANCE = 1e-9
CONFIG_ATTACHMENT = "config.yaml"
LOCKSTEP_BUS = "lockstep"
MCAP_SUFFIXES = (".mcap",)


class ReplayError(ValueError):
    """An input of the replay is unusable: ``file: what``."""

    def __init__(self, file: str | Path, what: str):
        self.file = str(file)
        super().__init__(f"{file}: {what}")


# ---------------------------------------------------------------------------
# Inputs


@dataclass
class ReplayInputs:
    """What a replay needs, read from a log (times in the log's clock, seconds)."""

    source: str
    frames: list[can.Message]
    #: (receive time, raw ``state/joints`` payload), in order
    joint_states: list[tuple[float, bytes]] = field(default_factory=list)
    #: recorded ``cmd/joint_velocity`` payloads: the reference the replay is compared with
    reference: list[dict[str, Any]] = field(default_factory=list)
    #: the config attached to the recording (YAML text), if any
    config_text: str | None = None
    metadata: dict[str, str] = field(default_factory=dict)
    #: recorded commands left out of the reference (the process' exit stop, unreadable)
    reference_skipped: int = 0


def is_mcap(path: str | Path) -> bool:
    p = Path(path)
    return p.is_dir() or p.suffix.lower() in MCAP_SUFFIXES


def _mcap_config_and_meta(path: str | Path) -> tuple[str | None, dict[str, str]]:
    """The attached config and the ``proxgate`` metadata of the first file.  They are
    written before any chunk, so a file whose writer was killed (no summary) has them."""
    from mcap.records import Attachment, Chunk, Metadata
    from mcap.stream_reader import StreamReader

    files = mcap_io.mcap_files(path)
    if not files:
        raise ReplayError(path, "no MCAP files")
    text: str | None = None
    meta: dict[str, str] = {}
    with open(files[0], "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Attachment) and rec.name == CONFIG_ATTACHMENT:
                    text = bytes(rec.data).decode("utf-8", errors="replace")
                elif isinstance(rec, Metadata) and rec.name == "proxgate":
                    meta = dict(rec.metadata)
                elif isinstance(rec, Chunk):
                    break
        except Exception:  # noqa: BLE001 - a damaged head: replay without them
            pass
    return text, meta


def read_mcap(path: str | Path, robot: str | None = None, bus: str | None = None
              ) -> ReplayInputs:
    """CAN frames, joint states and recorded commands of an MCAP file or directory.

    ``robot``: whose ``state/joints`` and ``cmd/joint_velocity`` to take (default: the
    recording's metadata, else any).
    """
    try:
        config_text, meta = _mcap_config_and_meta(path)
        robot = robot or meta.get("robot") or "*"
        js_key = topics.joint_state(robot)
        cmd_key = topics.joint_velocity_cmd(robot)
        frames = list(mcap_io.iter_can_frames(path, bus))
        js: list[tuple[float, bytes]] = []
        ref: list[dict[str, Any]] = []
        skipped = 0
        for r in mcap_io.iter_zenoh_messages(path, [js_key, cmd_key]):
            if r.key.endswith("/state/joints"):
                js.append((r.log_time, r.payload))
                continue
            try:
                cmd = topics.loads(r.payload)
            except topics.PayloadError:
                skipped += 1
                continue
            if _command_problem(cmd) is not None:
                skipped += 1
                continue
            if cmd.get("reason") == "shutdown":  # the process' exit stop, not a tick
                skipped += 1
                continue
            ref.append(cmd)
    except (OSError, ValueError) as e:
        if isinstance(e, ReplayError):
            raise
        raise ReplayError(path, f"cannot read the MCAP recording: {e}") from None
    return ReplayInputs(str(path), frames, js, ref, config_text, meta, skipped)


def read_can_log(path: str | Path) -> list[can.Message]:
    """Every frame of a python-can log file (candump .log, .blf, .asc, .csv, ...)."""
    p = Path(path)
    if not p.is_file():
        raise ReplayError(p, "no such file")
    try:
        return list(can.LogReader(str(p)))
    except Exception as e:  # noqa: BLE001 - python-can raises many kinds on a bad file
        raise ReplayError(p, f"cannot read the CAN log ({type(e).__name__}: {e})") from None


def _jsonl(path: str | Path) -> Iterable[tuple[int, bytes, dict[str, Any]]]:
    p = Path(path)
    try:
        lines = p.read_bytes().splitlines()
    except OSError as e:
        raise ReplayError(p, f"cannot read: {e}") from None
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except ValueError as e:
            raise ReplayError(p, f"line {i}: not JSON ({e})") from None
        if not isinstance(obj, dict):
            raise ReplayError(p, f"line {i}: expected a JSON object")
        yield i, line.strip(), obj


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def read_joint_states(path: str | Path) -> list[tuple[float, bytes]]:
    """JSON lines of ``state/joints`` payloads -> (t_pub, raw line).  The payloads go to
    the controller as they are (it checks them); each needs a numeric ``t_pub``."""
    out = []
    for i, raw, obj in _jsonl(path):
        if not _finite(obj.get("t_pub")):
            raise ReplayError(path, f"line {i}: t_pub: expected a number (when the state "
                              "was published)")
        out.append((float(obj["t_pub"]), raw))
    return out


def _command_problem(obj: dict[str, Any]) -> str | None:
    """Why a ``cmd/joint_velocity`` payload cannot serve as a reference (None: it can)."""
    if not _finite(obj.get("t_pub")):
        return "t_pub: expected a number"
    qd = obj.get("qd")
    if not isinstance(qd, list) or len(qd) != 6 or not all(_finite(v) for v in qd):
        return "qd: expected 6 finite numbers"
    if obj.get("mode") not in ("run", "stopping", "stopped"):
        return "mode: expected run, stopping or stopped"
    return None


def read_commands(path: str | Path) -> list[dict[str, Any]]:
    """JSON lines of ``cmd/joint_velocity`` payloads (a reference to compare with); the
    controller process' exit stop (reason ``shutdown``) is not a tick and is left out."""
    out = []
    for i, _, obj in _jsonl(path):
        problem = _command_problem(obj)
        if problem is not None:
            raise ReplayError(path, f"line {i}: {problem}")
        if obj.get("reason") != "shutdown":
            out.append(obj)
    return out


def parse_q(spec: str) -> list[float]:
    """``0,-1.9,1.9,-1.571,-1.571,0`` -> 6 joint positions [rad]."""
    try:
        q = [float(x) for x in spec.split(",")]
    except ValueError:
        q = []
    if len(q) != 6 or not all(math.isfinite(v) for v in q):
        raise ReplayError("--q", f"expected 6 comma-separated joint positions [rad], got "
                          f"{spec!r}")
    return q


def fixed_pose_states(q: Sequence[float], ticks: Sequence[float]) -> list[tuple[float, bytes]]:
    """A state at pose ``q``, zero velocity, measured at each tick (always fresh)."""
    return [(t, topics.dumps({"v": 1, "seq": i, "t_pub": t, "t_meas": t, "q": list(q),
                              "qd": [0.0] * 6, "source": "replay"}))
            for i, t in enumerate(ticks)]


def rate_ticks(frames: Sequence[can.Message], rate_hz: float) -> list[float]:
    """Tick times at ``rate_hz`` from the first frame to the last."""
    if not frames:
        return []
    t0, t1 = frames[0].timestamp, frames[-1].timestamp
    dt = 1.0 / rate_hz
    n = int(math.floor((t1 - t0) / dt + 1e-9)) + 1
    return [round(t0 + k * dt, 9) for k in range(n)]


# ---------------------------------------------------------------------------
# The replay (pure: inputs in, commands out)


@dataclass
class ReplayResult:
    commands: list[dict[str, Any]]
    modes: dict[str, int]
    nearest_mm: float | None
    nearest_board: int | None
    frames: int
    joint_states: int
    gateway: dict[str, Any]
    controller_malformed: dict[str, int]
    algorithm: str

    def summary(self) -> dict[str, Any]:
        ts = [c["t_pub"] for c in self.commands]
        return {"ticks": len(self.commands), "t_first": ts[0] if ts else None,
                "t_last": ts[-1] if ts else None, "modes": self.modes,
                "nearest_mm": self.nearest_mm, "nearest_board": self.nearest_board,
                "frames": self.frames, "joint_states": self.joint_states,
                "gateway": self.gateway, "controller_malformed": self.controller_malformed,
                "algorithm": self.algorithm}


def replay(cfg: Config, frames: Sequence[can.Message],
           joint_states: Sequence[tuple[float, bytes]], ticks: Sequence[float],
           algorithm: str | None = None, poll_s: float = POLL_S,
           on_tick: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
           baselines: dict[int, tuple[float, float]] | None = None) -> ReplayResult:
    """Run the gateway and controller cores over the log; one command per tick.

    Order of events, as in ``proxgate.sim.lockstep``: frames and gateway polls up to and
    including a tick's time, then the joint states received by then, then the tick.  At
    equal times a frame comes before the poll.  ``frames`` must be in time order.
    ``on_tick(command, status)`` sees each tick's ``controller/status`` too.
    ``baselines``: the robot's stored ones (``gateway.baselines``), else the config's.
    """
    from controller.core import ControllerCore
    from gateway.core import Gateway

    gw = Gateway(cfg, baselines=baselines)
    ctl = ControllerCore(cfg, algorithm=algorithm)
    prox = topics.key(cfg.robot, "proximity") + "/"
    health = topics.key(cfg.robot, "health") + "/"
    encode, loads = gw.encode, topics.loads

    def deliver(outputs: list[tuple[str, dict[str, Any]]], t: float) -> None:
        for key, payload in outputs:
            if key.startswith(prox):
                ctl.on_proximity(loads(encode(key, payload)), t)
            elif key.startswith(health):
                ctl.on_health(loads(encode(key, payload)), t)

    nf = len(frames)
    fi = 0
    inf = math.inf
    k_poll = math.ceil(frames[0].timestamp / poll_s - 1e-6) if nf else 0
    t_poll = round(k_poll * poll_s, 9) if nf else inf
    js = sorted(joint_states, key=lambda x: x[0])  # stable: arrival order at equal times
    ji = 0
    commands: list[dict[str, Any]] = []
    modes: Counter[str] = Counter()
    nearest: tuple[float, int] | None = None
    for tick in ticks:
        tf = frames[fi].timestamp if fi < nf else inf
        while tf <= tick or t_poll <= tick:
            if tf <= t_poll:
                msg = frames[fi]
                deliver(gw.on_message(msg, tf), tf)
                fi += 1
                tf = frames[fi].timestamp if fi < nf else inf
            else:
                deliver(gw.poll(t_poll), t_poll)
                k_poll += 1
                t_poll = round(k_poll * poll_s, 9)
        while ji < len(js) and js[ji][0] <= tick:
            t_js, raw = js[ji]
            ji += 1
            try:
                msg = loads(raw)
            except topics.PayloadError as e:
                ctl.count_malformed("state/joints", str(e))
                continue
            ctl.on_joint_state(msg, t_js)
        cmd, status = ctl.step(tick)
        commands.append(cmd)
        if on_tick is not None:
            on_tick(cmd, status)
        modes[cmd["mode"]] += 1
        n_mm = status.get("nearest_mm")
        # while stopped (start-up learning, a fault) the gateway's "cannot measure"
        # reading is 0 mm: what the arm came near is what it saw while running
        if cmd["mode"] == "run" and n_mm is not None and (nearest is None
                                                          or n_mm < nearest[0]):
            nearest = (float(n_mm), int(status["nearest_board"]))
    return ReplayResult(
        commands=commands, modes=dict(sorted(modes.items())),
        nearest_mm=nearest[0] if nearest else None,
        nearest_board=nearest[1] if nearest else None, frames=fi, joint_states=ji,
        gateway=gw.counts(), controller_malformed=dict(ctl.malformed),
        algorithm=ctl.algorithm)


# ---------------------------------------------------------------------------
# Comparison


@dataclass
class Comparison:
    replayed: int
    recorded: int
    compared: int
    tolerance: float
    max_abs_qd_diff: float
    mode_mismatches: int
    reason_mismatches: int
    #: {"tick": index, "t": t_pub, "what": ...} of the first command that differs
    first_divergence: dict[str, Any] | None

    @property
    def ok(self) -> bool:
        return self.first_divergence is None

    def as_json(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "match": self.ok}


def compare(replayed: Sequence[dict[str, Any]], recorded: Sequence[dict[str, Any]],
            tolerance: float = DEFAULT_TOLERANCE) -> Comparison:
    """Command by command: joint velocities within ``tolerance`` and the same mode."""
    n = min(len(replayed), len(recorded))
    max_diff = 0.0
    modes = reasons = 0
    first: dict[str, Any] | None = None
    for i in range(n):
        a, b = replayed[i], recorded[i]
        diff = max(abs(x - y) for x, y in zip(a["qd"], b["qd"], strict=True))
        max_diff = max(max_diff, diff)
        what = []
        if diff > tolerance:
            what.append(f"qd differs by {diff:.3g} rad/s")
        if a["mode"] != b["mode"]:
            modes += 1
            what.append(f"mode {a['mode']} instead of {b['mode']}")
        if a.get("reason", "") != b.get("reason", ""):
            reasons += 1
        if what and first is None:
            first = {"tick": i, "t": b["t_pub"], "what": "; ".join(what),
                     "replayed": {"qd": a["qd"], "mode": a["mode"], "reason": a.get("reason")},
                     "recorded": {"qd": b["qd"], "mode": b["mode"], "reason": b.get("reason")}}
    if first is None and len(replayed) != len(recorded):
        longer = replayed if len(replayed) > len(recorded) else recorded
        first = {"tick": n, "t": longer[n]["t_pub"],
                 "what": f"{len(replayed)} commands replayed, {len(recorded)} recorded"}
    return Comparison(len(replayed), len(recorded), n, tolerance, max_diff, modes, reasons,
                      first)


# ---------------------------------------------------------------------------
# Reproducible incident logs from the lock-step stack


def config_to_yaml(cfg: Config) -> str:
    """The config as a YAML document that loads back to an equal ``Config``."""
    def plain(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        return x

    data = plain(dataclasses.asdict(cfg))
    data.pop("path", None)
    data = {"schema": cfgmod.SCHEMA_VERSION, **data}
    text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100)
    back = cfgmod.loads(text, cfg.path)
    if back != cfg:
        raise ValueError("config does not survive YAML: refusing to record a log that "
                         "would not replay")
    return text


def record_lockstep(cfg: Config, scenario: Any, out_path: str | Path, duration_s: float,
                    seed: int = 0, algorithm: str | None = None) -> Path:
    """Run ``proxgate.sim.lockstep.LockstepStack`` on ``scenario`` for ``duration_s``
    simulated seconds and write every CAN frame, ``state/joints`` and
    ``cmd/joint_velocity`` into ``out_path`` (MCAP, the layout of ``proxgate record``:
    ``proxgate.mcap_io``), with the run's config attached.  ``proxgate replay`` of the file
    reproduces the commands exactly."""
    from proxgate.sim.lockstep import LockstepStack

    out = Path(out_path)
    stack = LockstepStack(cfg, scenario, algorithm, seed)
    # the run's config: with the baselines the stack gave its gateway
    text = config_to_yaml(stack.cfg)
    meta = {"robot": cfg.robot, "proxgate_version": __version__, "source": "lockstep",
            "scenario": str(getattr(scenario, "name", "")), "seed": str(seed),
            "algorithm": stack.algorithm, "config": CONFIG_ATTACHMENT,
            "can": f"virtual:{LOCKSTEP_BUS}"}
    rec = mcap_io.McapRecorder(single_file=out, metadata=meta,
                               attachments=[(CONFIG_ATTACHMENT, "application/yaml",
                                             text.encode())])
    js_key, cmd_key = topics.joint_state(cfg.robot), topics.joint_velocity_cmd(cfg.robot)

    # Observe the stack's arrows as it calls them (instance attributes shadow the
    # methods), so the recording holds exactly what the cores were given.
    gw_on_message = stack.gateway.on_message
    ctl_on_js = stack.controller.on_joint_state

    def on_message(msg: can.Message, t: float | None = None) -> Any:
        rec.write_can(msg, LOCKSTEP_BUS)
        return gw_on_message(msg, t)

    def on_joint_state(msg: dict[str, Any], t: float) -> None:
        rec.write_zenoh(js_key, topics.dumps(msg), _ns(t))
        ctl_on_js(msg, t)

    stack.gateway.on_message = on_message  # type: ignore[method-assign]
    stack.controller.on_joint_state = on_joint_state  # type: ignore[method-assign]
    try:
        for _ in range(int(round(duration_s / stack.dt))):
            stack.step()
            cmd = stack.last_cmd
            assert cmd is not None
            rec.write_zenoh(cmd_key, topics.dumps(cmd), _ns(cmd["t_pub"]))
    finally:
        stack.close()
        rec.close()
    return out


def _ns(t: float) -> int:
    return int(round(t * 1e9))


# ---------------------------------------------------------------------------
# Command line


EPILOG = """\
exit status: 0 the replayed commands match the recorded ones within --tolerance (or
there is nothing to compare with), 1 they differ, 2 an input is unusable.

examples:
  proxgate replay incident.mcap --out replayed.jsonl
  proxgate replay bus.log --config robot.yaml --joint-state joints.jsonl --compare cmds.jsonl
  proxgate replay bus.blf --config robot.yaml --q 0,-1.9,1.9,-1.571,-1.571,0

Every recorded incident can be kept as a regression test: replay it after a change and
look at the first divergence.  docs/operations.md, "Replay an incident"."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Feed a recorded CAN log through the gateway and controller cores in lock-step and "
        "reproduce the controller's commands: an MCAP recording (proxgate record; its CAN "
        "frames, state/joints and cmd/joint_velocity) or a python-can log (candump .log, "
        ".blf, .asc) with the joint state from --joint-state or --q. When the log holds "
        "recorded commands (or --compare gives some), the controller ticks at their times "
        "and the replay reports how the commands compare; else it ticks at the config's "
        "controller.rate_hz from the first frame. Deterministic: the same log gives "
        "byte-identical output.")
    p.epilog = EPILOG
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("log", metavar="LOG",
                   help="an MCAP file or a directory of rotated MCAP files, or a python-can "
                   "log file (.log candump, .blf, .asc, .csv, .trc, ...)")
    p.add_argument("--config", metavar="PATH", default=None,
                   help="config file (default: the config attached to the MCAP recording, "
                   "else configs/default.yaml of this checkout)")
    p.add_argument("--baselines", metavar="FILE", default=None,
                   help="the robot's stored baselines (<state dir>/baselines.json, "
                   "docs/gateway.md); default: the config's (the simulated stacks write "
                   "theirs there)")
    p.add_argument("--algorithm", choices=ALGORITHMS, default=None,
                   help="controller variant (default: that of the recorded commands, else "
                   "the config's controller.algorithm)")
    js = p.add_mutually_exclusive_group()
    js.add_argument("--joint-state", metavar="FILE", default=None,
                    help="joint states as JSON lines of state/joints payloads, each fed to "
                    "the controller at its t_pub (on the log's clock); overrides an MCAP's")
    js.add_argument("--q", metavar="Q1,...,Q6", default=None,
                    help="a fixed pose [rad] at zero velocity instead, fresh at every tick "
                    "(--q=-0.5,... when it starts with a minus)")
    p.add_argument("--compare", metavar="FILE", default=None,
                   help="reference commands (JSON lines of cmd/joint_velocity, e.g. an "
                   "earlier --out): tick at their t_pub and compare; overrides an MCAP's")
    p.add_argument("--tolerance", metavar="RAD_S", type=float, default=DEFAULT_TOLERANCE,
                   help="largest joint-velocity difference that still matches (default "
                   f"{DEFAULT_TOLERANCE:g}, for logs recorded from a lock-step run)")
    p.add_argument("--out", metavar="FILE", default=None,
                   help="write the replayed commands here, one JSON payload per line")
    p.add_argument("--status-out", metavar="FILE", default=None,
                   help="write the controller/status of every tick here, one JSON payload "
                   "per line (tank, stiffness, damping, QP, nearest obstacle, reasons)")
    p.add_argument("--bus", metavar="NAME", default=None,
                   help="MCAP only: the CAN channel to take (topic can/NAME; default all)")
    p.add_argument("--json", action="store_true",
                   help="print the summary (and comparison) as one JSON object, last line")


def _load_cfg(args: argparse.Namespace, inputs: ReplayInputs | None) -> tuple[Config, str]:
    if args.config is not None:
        return cfgmod.load(args.config), args.config
    if inputs is not None and inputs.config_text:
        name = f"{inputs.source}:{CONFIG_ATTACHMENT}"
        return cfgmod.loads(inputs.config_text, name), name
    return cfgmod.load(None), str(cfgmod.DEFAULT_CONFIG)


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except ReplayError as e:
        print(f"proxgate replay: {e}", file=sys.stderr)
        return 2


def _ros2_summary(log: Path, msgs: list[tuple[int, str, Any]]) -> int:
    """A ``record --profile ros2`` bag holds ROS 2 messages, no CAN frames: nothing to feed
    the gateway, so say what it holds."""
    per: dict[str, int] = {}
    for _, topic, _ in msgs:
        per[topic] = per.get(topic, 0) + 1
    span = (msgs[-1][0] - msgs[0][0]) / 1e9 if msgs else 0.0
    print(f"proxgate replay: {log} is a ROS 2 bag (record --profile ros2): {len(msgs)} "
          f"messages on {len(per)} topics over {span:.1f} s, no CAN frames to replay through "
          "the gateway (record with the default profile for that)", file=sys.stderr)
    print(json.dumps({"ros2_bag": str(log), "messages": len(msgs), "topics": per}))
    return 0


def _run(args: argparse.Namespace) -> int:
    if not math.isfinite(args.tolerance) or args.tolerance < 0:
        raise ReplayError("--tolerance", f"expected a number >= 0, got {args.tolerance}")
    log = Path(args.log)
    if not log.exists():
        raise ReplayError(log, "no such file or directory")
    from proxgate import ros2_bag

    if ros2_bag.is_ros2_bag(log):
        return _ros2_summary(log, ros2_bag.read_ros2_bag(log))
    if is_mcap(log):
        inputs = read_mcap(log, bus=args.bus)
    else:
        inputs = ReplayInputs(str(log), read_can_log(log))
    cfg, cfg_name = _load_cfg(args, inputs if is_mcap(log) else None)
    if is_mcap(log) and inputs.metadata.get("robot") not in (None, "", cfg.robot):
        print(f"proxgate replay: note: the recording is of robot "
              f"{inputs.metadata['robot']!r}, the config of {cfg.robot!r}", file=sys.stderr)
    frames = sorted(inputs.frames, key=lambda m: m.timestamp)
    if not frames:
        raise ReplayError(log, "no CAN frames in the log")
    reference = read_commands(args.compare) if args.compare else inputs.reference
    ref_name = args.compare or (f"{log} (recorded)" if reference else None)
    ticks = ([float(c["t_pub"]) for c in reference] if reference
             else rate_ticks(frames, cfg.controller.rate_hz))
    if args.joint_state:
        states = read_joint_states(args.joint_state)
    elif args.q:
        states = fixed_pose_states(parse_q(args.q), ticks)
    elif inputs.joint_states:
        states = inputs.joint_states
    else:
        raise ReplayError(log, "no state/joints in the log: give --joint-state FILE or --q")
    stored = None
    if getattr(args, "baselines", None):
        from gateway import baselines as bmod

        try:
            stored = {b: (x.cap_baseline_ff, x.ind_baseline_raw)
                      for b, x in bmod.load(Path(args.baselines), cfg.robot).items()}
        except bmod.BaselineFileError as e:
            raise ReplayError(args.baselines, str(e)) from None
        if not stored:
            raise ReplayError(args.baselines, "no such file, or no board in it")
    algorithm = args.algorithm or next(
        (c["algorithm"] for c in reference if c.get("algorithm") in ALGORITHMS), None)

    if args.status_out:
        with open(args.status_out, "wb") as sf:
            result = replay(cfg, frames, states, ticks, algorithm,
                            on_tick=lambda _cmd, st: sf.write(topics.dumps(st) + b"\n"),
                            baselines=stored)
    else:
        result = replay(cfg, frames, states, ticks, algorithm, baselines=stored)
    if args.out:
        Path(args.out).write_bytes(b"".join(topics.dumps(c) + b"\n"
                                            for c in result.commands))
    cmp = compare(result.commands, reference, args.tolerance) if reference else None
    _report(args, log, cfg_name, inputs, result, cmp, ref_name)
    return 0 if cmp is None or cmp.ok else 1


def _report(args: argparse.Namespace, log: Path, cfg_name: str, inputs: ReplayInputs,
            r: ReplayResult, cmp: Comparison | None, ref_name: str | None) -> None:
    s = r.summary()
    modes = ", ".join(f"{m} {n}" for m, n in s["modes"].items())
    dropped = {k: v for k, v in r.gateway["dropped"].items() if v}
    lines = [
        f"replay of {log}: {len(inputs.frames)} CAN frames, {r.joint_states} joint states, "
        f"config {cfg_name}, algorithm {r.algorithm}",
        f"  {s['ticks']} ticks from {s['t_first']} to {s['t_last']} s: {modes}",
        "  nearest obstacle while running: " + (
            f"{r.nearest_mm:.1f} mm (board {r.nearest_board})" if r.nearest_mm is not None
            else "none in range"),
        f"  gateway: decoded {r.gateway['decoded']}, dropped {dropped or 'none'}",
    ]
    if r.controller_malformed:
        lines.append(f"  controller: malformed inputs {r.controller_malformed}")
    if args.out:
        lines.append(f"  commands written to {args.out}")
    if args.status_out:
        lines.append(f"  controller status written to {args.status_out}")
    if cmp is not None:
        verdict = "MATCH" if cmp.ok else "DIFFER"
        lines.append(
            f"compare with {ref_name}: {cmp.replayed} replayed, {cmp.recorded} recorded, "
            f"max |qd difference| {cmp.max_abs_qd_diff:.3g} rad/s (tolerance "
            f"{cmp.tolerance:g}), mode mismatches {cmp.mode_mismatches}, reason mismatches "
            f"{cmp.reason_mismatches}: {verdict}")
        if cmp.first_divergence is not None:
            d = cmp.first_divergence
            lines.append(f"  first divergence: tick {d['tick']} at t={d['t']}: {d['what']}")
            for k in ("replayed", "recorded"):
                if k in d:
                    lines.append(f"    {k}: {json.dumps(d[k])}")
    else:
        lines.append("no recorded commands to compare with (give --compare FILE)")
    print("\n".join(lines), flush=True)
    if args.json:
        out = {"log": str(log), "config": cfg_name, **s,
               "compare": cmp.as_json() if cmp is not None else None,
               "reference_skipped": inputs.reference_skipped}
        print(json.dumps(out, separators=(",", ":")), flush=True)
