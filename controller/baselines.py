"""Peer baselines: what a user would pick instead of the paper's method, fed by the same
proximity readings, as algorithms of the same controller core (docs/controller.md,
"Peer baselines"):

- ``stop``: protective stop on detection, as commercial proximity skins do: any board
  reading below ``stop_mm`` stops the arm (decelerating within the joint acceleration
  limit, a stop of category 2 after IEC 60204-1); it resumes, re-planning from where it
  stands, once every board has read at least ``stop_mm + RESUME_HYSTERESIS_MM`` (or
  nothing) for ``RESUME_HOLD_S``.
- ``ssm``: speed and separation monitoring after ISO/TS 15066:2016 clause 5.5.4: the
  protective separation distance S_p (eq. 1 of 5.5.4.2.3) is kept by scaling the
  trajectory's speed so that the robot's directed speed towards the nearest reading
  never exceeds the speed at which S_p equals the measured separation; a protective stop
  when even standstill does not satisfy it.
- ``neo``: the velocity dampers of Haviland and Corke, "NEO: A Novel Expeditious
  Optimisation Algorithm for Reactive Motion Control of Manipulators", IEEE RA-L 6(2),
  2021, in the QP in place of eq. 19: one row per board seeing something,
  ``n^T J qd <= xi (d - d_s) / (d_i - d_s) + n^T v_obstacle`` (roboticstoolbox-python,
  ``Robot.link_collision_damper``; parameters of its ``examples/neo.py``).

All three track the same reference trajectory (controller/trajectory.py) and obey the
same joint limits (eq. 15) and acceleration limits (eq. 18, Table I) as the paper's
variants; no admittance, tank or fuzzy damping.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from controller import kernels as K
from controller import qp as qpmod

NAMES = ("stop", "ssm", "neo")
RESUME_HYSTERESIS_MM = 20.0
RESUME_HOLD_S = 0.5
# Joint-space tracking of the reference (stop, ssm): qd = s qd_ref + GAIN (q_ref - q).
TRACK_GAIN_1_S = 4.0

# ISO/TS 15066 5.5.4.2.3 (the values used, docs/controller.md says why)
HUMAN_SPEED_M_S = 1.6      # v_h: ISO 13855 walking approach speed, the TS's default
INTRUSION_M = 0.0          # C: the boards measure the distance to the body part itself
UNCERTAINTY_M = 0.02       # Z_d + Z_r: sensing (10 mm) and robot position (10 mm)

# NEO (examples/neo.py): damper gain xi [m/s], stop distance d_s [m]; d_i = the
# detection limit (neo.py uses 0.3 m; the boards see 0.2 m at most).
NEO_XI_M_S = 1.0
NEO_DS_M = 0.05


# ---------------------------------------------------------------------------
# Pure laws


def ssm_allowed_speed(separation_m: float, human_speed_m_s: float, reaction_s: float,
                      stop_decel_m_s2: float, intrusion_m: float = INTRUSION_M,
                      uncertainty_m: float = UNCERTAINTY_M) -> float:
    """The largest robot speed v_r towards the person for which the protective separation
    distance of ISO/TS 15066 5.5.4.2.3 (eq. 1),

        S_p = v_h (T_r + T_s) + v_r T_r + B + C + Z_d + Z_r,

    with the robot stopping at constant deceleration a (T_s = v_r / a, B = v_r^2 / 2a),
    is at most ``separation_m``: the positive root of
    v_r^2 / 2a + v_r (T_r + v_h / a) + (v_h T_r + C + Z - S) = 0.  0 when even a robot
    at rest is too close (a protective stop)."""
    a = stop_decel_m_s2
    b = reaction_s + human_speed_m_s / a
    c = human_speed_m_s * reaction_s + intrusion_m + uncertainty_m - separation_m
    if c >= 0.0:
        return 0.0
    return a * (-b + math.sqrt(b * b - 2.0 * c / a))


def protective_separation(v_r: float, human_speed_m_s: float, reaction_s: float,
                          stop_decel_m_s2: float, intrusion_m: float = INTRUSION_M,
                          uncertainty_m: float = UNCERTAINTY_M) -> float:
    """S_p of ISO/TS 15066 5.5.4.2.3 eq. 1 for a robot at speed ``v_r`` (inverse of
    ``ssm_allowed_speed``)."""
    t_s = v_r / stop_decel_m_s2
    return (human_speed_m_s * (reaction_s + t_s) + v_r * reaction_s
            + v_r * v_r / (2.0 * stop_decel_m_s2) + intrusion_m + uncertainty_m)


def neo_damper_row(n: np.ndarray, J: np.ndarray, d: float, di: float, ds: float, xi: float,
                   n_dot_v_obstacle: float = 0.0) -> tuple[np.ndarray, float]:
    """One NEO velocity damper (roboticstoolbox ``link_collision_damper``): the row
    ``n^T J qd <= xi (d - ds) / (di - ds) + n^T v_obstacle``, ``n`` the unit vector from
    the robot's point towards the obstacle, ``J`` the point's linear Jacobian (3, k)."""
    a = np.asarray(n, dtype=float) @ np.asarray(J, dtype=float)
    return a, xi * (d - ds) / (di - ds) + n_dot_v_obstacle


# ---------------------------------------------------------------------------
# The algorithms, run by ControllerCore in place of its _run


class _Baseline:
    name = ""

    def __init__(self, core: Any) -> None:
        c = core.cfg.controller
        self.thr_m = c.desired_distance_mm / 1000.0
        self.d_lim = c.detection_limit_mm / 1000.0
        self.t = 0.0
        self.stopped = False
        self.clear_since: float | None = None
        self.stop_reason = ""

    def reset(self) -> None:
        self.stopped = False
        self.clear_since = None

    def run(self, core: Any, dt: float) -> dict[str, Any]:
        raise NotImplementedError

    # -- shared pieces -------------------------------------------------------------

    def _protective(self, core: Any, stop_now: bool, clear: bool, why: str) -> bool:
        """Stop/resume bookkeeping; True while the protective stop holds."""
        if stop_now:
            self.stopped = True
            self.clear_since = None
            self.stop_reason = why
        elif self.stopped:
            if clear:
                if self.clear_since is None:
                    self.clear_since = self.t
                if self.t - self.clear_since >= RESUME_HOLD_S - 1e-9:
                    self.stopped = False
                    self.clear_since = None
                    core._plan(core._q)  # resume from where the arm stands
            else:
                self.clear_since = None
        return self.stopped

    def _stop(self, core: Any, dt: float) -> dict[str, Any]:
        core._stop(dt)
        core.reason = f"protective stop ({self.name}): {self.stop_reason}"
        return {"qp_status": self.name, "qp_ok": True, "qp_relaxed": False,
                "qp_iterations": 0, "qp_active": []}

    def _finish(self, core: Any, qd: np.ndarray, dt: float, J_tcp: np.ndarray,
                tau_rate: float, info: dict[str, Any], v_allowed: float | None) -> dict:
        """Eq. 15 bounds were applied by the caller; eq. 18 here (the TCP's Cartesian
        acceleration limit, Table I, is the core's last stage, as for every law), then
        the reference advances."""
        out = np.empty(6)
        K.acceleration_limit_into(core.qd_cmd, np.ascontiguousarray(qd, dtype=float),
                                  core._a_joint, dt, out)
        if not math.isfinite(float(out @ out)):
            core._stop(dt)
            core.reason = "non-finite command"
            return info
        core.qd_cmd = out
        core.mode = "run"
        core.reason = ""
        core.tau = min(core.tau + tau_rate * dt, core.traj.duration)
        core._waypoint_reached()
        core.done = core._wp_next >= len(core.cfg.trajectory.waypoints) \
            and core.tau >= core.traj.duration
        ref = core.traj.sample(core.tau)
        core.kin.update(core._q)
        core._status_extra = {**core._run_status(ref, core.kin.arrays()[0][0], v_allowed),
                              "speed_scale": tau_rate}
        return info

    def _bounds(self, core: Any, q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        lb, ub = core._lb, core._ub
        K.joint_limit_bounds_into(q, core.q_lower, core.q_upper, core.qd_max, core._a_joint,
                                  True, dt, lb, ub)
        return lb, ub

    def _track(self, core: Any, q: np.ndarray, s: float, dt: float) -> np.ndarray:
        """Joint-space tracking of the reference at speed scale ``s``, within eq. 15."""
        ref = core.traj.sample(core.tau)
        qd = s * ref.qd + TRACK_GAIN_1_S * (ref.q - q)
        qd = qpmod.scale_into_bounds(qd, -core.qd_max, core.qd_max)
        lb, ub = self._bounds(core, q, dt)
        return np.minimum(np.maximum(qd, lb), ub)

    @staticmethod
    def _nearest(core: Any) -> tuple[int, float]:
        i = int(np.argmin(core._dist))
        return i, float(core._dist[i])


class StopOnDetection(_Baseline):
    name = "stop"

    def run(self, core: Any, dt: float) -> dict[str, Any]:
        self.t += dt
        q = core._q
        core.kin.update(q)
        i, d = self._nearest(core)
        bid = core.board_ids[i]
        clear = d >= self.thr_m + RESUME_HYSTERESIS_MM / 1000.0
        if self._protective(core, d < self.thr_m, clear,
                            f"board {bid} at {1000 * d:.0f} mm"):
            return self._stop(core, dt)
        qd = self._track(core, q, 1.0, dt)
        _, _, J_all = core.kin.arrays()
        info = {"qp_status": self.name, "qp_ok": True, "qp_relaxed": False,
                "qp_iterations": 0, "qp_active": []}
        return self._finish(core, qd, dt, J_all[0], 1.0, info, None)


class SpeedSeparation(_Baseline):
    name = "ssm"

    def __init__(self, core: Any) -> None:
        super().__init__(core)
        c = core.cfg
        # T_r: a reading's period plus the controller's tick and the robot's command tick
        self.reaction_s = 1.0 / c.sensors.rate_hz + 2.0 / c.controller.rate_hz
        self.decel = c.controller.max_acceleration_m_s2

    def allowed(self, d: float, metal: bool) -> float:
        return ssm_allowed_speed(d, 0.0 if metal else HUMAN_SPEED_M_S, self.reaction_s,
                                 self.decel)

    def run(self, core: Any, dt: float) -> dict[str, Any]:
        self.t += dt
        q = core._q
        # the reference first: a streamed one's sample moves the shared kinematics
        ref = core.traj.sample(core.tau)
        core.kin.update(q)
        _, r_all, J_all = core.kin.arrays()
        N = r_all[1:, :, 2]
        s, v_allowed, worst = 1.0, None, ""
        at_rest_ok = True
        for i in np.flatnonzero(core._dist < self.d_lim).tolist():
            d = float(core._dist[i])
            v = self.allowed(d, bool(core._metal[i]))
            if v <= 0.0:
                at_rest_ok = False
                worst = f"board {core.board_ids[i]} at {1000 * d:.0f} mm"
                continue
            directed = float(N[i] @ (J_all[1 + i] @ ref.qd))  # towards what it sees
            if directed > 1e-9 and v / directed < s:
                s, v_allowed = v / directed, v
        clear = all(self.allowed(float(core._dist[i]) - RESUME_HYSTERESIS_MM / 1000.0,
                                 bool(core._metal[i])) > 0.0
                    for i in np.flatnonzero(core._dist < self.d_lim).tolist())
        if self._protective(core, not at_rest_ok, clear, worst):
            return self._stop(core, dt)
        qd = self._track(core, q, s, dt)
        info = {"qp_status": self.name, "qp_ok": True, "qp_relaxed": False,
                "qp_iterations": 0, "qp_active": []}
        return self._finish(core, qd, dt, J_all[0], s, info, v_allowed)


class NeoDampers(_Baseline):
    name = "neo"

    def __init__(self, core: Any) -> None:
        super().__init__(core)
        n = len(core.board_ids)
        self.qp = qpmod.SafetyQP(6, max_rows=n, mu=core.mu)
        self.di = self.d_lim
        self.ds = NEO_DS_M
        self.xi = NEO_XI_M_S

    def run(self, core: Any, dt: float) -> dict[str, Any]:
        from controller.core import TASK_GAIN_1_S, W_POSTURE, W_TCP

        self.t += dt
        q = core._q
        kin = core.kin
        # the reference first: a streamed one's sample moves the shared kinematics
        ref = core.traj.sample(core.tau)
        kin.update(q)
        p_all, r_all, J_all = kin.arrays()
        # NEO's task with slack (J qd + delta = v, cost |delta|^2) is this weighted least
        # squares; a posture row in place of its manipulability term (docs/controller.md).
        J = np.vstack([J_all[0], np.eye(6)])
        x = np.concatenate([ref.points_vel[0] + TASK_GAIN_1_S * (ref.points[0] - p_all[0]),
                            ref.qd + TASK_GAIN_1_S * (ref.q - q)])
        w = np.concatenate([np.full(3, W_TCP), np.full(6, W_POSTURE)])
        rows, hs = [], []
        for i in np.flatnonzero(core._dist < self.di).tolist():
            n_i = r_all[1 + i, :, 2]
            Ji = J_all[1 + i]
            # The boards measure the closing speed (approach > 0); the obstacle's own
            # speed along n is the point's speed along n minus it, used only to tighten.
            nv = min(0.0, float(n_i @ (Ji @ core._qd_meas)) - float(core._app[i]))
            a, b = neo_damper_row(n_i, Ji, float(core._dist[i]), self.di, self.ds, self.xi,
                                  nv)
            rows.append(a)
            hs.append(b)
        lb, ub = self._bounds(core, q, dt)
        G = np.array(rows).reshape(-1, 6)
        res = self.qp.solve(J, x, w, lb, ub, G, np.array(hs))
        info = {"qp_status": res.status, "qp_ok": res.ok, "qp_relaxed": False,
                "qp_iterations": res.iterations,
                "qp_active": [f"neo:{core.board_ids[i]}" for i in
                              np.flatnonzero(core._dist < self.di)[res.active].tolist()]
                if res.ok else []}
        if not res.ok:
            core._stop(dt)
            core.reason = f"qp {res.status}"
            return info
        return self._finish(core, res.qd, dt, J_all[0], 1.0, info, None)


def make(algorithm: str, core: Any) -> _Baseline | None:
    """The baseline of ``algorithm``, or None for the paper's variants."""
    cls = {"stop": StopOnDetection, "ssm": SpeedSeparation, "neo": NeoDampers}.get(algorithm)
    return None if cls is None else cls(core)
