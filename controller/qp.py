"""The safety QP of the paper's section IV (eqs. 14-19), solved with piqp.

``SafetyQP`` holds one dense piqp solver, set up once with fixed sizes and updated every
tick: objective eq. 14 over stacked task rows, joint bounds eq. 15 as the variable box,
and up to ``max_rows`` linear inequality rows ``G qd <= h`` (Cartesian velocity limit
eqs. 16-17, obstacle directions eq. 19); unused rows are padded inactive (``0 <= big``)
so the sizes never change.  The acceleration limit eq. 18 is applied after the solve
(``acceleration_limit``).  Every returned solution is checked against every constraint;
an infeasible, failed or violating solve returns ``ok=False`` and a zero velocity, is
counted, and the caller stops under the acceleration limit (``controlled_stop``).

Units: joint velocities rad/s, Cartesian velocities m/s, distances mm where named so.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import piqp

from controller import kernels as K

# Inactive padding rows: 0 <= PAD_BOUND.  Finite: piqp handles a change between an infinite
# and a finite bound on update badly; and a slack of the same order as the real rows' keeps
# the interior point iterations few (1e6 here cost 4 more iterations than 1).
PAD_BOUND = 1.0
# A returned solution must satisfy every row within this (absolute, + relative to |h|).
FEAS_TOL = 1e-6
ACTIVE_TOL = 1e-5

_STATUS = {
    piqp.PIQP_SOLVED: "solved",
    piqp.PIQP_MAX_ITER_REACHED: "max_iter",
    piqp.PIQP_PRIMAL_INFEASIBLE: "primal_infeasible",
    piqp.PIQP_DUAL_INFEASIBLE: "dual_infeasible",
    piqp.PIQP_NUMERICS: "numerics",
    piqp.PIQP_UNSOLVED: "unsolved",
    piqp.PIQP_INVALID_SETTINGS: "invalid_settings",
}


@dataclass
class QPResult:
    qd: np.ndarray           # (n,) joint velocities [rad/s]; zeros when not ok
    ok: bool
    status: str              # "solved" or why not (piqp status, "bad_input", ...)
    active: list[int]        # indices of the G rows at their bound
    iterations: int
    active_bounds: list[int] = field(default_factory=list)  # joints at a velocity bound
    max_violation: float = 0.0  # largest constraint violation of the solver's answer


class SafetyQP:
    """Eq. 14 under eqs. 15-17 and 19: one piqp DenseSolver, updated every tick."""

    def __init__(self, n: int = 6, max_rows: int = 32, mu: float = 0.01,
                 eps: float = 1e-8, max_iter: int = 100) -> None:
        if n < 1 or max_rows < 0 or mu < 0.0:
            raise ValueError(f"SafetyQP: n={n}, max_rows={max_rows}, mu={mu}")
        self.n, self.max_rows, self.mu = n, max_rows, float(mu)
        self.solves = 0
        self.failures = 0
        self.failures_by_status: dict[str, int] = {}
        self._P = np.asfortranarray(np.eye(n) * max(self.mu, 1e-9))
        self._c = np.zeros(n)
        self._G = np.asfortranarray(np.zeros((max_rows, n)))
        self._hu = np.full(max_rows, PAD_BOUND)
        self._xl = np.full(n, -1.0)
        self._xu = np.full(n, 1.0)
        self._row_active = np.zeros(max_rows, dtype=bool)
        self._bound_active = np.zeros(n, dtype=bool)
        self._m = max_rows  # rows filled by the last solve (all padded rows re-zeroed first)
        s = piqp.DenseSolver()
        s.settings.verbose = False
        s.settings.eps_abs = eps
        s.settings.eps_rel = eps
        s.settings.max_iter = max_iter
        s.settings.preconditioner_iter = 0
        s.setup(self._P, self._c, None, None, self._G, None, self._hu, self._xl, self._xu)
        self._solver = s

    def _fail(self, status: str, iterations: int = 0, violation: float = 0.0) -> QPResult:
        self.failures += 1
        self.failures_by_status[status] = self.failures_by_status.get(status, 0) + 1
        return QPResult(np.zeros(self.n), False, status, [], iterations, [], violation)

    def solve(self, J: np.ndarray, xdot: np.ndarray, weights: np.ndarray,
              qd_lb: np.ndarray, qd_ub: np.ndarray,
              G: np.ndarray | None = None, h: np.ndarray | None = None) -> QPResult:
        """min 1/2 sum_k w_k (xdot_k - J_k qd)^2 + mu/2 |qd|^2 (eq. 14)
        s.t. G qd <= h (eqs. 16-17, 19) and qd_lb <= qd <= qd_ub (eq. 15)."""
        n = self.n
        J = _f64(J)
        xdot = _f64(xdot)
        w = _f64(weights)
        lb = _f64(qd_lb)
        ub = _f64(qd_ub)
        if G is None or h is None:
            G, h = self._G[:0], self._hu[:0]
        G = np.asarray(G, dtype=float)
        h = np.asarray(h, dtype=float)
        m = h.shape[0] if h.ndim == 1 else -1
        k = xdot.shape[0] if xdot.ndim == 1 else -1
        if J.shape != (k, n) or w.shape != (k,) or lb.shape != (n,) or ub.shape != (n,) \
                or G.shape != (m, n):
            self.solves += 1
            return self._fail("bad_input")
        if m > self.max_rows:
            self.solves += 1
            return self._fail("too_many_rows")
        self._G[:m] = G
        self._hu[:m] = h
        return self.solve_rows(J, xdot, w, lb, ub, m)

    def count_infeasible(self) -> None:
        """Count a problem known infeasible without a solve (``beyond_polytope``) as the
        solver's own verdict is counted: one solve, one ``primal_infeasible`` failure."""
        self.solves += 1
        self._fail("primal_infeasible")

    @property
    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        """The row buffers (G (max_rows, n), h (max_rows,)) that ``solve_rows`` reads."""
        return self._G, self._hu

    def solve_rows(self, J: np.ndarray, xdot: np.ndarray, w: np.ndarray, lb: np.ndarray,
                   ub: np.ndarray, m: int) -> QPResult:
        """``solve`` with the first ``m`` rows already written into ``rows`` (the
        controller's per-tick path: no copies).  J, xdot, w, lb, ub: C-contiguous float64
        of the shapes ``solve`` checks."""
        self.solves += 1
        G, hu = self._G, self._hu
        if self._m > m:  # rows used last time and not now: inactive padding again
            G[m:self._m] = 0.0
            hu[m:self._m] = PAD_BOUND
        self._m = m
        code = K.qp_prepare(J, xdot, w, self.mu, lb, ub, G, hu, m, self._P, self._c)
        if code:
            return self._fail("bad_input" if code == 1 else "primal_infeasible")
        s = self._solver
        # P is symmetric: its transpose is the F-ordered view piqp wants, without a copy.
        s.update(P=self._P.T, c=self._c, G=G, h_u=hu, x_l=lb, x_u=ub)
        st = s.solve()
        it = int(s.result.info.iter)
        if st != piqp.PIQP_SOLVED:
            return self._fail(_STATUS.get(st, str(st)), it)
        # The interior point answer may sit a hair outside the box: the box is exact.
        qd = np.empty(self.n)
        viol = K.qp_check(s.result.x, lb, ub, G, hu, m, ACTIVE_TOL, qd, self._row_active,
                          self._bound_active)
        if not math.isfinite(viol):
            return self._fail("numerics", it)
        if viol > FEAS_TOL:
            return self._fail("constraint_violation", it, viol)
        active = np.flatnonzero(self._row_active[:m]).tolist() if m else []
        return QPResult(qd, True, "solved", active, it,
                        np.flatnonzero(self._bound_active).tolist(), viol)


def damped_least_squares(J: np.ndarray, xdot: np.ndarray, weights: np.ndarray,
                         mu: float) -> np.ndarray:
    """Unconstrained eq. 14: qd = (J^T W J + mu I)^-1 J^T W xdot (variants vac, vac+fuzzy).

    Solved by Cholesky (mu > 0 makes the matrix positive definite); raises
    ``ValueError`` on negative weights, non-finite data or a singular system.
    """
    J = _f64(J)
    n = J.shape[1]
    out = np.zeros(n)
    if not K.dls_solve(J, _f64(xdot), _f64(weights), float(mu), np.empty((n, n)),
                       np.empty(n), out):
        raise ValueError("damped_least_squares: bad weights or data, or singular")
    return out


def _f64(a: np.ndarray) -> np.ndarray:
    """``a`` as a C-contiguous float64 array (no copy when it is one already)."""
    return np.ascontiguousarray(a, dtype=np.float64)


def scale_into_bounds(qd: np.ndarray, qd_lb: np.ndarray, qd_ub: np.ndarray) -> np.ndarray:
    """Scale ``qd`` uniformly (direction kept) into ``qd_lb <= qd <= qd_ub`` (lb <= 0 <= ub)."""
    qd = np.asarray(qd, dtype=float)
    s = 1.0
    for v, lo, hi in zip(qd.tolist(), np.asarray(qd_lb).tolist(), np.asarray(qd_ub).tolist(),
                         strict=True):
        if v > hi:
            s = min(s, hi / v if v > 0.0 else 0.0)
        elif v < lo:
            s = min(s, lo / v if v < 0.0 else 0.0)
    return qd * max(s, 0.0)


# ---------------------------------------------------------------------------
# Eq. 15: joint position and velocity limits


def joint_limit_bounds(q: np.ndarray, q_lower: np.ndarray, q_upper: np.ndarray,
                       qd_max: np.ndarray, a_max: np.ndarray | float | None = None,
                       dt: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Joint velocity bounds from eq. 15: no motion further out at or past a position limit.

    With ``a_max`` the bound toward a limit also shrinks with the distance s left, so that
    the joint can still stop there decelerating at ``a_max`` by ``a dt`` per tick of ``dt``:
    v <= sqrt(2 a s) - a dt / 2 (the discrete braking distance from v is at most
    v^2 / 2a + v dt / 2 + a dt^2 / 8, and along this curve each tick's bound is exactly
    a dt below the last, so it can be followed).  Eq. 15 alone lets a joint reach its
    limit at full speed.  Always lb <= 0 <= ub, so qd = 0 satisfies them.
    """
    q = _f64(q).reshape(-1)
    n = q.shape[0]
    if a_max is None:
        al, use = np.zeros(n), False
    else:
        al, use = np.broadcast_to(np.asarray(a_max, dtype=float).reshape(-1), (n,)).copy(), True
    lb, ub = np.empty(n), np.empty(n)
    K.joint_limit_bounds_into(q, _f64(q_lower).reshape(-1), _f64(q_upper).reshape(-1),
                              _f64(qd_max).reshape(-1), al, use, float(dt), lb, ub)
    return lb, ub


# ---------------------------------------------------------------------------
# Eqs. 16-17: Cartesian velocity limit from the nearest distance and its material

# |v| <= V is replaced by the 14 faces of a truncated cube: |v_x|, |v_y|, |v_z| <= c V and
# |v_x| +- |v_y| +- |v_z| <= o V.  Its vertices, (+-c, +-(o - c), 0) and permutations, lie
# on the sphere (c^2 + (o - c)^2 = 1), so the polytope is INSIDE the ball (conservative:
# every allowed velocity has |v| <= V), and it allows at least c V = 0.807 V in every
# direction (c chosen so that the cube and octahedron faces are equally far: c = o / sqrt 3).
_C = 1.0 / math.sqrt(1.0 + (math.sqrt(3.0) - 1.0) ** 2)
_O = math.sqrt(3.0) * _C
FACES = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
    + [[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=float)
FACE_BOUNDS = np.array([_C] * 6 + [_O] * 8)
CARTESIAN_ROWS = len(FACES)
CARTESIAN_INRADIUS = _C
# Its 24 vertices: (+-c, +-(o - c), 0) and their permutations.
POLYTOPE_VERTICES = np.array(sorted({
    tuple(np.array([sx * _C, sy * (_O - _C), 0.0])[list(perm)].tolist())
    for perm in itertools.permutations(range(3)) for sx in (1, -1) for sy in (1, -1)}))


def beyond_polytope(h_row: float, u: np.ndarray, v_allowed: float) -> bool:
    """True when the row ``u . w <= h_row`` (u a unit vector, w the velocity of a point
    that eq. 16's polytope bounds at ``v_allowed``) holds for no w in that polytope:
    ``h_row`` is below the polytope's smallest ``u . w``, -v_allowed max_k(-u . vertex_k),
    by more than FEAS_TOL.  Then no qd meets both, whatever the point's Jacobian: the QP
    with those rows is infeasible, a certificate that costs no solve."""
    return bool(K.row_below_polytope(float(h_row), _f64(u), float(v_allowed),
                                     POLYTOPE_VERTICES, FEAS_TOL))


def cartesian_velocity_rows(J_tcp: np.ndarray, v_allowed: float
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Rows G qd <= h enforcing |J_tcp qd| <= v_allowed conservatively (eq. 16).

    Returns 14 rows (see the polytope above), or none when ``v_allowed`` is infinite.
    """
    if not math.isfinite(v_allowed):
        return np.zeros((0, np.shape(J_tcp)[1])), np.zeros(0)
    Jp = _f64(J_tcp)
    G, h = np.empty((CARTESIAN_ROWS, Jp.shape[1])), np.empty(CARTESIAN_ROWS)
    K.cartesian_rows_into(Jp, max(float(v_allowed), 0.0), FACES, FACE_BOUNDS, G, h, 0)
    return G, h


@dataclass(frozen=True)
class SafetyLimits:
    """Parameters of eqs. 16-17 and 19 (see docs/controller.md, "QP (eqs. 14-19)")."""

    # eq. 17, x_s = k * d_min: 1/s, so d_min = 100 mm allows 0.1 m/s near a human
    human_speed_gain_per_s: float = 1.0
    metal_speed_gain_per_s: float = 3.0
    # never below this (the arm must still be able to move out of the way)
    human_speed_floor_m_s: float = 0.05
    metal_speed_floor_m_s: float = 0.1
    # eq. 19 velocity damper: v_a(d) = v_max (d - d_s) / (d_i - d_s)
    influence_mm: float = 200.0
    human_stop_mm: float = 50.0
    metal_stop_mm: float = 20.0
    approach_max_m_s: float = 1.0
    retreat_max_m_s: float = 0.1
    # Fig. 9: below this speed the velocity sphere is centred at 0 (all directions equal)
    sphere_speed_threshold_m_s: float = 0.05
    # Cartesian acceleration bound used to shift the sphere (speed change per tick)
    max_acceleration_m_s2: float = 5.0

    def kernel_args(self) -> tuple[float, ...]:
        """The eq. 19 parameters in ``kernels.obstacle_rows_into``'s order."""
        return (self.approach_max_m_s, self.retreat_max_m_s, self.influence_mm,
                self.human_stop_mm, self.metal_stop_mm, self.sphere_speed_threshold_m_s,
                self.max_acceleration_m_s2)

    @classmethod
    def from_config(cls, ctrl: object) -> SafetyLimits:
        """Defaults, with the detection limit and acceleration of ``cfg.controller``."""
        return cls(influence_mm=float(getattr(ctrl, "detection_limit_mm", 200.0)),
                   max_acceleration_m_s2=float(getattr(ctrl, "max_acceleration_m_s2", 5.0)))


def _is_metal(material: str | None) -> bool:
    # Anything not positively classified as metal is treated as a human (conservative).
    return material == "metal"


def cartesian_speed_limit(d_min_mm: float | None, material: str | None,
                          lim: SafetyLimits = SafetyLimits()) -> float:
    """Eq. 17: the TCP speed allowed with the nearest obstacle at ``d_min_mm`` [m/s].

    math.inf when nothing is within the influence distance.
    """
    if d_min_mm is None or not math.isfinite(d_min_mm) or d_min_mm >= lim.influence_mm:
        return math.inf
    d_m = max(float(d_min_mm), 0.0) / 1000.0
    if _is_metal(material):
        return max(lim.metal_speed_gain_per_s * d_m, lim.metal_speed_floor_m_s)
    return max(lim.human_speed_gain_per_s * d_m, lim.human_speed_floor_m_s)


# ---------------------------------------------------------------------------
# Eq. 19, Fig. 9: obstacle direction constraints


def obstacle_speed_limit(d_mm: float, material: str | None,
                         lim: SafetyLimits = SafetyLimits()) -> float:
    """v_a(d): the speed allowed toward an obstacle at ``d_mm`` [m/s] (velocity damper).

    v_max at the influence distance, 0 at the stop distance d_s (the restricted zone of
    Fig. 9 is then the whole hemisphere toward the obstacle), negative below d_s (the point
    must move away), clipped to [-retreat_max, approach_max].
    """
    ds = lim.metal_stop_mm if _is_metal(material) else lim.human_stop_mm
    if d_mm >= lim.influence_mm:
        return lim.approach_max_m_s
    v = lim.approach_max_m_s * (d_mm - ds) / (lim.influence_mm - ds)
    return min(max(v, -lim.retreat_max_m_s), lim.approach_max_m_s)


def sphere_center(v_point: np.ndarray, dt: float,
                  lim: SafetyLimits = SafetyLimits()) -> np.ndarray:
    """r_v of eq. 19: where Fig. 9's velocity sphere is centred for a point moving at v_point.

    Zero below the speed threshold (all directions treated equally); otherwise the current
    velocity shortened by the change the acceleration bound allows in one tick, i.e. the
    slowest velocity the point can reach by the next tick.
    """
    v = np.asarray(v_point, dtype=float)
    speed = math.sqrt(float(v @ v))
    if speed <= lim.sphere_speed_threshold_m_s:
        return np.zeros(3)
    dv = lim.max_acceleration_m_s2 * dt
    return v * max(0.0, 1.0 - dv / speed)


def relative_allowed_speed(v_a: float, n: np.ndarray, r_v: np.ndarray) -> float:
    """x'_a of eq. 19: the allowed speed toward the obstacle, relative to the sphere centre.

    Moving away (n.r_v <= 0): x'_a = v_a, so the bound n.v <= v_a + n.r_v tightens (the
    point keeps retreating, no oscillation back).  Approaching faster than the acceleration
    bound can undo in one tick (n.r_v > 0): relaxed only to what is reachable,
    x'_a = max(v_a - n.r_v, 0), so the bound becomes max(v_a, n.r_v): never above the
    current approach speed.
    """
    nr = float(np.dot(n, r_v))
    return v_a if nr <= 0.0 else max(v_a - nr, 0.0)


def obstacle_rows(n_i: np.ndarray, J_i: np.ndarray, v_allowed_i: float, r_v: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 19: d^T J qd <= x'_a + d^T r_v for one sensor (d = n_i, its outward normal,
    which points at the obstacle it sees)."""
    n = np.asarray(n_i, dtype=float)
    G = (n @ np.asarray(J_i, dtype=float)).reshape(1, -1)
    return G, np.array([float(v_allowed_i) + float(n @ np.asarray(r_v, dtype=float))])


def sensor_obstacle_rows(n_i: np.ndarray, J_i: np.ndarray, d_mm: float, material: str | None,
                         qd_now: np.ndarray, dt: float, lim: SafetyLimits = SafetyLimits()
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 19 for one sensor seeing an obstacle, from its distance and the current qd."""
    v_a = obstacle_speed_limit(d_mm, material, lim)
    r_v = sphere_center(np.asarray(J_i) @ np.asarray(qd_now, dtype=float), dt, lim)
    return obstacle_rows(n_i, J_i, relative_allowed_speed(v_a, n_i, r_v), r_v)


def obstacle_rows_batch(N: np.ndarray, Js: np.ndarray, d_mm: np.ndarray,
                        metal: np.ndarray, qd_now: np.ndarray, dt: float,
                        lim: SafetyLimits = SafetyLimits()) -> tuple[np.ndarray, np.ndarray]:
    """``sensor_obstacle_rows`` for k sensors at once (one row each), vectorised.

    N (k, 3) normals, Js (k, 3, 6) point Jacobians, d_mm (k,) distances, metal (k,) bool.
    """
    N, Js = _f64(N), _f64(Js)
    k = N.shape[0]
    G, h = np.empty((k, Js.shape[2])), np.empty(k)
    K.obstacle_rows_into(N, Js, _f64(d_mm), np.ascontiguousarray(metal, dtype=bool),
                         np.ones(k, dtype=bool), _f64(qd_now), float(dt), *lim.kernel_args(),
                         G, h, np.empty(k, dtype=np.int64))
    return G, h


# ---------------------------------------------------------------------------
# Eq. 18: joint acceleration limit, after the solve


def acceleration_limit(qd_prev: np.ndarray, qd: np.ndarray, a_max_joint: np.ndarray | float,
                       dt: float) -> np.ndarray:
    """Scale the change qd - qd_prev uniformly so that every |dqd_j| / dt <= a_j (eq. 18).

    The direction of the change is kept; the result lies on the segment from qd_prev to qd.
    """
    qd_prev, qd = _f64(qd_prev).reshape(-1), _f64(qd).reshape(-1)
    n = qd.shape[0]
    a = np.broadcast_to(np.asarray(a_max_joint, dtype=float).reshape(-1), (n,)).copy()
    out = np.empty(n)
    K.acceleration_limit_into(qd_prev, qd, a, float(dt), out)
    return out


def controlled_stop(qd_prev: np.ndarray, a_max_joint: np.ndarray | float,
                    dt: float) -> np.ndarray:
    """One tick of a stop: toward zero velocity within the acceleration limit (eq. 18)."""
    return acceleration_limit(qd_prev, np.zeros_like(np.asarray(qd_prev, dtype=float)),
                              a_max_joint, dt)
