"""Readable reference implementations of the laws that the tick runs as kernels.

``controller/kernels.py`` writes each law's arithmetic as a compiled loop over
caller-owned buffers, fast but hard to read against the paper.  This module writes the
same laws the way the paper and docs/controller.md state them, in plain numpy with
keyword-only arguments and fresh return values; the tests check every kernel against
them (tests/test_laws.py).  Nothing here runs in the control loop.
"""

from __future__ import annotations

import numpy as np


def braking_bounds(*, q: np.ndarray, q_lower: np.ndarray, q_upper: np.ndarray,
                   qd_max: np.ndarray, a_max: np.ndarray | None = None, dt: float = 0.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 15: the joint velocity box; 0 toward a limit at or past it.  With ``a_max``,
    toward a limit at distance s also at most sqrt(2 a s) - a dt / 2 (never below 0): the
    speed from which decelerating by a dt per tick stops the joint at the limit."""
    q = np.asarray(q, float)
    v = np.abs(np.asarray(qd_max, float))
    ub = np.where(q >= q_upper, 0.0, v)
    lb = np.where(q <= q_lower, 0.0, -v)
    if a_max is not None:
        a = np.broadcast_to(np.asarray(a_max, float), q.shape)
        s_up = np.maximum(np.asarray(q_upper, float) - q, 0.0)
        s_down = np.maximum(q - np.asarray(q_lower, float), 0.0)
        ub = np.minimum(ub, np.maximum(np.sqrt(2.0 * a * s_up) - a * dt / 2.0, 0.0))
        lb = np.maximum(lb, np.minimum(a * dt / 2.0 - np.sqrt(2.0 * a * s_down), 0.0))
    return lb, ub


def command_limits(*, q: np.ndarray, qd_prev: np.ndarray, qd: np.ndarray,
                   q_lower: np.ndarray, q_upper: np.ndarray, qd_max: np.ndarray,
                   a_max: np.ndarray, dt: float, J_tcp: np.ndarray | None = None,
                   dv_max: float = np.inf) -> np.ndarray:
    """The last stage of every tick: each joint's command clipped into eq. 15's box
    (``braking_bounds``), then into eq. 18's |qd - qd_prev| <= a dt (which wins if the
    two do not meet), then into the velocity limit; non-finite commands count as 0.
    Then, only if ``qd_prev`` itself lies in eq. 15's box (so the whole segment back to
    it does), the change is scaled toward ``qd_prev`` so that the TCP's velocity changes
    by at most ``dv_max``: |J_tcp (qd - qd_prev)| <= dv_max."""
    lb, ub = braking_bounds(q=q, q_lower=q_lower, q_upper=q_upper, qd_max=qd_max,
                            a_max=a_max, dt=dt)
    x = np.where(np.isfinite(qd), qd, 0.0)
    x = np.clip(x, lb, ub)
    step = np.abs(np.asarray(a_max, float)) * dt
    x = np.clip(x, qd_prev - step, qd_prev + step)
    v = np.abs(np.asarray(qd_max, float))
    x = np.clip(x, -v, v)
    if J_tcp is not None and np.isfinite(dv_max) and np.all((lb <= qd_prev)
                                                            & (qd_prev <= ub)):
        dv = float(np.linalg.norm(J_tcp @ (x - qd_prev)))
        if dv > dv_max:
            x = qd_prev + dv_max / dv * (x - qd_prev)
    return x


def acceleration_limit(*, qd_prev: np.ndarray, qd: np.ndarray, a_max: np.ndarray,
                       dt: float) -> np.ndarray:
    """Eq. 18, (qd_i - qd_i-1) / t <= a, applied after the solve as the paper does: the
    change is scaled by one factor s <= 1 (direction kept), the largest with every
    |s (qd_j - qd_prev_j)| <= a_j dt."""
    change = np.asarray(qd, float) - np.asarray(qd_prev, float)
    allowed = np.abs(np.broadcast_to(np.asarray(a_max, float), change.shape)) * dt
    over = np.abs(change) > allowed
    s = float(np.min(allowed[over] / np.abs(change[over]))) if over.any() else 1.0
    return qd_prev + s * change


def cartesian_polytope_rows(*, J: np.ndarray, v: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 16, |J qd| <= v, as the 14 faces of a truncated cube inside the ball of radius
    v (docs/controller.md, QP section): |x|, |y|, |z| <= c v and |x| +- |y| +- |z| <=
    sqrt(3) c v, c = 1 / sqrt(1 + (sqrt 3 - 1)^2), i.e. for each face normal n,
    (n^T J) qd <= bound v.  Rows in no particular order."""
    c = 1.0 / np.sqrt(1.0 + (np.sqrt(3.0) - 1.0) ** 2)
    normals, bounds = [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            normals.append(n)
            bounds.append(c * v)
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            for sz in (1.0, -1.0):
                normals.append(np.array([sx, sy, sz]))
                bounds.append(np.sqrt(3.0) * c * v)
    normals_a = np.array(normals)
    return normals_a @ np.asarray(J, float), np.array(bounds)


def admittance_midpoint(*, z: np.ndarray, zd: np.ndarray, f: np.ndarray, m: float,
                        k: float, d: float, dt: float
                        ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Eq. 2, M z'' + D z' + K z = F, over one tick by the implicit midpoint rule: the
    new state (z1, z1') solves, with the midpoints zm = (z + z1) / 2 and
    zm' = (z' + z1') / 2,

        M (z1' - z') / dt + D zm' + K zm = F,      (z1 - z) / dt = zm'.

    Solved here per component as the 2x2 linear system it is.  Returns (z1, z1', the
    port energy dt zm'.F, the dissipated energy dt D |zm'|^2)."""
    z, zd, f = (np.asarray(a, float) for a in (z, zd, f))
    # unknowns (z1, z1'): rows  K/2 z1 + (M/dt + D/2) z1' = F - K/2 z + (M/dt - D/2) z'
    #                            z1 - dt/2 z1'            = z + dt/2 z'
    A = np.array([[k / 2.0, m / dt + d / 2.0], [1.0, -dt / 2.0]])
    rhs = np.stack([f - k / 2.0 * z + (m / dt - d / 2.0) * zd, z + dt / 2.0 * zd])
    z1, zd1 = np.linalg.solve(A, rhs)
    zm_d = (zd + zd1) / 2.0
    return z1, zd1, float(dt * zm_d @ f), float(dt * d * zm_d @ zm_d)


def obstacle_forces(*, coupling: np.ndarray, F: np.ndarray, N: np.ndarray,
                    dist: np.ndarray, d_lim: float, J_tcp: np.ndarray,
                    qd_meas: np.ndarray) -> tuple[np.ndarray, int, float, float, float]:
    """Eq. 13's forces F_i (already computed per reading) on the stacked admittance
    z = [x~ ; y_1 .. y_n]: sensor component i gets F_i; the TCP's 3-D component gets
    sum_i c_i F_i u_i, u_i = -n_i the avoidance direction, c_i = 1 for the boards on the
    TCP's own link, else 0.

    Returns (force (3 + n), the nearest sensor within d_lim or -1, its distance (inf
    if none), the peak force = max(|TCP force|, max_i F_i) for the stiffness schedule's
    floor, the TCP speed |J_tcp qd_meas| for the fuzzy controller)."""
    F, N = np.asarray(F, float), np.asarray(N, float)
    u = -N
    f_tcp = (np.asarray(coupling, float) * F) @ u
    force = np.concatenate([f_tcp, F])
    dist = np.asarray(dist, float)
    i = int(np.argmin(dist))
    if dist[i] < d_lim:
        nearest, d_min = i, float(dist[i])
    else:
        nearest, d_min = -1, float("inf")
    peak = max(float(np.linalg.norm(f_tcp)), float(F.max()))
    speed = float(np.linalg.norm(np.asarray(J_tcp, float) @ np.asarray(qd_meas, float)))
    return force, nearest, d_min, peak, speed


def stacked_tasks(*, gain: float, w_sensor: float, rest_pos: float, rest_speed: float,
                  F: np.ndarray, z: np.ndarray, zd: np.ndarray, J_tcp: np.ndarray,
                  x_tcp: np.ndarray, P: np.ndarray, N: np.ndarray, Js: np.ndarray,
                  ref_pts: np.ndarray, ref_vel: np.ndarray, q: np.ndarray,
                  ref_q: np.ndarray, ref_qd: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 14's stacked task rows (J_k, x'_k, w_k), the "Cartesian velocity generated by
    VAC", each closing its position loop with ``gain`` (docs/controller.md, Admittance):

    - TCP (3 rows, weight set by the caller): x0' + x~' + gain (x0 + x~ - x_tcp);
    - sensor i (1 row u_i^T J_i, u_i = -n_i): u_i^T p_i,ref' + y_i' + gain (y_i -
      u_i^T (p_i - p_i,ref)), weight ``w_sensor`` while the board pushes (F_i > 0) or
      its 1-D admittance is not at rest (|y_i| > rest_pos or |y_i'| > rest_speed), else
      weight 0 and its state cleared;
    - posture (6 rows I): q_ref' + gain (q_ref - q).

    ``ref_pts``/``ref_vel`` row 0 is the TCP's reference, rows 1.. the sensors'.  Returns
    (J, x', w (0 for the TCP and posture rows: the caller's), z, z' after clearing)."""
    F, N, P, Js = (np.asarray(a, float) for a in (F, N, P, Js))
    z, zd = np.array(z, float), np.array(zd, float)
    ref_pts, ref_vel = np.asarray(ref_pts, float), np.asarray(ref_vel, float)
    n = F.shape[0]
    rows_J, rows_x, rows_w = [], [], []
    # TCP
    rows_J.append(np.asarray(J_tcp, float))
    rows_x.append(ref_vel[0] + zd[:3] + gain * (ref_pts[0] + z[:3] - x_tcp))
    rows_w.append(np.zeros(3))
    # sensors
    for i in range(n):
        u = -N[i]
        y, yd = z[3 + i], zd[3 + i]
        active = F[i] > 0.0 or abs(y) > rest_pos or abs(yd) > rest_speed
        if not active:
            y = yd = 0.0
            z[3 + i] = zd[3 + i] = 0.0
        rows_J.append((u @ Js[i])[None, :])
        rows_x.append(np.array([u @ ref_vel[1 + i] + yd
                                + gain * (y - u @ (P[i] - ref_pts[1 + i]))]))
        rows_w.append(np.array([w_sensor if active else 0.0]))
    # posture
    rows_J.append(np.eye(len(q)))
    rows_x.append(np.asarray(ref_qd, float) + gain * (np.asarray(ref_q, float) - q))
    rows_w.append(np.zeros(len(q)))
    return (np.vstack(rows_J), np.concatenate(rows_x), np.concatenate(rows_w), z, zd)
