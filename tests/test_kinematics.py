"""controller.kinematics: FK against the UR10 DH table, Jacobians, config errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import config
from common.config import ConfigError
from controller.kinematics import Kinematics

# UR10 DH parameters (Universal Robots; NOTES.md section 7)
D1, A2, A3, D4, D5, D6 = 0.1273, -0.612, -0.5723, 0.163941, 0.1157, 0.0922
DH_A = (0.0, A2, A3, 0.0, 0.0, 0.0)
DH_D = (D1, 0.0, 0.0, D4, D5, D6)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
# The DH base frame is the URDF's `base` link: base_link rotated by pi about z.
RZ_PI = np.diag([-1.0, -1.0, 1.0])


def dh_flange(q: np.ndarray) -> np.ndarray:
    """4x4 flange pose in the DH base frame: product of the standard DH transforms."""
    T = np.eye(4)
    for i in range(6):
        ct, st_ = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
        T = T @ np.array([
            [ct, -st_ * ca, st_ * sa, DH_A[i] * ct],
            [st_, ct * ca, -ct * sa, DH_A[i] * st_],
            [0.0, sa, ca, DH_D[i]],
            [0.0, 0.0, 0.0, 1.0],
        ])
    return T


@pytest.fixture(scope="module")
def cfg() -> config.Config:
    return config.load()


@pytest.fixture(scope="module")
def kin(cfg: config.Config) -> Kinematics:
    return Kinematics(cfg)


joint_q = st.lists(st.floats(-math.pi, math.pi, allow_nan=False), min_size=6, max_size=6)


def test_fk_zero_configuration_by_hand(kin: Kinematics) -> None:
    # q = 0: the arm lies stretched along -x of the DH base: x = a2 + a3, the wrist offsets
    # d4 (shoulder-to-wrist) and d6 (flange) along -y, and z = d1 - d5 (wrist 2 points down).
    kin.update(np.zeros(6))
    dh = np.array([A2 + A3, -(D4 + D6), D1 - D5])
    assert np.allclose(kin.tcp_position(), RZ_PI @ dh, atol=1e-9)
    assert np.allclose(kin.tcp_position(), [1.1843, 0.256141, 0.0116], atol=1e-9)


def test_fk_upright_configuration_by_hand(kin: Kinematics) -> None:
    # q = (0, -pi/2, 0, -pi/2, 0, 0): upper arm and forearm straight up, wrist 1 turned so
    # that wrist 2's offset d5 points up too; the flange points along -y (DH).
    kin.update(np.array([0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0]))
    dh = np.array([0.0, -(D4 + D6), D1 - A2 - A3 + D5])
    assert np.allclose(kin.tcp_position(), RZ_PI @ dh, atol=1e-9)


def test_fk_shoulder_pan_rotates_about_z(kin: Kinematics) -> None:
    # Only the base joint turned by pi/2: the q = 0 point rotated by pi/2 about z.
    kin.update(np.array([math.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0]))
    x0, y0, z0 = RZ_PI @ np.array([A2 + A3, -(D4 + D6), D1 - D5])
    assert np.allclose(kin.tcp_position(), [-y0, x0, z0], atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(joint_q)
def test_fk_matches_dh_table(q: list[float]) -> None:
    kin = _KIN
    qa = np.array(q)
    kin.update(qa)
    T = dh_flange(qa)
    assert np.allclose(kin.tcp_position(), RZ_PI @ T[:3, 3], atol=1e-9)
    assert np.allclose(kin.tcp_rotation(), RZ_PI @ T[:3, :3], atol=1e-9)


def _fd_jacobian(f, q: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = eps
        cols.append((f(q + dq) - f(q - dq)) / (2 * eps))
    return np.stack(cols, axis=-1)


@settings(max_examples=30, deadline=None)
@given(joint_q)
def test_sensor_and_tcp_jacobians_match_finite_differences(q: list[float]) -> None:
    kin = _KIN
    qa = np.array(q)

    def pts(x: np.ndarray) -> np.ndarray:
        kin.update(x)
        return np.vstack([kin.tcp_position()[None], kin.sensor_positions()])

    fd = _fd_jacobian(pts, qa)  # (12, 3, 6)
    kin.update(qa)
    assert np.allclose(kin.tcp_jacobian(), fd[0], atol=1e-7)
    assert np.allclose(kin.sensor_jacobians(), fd[1:], atol=1e-7)


@settings(max_examples=30, deadline=None)
@given(joint_q)
def test_batched_points_match_pinocchio_frames(q: list[float]) -> None:
    kin = _KIN
    kin.update(np.array(q))
    P, N, J = kin.sensor_positions(), kin.sensor_normals(), kin.sensor_jacobians()
    for b in _CFG.boards:
        i = kin.board_index[b.id]
        link = kin.frame_placement(b.link)
        # position and normal are given in the link frame and move with it
        assert np.allclose(P[i], link.act(np.array(b.position)), atol=1e-12)
        assert np.allclose(N[i], link.rotation @ np.array(b.normal), atol=1e-12)
        assert np.isclose(np.linalg.norm(N[i]), 1.0)
        assert np.allclose(J[i], kin.frame_jacobian(kin.sensor_frame_name(b.id)), atol=1e-12)
    assert np.allclose(kin.tcp_jacobian(), kin.frame_jacobian("tool0"), atol=1e-12)


def test_jacobian_columns_of_joints_beyond_the_link_are_zero(kin: Kinematics) -> None:
    kin.update(np.array([0.3, -1.2, 1.1, -0.5, 0.7, 0.2]))
    J = kin.sensor_jacobians()
    n_joints = {"upper_arm_link": 2, "forearm_link": 3, "wrist_3_link": 6}
    moved_by_last = dict.fromkeys(n_joints, 0.0)
    for b in _CFG.boards:
        k = n_joints[b.link]
        Ji = J[kin.board_index[b.id]]
        assert np.all(Ji[:, k:] == 0.0)
        moved_by_last[b.link] += float(np.linalg.norm(Ji[:, k - 1]))
    # (a point on the joint's own axis, like the end cap on wrist 3, has a zero column)
    assert all(v > 1e-3 for v in moved_by_last.values())


def test_limits_come_from_the_urdf(kin: Kinematics) -> None:
    assert np.allclose(kin.qd_max, [2.16, 2.16, 3.15, 3.2, 3.2, 3.2])
    assert np.allclose(kin.q_upper, [2 * math.pi] * 2 + [math.pi] + [2 * math.pi] * 3)
    assert np.allclose(kin.q_lower, -kin.q_upper)
    assert kin.board_ids == tuple(b.id for b in _CFG.boards)
    assert len(kin.board_ids) == 11


def test_accessors_return_copies(kin: Kinematics) -> None:
    kin.update(np.zeros(6))
    p = kin.sensor_positions()
    p[:] = 99.0
    J = kin.tcp_jacobian()
    J[:] = 99.0
    assert not np.any(kin.sensor_positions() == 99.0)
    assert not np.any(kin.tcp_jacobian() == 99.0)


def test_bad_joint_positions_are_rejected(kin: Kinematics) -> None:
    kin.update(np.zeros(6))
    before = kin.tcp_position()
    for bad in (np.full(6, np.nan), np.array([0.0, 0, 0, 0, 0, np.inf]), np.zeros(5)):
        with pytest.raises(ValueError):
            kin.update(bad)
    assert np.array_equal(kin.tcp_position(), before)


def test_accessors_before_update_raise(cfg: config.Config) -> None:
    with pytest.raises(RuntimeError):
        Kinematics(cfg).tcp_position()


def _write_config(tmp_path: Path, old: str, new: str) -> Path:
    text = config.DEFAULT_CONFIG.read_text()
    assert old in text
    p = tmp_path / "bad.yaml"
    p.write_text(text.replace(old, new, 1))
    return p


def test_unknown_link_is_a_config_error_naming_file_and_key(tmp_path: Path) -> None:
    p = _write_config(tmp_path, "{id: 4,  name: upper_arm_ny, link: upper_arm_link",
                      "{id: 4,  name: upper_arm_ny, link: upper_arm_lnk")
    cfg = config.load(p)
    with pytest.raises(ConfigError) as ei:
        Kinematics(cfg)
    e = ei.value
    assert e.file == str(p)
    assert e.key == "boards[3].link"
    assert e.got == "upper_arm_lnk"
    assert "forearm_link" in e.expected and "wrist_3_link" in e.expected
    assert str(p) in str(e) and "boards[3].link" in str(e)


def test_a_joint_name_is_not_a_link(tmp_path: Path) -> None:
    p = _write_config(tmp_path, "link: forearm_link,   position: [0.06, 0.0, 0.30]",
                      "link: elbow_joint,   position: [0.06, 0.0, 0.30]")
    with pytest.raises(ConfigError) as ei:
        Kinematics(config.load(p))
    assert ei.value.key == "boards[4].link"


def test_unknown_tcp_frame_is_a_config_error(tmp_path: Path) -> None:
    p = _write_config(tmp_path, "tcp_frame: tool0", "tcp_frame: tool9")
    with pytest.raises(ConfigError) as ei:
        Kinematics(config.load(p))
    assert ei.value.key == "controller.tcp_frame"
    assert ei.value.file == str(p)
    assert "tool0" in ei.value.expected


def test_sensor_frames_exist_in_the_model(kin: Kinematics) -> None:
    for bid in kin.board_ids:
        name = kin.sensor_frame_name(bid)
        assert kin.model.existFrame(name)
        assert kin.model.frames[kin.model.getFrameId(name)].type == pin.FrameType.OP_FRAME


_CFG = config.load()
_KIN = Kinematics(_CFG)
