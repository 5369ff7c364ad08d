"""Sensor coverage of the arm's surface, and an optimised board layout (pure but for FK).

The arm's surface is sampled uniformly by area on the convex hulls of the URDF's
collision meshes of the moving links (pybullet collides a moving link's STL as its convex
hull, so that is the surface the simulated obstacles touch).  A surface point p with outward normal
n is *covered at distance D* in a pose when a point of an obstacle D in front of it,
p + D n, lies in some board's field: within the board's range and within its cone
(``CONE_HALF_ANGLE_DEG``, the same 45 degrees the simulated boards cast their rays in).
The arm's own links are not treated as occluding (an upper bound on coverage).  Shares
are of the area, averaged over poses sampled along the task (the open-loop path of its
waypoints).

``optimise`` moves each board to a candidate position on its own link's surface (the
paper's counts per link stay: the board keeps its link), facing out along the surface
normal, at least ``MIN_SPACING_M`` from the other boards of its link and with free space
in front of it (nothing of the arm within ``FREE_FRONT_M`` along its normal in any task
pose), by coordinate ascent on the covered share at the detection distances.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.robot_model import ur10_urdf_path

LINKS = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link",
         "wrist_3_link")
CONE_HALF_ANGLE_DEG = 45.0
DISTANCES_MM = (50.0, 100.0, 150.0, 200.0)
OBJECTIVE_MM = (50.0, 100.0, 150.0)
MIN_SPACING_M = 0.06
FREE_FRONT_M = 0.03
BLIND_SHARE = 0.5


def read_stl(path: Path) -> np.ndarray:
    """Triangles (T, 3, 3) of a binary or ASCII STL file [file units]."""
    raw = path.read_bytes()
    if raw[:5] != b"solid" or b"facet" not in raw[:400]:
        n = int(np.frombuffer(raw, dtype="<u4", count=1, offset=80)[0])
        rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
        return np.frombuffer(raw, dtype=rec, count=n, offset=84)["v"].astype(float)
    vs = [float(x) for x in re.findall(rb"vertex\s+(\S+)\s+(\S+)\s+(\S+)", raw)
          for x in x]
    return np.array(vs, dtype=float).reshape(-1, 3, 3)


def link_meshes(urdf: Path | None = None) -> dict[str, np.ndarray]:
    """Collision triangles (T, 3, 3) [m] per moving link, in the link's URDF frame."""
    urdf = urdf or ur10_urdf_path()
    share = urdf.parents[4]
    text = urdf.read_text()
    out = {}
    for m in re.finditer(r'<link name="([^"]+)">(.*?)</link>', text, flags=re.S):
        name, body = m.group(1), m.group(2)
        if name not in LINKS:
            continue
        c = re.search(r'<collision>.*?<mesh filename="package://([^"]+)"(.*?)/>.*?</collision>',
                      body, flags=re.S)
        if c is None:
            continue
        scale = re.search(r'scale="([^"]+)"', c.group(2))
        tris = read_stl(share / c.group(1))
        if scale:
            tris = tris * np.array([float(x) for x in scale.group(1).split()])
        if "<origin" in c.group(0):
            raise ValueError(f"{urdf}: {name}: collision origins are not handled")
        out[name] = convex_hull(tris)
    return out


def convex_hull(tris: np.ndarray) -> np.ndarray:
    """The convex hull's triangles (outward winding) of a mesh: what pybullet collides
    with for a moving link's STL (it replaces a concave mesh by its hull)."""
    from scipy.spatial import ConvexHull

    pts = np.unique(tris.reshape(-1, 3).round(7), axis=0)
    hull = ConvexHull(pts)
    t = pts[hull.simplices]
    flip = np.einsum("ij,ij->i", np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]),
                     hull.equations[:, :3]) < 0
    t[flip] = t[flip][:, [0, 2, 1]]
    return t


def sample_surface(tris: np.ndarray, n: int, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray, float]:
    """n points uniform by area on the triangles, their unit normals (by the winding:
    outward for a closed STL) and the total area [m^2]."""
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    cr = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cr, axis=1)
    keep = area > 1e-12
    a, b, c, cr, area = a[keep], b[keep], c[keep], cr[keep], area[keep]
    k = rng.choice(len(area), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    p = a[k] + u[:, None] * (b[k] - a[k]) + v[:, None] * (c[k] - a[k])
    nrm = cr[k] / np.linalg.norm(cr[k], axis=1)[:, None]
    return p, nrm, float(area.sum())


@dataclass
class Surface:
    link: np.ndarray          # (J,) index into LINKS
    p: np.ndarray             # (J, 3) in the link frame
    n: np.ndarray             # (J, 3)
    area: dict[str, float]    # per link [m^2]


def arm_surface(points: int = 4000, seed: int = 0) -> Surface:
    """Area-uniform samples over the moving links' collision surfaces."""
    rng = np.random.default_rng(seed)
    meshes = link_meshes()
    areas = {k: sample_surface(v, 1, rng)[2] for k, v in meshes.items()}
    total = sum(areas.values())
    ls, ps, ns = [], [], []
    for i, name in enumerate(LINKS):
        if name not in meshes:
            continue
        m = max(1, int(round(points * areas[name] / total)))
        p, n, _ = sample_surface(meshes[name], m, rng)
        ls.append(np.full(m, i))
        ps.append(p)
        ns.append(n)
    return Surface(np.concatenate(ls), np.vstack(ps), np.vstack(ns), areas)


def link_frames(arm: Any, poses: Sequence[Sequence[float]]) -> np.ndarray:
    """World transforms (K, L, 4, 4) of LINKS at each pose, through a SimArm."""
    out = np.zeros((len(poses), len(LINKS), 4, 4))
    for k, q in enumerate(poses):
        arm.reset(q)
        for i, name in enumerate(LINKS):
            pos, rot = arm._link_frame(arm.link_index[name])
            out[k, i, :3, :3] = rot
            out[k, i, :3, 3] = pos
            out[k, i, 3, 3] = 1.0
    return out


def _world(frames: np.ndarray, link: np.ndarray, p: np.ndarray, n: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """(K, J, 3) world points and normals of link-frame points on links ``link``."""
    F = frames[:, link]  # (K, J, 4, 4)
    R, t = F[..., :3, :3], F[..., :3, 3]
    return np.einsum("kjab,jb->kja", R, p) + t, np.einsum("kjab,jb->kja", R, n)


def covered(frames: np.ndarray, surf: Surface, board_link: np.ndarray, board_p: np.ndarray,
            board_n: np.ndarray, d_m: float, range_m: float,
            half_angle_deg: float = CONE_HALF_ANGLE_DEG) -> np.ndarray:
    """(B, K, J) bool: board b covers surface point j at distance d_m in pose k."""
    P, N = _world(frames, surf.link, surf.p, surf.n)
    probe = P + d_m * N                                              # (K, J, 3)
    B, Bn = _world(frames, board_link, board_p, board_n)             # (K, B, 3)
    cos_lim = np.cos(np.radians(half_angle_deg))
    out = np.zeros((len(board_link), frames.shape[0], len(surf.link)), dtype=bool)
    for b in range(len(board_link)):
        r = probe - B[:, b][:, None, :]
        dist = np.linalg.norm(r, axis=2)
        along = np.einsum("kja,ka->kj", r, Bn[:, b])
        out[b] = (dist <= range_m) & (along >= cos_lim * np.maximum(dist, 1e-12))
    return out


def _weights(surf: Surface) -> np.ndarray:
    """Area weight per sample (samples are area-uniform: equal weights)."""
    return np.full(len(surf.link), 1.0 / len(surf.link))


def report(frames: np.ndarray, surf: Surface, board_link: np.ndarray, board_p: np.ndarray,
           board_n: np.ndarray, range_m: float,
           distances_mm: Sequence[float] = DISTANCES_MM) -> dict[str, Any]:
    """Shares covered per detection distance, overall and per link, and the blind links."""
    w = _weights(surf)
    out: dict[str, Any] = {"distances_mm": list(distances_mm), "overall": {}, "per_link": {},
                           "never_covered": {}, "blind_links_at_100mm": []}
    for d in distances_mm:
        cov = covered(frames, surf, board_link, board_p, board_n, d / 1000.0, range_m).any(0)
        out["overall"][str(int(d))] = round(float((cov.mean(0) * w).sum() / w.sum()), 4)
        out["never_covered"][str(int(d))] = round(float(((~cov.any(0)) * w).sum() / w.sum()), 4)
        for i, name in enumerate(LINKS):
            m = surf.link == i
            if m.any():
                out["per_link"].setdefault(name, {})[str(int(d))] = \
                    round(float(cov[:, m].mean()), 4)
    out["blind_links_at_100mm"] = [k for k, v in out["per_link"].items()
                                   if v.get("100", 1.0) < BLIND_SHARE]
    return out


def objective(cov_by_board: np.ndarray) -> float:
    """Mean covered share over poses and objective distances ((D, B, K, J) input)."""
    return float(cov_by_board.any(1).mean())


def free_in_front(arm: Any, poses: Sequence[Sequence[float]], link: str, p: np.ndarray,
                  n: np.ndarray, reach: float = FREE_FRONT_M) -> np.ndarray:
    """(C,) bool: nothing of the arm along the candidates' normals within ``reach`` in any
    pose (a board there would face into the next link: not a place to mount it)."""
    import pybullet as pb

    ok = np.ones(len(p), dtype=bool)
    i = arm.link_index[link]
    for q in poses:
        arm.reset(q)
        pos, rot = arm._link_frame(i)
        a = (rot @ (p + 0.004 * n).T).T + pos
        b = (rot @ (p + (0.004 + reach) * n).T).T + pos
        for s in range(0, len(a), 256):
            hits = pb.rayTestBatch(a[s:s + 256].tolist(), b[s:s + 256].tolist(),
                                   physicsClientId=arm.client)
            ok[s:s + 256] &= np.array([h[0] != arm.robot for h in hits])
    return ok


def optimise(arm: Any, poses: Sequence[Sequence[float]], surf: Surface,
             board_link: np.ndarray, board_p: np.ndarray, board_n: np.ndarray,
             range_m: float, candidates: int = 250, passes: int = 3, seed: int = 1,
             distances_mm: Sequence[float] = OBJECTIVE_MM
             ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Coordinate ascent over candidate surface positions per board (module doc).

    Returns the new positions and normals (link frames) and the objective before/after.
    """
    rng = np.random.default_rng(seed)
    meshes = link_meshes()
    frames = link_frames(arm, poses)
    cand: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for li in sorted(set(board_link.tolist())):
        name = LINKS[li]
        p, n, _ = sample_surface(meshes[name], candidates, rng)
        ok = free_in_front(arm, poses, name, p, n)
        p, n = p[ok], n[ok]
        covs = np.stack([covered(frames, surf, np.full(len(p), li), p, n, d / 1000.0,
                                 range_m) for d in distances_mm])  # (D, C, K, J)
        cand[li] = (p, n, covs)
    before = objective(np.stack([covered(frames, surf, board_link, board_p, board_n,
                                         d / 1000.0, range_m) for d in distances_mm]))
    # start from the valid candidate nearest each configured board (the configured
    # positions need not lie on the link's surface), then ascend
    bp, bn = board_p.copy(), board_n.copy()
    cur = np.zeros((len(distances_mm), len(board_link), frames.shape[0], len(surf.link)),
                   dtype=bool)
    for b in range(len(board_link)):
        li = int(board_link[b])
        p, n, covs = cand[li]
        placed = [o for o in range(b) if board_link[o] == li]
        order = np.argsort(np.linalg.norm(p - board_p[b], axis=1)
                           - 0.05 * (n @ board_n[b]))
        c = next(int(c) for c in order
                 if all(np.linalg.norm(p[c] - bp[o]) >= MIN_SPACING_M for o in placed))
        bp[b], bn[b] = p[c], n[c]
        cur[:, b] = covs[:, c]
    for _ in range(passes):
        changed = False
        for b in range(len(board_link)):
            li = int(board_link[b])
            p, n, covs = cand[li]
            others = np.delete(cur, b, axis=1).any(1)  # (D, K, J)
            same = [o for o in range(len(board_link)) if o != b and board_link[o] == li]
            best, best_c = objective(np.concatenate([others[:, None], cur[:, b:b + 1]], 1)), -1
            for c in range(len(p)):
                if any(np.linalg.norm(p[c] - bp[o]) < MIN_SPACING_M for o in same):
                    continue
                v = float((others | covs[:, c]).mean())
                if v > best + 1e-9:
                    best, best_c = v, c
            if best_c >= 0:
                bp[b], bn[b] = p[best_c], n[best_c]
                cur[:, b] = covs[:, best_c]
                changed = True
        if not changed:
            break
    return bp, bn, before, objective(cur)


def surface_offsets(arm: Any, links: Sequence[str], positions: np.ndarray) -> list[float]:
    """Signed distance [m] of each board's position from its link's collision surface
    (pybullet closest points: < 0 inside the link, > 0 standing off it)."""
    import pybullet as pb

    probe = pb.createCollisionShape(pb.GEOM_SPHERE, radius=1e-4, physicsClientId=arm.client)
    out = []
    for link, p in zip(links, positions, strict=True):
        pos, rot = arm._link_frame(arm.link_index[link])
        body = pb.createMultiBody(0, probe, basePosition=(pos + rot @ p).tolist(),
                                  physicsClientId=arm.client)
        pts = pb.getClosestPoints(body, arm.robot, 1.0, linkIndexB=arm.link_index[link],
                                  physicsClientId=arm.client)
        pb.removeBody(body, physicsClientId=arm.client)
        out.append(min(q[8] for q in pts) + 1e-4 if pts else float("inf"))
    return out
