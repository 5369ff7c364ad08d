"""Compiled numeric kernels of the control laws (numba, ``nopython``, cached on disk).

Every tick runs a few dozen small-array operations (6 joints, 11 sensors, 3-vectors).
numpy costs about 1-2 us per call on arrays that small here, which made that glue most
of the tick (docs/controller.md, "Tick time").  Each law's arithmetic is therefore
written once, here, as a loop kernel that fills caller-owned arrays; the public
functions of ``controller.qp``, ``controller.vac`` and ``controller.kinematics`` wrap
these kernels (so their tests test them), and ``ControllerCore`` calls them directly
on preallocated buffers.

Compiled code is cached next to this file (``__pycache__``, numba's ``cache=True``);
``warm_up()`` compiles or loads every kernel with the argument types the controller
uses, so that no tick ever waits for the compiler.  No ``fastmath``: results are the
IEEE results of the same operations, deterministic run to run.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numba
import numpy as np


def njit(fn: Callable[..., Any]) -> Any:
    """``numba.njit(cache=True)``, or without the on-disk cache where numba finds no
    writable place for it (a read-only install without ``NUMBA_CACHE_DIR``): compiled
    at first use then, never an import error."""
    try:
        return numba.njit(cache=True)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return numba.njit(fn)

# --------------------------------------------------------------------------- eq. 15


@njit
def joint_limit_bounds_into(q: np.ndarray, q_lower: np.ndarray, q_upper: np.ndarray,
                            qd_max: np.ndarray, a_max: np.ndarray, use_accel: bool,
                            dt: float, lb: np.ndarray, ub: np.ndarray) -> None:
    """Eq. 15 per joint, with the braking-distance bound when ``use_accel`` (see
    ``controller.qp.joint_limit_bounds``; readable form ``controller.laws.braking_bounds``)."""
    for j in range(q.shape[0]):
        qj, lo, hi, v = q[j], q_lower[j], q_upper[j], abs(qd_max[j])
        lbj = 0.0 if qj <= lo else -v
        ubj = 0.0 if qj >= hi else v
        if use_accel:
            a = a_max[j]
            half = 0.5 * a * dt
            ubj = min(ubj, max(math.sqrt(2.0 * a * max(hi - qj, 0.0)) - half, 0.0))
            lbj = max(lbj, min(half - math.sqrt(2.0 * a * max(qj - lo, 0.0)), 0.0))
        lb[j] = lbj
        ub[j] = ubj


# --------------------------------------------------------------------------- eq. 18


@njit
def acceleration_limit_into(qd_prev: np.ndarray, qd: np.ndarray, a_max: np.ndarray,
                            dt: float, out: np.ndarray) -> float:
    """Eq. 18: ``out`` = qd_prev + s (qd - qd_prev), the largest s <= 1 with every
    |dqd_j| <= a_j dt.  Returns s.  Readable form: ``controller.laws.acceleration_limit``."""
    s = 1.0
    for j in range(qd.shape[0]):
        d = abs(qd[j] - qd_prev[j])
        lim = abs(a_max[j]) * dt
        if d > lim:
            s = min(s, lim / d)
    for j in range(qd.shape[0]):
        out[j] = qd[j] if s >= 1.0 else qd_prev[j] + s * (qd[j] - qd_prev[j])
    return s


# ------------------------------------------------------ the last stage of every tick


@njit
def command_limits_into(q: np.ndarray, qd_prev: np.ndarray, qd: np.ndarray,
                        q_lower: np.ndarray, q_upper: np.ndarray, qd_max: np.ndarray,
                        a_max: np.ndarray, dt: float, J_tcp: np.ndarray, dv_max: float,
                        out: np.ndarray) -> int:
    """The last stage of every tick (``controller.laws.command_limits`` is its readable
    form).  Per joint, the command nearest to ``qd`` inside eq. 15's box with its braking
    bound (``joint_limit_bounds_into``: velocity and position limits), then inside eq.
    18's ``|out - qd_prev| <= a dt``, which wins where the two do not meet (``qd_prev``
    already past the braking curve: the joint brakes at ``a``); a non-finite ``qd``
    counts as 0.  Then, if every ``qd_prev_j`` lies inside its eq. 15 box (so that the
    segment to ``qd_prev`` stays inside the boxes), the change is shrunk toward
    ``qd_prev`` until ``|J_tcp (out - qd_prev)| <= dv_max`` (the TCP's acceleration;
    ``inf`` disables it).  The velocity limit always holds.

    Returns a bit mask of the joints whose braking (position) bound binds: it cut the
    command, or the previous command is beyond it (the joint must brake).
    """
    held = 0
    prev_inside = True
    for j in range(q.shape[0]):
        qj, lo, hi, v, a = q[j], q_lower[j], q_upper[j], abs(qd_max[j]), abs(a_max[j])
        half = 0.5 * a * dt
        ub = min(0.0 if qj >= hi else v, max(math.sqrt(2.0 * a * max(hi - qj, 0.0)) - half,
                                              0.0))
        lb = max(0.0 if qj <= lo else -v, min(half - math.sqrt(2.0 * a * max(qj - lo, 0.0)),
                                              0.0))
        x = qd[j] if math.isfinite(qd[j]) else 0.0
        if x > ub:
            if ub < v:
                held |= 1 << j
            x = ub
        elif x < lb:
            if lb > -v:
                held |= 1 << j
            x = lb
        p = qd_prev[j]
        if p > ub or p < lb:
            prev_inside = False
            held |= 1 << j
        x = min(max(x, p - a * dt), p + a * dt)
        out[j] = min(max(x, -v), v)
    if prev_inside and dv_max < math.inf:
        dv2 = 0.0
        for r in range(3):
            acc = 0.0
            for j in range(q.shape[0]):
                acc += J_tcp[r, j] * (out[j] - qd_prev[j])
            dv2 += acc * acc
        dv = math.sqrt(dv2)
        if dv > dv_max:
            s = dv_max / dv
            for j in range(q.shape[0]):
                out[j] = qd_prev[j] + s * (out[j] - qd_prev[j])
    return held


# --------------------------------------------------------------------- eqs. 16-17, 19


@njit
def cartesian_rows_into(Jp: np.ndarray, v: float, faces: np.ndarray, face_b: np.ndarray,
                        G: np.ndarray, h: np.ndarray, row0: int) -> int:
    """Eq. 16's polytope rows ``faces @ Jp qd <= face_b v`` into G, h from ``row0``;
    returns the next free row.  Readable form: ``controller.laws.cartesian_polytope_rows``."""
    n = Jp.shape[1]
    for f in range(faces.shape[0]):
        r = row0 + f
        for j in range(n):
            G[r, j] = faces[f, 0] * Jp[0, j] + faces[f, 1] * Jp[1, j] + faces[f, 2] * Jp[2, j]
        h[r] = face_b[f] * v
    return row0 + faces.shape[0]


@njit
def obstacle_rows_into(N: np.ndarray, Js: np.ndarray, d_mm: np.ndarray, metal: np.ndarray,
                       sel: np.ndarray, qd_now: np.ndarray, dt: float, v_max: float,
                       v_retreat: float, influence_mm: float, human_stop_mm: float,
                       metal_stop_mm: float, sphere_threshold: float, a_max: float,
                       G: np.ndarray, h: np.ndarray, idx: np.ndarray) -> int:
    """Eq. 19 with Fig. 9's shifted sphere, one row per sensor ``i`` with ``sel[i]``.

    Row r: ``n_i^T J_i qd <= x'_a + n_i^T r_v`` (``controller.qp.sensor_obstacle_rows``
    spells out each term).  Writes rows 0.., the sensor index of each row into ``idx``;
    returns the row count.
    """
    nq = Js.shape[2]
    dv = a_max * dt
    m = 0
    for i in range(N.shape[0]):
        if not sel[i]:
            continue
        nv = 0.0
        v2 = 0.0
        for j in range(nq):
            g = N[i, 0] * Js[i, 0, j] + N[i, 1] * Js[i, 1, j] + N[i, 2] * Js[i, 2, j]
            G[m, j] = g
        for c in range(3):
            vc = 0.0
            for j in range(nq):
                vc += Js[i, c, j] * qd_now[j]
            nv += N[i, c] * vc
            v2 += vc * vc
        ds = metal_stop_mm if metal[i] else human_stop_mm
        v_a = min(max(v_max * (d_mm[i] - ds) / (influence_mm - ds), -v_retreat), v_max)
        speed = math.sqrt(v2)
        nr = max(0.0, 1.0 - dv / speed) * nv if speed > sphere_threshold else 0.0
        x_a = v_a if nr <= 0.0 else max(v_a - nr, 0.0)
        h[m] = x_a + nr
        idx[m] = i
        m += 1
    return m


@njit
def row_below_polytope(h_row: float, u: np.ndarray, v: float, vertices: np.ndarray,
                       tol: float) -> bool:
    """``h_row < min over the polytope v * vertices of u . w - tol`` (finite h_row and v
    only): the row ``u . w <= h_row`` holds nowhere in eq. 16's polytope.  Readable form:
    ``controller.qp.beyond_polytope``."""
    if not (math.isfinite(h_row) and math.isfinite(v)):
        return False
    support = -np.inf
    for k in range(vertices.shape[0]):
        s = -(u[0] * vertices[k, 0] + u[1] * vertices[k, 1] + u[2] * vertices[k, 2])
        if s > support:
            support = s
    # (a NaN in u leaves support at -inf: no certificate from bad data)
    return math.isfinite(support) and h_row < -v * support - tol


@njit
def sensor_row_below_polytope(h: np.ndarray, idx: np.ndarray, m: int, i: int,
                              u: np.ndarray, v: float, vertices: np.ndarray,
                              tol: float) -> bool:
    """``row_below_polytope`` for the eq. 19 row of sensor ``i`` (rows 0..m-1, the sensor
    of each in ``idx``); False when sensor ``i`` has no row."""
    for r in range(m):
        if idx[r] == i:
            return row_below_polytope(h[r], u, v, vertices, tol)
    return False


# --------------------------------------------------------------------------- eq. 14


@njit
def objective_into(J: np.ndarray, x: np.ndarray, w: np.ndarray, mu: float,
                   P: np.ndarray, c: np.ndarray) -> bool:
    """Eq. 14's P = J^T W J + mu I and c = -J^T W x.  False on a negative weight or a
    non-finite number."""
    k, n = J.shape
    total = 0.0
    for r in range(k):
        if w[r] < 0.0:
            return False
    for a in range(n):
        ca = 0.0
        for r in range(k):
            ca += J[r, a] * w[r] * x[r]
        c[a] = -ca
        total += ca
        for b in range(a, n):
            s = 0.0
            for r in range(k):
                s += J[r, a] * w[r] * J[r, b]
            if a == b:
                s += mu
            P[a, b] = s
            P[b, a] = s
            total += s
    return math.isfinite(total)  # a sum is finite iff every term is (or it overflowed)


@njit
def qp_prepare(J: np.ndarray, x: np.ndarray, w: np.ndarray, mu: float,
               lb: np.ndarray, ub: np.ndarray, G: np.ndarray, h: np.ndarray, m: int,
               P: np.ndarray, c: np.ndarray) -> int:
    """The objective (``objective_into``) and the checks of the rows and bounds.

    Returns 0 (ready), 1 (bad input: a negative weight or a non-finite number), 2 (a
    lower bound above its upper bound: infeasible).
    """
    if not objective_into(J, x, w, mu, P, c):
        return 1
    n = J.shape[1]
    total = 0.0
    for a in range(n):
        total += lb[a] + ub[a]
    for r in range(m):
        total += h[r]
        for a in range(n):
            total += G[r, a]
    if not math.isfinite(total):
        return 1
    for a in range(n):
        if lb[a] > ub[a]:
            return 2
    return 0


@njit
def qp_check(x_raw: np.ndarray, lb: np.ndarray, ub: np.ndarray, G: np.ndarray,
             h: np.ndarray, m: int, active_tol: float, qd: np.ndarray,
             row_active: np.ndarray, bound_active: np.ndarray) -> float:
    """Clamp the solver's answer into the box (exact), mark the rows and joints at
    their bounds, and return the largest relative row violation (nan if non-finite)."""
    n = x_raw.shape[0]
    tot = 0.0
    for j in range(n):
        v = min(max(x_raw[j], lb[j]), ub[j])
        qd[j] = v
        tot += v
        bound_active[j] = v - lb[j] <= active_tol or ub[j] - v <= active_tol
    if not math.isfinite(tot):
        return math.nan
    viol = 0.0
    for r in range(m):
        s = h[r]
        for j in range(n):
            s -= G[r, j] * qd[j]
        scale = 1.0 + abs(h[r])
        act = s <= active_tol * scale
        row_active[r] = act
        if act:
            viol = max(viol, -s / scale)
    return viol


@njit
def dls_solve(J: np.ndarray, x: np.ndarray, w: np.ndarray, mu: float,
              P: np.ndarray, c: np.ndarray, out: np.ndarray) -> bool:
    """Unconstrained eq. 14 by Cholesky: out = (J^T W J + mu I)^-1 J^T W x.

    False (out untouched) when the weights, the data or the factorisation are bad."""
    n = J.shape[1]
    if not objective_into(J, x, w, mu, P, c):
        return False
    L = P  # factorised in place: P = L L^T
    for a in range(n):
        s = L[a, a]
        for b in range(a):
            s -= L[a, b] * L[a, b]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[a, a] = d
        for r in range(a + 1, n):
            t = L[r, a]
            for b in range(a):
                t -= L[r, b] * L[a, b]
            L[r, a] = t / d
    y = c  # c = -J^T W x: solve L y = -c, then L^T out = y
    for a in range(n):
        t = -y[a]
        for b in range(a):
            t -= L[a, b] * y[b]
        y[a] = t / L[a, a]
    for a in range(n - 1, -1, -1):
        t = y[a]
        for b in range(a + 1, n):
            t -= L[b, a] * out[b]
        out[a] = t / L[a, a]
    return True


# ----------------------------------------------------------------------------- eq. 2


@njit
def admittance_norms(z: np.ndarray, zd: np.ndarray, f: np.ndarray) -> tuple:
    """(|z|^2, |z'|^2, sum f): the tank's x~ term, eq. 4's kinetic term, a finiteness test."""
    zz = 0.0
    vv = 0.0
    fs = 0.0
    for i in range(z.shape[0]):
        zz += z[i] * z[i]
        vv += zd[i] * zd[i]
        fs += f[i]
    return zz, vv, fs


@njit
def admittance_integrate(z: np.ndarray, zd: np.ndarray, f: np.ndarray, m: float,
                         k: float, d: float, dt: float) -> tuple:
    """Eq. 2 over dt by the implicit midpoint rule, in place, component-wise:
    zd' = (F - K z + (M/dt - D/2 - K dt/4) zd) / (M/dt + D/2 + K dt/4), z += dt (zd+zd')/2.

    Returns (port energy dt zm.F, dissipated energy dt D |zm|^2) over the tick.  Readable
    form: ``controller.laws.admittance_midpoint``."""
    a = m / dt + 0.5 * d + 0.25 * k * dt
    b = m / dt - 0.5 * d - 0.25 * k * dt
    port = 0.0
    diss = 0.0
    for i in range(z.shape[0]):
        zdn = (f[i] - k * z[i] + b * zd[i]) * (1.0 / a)
        zm = 0.5 * (zd[i] + zdn)
        z[i] += dt * zm
        zd[i] = zdn
        port += zm * f[i]
        diss += zm * zm
    return dt * port, dt * d * diss


# ---------------------------------------------------------------------- the tick glue


@njit
def obstacle_forces(neg_coupling: np.ndarray, F: np.ndarray, N: np.ndarray,
                    dist: np.ndarray, d_lim: float, J_tcp: np.ndarray,
                    qd_meas: np.ndarray, force: np.ndarray) -> tuple:
    """force = [sum_i c_i F_i u_i, F] (u_i = -n_i, eq. 13's forces on the stacked
    admittance); returns (nearest sensor or -1, its distance, the peak force, |v_tcp|).
    ``controller.laws.obstacle_forces`` is the readable form."""
    n = F.shape[0]
    fx = 0.0
    fy = 0.0
    fz = 0.0
    i_min = -1
    d_min = math.inf
    f_max = -math.inf
    for i in range(n):
        g = neg_coupling[i] * F[i]
        fx += g * N[i, 0]
        fy += g * N[i, 1]
        fz += g * N[i, 2]
        force[3 + i] = F[i]
        f_max = max(f_max, F[i])
        if dist[i] < d_min:
            d_min = dist[i]
            i_min = i
    force[0] = fx
    force[1] = fy
    force[2] = fz
    if not d_min < d_lim:
        i_min = -1
        d_min = math.inf
    v2 = 0.0
    for r in range(3):
        s = 0.0
        for j in range(qd_meas.shape[0]):
            s += J_tcp[r, j] * qd_meas[j]
        v2 += s * s
    return i_min, d_min, max(math.sqrt(fx * fx + fy * fy + fz * fz), f_max), math.sqrt(v2)


@njit
def stack_tasks(gain: float, w_sensor: float, rest_pos: float, rest_speed: float,
                F: np.ndarray, z: np.ndarray, zd: np.ndarray, J_tcp: np.ndarray,
                x_tcp: np.ndarray, P: np.ndarray, N: np.ndarray, Js: np.ndarray,
                ref_pts: np.ndarray, ref_vel: np.ndarray, q: np.ndarray,
                ref_q: np.ndarray, ref_qd: np.ndarray, Jst: np.ndarray, x: np.ndarray,
                w: np.ndarray) -> int:
    """Eq. 14's stacked task rows: TCP (3), the sensor points along u_i = -n_i (n), the
    posture (6); each commanded point velocity = reference velocity + admittance velocity
    + gain * position error.  A sensor's 1-D admittance takes part while it pushes or is
    not at rest; at rest its state (z, zd: modified in place) is cleared and its weight 0.
    The constant parts are the caller's, set once: the posture rows' Jacobian (I) and
    the TCP and posture weights.  ``controller.laws.stacked_tasks`` is the readable form.

    Returns the number of active sensor rows.
    """
    n = F.shape[0]
    nq = J_tcp.shape[1]
    for r in range(3):
        for j in range(nq):
            Jst[r, j] = J_tcp[r, j]
        x[r] = ref_vel[0, r] + zd[r] + gain * (ref_pts[0, r] - x_tcp[r] + z[r])
    n_act = 0
    for i in range(n):
        zi = z[3 + i]
        zdi = zd[3 + i]
        act = F[i] > 0.0 or abs(zi) > rest_pos or abs(zdi) > rest_speed
        if not act:
            zi = 0.0
            zdi = 0.0
            z[3 + i] = 0.0
            zd[3 + i] = 0.0
        else:
            n_act += 1
        r = 3 + i
        for j in range(nq):
            Jst[r, j] = -(N[i, 0] * Js[i, 0, j] + N[i, 1] * Js[i, 1, j]
                          + N[i, 2] * Js[i, 2, j])
        # u_i^T p_ref' + y' + k (y - u_i^T (p - p_ref))
        #   = y' + k y - n_i^T (p_ref' + k (p_ref - p))
        s = 0.0
        for c in range(3):
            s += N[i, c] * (ref_vel[1 + i, c] + gain * (ref_pts[1 + i, c] - P[i, c]))
        x[r] = gain * zi + zdi - s
        w[r] = w_sensor if act else 0.0
    for j in range(nq):
        x[3 + n + j] = ref_qd[j] + gain * (ref_q[j] - q[j])
    return n_act


# ------------------------------------------------------------------------ kinematics


@njit
def points_and_jacobians(h: np.ndarray, row_group: np.ndarray, p_loc: np.ndarray,
                         r_loc: np.ndarray, jw: np.ndarray, mask: np.ndarray,
                         p: np.ndarray, rot: np.ndarray, J: np.ndarray) -> None:
    """World positions, orientations and linear LOCAL_WORLD_ALIGNED Jacobians of frames
    rigidly attached to joints: p = H_j p_loc, R = R_j R_loc, and column by column
    J_p = J_lin - p x J_ang from pinocchio's world-origin joint Jacobian ``jw`` (6, nv),
    restricted (``mask``) to the joints that support the frame."""
    nv = jw.shape[1]
    for f in range(p.shape[0]):
        g = row_group[f]
        for a in range(3):
            p[f, a] = (h[g, a, 0] * p_loc[f, 0] + h[g, a, 1] * p_loc[f, 1]
                       + h[g, a, 2] * p_loc[f, 2] + h[g, a, 3])
            for b in range(3):
                rot[f, a, b] = (h[g, a, 0] * r_loc[f, 0, b] + h[g, a, 1] * r_loc[f, 1, b]
                                + h[g, a, 2] * r_loc[f, 2, b])
        px, py, pz = p[f, 0], p[f, 1], p[f, 2]
        for j in range(nv):
            if mask[f, j] == 0.0:
                J[f, 0, j] = 0.0
                J[f, 1, j] = 0.0
                J[f, 2, j] = 0.0
                continue
            wx, wy, wz = jw[3, j], jw[4, j], jw[5, j]
            # J_lin - p x w
            J[f, 0, j] = jw[0, j] - (py * wz - pz * wy)
            J[f, 1, j] = jw[1, j] - (pz * wx - px * wz)
            J[f, 2, j] = jw[2, j] - (px * wy - py * wx)


# ------------------------------------------------------------------- Fig. 8 (fuzzy)


@njit
def _trap(x: float, a: float, b: float, c: float, d: float) -> float:
    if x < a or x > d:
        return 0.0
    if x < b:
        return (x - a) / (b - a)
    if x <= c:
        return 1.0
    return (d - x) / (d - c)


@njit
def fuzzy_firing(d: float, r: float, o: float, dist_t: np.ndarray, robot_t: np.ndarray,
                 obst_t: np.ndarray, dscore: np.ndarray, rscore: np.ndarray,
                 oscore: np.ndarray, act: np.ndarray) -> None:
    """Mamdani rule strengths (AND = min) aggregated per output term (max) into ``act``;
    rule (i, j, k) fires output category dscore[i] + rscore[j] + oscore[k].  The inputs
    are already clipped to their universes (``controller.fuzzy``)."""
    act[:] = 0.0
    for i in range(dist_t.shape[0]):
        di = _trap(d, dist_t[i, 0], dist_t[i, 1], dist_t[i, 2], dist_t[i, 3])
        if di <= 0.0:
            continue
        for j in range(robot_t.shape[0]):
            rj = _trap(r, robot_t[j, 0], robot_t[j, 1], robot_t[j, 2], robot_t[j, 3])
            if rj <= 0.0:
                continue
            drj = min(di, rj)
            for k in range(obst_t.shape[0]):
                ok = _trap(o, obst_t[k, 0], obst_t[k, 1], obst_t[k, 2], obst_t[k, 3])
                if ok <= 0.0:
                    continue
                c = dscore[i] + rscore[j] + oscore[k]
                act[c] = max(act[c], min(drj, ok))


@njit
def fuzzy_centroid(act: np.ndarray, centers: np.ndarray, half: float,
                   fallback: float) -> float:
    """Exact centroid of max_j min(act_j, tri_j(x)) for triangles of half-width ``half``
    peaking at the evenly spaced ``centers`` (see ``FuzzyDamping.ratio``)."""
    area = 0.0
    moment = 0.0
    b = act[0]
    for j in range(act.shape[0] - 1):
        a = b
        b = act[j + 1]
        if a <= 0.0 and b <= 0.0:
            continue
        if a <= b:
            us = a if a <= 0.5 else 0.5
        else:
            us = 1.0 - b if b <= 0.5 else 0.5
        # left part: min(a, 1 - u) on [0, us]
        if us <= 1.0 - a:
            i0 = a * us
            i1 = 0.5 * a * us * us
        else:
            u0 = 1.0 - a
            i0 = a * u0 + 0.5 * (a * a - (1.0 - us) ** 2)
            i1 = (0.5 * a * u0 * u0 + 0.5 * (us * us - u0 * u0)
                  - (us ** 3 - u0 ** 3) / 3.0)
        # right part: min(b, u) on [us, 1]
        if us >= b:
            i0 += b * (1.0 - us)
            i1 += 0.5 * b * (1.0 - us * us)
        else:
            i0 += 0.5 * (b * b - us * us) + b * (1.0 - b)
            i1 += (b ** 3 - us ** 3) / 3.0 + 0.5 * b * (1.0 - b * b)
        area += i0
        moment += centers[j] * i0 + half * i1
    if area <= 0.0:  # cannot happen: every input's terms sum to 1
        return fallback
    return moment / area


# --------------------------------------------------------------------------- warm-up

_WARM = False


def warm_up() -> None:
    """Compile (or load from the cache) every kernel with the controller's argument
    types, once per process, before the first tick needs it."""
    global _WARM
    if _WARM:
        return
    n, k = 11, 20
    f6, f3 = np.zeros(6), np.zeros(3)
    b6 = np.zeros(6, dtype=np.bool_)
    joint_limit_bounds_into(f6, f6 - 1.0, f6 + 1.0, f6 + 1.0, f6 + 1.0, True, 0.008,
                            f6.copy(), f6.copy())
    acceleration_limit_into(f6, f6, f6 + 1.0, 0.008, f6.copy())
    command_limits_into(f6, f6, f6, f6 - 1.0, f6 + 1.0, f6 + 1.0, f6 + 1.0, 0.008,
                        np.zeros((3, 6)), math.inf, f6.copy())
    G, hh = np.zeros((40, 6)), np.zeros(40)
    cartesian_rows_into(np.zeros((3, 6)), 1.0, np.zeros((14, 3)), np.zeros(14), G, hh, 0)
    N, Js = np.zeros((n, 3)), np.zeros((n, 3, 6))
    obstacle_rows_into(N, Js, np.ones(n), np.zeros(n, dtype=np.bool_),
                       np.ones(n, dtype=np.bool_), f6, 0.008, 1.0, 0.1, 200.0, 50.0, 20.0,
                       0.05, 5.0, G, hh, np.zeros(n, dtype=np.int64))
    Jst, x, w = np.zeros((k, 6)), np.zeros(k), np.ones(k)
    P, c = np.zeros((6, 6)), np.zeros(6)
    qp_prepare(Jst, x, w, 0.01, f6, f6, G, hh, 0, P, c)
    qp_check(f6, f6, f6, G, hh, 0, 1e-5, f6.copy(), np.zeros(40, dtype=np.bool_), b6)
    dls_solve(Jst, x, w, 0.01, P, c, f6.copy())
    zz = np.zeros(3 + n)
    admittance_norms(zz, zz, zz)
    admittance_integrate(zz.copy(), zz.copy(), zz, 10.0, 1000.0, 200.0, 0.008)
    obstacle_forces(np.zeros(n), np.zeros(n), N, np.full(n, np.inf), 0.2, np.zeros((3, 6)),
                    f6, zz.copy())
    stack_tasks(4.0, 10.0, 1e-4, 1e-3, np.zeros(n), zz.copy(), zz.copy(), np.zeros((3, 6)),
                f3, N, N, Js, np.zeros((n + 1, 3)), np.zeros((n + 1, 3)), f6, f6, f6,
                Jst, x, w)
    points_and_jacobians(np.zeros((6, 4, 4)), np.zeros(n + 1, dtype=np.int64),
                         np.zeros((n + 1, 3)), np.zeros((n + 1, 3, 3)),
                         np.asfortranarray(np.zeros((6, 6))),  # pinocchio's data.J
                         np.zeros((n + 1, 6)), np.zeros((n + 1, 3)),
                         np.zeros((n + 1, 3, 3)), np.zeros((n + 1, 3, 6)))
    sensor_row_below_polytope(hh, np.zeros(n, dtype=np.int64), 0, 0, f3, 1.0,
                              np.zeros((24, 3)), 1e-6)
    row_below_polytope(0.0, f3, 1.0, np.zeros((24, 3)), 1e-6)
    t = np.zeros((3, 4))
    i3 = np.zeros(3, dtype=np.int64)
    act = np.zeros(9)
    fuzzy_firing(0.0, 0.0, 0.0, t, t[:2].copy(), t, i3, i3[:2].copy(), i3, act)
    fuzzy_centroid(act, act, 0.25, 2.0)
    _WARM = True
