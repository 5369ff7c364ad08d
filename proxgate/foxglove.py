"""``proxgate foxglove``: a live Foxglove WebSocket server (foxglove-sdk) on 127.0.0.1.

Channels: ``/scene`` (``foxglove.SceneUpdate``: the arm's links from the URDF model at the
measured joint positions, pinocchio forward kinematics of controller/kinematics.py, and
each board's detection cone coloured by distance and material), ``/controller`` and
``/joint_states`` (JSON, plottable). Layout: docs/foxglove-layout.json.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from typing import Any

import numpy as np

from common import topics
from common.config import Config

CONTROLLER_FIELDS = ("tank_energy_j", "stiffness_n_m", "stiffness_desired_n_m", "damping_ns_m",
                     "alpha", "nearest_mm", "v_allowed_m_s", "tcp_error_m",
                     "admittance_offset_m", "port_power_w", "dissipated_power_w")
CONTROLLER_SCHEMA = {"type": "object", "properties": {
    **{f: {"type": ["number", "null"]} for f in CONTROLLER_FIELDS},
    "mode": {"type": "string"}, "qd_cmd": {"type": "array", "items": {"type": "number"}}}}
JOINTS_SCHEMA = {"type": "object", "properties": {
    "q": {"type": "array", "items": {"type": "number"}},
    "qd": {"type": "array", "items": {"type": "number"}}}}
CONE_LENGTH_M = 0.2  # sensors.max_range_mm
MATERIAL_RGB = {"human": (1.0, 0.55, 0.0), "metal": (0.3, 0.5, 1.0), "plastic": (0.6, 0.9, 0.3)}


def cone_color(distance_mm: float | None, material: str, health: str,
               max_range_mm: float) -> tuple[float, float, float, float]:
    """Grey: nothing in range; red: board not ok; else the material's hue, more opaque the
    nearer the obstacle."""
    if health != "ok":
        return (1.0, 0.0, 0.0, 0.8)
    if distance_mm is None:
        return (0.6, 0.6, 0.6, 0.15)
    r, g, b = MATERIAL_RGB.get(material, (1.0, 1.0, 0.0))
    near = 1.0 - max(0.0, min(1.0, distance_mm / max_range_mm))
    return (r, g, b, 0.2 + 0.7 * near)


def _quat_z_to(n: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) rotating +z onto unit vector n (the cylinder's axis)."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, n))
    if c < -0.999999:
        return (1.0, 0.0, 0.0, 0.0)
    axis = np.cross(z, n)
    w = 1.0 + c
    q = np.array([axis[0], axis[1], axis[2], w])
    q /= np.linalg.norm(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


class Scene:
    """Joint positions and proximity in, a SceneUpdate out (the pure part)."""

    def __init__(self, cfg: Config) -> None:
        from controller.kinematics import Kinematics

        self.cfg = cfg
        self.kin = Kinematics(cfg)
        self.links = [n for n in self.kin.link_names if n != "world"]

    def update(self, q: list[float], proximity: dict[int, dict[str, Any]], t: float) -> Any:
        from foxglove import messages as m

        self.kin.update(np.asarray(q, dtype=float))
        pts = [self.kin.frame_placement(n).translation for n in self.links]
        stamp = m.Timestamp(sec=int(t), nsec=int((t % 1.0) * 1e9))
        vec = lambda p: m.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))  # noqa: E731
        arm = m.SceneEntity(
            timestamp=stamp, frame_id="world", id="arm",
            spheres=[m.SpherePrimitive(
                pose=m.Pose(position=m.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                            orientation=m.Quaternion(x=0, y=0, z=0, w=1)),
                size=m.Vector3(x=0.12, y=0.12, z=0.12),
                color=m.Color(r=0.7, g=0.7, b=0.75, a=1.0)) for p in pts],
            lines=[m.LinePrimitive(type=m.LinePrimitiveLineType.LineStrip, thickness=0.08,
                                   scale_invariant=False, points=[vec(p) for p in pts],
                                   color=m.Color(r=0.5, g=0.5, b=0.55, a=1.0))])
        cones = []
        pos, nor = self.kin.sensor_positions(), self.kin.sensor_normals()
        max_mm = self.cfg.sensors.max_range_mm
        for i, b in enumerate(self.cfg.boards):
            p = proximity.get(b.id, {})
            d = p.get("distance_mm")
            length = CONE_LENGTH_M if d is None else max(0.005, float(d) / 1000.0)
            n = np.asarray(nor[i], dtype=float)
            c = pos[i] + n * length / 2
            r, g, bl, a = cone_color(d, str(p.get("material", "none")),
                                     str(p.get("health", "unknown")), max_mm)
            qx, qy, qz, qw = _quat_z_to(n / np.linalg.norm(n))
            # a 45 deg half-angle cone: diameter 2 * length at its open end
            cones.append(m.CylinderPrimitive(
                pose=m.Pose(position=m.Vector3(x=float(c[0]), y=float(c[1]), z=float(c[2])),
                            orientation=m.Quaternion(x=qx, y=qy, z=qz, w=qw)),
                size=m.Vector3(x=2 * length, y=2 * length, z=length),
                bottom_scale=0.0, top_scale=1.0, color=m.Color(r=r, g=g, b=bl, a=a)))
        boards = m.SceneEntity(timestamp=stamp, frame_id="world", id="boards",
                               cylinders=cones)
        return m.SceneUpdate(entities=[arm, boards])


def add_arguments(p: argparse.ArgumentParser) -> None:
    from common.process import add_config_args

    add_config_args(p)
    p.add_argument("--port", type=int, default=8765, help="WebSocket port on 127.0.0.1")
    p.add_argument("--rate", type=float, default=20.0, help="scene updates per second")
    p.add_argument("--duration", type=float, default=None)


def run(args: argparse.Namespace) -> int:
    import foxglove
    from foxglove.channels import SceneUpdateChannel

    from common import bus
    from common.process import StopFlag, load_config

    cfg = load_config(args)
    stop = StopFlag().install()
    scene = Scene(cfg)
    scene.update([0.0] * 6, {}, 0.0)  # compile the kinematics kernels before serving
    server = foxglove.start_server(name="proxgate", host="127.0.0.1", port=args.port)
    ch_scene = SceneUpdateChannel("/scene")
    ch_ctrl = foxglove.Channel("/controller", schema=CONTROLLER_SCHEMA,
                               message_encoding="json")
    ch_joints = foxglove.Channel("/joint_states", schema=JOINTS_SCHEMA,
                                 message_encoding="json")
    lock = threading.Lock()
    state: dict[str, Any] = {"q": None, "prox": {}}
    session = bus.open_client_until(cfg.zenoh, stop)
    if session is None:
        server.stop()
        return 0
    prefix = topics.key(cfg.robot) + "/"

    def on(s: Any) -> None:
        key = str(s.key_expr)[len(prefix):]
        try:
            msg = topics.loads(s.payload.to_bytes())
        except topics.PayloadError:
            return
        if key == "state/joints":
            with lock:
                state["q"] = msg.get("q")
            ch_joints.log(json.dumps({"q": msg.get("q"), "qd": msg.get("qd")}))
        elif key.startswith("proximity/"):
            with lock:
                state["prox"][msg.get("board")] = msg
        elif key == "controller/status":
            out = {f: msg.get(f) for f in CONTROLLER_FIELDS}
            out.update(mode=msg.get("mode", ""), qd_cmd=msg.get("qd_cmd", []))
            ch_ctrl.log(json.dumps(out, allow_nan=False))

    sub = session.declare_subscriber(topics.key(cfg.robot, "**"), on)
    print(f"proxgate foxglove: ws://127.0.0.1:{server.port} (foxglove.sdk.v1)",
          file=sys.stderr, flush=True)
    t_end = time.monotonic() + args.duration if args.duration else None
    try:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            with lock:
                q, prox = state["q"], dict(state["prox"])
            if isinstance(q, list) and len(q) == 6 and all(
                    isinstance(x, (int, float)) and math.isfinite(x) for x in q):
                ch_scene.log(scene.update(q, prox, time.time()))
            time.sleep(1.0 / args.rate)
    finally:
        sub.undeclare()
        session.close()
        server.stop()
    return 0
