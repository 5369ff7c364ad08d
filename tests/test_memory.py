"""Obstacle memory, whole-link constraints and stopping distance (issue 11), unit level.

References independent of the code under test: brute-force sampling of the sensor's
field cap, the UR10's collision meshes (example-robot-data's STL files), finite
differences of pinocchio's forward kinematics, and a 1-D braking simulation.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import config
from common.robot_model import ur10_urdf_path
from controller import ssd
from controller.kinematics import Kinematics
from controller.links import CAPSULES, LinkConstraints
from controller.memory import (
    ALL_CLEARED,
    CLEAR_HOLD_S,
    COVER_RADIUS_PER_D,
    COVER_RINGS,
    EXTENT_M,
    HUMAN,
    METAL,
    N_SAMPLES,
    PLASTIC,
    ObstacleMemory,
    cap_distance,
    cover_samples,
)
from controller.qp import SafetyLimits

CFG = config.load()
KIN = Kinematics(CFG)
COS45 = SIN45 = math.sqrt(0.5)


def _cap_samples(p: np.ndarray, n: np.ndarray, d: float, k: int = 120) -> np.ndarray:
    """Points of the cap {p + d u : angle(u, n) <= 45 deg}, densely."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b = np.cross(n, a)
    b /= np.linalg.norm(b)
    c = np.cross(n, b)
    th = np.linspace(0.0, math.pi / 4, k)[:, None]
    ph = np.linspace(0.0, 2 * math.pi, 2 * k, endpoint=False)[None, :]
    u = (np.cos(th)[..., None] * n + np.sin(th)[..., None]
         * (np.cos(ph)[..., None] * b + np.sin(ph)[..., None] * c))
    return (p + d * u).reshape(-1, 3)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-0.4, 0.4), min_size=3, max_size=3),
       st.lists(st.floats(-1, 1), min_size=3, max_size=3), st.floats(0.02, 0.2))
def test_cap_distance_matches_brute_force(x, nraw, d):
    n = np.asarray(nraw, float)
    if np.linalg.norm(n) < 0.1:
        n = np.array([0.0, 0.0, 1.0])
    n /= np.linalg.norm(n)
    p = np.zeros(3)
    x = np.asarray(x, float)
    u = np.empty(3)
    got = cap_distance(x, p, n, d, COS45, SIN45, u)
    pts = _cap_samples(p, n, d)
    ref = float(np.min(np.linalg.norm(pts - x, axis=1)))
    # the sampling's spacing (d pi / 4 / 120) bounds how far the reference can be above
    assert got <= ref + 1e-9
    assert got >= ref - 2 * d * math.pi / 4 / 119
    nearest = x + got * u
    assert np.min(np.linalg.norm(pts - nearest, axis=1)) < 0.01 * d + 1e-6


def _board(i: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    KIN.update(q)
    p, r, _ = KIN.arrays()
    return p[1:].copy(), r[1:, :, 2].copy()


def test_memory_keeps_an_obstacle_after_it_leaves_the_field_and_clears_when_seen_gone():
    mem = ObstacleMemory(11)
    P, N = _board(0, np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0]))
    d = np.full(11, np.inf)
    d[9] = 0.10
    mat = np.zeros(11, dtype=np.int64)
    mat[9] = METAL
    app = np.zeros(11)
    assert mem.update(0.0, P, N, d, mat, app) == 1
    x = P[9] + 0.10 * N[9]
    # the board turns away (its field no longer holds the point): still remembered
    N2 = N.copy()
    N2[9] = -N[9]
    assert mem.update(1.0, P, N2, np.full(11, np.inf), mat, app) == 1
    gap, e = mem.distance(x)
    assert e >= 0 and gap == pytest.approx(-mem.uncertainty[e] - EXTENT_M, abs=1e-9)
    assert mem.uncertainty[e] == pytest.approx(0.003, rel=1e-6)   # 1 s of metal growth
    # a board looking at the place from 150 mm that reads clear shows it gone
    P3 = P.copy()
    P3[0] = x - 0.15 * N[9]
    N3 = N2.copy()
    N3[0] = N[9]
    assert mem.update(1.1, P3, N3, np.full(11, np.inf), mat, app) == 0
    assert mem.status()["memory_cleared"] == 1


@pytest.mark.parametrize("move, reading, cleared", [
    ("none", math.inf, True),         # the same board, where it was, reads nothing: gone
    ("back 10 mm", 0.19, True),       # from 10 mm back it reads something beyond: gone
    ("none", 0.121, False),           # something just within the cap's margin: kept
    ("side 5 mm", math.inf, False),   # its own motion carried the rim out of its field
    ("turn 5 deg", math.inf, False),  # likewise, turned
    ("side 50 mm", math.inf, False),  # not the same field at all
])
def test_the_board_that_saw_it_clears_it_from_where_it_saw_it(move, reading, cleared):
    """docs/controller.md, "Obstacle memory": an obstacle taken away in front of a board
    that stays put is cleared by that board's clear reading (the cap's rim lies on its
    field's boundary, which the sample-point rule alone never counts as covered); a board
    that moved so that the cap is no longer all in its field clears nothing that way."""
    mem = ObstacleMemory(11)
    P, N = _board(0, np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0]))
    d = np.full(11, np.inf)
    d[9] = 0.10
    mat = np.full(11, METAL, dtype=np.int64)
    mem.update(0.0, P, N, d, mat, np.zeros(11))
    side = np.cross(N[9], [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    P2, N2 = P.copy(), N.copy()
    if move == "back 10 mm":
        P2[9] = P[9] - 0.01 * N[9]
    elif move.startswith("side"):
        P2[9] = P[9] + side * (0.005 if move == "side 5 mm" else 0.05)
    elif move == "turn 5 deg":
        a = math.radians(5.0)
        N2[9] = math.cos(a) * N[9] + math.sin(a) * side
    d2 = np.full(11, np.inf)
    d2[9] = reading
    mem.update(0.5, P2, N2, d2, mat, np.zeros(11))
    assert mem.status()["memory_cleared"] == 0   # not before it has held CLEAR_HOLD_S
    n_left = mem.update(0.5 + CLEAR_HOLD_S, P2, N2, d2, mat, np.zeros(11))
    # a reading within the detection limit is stored as an entry of its own: count the
    # old one, cleared or not
    assert (mem.status()["memory_cleared"] >= 1) == cleared, (move, mem.status())
    assert n_left >= (0 if cleared else 1)


@pytest.mark.parametrize("speed_m_s", [0.02, 0.1, 0.5])
def test_a_board_moving_past_an_object_at_its_rim_does_not_clear_it(speed_m_s):
    """An object seen at the rim of a board's field leaves the field as the board moves
    on sideways; the board's clear reading (exact field model) then says nothing of it,
    and the entry stays.  (Clearing at once cleared it, and the arm drove into the
    object: seed 7301, scene 324.)"""
    mem = ObstacleMemory(11)
    P, N = _board(0, np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0]))
    n = N[9]
    side = np.cross(n, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    obj = P[9] + 0.1 * (COS45 * n + SIN45 * side) * (1.0 - 1e-9)
    mat = np.full(11, METAL, dtype=np.int64)
    dist = _field_reading(P, N, obj)
    dist[np.arange(11) != 9] = np.inf
    assert dist[9] == pytest.approx(0.1)
    mem.update(0.0, P, N, dist, mat, np.zeros(11))
    for k in range(1, 126):   # 1 s at 125 Hz, moving away from the object's side
        P2 = P.copy()
        P2[9] = P[9] - speed_m_s * k * 0.008 * side
        dist2 = _field_reading(P2, N, obj)
        dist2[np.arange(11) != 9] = np.inf
        assert dist2[9] == math.inf
        mem.update(k * 0.008, P2, N, dist2, mat, np.zeros(11))
        assert mem.n_active == 1 and mem.status()["memory_cleared"] == 0, k


def test_a_board_that_reads_the_obstacle_closer_does_not_clear_it():
    mem = ObstacleMemory(11)
    P, N = _board(0, np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0]))
    d = np.full(11, np.inf)
    d[9] = 0.10
    mat = np.full(11, HUMAN, dtype=np.int64)
    mem.update(0.0, P, N, d, mat, np.zeros(11))
    N2 = N.copy()
    N2[9] = -N[9]
    d2 = np.full(11, np.inf)
    d2[0] = 0.05   # board 1 sees something nearer than the remembered place
    P2 = P.copy()
    P2[0] = P[9] + 0.10 * N[9] - 0.15 * N[9]
    N2[0] = N[9]
    mem.update(0.05, P2, N2, d2, mat, np.zeros(11))
    assert mem.status()["memory_cleared"] == 0


def _field_reading(P: np.ndarray, N: np.ndarray, obj: np.ndarray) -> np.ndarray:
    """What each board reads of one object point: its distance when the point is in the
    board's 45-degree field and range (the field model of robot_iface/sensing.py, exact,
    without rays), else nothing."""
    w = obj - P
    rho = np.linalg.norm(w, axis=1)
    inside = (np.einsum("ij,ij->i", w, N) >= COS45 * rho) & (rho < 0.2)
    return np.where(inside, rho, np.inf)


def test_cover_samples_cover_the_cap():
    """Every point of a cap is within COVER_RADIUS_PER_D d of a cover point (sampled)."""
    cov = cover_samples(COVER_RINGS, math.pi / 4)
    assert len(cov) == N_SAMPLES
    n = np.array([0.0, 0.0, 1.0])
    S = np.array([[math.sin(a) * math.cos(b), math.sin(a) * math.sin(b), math.cos(a)]
                  for a, b in cov])
    pts = _cap_samples(np.zeros(3), n, 1.0, k=60)
    far = np.min(np.linalg.norm(pts[:, None, :] - S[None], axis=2), axis=1).max()
    assert far <= COVER_RADIUS_PER_D


def _sweep_about_a_kept_object(d: float, polar: float, azimuth: float, seed: int,
                               material: int) -> bool:
    """Board 10 sees an object point at distance d (polar, azimuth on its cap); the object
    stays.  Every board then sweeps about it (random poses near the object, each board
    reading what the exact field model gives of the object).  Asserts that the memory
    keeps the entry; returns whether the boards cleared any part of its cap."""
    mem = ObstacleMemory(11)
    P, N = _board(0, np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0]))
    n = N[9]
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    u = math.cos(polar) * n + math.sin(polar) * (math.cos(azimuth) * a
                                                 + math.sin(azimuth) * b)
    obj = P[9] + d * u
    mat = np.full(11, material, dtype=np.int64)
    dist = _field_reading(P, N, obj)
    dist[np.arange(11) != 9] = np.inf
    assert mem.update(0.0, P, N, dist, mat, np.zeros(11)) == 1
    # from now on only clearing is under test: what the boards see again is not stored
    mem.d_lim = 1e-6
    rng = np.random.default_rng(seed)
    cleared_some = False
    # a person's entry is dropped at 0.6 s (its uncertainty bound), metal's kept: the
    # ticks stay within the person's
    for k in range(1, 59 if material == HUMAN else 150):
        # boards scattered within 0.25 m of the object, looking near it
        P2 = obj + rng.uniform(-0.25, 0.25, (11, 3))
        look = obj + rng.uniform(-0.15, 0.15, (11, 3)) - P2
        N2 = look / np.linalg.norm(look, axis=1)[:, None]
        dist2 = _field_reading(P2, N2, obj)
        mem.update(0.01 * k, P2, N2, dist2, mat, np.zeros(11))
        assert mem.n_active == 1, f"shown gone at tick {k}: {mem.status()}"
        cleared_some = cleared_some or int(mem.cleared[0]) != 0
    return cleared_some


@settings(max_examples=40, deadline=None)
@given(st.floats(0.04, 0.19), st.floats(0.0, 0.998 * math.pi / 4), st.floats(0.0, 2 * math.pi),
       st.integers(0, 2**31 - 1), st.sampled_from([METAL, HUMAN]))
def test_an_object_still_there_is_never_shown_gone(d, polar, azimuth, seed, material):
    """The object stands at an unknown point of the cap: whatever the boards saw clear
    around it, the memory must keep the entry.  Checked against the field geometry, not
    the memory's own sampling.  (The five-point rule failed this: the object stood
    between the points, each seen clear.)"""
    _sweep_about_a_kept_object(d, polar, azimuth, seed, material)


@pytest.mark.parametrize("material", [METAL, HUMAN])
def test_the_sweep_does_clear_parts_of_the_cap(material):
    """The sweep above is not passed by a memory that never clears anything: the boards
    do clear parts of the cap while the entry stays."""
    assert any(_sweep_about_a_kept_object(0.12, 0.3, 1.0, seed, material)
               for seed in range(5))


def _cover_bits_by_brute_force(mem: ObstacleMemory, e: int, P: np.ndarray, N: np.ndarray,
                               dist: np.ndarray, unc: float) -> int:
    """The cover points of entry ``e`` that some board shows clear this tick, every board
    tried (no "near" list): the rule of controller/memory.py, each point's ball
    (uncertainty + COVER_RADIUS_PER_D d) inside the board's field and its reading beyond
    the ball by CLEAR_MARGIN_M."""
    p, n, d = mem.p[e], mem.n[e], float(mem.d[e])
    a0, a1, a2 = (1.0, 0.0, 0.0) if abs(n[0]) < 0.9 else (0.0, 1.0, 0.0)
    b = np.cross([a0, a1, a2], n)
    b /= np.linalg.norm(b)
    c = np.cross(n, b)
    ball = unc + COVER_RADIUS_PER_D * d
    bits = 0
    for k, (pol, az) in enumerate(cover_samples(COVER_RINGS, math.pi / 4)):
        s = p + d * (math.cos(pol) * n + math.sin(pol) * (math.cos(az) * b + math.sin(az) * c))
        for j in range(len(P)):
            w = s - P[j]
            wn, rho = float(w @ N[j]), float(np.linalg.norm(w))
            reach = rho + ball + 0.02
            if wn <= 0.0 or rho < 0.03 or reach >= mem.range_m or not dist[j] > reach:
                continue
            sb = ball / rho
            if sb < SIN45 and wn >= (COS45 * math.sqrt(1.0 - sb * sb) + SIN45 * sb) * rho:
                bits |= 1 << k
                break
    return bits


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_cover_points_cleared_equal_a_search_over_every_board(seed: int) -> None:
    """The cover loop tries only the boards whose reading can reach the cap (its near
    list): the points it clears must be those that trying every board clears."""
    rng = np.random.default_rng(seed)
    nb = 11
    n_e = int(rng.integers(1, 9))
    mem = ObstacleMemory(nb, capacity=n_e + nb)   # the readings stored evict nothing
    for e in range(n_e):
        nrm = rng.normal(size=3)
        mem.p[e] = rng.normal(0.0, 0.1, 3)
        mem.n[e] = nrm / np.linalg.norm(nrm)
        mem.d[e] = rng.uniform(0.03, 0.19)
        mem.t[e] = 0.0
        mem.material[e] = METAL          # slow growth: no time-out within the tick
        mem.board[e] = -1                 # no seeing board: the cover rule alone
        mem.active[e] = True
    # boards around the caps, facing them roughly, reading clear or something
    P = rng.normal(0.0, 0.2, (nb, 3))
    N = np.empty((nb, 3))
    for j in range(nb):
        o = mem.p[int(rng.integers(n_e))] + rng.normal(0.0, 0.05, 3)
        v = o - P[j] + rng.normal(0.0, 0.05, 3)
        N[j] = v / np.linalg.norm(v)
    dist = np.where(rng.random(nb) < 0.6, np.inf, rng.uniform(0.0, 0.25, nb))
    dist[dist >= 0.2] = np.inf            # nothing within the detection limit
    t = 0.01
    unc = t * 0.003                       # metal's growth
    want = [_cover_bits_by_brute_force(mem, e, P, N, dist, unc) for e in range(n_e)]
    mem.update(t, P, N, dist, np.zeros(nb, dtype=np.int64), np.zeros(nb))
    for e in range(n_e):
        got = ALL_CLEARED if not mem.active[e] else int(mem.cleared[e])
        assert got == (ALL_CLEARED if want[e] == ALL_CLEARED else want[e]), e


@pytest.mark.parametrize("material", [HUMAN, METAL])
def test_uncertainty_grows_by_material_and_times_out(material):
    mem = ObstacleMemory(11)
    P, N = _board(0, np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0]))
    d = np.full(11, np.inf)
    d[4] = 0.15
    mat = np.full(11, material, dtype=np.int64)
    mem.update(0.0, P, N, d, mat, np.zeros(11))
    away = -N
    gone_at = None
    for k in range(1, 4001):
        t = k * 0.01
        if mem.update(t, P, away, np.full(11, np.inf), mat, np.zeros(11)) == 0:
            gone_at = t
            break
    assert gone_at is not None
    # human: 0.2 m/s until the 0.12 m bound (0.6 s); metal: the 30 s timeout
    expect = 0.6 if material == HUMAN else 30.0
    assert gone_at == pytest.approx(expect, abs=0.011)


def test_memory_is_bounded_and_evicts_the_oldest():
    mem = ObstacleMemory(3, capacity=8)
    rng = np.random.default_rng(3)
    N = np.tile([0.0, 0.0, 1.0], (3, 1))
    for k in range(40):
        P = rng.uniform(-1, 1, (3, 3))
        mem.update(k * 0.01, P, N, np.full(3, 0.1), np.full(3, METAL, dtype=np.int64),
                   np.zeros(3))
    assert mem.n_active == 8 and int(mem.active.sum()) == 8
    assert mem.status()["memory_evicted"] == 40 * 3 - 8
    # the newest eight readings kept: 2 of t = 0.37, 3 each of 0.38 and 0.39
    np.testing.assert_allclose(np.sort(mem.t[mem.active]), [0.37] * 2 + [0.38] * 3 + [0.39] * 3)


def _load_stl(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    if raw[:5] == b"solid" and b"facet" in raw[:300]:
        v = [list(map(float, ln.split()[1:4])) for ln in raw.decode().splitlines()
             if ln.strip().startswith("vertex")]
        return np.array(v).reshape(-1, 3, 3)
    n = struct.unpack("<I", raw[80:84])[0]
    rec = np.frombuffer(raw[84:84 + 50 * n], dtype=np.dtype(
        [("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]))
    return rec["v"].astype(float)


def _densify(tris: np.ndarray, h: float = 0.01) -> np.ndarray:
    pts = [tris.reshape(-1, 3)]
    for T in tris:
        k = int(max(np.linalg.norm(T[1] - T[0]), np.linalg.norm(T[2] - T[0]),
                    np.linalg.norm(T[2] - T[1])) / h)
        if k < 1:
            continue
        a, b = np.meshgrid(np.arange(k + 1), np.arange(k + 1))
        m = a + b <= k
        pts.append(T[0] + (a[m] / k)[:, None] * (T[1] - T[0])
                   + (b[m] / k)[:, None] * (T[2] - T[0]))
    return np.vstack(pts)


def _seg_dist(v: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((v - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(v - (a + t[:, None] * ab), axis=1)


@pytest.mark.parametrize("link,mesh", [
    ("shoulder_link", "shoulder"), ("upper_arm_link", "upperarm"),
    ("forearm_link", "forearm"), ("wrist_1_link", "wrist1"), ("wrist_2_link", "wrist2"),
    ("wrist_3_link", "wrist3")])
def test_capsules_contain_the_collision_mesh(link, mesh):
    stl = ur10_urdf_path().parent.parent / "meshes" / "ur10" / "collision" / f"{mesh}.stl"
    pts = _densify(_load_stl(stl))
    caps = [(np.array(a), np.array(b), r) for lk, a, b, r in CAPSULES if lk == link]
    assert caps
    out = np.min(np.stack([_seg_dist(pts, a, b) - r for a, b, r in caps]), axis=0)
    assert out.max() <= 0.0


def test_link_rows_use_the_point_jacobian_of_the_closest_point():
    mem = ObstacleMemory(11)
    lc = LinkConstraints(KIN.model, mem)
    q = np.array([0.3, -1.6, 1.9, -1.871, -1.571, 0.2])
    P, N = _board(0, q)
    d = np.full(11, np.inf)
    d[9] = 0.12
    mat = np.zeros(11, dtype=np.int64)
    mat[9] = METAL
    mem.update(0.0, P, N, d, mat, np.zeros(11))
    G, h = np.zeros((20, 6)), np.zeros(20)
    k = lc.rows_into(KIN.data, np.zeros(6), 0.008, SafetyLimits().kernel_args(), G, h, 0)
    links = {lc.link_names[int(lc.row_link[r])] for r in range(k)}
    assert "wrist_2_link" in links and "wrist_1_link" in links   # boardless links too
    model, data = KIN.model, KIN.model.createData()
    for r in range(k):
        fid = model.getFrameId(lc.link_names[int(lc.row_link[r])], pin.FrameType.BODY)
        pin.framesForwardKinematics(model, data, q)
        x = lc.row_x[r].copy()
        x_loc = data.oMf[fid].actInv(x)
        Jfd = np.zeros((3, 6))
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = 1e-6
            pin.framesForwardKinematics(model, data, q + dq)
            Jfd[:, j] = (data.oMf[fid].act(x_loc) - x) / 1e-6
        # the row is u^T J_x with u the unit direction toward the remembered cap
        uu = np.empty(3)
        gap = cap_distance(x, mem.p[0], mem.n[0], float(mem.d[0]), COS45, SIN45, uu)
        assert gap - EXTENT_M == pytest.approx(lc.row_dist[r], abs=1e-9)
        np.testing.assert_allclose(G[r], uu @ Jfd, atol=1e-5)
        if r == 0:  # the nearest pair's point Jacobian, for its eq. 16-17 speed limit
            np.testing.assert_allclose(lc.jx0, Jfd, atol=1e-5)
        # eq. 19's damper at that gap (metal stop distance 20 mm; 1 m/s at 200 mm, a
        # retreat of at most 0.1 m/s demanded), below the SSM bound
        v_a = max((lc.row_dist[r] - 0.02) / (0.2 - 0.02), -0.1)
        v_s = ssd.approach_limit(lc.row_dist[r] - 0.02, 0.003, ssd.LATENCY_S,
                                 ssd.STOP_DECEL_M_S2)
        assert h[r] == pytest.approx(min(v_a, v_s), abs=1e-9)


def _link_rows_by_brute_force(lc: LinkConstraints, mem: ObstacleMemory, influence: float
                              ) -> tuple[list[tuple[int, int, float]], float]:
    """The rows' (link, entry, gap) and the smallest gap, searched without any pruning:
    every capsule against every active entry at the three candidate points of the
    module docstring (the axis point nearest to the cap's centre, both ends)."""
    u = np.empty(3)
    pair: dict[tuple[int, int], float] = {}
    best = math.inf
    for link, a, b, r in lc.capsules_world(KIN.data):
        li = lc.link_names.index(link)
        ab = b - a
        for e in np.flatnonzero(mem.active).tolist():
            o = mem.p[e] + mem.d[e] * mem.n[e]
            ts = [0.0]
            if float(ab @ ab) > 1e-12:
                ts = [min(max(float((o - a) @ ab) / float(ab @ ab), 0.0), 1.0), 0.0, 1.0]
            for t in ts:
                dd = cap_distance(a + t * ab, mem.p[e], mem.n[e], float(mem.d[e]), mem.cos_h,
                                  mem.sin_h, u) - r - float(mem.uncertainty[e]) - mem.extent
                pair[(li, e)] = min(pair.get((li, e), math.inf), dd)
                best = min(best, dd)
    rows = sorted(((li, e, dd) for (li, e), dd in pair.items() if dd < influence),
                  key=lambda x: (x[2], x[0] * mem.capacity + x[1]))
    return rows[:lc.max_rows], best


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_link_rows_equal_a_search_without_pruning(seed: int) -> None:
    """The link kernel skips the points that cannot come under both the influence
    distance and the best gap so far (controller/links.py): its rows and its smallest
    gap must be those of the plain search, for memories of 1 to 48 entries of every
    material and uncertainty, near and far from random arm poses."""
    rng = np.random.default_rng(seed)
    mem = ObstacleMemory(11)
    lc = LinkConstraints(KIN.model, mem)
    KIN.update(rng.uniform(-2.8, 2.8, 6))
    caps = lc.capsules_world(KIN.data)
    spread = float(rng.choice([0.1, 0.25, 1.0]))  # 1 m: often nothing within influence
    for e in range(int(rng.integers(1, mem.capacity + 1))):
        _, a, b, _ = caps[int(rng.integers(len(caps)))]
        nrm = rng.normal(size=3)
        mem.p[e] = a + rng.uniform() * (b - a) + rng.normal(0.0, spread, 3)
        mem.n[e] = nrm / np.linalg.norm(nrm)
        mem.d[e] = rng.uniform(0.005, 0.2)
        mem.uncertainty[e] = rng.uniform(0.0, 0.12)
        mem.material[e] = int(rng.choice([HUMAN, METAL, PLASTIC]))
        mem.active[e] = True
    G, h = np.zeros((lc.max_rows, 6)), np.zeros(lc.max_rows)
    lim = SafetyLimits()
    k = lc.rows_into(KIN.data, np.zeros(6), 0.008, lim.kernel_args(), G, h, 0)
    rows, best = _link_rows_by_brute_force(lc, mem, lim.influence_mm / 1000.0)
    assert lc.min_gap == pytest.approx(best, abs=1e-9)
    assert k == len(rows)
    for r, (li, e, dd) in enumerate(rows):
        assert (int(lc.row_link[r]), int(lc.row_entry[r])) == (li, e)
        assert lc.row_dist[r] == pytest.approx(dd, abs=1e-9)


def _simulate_stop(d0: float, v: float, v_h: float, t_r: float, a: float) -> float:
    """Gap left [m] after the latency at speed v, then braking at a; obstacle at v_h."""
    dt = 1e-5
    gap, t, vv = d0, 0.0, v
    while vv > 0.0:
        gap -= (vv + v_h) * dt
        t += dt
        if t > t_r:
            vv -= a * dt
    return gap


@pytest.mark.parametrize("s,v_h", [(0.05, 0.0), (0.1, 0.0), (0.15, 0.3), (0.03, 0.2),
                                   (0.18, 1.0)])
def test_approach_limit_stops_exactly_at_the_separation(s, v_h):
    v = ssd.approach_limit(s, v_h, ssd.LATENCY_S, ssd.STOP_DECEL_M_S2)
    assert v > 0.0
    left = _simulate_stop(s, v, v_h, ssd.LATENCY_S, ssd.STOP_DECEL_M_S2)
    assert left == pytest.approx(0.0, abs=2e-4)
    assert _simulate_stop(s, 1.1 * v, v_h, ssd.LATENCY_S, ssd.STOP_DECEL_M_S2) < 0.0
    assert ssd.stopping_travel(v, v_h) == pytest.approx(s, rel=1e-9)


def test_approach_limit_is_zero_when_the_obstacle_alone_closes_the_gap():
    assert ssd.approach_limit(0.01, 0.5, 0.04, 2.5) == 0.0
    assert ssd.approach_limit(-0.01, 0.0, 0.04, 2.5) == 0.0
