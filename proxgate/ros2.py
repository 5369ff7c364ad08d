"""``proxgate ros2``: proxgate's zenoh topics republished as ROS 2 topics, in rmw_zenoh's format.

A separate bridge process (docs/ros2.md says why): it subscribes to ``proxgate/<robot>/**``
at the robot's router, as a client like every proxgate process, and publishes what
``ros2 topic echo`` (rmw_zenoh_cpp, Jazzy and later) reads:

- data on ``<domain>/<topic without leading '/'>/<pkg>::msg::dds_::<Type>_/RIHS01_<hex>``,
  CDR little-endian (rosbags' serializer, 4-byte encapsulation header ``00 01 00 00``);
- each sample with rmw_zenoh's attachment: sequence number (int64 LE), source timestamp
  (int64 LE, ns), the GID's length (16, one byte) and the 16-byte GID;
- liveliness tokens for the node (``NN``) and each publisher (``MP``) under ``@ros2_lv`` so
  ``ros2 node list`` / ``ros2 topic list`` see them; every ``/`` of a name becomes ``%``.

The core (``Translator``, the key and token builders) takes data and returns data; the
shell (``Bridge``) only moves bytes between zenoh and the core.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import queue
import struct
import sys
import time
from dataclasses import dataclass
from typing import Any

from common import topics
from common.config import Config, Ros2Config

# rosbags' type store of the distribution whose message definitions (and so RIHS01 hashes)
# we publish; Jazzy is the first with rmw_zenoh binaries.
DISTRO = "ROS2_JAZZY"
UR_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
             "wrist_2_joint", "wrist_3_joint")
# Range has no capacitive radiation type; ULTRASOUND (0) is its first, docs/ros2.md says so
RADIATION_TYPE = 0
FIELD_OF_VIEW_RAD = math.pi / 2  # the boards' detection cone: half-angle 45 deg (docs/topics.md)
ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16

RANGE = "sensor_msgs/msg/Range"
JOINT_STATE = "sensor_msgs/msg/JointState"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
DIAGNOSTIC_STATUS = "diagnostic_msgs/msg/DiagnosticStatus"
FLOAT64_ARRAY = "std_msgs/msg/Float64MultiArray"
FLOAT64 = "std_msgs/msg/Float64"

# diagnostic_msgs/msg/DiagnosticStatus levels
OK, WARN, ERROR, STALE = 0, 1, 2, 3
STALE_AFTER_S = 3.0  # a source silent this long is reported STALE
DIAGNOSTICS_PERIOD_S = 1.0
NICE = 10  # the bridge's CPU priority below the safety processes


# ---------------------------------------------------------------------------
# rmw_zenoh's names (rmw_zenoh_cpp/src/detail/liveliness_utils.cpp, type_support_common.cpp)


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/Range`` -> ``sensor_msgs::msg::dds_::Range_``."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def fq_name(namespace: str, topic: str) -> str:
    """The fully qualified ROS name of ``topic`` (relative names go under ``namespace``)."""
    if topic.startswith("/"):
        return topic
    return ("" if namespace == "/" else namespace) + "/" + topic


def topic_keyexpr(domain_id: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The data key: ``<domain>/<topic stripped of '/' at both ends>/<dds type>/<hash>``."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


def mangle(name: str) -> str:
    """Names inside liveliness tokens: every ``/`` becomes ``%`` (``/`` itself is ``%``)."""
    return name.replace("/", "%")


@dataclass(frozen=True)
class Qos:
    """The QoS policies rmw_zenoh writes into a publisher's token (rmw enum values)."""

    reliability: int = 1  # RELIABLE; 2 BEST_EFFORT
    durability: int = 2  # VOLATILE; 1 TRANSIENT_LOCAL
    history: int = 1  # KEEP_LAST; 2 KEEP_ALL
    depth: int = 10


# rmw_zenoh_cpp's defaults (qos.cpp, Jazzy and later; before late 2024 its default durability
# was TRANSIENT_LOCAL): fields equal to them are left empty in a token
ZENOH_DEFAULT_QOS = Qos(reliability=1, durability=2, history=1, depth=42)


def qos_keyexpr(q: Qos, default: Qos = ZENOH_DEFAULT_QOS) -> str:
    """``reliability:durability:history,depth:deadline_s,deadline_ns:lifespan_s,lifespan_ns:
    liveliness,lease_s,lease_ns``; deadline, lifespan and liveliness are rmw_zenoh's
    defaults here (infinite, automatic), so empty."""
    def f(a: int, b: int) -> str:
        return "" if a == b else str(a)
    return (f"{f(q.reliability, default.reliability)}:{f(q.durability, default.durability)}:"
            f"{f(q.history, default.history)},{f(q.depth, default.depth)}:,:,:,,")


def node_token(domain_id: int, zid: str, node_id: int, namespace: str, node: str,
               enclave: str = "/") -> str:
    return (f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{node_id}/NN/{mangle(enclave)}/"
            f"{mangle(namespace)}/{mangle(node)}")


def publisher_token(domain_id: int, zid: str, node_id: int, entity_id: int, namespace: str,
                    node: str, topic: str, ros_type: str, type_hash: str, qos: Qos,
                    enclave: str = "/") -> str:
    return (f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{entity_id}/MP/{mangle(enclave)}/"
            f"{mangle(namespace)}/{mangle(node)}/{mangle(topic)}/{dds_type_name(ros_type)}/"
            f"{type_hash}/{qos_keyexpr(qos)}")


def gid_of(token: str) -> bytes:
    """A publisher's 16-byte GID: a hash of its liveliness token (unique per entity, as
    rmw_zenoh's, which hashes the token with XXH3-128)."""
    return hashlib.blake2b(token.encode(), digest_size=GID_SIZE).digest()


def attachment(seq: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's per-sample attachment (zenoh-ext serialization of int64, int64 and a
    16-byte array: its length as a one-byte VLE, then the bytes)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, got {len(gid)}")
    return struct.pack("<qqB", seq, source_timestamp_ns, GID_SIZE) + gid


def typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(getattr(Stores, DISTRO))


# ---------------------------------------------------------------------------
# The core: proxgate payloads -> ROS 2 messages


@dataclass(frozen=True)
class Output:
    """One ROS 2 publisher of the bridge."""

    topic: str  # fully qualified
    ros_type: str
    group: str  # the ``ros2.topics`` entry that enables it


def outputs(cfg: Config) -> list[Output]:
    """Every publisher the config asks for, in a fixed order (entity ids follow it)."""
    ns, on = cfg.ros2.namespace, set(cfg.ros2.topics)
    out = []
    if "range" in on:
        out += [Output(fq_name(ns, f"proximity/{b.name}"), RANGE, "range") for b in cfg.boards]
    for group, topic, ros_type in (
            ("joint_states", "joint_states", JOINT_STATE),
            ("joint_velocity_cmd", "joint_velocity_cmd", FLOAT64_ARRAY),
            ("controller_state", "controller/state", DIAGNOSTIC_STATUS),
            ("speed_scaling", "speed_scaling_factor", FLOAT64),
            ("diagnostics", "/diagnostics", DIAGNOSTIC_ARRAY)):
        if group in on:
            out.append(Output(fq_name(ns, topic), ros_type, group))
    return out


def _stamp(ts: Any, t: float) -> Any:
    sec = math.floor(t)
    return ts.types["builtin_interfaces/msg/Time"](
        sec=int(sec), nanosec=min(int(round((t - sec) * 1e9)), 999_999_999))


def _header(ts: Any, t: float, frame_id: str) -> Any:
    return ts.types["std_msgs/msg/Header"](stamp=_stamp(ts, t), frame_id=frame_id)


def _num(x: Any) -> float | None:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        return None
    return float(x)


def _kv(ts: Any, pairs: dict[str, Any]) -> list[Any]:
    kv = ts.types["diagnostic_msgs/msg/KeyValue"]
    return [kv(key=k, value="" if v is None else (f"{v:.6g}" if isinstance(v, float) else
                                                  str(v))) for k, v in pairs.items()]


BOARD_LEVEL = {"ok": OK, "unknown": STALE, "stale": STALE, "lost": ERROR, "fault": ERROR}


class Translator:
    """proxgate payloads (already parsed JSON) in, ``(topic, ros_type, message)`` out.

    Malformed payloads are counted per key in ``malformed`` and dropped.
    """

    def __init__(self, cfg: Config, ts: Any | None = None) -> None:
        self.cfg = cfg
        self.ts = ts if ts is not None else typestore()
        self.by_group: dict[str, list[Output]] = {}
        for o in outputs(cfg):
            self.by_group.setdefault(o.group, []).append(o)
        self.board_topic = {b.id: fq_name(cfg.ros2.namespace, f"proximity/{b.name}")
                            for b in cfg.boards}
        self.board_name = {b.id: b.name for b in cfg.boards}
        self.max_range_m = cfg.sensors.max_range_mm / 1000.0
        self.malformed: dict[str, int] = {}
        # latest state per diagnostics source: (received at, payload)
        self.health: dict[int, tuple[float, dict[str, Any]]] = {}
        self.proximity: dict[int, dict[str, Any]] = {}
        self.gateway: tuple[float, dict[str, Any]] | None = None
        self.controller: tuple[float, dict[str, Any]] | None = None

    def _bad(self, key: str) -> list[tuple[str, str, Any]]:
        self.malformed[key] = self.malformed.get(key, 0) + 1
        return []

    def on(self, suffix: str, msg: dict[str, Any], now: float) -> list[tuple[str, str, Any]]:
        """A proxgate message on ``proxgate/<robot>/<suffix>`` -> ROS 2 messages."""
        try:
            head, _, tail = suffix.partition("/")
            if head == "proximity":
                return self._proximity(int(tail), msg)
            if head == "health":
                self.health[int(tail)] = (now, msg)
                return []
            if suffix == "gateway/stats":
                self.gateway = (now, msg)
                return []
            if suffix == "state/joints":
                return self._joints(msg)
            if suffix == "cmd/joint_velocity":
                return self._command(msg)
            if suffix == "controller/status":
                self.controller = (now, msg)
                return self._controller(msg)
        except (ValueError, TypeError, KeyError, topics.PayloadError):
            return self._bad(suffix)
        return []

    def _proximity(self, board: int, msg: dict[str, Any]) -> list[tuple[str, str, Any]]:
        if board not in self.board_topic:
            raise KeyError(board)
        self.proximity[board] = msg
        if "range" not in self.by_group:
            return []
        t = _num(msg.get("t_rx")) or _num(msg["t_pub"])
        if t is None:
            raise ValueError("t_rx")
        d = msg.get("distance_mm")
        if msg.get("health") != "ok":
            r = math.nan  # REP 117: an invalid reading
        elif d is None:
            r = math.inf  # REP 117: nothing detected within range
        elif _num(d) is None:
            raise ValueError("distance_mm")
        else:
            r = float(d) / 1000.0
        ts = self.ts
        m = ts.types[RANGE](
            header=_header(ts, t, self.board_name[board]),
            radiation_type=RADIATION_TYPE,
            field_of_view=FIELD_OF_VIEW_RAD, min_range=0.0, max_range=self.max_range_m,
            range=r, variance=0.0)
        return [(self.board_topic[board], RANGE, m)]

    def _joints(self, msg: dict[str, Any]) -> list[tuple[str, str, Any]]:
        if "joint_states" not in self.by_group:
            return []
        import numpy as np

        q = topics.finite_vector(msg, "q", 6)
        qd = topics.finite_vector(msg, "qd", 6)
        tau = topics.finite_vector(msg, "tau", 6) if "tau" in msg else []
        t = _num(msg.get("t_meas"))
        if t is None:
            raise ValueError("t_meas")
        ts = self.ts
        m = ts.types[JOINT_STATE](
            header=_header(ts, t, ""), name=list(UR_JOINTS),
            position=np.array(q, dtype=np.float64), velocity=np.array(qd, dtype=np.float64),
            effort=np.array(tau, dtype=np.float64))
        return [(self.by_group["joint_states"][0].topic, JOINT_STATE, m)]

    def _command(self, msg: dict[str, Any]) -> list[tuple[str, str, Any]]:
        if "joint_velocity_cmd" not in self.by_group:
            return []
        import numpy as np

        qd = topics.finite_vector(msg, "qd", 6)
        ts = self.ts
        layout = ts.types["std_msgs/msg/MultiArrayLayout"](
            dim=[ts.types["std_msgs/msg/MultiArrayDimension"](label="joint", size=6,
                                                              stride=6)],
            data_offset=0)
        m = ts.types[FLOAT64_ARRAY](layout=layout, data=np.array(qd, dtype=np.float64))
        return [(self.by_group["joint_velocity_cmd"][0].topic, FLOAT64_ARRAY, m)]

    def controller_status(self, msg: dict[str, Any], stale: bool = False) -> Any:
        """The controller's state as a ``DiagnosticStatus`` (tank energy, K, D, active
        constraints, ...: docs/ros2.md lists the keys)."""
        mode = msg.get("mode")
        if not isinstance(mode, str):
            raise ValueError("mode")
        level = STALE if stale else (OK if mode == "run" else WARN)
        active = msg.get("qp_active") or []
        values = {
            "mode": mode, "reason": msg.get("reason", ""),
            "algorithm": msg.get("algorithm", ""),
            "tank_energy_j": _num(msg.get("tank_energy_j")),
            "stiffness_n_m": _num(msg.get("stiffness_n_m")),
            "damping_ns_m": _num(msg.get("damping_ns_m")),
            "mass_kg": _num(msg.get("mass_kg")),
            "alpha": _num(msg.get("alpha")),
            "passive": msg.get("passive"),
            "qp_status": msg.get("qp_status", ""),
            "qp_active": ",".join(str(a) for a in active) if isinstance(active, list) else "",
            "nearest_mm": _num(msg.get("nearest_mm")),
            "nearest_material": msg.get("nearest_material", ""),
            "nearest_board": msg.get("nearest_board"),
            "v_allowed_m_s": _num(msg.get("v_allowed_m_s")),
        }
        return self.ts.types[DIAGNOSTIC_STATUS](
            level=level, name="proxgate: controller",
            message=mode if not msg.get("reason") else f"{mode}: {msg['reason']}",
            hardware_id=self.cfg.robot, values=_kv(self.ts, values))

    def speed_scaling(self, msg: dict[str, Any]) -> float:
        """0 unless the controller runs; in run, the speed limit of eqs. 16-17 in force over
        the trajectory's TCP speed (1 when none is in force)."""
        if msg.get("mode") != "run":
            return 0.0
        v = _num(msg.get("v_allowed_m_s"))
        if v is None:
            return 1.0
        return max(0.0, min(1.0, v / self.cfg.trajectory.max_tcp_speed_m_s))

    def _controller(self, msg: dict[str, Any]) -> list[tuple[str, str, Any]]:
        out = []
        if "controller_state" in self.by_group:
            out.append((self.by_group["controller_state"][0].topic, DIAGNOSTIC_STATUS,
                        self.controller_status(msg)))
        if "speed_scaling" in self.by_group:
            out.append((self.by_group["speed_scaling"][0].topic, FLOAT64,
                        self.ts.types[FLOAT64](data=self.speed_scaling(msg))))
        return out

    def diagnostics(self, now: float) -> list[tuple[str, str, Any]]:
        """``/diagnostics``: one status per board, the gateway and the controller."""
        if "diagnostics" not in self.by_group:
            return []
        ts = self.ts
        status = ts.types[DIAGNOSTIC_STATUS]
        out = []
        for b in self.cfg.boards:
            got = self.health.get(b.id)
            name = f"proxgate: board {b.id} ({b.name})"
            prox = self.proximity.get(b.id, {})
            if got is None:
                out.append(status(level=STALE, name=name, message="no health message yet",
                                  hardware_id=f"board{b.id}", values=[]))
                continue
            t_rx, h = got
            state = h.get("state")
            level = BOARD_LEVEL.get(state, ERROR) if isinstance(state, str) else ERROR
            if now - t_rx > STALE_AFTER_S:
                level = STALE
            out.append(status(
                level=level, name=name,
                message=str(state) + (f": {h['reason']}" if h.get("reason") else ""),
                hardware_id=f"board{b.id}",
                values=_kv(ts, {
                    "link": b.link, "material": prox.get("material", ""),
                    "distance_mm": _num(prox.get("distance_mm")),
                    "board_state": h.get("board_state"), "fw_version": h.get("fw_version"),
                    "temperature_c": _num(h.get("temperature_c")),
                    "board_errors": h.get("board_errors"), "reboots": h.get("reboots"),
                    "bad_frames": h.get("bad_frames")})))
        if self.gateway is None or now - self.gateway[0] > STALE_AFTER_S:
            out.append(status(level=STALE, name="proxgate: gateway",
                              message="no gateway/stats for 3 s", hardware_id=self.cfg.robot,
                              values=[]))
        else:
            g = self.gateway[1]
            dropped = g.get("dropped") or {}
            n_drop = sum(v for v in dropped.values() if isinstance(v, int)) \
                if isinstance(dropped, dict) else 0
            out.append(status(
                level=OK if n_drop == 0 else WARN, name="proxgate: gateway",
                message="ok" if n_drop == 0 else f"{n_drop} frames dropped since start",
                hardware_id=self.cfg.robot,
                values=_kv(ts, {"uptime_s": _num(g.get("uptime_s")),
                                "frames_total": g.get("frames_total"),
                                "dropped": n_drop, "kernel_drops": g.get("kernel_drops")})))
        if self.controller is None:
            out.append(status(level=STALE, name="proxgate: controller",
                              message="no controller/status yet", hardware_id=self.cfg.robot,
                              values=[]))
        else:
            try:
                out.append(self.controller_status(
                    self.controller[1], stale=now - self.controller[0] > STALE_AFTER_S))
            except ValueError:
                self._bad("controller/status")
        arr = ts.types[DIAGNOSTIC_ARRAY](header=_header(ts, now, ""), status=out)
        return [(self.by_group["diagnostics"][0].topic, DIAGNOSTIC_ARRAY, arr)]


# ---------------------------------------------------------------------------
# The shell


class Bridge:
    """The zenoh side: subscribers feed a bounded queue; ``step`` translates and publishes."""

    def __init__(self, cfg: Config, session: Any) -> None:
        import zenoh

        self.cfg, self.session = cfg, session
        rc: Ros2Config = cfg.ros2
        self.tr = Translator(cfg)
        self.prefix = topics.key(cfg.robot) + "/"
        self.inbox: queue.Queue[tuple[str, bytes, float]] = queue.Queue(maxsize=10_000)
        self.dropped = 0
        zid = str(session.info.zid())
        self._decls: list[Any] = []
        lv = session.liveliness()
        self._decls.append(lv.declare_token(
            node_token(rc.domain_id, zid, 0, rc.namespace, rc.node_name)))
        self.pubs: dict[str, tuple[Any, bytes, list[int]]] = {}
        qos = Qos()
        for eid, o in enumerate(outputs(cfg), start=1):
            h = self.tr.ts.hash_rihs01(o.ros_type)
            tok = publisher_token(rc.domain_id, zid, 0, eid, rc.namespace, rc.node_name,
                                  o.topic, o.ros_type, h, qos)
            pub = session.declare_publisher(
                topic_keyexpr(rc.domain_id, o.topic, o.ros_type, h),
                congestion_control=zenoh.CongestionControl.DROP)
            self._decls.append(lv.declare_token(tok))
            self._decls.append(pub)
            self.pubs[o.topic] = (pub, gid_of(tok), [0])
        self._decls.append(session.declare_subscriber(
            topics.key(cfg.robot, "**"), self._on_sample))
        self._decls.append(lv.declare_token(topics.alive(cfg.robot, "ros2")))
        self.published = 0

    def _on_sample(self, s: Any) -> None:
        try:
            self.inbox.put_nowait((str(s.key_expr), s.payload.to_bytes(), time.time()))
        except queue.Full:
            self.dropped += 1

    def publish(self, items: list[tuple[str, str, Any]]) -> None:
        for topic, ros_type, m in items:
            pub, gid, seq = self.pubs[topic]
            seq[0] += 1
            data = self.tr.ts.serialize_cdr(m, ros_type)
            pub.put(bytes(data), attachment=attachment(seq[0], time.time_ns(), gid))
            self.published += 1

    def step(self, timeout: float) -> None:
        try:
            key, raw, now = self.inbox.get(timeout=timeout)
        except queue.Empty:
            return
        while True:
            if key.startswith(self.prefix):
                suffix = key[len(self.prefix):]
                try:
                    msg = topics.loads(raw)
                except topics.PayloadError:
                    self.tr._bad(suffix)
                else:
                    self.publish(self.tr.on(suffix, msg, now))
            try:
                key, raw, now = self.inbox.get_nowait()
            except queue.Empty:
                return

    def close(self) -> None:
        for d in reversed(self._decls):
            d.undeclare()
        self._decls.clear()


def add_arguments(p: argparse.ArgumentParser) -> None:
    from common.process import add_config_args

    add_config_args(p)
    p.epilog = ("Publishes for ROS 2 nodes using rmw_zenoh_cpp connected to the same router "
                "(docs/ros2.md). Off unless the config's ros2.enabled is true (or --enable).")
    p.add_argument("--enable", action="store_true",
                   help="run even if the config's ros2.enabled is false")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="stop after S seconds (default: until SIGTERM/SIGINT)")


def run(args: argparse.Namespace) -> int:
    from common import sdnotify
    from common.process import StopFlag, load_config

    cfg = load_config(args)
    if not (cfg.ros2.enabled or args.enable):
        print(f"proxgate ros2: ros2.enabled is false in {cfg.path}: not bridging (set it to "
              "true, or give --enable)", file=sys.stderr)
        return 0
    stop = StopFlag().install()
    return serve(cfg, stop, args.duration, sdnotify)


def serve(cfg: Config, stop: Any, duration: float | None = None, notify: Any = None) -> int:
    """Bridge until ``stop`` is set (or ``duration`` seconds)."""
    import os

    from common import bus

    # an observer: let the gateway and controller win the CPU (benchmarks/bench_ros2_bridge.py)
    os.nice(NICE)
    session = bus.open_client_until(cfg.zenoh, stop)
    if session is None:
        return 0
    bridge = Bridge(cfg, session)
    rc = cfg.ros2
    print(f"proxgate ros2: node {fq_name(rc.namespace, rc.node_name)} on ROS_DOMAIN_ID "
          f"{rc.domain_id}: {len(bridge.pubs)} topics", file=sys.stderr, flush=True)
    if notify is not None:
        notify.ready()
    t_end = time.monotonic() + duration if duration else None
    next_diag = time.monotonic()
    try:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            now = time.monotonic()
            if now >= next_diag:
                bridge.publish(bridge.tr.diagnostics(time.time()))
                next_diag = now + DIAGNOSTICS_PERIOD_S
                if notify is not None:
                    notify.watchdog()
            bridge.step(min(0.1, max(0.0, next_diag - time.monotonic())))
    finally:
        bridge.close()
        session.close()
    bad = sum(bridge.tr.malformed.values())
    print(f"proxgate ros2: {bridge.published} messages published, {bad} malformed dropped, "
          f"{bridge.dropped} dropped (queue full)", file=sys.stderr)
    return 0


__all__ = ["Bridge", "Qos", "Translator", "attachment", "dds_type_name", "fq_name", "mangle",
           "node_token", "outputs", "publisher_token", "qos_keyexpr", "serve", "topic_keyexpr"]
