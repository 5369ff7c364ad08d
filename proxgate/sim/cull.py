"""Compiled culling of the boards' sensing rays for the lock-step simulation.

``SimArm.sense`` casts a ray only where it can hit an obstacle; which those are is
decided per board (``boards``: an obstacle's box within the range of the board's point)
and then per ray (``rays``: the ray's segment passes through an obstacle's box).  The
boxes (``SimArm.cull_boxes``) hold the obstacles' shapes grown by a margin, so a ray
left out would have hit nothing, and the readings are those of casting every ray.
numpy costs 1-2 us per call on a board's 37 rays, more than the rays it saves; these
loops (``controller.kernels.njit``) cost about a microsecond.  Bits do not matter
here: the rays that are cast are computed by ``robot_iface.sensing``, as always.
"""

from __future__ import annotations

import numpy as np

from controller.kernels import njit


@njit
def _boards_near(pos: np.ndarray, p_obs: np.ndarray, r_obs: np.ndarray, centre: np.ndarray,
                 half: np.ndarray, reach: float, out: np.ndarray) -> None:
    for s in range(pos.shape[0]):
        out[s] = False
        for k in range(p_obs.shape[0]):
            dx, dy, dz = pos[s, 0] - p_obs[k, 0], pos[s, 1] - p_obs[k, 1], pos[s, 2] - p_obs[k, 2]
            d2 = 0.0
            for j in range(3):
                e = abs(r_obs[k, 0, j] * dx + r_obs[k, 1, j] * dy + r_obs[k, 2, j] * dz
                        - centre[k, j]) - half[k, j]
                if e > 0.0:
                    d2 += e * e
            if d2 <= reach * reach:
                out[s] = True
                break


@njit
def _rays_meet(starts: np.ndarray, ends: np.ndarray, p_obs: np.ndarray, r_obs: np.ndarray,
               centre: np.ndarray, half: np.ndarray, out: np.ndarray) -> None:
    m = np.empty(3)
    e = np.empty(3)
    a = np.empty(3)
    for r in range(starts.shape[0]):
        out[r] = False
        for k in range(p_obs.shape[0]):
            mw0 = 0.5 * (starts[r, 0] + ends[r, 0]) - p_obs[k, 0]
            mw1 = 0.5 * (starts[r, 1] + ends[r, 1]) - p_obs[k, 1]
            mw2 = 0.5 * (starts[r, 2] + ends[r, 2]) - p_obs[k, 2]
            ew0 = 0.5 * (ends[r, 0] - starts[r, 0])
            ew1 = 0.5 * (ends[r, 1] - starts[r, 1])
            ew2 = 0.5 * (ends[r, 2] - starts[r, 2])
            apart = False
            for j in range(3):
                m[j] = (r_obs[k, 0, j] * mw0 + r_obs[k, 1, j] * mw1 + r_obs[k, 2, j] * mw2
                        - centre[k, j])
                e[j] = r_obs[k, 0, j] * ew0 + r_obs[k, 1, j] * ew1 + r_obs[k, 2, j] * ew2
                a[j] = abs(e[j]) + 1e-9
                if abs(m[j]) > half[k, j] + a[j]:
                    apart = True
            # the separating axis test of a segment and a box (the box's axes above,
            # their cross products with the segment here)
            h = half[k]
            if apart or abs(m[1] * e[2] - m[2] * e[1]) > h[1] * a[2] + h[2] * a[1] \
                    or abs(m[2] * e[0] - m[0] * e[2]) > h[0] * a[2] + h[2] * a[0] \
                    or abs(m[0] * e[1] - m[1] * e[0]) > h[0] * a[1] + h[1] * a[0]:
                continue
            out[r] = True
            break


def boards(pos: np.ndarray, p_obs: np.ndarray, r_obs: np.ndarray, centre: np.ndarray,
           half: np.ndarray, reach: float) -> list[int]:
    """Indices of the board points ``pos`` (n, 3) within ``reach`` of a box (obstacle
    positions ``p_obs`` (k, 3) and rotations ``r_obs`` (k, 3, 3) in the world; box
    centres ``centre`` and half extents ``half`` (k, 3) in the obstacles' frames)."""
    out = np.empty(pos.shape[0], dtype=np.bool_)
    _boards_near(pos, p_obs, r_obs, centre, half, reach, out)
    return np.flatnonzero(out).tolist()


def rays(starts: np.ndarray, ends: np.ndarray, p_obs: np.ndarray, r_obs: np.ndarray,
         centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Per ray segment (``starts``, ``ends``: (n, 3)): whether it meets a box (as in
    ``boards``)."""
    out = np.empty(starts.shape[0], dtype=np.bool_)
    # (the starts of one board's rays are a broadcast view: one compiled layout for all)
    _rays_meet(np.ascontiguousarray(starts), ends, p_obs, r_obs, centre, half, out)
    return out


def warm_up() -> None:
    """Compile (or load from the cache) both kernels before the first tick needs them."""
    p, r, z = np.zeros((1, 3)), np.eye(3).reshape(1, 3, 3), np.zeros((1, 3))
    boards(np.zeros((2, 3)), p, r, z, z + 1.0, 0.25)
    rays(np.zeros((2, 3)), np.ones((2, 3)), p, r, z, z + 1.0)
