"""``proxgate foxglove``: a live Foxglove WebSocket server (foxglove-sdk) on 127.0.0.1.

Channels: ``/scene`` (``foxglove.SceneUpdate``: the arm's links as the URDF's collision
meshes, each board's detection cone coloured by distance and material, and the simulated
world's obstacles from ``world/obstacles``), ``/tf`` (``foxglove.FrameTransforms``: every
link's frame at the measured joint positions, pinocchio forward kinematics of
controller/kinematics.py), ``/controller`` and ``/joint_states`` (JSON, plottable).
Layout: docs/foxglove-layout.json.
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


def _pose(m: Any, p: Any, q: Any) -> Any:
    return m.Pose(position=m.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                  orientation=m.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                           w=float(q[3])))


def _rotate(q: Any, v: Any) -> np.ndarray:
    """Vector ``v`` rotated by the unit quaternion ``q`` (x, y, z, w)."""
    u, w = np.asarray(q[:3], float), float(q[3])
    v = np.asarray(v, float)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


class Scene:
    """Joint positions, proximity and the world's obstacles in; SceneUpdates and frame
    transforms out (the pure part).

    The arm is the URDF's collision meshes (what pybullet collides with), each in its
    link's frame: sent as frame-locked entities (``models``: at the start and every
    ``MODEL_PERIOD_S``, for viewers that connect later), moved by a ``FrameTransforms``
    of every link at each update, from pinocchio's forward kinematics at the measured
    joints."""

    MODEL_PERIOD_S = 2.0
    OBSTACLE_LIFETIME_S = 1.0   # a world/obstacles older than this is no longer drawn

    def __init__(self, cfg: Config) -> None:
        import pinocchio as pin

        from controller.kinematics import Kinematics

        self.cfg = cfg
        self.kin = Kinematics(cfg)
        model = self.kin.model
        share = str(self.kin.urdf_path.parents[4])
        geoms = pin.buildGeomFromUrdf(model, str(self.kin.urdf_path),
                                      pin.GeometryType.COLLISION, package_dirs=[share])
        # (link frame name, geometry placement in the link frame, mesh bytes or None,
        # box full extents or None)
        self.geoms: list[tuple[str, Any, bytes | None, tuple | None]] = []
        for g in geoms.geometryObjects:
            frame = model.frames[g.parentFrame]
            rel = frame.placement.inverse() * g.placement  # joint -> link frame
            mesh = g.meshPath if g.meshPath.lower().endswith(".stl") else None
            box = None
            if mesh is None and hasattr(g.geometry, "halfSide"):
                box = tuple(float(2.0 * x) for x in g.geometry.halfSide)
            elif mesh is None:
                continue
            data = open(mesh, "rb").read() if mesh else None
            self.geoms.append((frame.name, rel, data, box))
        self.links = sorted({g[0] for g in self.geoms})

    def models(self, t: float) -> Any:
        """The arm's meshes, frame-locked to the links (SceneUpdate)."""
        import pinocchio as pin
        from foxglove import messages as m

        stamp = m.Timestamp(sec=int(t), nsec=int((t % 1.0) * 1e9))
        grey = m.Color(r=0.7, g=0.7, b=0.75, a=1.0)
        ents = []
        for link in self.links:
            models, cubes = [], []
            for name, rel, data, box in self.geoms:
                if name != link:
                    continue
                pose = _pose(m, rel.translation, pin.Quaternion(rel.rotation).coeffs())
                if data is not None:
                    models.append(m.ModelPrimitive(
                        pose=pose, scale=m.Vector3(x=1.0, y=1.0, z=1.0), color=grey,
                        override_color=True, media_type="model/stl", data=data))
                else:
                    cubes.append(m.CubePrimitive(
                        pose=pose, size=m.Vector3(x=box[0], y=box[1], z=box[2]), color=grey))
            ents.append(m.SceneEntity(timestamp=stamp, frame_id=link, id=f"link/{link}",
                                      frame_locked=True, models=models, cubes=cubes))
        return m.SceneUpdate(entities=ents)

    def transforms(self, q: list[float], t: float) -> Any:
        """Every link's frame in ``world`` at joint positions ``q`` (FrameTransforms)."""
        import pinocchio as pin
        from foxglove import messages as m

        self.kin.update(np.asarray(q, dtype=float))
        stamp = m.Timestamp(sec=int(t), nsec=int((t % 1.0) * 1e9))
        out = []
        for link in self.links:
            pl = self.kin.frame_placement(link)
            qx, qy, qz, qw = pin.Quaternion(pl.rotation).coeffs()
            tr = pl.translation
            out.append(m.FrameTransform(
                timestamp=stamp, parent_frame_id="world", child_frame_id=link,
                translation=m.Vector3(x=float(tr[0]), y=float(tr[1]), z=float(tr[2])),
                rotation=m.Quaternion(x=float(qx), y=float(qy), z=float(qz), w=float(qw))))
        return m.FrameTransforms(transforms=out)

    def update(self, q: list[float], proximity: dict[int, dict[str, Any]], t: float,
               obstacles: dict[str, Any] | None = None) -> Any:
        """Each board's detection cone at ``q`` and the world's obstacles (SceneUpdate)."""
        from foxglove import messages as m

        self.kin.update(np.asarray(q, dtype=float))
        stamp = m.Timestamp(sec=int(t), nsec=int((t % 1.0) * 1e9))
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
            # a 45 deg half-angle cone: diameter 2 * length at its open end
            cones.append(m.CylinderPrimitive(
                pose=_pose(m, c, _quat_z_to(n / np.linalg.norm(n))),
                size=m.Vector3(x=2 * length, y=2 * length, z=length),
                bottom_scale=0.0, top_scale=1.0, color=m.Color(r=r, g=g, b=bl, a=a)))
        ents = [m.SceneEntity(timestamp=stamp, frame_id="world", id="boards",
                              cylinders=cones)]
        if obstacles is not None:
            ents.append(self._obstacles(m, obstacles, stamp))
        return m.SceneUpdate(entities=ents)

    def _obstacles(self, m: Any, msg: dict[str, Any], stamp: Any) -> Any:
        """A ``world/obstacles`` payload as primitives (a capsule: a cylinder and two
        spheres), coloured by material; they vanish when no newer payload comes."""
        cubes, spheres, cyls = [], [], []
        for o in msg.get("obstacles", []):
            r, g, b = MATERIAL_RGB.get(o.get("material"), (1.0, 1.0, 0.0))
            col = m.Color(r=r, g=g, b=b, a=0.8)
            p0, q = np.asarray(o["position"], float), o["orientation"]
            parts = o.get("parts") or [{**o, "offset_m": [0.0, 0.0, 0.0]}]
            for part in parts:
                c = p0 + _rotate(q, part["offset_m"])
                shape = part["shape"]
                if shape == "box":
                    sx, sy, sz = part["size_m"]
                    cubes.append(m.CubePrimitive(pose=_pose(m, c, q),
                                                 size=m.Vector3(x=sx, y=sy, z=sz), color=col))
                elif shape == "sphere":
                    d = 2.0 * part["radius_m"]
                    spheres.append(m.SpherePrimitive(pose=_pose(m, c, q),
                                                     size=m.Vector3(x=d, y=d, z=d), color=col))
                elif shape in ("cylinder", "capsule"):
                    d, ln = 2.0 * part["radius_m"], part["length_m"]
                    cyls.append(m.CylinderPrimitive(pose=_pose(m, c, q),
                                                    size=m.Vector3(x=d, y=d, z=ln),
                                                    bottom_scale=1.0, top_scale=1.0,
                                                    color=col))
                    if shape == "capsule":
                        for sgn in (-1.0, 1.0):
                            e = c + _rotate(q, [0.0, 0.0, sgn * ln / 2.0])
                            spheres.append(m.SpherePrimitive(
                                pose=_pose(m, e, q), size=m.Vector3(x=d, y=d, z=d),
                                color=col))
        life = m.Duration(sec=int(self.OBSTACLE_LIFETIME_S),
                          nsec=int((self.OBSTACLE_LIFETIME_S % 1.0) * 1e9))
        return m.SceneEntity(timestamp=stamp, frame_id="world", id="obstacles",
                             lifetime=life, cubes=cubes, spheres=spheres, cylinders=cyls)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from common.process import add_config_args

    add_config_args(p)
    p.add_argument("--port", type=int, default=8765, help="WebSocket port on 127.0.0.1")
    p.add_argument("--rate", type=float, default=20.0, help="scene updates per second")
    p.add_argument("--duration", type=float, default=None)


def run(args: argparse.Namespace) -> int:
    import foxglove
    from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel

    from common import bus
    from common.process import StopFlag, load_config

    cfg = load_config(args)
    stop = StopFlag().install()
    scene = Scene(cfg)
    scene.update([0.0] * 6, {}, 0.0)  # compile the kinematics kernels before serving
    models = scene.models(0.0)        # the meshes, read once
    server = foxglove.start_server(name="proxgate", host="127.0.0.1", port=args.port)
    ch_scene = SceneUpdateChannel("/scene")
    ch_tf = FrameTransformsChannel("/tf")
    ch_ctrl = foxglove.Channel("/controller", schema=CONTROLLER_SCHEMA,
                               message_encoding="json")
    ch_joints = foxglove.Channel("/joint_states", schema=JOINTS_SCHEMA,
                                 message_encoding="json")
    lock = threading.Lock()
    state: dict[str, Any] = {"q": None, "prox": {}, "obstacles": None, "t_obstacles": 0.0}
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
        elif key == "world/obstacles":
            if isinstance(msg, dict) and isinstance(msg.get("obstacles"), list):
                with lock:
                    state["obstacles"], state["t_obstacles"] = msg, time.monotonic()
        elif key == "controller/status":
            out = {f: msg.get(f) for f in CONTROLLER_FIELDS}
            out.update(mode=msg.get("mode", ""), qd_cmd=msg.get("qd_cmd", []))
            ch_ctrl.log(json.dumps(out, allow_nan=False))

    sub = session.declare_subscriber(topics.key(cfg.robot, "**"), on)
    print(f"proxgate foxglove: ws://127.0.0.1:{server.port} (foxglove.sdk.v1)",
          file=sys.stderr, flush=True)
    t_end = time.monotonic() + args.duration if args.duration else None
    t_models = -math.inf
    try:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            now = time.monotonic()
            with lock:
                q, prox = state["q"], dict(state["prox"])
                obst = state["obstacles"] if now - state["t_obstacles"] \
                    < scene.OBSTACLE_LIFETIME_S else None
            if isinstance(q, list) and len(q) == 6 and all(
                    isinstance(x, (int, float)) and math.isfinite(x) for x in q):
                t = time.time()
                if now - t_models >= scene.MODEL_PERIOD_S:
                    t_models = now
                    ch_scene.log(models)
                ch_tf.log(scene.transforms(q, t))
                try:
                    ch_scene.log(scene.update(q, prox, t, obst))
                except (KeyError, TypeError, ValueError, IndexError, AttributeError):
                    # a malformed world/obstacles: drawn without it
                    ch_scene.log(scene.update(q, prox, t))
            time.sleep(1.0 / args.rate)
    finally:
        sub.undeclare()
        session.close()
        server.stop()
    return 0
