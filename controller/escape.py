"""Stuck detection and escape (issue 11; docs/controller.md, "Stuck detection and escape").

The paper names the local minimum as its method's limit and global planning as future
work.  ``StuckMonitor`` detects one: no progress toward the next waypoint (its joint-space
distance not improved by ``PROGRESS_RAD``) for ``STUCK_S`` while obstacle constraints are
present.  ``DetourPlanner`` then searches a joint-space detour around the remembered
obstacles with OMPL's RRT-Connect (the ``ompl`` package), checking each state with
pinocchio's forward kinematics and the same capsule-to-cap gap the constraints use
(``controller.links``): a state is valid when every link capsule stays ``CLEARANCE_M``
clear of every remembered obstacle (its uncertainty included) and the forearm and wrist
stay above the floor.  coal (which pinocchio brings) was the other candidate: it has no
shape for a sensor's field cap, so the caps would have had to become spheres of 0.77 d,
more conservative than the constraints the detour must then keep, and a detour the
planner finds but the QP forbids is no detour.

Planning is bounded by a count of state checks (``MAX_CHECKS``), not by time, so a
lock-step run stays deterministic (OMPL's generator is seeded).  The planner runs inside
the tick that declared the arm stuck, with the arm already held: tens of milliseconds
typically, up to about a second at the bound.  On the robot that tick overruns its
period; the command guard then stops the arm (it is stopped already).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from controller.kernels import njit
from controller.links import LinkConstraints
from controller.memory import cap_distance

STUCK_S = 2.0
PROGRESS_RAD = 0.02
CLEARANCE_M = 0.03   # beyond memory.EXTENT_M: 180 mm from the seen point
FLOOR_Z_M = 0.02
MAX_CHECKS = 20000
RETRY_S = 2.0
SEGMENT_RAD = 0.02   # motion checks along an edge at this joint-space resolution
START_REGION_RAD = 0.4


class StuckMonitor:
    """No progress toward the goal for ``stuck_s`` while constrained -> stuck."""

    def __init__(self, stuck_s: float = STUCK_S, progress_rad: float = PROGRESS_RAD) -> None:
        self.stuck_s = stuck_s
        self.progress_rad = progress_rad
        self.reset()

    def reset(self) -> None:
        self._goal: tuple[float, ...] | None = None
        self._best = math.inf
        self._t_best: float | None = None

    def update(self, t: float, q: np.ndarray, q_goal: np.ndarray, constrained: bool) -> bool:
        """True when the arm is stuck at ``t`` (module docstring)."""
        g = tuple(float(v) for v in q_goal)
        dist = float(np.linalg.norm(np.asarray(q, float) - np.asarray(q_goal, float)))
        if g != self._goal or self._t_best is None:
            self._goal, self._best, self._t_best = g, dist, t
            return False
        if dist < self._best - self.progress_rad or not constrained:
            self._best = min(self._best, dist)
            self._t_best = t
            return False
        return t - self._t_best >= self.stuck_s


@njit
def min_gap(H: np.ndarray, cg: np.ndarray, ca: np.ndarray, cb: np.ndarray, cr: np.ndarray,
            cfloor: np.ndarray, mp: np.ndarray, mn: np.ndarray, md: np.ndarray,
            munc: np.ndarray, mactive: np.ndarray, extent: float, cos_h: float,
            sin_h: float) -> tuple:
    """(smallest capsule-to-cap gap [m], lowest floor clearance of the capsules flagged in
    ``cfloor`` [m]) at the joint placements H; same closest-point search as the rows."""
    a = np.empty(3)
    b = np.empty(3)
    x = np.empty(3)
    u = np.empty(3)
    best = np.inf
    floor = np.inf
    for c in range(ca.shape[0]):
        g = cg[c]
        for r in range(3):
            a[r] = H[g, r, 3] + H[g, r, 0] * ca[c, 0] + H[g, r, 1] * ca[c, 1] \
                + H[g, r, 2] * ca[c, 2]
            b[r] = H[g, r, 3] + H[g, r, 0] * cb[c, 0] + H[g, r, 1] * cb[c, 1] \
                + H[g, r, 2] * cb[c, 2]
        if cfloor[c]:
            floor = min(floor, min(a[2], b[2]) - cr[c])
        ab2 = 0.0
        for r in range(3):
            ab2 += (b[r] - a[r]) ** 2
        for e in range(mp.shape[0]):
            if not mactive[e]:
                continue
            tp = 0.0
            if ab2 > 1e-12:
                for r in range(3):
                    tp += (mp[e, r] + md[e] * mn[e, r] - a[r]) * (b[r] - a[r])
                tp = min(max(tp / ab2, 0.0), 1.0)
            for s in range(3):
                tt = tp if s == 0 else (0.0 if s == 1 else 1.0)
                for r in range(3):
                    x[r] = a[r] + tt * (b[r] - a[r])
                dd = cap_distance(x, mp[e], mn[e], md[e], cos_h, sin_h, u) - cr[c] \
                    - munc[e] - extent
                if dd < best:
                    best = dd
    return best, floor


class DetourPlanner:
    """Joint-space detours around the remembered obstacles (module docstring)."""

    def __init__(self, model: pin.Model, links: LinkConstraints, q_lower: np.ndarray,
                 q_upper: np.ndarray, clearance_m: float = CLEARANCE_M,
                 max_checks: int = MAX_CHECKS, seed: int = 1) -> None:
        self.model = model
        self.data = model.createData()
        self.links = links
        self.mem = links.memory
        self.q_lower = np.maximum(np.asarray(q_lower, float), -2 * math.pi)
        self.q_upper = np.minimum(np.asarray(q_upper, float), 2 * math.pi)
        self.clearance = clearance_m
        self.max_checks = max_checks
        self.seed = seed
        self.checks = 0
        self.plans = 0
        self.found = 0
        self.unavailable = False   # the ompl package could not be imported
        self._H = np.zeros_like(links.H)
        names = links.link_names
        self._cfloor = np.array([names[int(c)] in ("forearm_link", "wrist_1_link",
                                                   "wrist_2_link", "wrist_3_link")
                                 for c in links.cl], dtype=np.bool_)

    def gaps(self, q: np.ndarray) -> tuple[float, float]:
        """(obstacle gap, floor clearance) [m] of the arm at ``q``."""
        pin.forwardKinematics(self.model, self.data, np.asarray(q, float))
        for g, j in enumerate(self.links._joints):
            self._H[g] = self.data.oMi[j].homogeneous
        m, lk = self.mem, self.links
        return min_gap(self._H, lk.cg, lk.ca, lk.cb, lk.cr, self._cfloor, m.p, m.n, m.d,
                       m.uncertainty, m.active, m.extent, m.cos_h, m.sin_h)

    def valid(self, q: np.ndarray) -> bool:
        self.checks += 1
        if np.any(q < self.q_lower) or np.any(q > self.q_upper):
            return False
        gap, floor = self.gaps(q)
        return gap >= self.clearance and floor >= FLOOR_Z_M

    def plan(self, q_start: np.ndarray, q_goal: np.ndarray) -> list[np.ndarray] | None:
        """Via points (the start excluded, the goal included) of a collision-free
        joint-space path, or None.  The start may be closer than the clearance (it is
        where the arm got stuck); the goal must be clear."""
        try:
            from ompl import base as ob
            from ompl import geometric as og
            from ompl import util as ou
        except ImportError:  # not installed: no detour, so the core holds (safe)
            self.plans += 1
            self.unavailable = True
            return None

        self.plans += 1
        q_start = np.asarray(q_start, float)
        q_goal = np.asarray(q_goal, float)
        if not self.valid(q_goal):
            return None
        ou.setLogLevel(ou.LOG_NONE)
        ou.RNG.setSeed(self.seed + self.plans)
        space = ob.RealVectorStateSpace(6)
        bounds = ob.RealVectorBounds(6)
        for j in range(6):
            bounds.setLow(j, float(min(self.q_lower[j], q_start[j])))
            bounds.setHigh(j, float(max(self.q_upper[j], q_start[j])))
        space.setBounds(bounds)
        space.setLongestValidSegmentFraction(SEGMENT_RAD / space.getMaximumExtent())
        si = ob.SpaceInformation(space)
        planner_self = self
        start_gap = self.gaps(q_start)[0]

        class Checker(ob.StateValidityChecker):
            def isValid(self, s: object) -> bool:  # noqa: N802 - OMPL's name
                q = np.array([s[i] for i in range(6)])  # type: ignore[index]
                if planner_self.checks >= planner_self._limit:
                    return False
                if np.allclose(q, q_start):
                    return True
                # near the start (where the arm is stuck, closer than the clearance), any
                # state no closer than the start itself (within 5 mm) lets it get out
                ok = planner_self.valid(q)
                if not ok and np.linalg.norm(q - q_start) < START_REGION_RAD:
                    gap, floor = planner_self.gaps(q)
                    ok = gap >= min(start_gap, planner_self.clearance) - 0.005 \
                        and floor >= FLOOR_Z_M
                return ok

        checker = Checker(si)
        si.setStateValidityChecker(checker)
        si.setup()
        self._limit = self.checks + self.max_checks
        pdef = ob.ProblemDefinition(si)
        st, gl = space.allocState(), space.allocState()
        space.copyFromReals(st, q_start.tolist())
        space.copyFromReals(gl, q_goal.tolist())
        pdef.setStartAndGoalStates(st, gl)
        planner = og.RRTConnect(si)
        planner.setProblemDefinition(pdef)
        planner.setup()
        limit = self._limit
        ptc = ob.PlannerTerminationCondition(lambda: planner_self.checks >= limit)
        planner.solve(ptc)
        if not pdef.hasExactSolution():
            return None
        path = pdef.getSolutionPath()
        self._limit = self.checks + self.max_checks // 4
        og.PathSimplifier(si).simplifyMax(path)
        pts = []
        for k in range(path.getStateCount()):
            st_k = path.getState(k)
            pts.append(np.array([st_k[i] for i in range(6)]))
        self.found += 1
        return pts[1:]


def warm_up() -> None:
    """Compile (or load) ``min_gap``."""
    H = np.tile(np.eye(4), (1, 1, 1))
    z3 = np.zeros((1, 3))
    min_gap(H, np.zeros(1, dtype=np.int64), z3, z3, np.ones(1), np.ones(1, dtype=np.bool_),
            z3, z3 + 1.0, np.ones(1), np.zeros(1), np.ones(1, dtype=np.bool_), 0.05, 0.7, 0.7)
