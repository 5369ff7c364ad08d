"""Proximity ground truth: each sensor's field as a cone of rays.

A dual-type board senses the nearest object in front of it out to 200 mm.  Its field is
modelled as a cone of rays about the board's outward normal (one along the normal, rings
around it); the nearest hit of any ray is the distance (from the board's point to that
surface point), the hit body's material the material.  A capacitive electrode's field is
broad, so the default cone is wide (45 degrees half-angle, 37 rays): an object beside a
link, not only straight in front of a board, is seen, as on the real arm.
``cone_offsets``, ``cone_directions``, ``ray_segments`` and ``reduce_hits`` are pure numpy;
``cast`` runs the rays through pybullet's ``rayTestBatch`` in batches of at most 256 rays
(pybullet's limit).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

MAX_RAYS_PER_CALL = 256  # pybullet.rayTestBatch limit (NOTES.md section 7)


def cone_offsets(n_rays: int = 37, half_angle_deg: float = 45.0) -> np.ndarray:
    """Unit directions (n_rays, 3) of a cone about +z: the axis, then rings.

    Rings of 6, 12, 18, ... rays at evenly spaced polar angles up to ``half_angle_deg``;
    the last ring takes what is left of ``n_rays``.
    """
    if n_rays < 1:
        raise ValueError(f"n_rays must be >= 1, got {n_rays}")
    if not 0.0 <= half_angle_deg < 90.0:
        raise ValueError(f"half_angle_deg must be in [0, 90), got {half_angle_deg}")
    rings: list[int] = []
    left = n_rays - 1
    k = 1
    while left > 0:
        take = min(6 * k, left)
        rings.append(take)
        left -= take
        k += 1
    dirs = [np.array([0.0, 0.0, 1.0])]
    for i, count in enumerate(rings):
        polar = math.radians(half_angle_deg) * (i + 1) / len(rings)
        phase = math.pi / count * (i % 2)  # stagger rings
        for j in range(count):
            az = 2 * math.pi * j / count + phase
            dirs.append(np.array([math.sin(polar) * math.cos(az),
                                  math.sin(polar) * math.sin(az), math.cos(polar)]))
    return np.array(dirs)


def _basis(normal: np.ndarray) -> np.ndarray:
    """A rotation (3, 3) whose third column is the unit ``normal``."""
    z = normal / np.linalg.norm(normal)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def cone_directions(normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Ray directions (n_sensors, n_rays, 3) of cones about each of ``normals`` (n, 3).

    Given the normals in their link frames, the result is fixed in those frames and is
    computed once; ``ray_segments`` turns it into world rays per tick.
    """
    normals = np.asarray(normals, dtype=float).reshape(-1, 3)
    rot = np.stack([_basis(n) for n in normals])
    return np.einsum("sij,rj->sri", rot, offsets)


def ray_segments(positions: np.ndarray, rotations: np.ndarray, directions: np.ndarray,
                 range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Ray starts and ends (n_sensors * n_rays, 3), sensor-major, in the world frame.

    ``positions`` (S, 3): sensor points in the world; ``rotations`` (S, 3, 3): world
    rotation of the frame ``directions`` (S, R, 3, from ``cone_directions``) are in.
    """
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    dirs = np.matmul(directions, np.transpose(rotations, (0, 2, 1)))  # (S, R, 3)
    starts = np.broadcast_to(positions[:, None, :], dirs.shape)
    ends = starts + range_m * dirs
    return starts.reshape(-1, 3), ends.reshape(-1, 3)


def reduce_hits(body_ids: np.ndarray, fractions: np.ndarray, n_rays: int, range_m: float,
                materials: Mapping[int, str]) -> list[tuple[float | None, str]]:
    """Per sensor: (distance [m] of the nearest hit on a body in ``materials``, material),
    or (None, "none") when no ray hit one.  Inputs are per ray, sensor-major."""
    return [(d, "none" if b < 0 else materials[b])
            for d, b in nearest_hits(body_ids, fractions, n_rays, range_m, materials)]


def nearest_hits(body_ids: np.ndarray, fractions: np.ndarray, n_rays: int, range_m: float,
                 bodies: Mapping[int, object]) -> list[tuple[float | None, int]]:
    """Per sensor: (distance [m] of the nearest hit on a body in ``bodies``, its body id),
    or (None, -1) when no ray hit one.  Inputs are per ray, sensor-major."""
    body_ids = np.asarray(body_ids).reshape(-1, n_rays)
    fractions = np.asarray(fractions, dtype=float).reshape(-1, n_rays)
    out: list[tuple[float | None, int]] = []
    for ids, fr in zip(body_ids, fractions, strict=True):
        best: tuple[float | None, int] = (None, -1)
        for bid, f in zip(ids.tolist(), fr.tolist(), strict=True):
            if bid in bodies and (best[0] is None or f * range_m < best[0]):
                best = (f * range_m, bid)
        out.append(best)
    return out


def cast(pb: object, client: int, starts: np.ndarray, ends: np.ndarray,
         collision_mask: int) -> tuple[np.ndarray, np.ndarray]:
    """Run rays through pybullet: (hit body id per ray, -1 = none; hit fraction per ray).

    Only bodies whose collision group shares a bit with ``collision_mask`` are hit, so the
    arm does not see itself.
    """
    res = _ray_results(pb, client, starts, ends, collision_mask)
    return (np.array([r[0] for r in res], dtype=int),
            np.array([r[2] for r in res], dtype=float))


def _ray_results(pb: object, client: int, starts: np.ndarray, ends: np.ndarray,
                 collision_mask: int) -> list[tuple]:
    """pybullet's result tuple per ray, in order (batches of ``MAX_RAYS_PER_CALL``)."""
    s, e = starts.tolist(), ends.tolist()
    out: list[tuple] = []
    for a in range(0, len(s), MAX_RAYS_PER_CALL):
        out += pb.rayTestBatch(s[a:a + MAX_RAYS_PER_CALL], e[a:a + MAX_RAYS_PER_CALL],  # type: ignore[attr-defined]
                               collisionFilterMask=collision_mask, physicsClientId=client)
    return out


def cast_nearest(pb: object, client: int, starts: np.ndarray, ends: np.ndarray,
                 collision_mask: int, n_rays: int, range_m: float,
                 bodies: Mapping[int, object],
                 keep: np.ndarray | None = None) -> list[tuple[float | None, int]]:
    """``nearest_hits`` of ``cast``, straight from pybullet's results (no arrays).

    ``keep`` (per ray): cast only these rays, the others known to hit nothing."""
    out: list[tuple[float | None, int]] = [(None, -1)] * (len(starts) // n_rays)
    if keep is None:
        rays: Sequence[int] = range(len(starts))
    else:
        idx = np.flatnonzero(keep)
        rays = idx.tolist()
        starts, ends = starts[idx], ends[idx]
    if not rays:
        return out
    res = _ray_results(pb, client, starts, ends, collision_mask)
    for k, r in zip(rays, res, strict=True):
        bid = r[0]
        if bid in bodies:
            d = r[2] * range_m
            s = k // n_rays
            best = out[s][0]
            if best is None or d < best:
                out[s] = (d, bid)
    return out


def truth_payload(board_ids: Sequence[int], readings: Sequence[tuple[float | None, str]],
                  seq: int, t: float) -> dict:
    """The ``world/truth`` payload (docs/topics.md) of per-board readings in metres."""
    sensors = {}
    for bid, (d, mat) in zip(board_ids, readings, strict=True):
        sensors[str(bid)] = {"distance_mm": None if d is None else round(d * 1000.0, 3),
                             "material": mat if d is not None else "none"}
    return {"v": 1, "seq": seq, "t_pub": t, "sensors": sensors}
