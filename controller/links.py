"""Whole-link constraints: eq. 19's half-space on the closest point of every link toward
each remembered obstacle (issue 11; docs/controller.md, "Whole-link constraints").

Each moving link of the UR10 is a union of capsules (``CAPSULES``, in the link's URDF
frame) that contain its collision mesh (example-robot-data's ``ur10/collision/*.stl``:
every point of every triangle, sampled at 1 cm, lies inside; tested).  Per tick, for each
link and each active entry of ``controller.memory.ObstacleMemory``, the closest point x of
the link's capsules to the entry's cap, the pessimistic gap

    d = cap_distance(x) - capsule radius - entry uncertainty - memory.EXTENT_M,

and the unit direction u from x toward the cap.  The nearest pairs (at most ``max_rows``,
those with d under eq. 19's influence distance) become rows

    u^T J_x qd <= min(x'_a + u^T r_v,  v_stop(d))

with J_x the point Jacobian of x on its link (linear, LOCAL_WORLD_ALIGNED, from
pinocchio's joint Jacobians: v_x = v_O + omega x x), x'_a, r_v eq. 19's velocity damper
and Fig. 9's shifted sphere (as for the sensor rows, ``kernels.obstacle_rows_into``), and
v_stop the stopping-distance bound (``controller.ssd``).  The closest point is searched
on each capsule's axis at its projection of the cap's centre and at both ends.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from controller import ssd
from controller.kernels import njit
from controller.memory import HUMAN, METAL, ObstacleMemory, cap_chord_per_d, cap_distance

# (link, segment start, segment end, radius) in the link's URDF frame [m]: the smallest
# capsules (by volume, axis along a frame axis) around the parts of each collision mesh.
CAPSULES: tuple[tuple[str, tuple[float, float, float], tuple[float, float, float], float],
                ...] = (
    ("shoulder_link", (0.0, 0.0053, -0.0182), (0.0, 0.0053, 0.0031), 0.1112),
    ("upper_arm_link", (0.0, -0.0641, 0.0077), (0.0, -0.0429, 0.0077), 0.1116),
    ("upper_arm_link", (0.0, -0.0455, 0.0901), (0.0, -0.0455, 0.4736), 0.0766),
    ("upper_arm_link", (0.0, -0.047, 0.5998), (0.0, -0.047, 0.5998), 0.0944),
    ("forearm_link", (0.0, -0.0008, 0.0107), (0.0, 0.0128, 0.0107), 0.0880),
    ("forearm_link", (0.0, -0.0013, 0.08), (0.0, -0.0013, 0.4952), 0.0455),
    ("forearm_link", (0.0, 0.0015, 0.5624), (0.0, 0.0134, 0.5624), 0.0743),
    ("wrist_1_link", (0.0, 0.1109, -0.0034), (0.0, 0.1109, 0.0163), 0.0684),
    ("wrist_2_link", (0.0, -0.0038, 0.112), (0.0, 0.0158, 0.112), 0.0683),
    ("wrist_3_link", (0.0, 0.0707, 0.001), (0.0, 0.0707, 0.001), 0.0470),
)
DEFAULT_MAX_ROWS = 16


@njit
def link_rows_into(H: np.ndarray, Jw: np.ndarray, cg: np.ndarray, cl: np.ndarray,
                   ca: np.ndarray, cb: np.ndarray, cr: np.ndarray, cmask: np.ndarray,
                   n_links: int, mp: np.ndarray, mn: np.ndarray, md: np.ndarray,
                   munc: np.ndarray, mmat: np.ndarray, mapp: np.ndarray,
                   mactive: np.ndarray, growth: np.ndarray, extent: float, cos_h: float,
                   sin_h: float, qd_now: np.ndarray, dt: float, v_max: float, v_retreat: float,
                   influence_m: float, human_stop_m: float, metal_stop_m: float,
                   sphere_threshold: float, a_max: float, t_r: float, a_stop: float,
                   max_rows: int, G: np.ndarray, h: np.ndarray, m0: int,
                   pd: np.ndarray, px: np.ndarray, pu: np.ndarray, pc: np.ndarray,
                   row_link: np.ndarray, row_entry: np.ndarray, row_dist: np.ndarray,
                   row_x: np.ndarray, jx0: np.ndarray) -> tuple:
    """Rows m0.. of ``G qd <= h`` (module docstring).  Returns (rows written, the
    smallest gap over all pairs [m], inf without entries).

    H (joints, 4, 4): world placements of the capsules' parent joints (``cg`` indexes
    them); Jw (6, nv): pinocchio's world joint Jacobian (data.J); cl the link of each
    capsule (0..n_links-1); cmask (capsules, nv) 1 where a joint moves the capsule.
    pd/px/pu/pc: per-(link, entry) work arrays.  jx0 (3, nv) gets the point Jacobian
    of the first row's point (the nearest pair), for its speed limit (eq. 16-17).
    """
    cap = mp.shape[0]
    ncap = ca.shape[0]
    nv = Jw.shape[1]
    for k in range(n_links * cap):
        pd[k] = np.inf
    u = np.empty(3)
    x = np.empty(3)
    a = np.empty(3)
    b = np.empty(3)
    o = np.empty(3)
    best = np.inf
    # Every point of a cap lies within its chord 2 d sin(half / 2) of its centre o, so
    # cap_distance(x) >= |x - o| - chord: a point that cannot come under both eq. 19's
    # influence distance and the best gap so far changes no row and not the minimum, and
    # is not evaluated (nor the capsule's ends, once its point nearest to o is out).
    chord_per_d = cap_chord_per_d(sin_h)
    for c in range(ncap):
        g = cg[c]
        for r in range(3):
            a[r] = H[g, r, 3] + H[g, r, 0] * ca[c, 0] + H[g, r, 1] * ca[c, 1] \
                + H[g, r, 2] * ca[c, 2]
            b[r] = H[g, r, 3] + H[g, r, 0] * cb[c, 0] + H[g, r, 1] * cb[c, 1] \
                + H[g, r, 2] * cb[c, 2]
        ab2 = 0.0
        for r in range(3):
            ab2 += (b[r] - a[r]) ** 2
        for e in range(cap):
            if not mactive[e]:
                continue
            for r in range(3):
                o[r] = mp[e, r] + md[e] * mn[e, r]
            tproj = 0.0
            if ab2 > 1e-12:
                for r in range(3):
                    tproj += (o[r] - a[r]) * (b[r] - a[r])
                tproj = min(max(tproj / ab2, 0.0), 1.0)
            k = cl[c] * cap + e
            slack = md[e] * chord_per_d + cr[c] + munc[e] + extent + 1e-9
            for s in range(3):
                tt = tproj if s == 0 else (0.0 if s == 1 else 1.0)
                if s > 0 and ab2 <= 1e-12:
                    break
                r2 = 0.0
                for r in range(3):
                    x[r] = a[r] + tt * (b[r] - a[r])
                    r2 += (x[r] - o[r]) ** 2
                if math.sqrt(r2) - slack >= max(best, influence_m):
                    if s == 0:
                        break  # the ends are farther from o
                    continue
                dd = cap_distance(x, mp[e], mn[e], md[e], cos_h, sin_h, u) - cr[c] \
                    - munc[e] - extent
                if dd < pd[k]:
                    pd[k] = dd
                    pc[k] = c
                    for r in range(3):
                        # the capsule's surface point toward the cap
                        px[k, r] = x[r] + cr[c] * u[r]
                        pu[k, r] = u[r]
                if dd < best:
                    best = dd
    dv = a_max * dt
    m = m0
    nr = 0
    while nr < max_rows and m < G.shape[0]:
        kmin = -1
        dmin = influence_m
        for k in range(n_links * cap):
            if pd[k] < dmin:
                dmin = pd[k]
                kmin = k
        if kmin < 0:
            break
        pd[kmin] = np.inf
        e = kmin % cap
        c = pc[kmin]
        # J_x = J_lin + J_ang x x (world axes), masked to the joints moving the link
        nv_dot = 0.0
        v2 = 0.0
        vx = np.zeros(3)
        for j in range(nv):
            if cmask[c, j] == 0.0:
                G[m, j] = 0.0
                if nr == 0:
                    jx0[0, j] = jx0[1, j] = jx0[2, j] = 0.0
                continue
            wx, wy, wz = Jw[3, j], Jw[4, j], Jw[5, j]
            X0, X1, X2 = px[kmin, 0], px[kmin, 1], px[kmin, 2]
            j0 = Jw[0, j] + wy * X2 - wz * X1
            j1 = Jw[1, j] + wz * X0 - wx * X2
            j2 = Jw[2, j] + wx * X1 - wy * X0
            G[m, j] = pu[kmin, 0] * j0 + pu[kmin, 1] * j1 + pu[kmin, 2] * j2
            if nr == 0:
                jx0[0, j], jx0[1, j], jx0[2, j] = j0, j1, j2
            vx[0] += j0 * qd_now[j]
            vx[1] += j1 * qd_now[j]
            vx[2] += j2 * qd_now[j]
        for r in range(3):
            nv_dot += pu[kmin, r] * vx[r]
            v2 += vx[r] * vx[r]
        ds = metal_stop_m if mmat[e] == METAL else human_stop_m
        v_a = min(max(v_max * (dmin - ds) / (influence_m - ds), -v_retreat), v_max)
        speed = math.sqrt(v2)
        nrv = max(0.0, 1.0 - dv / speed) * nv_dot if speed > sphere_threshold else 0.0
        x_a = v_a if nrv <= 0.0 else max(v_a - nrv, 0.0)
        bound = x_a + nrv
        vh = max(growth[mmat[e]], mapp[e]) if mmat[e] == HUMAN else growth[mmat[e]]
        v_stop = ssd.approach_limit(dmin - ds, vh, t_r, a_stop)
        h[m] = min(bound, v_stop)
        row_link[nr] = cl[c]
        row_entry[nr] = e
        row_dist[nr] = dmin
        for r in range(3):
            row_x[nr, r] = px[kmin, r]
        m += 1
        nr += 1
    return m - m0, best


class LinkConstraints:
    """The capsule model of the arm and the per-tick rows toward the memory."""

    def __init__(self, model: pin.Model, memory: ObstacleMemory,
                 max_rows: int = DEFAULT_MAX_ROWS) -> None:
        links: list[str] = []
        joints: list[int] = []
        cg, cl, ca, cb, cr, cmask = [], [], [], [], [], []
        for link, a, b, r in CAPSULES:
            fid = model.getFrameId(link, pin.FrameType.BODY)
            fr = model.frames[fid]
            if link not in links:
                links.append(link)
            if fr.parentJoint not in joints:
                joints.append(fr.parentJoint)
            M = fr.placement  # link frame in its parent joint's frame
            cg.append(joints.index(fr.parentJoint))
            cl.append(links.index(link))
            ca.append(M.act(np.asarray(a, float)))
            cb.append(M.act(np.asarray(b, float)))
            cr.append(r)
            mask = np.zeros(model.nv)
            for j in model.supports[fr.parentJoint]:
                if j > 0:
                    mask[model.joints[j].idx_v] = 1.0
            cmask.append(mask)
        self.link_names = tuple(links)
        self._joints = tuple(joints)
        self.cg = np.array(cg, dtype=np.int64)
        self.cl = np.array(cl, dtype=np.int64)
        self.ca, self.cb = np.array(ca), np.array(cb)
        self.cr = np.array(cr)
        self.cmask = np.array(cmask)
        self.memory = memory
        self.max_rows = max_rows
        self.H = np.zeros((len(joints), 4, 4))
        nl, cap = len(links), memory.capacity
        self._pd = np.zeros(nl * cap)
        self._px = np.zeros((nl * cap, 3))
        self._pu = np.zeros((nl * cap, 3))
        self._pc = np.zeros(nl * cap, dtype=np.int64)
        self.row_link = np.zeros(max_rows, dtype=np.int64)
        self.row_entry = np.zeros(max_rows, dtype=np.int64)
        self.row_dist = np.zeros(max_rows)
        self.row_x = np.zeros((max_rows, 3))
        self.jx0 = np.zeros((3, model.nv))
        self.n_rows = 0
        self.min_gap = math.inf
        self._names = tuple(tuple(f"link:{name}:{e}" for e in range(cap)) for name in links)

    def capsules_world(self, data: pin.Data) -> list[tuple[str, np.ndarray, np.ndarray,
                                                          float]]:
        """The capsules in the world at the placements of ``data`` (slow path)."""
        out = []
        for c in range(len(self.cr)):
            M = data.oMi[self._joints[int(self.cg[c])]]
            out.append((self.link_names[int(self.cl[c])], M.act(self.ca[c]),
                        M.act(self.cb[c]), float(self.cr[c])))
        return out

    def rows_into(self, data: pin.Data, qd_now: np.ndarray, dt: float,
                  lim_args: tuple[float, ...], G: np.ndarray, h: np.ndarray,
                  m0: int) -> int:
        """Write the rows (module docstring) from row ``m0``; ``data`` holds the joint
        placements and Jacobians of this tick (``Kinematics.update``); ``lim_args``:
        ``SafetyLimits.kernel_args()``.  Returns the number of rows written."""
        H = self.H
        omi = data.oMi
        for g, j in enumerate(self._joints):
            H[g] = omi[j].homogeneous
        mem = self.memory
        v_max, v_ret, infl_mm, hs_mm, ms_mm, thr, a_max = lim_args
        k, best = link_rows_into(
            H, data.J, self.cg, self.cl, self.ca, self.cb, self.cr, self.cmask,
            len(self.link_names), mem.p, mem.n, mem.d, mem.uncertainty, mem.material,
            mem.approach, mem.active, mem.growth, mem.extent, mem.cos_h, mem.sin_h, qd_now, dt,
            v_max, v_ret, infl_mm / 1000.0, hs_mm / 1000.0, ms_mm / 1000.0, thr, a_max,
            ssd.LATENCY_S, ssd.STOP_DECEL_M_S2, self.max_rows, G, h, m0, self._pd,
            self._px, self._pu, self._pc, self.row_link, self.row_entry, self.row_dist,
            self.row_x, self.jx0)
        self.n_rows = k
        self.min_gap = best
        return k

    def nearest_material(self) -> int:
        """The material code of the first row's entry (the nearest pair); NONE without
        rows."""
        return int(self.memory.material[int(self.row_entry[0])]) if self.n_rows else 0

    def nearest_direction(self) -> np.ndarray:
        """The unit direction u of the first row (the nearest pair), from its link point
        toward the cap: the row is ``u . (jx0 qd) <= h``.  Valid while ``n_rows``."""
        cap = self.memory.capacity
        return self._pu[int(self.row_link[0]) * cap + int(self.row_entry[0])]

    def row_names(self) -> list[str]:
        """The ``qp_active`` names of the rows of the last ``rows_into``, in row order:
        ``link:<link>:<memory entry>``."""
        n = self.n_rows
        names = self._names
        return [names[lk][e] for lk, e in zip(self.row_link[:n].tolist(),
                                               self.row_entry[:n].tolist(), strict=True)]


def warm_up() -> None:
    """Compile (or load) ``link_rows_into`` with the controller's argument types."""
    cap, nl = 2, 1
    z3 = np.zeros((1, 3))
    f = np.zeros(cap)
    link_rows_into(
        np.tile(np.eye(4), (1, 1, 1)), np.asfortranarray(np.zeros((6, 6))),
        np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64), z3, z3, np.ones(1),
        np.ones((1, 6)), nl, np.zeros((cap, 3)), np.tile([0.0, 0.0, 1.0], (cap, 1)),
        f + 0.1, f, np.zeros(cap, dtype=np.int64), f, np.ones(cap, dtype=np.bool_),
        np.zeros(4), 0.05, 0.7, 0.7, np.zeros(6), 0.008, 1.0, 0.1, 0.2, 0.05, 0.02, 0.05, 5.0,
        ssd.LATENCY_S, ssd.STOP_DECEL_M_S2, 2, np.zeros((4, 6)), np.zeros(4), 0,
        np.zeros(nl * cap), np.zeros((nl * cap, 3)), np.zeros((nl * cap, 3)),
        np.zeros(nl * cap, dtype=np.int64), np.zeros(2, dtype=np.int64),
        np.zeros(2, dtype=np.int64), np.zeros(2), np.zeros((2, 3)), np.zeros((3, 6)))
