"""Reference trajectory: TCP speed bound, joint limits, timing by hand, table lookups."""

from __future__ import annotations

import numpy as np
import pytest

from common import config
from controller import trajectory as T
from controller.kinematics import Kinematics
from controller.trajectory import JointTrajectory

QD_MAX = np.array([2.16, 2.16, 3.15, 3.2, 3.2, 3.2])


@pytest.fixture(scope="module")
def kin() -> Kinematics:
    return Kinematics(config.load())


def points_of(kin: Kinematics):
    def fn(q: np.ndarray) -> np.ndarray:
        kin.update(q)
        return np.vstack([kin.tcp_position()[None], kin.sensor_positions()])
    return fn


def still(q: np.ndarray) -> np.ndarray:
    return np.zeros((1, 3))


def test_joint_limited_move_is_a_trapezoid_by_hand() -> None:
    # One joint, 1 rad; no TCP motion (points fixed): joint limits alone.  Cruise speed
    # 0.5 * 2 = 1 rad/s, acceleration 0.5 * 4 = 2 rad/s^2: T = d / v + v / a = 1.5 s.
    wp = [[0.0] * 6, [1.0, 0, 0, 0, 0, 0]]
    tr = JointTrajectory(wp, still, 0.3, 2.0, 4.0, 100.0)
    assert tr.duration == pytest.approx(1.5, rel=2e-3)
    mid = tr.sample(0.75)
    assert mid.qd[0] == pytest.approx(1.0, rel=1e-3)
    assert mid.q[0] == pytest.approx(0.5, abs=2e-3)
    assert tr.sample(0.25).qdd[0] == pytest.approx(2.0, rel=1e-6)
    assert tr.sample(1.4).qdd[0] == pytest.approx(-2.0, rel=1e-6)


def test_short_move_is_a_triangle_by_hand() -> None:
    # 0.1 rad never reaches cruise (v^2 / a = 0.5 rad): T = 2 sqrt(d / a) = 0.447 s
    tr = JointTrajectory([[0.0] * 6, [0.1, 0, 0, 0, 0, 0]], still, 0.3, 2.0, 4.0, 100.0)
    assert tr.duration == pytest.approx(2 * np.sqrt(0.1 / 2.0), rel=1e-6)


def test_tcp_speed_bounded_and_reached(kin: Kinematics) -> None:
    cfg = config.load()
    wps = [list(cfg.trajectory.waypoints[0]), list(cfg.trajectory.waypoints[1]),
           [0.6, -1.4, 1.5, -1.9, -1.571, 0.3]]
    for vmax in (0.3, 1.0):
        tr = JointTrajectory(wps, points_of(kin), vmax, QD_MAX, 8.0, 2.5)
        dt = 1e-3
        ts = np.arange(0.0, tr.duration + dt, dt)
        x = []
        for t in ts:
            kin.update(tr.sample(t).q)        # exact FK at the reference, not the table
            x.append(kin.tcp_position())
        v = np.linalg.norm(np.diff(np.array(x), axis=0), axis=1) / dt
        assert v.max() <= vmax * 1.002
        if vmax == 0.3:
            assert v.max() >= 0.97 * vmax     # not needlessly slow
        qd = np.array([tr.sample(t).qd for t in ts])
        assert np.all(np.abs(qd) <= T.JOINT_SPEED_FRACTION * QD_MAX + 1e-9)
        qdd = np.diff(qd, axis=0) / dt
        assert np.all(np.abs(qdd) <= T.JOINT_ACCEL_FRACTION * 8.0 * 1.001 + 1e-6)


def test_starts_and_ends_at_rest_on_the_waypoints(kin: Kinematics) -> None:
    cfg = config.load()
    wps = cfg.trajectory.waypoints
    tr = JointTrajectory(wps, points_of(kin), 0.3, QD_MAX, 8.0, 2.5, dwell_s=0.5)
    a, b = tr.sample(0.0), tr.sample(tr.duration)
    assert np.allclose(a.q, wps[0]) and np.allclose(b.q, wps[-1])
    assert not a.qd.any() and not b.qd.any()
    assert b.done and not a.done
    assert tr.sample(tr.duration + 10.0).q == pytest.approx(np.array(wps[-1]))
    # the dwell holds the last waypoint for 0.5 s before the end
    hold = tr.sample(tr.duration - 0.25)
    assert np.allclose(hold.q, wps[-1]) and not hold.qd.any()
    assert tr.arrivals[1] == pytest.approx(tr.duration - 0.5)
    assert tr.waypoints_reached(tr.arrivals[1] - 0.01) == 0
    assert tr.waypoints_reached(tr.arrivals[1]) == 1


def test_table_points_follow_fk_and_their_velocity(kin: Kinematics) -> None:
    cfg = config.load()
    fn = points_of(kin)
    tr = JointTrajectory(cfg.trajectory.waypoints, fn, 0.3, QD_MAX, 8.0, 2.5)
    for t in np.linspace(0.05, tr.duration - 0.05, 17):
        r = tr.sample(t)
        assert np.abs(r.points - fn(r.q)).max() < 1e-4   # interpolation error
        h = 1e-4
        fd = (tr.sample(t + h).points - tr.sample(t - h).points) / (2 * h)
        assert np.abs(r.points_vel - fd).max() < 5e-3
        kin.update(r.q)
        assert r.points_vel[0] == pytest.approx(kin.tcp_jacobian() @ r.qd, abs=5e-3)


def test_repeated_waypoints_and_single_pose() -> None:
    wp = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    tr = JointTrajectory([wp, wp, wp], still, 0.3, QD_MAX, 8.0, 2.5)
    assert tr.duration == 0.0
    assert tr.sample(3.0).q == pytest.approx(np.array(wp))
    assert tr.waypoints_reached(0.0) == 2
    tr = JointTrajectory([wp], still, 0.3, QD_MAX, 8.0, 2.5)
    assert tr.sample(1.0).done


@pytest.mark.parametrize("kw", [
    {"waypoints": [[0.0] * 5, [0.0] * 5]},
    {"waypoints": [[0.0] * 6, [np.nan] * 6]},
    {"max_tcp_speed": 0.0},
    {"qd_max": [0.0] * 6},
    {"dwell_s": -1.0},
])
def test_bad_arguments_rejected(kw: dict) -> None:
    args = {"waypoints": [[0.0] * 6, [0.5] * 6], "points_fn": still, "max_tcp_speed": 0.3,
            "qd_max": QD_MAX, "qdd_max": 8.0, "max_tcp_accel": 2.5}
    args.update(kw)
    with pytest.raises(ValueError):
        JointTrajectory(**args)


def test_bad_points_fn_rejected() -> None:
    with pytest.raises(ValueError):
        JointTrajectory([[0.0] * 6, [0.5] * 6], lambda q: np.full((2, 3), np.nan), 0.3,
                        QD_MAX, 8.0, 2.5)


def test_a_start_pose_a_hair_off_the_first_waypoint_adds_no_dwell(kin: Kinematics) -> None:
    """A held arm drifts ~1e-5 rad while the controller waits for its inputs; planning from
    there must not add a segment of that drift and a whole dwell before the task starts
    (it once made every simulated run stand still for 0.3 s more)."""
    wps = [np.array([-0.5, -1.4, 2.2, -2.371, -1.571, 0.0]),
           np.array([-0.5, -1.6, 1.9, -1.871, -1.571, 0.0])]
    q = wps[0] + np.array([1e-5, -2e-5, 1e-5, 0.0, 0.0, 0.0])
    tr = JointTrajectory([q, *wps], points_of(kin), 0.3, QD_MAX, 8.0, 2.5, dwell_s=0.3)
    assert tr.arrivals[1] == 0.0
    assert np.max(np.abs(tr.sample(0.05).qd)) > 0.0  # moving at once, not dwelling
