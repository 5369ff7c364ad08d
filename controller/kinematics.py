"""UR10 kinematics for the controller: TCP and the 11 sensor points (pinocchio).

The model is example-robot-data's ``ur10_robot.urdf``; each board of ``cfg.boards`` adds
an operational frame on its link at the board's position, with the frame's z axis along
the board's outward normal, so positions and normals rotate with the link.  ``update(q)``
computes forward kinematics and the point Jacobians (linear part, LOCAL_WORLD_ALIGNED:
``v_point = J @ qd`` in world axes) of every sensor and the TCP once per tick; the
accessors return copies, so a caller may keep them across ticks.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin

from common.config import Config, ConfigError
from common.robot_model import ur10_urdf_path
from controller import kernels as K

SENSOR_FRAME_PREFIX = "proxgate_board_"


def _frame_rotation(normal: np.ndarray) -> np.ndarray:
    """A rotation whose z axis is ``normal`` (unit); x and y complete a right-handed frame."""
    z = normal / np.linalg.norm(normal)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


class Kinematics:
    """Forward kinematics and point Jacobians of the TCP and every sensor board."""

    def __init__(self, cfg: Config, urdf: str | Path | None = None) -> None:
        self.urdf_path = Path(urdf) if urdf is not None else ur10_urdf_path()
        model = pin.buildModelFromUrdf(str(self.urdf_path))
        self.joint_names: tuple[str, ...] = tuple(model.names[1:])
        if model.nq != 6 or model.nv != 6:
            raise ValueError(f"{self.urdf_path}: expected a 6-joint arm, got nq={model.nq}")
        links = [f.name for f in model.frames if f.type == pin.FrameType.BODY]
        self.link_names: tuple[str, ...] = tuple(links)

        tcp = cfg.controller.tcp_frame
        if not model.existFrame(tcp):
            names = [f.name for f in model.frames]
            raise ConfigError(cfg.path, "controller.tcp_frame",
                              f"a frame of {self.urdf_path.name}: one of {names}", tcp)

        self.board_ids: tuple[int, ...] = tuple(b.id for b in cfg.boards)
        self.board_index: dict[int, int] = {bid: i for i, bid in enumerate(self.board_ids)}
        sensor_fids: list[int] = []
        for i, b in enumerate(cfg.boards):
            if b.link not in links or not model.existFrame(b.link, pin.FrameType.BODY):
                raise ConfigError(cfg.path, f"boards[{i}].link",
                                  f"a link of {self.urdf_path.name}: one of {links}", b.link)
            link_fid = model.getFrameId(b.link, pin.FrameType.BODY)
            link = model.frames[link_fid]
            local = pin.SE3(_frame_rotation(np.asarray(b.normal, dtype=float)),
                            np.asarray(b.position, dtype=float))
            fr = pin.Frame(f"{SENSOR_FRAME_PREFIX}{b.id}", link.parentJoint, link_fid,
                           link.placement * local, pin.FrameType.OP_FRAME)
            sensor_fids.append(model.addFrame(fr))

        self.model = model
        self.data = model.createData()
        self.tcp_frame = tcp
        self._tcp_fid = model.getFrameId(tcp)
        self._sensor_fids = tuple(sensor_fids)

        self.q_lower: np.ndarray = np.array(model.lowerPositionLimit, dtype=float)
        self.q_upper: np.ndarray = np.array(model.upperPositionLimit, dtype=float)
        self.qd_max: np.ndarray = np.array(model.velocityLimit, dtype=float)
        self.effort_max: np.ndarray = np.array(model.effortLimit, dtype=float)

        # Per tick the points are placed from their parent joints' placements and the
        # Jacobians built from data.J (world frame) with a few batched numpy operations for
        # all points at once: a pinocchio frame query per point costs more in Python
        # overhead than the whole batch.  Row 0 is the TCP, rows 1.. the sensors.
        fids = (self._tcp_fid, *sensor_fids)
        joints = sorted({model.frames[f].parentJoint for f in fids})
        self._joints = tuple(joints)
        self._row_group = np.array([joints.index(model.frames[f].parentJoint) for f in fids],
                                   dtype=np.int64)
        self._p_loc = np.zeros((len(fids), 3))
        self._r_loc = np.zeros((len(fids), 3, 3))
        self._mask = np.zeros((len(fids), model.nv))  # 1: the joint moves this frame
        for row, fid in enumerate(fids):
            fr = model.frames[fid]
            self._p_loc[row] = fr.placement.translation
            self._r_loc[row] = fr.placement.rotation
            for j in model.supports[fr.parentJoint]:
                if j > 0:
                    self._mask[row, model.joints[j].idx_v] = 1.0
        self._q = np.zeros(6)
        self._h = np.zeros((len(joints), 4, 4))
        self._p = np.zeros((len(fids), 3))     # world positions
        self._r = np.zeros((len(fids), 3, 3))  # world orientations
        self._J = np.zeros((len(fids), 3, 6))  # linear LOCAL_WORLD_ALIGNED Jacobians
        self._valid = False

    @property
    def n_boards(self) -> int:
        return len(self._sensor_fids)

    def update(self, q: np.ndarray) -> None:
        """Forward kinematics and Jacobians for joint positions ``q`` (6,) [rad]."""
        q = np.asarray(q, dtype=float)
        if q.shape != (6,) or not all(map(math.isfinite, q.tolist())):
            raise ValueError(f"q: expected 6 finite joint positions, got {q!r}")
        data = self.data
        pin.computeJointJacobians(self.model, data, q)  # includes forwardKinematics
        omi = data.oMi
        h = self._h
        for g, j in enumerate(self._joints):
            h[g] = omi[j].homogeneous
        K.points_and_jacobians(h, self._row_group, self._p_loc, self._r_loc, data.J,
                               self._mask, self._p, self._r, self._J)
        self._q[:] = q
        self._valid = True

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions (P, 3), orientations (P, 3, 3), Jacobians (P, 3, 6)) of the TCP (row
        0) and the sensors (rows 1..): the arrays themselves, not copies, overwritten by
        the next ``update`` (the control tick's path; the accessors below copy)."""
        self._check()
        return self._p, self._r, self._J

    def _check(self) -> None:
        if not self._valid:
            raise RuntimeError("Kinematics.update(q) has not been called")

    @property
    def q(self) -> np.ndarray:
        """Joint positions of the last ``update``."""
        self._check()
        return self._q.copy()

    def tcp_position(self) -> np.ndarray:
        """TCP position (3,) in the world (URDF ``world``) frame [m]."""
        self._check()
        return self._p[0].copy()

    def tcp_rotation(self) -> np.ndarray:
        """TCP orientation (3, 3) in the world frame."""
        self._check()
        return self._r[0].copy()

    def tcp_jacobian(self) -> np.ndarray:
        """Linear TCP Jacobian (3, 6), world axes: v_tcp = J @ qd."""
        self._check()
        return self._J[0].copy()

    def sensor_positions(self) -> np.ndarray:
        """Sensor points (n_boards, 3) in the world frame [m], rows in ``board_ids`` order."""
        self._check()
        return self._p[1:].copy()

    def sensor_normals(self) -> np.ndarray:
        """Outward unit normals (n_boards, 3) in the world frame (z axes of the frames)."""
        self._check()
        return self._r[1:, :, 2].copy()

    def sensor_jacobians(self) -> np.ndarray:
        """Linear point Jacobians (n_boards, 3, 6), world axes: v_i = J_i @ qd."""
        self._check()
        return self._J[1:].copy()

    def frame_placement(self, name: str) -> pin.SE3:
        """World placement of any model frame (link, joint or sensor frame) at the last q.

        Slow path (a pinocchio frame query), for tests and tools, not the control tick.
        """
        self._check()
        if not self.model.existFrame(name):
            raise KeyError(name)
        return pin.updateFramePlacement(self.model, self.data, self.model.getFrameId(name))

    def frame_jacobian(self, name: str) -> np.ndarray:
        """pinocchio's linear LOCAL_WORLD_ALIGNED Jacobian (3, 6) of a frame (slow path)."""
        self._check()
        if not self.model.existFrame(name):
            raise KeyError(name)
        fid = self.model.getFrameId(name)
        pin.updateFramePlacement(self.model, self.data, fid)
        return np.array(pin.getFrameJacobian(self.model, self.data, fid,
                                             pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3])

    def tcp_twist_jacobian(self, local: bool = False) -> np.ndarray:
        """pinocchio's 6-D Jacobian (6, 6) of the TCP frame at the last q: rows (v, omega)
        of the frame's origin, in world axes (``LOCAL_WORLD_ALIGNED``) or, ``local``, in
        the TCP frame's own axes (``LOCAL``).  For a streamed twist reference."""
        self._check()
        fid = self.model.getFrameId(self.tcp_frame)
        pin.updateFramePlacement(self.model, self.data, fid)
        rf = pin.ReferenceFrame.LOCAL if local else pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        return np.array(pin.getFrameJacobian(self.model, self.data, fid, rf))

    def sensor_frame_name(self, board_id: int) -> str:
        return f"{SENSOR_FRAME_PREFIX}{board_id}"
