"""Obstacle memory: what the boards have reported, kept in the world frame after it leaves
every board's field (issue 11; docs/controller.md, "Obstacle memory").

A board reports the distance ``d`` of the nearest object anywhere in its field, a cone of
45 degrees half-angle about its outward normal (robot_iface/sensing.py).  What one reading
proves is that an object surface point lies on the **cap** ``{p + d u : angle(u, n) <= 45
deg}`` (p the board's point, n its normal, from forward kinematics).  Each entry keeps that
cap, not a guessed point: the distance from any point of the arm to the cap is exact in
closed form (``cap_distance``), equals ``d`` at the board itself, and is the pessimistic
distance to the observed object point for every other part of the arm.

An entry also keeps the material and approach speed of the reading and an uncertainty
radius that grows from the last time a board saw it, at a rate that depends on how the
object may move (static metal slowly, a person fast; ``GROWTH_M_S``).  It goes when

- the arm's motion shows it gone: each of its 37 cover points (``cover_samples``: the
  cap's centre and three rings) has been inside some board's field, with the ball of the
  cover point's share of the cap and the uncertainty around it all inside that field,
  while that board read clear of that ball by ``CLEAR_MARGIN_M``: the whole cap has then
  been seen empty, wherever on it the object was;
- the board that saw it, still within ``SAME_ENTRY_MOVE_M`` and ``SAME_ENTRY_COS`` of the
  pose it saw it from (moved back along its normal, sideways less than ``STILL_MOVE_M``)
  and with every frame point of the cap (centre, four rim points) still inside its field
  (within ``EDGE_TOL_RAD`` of the edge) and range, reads clear of the whole cap (nothing,
  or something beyond each point's distance plus the uncertainty and ``CLEAR_MARGIN_M``)
  for ``CLEAR_HOLD_S``: the same field that held the object holds none now.  A board
  whose own motion carried the cap out of its field clears nothing this way, and one
  moving past the object leaves the pose tolerance within the hold.  (The rim points lie
  on that field's boundary, so without this rule an obstacle taken away in front of a
  board that stays put would be kept to its timeout, and the arm off its path meanwhile.
  What it gives up: a board creeping past an object at its rim, slower than 17 mm/s,
  forgets it; docs/controller.md, "Obstacle memory".)
- it times out (``TIMEOUT_S``), or its uncertainty passes ``MAX_UNCERTAINTY_M`` (the
  memory no longer bounds where a person may be: only the boards can say again).

Fixed-size arrays (``capacity`` entries, the oldest evicted when full), every per-tick
operation a compiled loop (``controller.kernels.njit``), so the tick stays fast.
"""

from __future__ import annotations

import math

import numpy as np

from controller.kernels import njit
from controller.vac import HUMAN, METAL, NONE, PLASTIC

CONE_HALF_ANGLE_RAD = math.radians(45.0)   # the boards' field (robot_iface/sensing.py)
# Uncertainty growth [m/s] once out of view, per material code (none, human, metal,
# plastic).  Human: 0.2 m/s, a hand drifting while the person waits (the scripted reaches
# move at 0.2-0.5 m/s; a reported approach speed larger than this is used instead).
# Metal: fixtures and machine parts do not wander (3 mm/s, 90 mm over its 30 s timeout).
# Plastic: a tote or a part pushed along (20 mm/s).
GROWTH_M_S = np.array([0.2, 0.2, 0.003, 0.02])
TIMEOUT_S = np.array([1.0, 2.0, 30.0, 30.0])
MAX_UNCERTAINTY_M = 0.12
CLEAR_MARGIN_M = 0.02
# The clearing by the board that saw an obstacle (module docstring) counts a cap's rim,
# which lies on that field's edge, as inside it within this much; any motion of the board
# that carries a rim point farther out keeps the entry.
EDGE_TOL_RAD = math.radians(1.0)
# ... and only once that has held for this long, the board within STILL_MOVE_M sideways
# of where it saw it: an object seen at the rim leaves the field with the slightest sideways motion
# of the board, whose clear reading then says nothing of it.  A board moving past the
# object faster than 17 mm/s leaves that tolerance within the hold; one that stays put in
# front of a place that was emptied does not.  Without the hold the arm's own
# motion past obstacles "cleared" them, and it drove into them (seed 7301, scene 324).
CLEAR_HOLD_S = 0.3
STILL_MOVE_M = 0.005
_COS_EDGE = math.cos(CONE_HALF_ANGLE_RAD + EDGE_TOL_RAD)
# What a reading shows is one point of an object, on the cap; the object goes on beyond
# the field, where no board looks.  Every gap is taken this much smaller.  50 mm (a hand's
# or forearm's radius) was the first figure; the contacts of the dev campaign (seed 4100)
# were then on the same object 60-180 mm from its remembered cap (the documented scenes
# hold boxes of up to 30 cm, cylinders up to 60 cm long, a hand and forearm 50 cm long).
# 150 mm took those contacts from 26 to 19 (docs/controller.md, "Obstacle memory").
EXTENT_M = 0.15
# A board's new reading overwrites its own latest entry while the board has moved less
# than this since it (else it starts a new one: a trail of caps along what it swept past).
SAME_ENTRY_MOVE_M = 0.02
SAME_ENTRY_COS = math.cos(math.radians(10.0))
SAME_ENTRY_DIST_M = 0.02
# The cap's frame (centre and four rim points): what the clearing by the board that saw
# it checks is still in that board's field.
N_FRAME = 5
# The points whose clearing shows a cap gone (``cover_samples``): the centre and 3 rings,
# 37 points; every point of the cap is within COVER_RADIUS_PER_D d of one of them (0.176
# d, measured on 200,000 uniform cap points), so a board that reads clear of the ball of
# that radius around each of them has seen the whole cap empty.  Five points (the frame)
# were the first rule: the object, which touches the cap at one unknown point, was then
# "shown gone" while it stood between them, and the arm drove into it (campaign scenes
# of seed 7301 and 4100; docs/controller.md, "Obstacle memory").
COVER_RINGS = 3
COVER_RADIUS_PER_D = 0.18
N_SAMPLES = 1 + 3 * COVER_RINGS * (COVER_RINGS + 1)
assert N_SAMPLES <= 63, "the cleared points are bits of an int64"
ALL_CLEARED = (1 << N_SAMPLES) - 1
DEFAULT_CAPACITY = 48

__all__ = ["ObstacleMemory", "cap_chord_per_d", "cap_distance", "HUMAN", "METAL", "NONE", "PLASTIC"]


@njit
def cap_distance(x: np.ndarray, p: np.ndarray, n: np.ndarray, d: float, cos_h: float,
                 sin_h: float, u_out: np.ndarray) -> float:
    """Distance from ``x`` to the cap {p + d u : angle(u, n) <= half} (cos_h, sin_h of the
    half-angle); ``u_out`` gets the unit direction from ``x`` to the cap's nearest point."""
    w0, w1, w2 = x[0] - p[0], x[1] - p[1], x[2] - p[2]
    rho = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    if rho < 1e-9:
        u_out[0], u_out[1], u_out[2] = n[0], n[1], n[2]
        return d
    wn = w0 * n[0] + w1 * n[1] + w2 * n[2]
    if wn >= cos_h * rho:
        # inside the cone: the nearest cap point is on the ray through x
        s = 1.0 if rho <= d else -1.0
        u_out[0], u_out[1], u_out[2] = s * w0 / rho, s * w1 / rho, s * w2 / rho
        return abs(rho - d)
    e0, e1, e2 = w0 - wn * n[0], w1 - wn * n[1], w2 - wn * n[2]
    el = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    if el < 1e-12:  # x straight behind the board: any rim point; pick one
        a0, a1, a2 = (1.0, 0.0, 0.0) if abs(n[0]) < 0.9 else (0.0, 1.0, 0.0)
        dot = a0 * n[0] + a1 * n[1] + a2 * n[2]
        e0, e1, e2 = a0 - dot * n[0], a1 - dot * n[1], a2 - dot * n[2]
        el = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    e0, e1, e2 = e0 / el, e1 / el, e2 / el
    r0 = p[0] + d * (cos_h * n[0] + sin_h * e0) - x[0]
    r1 = p[1] + d * (cos_h * n[1] + sin_h * e1) - x[1]
    r2 = p[2] + d * (cos_h * n[2] + sin_h * e2) - x[2]
    dist = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    if dist < 1e-12:
        u_out[0], u_out[1], u_out[2] = n[0], n[1], n[2]
        return 0.0
    u_out[0], u_out[1], u_out[2] = r0 / dist, r1 / dist, r2 / dist
    return dist


@njit
def _sample_point(p: np.ndarray, n: np.ndarray, d: float, k: int, cos_h: float,
                  sin_h: float, bas: np.ndarray, out: np.ndarray) -> None:
    """Point ``k`` of a cap's frame: 0 the centre, 1-4 rim points 90 degrees apart
    (``bas``: the cap's ``_cap_basis``)."""
    if k == 0:
        for c in range(3):
            out[c] = p[c] + d * n[c]
        return
    az = 0.5 * math.pi * (k - 1)
    _cap_point(p, n, d, cos_h, sin_h, math.cos(az), math.sin(az), bas, out)


@njit
def cap_chord_per_d(sin_h: float) -> float:
    """A cap's chord per unit radius, 2 sin(half / 2) (``sin_h``: sine of the half-angle):
    every point of the cap lies within this times d of its centre p + d n."""
    return 2.0 * math.sin(0.5 * math.asin(sin_h))


@njit
def _cap_basis(n: np.ndarray, out: np.ndarray) -> None:
    """Two unit vectors (rows of ``out``) normal to ``n`` and to each other: the cap's
    azimuth 0 and 90 degrees."""
    a0, a1, a2 = (1.0, 0.0, 0.0) if abs(n[0]) < 0.9 else (0.0, 1.0, 0.0)
    b0, b1, b2 = a1 * n[2] - a2 * n[1], a2 * n[0] - a0 * n[2], a0 * n[1] - a1 * n[0]
    bl = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    b0, b1, b2 = b0 / bl, b1 / bl, b2 / bl
    out[0, 0], out[0, 1], out[0, 2] = b0, b1, b2
    out[1, 0] = n[1] * b2 - n[2] * b1
    out[1, 1] = n[2] * b0 - n[0] * b2
    out[1, 2] = n[0] * b1 - n[1] * b0


@njit
def _cap_point(p: np.ndarray, n: np.ndarray, d: float, cos_a: float, sin_a: float,
               cos_z: float, sin_z: float, bas: np.ndarray, out: np.ndarray) -> None:
    """The point ``p + d u`` of the unit ``u`` at polar angle (cos_a, sin_a) from ``n`` and
    at azimuth (cos_z, sin_z) about it, from the first row of ``bas`` (``_cap_basis``)."""
    for c in range(3):
        out[c] = p[c] + d * (cos_a * n[c] + sin_a * (cos_z * bas[0, c] + sin_z * bas[1, c]))


def cover_samples(rings: int, half_angle: float) -> np.ndarray:
    """(polar angle, azimuth) of the points that cover a cap: its centre, then ``rings``
    rings at evenly spaced polar angles up to the half-angle, 6 r points on ring r (the
    ring sizes of the boards' simulated rays, robot_iface/sensing.py, whose stagger
    differs), each ring turned by half a step against the one before.  Every cap point
    is within ``COVER_RADIUS_PER_D`` d of one of them (tests/test_memory.py checks it by
    sampling)."""
    out = [(0.0, 0.0)]
    for r in range(1, rings + 1):
        k = 6 * r
        out += [(half_angle * r / rings, 2.0 * math.pi * (j + 0.5 * (r % 2)) / k)
                for j in range(k)]
    return np.array(out)


@njit
def memory_update(t: float, P: np.ndarray, N: np.ndarray, dist: np.ndarray,
                  mat: np.ndarray, app: np.ndarray, d_lim: float, range_m: float,
                  cos_h: float, sin_h: float, growth: np.ndarray, timeout: np.ndarray,
                  max_unc: float, clear_margin: float, same_move: float, same_cos: float,
                  same_dist: float, cover_cos: np.ndarray, cover_sin: np.ndarray,
                  cover_cz: np.ndarray, cover_sz: np.ndarray, cover_per_d: float,
                  mp: np.ndarray, mn: np.ndarray, md: np.ndarray, mt: np.ndarray,
                  mmat: np.ndarray, mapp: np.ndarray, mboard: np.ndarray,
                  mactive: np.ndarray, mclear: np.ndarray, munc: np.ndarray,
                  mheld: np.ndarray, hold_s: float,
                  last: np.ndarray, stats: np.ndarray) -> int:
    """One tick of the memory: store the boards' readings, clear what the boards show
    gone, age and time out the rest.  Returns the number of active entries.

    stats (4,) int64 is incremented: [stored, cleared, timed out, evicted].
    """
    cap = mp.shape[0]
    nb = P.shape[0]
    s = np.empty(3)
    near = np.empty(nb, dtype=np.int64)
    bas = np.empty((2, 3))
    chord_per_d = cap_chord_per_d(sin_h)
    # 1. store
    for i in range(nb):
        if not dist[i] < d_lim:
            continue
        e = last[i]
        reuse = False
        if e >= 0 and mactive[e] and mboard[e] == i and mmat[e] == mat[i]:
            dx = 0.0
            dn = 0.0
            for c in range(3):
                dx += (P[i, c] - mp[e, c]) ** 2
                dn += N[i, c] * mn[e, c]
            reuse = (math.sqrt(dx) < same_move and dn > same_cos
                     and abs(dist[i] - md[e]) < same_dist)
        if not reuse:
            e = -1
            oldest = 0
            for k in range(cap):
                if not mactive[k]:
                    e = k
                    break
                if mt[k] < mt[oldest]:
                    oldest = k
            if e < 0:
                e = oldest
                stats[3] += 1
            stats[0] += 1
        for c in range(3):
            mp[e, c] = P[i, c]
            mn[e, c] = N[i, c]
        md[e] = dist[i]
        mt[e] = t
        mmat[e] = mat[i]
        mapp[e] = app[i]
        mboard[e] = i
        mactive[e] = True
        mclear[e] = 0
        mheld[e] = np.nan
        munc[e] = 0.0
        last[i] = e
    # 2. age, time out, clear
    n_active = 0
    for e in range(cap):
        if not mactive[e]:
            continue
        age = t - mt[e]
        rate = max(growth[mmat[e]], mapp[e]) if mmat[e] == HUMAN else growth[mmat[e]]
        unc = rate * max(age, 0.0)
        munc[e] = unc
        if age > timeout[mmat[e]] or unc > max_unc:
            mactive[e] = False
            stats[2] += 1
            continue
        if age > 0.0:  # not refreshed this tick: may the boards show it gone?
            _cap_basis(mn[e], bas)   # for its frame and cover points
            j = mboard[e]
            if 0 <= j < nb and dist[j] > md[e] + unc + clear_margin:
                # the board that saw it, still where it saw it from, reads clear of the
                # whole cap: the field that held the object holds none now.  "Still
                # where": every sample point of the cap inside its field now (the rim
                # within EDGE_TOL_RAD of the cone's edge) and within range, so that a
                # board whose own motion carried the cap out of its field clears nothing
                dx = 0.0
                dn = 0.0
                back = 0.0
                for c in range(3):
                    dx += (P[j, c] - mp[e, c]) ** 2
                    dn += N[j, c] * mn[e, c]
                    back += (mp[e, c] - P[j, c]) * mn[e, c]
                # moved back along its normal (which keeps the cap inside its field) as
                # far as SAME_ENTRY_MOVE_M, sideways at most STILL_MOVE_M
                side = math.sqrt(max(dx - back * back, 0.0))
                inside = (math.sqrt(dx) < same_move and dn > same_cos
                          and back > -STILL_MOVE_M and side < STILL_MOVE_M)
                k = 0
                while inside and k < N_FRAME:
                    _sample_point(mp[e], mn[e], md[e], k, cos_h, sin_h, bas, s)
                    w0, w1, w2 = s[0] - P[j, 0], s[1] - P[j, 1], s[2] - P[j, 2]
                    rho = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
                    reach = rho + unc + clear_margin
                    inside = (rho > 1e-6 and reach < range_m and dist[j] > reach
                              and w0 * N[j, 0] + w1 * N[j, 1] + w2 * N[j, 2]
                              >= _COS_EDGE * rho)
                    k += 1
                if inside:
                    # for hold_s on end: a board passing the object leaves the pose
                    # tolerance within that time, one that stays put does not
                    if not mheld[e] <= t:
                        mheld[e] = t
                    if t - mheld[e] >= hold_s - 1e-9:
                        mclear[e] = ALL_CLEARED
                else:
                    mheld[e] = np.nan
            else:
                mheld[e] = np.nan
            # the ball each cover point must be seen clear of: its share of the cap
            # (COVER_RADIUS_PER_D d) and the uncertainty, all of it inside the field,
            # the reading beyond it by the margin
            ball = unc + cover_per_d * md[e]
            # the boards near enough to see any of the cap, reading beyond the nearest
            # (its points lie within the chord 2 d sin(half / 2) of its centre, so a
            # point is at least r - chord from a board r from the centre)
            n_near = 0
            chord = md[e] * chord_per_d
            for j in range(nb):
                r2 = 0.0
                for c in range(3):
                    r2 += (mp[e, c] + md[e] * mn[e, c] - P[j, c]) ** 2
                reach_min = math.sqrt(r2) - chord + ball + clear_margin
                if reach_min < range_m and dist[j] > reach_min - 1e-9:
                    near[n_near] = j
                    n_near += 1
            for k in range(cover_cos.shape[0]):
                if n_near == 0:
                    break
                if mclear[e] & (1 << k):
                    continue
                _cap_point(mp[e], mn[e], md[e], cover_cos[k], cover_sin[k], cover_cz[k],
                           cover_sz[k], bas, s)
                for jj in range(n_near):
                    j = near[jj]
                    w0, w1, w2 = s[0] - P[j, 0], s[1] - P[j, 1], s[2] - P[j, 2]
                    wn = w0 * N[j, 0] + w1 * N[j, 1] + w2 * N[j, 2]
                    if wn <= 0.0:  # behind the board
                        continue
                    rho = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
                    reach = rho + ball + clear_margin
                    # (not >: a NaN reading says nothing)
                    if rho < 0.03 or reach >= range_m or not dist[j] > reach:
                        continue
                    # in the field with its ball: angle + ball's half-angle within the
                    # field's, cos(half - ball) with ball = asin(ball / rho) < half
                    sb = ball / rho
                    if sb >= sin_h:
                        continue
                    if wn >= (cos_h * math.sqrt(1.0 - sb * sb) + sin_h * sb) * rho:
                        mclear[e] |= 1 << k
                        break
            if mclear[e] == ALL_CLEARED:
                mactive[e] = False
                stats[1] += 1
                continue
        n_active += 1
    return n_active


class ObstacleMemory:
    """The remembered obstacles (module docstring): fixed arrays, compiled updates."""

    def __init__(self, n_boards: int, capacity: int = DEFAULT_CAPACITY,
                 detection_limit_m: float = 0.2, range_m: float = 0.2) -> None:
        if capacity < 1 or n_boards < 0:
            raise ValueError(f"ObstacleMemory: capacity={capacity}, n_boards={n_boards}")
        self.capacity = capacity
        self.d_lim = float(detection_limit_m)
        self.range_m = float(range_m)
        self.cos_h = math.cos(CONE_HALF_ANGLE_RAD)
        self.sin_h = math.sin(CONE_HALF_ANGLE_RAD)
        self.growth = GROWTH_M_S.astype(float).copy()
        self.extent = EXTENT_M
        self.timeout = TIMEOUT_S.astype(float).copy()
        self.p = np.zeros((capacity, 3))
        self.n = np.zeros((capacity, 3))
        self.n[:, 2] = 1.0
        self.d = np.zeros(capacity)
        self.t = np.zeros(capacity)
        self.material = np.zeros(capacity, dtype=np.int64)
        self.approach = np.zeros(capacity)
        self.board = np.full(capacity, -1, dtype=np.int64)
        self.active = np.zeros(capacity, dtype=np.bool_)
        self.cleared = np.zeros(capacity, dtype=np.int64)
        self.uncertainty = np.zeros(capacity)
        self.held_since = np.full(capacity, np.nan)
        cover = cover_samples(COVER_RINGS, CONE_HALF_ANGLE_RAD)
        self._cover = (np.cos(cover[:, 0]), np.sin(cover[:, 0]), np.cos(cover[:, 1]),
                       np.sin(cover[:, 1]))
        self._last = np.full(n_boards, -1, dtype=np.int64)
        self.stats = np.zeros(4, dtype=np.int64)
        self.n_active = 0

    def update(self, t: float, P: np.ndarray, N: np.ndarray, dist_m: np.ndarray,
               material: np.ndarray, approach_m_s: np.ndarray) -> int:
        """Store this tick's readings (board points P, normals N in the world, distance
        [m], inf = nothing; material codes; approach speeds [m/s]), clear and age the rest.
        Returns the number of active entries."""
        self.n_active = memory_update(
            float(t), P, N, dist_m, material, approach_m_s, self.d_lim, self.range_m,
            self.cos_h, self.sin_h, self.growth, self.timeout, MAX_UNCERTAINTY_M,
            CLEAR_MARGIN_M, SAME_ENTRY_MOVE_M, SAME_ENTRY_COS, SAME_ENTRY_DIST_M,
            *self._cover, COVER_RADIUS_PER_D, self.p, self.n, self.d, self.t,
            self.material, self.approach, self.board, self.active, self.cleared,
            self.uncertainty, self.held_since, CLEAR_HOLD_S, self._last, self.stats)
        return self.n_active

    def clear(self) -> None:
        self.active[:] = False
        self.held_since[:] = np.nan
        self._last[:] = -1
        self.n_active = 0

    def distance(self, x: np.ndarray) -> tuple[float, int]:
        """Pessimistic distance [m] from the world point ``x`` to the nearest entry (cap
        distance less its uncertainty and ``EXTENT_M``), and that entry (-1, inf when
        empty).  Slow path."""
        best, arg = math.inf, -1
        u = np.empty(3)
        x = np.asarray(x, dtype=float)
        for e in np.flatnonzero(self.active).tolist():
            dd = cap_distance(x, self.p[e], self.n[e], float(self.d[e]), self.cos_h,
                              self.sin_h, u) - float(self.uncertainty[e]) - self.extent
            if dd < best:
                best, arg = dd, e
        return best, arg

    def status(self) -> dict[str, int]:
        s = self.stats.tolist()
        return {"memory_entries": int(self.n_active), "memory_stored": s[0],
                "memory_cleared": s[1], "memory_timed_out": s[2], "memory_evicted": s[3]}


def warm_up() -> None:
    """Compile (or load) the kernels with the controller's argument types."""
    m = ObstacleMemory(2, 4)
    P, N = np.zeros((2, 3)), np.tile([0.0, 0.0, 1.0], (2, 1))
    m.update(0.0, P, N, np.array([0.1, np.inf]), np.array([1, 0], dtype=np.int64),
             np.zeros(2))
    m.update(0.01, P, N, np.array([np.inf, np.inf]), np.zeros(2, dtype=np.int64),
             np.zeros(2))
    m.distance(np.zeros(3))
