"""Sensor coverage (proxgate.eval.coverage): the cone test by hand-placed geometry, area-
uniform surface samples on a cube, and optimised boards that lie on their link's real
collision surface (pybullet's closest points) and see more than the shipped layout."""

from __future__ import annotations

import numpy as np
import pybullet as pb
import pytest

from common import config
from proxgate.eval import coverage as cov
from robot_iface.pybullet_arm import SimArm


def _cube() -> np.ndarray:
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4),
             (1, 5, 7, 3)]  # outward winding
    tris = []
    for a, b, c, d in faces:
        tris += [[v[a], v[b], v[c]], [v[a], v[c], v[d]]]
    return np.array(tris)


def test_cube_samples_are_on_its_faces_with_outward_normals_and_area_6():
    p, n, area = cov.sample_surface(_cube(), 3000, np.random.default_rng(0))
    assert area == pytest.approx(6.0)
    on_face = np.isclose(p, 0.0) | np.isclose(p, 1.0)
    assert on_face.any(axis=1).all()
    assert (np.sum(n * (p - 0.5), axis=1) > 0).all()  # outward
    # uniform by area: each face about 1/6 of the samples
    counts = [np.sum(np.isclose(p[:, k], s)) for k in range(3) for s in (0.0, 1.0)]
    assert min(counts) > 3000 / 6 * 0.8


def test_covered_is_the_board_cone_and_range():
    # one link at the origin (identity frame), one board at the origin facing +x, range
    # 0.2 m, 45 degrees; surface points facing +x at x = 0 and lateral offset y
    frames = np.tile(np.eye(4), (1, len(cov.LINKS), 1, 1))
    ys = np.array([0.0, 0.09, 0.11, 0.3])
    surf = cov.Surface(np.zeros(4, int), np.c_[np.zeros(4), ys, np.zeros(4)],
                       np.tile([1.0, 0.0, 0.0], (4, 1)), {})
    c = cov.covered(frames, surf, np.array([0]), np.zeros((1, 3)), np.array([[1.0, 0, 0]]),
                    d_m=0.1, range_m=0.2)[0, 0]
    # probe at (0.1, y): inside the cone when y <= 0.1 (45 deg), within range 0.2
    assert c.tolist() == [True, True, False, False]
    far = cov.covered(frames, surf, np.array([0]), np.zeros((1, 3)), np.array([[1.0, 0, 0]]),
                      d_m=0.25, range_m=0.2)[0, 0]
    assert not far.any()


def test_optimised_boards_sit_on_their_links_and_see_more():
    cfg = config.load()
    surf = cov.arm_surface(600, seed=3)
    bl = np.array([cov.LINKS.index(b.link) for b in cfg.boards])
    bp = np.array([b.position for b in cfg.boards], float)
    bn = np.array([b.normal for b in cfg.boards], float)
    poses = [cfg.trajectory.waypoints[0], cfg.trajectory.waypoints[-1]]
    with SimArm(cfg) as arm:
        p, n, before, after = cov.optimise(arm, poses, surf, bl, bp, bn, 0.2, candidates=60,
                                           passes=1)
        assert after > before
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
        arm.reset(poses[0])
        probe = pb.createCollisionShape(pb.GEOM_SPHERE, radius=0.001,
                                        physicsClientId=arm.client)
        for i, b in enumerate(cfg.boards):
            pos, rot = arm._link_frame(arm.link_index[b.link])
            w = pos + rot @ p[i]
            body = pb.createMultiBody(0, probe, basePosition=w.tolist(),
                                      physicsClientId=arm.client)
            pts = pb.getClosestPoints(body, arm.robot, 0.05,
                                      linkIndexB=arm.link_index[b.link],
                                      physicsClientId=arm.client)
            assert pts and abs(min(q[8] for q in pts) + 0.001) < 0.003, (b.id, pts[:1])
            pb.removeBody(body, physicsClientId=arm.client)
        same = {}
        for i, b in enumerate(cfg.boards):
            for j in same.get(b.link, []):
                assert np.linalg.norm(p[i] - p[j]) >= cov.MIN_SPACING_M - 1e-9
            same.setdefault(b.link, []).append(i)
