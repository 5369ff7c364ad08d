"""One config schema for the whole system, validated at load.

A config is a YAML file (``configs/default.yaml`` is the default).  ``load()`` merges it
over the defaults of this schema and checks every key: a wrong value raises
``ConfigError`` naming the file, the dotted key and what was expected.  Unknown keys are
errors too, so that a typo never silently falls back to a default.

The result is a tree of frozen dataclasses; components take the parts they need.
"""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

SCHEMA_VERSION = 1
REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = REPO_ROOT / "configs" / "default.yaml"
MATERIALS = ("human", "metal", "plastic")
# The paper's variants, the project's strong reading of plain VAC (docs/controller.md),
# then the peer baselines of controller/baselines.py (issue 10).
PAPER_ALGORITHMS = ("vac", "vac+fuzzy", "vac+qp", "vac+qp+fuzzy", "vac+qp+fuzzy+vlim")
BASELINES = ("stop", "ssm", "neo")
FULL_METHOD = "vac+qp+fuzzy+vlim"  # the paper's full method
# The paper's full method with issue 11's additions (obstacle memory, whole-link rows,
# stopping distance, stuck detection and escape): docs/controller.md, "Beyond the paper".
MEMORY_METHOD = FULL_METHOD + "+mem"
ALGORITHMS = PAPER_ALGORITHMS + (MEMORY_METHOD, "vac-k0", "vac-k0+fuzzy") + BASELINES


class ConfigError(ValueError):
    """A config value is wrong: ``file: key: expected ..., got ...``."""

    def __init__(self, file: str | Path, key: str, expected: str, got: Any = None):
        self.file = str(file)
        self.key = key
        self.expected = expected
        self.got = got
        super().__init__(f"{self.file}: {key}: expected {expected}, got {got!r}")


# ---------------------------------------------------------------------------
# Schema dataclasses


@dataclass(frozen=True)
class CanConfig:
    interface: str = "socketcan"
    channel: str = "vcan0"
    bitrate: int = 1_000_000
    receive_buffer_bytes: int = 4 * 1024 * 1024


@dataclass(frozen=True)
class TlsConfig:
    root_ca_certificate: str | None = None
    connect_certificate: str | None = None
    connect_private_key: str | None = None
    listen_certificate: str | None = None
    listen_private_key: str | None = None
    enable_mtls: bool = False


@dataclass(frozen=True)
class AuthConfig:
    """zenoh user-password authentication (transport/auth/usrpwd), used with the ACL.

    ``user`` and ``password_file`` (a file holding the password on its first line) are this
    process's identity; ``dictionary_file`` (``user:password`` lines) is what the router
    accepts.  The environment variables ``PROXGATE_ZENOH_USER`` and
    ``PROXGATE_ZENOH_PASSWORD_FILE`` override the first two (one identity per systemd unit).
    """

    user: str | None = None
    password_file: str | None = None
    dictionary_file: str | None = None


@dataclass(frozen=True)
class ZenohConfig:
    # Every proxgate process of one robot connects here; `proxgate router` listens here.
    router: str = "tcp/127.0.0.1:7447"
    # Extra endpoints the router listens on (multi-host cells), besides `router`.
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    tls: TlsConfig = field(default_factory=TlsConfig)
    access_control: str | None = None  # path of an ACL JSON5 file, loaded by the router
    auth: AuthConfig = field(default_factory=AuthConfig)


@dataclass(frozen=True)
class Calibration:
    """Per-board calibration of the capacitive and inductive channels.

    Capacitance C(d) = baseline + amplitude[material] * exp(-d / decay_mm)  [fF, mm].
    Inductance shift is relative to ``ind_baseline`` (raw counts of the 28-bit word).
    """

    cap_baseline_ff: float = 0.0  # 0 = learn at start-up with nothing near
    cap_amplitude_ff: dict[str, float] = field(
        default_factory=lambda: {"human": 420.0, "metal": 900.0, "plastic": 40.0}
    )
    cap_decay_mm: float = 45.0
    ind_baseline: float = 0.0  # 0 = learn at start-up


@dataclass(frozen=True)
class BoardConfig:
    id: int
    name: str
    link: str
    position: tuple[float, float, float]
    normal: tuple[float, float, float]
    calibration: Calibration = field(default_factory=Calibration)


@dataclass(frozen=True)
class SensorsConfig:
    rate_hz: float = 100.0
    heartbeat_hz: float = 2.0
    max_range_mm: float = 200.0
    stale_periods: int = 3
    heartbeat_timeout_s: float = 1.5
    fault_bad_frames: int = 5  # bad frames within fault_window_s that put a board in fault
    fault_window_s: float = 1.0


@dataclass(frozen=True)
class GatewayConfig:
    """The gateway's own settings (docs/gateway.md)."""

    # where the stored baselines live (baselines.json); "" = $STATE_DIRECTORY (systemd's
    # StateDirectory=), else /var/lib/proxgate
    state_dir: str = ""
    # a stored baseline the readings at start-up disagree with by more than this is not
    # used (health fault, reason baseline) until an operator re-baselines
    baseline_tolerance_ff: float = 4.0
    baseline_tolerance_ppm: float = 250.0
    # AUTOSAR E2E Profile 1 MaxDeltaCounterInit: counter jumps accepted after a good frame
    # (2: up to 2 lost frames; the check allows one more per frame received since)
    e2e_max_delta_counter_init: int = 2


@dataclass(frozen=True)
class TrajectoryConfig:
    waypoints: tuple[tuple[float, ...], ...] = (
        (0.0, -1.9, 1.9, -1.571, -1.571, 0.0),
        (1.2, -1.9, 1.9, -1.571, -1.571, 0.0),
    )
    max_tcp_speed_m_s: float = 0.3
    dwell_s: float = 0.0
    # Task interface (docs/tasks.md): "config" follows the waypoints above at start,
    # "goals" holds the pose until a task/goal arrives; goals may pre-empt either way.
    source: str = "config"
    goal_tolerance_rad: float = 0.01
    stuck_timeout_s: float = 5.0
    reference_timeout_s: float = 0.1


@dataclass(frozen=True)
class ControllerConfig:
    rate_hz: float = 125.0
    algorithm: str = "vac+qp+fuzzy+vlim"
    mass_kg: float = 10.0
    stiffness_n_m: float = 1000.0
    damping_ns_m: float = 200.0
    desired_distance_mm: float = 100.0
    detection_limit_mm: float = 200.0
    tank_min_j: float = 0.1
    tank_max_j: float = 2.0
    tank_initial_j: float = 1.0
    max_acceleration_m_s2: float = 5.0
    max_joint_acceleration_rad_s2: float = 8.0
    mu: float = 0.01
    tcp_frame: str = "tool0"
    joint_state_max_age_ticks: int = 2
    # issue 11's additions to the full method (obstacle memory, whole-link rows, stopping
    # distance, escape): opt-in until an obstacle that vanishes unseen is cleared
    # (docs/controller.md, "Obstacle memory")
    obstacle_memory: bool = False


@dataclass(frozen=True)
class RobotConfig:
    backend: str = "pybullet"  # pybullet | ur-cb2 | ur-rtde
    host: str = "127.0.0.1"
    port: int = 30003
    command_timeout_ticks: int = 3
    physics_hz: float = 1000.0


ROS2_TOPICS = ("range", "joint_states", "joint_velocity_cmd", "controller_state",
               "diagnostics", "speed_scaling")


@dataclass(frozen=True)
class Ros2Config:
    """``proxgate ros2``: proxgate's topics republished in rmw_zenoh's format (docs/ros2.md)."""

    enabled: bool = False
    domain_id: int = 0  # ROS_DOMAIN_ID
    namespace: str = "/"
    node_name: str = "proxgate"
    topics: tuple[str, ...] = ROS2_TOPICS


@dataclass(frozen=True)
class Config:
    path: str
    robot: str = "ur10"
    can: CanConfig = field(default_factory=CanConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    boards: tuple[BoardConfig, ...] = ()
    gateway: GatewayConfig = field(default_factory=GatewayConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    robot_iface: RobotConfig = field(default_factory=RobotConfig)
    ros2: Ros2Config = field(default_factory=Ros2Config)

    def board(self, board_id: int) -> BoardConfig:
        for b in self.boards:
            if b.id == board_id:
                return b
        raise KeyError(board_id)

    @property
    def board_ids(self) -> tuple[int, ...]:
        return tuple(b.id for b in self.boards)


# ---------------------------------------------------------------------------
# Validation helpers


class _V:
    """Checks one file's values; every error names the file and the dotted key."""

    def __init__(self, file: str):
        self.file = file

    def err(self, key: str, expected: str, got: Any) -> ConfigError:
        return ConfigError(self.file, key, expected, got)

    def mapping(self, key: str, v: Any, allowed: set[str]) -> dict:
        if v is None:
            return {}
        if not isinstance(v, dict):
            raise self.err(key, "a mapping", v)
        for k in v:
            if k not in allowed:
                where = f"{key}.{k}" if key else str(k)
                raise self.err(where, f"one of the keys {sorted(allowed)}", "unknown key")
        return v

    def num(self, key: str, v: Any, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.err(key, "a finite number", v)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.err(key, f"a number {'>' if lo_open else '>='} {lo}", v)
        if hi is not None and v > hi:
            raise self.err(key, f"a number <= {hi}", v)
        return float(v)

    def int_(self, key: str, v: Any, lo: int | None = None, hi: int | None = None) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(key, "an integer", v)
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise self.err(key, f"an integer in [{lo}, {hi}]", v)
        return v

    def str_(self, key: str, v: Any, choices: tuple[str, ...] | None = None) -> str:
        if not isinstance(v, str) or not v:
            raise self.err(key, "a non-empty string", v)
        if choices is not None and v not in choices:
            raise self.err(key, f"one of {list(choices)}", v)
        return v

    def opt_str(self, key: str, v: Any) -> str | None:
        return None if v is None else self.str_(key, v)

    def bool_(self, key: str, v: Any) -> bool:
        if not isinstance(v, bool):
            raise self.err(key, "true or false", v)
        return v

    def vec(self, key: str, v: Any, n: int) -> tuple[float, ...]:
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise self.err(key, f"a list of {n} numbers", v)
        return tuple(self.num(f"{key}[{i}]", x) for i, x in enumerate(v))

    def endpoint(self, key: str, v: Any) -> str:
        s = self.str_(key, v)
        proto, _, rest = s.partition("/")
        if proto not in ("tcp", "tls", "udp", "quic", "unixsock-stream") or not rest:
            raise self.err(key, "a zenoh endpoint such as tcp/127.0.0.1:7447", v)
        if proto != "unixsock-stream":
            host, _, port = rest.split("?")[0].split("#")[0].rpartition(":")
            if not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise self.err(key, f"a {proto} endpoint HOST:PORT with PORT in [1, 65535], "
                               f"such as {proto}/127.0.0.1:7447", v)
        return s


def check_endpoint(where: str, key: str, v: Any) -> str:
    """A zenoh endpoint given outside a config file (``--listen``), checked as in one."""
    return _V(where).endpoint(key, v)


def _dc_kwargs(v: _V, key: str, raw: Any, cls: type, checks: dict[str, Any]) -> dict:
    """Validate a flat mapping against ``checks`` (name -> callable(key, value))."""
    m = v.mapping(key, raw, set(checks))
    return {k: checks[k](f"{key}.{k}", m[k]) for k in m}


def _parse_calibration(v: _V, key: str, raw: Any) -> Calibration:
    def amps(k: str, a: Any) -> dict[str, float]:
        m = v.mapping(k, a, set(MATERIALS))
        out = dict(Calibration().cap_amplitude_ff)
        out.update({mat: v.num(f"{k}.{mat}", x, 0.0, lo_open=True) for mat, x in m.items()})
        return out

    kw = _dc_kwargs(v, key, raw, Calibration, {
        "cap_baseline_ff": lambda k, x: v.num(k, x, 0.0),
        "cap_amplitude_ff": amps,
        "cap_decay_mm": lambda k, x: v.num(k, x, 0.0, lo_open=True),
        "ind_baseline": lambda k, x: v.num(k, x, 0.0),
    })
    return Calibration(**kw)


def _parse_board(v: _V, key: str, raw: Any) -> BoardConfig:
    m = v.mapping(key, raw, {"id", "name", "link", "position", "normal", "calibration"})
    for req in ("id", "link", "position", "normal"):
        if req not in m:
            raise v.err(f"{key}.{req}", "a value (required)", None)
    bid = v.int_(f"{key}.id", m["id"], 1, 15)
    normal = v.vec(f"{key}.normal", m["normal"], 3)
    n = math.sqrt(sum(x * x for x in normal))
    if n < 1e-9:
        raise v.err(f"{key}.normal", "a non-zero vector", m["normal"])
    return BoardConfig(
        id=bid,
        name=v.str_(f"{key}.name", m.get("name", f"board{bid}")),
        link=v.str_(f"{key}.link", m["link"]),
        position=v.vec(f"{key}.position", m["position"], 3),
        normal=tuple(x / n for x in normal),
        calibration=_parse_calibration(v, f"{key}.calibration", m.get("calibration")),
    )


def _parse_trajectory(v: _V, key: str, raw: Any) -> TrajectoryConfig:
    def wps(k: str, x: Any) -> tuple[tuple[float, ...], ...]:
        if not isinstance(x, list) or len(x) < 2:
            raise v.err(k, "a list of at least 2 joint waypoints", x)
        return tuple(v.vec(f"{k}[{i}]", w, 6) for i, w in enumerate(x))

    return TrajectoryConfig(**_dc_kwargs(v, key, raw, TrajectoryConfig, {
        "waypoints": wps,
        "max_tcp_speed_m_s": lambda k, x: v.num(k, x, 0.0, 2.0, lo_open=True),
        "dwell_s": lambda k, x: v.num(k, x, 0.0),
        "source": lambda k, x: v.str_(k, x, ("config", "goals")),
        "goal_tolerance_rad": lambda k, x: v.num(k, x, 0.0, 0.5, lo_open=True),
        "stuck_timeout_s": lambda k, x: v.num(k, x, 0.0, 600.0, lo_open=True),
        "reference_timeout_s": lambda k, x: v.num(k, x, 0.0, 1.0, lo_open=True),
    }))


def _parse(file: str, data: Any) -> Config:
    v = _V(file)
    top = v.mapping("", data, {
        "schema", "robot", "can", "zenoh", "sensors", "boards", "controller", "trajectory",
        "robot_iface", "gateway", "ros2",
    })
    if "schema" in top and top["schema"] != SCHEMA_VERSION:
        raise v.err("schema", f"schema version {SCHEMA_VERSION}", top["schema"])
    pos = lambda k, x: v.num(k, x, 0.0, lo_open=True)  # noqa: E731
    nonneg = lambda k, x: v.num(k, x, 0.0)  # noqa: E731
    can_kw = _dc_kwargs(v, "can", top.get("can"), CanConfig, {
        "interface": lambda k, x: v.str_(k, x, can_interfaces()),
        "channel": lambda k, x: v.str_(k, x),
        "bitrate": lambda k, x: v.int_(k, x, 10_000, 8_000_000),
        "receive_buffer_bytes": lambda k, x: v.int_(k, x, 4096, 1 << 30),
    })
    tls_kw = _dc_kwargs(v, "zenoh.tls", (top.get("zenoh") or {}).get("tls"), TlsConfig, {
        "root_ca_certificate": v.opt_str,
        "connect_certificate": v.opt_str,
        "connect_private_key": v.opt_str,
        "listen_certificate": v.opt_str,
        "listen_private_key": v.opt_str,
        "enable_mtls": v.bool_,
    })
    auth_kw = _dc_kwargs(v, "zenoh.auth", (top.get("zenoh") or {}).get("auth"), AuthConfig, {
        "user": v.opt_str,
        "password_file": v.opt_str,
        "dictionary_file": v.opt_str,
    })
    if bool(auth_kw.get("user")) != bool(auth_kw.get("password_file")):
        missing = "password_file" if auth_kw.get("user") else "user"
        raise v.err(f"zenoh.auth.{missing}",
                    "a value: user and password_file are given together", None)
    zraw = dict(v.mapping("zenoh", top.get("zenoh"), {
        "router", "listen", "multicast_scouting", "tls", "access_control", "auth"}))
    zraw.pop("tls", None)
    zraw.pop("auth", None)
    z_kw = _dc_kwargs(v, "zenoh", zraw, ZenohConfig, {
        "router": v.endpoint,
        "listen": lambda k, x: tuple(v.endpoint(f"{k}[{i}]", e) for i, e in enumerate(
            x if isinstance(x, list) else [x])),
        "multicast_scouting": v.bool_,
        "access_control": v.opt_str,
    })
    s_kw = _dc_kwargs(v, "sensors", top.get("sensors"), SensorsConfig, {
        "rate_hz": lambda k, x: v.num(k, x, 1.0, 1000.0),
        "heartbeat_hz": lambda k, x: v.num(k, x, 0.1, 100.0),
        "max_range_mm": pos,
        "stale_periods": lambda k, x: v.int_(k, x, 1, 100),
        "heartbeat_timeout_s": pos,
        "fault_bad_frames": lambda k, x: v.int_(k, x, 1, 10_000),
        "fault_window_s": pos,
    })
    sensors = SensorsConfig(**s_kw)
    if sensors.heartbeat_timeout_s <= 1.0 / sensors.heartbeat_hz:
        raise v.err("sensors.heartbeat_timeout_s",
                    f"a timeout longer than the heartbeat period {1.0 / sensors.heartbeat_hz} s",
                    sensors.heartbeat_timeout_s)
    g_kw = _dc_kwargs(v, "gateway", top.get("gateway"), GatewayConfig, {
        "state_dir": lambda k, x: "" if x in (None, "") else v.str_(k, x),
        "baseline_tolerance_ff": pos,
        "baseline_tolerance_ppm": pos,
        "e2e_max_delta_counter_init": lambda k, x: v.int_(k, x, 1, 14),
    })
    c_kw = _dc_kwargs(v, "controller", top.get("controller"), ControllerConfig, {
        "rate_hz": lambda k, x: v.num(k, x, 10.0, 500.0),
        "algorithm": lambda k, x: v.str_(k, x, ALGORITHMS),
        "obstacle_memory": v.bool_,
        "mass_kg": pos, "stiffness_n_m": pos, "damping_ns_m": pos,
        "desired_distance_mm": pos, "detection_limit_mm": pos,
        "tank_min_j": pos, "tank_max_j": pos, "tank_initial_j": pos,
        "max_acceleration_m_s2": pos, "max_joint_acceleration_rad_s2": pos,
        "mu": nonneg,
        "tcp_frame": lambda k, x: v.str_(k, x),
        "joint_state_max_age_ticks": lambda k, x: v.int_(k, x, 1, 100),
    })
    ctrl = ControllerConfig(**c_kw)
    if not ctrl.tank_min_j < ctrl.tank_initial_j <= ctrl.tank_max_j:
        raise v.err("controller.tank_initial_j",
                    f"a value in ({ctrl.tank_min_j}, {ctrl.tank_max_j}]", ctrl.tank_initial_j)
    if ctrl.desired_distance_mm >= ctrl.detection_limit_mm:
        raise v.err("controller.desired_distance_mm",
                    f"less than detection_limit_mm {ctrl.detection_limit_mm}",
                    ctrl.desired_distance_mm)
    r_kw = _dc_kwargs(v, "robot_iface", top.get("robot_iface"), RobotConfig, {
        "backend": lambda k, x: v.str_(k, x, ("pybullet", "ur-cb2", "ur-rtde")),
        "host": lambda k, x: v.str_(k, x),
        "port": lambda k, x: v.int_(k, x, 0, 65535),
        "command_timeout_ticks": lambda k, x: v.int_(k, x, 1, 100),
        "physics_hz": lambda k, x: v.num(k, x, 100.0, 10_000.0),
    })
    ros2_kw = _dc_kwargs(v, "ros2", top.get("ros2"), Ros2Config, {
        "enabled": v.bool_,
        "domain_id": lambda k, x: v.int_(k, x, 0, 232),
        "namespace": lambda k, x: _ros_namespace(v, k, x),
        "node_name": lambda k, x: _ros_name(v, k, x),
        "topics": lambda k, x: tuple(v.str_(f"{k}[{i}]", t, ROS2_TOPICS) for i, t in enumerate(
            x if isinstance(x, list) else [x])),
    })
    braw = top.get("boards")
    if braw is None:
        raise v.err("boards", "a list of boards (required)", None)
    if not isinstance(braw, list) or not braw:
        raise v.err("boards", "a non-empty list of boards", braw)
    boards = tuple(_parse_board(v, f"boards[{i}]", b) for i, b in enumerate(braw))
    seen: set[int] = set()
    for i, b in enumerate(boards):
        if b.id in seen:
            raise v.err(f"boards[{i}].id", "an id not used by another board", b.id)
        seen.add(b.id)
    return Config(
        path=file,
        robot=v.str_("robot", top.get("robot", "ur10")),
        can=CanConfig(**can_kw),
        zenoh=ZenohConfig(tls=TlsConfig(**tls_kw), auth=AuthConfig(**auth_kw), **z_kw),
        sensors=sensors,
        boards=boards,
        controller=ctrl,
        trajectory=_parse_trajectory(v, "trajectory", top.get("trajectory")),
        robot_iface=RobotConfig(**r_kw),
        gateway=GatewayConfig(**g_kw),
        ros2=Ros2Config(**ros2_kw),
    )


_ROS_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _ros_name(v: _V, key: str, x: Any) -> str:
    """A ROS 2 node name: letters, digits and ``_``, not starting with a digit."""
    s = v.str_(key, x)
    if not _ROS_TOKEN.fullmatch(s):
        raise v.err(key, "a ROS 2 name (letters, digits, _; not starting with a digit)", x)
    return s


def _ros_namespace(v: _V, key: str, x: Any) -> str:
    """``/`` or ``/a/b``: absolute, no trailing ``/``, each part a ROS 2 name."""
    s = v.str_(key, x)
    if s != "/" and not (s.startswith("/") and all(
            _ROS_TOKEN.fullmatch(p) for p in s[1:].split("/"))):
        raise v.err(key, "a ROS 2 namespace such as / or /cell1", x)
    return s


def load(path: str | Path | None = None, overrides: dict | None = None,
         options: Mapping[str, str] | None = None) -> Config:
    """Load and validate a config file (default ``configs/default.yaml``).

    ``overrides`` is a nested mapping merged over the file's values before validation
    (the CLI uses it for ``--can`` and friends), so overridden values are checked too.
    ``options`` maps the dotted keys that overrides set to the command-line option that
    set them (``{"trajectory.max_tcp_speed_m_s": "--speed"}``): an error in such a value
    names the option, not the file.
    """
    p = Path(path) if path is not None else DEFAULT_CONFIG
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(p, "(file)", "a readable YAML file", str(e)) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(p, "(file)", "valid YAML", str(e)) from None
    if data is None:
        data = {}
    if overrides:
        data = merge(data, overrides)
    try:
        return _parse(str(p), data)
    except ConfigError as e:
        if options and e.key in options:
            raise ConfigError(options[e.key], e.key, e.expected, e.got) from None
        raise


def loads(text: str, name: str = "<string>") -> Config:
    """Validate a config given as YAML text (for tests and tools)."""
    return _parse(name, yaml.safe_load(text) or {})


def merge(base: Any, over: Any) -> Any:
    """Deep-merge mapping ``over`` into a copy of ``base``."""
    if not isinstance(base, dict) or not isinstance(over, dict):
        return copy.deepcopy(over)
    out = copy.deepcopy(base)
    for k, val in over.items():
        out[k] = merge(out.get(k), val) if k in out else copy.deepcopy(val)
    return out


def can_interfaces() -> tuple[str, ...]:
    """The interface names python-can knows here (its own and its plugins')."""
    from can.interfaces import VALID_INTERFACES

    return tuple(sorted(VALID_INTERFACES))


def parse_can_spec(spec: str) -> dict:
    """``socketcan:vcan0`` -> ``{"interface": "socketcan", "channel": "vcan0"}``."""
    iface, sep, chan = spec.partition(":")
    if not sep or not iface or not chan:
        raise ConfigError("--can", "can", "INTERFACE:CHANNEL such as socketcan:vcan0", spec)
    if iface not in can_interfaces():
        raise ConfigError("--can", "can.interface",
                          f"INTERFACE:CHANNEL with INTERFACE one of {list(can_interfaces())}",
                          spec)
    return {"interface": iface, "channel": chan}
