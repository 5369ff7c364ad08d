"""The UR10 in pybullet with a scenario's obstacles: physics, sensing truth and contacts.

``SimArm(cfg, scenario)`` owns one pybullet physics client (``DIRECT``, or ``GUI`` for a
window), so several arms in one process do not interfere.  It has no clock: ``step_tick``
advances the world by one control tick (``1 / controller.rate_hz``) in
``robot_iface.physics_hz / controller.rate_hz`` physics substeps (8 x 1 ms at 125 Hz),
moving the scripted obstacles at every substep.  The lock-step simulator and the
real-time shell (``proxgate robot``) drive it the same way::

    arm = SimArm(cfg, scenario)
    arm.apply_velocity(qd)          # joint velocity motors, limited by the URDF efforts
    t = arm.step_tick()             # scenario time after the tick [s]
    arm.joint_state(t)              # state/joints payload
    arm.truth(t)                    # world/truth payload
    arm.contacts()                  # contacts of the last tick, with normal force

Frames: board positions and normals in the config are in the URDF link frames of
example-robot-data's ur10_robot.urdf.  pybullet's link position (``getLinkState[0]``) is
the centre of mass; the URDF link frame is ``getLinkState[4:6]``, used here.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.config import Config, ConfigError
from common.robot_model import ur10_urdf_path
from robot_iface import sensing
from robot_iface.body_model import ContactLaw, contact_law
from robot_iface.quiet_import import import_quietly
from robot_iface.world import (
    PARKED,
    ApproachTrack,
    Obstacle,
    Scenario,
    present,
    quat_from_rpy,
    waypoint_pose,
)

pb = import_quietly("pybullet")

ROBOT_GROUP = 0x1
OBSTACLE_GROUP = 0x2
COLOURS = {"metal": (0.6, 0.62, 0.66, 1.0), "human": (0.9, 0.7, 0.55, 1.0),
           "plastic": (0.95, 0.95, 0.9, 1.0)}
GRAVITY = -9.81
# how far past an approaching obstacle's stop distance its gap is searched for
GAP_SEARCH_MARGIN_M = 0.02
# The true clearance between the arm and each obstacle is measured once per tick up to
# this distance (beyond it: inf); the search distance lets the broad phase drop far links.
CLEARANCE_CUTOFF_M = 0.5
# ... searched first this far past the last tick's clearance (_update_clearance)
CLEARANCE_HINT_M = 0.05
# An obstacle nearer than this at a tick's end gets the contact law at every physics step
# of the next tick: more than the arm (3.2 rad/s at most on a 1.3 m reach) and a scripted
# obstacle (1 m/s) can close in one 8 ms tick.
CONTACT_WATCH_M = 0.05
# A board farther than its range from the box holding an obstacle's nominal shape, grown
# by this on every side, cannot see it (the margin covers Bullet's collision margins), so
# its rays are not cast: what they would return (no hit) is known.
SENSE_CULL_MARGIN_M = 0.05


def resolved_urdf_text(urdf: Path, visuals: bool = True) -> str:
    """The URDF with ``package://`` mesh paths made absolute (pybullet cannot resolve
    ROS package paths).  example-robot-data's packages live under ``<prefix>/share``.

    Without ``visuals`` the ``<visual>`` elements are left out: their COLLADA meshes take
    about 2 s to load and only a GUI shows them."""
    share = urdf.parents[4]  # .../share/example-robot-data/robots/ur_description/urdf
    text = urdf.read_text()
    if not visuals:
        text = re.sub(r"<visual>.*?</visual>", "", text, flags=re.S)
    out = text.replace("package://", f"{share}/")
    for fn in re.findall(r'<mesh\s+filename="([^"]+)"', out):
        if not Path(fn).is_file():
            raise FileNotFoundError(f"{urdf}: mesh {fn} not found")
    return out


def _angular_velocity(q0: Sequence[float], q1: Sequence[float], h: float) -> np.ndarray:
    """World angular velocity [rad/s] that turns unit quaternion ``q0`` into ``q1`` (x, y,
    z, w) in ``h`` s: the rotation q1 q0^-1 as a rotation vector, over h."""
    x0, y0, z0, w0 = q0
    x1, y1, z1, w1 = q1
    # q1 * conj(q0)
    w = w1 * w0 + x1 * x0 + y1 * y0 + z1 * z0
    v = np.array([-w1 * x0 + x1 * w0 - y1 * z0 + z1 * y0,
                  -w1 * y0 + y1 * w0 - z1 * x0 + x1 * z0,
                  -w1 * z0 + z1 * w0 - x1 * y0 + y1 * x0])
    if w < 0.0:
        w, v = -w, -v
    n = float(np.linalg.norm(v))
    if n < 1e-15:
        return np.zeros(3)
    return v / n * (2.0 * math.atan2(n, w) / h)


def _local_box(o: Obstacle) -> tuple[list[float], list[float]]:
    """Centre and half extents [m] of a box in the obstacle's frame that holds its
    nominal shape."""
    if o.shape == "box":
        return [0.0, 0.0, 0.0], [0.5 * x for x in o.size]
    if o.shape == "sphere":
        return [0.0, 0.0, 0.0], [o.radius] * 3
    if o.shape in ("cylinder", "capsule"):
        half_z = 0.5 * o.length + (o.radius if o.shape == "capsule" else 0.0)
        return [0.0, 0.0, 0.0], [o.radius, o.radius, half_z]
    (hr, hl), (fr, fl) = o.hand, o.forearm  # human_arm: the capsules of SimArm._shape
    z_fore = -(hl + fl) / 2.0
    z_hi = max(0.5 * hl + hr, z_fore + 0.5 * fl + fr)
    z_lo = min(-(0.5 * hl + hr), z_fore - 0.5 * fl - fr)
    r = max(hr, fr)
    return [0.0, 0.0, 0.5 * (z_hi + z_lo)], [r, r, 0.5 * (z_hi - z_lo)]


@dataclass(frozen=True)
class Contact:
    """The strongest contact point of one arm link with one obstacle during a tick."""

    link: str
    obstacle: str
    material: str
    normal_force_n: float
    position: tuple[float, float, float]  # on the arm, world frame [m]
    normal: tuple[float, float, float]  # from the obstacle towards the arm
    penetration_m: float = 0.0  # depth of the compliant contact
    body_region: str | None = None  # human obstacles: the ISO/TS 15066 region
    # who closes the gap: the arm's contact point's velocity towards the obstacle, and
    # the obstacle's towards the arm, along the normal [m/s] (> 0: closing), at the
    # tick's first physics step in contact
    arm_closing_m_s: float = 0.0
    obstacle_closing_m_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"link": self.link, "obstacle": self.obstacle, "material": self.material,
                "normal_force_n": round(self.normal_force_n, 4),
                "position": [round(x, 5) for x in self.position],
                "normal": [round(x, 5) for x in self.normal],
                "penetration_mm": round(1000.0 * self.penetration_m, 3),
                "body_region": self.body_region,
                "arm_closing_m_s": round(self.arm_closing_m_s, 4),
                "obstacle_closing_m_s": round(self.obstacle_closing_m_s, 4)}


class SimArm:
    """A velocity-controlled UR10 with the obstacles of ``scenario`` (see module doc)."""

    def __init__(self, cfg: Config, scenario: Scenario | None = None, gui: bool = False,
                 rays_per_sensor: int = 37, cone_half_angle_deg: float = 45.0,
                 q0: Sequence[float] | None = None):
        self.cfg = cfg
        self.scenario = scenario
        self.dt = 1.0 / cfg.controller.rate_hz
        ratio = cfg.robot_iface.physics_hz / cfg.controller.rate_hz
        self.substeps = int(round(ratio))
        if self.substeps < 1 or abs(ratio - self.substeps) > 1e-9:
            raise ConfigError(cfg.path, "robot_iface.physics_hz",
                              f"a multiple of controller.rate_hz {cfg.controller.rate_hz}",
                              cfg.robot_iface.physics_hz)
        self.physics_dt = self.dt / self.substeps
        self.range_m = cfg.sensors.max_range_mm / 1000.0

        if gui and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            # pybullet's GUI would end the whole process when it finds no X server
            raise RuntimeError("a pybullet window (--gui) needs a display: DISPLAY is not set")
        self.client = pb.connect(pb.GUI if gui else pb.DIRECT)
        if self.client < 0:
            raise RuntimeError("pybullet: cannot connect a physics client")
        c = self.client
        try:
            pb.resetSimulation(physicsClientId=c)
            pb.setPhysicsEngineParameter(fixedTimeStep=self.physics_dt, numSubSteps=0,
                                         deterministicOverlappingPairs=1, physicsClientId=c)
            pb.setGravity(0, 0, GRAVITY, physicsClientId=c)
            self._load_robot(visuals=gui)
            self._place_sensors(cfg)
            self._make_obstacles(scenario)
        except Exception:
            pb.disconnect(physicsClientId=c)
            raise
        self.rays_per_sensor = rays_per_sensor
        self._ray_dirs = sensing.cone_directions(
            self._sensor_nrm_local, sensing.cone_offsets(rays_per_sensor, cone_half_angle_deg))

        start = q0 if q0 is not None else (
            scenario.q0 if scenario is not None and scenario.q0 is not None
            else cfg.trajectory.waypoints[0])
        self.reset(start)

    # -- construction ------------------------------------------------------------------

    def _load_robot(self, visuals: bool) -> None:
        c = self.client
        urdf = ur10_urdf_path()
        with tempfile.TemporaryDirectory(prefix="proxgate-urdf-") as d:
            tmp = Path(d) / urdf.name
            tmp.write_text(resolved_urdf_text(urdf, visuals))
            self.robot = pb.loadURDF(str(tmp), useFixedBase=True,
                                     flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        self.link_index: dict[str, int] = {}
        self.joints: list[int] = []
        self.joint_names: list[str] = []
        qd_max, effort, lower, upper = [], [], [], []
        for j in range(pb.getNumJoints(self.robot, physicsClientId=c)):
            info = pb.getJointInfo(self.robot, j, physicsClientId=c)
            self.link_index[info[12].decode()] = j
            if info[2] == pb.JOINT_REVOLUTE:
                self.joints.append(j)
                self.joint_names.append(info[1].decode())
                lower.append(info[8])
                upper.append(info[9])
                effort.append(info[10])
                qd_max.append(info[11])
        base = pb.getBodyInfo(self.robot, physicsClientId=c)[0].decode()
        self.link_index[base] = -1
        if len(self.joints) != 6:
            raise RuntimeError(f"{urdf}: expected 6 revolute joints, got {len(self.joints)}")
        self.qd_max = np.array(qd_max)
        self._neg_qd_max = -self.qd_max
        self.effort_max = np.array(effort)
        self._effort_list = self.effort_max.tolist()
        self.q_lower = np.array(lower)
        self.q_upper = np.array(upper)
        for link in [-1, *range(pb.getNumJoints(self.robot, physicsClientId=c))]:
            pb.setCollisionFilterGroupMask(self.robot, link, ROBOT_GROUP, OBSTACLE_GROUP,
                                           physicsClientId=c)
            pb.changeDynamics(self.robot, link, linearDamping=0.0, angularDamping=0.0,
                              physicsClientId=c)
        for j in self.joints:
            pb.changeDynamics(self.robot, j, jointDamping=0.0, physicsClientId=c)
        self.link_names = {i: n for n, i in self.link_index.items()}
        self.tcp_link = self.link_index.get(self.cfg.controller.tcp_frame)
        if self.tcp_link is None:
            raise ConfigError(self.cfg.path, "controller.tcp_frame",
                              f"a link of {urdf.name}: one of {sorted(self.link_index)}",
                              self.cfg.controller.tcp_frame)

    def _place_sensors(self, cfg: Config) -> None:
        self.board_ids = tuple(b.id for b in cfg.boards)
        links = []
        for i, b in enumerate(cfg.boards):
            if b.link not in self.link_index:
                raise ConfigError(cfg.path, f"boards[{i}].link",
                                  f"a link of the UR10: one of {sorted(self.link_index)}",
                                  b.link)
            links.append(self.link_index[b.link])
        self._sensor_links = links
        self._sensor_query = sorted(set(links))
        self._sensor_pos_local = np.array([b.position for b in cfg.boards], dtype=float)
        self._sensor_nrm_local = np.array([b.normal for b in cfg.boards], dtype=float)

    def _shape(self, o: Obstacle) -> tuple[int, int]:
        c = self.client
        rgba = COLOURS[o.material]
        if o.shape == "human_arm":
            (hr, hl), (fr, fl) = o.hand, o.forearm
            frames = [[0.0, 0.0, 0.0], [0.0, 0.0, -(hl + fl) / 2.0]]
            col = pb.createCollisionShapeArray(
                [pb.GEOM_CAPSULE, pb.GEOM_CAPSULE], radii=[hr, fr], lengths=[hl, fl],
                collisionFramePositions=frames, physicsClientId=c)
            vis = pb.createVisualShapeArray(
                [pb.GEOM_CAPSULE, pb.GEOM_CAPSULE], radii=[hr, fr], lengths=[hl, fl],
                visualFramePositions=frames, rgbaColors=[rgba, rgba], physicsClientId=c)
            return col, vis
        kind = {"box": pb.GEOM_BOX, "cylinder": pb.GEOM_CYLINDER,
                "capsule": pb.GEOM_CAPSULE, "sphere": pb.GEOM_SPHERE}[o.shape]
        kw: dict[str, Any] = {}
        if o.shape == "box":
            kw["halfExtents"] = [s / 2.0 for s in o.size]
        else:
            kw["radius"] = o.radius
            if o.shape in ("cylinder", "capsule"):
                kw["height"] = o.length
        col = pb.createCollisionShape(kind, physicsClientId=c, **kw)
        vkw = dict(kw)
        if "height" in vkw:
            vkw["length"] = vkw.pop("height")
        vis = pb.createVisualShape(kind, rgbaColor=rgba, physicsClientId=c, **vkw)
        return col, vis

    def _make_obstacles(self, scenario: Scenario | None) -> None:
        c = self.client
        self.obstacles: list[Obstacle] = list(scenario.obstacles) if scenario else []
        self.obstacle_ids: list[int] = []
        self.material_of: dict[int, str] = {}
        self.name_of: dict[int, str] = {}
        self._tracks: dict[int, ApproachTrack] = {}
        self._target_offset: dict[int, np.ndarray] = {}
        self._laws: dict[int, ContactLaw] = {}
        boxes: tuple[list[list[float]], list[list[float]]] = ([], [])
        for o in self.obstacles:
            if o.target is not None and o.target.link not in self.link_index:
                raise ConfigError(scenario.path if scenario else "<scenario>",
                                  f"{o.key}.target.link",
                                  f"a link of the UR10: one of {sorted(self.link_index)}",
                                  o.target.link)
            col, vis = self._shape(o)
            body = pb.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=col,
                                      baseVisualShapeIndex=vis, basePosition=list(o.pos),
                                      baseOrientation=quat_from_rpy(o.rpy),
                                      physicsClientId=c)
            pb.setCollisionFilterGroupMask(body, -1, OBSTACLE_GROUP, ROBOT_GROUP,
                                           physicsClientId=c)
            # no rigid contact with the arm: the contact law of body_model.py instead
            for link in [-1, *range(pb.getNumJoints(self.robot, physicsClientId=c))]:
                pb.setCollisionFilterPair(self.robot, body, link, -1, 0, physicsClientId=c)
            self.obstacle_ids.append(body)
            self.material_of[body] = o.material
            self.name_of[body] = o.name
            self._laws[body] = contact_law(o.material, o.region)
            centre, half = _local_box(o)
            boxes[0].append(centre)
            boxes[1].append([h + SENSE_CULL_MARGIN_M for h in half])
            if o.motion in ("approach", "touch"):
                self._tracks[body] = ApproachTrack(o)
            if o.target is not None:
                self._target_offset[body] = np.array(o.target.offset)
        # per obstacle, in its frame: centre and half extents of a box holding its shape
        # grown by SENSE_CULL_MARGIN_M (what board_filter and ray_filter are given)
        self.cull_boxes = (np.array(boxes[0], dtype=float).reshape(-1, 3),
                           np.array(boxes[1], dtype=float).reshape(-1, 3))

    # -- state -------------------------------------------------------------------------

    def reset(self, q: Sequence[float], qd: Sequence[float] | None = None) -> None:
        """Put the arm at ``q`` (at rest unless ``qd``), the clock and obstacles at 0."""
        q = np.asarray(q, dtype=float)
        qd_arr = np.zeros(6) if qd is None else np.asarray(qd, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q: expected 6 finite joint positions, got {q!r}")
        c = self.client
        for j, qi, vi in zip(self.joints, q, qd_arr, strict=True):
            pb.resetJointState(self.robot, j, float(qi), float(vi), physicsClientId=c)
        self.ticks = 0
        self.physics_steps = 0
        self._qd_cmd = np.zeros(6)
        self._seq: dict[str, int] = {}
        self._last_contacts: list[Contact] = []
        self._touching: set[int] = set()
        self._depth_prev: dict[tuple[int, int], float] = {}
        self._obs_prev: dict[int, tuple[Any, Any]] = {}
        self.contact_log: list[tuple[float, Contact]] = []
        for body, tr in list(self._tracks.items()):
            self._tracks[body] = ApproachTrack(tr.o)
        # the scene's clock: scripted obstacles move from the task's start (the first
        # non-zero velocity command), so that they meet the arm whenever it starts, in
        # lock-step and in real time alike; "absolute" timing runs it from reset
        absolute = self.scenario is not None and self.scenario.timing == "absolute"
        self.task_t0: float | None = 0.0 if absolute else None
        self._placed: dict[int, tuple[Any, Any]] = {}
        self._place_obstacles(0.0, 0.0)
        self._clearance: dict[int, tuple[float, int | None]] = {}
        self._update_clearance()
        self._drive()

    @property
    def time(self) -> float:
        """Scenario time [s]: ticks so far times the tick length."""
        return self.ticks * self.dt

    def _drive(self) -> None:
        pb.setJointMotorControlArray(self.robot, self.joints, pb.VELOCITY_CONTROL,
                                     targetVelocities=self._qd_cmd.tolist(),
                                     forces=self._effort_list,
                                     physicsClientId=self.client)

    def apply_velocity(self, qd: Sequence[float]) -> None:
        """Command joint velocities [rad/s] from the next tick on.

        Clipped to the URDF velocity limits as a last line of defence (the command guard
        does the checking); the motors' torque is limited to the URDF efforts."""
        qd = np.asarray(qd, dtype=float)
        if qd.shape != (6,) or not np.all(np.isfinite(qd)):
            raise ValueError(f"qd: expected 6 finite joint velocities, got {qd!r}")
        self._qd_cmd = np.minimum(np.maximum(qd, self._neg_qd_max), self.qd_max)
        if self.task_t0 is None and self._qd_cmd.any():
            self.task_t0 = self.time
        self._drive()

    def _link_pose(self, link: int) -> tuple[Any, Any]:
        """World position and quaternion of a link's URDF frame, as pybullet gives them."""
        c = self.client
        if link == -1:
            return pb.getBasePositionAndOrientation(self.robot, physicsClientId=c)
        s = pb.getLinkState(self.robot, link, computeForwardKinematics=True,
                            physicsClientId=c)
        return s[4], s[5]

    def _link_frame(self, link: int) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation matrix of a link's URDF frame."""
        pos, orn = self._link_pose(link)
        rot = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return np.array(pos), rot

    def _target_point(self, body: int, o: Obstacle) -> tuple[float, float, float]:
        assert o.target is not None
        pos, orn = self._link_pose(self.link_index[o.target.link])
        # numpy's product, not three sums in Python: OpenBLAS adds the terms in an order
        # of its own, and the point must not move by an ulp
        r = (np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
             @ self._target_offset[body]).tolist()
        return (pos[0] + r[0], pos[1] + r[1], pos[2] + r[2])

    def _gap(self, body: int, max_distance: float = 10.0) -> float:
        """Distance [m] from an obstacle to the nearest point of the arm (< 0: inside);
        inf when nothing of the arm is within ``max_distance``."""
        pts = pb.getClosestPoints(body, self.robot, distance=max_distance,
                                  physicsClientId=self.client)
        return min((p[8] for p in pts), default=float("inf"))

    def _approach_gap(self, body: int, o: Obstacle) -> float:
        """The gap an ``approach`` obstacle stops at, or a lower bound of it when it is
        clearly larger than the stop distance (``touch`` needs none: it stops on contact).

        getClosestPoints costs about 0.4 ms against the whole arm with a large search
        distance; searching only just past the stop distance lets the broad phase drop
        every link that is not near, at a few microseconds.
        """
        if o.motion != "approach":
            return float("inf")
        reach = o.stop_distance_m + GAP_SEARCH_MARGIN_M
        return min(self._gap(body, reach), reach)

    def _place_obstacles(self, t: float, h: float) -> None:
        c = self.client
        for body, o in zip(self.obstacle_ids, self.obstacles, strict=True):
            if not present(o, t):  # not yet in the cell (appear_s)
                if h == 0.0:
                    pb.resetBasePositionAndOrientation(body, list(PARKED), (0, 0, 0, 1),
                                                       physicsClientId=c)
                continue
            if o.motion == "static":
                if h == 0.0 or t - h < o.appear_s:  # at the start, or just appeared
                    pb.resetBasePositionAndOrientation(body, list(o.pos), quat_from_rpy(o.rpy),
                                                       physicsClientId=c)
                continue
            if o.motion == "waypoints":
                pos, rpy = waypoint_pose(o, t)
            else:
                tr = self._tracks[body]
                active = tr.phase == "approaching" or (tr.phase == "waiting" and t >= o.start_s)
                if o.aim and tr.direction is None:
                    tr.start_aim(self._target_point(body, o))
                point = self._target_point(body, o) if active else tr.xyz
                gap = self._approach_gap(body, o) if active else float("inf")
                pos = tr.update(t, h, point, gap, body in self._touching)
                q = tr.orientation()
                # the track hands back the same pose objects while it holds still (waiting,
                # holding, done): placed already, as a static obstacle is
                last = self._placed.get(body)
                if h == 0.0 or last is None or last[0] is not pos or last[1] is not q:
                    pb.resetBasePositionAndOrientation(body, pos, q, physicsClientId=c)
                    self._placed[body] = (pos, q)
                continue
            pb.resetBasePositionAndOrientation(body, pos, quat_from_rpy(rpy),
                                               physicsClientId=c)

    def _contact_forces(self, best: dict[tuple[int, int], Contact], h: float,
                        last: bool = True) -> None:
        """The contact law on every obstacle near the arm, before one physics step.

        The obstacles make no rigid contact with the arm: for each (link, obstacle) the
        deepest penetration from ``getClosestPoints`` and its rate since the last step
        give the law's force (body_model.py), applied to the link at the point on its
        surface, along the normal.  Independent of the physics step (tested at 1, 2 and
        4 kHz), unlike a rigid contact's impulse divided by the step.  ``last``: this is
        the tick's last step."""
        c = self.client
        touching: set[int] = set()
        depth_now: dict[tuple[int, int], float] = {}
        for body in self.obstacle_ids:
            if self._clearance[body][0] >= CONTACT_WATCH_M:
                # not watched this tick (the clearance is the tick's): of its poses only the
                # last one can be read, as the pose before the next tick's first step
                if last:
                    self._obs_prev[body] = pb.getBasePositionAndOrientation(
                        body, physicsClientId=c)
                continue
            # the obstacle's motion over this step (scripted bodies are moved by pose)
            p_raw, q_obs = pb.getBasePositionAndOrientation(body, physicsClientId=c)
            prev = self._obs_prev.get(body)
            self._obs_prev[body] = (p_raw, q_obs)
            deepest: dict[int, tuple[float, Any, Any]] = {}
            for p in pb.getClosestPoints(body, self.robot, distance=0.0, physicsClientId=c):
                depth = -float(p[8])
                if depth > 0.0 and (p[4] not in deepest or depth > deepest[p[4]][0]):
                    deepest[p[4]] = (depth, p[6], p[7])
            if not deepest:
                continue
            p_obs = np.array(p_raw)
            if prev is None or prev[0][2] <= PARKED[2] + 1.0:  # just placed or appeared
                v_obs, w_obs = np.zeros(3), np.zeros(3)
            else:
                v_obs = (p_obs - np.array(prev[0])) / h
                w_obs = _angular_velocity(prev[1], q_obs, h)
            touching.add(body)
            law = self._laws[body]
            for link, (depth, pos, n_arm) in deepest.items():
                key = (link, body)
                rate = (depth - self._depth_prev.get(key, 0.0)) / h
                depth_now[key] = depth
                f = law.force(depth, rate)
                # n_arm: on the arm, pointing towards the obstacle; the force pushes back
                normal = (-n_arm[0], -n_arm[1], -n_arm[2])
                if f > 0.0:
                    pb.applyExternalForce(self.robot, link, [f * x for x in normal], pos,
                                          pb.WORLD_FRAME, physicsClientId=c)
                if key not in best:
                    # who closes the gap: at the tick's first step in contact (at the
                    # contact's onset, before its force slows the arm)
                    v_pt = v_obs + np.cross(w_obs, np.asarray(pos, float) - p_obs)
                    closing = (float(np.dot(self._point_velocity(link, pos), n_arm)),
                               -float(np.dot(v_pt, n_arm)))
                else:
                    closing = (best[key].arm_closing_m_s, best[key].obstacle_closing_m_s)
                if key not in best or f > best[key].normal_force_n:
                    o = self.obstacles[self.obstacle_ids.index(body)]
                    best[key] = Contact(self.link_names.get(link, str(link)),
                                        self.name_of[body], self.material_of[body], f,
                                        tuple(pos), normal, depth, o.region, *closing)
        self._touching = touching
        self._depth_prev = depth_now

    def _point_velocity(self, link: int, point: Any) -> np.ndarray:
        """World velocity [m/s] of a point fixed to an arm link (pybullet's link state:
        the velocity of the link's centre of mass and its angular velocity)."""
        if link < 0:  # the base: fixed to the world
            return np.zeros(3)
        st = pb.getLinkState(self.robot, link, computeLinkVelocity=1,
                             physicsClientId=self.client)
        v, w = np.array(st[6]), np.array(st[7])
        return v + np.cross(w, np.asarray(point, float) - np.array(st[0]))

    def _update_clearance(self) -> None:
        """Each obstacle's true clearance to the arm (geometry), up to the cutoff.

        Searched first only ``CLEARANCE_HINT_M`` past the last clearance: every link
        within the cutoff is a closest point to return and read, at about 3 us each, and
        the nearest one is within a shorter search whenever that finds any point (a
        link's distance does not depend on the search distance it is found within)."""
        c = self.client
        for body in self.obstacle_ids:
            last = self._clearance.get(body, (math.inf, None))[0]
            pts = ()
            if last < CLEARANCE_CUTOFF_M - CLEARANCE_HINT_M:
                pts = pb.getClosestPoints(body, self.robot,
                                          distance=max(last, 0.0) + CLEARANCE_HINT_M,
                                          physicsClientId=c)
            if not pts:
                pts = pb.getClosestPoints(body, self.robot, distance=CLEARANCE_CUTOFF_M,
                                          physicsClientId=c)
            if pts:
                p = min(pts, key=lambda q: q[8])
                self._clearance[body] = (float(p[8]), int(p[4]))
            else:
                self._clearance[body] = (float("inf"), None)

    def step_tick(self) -> float:
        """Advance one control tick (``substeps`` physics steps); returns the new time."""
        c = self.client
        best: dict[tuple[int, int], Contact] = {}
        t0 = self.time
        for i in range(self.substeps):
            if self.task_t0 is not None:  # until the task starts, the scene waits
                self._place_obstacles(t0 - self.task_t0 + (i + 1) * self.physics_dt,
                                      self.physics_dt)
            self._contact_forces(best, self.physics_dt, i == self.substeps - 1)
            pb.stepSimulation(physicsClientId=c)
            self.physics_steps += 1
        self.ticks += 1
        self._update_clearance()
        self._last_contacts = sorted(best.values(), key=lambda k: (k.link, k.obstacle))
        t = self.time
        for ct in self._last_contacts:
            self.contact_log.append((t, ct))
        return t

    def clearances(self) -> dict[str, tuple[float, str | None]]:
        """Obstacle name -> (true clearance [m] to the arm, < 0 inside; the arm's link
        nearest to it), at the end of the last tick; (inf, None) beyond
        ``CLEARANCE_CUTOFF_M``.  Geometry (pybullet's closest points), not a reading."""
        return {self.name_of[b]: (d, None if link is None else
                                  self.link_names.get(link, str(link)))
                for b, (d, link) in self._clearance.items()}

    # -- readings ----------------------------------------------------------------------

    def joint_positions(self) -> np.ndarray:
        st = pb.getJointStates(self.robot, self.joints, physicsClientId=self.client)
        return np.array([s[0] for s in st])

    def joint_velocities(self) -> np.ndarray:
        st = pb.getJointStates(self.robot, self.joints, physicsClientId=self.client)
        return np.array([s[1] for s in st])

    def joint_torques(self) -> np.ndarray:
        """Motor torques [N m] applied during the last physics step."""
        st = pb.getJointStates(self.robot, self.joints, physicsClientId=self.client)
        return np.array([s[3] for s in st])

    def _next_seq(self, key: str) -> int:
        n = self._seq.get(key, 0)
        self._seq[key] = n + 1
        return n

    def joint_state(self, t: float) -> dict[str, Any]:
        """``state/joints`` payload: measured at ``t`` (the caller's clock)."""
        st = pb.getJointStates(self.robot, self.joints, physicsClientId=self.client)
        return {"v": 1, "seq": self._next_seq("joints"), "t_pub": t, "t_meas": t,
                "q": [float(s[0]) for s in st], "qd": [float(s[1]) for s in st],
                "tau": [float(s[3]) for s in st], "source": "pybullet"}

    def tcp_position(self) -> np.ndarray:
        return self._link_frame(self.tcp_link)[0]

    def tcp_velocity(self) -> np.ndarray:
        s = pb.getLinkState(self.robot, self.tcp_link, computeLinkVelocity=True,
                            computeForwardKinematics=True, physicsClientId=self.client)
        return np.array(s[6])

    def tcp_speed(self) -> float:
        return float(np.linalg.norm(self.tcp_velocity()))

    def link_position(self, link: str) -> np.ndarray:
        """World position of a link's URDF frame."""
        return self._link_frame(self.link_index[link])[0]

    def _sensor_frames(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions (n, 3) of the boards and rotations (n, 3, 3) of their links."""
        c = self.client
        states = pb.getLinkStates(self.robot, self._sensor_query,
                                  computeForwardKinematics=True, physicsClientId=c)
        frames = {}
        for link, s in zip(self._sensor_query, states, strict=True):
            frames[link] = (s[4], pb.getMatrixFromQuaternion(s[5]))
        link_pos = np.array([frames[k][0] for k in self._sensor_links])
        rot = np.array([frames[k][1] for k in self._sensor_links]).reshape(-1, 3, 3)
        pos = link_pos + np.einsum("sij,sj->si", rot, self._sensor_pos_local)
        return pos, rot

    def sensor_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions (n, 3) and outward normals (n, 3) of the boards, config order."""
        pos, rot = self._sensor_frames()
        return pos, np.einsum("sij,sj->si", rot, self._sensor_nrm_local)

    def _obstacle_frames(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions (k, 3) and rotations (k, 3, 3) of the obstacles now."""
        c = self.client
        poses = [pb.getBasePositionAndOrientation(b, physicsClientId=c)
                 for b in self.obstacle_ids]
        return (np.array([p for p, _ in poses]),
                np.array([pb.getMatrixFromQuaternion(q) for _, q in poses]).reshape(-1, 3, 3))

    def _boards_in_reach(self, pos: np.ndarray, p_obs: np.ndarray,
                         r_obs: np.ndarray) -> list[int]:
        """Indices of the boards at ``pos`` (n, 3) within range of an obstacle's
        ``cull_boxes`` box (obstacles at ``p_obs``, ``r_obs``): the rule of the compiled
        ``board_filter``, in numpy."""
        near = np.zeros(len(pos), dtype=bool)
        r2 = self.range_m * self.range_m
        for p, rot, centre, half in zip(p_obs, r_obs, *self.cull_boxes, strict=True):
            e = np.maximum(np.abs((pos - p) @ rot - centre) - half, 0.0)
            near |= np.einsum("ij,ij->i", e, e) <= r2
        return np.flatnonzero(near).tolist()

    # Optional compiled stand-ins for the culling (proxgate.sim.cull, which the lock-step
    # installs): board_filter(pos, p_obs, r_obs, centre, half, range) -> board indices
    # for _boards_in_reach; ray_filter(starts, ends, p_obs, r_obs, centre, half) -> which
    # rays to cast (default: every ray of those boards); centre, half: cull_boxes.
    board_filter: Callable[..., list[int]] | None = None
    ray_filter: Callable[..., np.ndarray] | None = None

    def sense(self) -> list[tuple[float | None, str]]:
        """Per board (config order): distance [m] to the nearest obstacle in its field
        within range and its material, or (None, "none")."""
        pos, rot = self._sensor_frames()
        hits: list[tuple[float | None, int]] = [(None, -1)] * len(pos)
        sel: list[int] = []
        if self.obstacle_ids:
            p_obs, r_obs = self._obstacle_frames()
            if self.board_filter is None:
                sel = self._boards_in_reach(pos, p_obs, r_obs)
            else:
                sel = self.board_filter(pos, p_obs, r_obs, *self.cull_boxes, self.range_m)
        if sel:
            starts, ends = sensing.ray_segments(pos[sel], rot[sel], self._ray_dirs[sel],
                                                self.range_m)
            keep = None if self.ray_filter is None else \
                self.ray_filter(starts, ends, p_obs, r_obs, *self.cull_boxes)
            near = sensing.cast_nearest(pb, self.client, starts, ends, OBSTACLE_GROUP,
                                        self.rays_per_sensor, self.range_m, self.material_of,
                                        keep)
            for i, h in zip(sel, near, strict=True):
                hits[i] = h
        self.sensed_obstacles = [None if b < 0 else self.name_of[b] for _, b in hits]
        return [(d, "none" if b < 0 else self.material_of[b]) for d, b in hits]

    sensed_obstacles: list[str | None] = []  # per board, of the last sense(): what it saw

    def truth(self, t: float) -> dict[str, Any]:
        """``world/truth`` payload at ``t``."""
        return sensing.truth_payload(self.board_ids, self.sense(), self._next_seq("truth"), t)

    def contacts(self) -> list[Contact]:
        """Contacts between the arm and obstacles during the last tick (strongest point
        per link and obstacle)."""
        return list(self._last_contacts)

    def contacts_payload(self, t: float) -> dict[str, Any]:
        """``world/contacts`` payload of the last tick's contacts."""
        return {"v": 1, "seq": self._next_seq("contacts"), "t_pub": t, "t_sim": self.time,
                "contacts": [ct.as_dict() for ct in self._last_contacts]}

    def clearance_payload(self, t: float) -> dict[str, Any]:
        """``world/clearance`` payload: each obstacle's true clearance to the arm at the end
        of the last tick (docs/topics.md); null beyond ``CLEARANCE_CUTOFF_M``."""
        return {"v": 1, "seq": self._next_seq("clearance"), "t_pub": t, "t_sim": self.time,
                "clearance": [{"obstacle": n,
                               "clearance_m": round(d, 6) if math.isfinite(d) else None,
                               "link": link}
                              for n, (d, link) in self.clearances().items()]}

    def obstacles_payload(self, t: float) -> dict[str, Any]:
        """``world/obstacles`` payload: every obstacle's shape and pose now (docs/topics.md);
        one not yet in the scene (before its ``appear_s``) is left out."""
        out = []
        poses = self.obstacle_poses()
        for o in self.obstacles:
            pos, orn = poses[o.name]
            if float(pos[2]) <= PARKED[2] + 1.0:
                continue
            d: dict[str, Any] = {"name": o.name, "material": o.material, "motion": o.motion,
                                 "shape": o.shape,
                                 "position": [round(float(x), 5) for x in pos],
                                 "orientation": [round(float(x), 6) for x in orn]}
            if o.shape == "box":
                d["size_m"] = [float(x) for x in o.size]
            elif o.shape == "sphere":
                d["radius_m"] = float(o.radius)
            elif o.shape in ("cylinder", "capsule"):
                d["radius_m"], d["length_m"] = float(o.radius), float(o.length)
            else:  # human_arm: the capsules of _shape, in the body's frame
                (hr, hl), (fr, fl) = o.hand, o.forearm
                d["parts"] = [
                    {"shape": "capsule", "radius_m": hr, "length_m": hl,
                     "offset_m": [0.0, 0.0, 0.0]},
                    {"shape": "capsule", "radius_m": fr, "length_m": fl,
                     "offset_m": [0.0, 0.0, -(hl + fl) / 2.0]}]
            out.append(d)
        return {"v": 1, "seq": self._next_seq("obstacles"), "t_pub": t, "t_sim": self.time,
                "obstacles": out}

    def obstacle_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Name -> (position, quaternion xyzw) of every obstacle now."""
        out = {}
        for body in self.obstacle_ids:
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=self.client)
            out[self.name_of[body]] = (np.array(pos), np.array(orn))
        return out

    def obstacle_phase(self, name: str) -> str | None:
        """The phase of an approach/touch obstacle (see world.ApproachTrack), else None."""
        for body, tr in self._tracks.items():
            if self.name_of[body] == name:
                return tr.phase
        return None

    def min_gap(self, name: str) -> float:
        """Closest distance [m] between obstacle ``name`` and the arm (< 0: penetration)."""
        return self._gap(next(b for b in self.obstacle_ids if self.name_of[b] == name))

    def close(self) -> None:
        if self.client >= 0:
            try:
                pb.disconnect(physicsClientId=self.client)
            finally:
                self.client = -1

    def __enter__(self) -> SimArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
