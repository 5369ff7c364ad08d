"""The controller's pure core: messages and time in, command and status payloads out.

``ControllerCore`` runs the paper's constrained variable admittance control once per
``step(t)``: reference trajectory -> admittance (eq. 2) with the sensors' virtual forces
(eq. 13), stiffness through the energy tank (eqs. 7-12), damping from the fuzzy
controller (Fig. 8) or fixed, stacked task rows solved by damped least squares (eq. 14,
variants ``vac``/``vac+fuzzy``) or by the QP (eqs. 14-17, 19, ``vac+qp*``), then the
acceleration limit (eq. 18).  No threads, no clock: ``t`` is an argument everywhere, so
the same core runs in the real-time process (controller/cli.py) and in lock-step
simulation.  docs/controller.md, "Core step and fail-safe", describes the design.

Fail-safe: joint state older than ``controller.joint_state_max_age_ticks`` ticks, any
board whose health is not ``ok`` (lost, fault, stale, unknown), or any board's proximity
older than ``sensors.stale_periods`` sensor periods -> a controlled stop (deceleration
within the joint acceleration limit, mode ``stopping`` then ``stopped``); it stays
stopped until every input is fresh again, and then re-plans the reference from the arm's
pose.  Malformed messages are counted per
key and dropped.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from common import topics
from common.config import ALGORITHMS, FULL_METHOD, MEMORY_METHOD, Config
from controller import baselines, ssd
from controller import escape as escape_mod
from controller import kernels as K
from controller import links as links_mod
from controller import memory as memory_mod
from controller import qp as qpmod
from controller.escape import DetourPlanner, StuckMonitor
from controller.fuzzy import DISTANCE_MM, FuzzyDamping
from controller.kinematics import Kinematics
from controller.links import LinkConstraints
from controller.memory import ObstacleMemory
from controller.tank import EnergyTank
from controller.trajectory import JointTrajectory, RefSample
from controller.vac import (
    MATERIAL_CODES,
    MATERIAL_NAMES,
    METAL,
    NONE,
    VacStep,
    VariableAdmittance,
    eq13,
    stiffness_schedule,
)

HEALTH_STATES = ("ok", "stale", "lost", "fault", "unknown")
# Only a board the gateway calls "ok" may let the arm move: "lost", "fault", "stale" (the
# gateway's own verdict that frames stopped; its threshold may be tighter than ours) and
# "unknown" (not yet checked: at start-up its readings are not calibrated) all stop it.
GOOD_HEALTH = "ok"

# Task weights of eq. 14's stacked rows (w_k) and the gain that closes each task's
# position loop (commanded point velocity = reference velocity + admittance velocity +
# TASK_GAIN * position error), 1/s.
W_TCP = 1.0
W_SENSOR = 10.0
W_POSTURE = 0.05
TASK_GAIN_1_S = 4.0
# A sensor's 1-D admittance is "at rest" (row dropped, state cleared) below these.
REST_POSITION_M = 1e-4
REST_SPEED_M_S = 1e-3
# Fraction of the TCP acceleration limit (Table I) the reference trajectory may use.
REF_TCP_ACCEL_FRACTION = 0.5
_VLIM_TCP = [f"vlim_tcp:{r}" for r in range(qpmod.CARTESIAN_ROWS)]
_VLIM_POINT = [f"vlim_point:{r}" for r in range(qpmod.CARTESIAN_ROWS)]
_VLIM_LINK = [f"vlim_link:{r}" for r in range(qpmod.CARTESIAN_ROWS)]
# Status fields of the admittance and the tank before the first running tick.
_NO_VAC_STATUS: dict[str, Any] = dict.fromkeys((
    "stiffness_desired_n_m", "tank_sigma", "tank_gamma", "tank_limited", "tank_paid_j",
    "tank_stored_j", "tank_returned_j", "V_j", "T_j", "W_j", "dW_j", "port_power_w",
    "dissipated_power_w", "passive"))
# Issue 11's status fields, null when the additions are off (the paper's variants).
_NO_MEMORY_STATUS: dict[str, Any] = dict.fromkeys((
    "memory_entries", "memory_stored", "memory_cleared", "memory_timed_out",
    "memory_evicted", "memory_min_gap_mm", "link_rows", "task_status", "stuck_events",
    "escapes"))
# Status fields that only a running tick computes (null while stopped).
_NO_RUN_STATUS: dict[str, Any] = {"tcp_error_m": None, "admittance_offset_m": None,
                                  "tcp_force_n": None, "sensor_force_n": {},
                                  "v_allowed_m_s": None}


def _num(msg: dict[str, Any], field: str) -> float:
    x = msg.get(field)
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise topics.PayloadError(f"{field}: expected a finite number, got {x!r}")
    return float(x)


def _int(msg: dict[str, Any], field: str) -> int:
    x = msg.get(field)
    if isinstance(x, bool) or not isinstance(x, int):
        raise topics.PayloadError(f"{field}: expected an integer, got {x!r}")
    return x


class ControllerCore:
    """The controller as a pure function of its inputs and time (see module docstring)."""

    def __init__(self, cfg: Config, kin: Kinematics | None = None,
                 algorithm: str | None = None, memory: bool | None = None) -> None:
        alg = algorithm or cfg.controller.algorithm
        if alg not in ALGORITHMS:
            raise ValueError(f"algorithm: expected one of {list(ALGORITHMS)}, got {alg!r}")
        self.cfg = cfg
        self.algorithm = alg
        self.use_qp = "+qp" in alg
        self.use_fuzzy = "+fuzzy" in alg
        self.use_vlim = "+vlim" in alg
        # The paper's plain VAC (vac, vac+fuzzy): eq. 13's gain k_d is the current
        # stiffness K(t), and no acceleration limit (eq. 18 belongs to the QP's section
        # IV-C).  vac-k0, vac-k0+fuzzy: the project's stronger reading of it (a fixed
        # k_d = K0, eq. 18 and the TCP acceleration limit), docs/controller.md.
        self.paper_vac = not self.use_qp and "-k0" not in alg
        self.kin = kin if kin is not None else Kinematics(cfg)
        K.warm_up()
        c = cfg.controller
        self.period = 1.0 / c.rate_hz
        self.board_ids: tuple[int, ...] = tuple(self.kin.board_ids)
        self._row = dict(self.kin.board_index)
        n = len(self.board_ids)
        self.n = n
        self.k0 = c.stiffness_n_m
        self.alpha0 = c.damping_ns_m / math.sqrt(c.mass_kg * c.stiffness_n_m)
        self.d_des = c.desired_distance_mm / 1000.0
        self.d_lim = c.detection_limit_mm / 1000.0
        self.a_joint = c.max_joint_acceleration_rad_s2
        self.a_cart = c.max_acceleration_m_s2
        self.js_max_age = c.joint_state_max_age_ticks * self.period
        self.prox_max_age = cfg.sensors.stale_periods / cfg.sensors.rate_hz
        self.tank = EnergyTank(c.tank_min_j, c.tank_max_j, c.tank_initial_j)
        self.vac = VariableAdmittance(3 + n, c.mass_kg, c.stiffness_n_m, self.tank,
                                      self.alpha0)
        self.fuzzy = FuzzyDamping() if self.use_fuzzy else None
        self.limits = qpmod.SafetyLimits.from_config(c)
        # Issue 11's additions (obstacle memory, whole-link rows, stopping distance,
        # escape): the algorithm vac+qp+fuzzy+vlim+mem, or the full method with
        # controller.obstacle_memory (or ``memory=True``); ``memory=False`` never.
        self.use_memory = (alg == MEMORY_METHOD or (alg == FULL_METHOD
                                                    and cfg.controller.obstacle_memory)) \
            if memory is None else bool(memory)
        if alg == MEMORY_METHOD and not self.use_memory:
            raise ValueError(f"memory=False contradicts algorithm {alg!r}")
        self.memory: ObstacleMemory | None = None
        self.links: LinkConstraints | None = None
        self.stuck: StuckMonitor | None = None
        self.planner: DetourPlanner | None = None
        extra_rows = 0
        if self.use_memory:
            if "+qp" not in alg:
                raise ValueError(f"memory: needs a +qp algorithm, got {alg!r}")
            for mod in (memory_mod, links_mod, ssd, escape_mod):
                mod.warm_up()
            self.memory = ObstacleMemory(n, detection_limit_m=self.d_lim,
                                         range_m=cfg.sensors.max_range_mm / 1000.0)
            self.links = LinkConstraints(self.kin.model, self.memory)
            self.stuck = StuckMonitor()
            self.planner = DetourPlanner(self.kin.model, self.links, self.kin.q_lower,
                                         self.kin.q_upper)
            extra_rows = self.links.max_rows
        self.qp = (qpmod.SafetyQP(6, max_rows=n + extra_rows + 3 * qpmod.CARTESIAN_ROWS,
                                  mu=c.mu) if self.use_qp else None)
        self.mu = c.mu
        self.q_lower = np.asarray(self.kin.q_lower, float)
        self.q_upper = np.asarray(self.kin.q_upper, float)
        self.qd_max = np.asarray(self.kin.qd_max, float)
        self._neg_qd_max = -self.qd_max
        # The last stage's position estimate (``_limit_command``) and its result.
        self._q_est = np.zeros(6)
        self._q_est_src: float | None = None     # t_meas the estimate started from
        self._no_limit = np.full(6, np.inf)
        self._no_jacobian = np.zeros((3, 6))
        self._braking = 0                        # bit mask of joints held by eq. 15

        # Inputs (latest accepted).
        self._q: np.ndarray | None = None
        self._qd_meas = np.zeros(6)
        self._t_meas: float | None = None
        self._t_js: float | None = None
        self._robot_block = ""  # the robot interface's reason not to move (state/joints)
        self._dist = np.full(n, np.inf)          # m; inf = nothing in range
        self._mat = np.zeros(n, dtype=int)
        self._app = np.zeros(n)                  # approach speed, m/s
        self._F = np.zeros(n)                    # eq. 13 force of the latest reading [N]
        self._F_used = np.zeros(n)               # plain VAC: the same at k_d = K(t)
        self._t_prox = np.full(n, -np.inf)       # min(arrival, t_rx) of the latest frame
        self._t_rx_last = np.full(n, -np.inf)
        self._t_newest_rx = -math.inf            # newest t_rx of any board, and its arrival
        self._t_newest_arrival = -math.inf
        self._health = ["unknown"] * n
        self._bad_health = np.ones(n, dtype=bool)
        self._n_bad_health = n                   # boards whose health is not "ok"
        self._bad = np.ones(n, dtype=bool)       # last check: board not fresh
        self._all_fresh = False
        self._oldest_age = math.inf
        # Per-reading copies in the units the constraint rows want.
        self._dist_mm = np.full(n, np.inf)
        self._metal = np.zeros(n, dtype=bool)
        self._seen = np.zeros(n, dtype=bool)     # something within the detection limit
        self.malformed: dict[str, int] = {}
        self.last_malformed: str = ""
        self.dropped: dict[str, int] = {}

        # Output state.
        self.mode = "stopped"
        self.reason = "starting"
        self.qd_cmd = np.zeros(6)
        self.done = False
        self.tick = 0
        self.passivity_violations = 0
        self._halted = True          # input fail-safe active (re-plan on resume)
        self._t_last: float | None = None
        self._seq_cmd = 0
        self._seq_status = 0
        self.traj: JointTrajectory | None = None
        self.tau = 0.0
        # The reference's waypoints: the config's at start, replaced at run time by
        # ``set_reference`` (controller/tasks.py); empty = hold the arm's pose.
        self.waypoints: list[np.ndarray] = [np.asarray(w, float)
                                            for w in cfg.trajectory.waypoints]
        self.max_tcp_speed = cfg.trajectory.max_tcp_speed_m_s
        self.dwell_s = cfg.trajectory.dwell_s
        self._stream: Any = None
        self._wp_next = 0            # first waypoint not yet reached
        self._traj_base = 0          # config index of the trajectory's second waypoint
        self._next_arrival = 0.0     # trajectory time of the next waypoint arrival
        self._last_vac: VacStep | None = None

        # Preallocated task stack: TCP (3), sensors (n), posture (6).
        k = 3 + n + 6
        self._J = np.zeros((k, 6))
        self._J[3 + n:, :] = np.eye(6)
        self._x = np.zeros(k)
        self._w = np.zeros(k)
        self._w[:3] = W_TCP
        self._w[3 + n:] = W_POSTURE
        self._force = np.zeros(3 + n)
        # A board's force acts on the TCP admittance too when the board is on the TCP's
        # own link (the wrist and end-cap boards: they and the TCP yield together; an
        # upper-arm board does not drag the TCP off its path).  Stored negated: the
        # avoidance direction is -n_i.
        self._neg_coupling = -self._tcp_coupling()
        self._N = np.zeros((n, 3))
        self._lb, self._ub, self._qd_new = np.zeros(6), np.zeros(6), np.zeros(6)
        self._P, self._c = np.zeros((6, 6)), np.zeros(6)
        self._a_joint = np.full(6, float(self.a_joint))
        self._obs_idx = np.zeros(n, dtype=np.int64)
        self._lim_args = self.limits.kernel_args()
        self._bid_str = [str(b) for b in self.board_ids]
        self._obs_names = [f"obstacle:{b}" for b in self.board_ids]
        self._status_extra: dict[str, Any] = dict(_NO_RUN_STATUS)
        self._t_now = 0.0
        self._n_sensor_rows = 0
        self._n_vlim_sensor = 0
        self.task_status = "running"     # running | stuck | escaping | holding | done
        self.stuck_events = 0
        self.escapes = 0
        self._t_retry = -math.inf
        self._detour_n = 0
        self._n_obs_last = 0
        # peer baselines (stop, ssm, neo) run in place of _run: controller/baselines.py
        self.baseline = baselines.make(alg, self)

    def _tcp_coupling(self) -> np.ndarray:
        """1 for boards rigidly on the TCP frame's link, else 0."""
        kin = self.kin
        model = getattr(kin, "model", None)
        if model is None:
            return np.zeros(self.n)
        tcp_joint = model.frames[model.getFrameId(kin.tcp_frame)].parentJoint
        return np.array([
            1.0 if model.frames[model.getFrameId(kin.sensor_frame_name(b))].parentJoint
            == tcp_joint else 0.0 for b in self.board_ids])

    # -- inputs --------------------------------------------------------------------

    def count_malformed(self, key: str, reason: str) -> None:
        """Count a malformed message on ``key`` (the shell reports undecodable ones)."""
        self.malformed[key] = self.malformed.get(key, 0) + 1
        self.last_malformed = f"{key}: {reason}"

    def _drop(self, key: str) -> None:
        self.dropped[key] = self.dropped.get(key, 0) + 1

    def _board_row(self, msg: dict[str, Any]) -> tuple[int, int]:
        b = _int(msg, "board")
        if b not in self._row:
            raise topics.PayloadError(f"board {b} is not in the config")
        return b, self._row[b]

    @staticmethod
    def _board_key(topic: str, msg: Any) -> str:
        b = msg.get("board") if isinstance(msg, dict) else None
        return f"{topic}/{b}" if isinstance(b, int) and not isinstance(b, bool) else topic

    def on_joint_state(self, msg: dict[str, Any], t: float) -> None:
        """A ``state/joints`` payload received at time ``t``."""
        key = "state/joints"
        try:
            if not isinstance(msg, dict) or msg.get("v") != topics.SCHEMA_VERSION:
                raise topics.PayloadError("not a version 1 payload")
            q = topics.finite_vector(msg, "q", 6)
            qd = topics.finite_vector(msg, "qd", 6)
            t_meas = _num(msg, "t_meas")
            allowed = msg.get("motion_allowed", True)  # absent: no robot safety state
            if not isinstance(allowed, bool):
                raise topics.PayloadError(f"motion_allowed: expected a boolean, got "
                                          f"{allowed!r}")
        except topics.PayloadError as e:
            self.count_malformed(key, str(e))
            return
        if self._t_meas is not None and t_meas < self._t_meas:
            self._drop(key)  # older than the state we have: reordered
            return
        # a robot that stopped by itself (protective/emergency stop, ...): controlled stop
        self._robot_block = "" if allowed else str(msg.get("robot_reason") or "not ready")
        self._q = np.array(q)
        self._qd_meas[:] = qd
        self._t_meas = t_meas
        self._t_js = float(t)

    def on_proximity(self, msg: dict[str, Any], t: float) -> None:
        """A ``proximity/<board>`` payload received at time ``t``."""
        try:
            if not isinstance(msg, dict) or msg.get("v") != topics.SCHEMA_VERSION:
                raise topics.PayloadError("not a version 1 payload")
            _, i = self._board_row(msg)
            t_rx = _num(msg, "t_rx")
            d = msg.get("distance_mm")
            if d is not None:
                d = _num(msg, "distance_mm")
            mat = msg.get("material")
            if mat not in MATERIAL_CODES:
                raise topics.PayloadError(f"material: unknown {mat!r}")
            app = _num(msg, "approach_speed_mm_s")
            health = msg.get("health")
            if health not in HEALTH_STATES:
                raise topics.PayloadError(f"health: unknown {health!r}")
        except topics.PayloadError as e:
            self.count_malformed(self._board_key("proximity", msg), str(e))
            return
        if t_rx < self._t_rx_last[i]:
            self._drop(f"proximity/{self.board_ids[i]}")
            return
        self._t_rx_last[i] = t_rx
        if t_rx > self._t_newest_rx:  # for the command's t_proximity (end-to-end latency)
            self._t_newest_rx, self._t_newest_arrival = t_rx, float(t)
        if d is None or mat == "none":
            dist, code, app_m = math.inf, NONE, 0.0
        else:
            dist, code, app_m = max(float(d), 0.0) / 1000.0, MATERIAL_CODES[mat], app / 1000.0
        self._dist[i] = dist
        self._dist_mm[i] = 1000.0 * dist
        self._mat[i] = code
        self._metal[i] = code == METAL
        self._seen[i] = dist < self.d_lim
        self._app[i] = app_m
        self._F[i] = eq13(dist, code, app_m, self.k0, self.d_des, self.d_lim)[1]
        # Age counts from the frame's reception when that is earlier than the message's
        # arrival here: a backlog of old frames never looks fresh.
        self._t_prox[i] = min(float(t), t_rx)
        self._health[i] = health
        self._set_health(i, health)

    def on_health(self, msg: dict[str, Any], t: float) -> None:
        """A ``health/<board>`` payload received at time ``t``."""
        try:
            if not isinstance(msg, dict) or msg.get("v") != topics.SCHEMA_VERSION:
                raise topics.PayloadError("not a version 1 payload")
            _, i = self._board_row(msg)
            state = msg.get("state")
            if state not in HEALTH_STATES:
                raise topics.PayloadError(f"state: unknown {state!r}")
        except topics.PayloadError as e:
            self.count_malformed(self._board_key("health", msg), str(e))
            return
        self._health[i] = state
        self._set_health(i, state)

    # -- fail-safe -----------------------------------------------------------------

    def _set_health(self, i: int, state: str) -> None:
        self._health[i] = state
        bad = state != GOOD_HEALTH
        if bad != self._bad_health[i]:
            self._n_bad_health += 1 if bad else -1
            self._bad_health[i] = bad

    def input_problems(self, t: float) -> list[str]:
        """Why the inputs do not allow motion at ``t`` (empty: all fresh)."""
        tol = 1e-9
        oldest = self._oldest_age = t - float(self._t_prox.min())
        js_ok = self._t_js is not None and t - self._t_js <= self.js_max_age + tol
        if (js_ok and self._n_bad_health == 0 and oldest <= self.prox_max_age + tol
                and not self._robot_block):
            self._all_fresh = True
            return []
        self._all_fresh = False
        age = t - self._t_prox
        bad = np.greater(age, self.prox_max_age + tol, out=self._bad)
        bad |= self._bad_health
        probs = []
        if self._t_js is None:
            probs.append("no joint state")
        elif not js_ok:
            probs.append(f"joint state stale ({t - self._t_js:.3f} s)")
        if self._robot_block:
            probs.append(f"robot: {self._robot_block}")
        for i in np.flatnonzero(bad).tolist():
            bid, h = self.board_ids[i], self._health[i]
            if not math.isfinite(age[i]):
                probs.append(f"board {bid} no proximity")
            elif h != GOOD_HEALTH:
                probs.append(f"board {bid} {h}")
            else:
                probs.append(f"board {bid} proximity stale ({age[i]:.3f} s)")
        return probs

    # -- trajectory ----------------------------------------------------------------

    def _points(self, q: np.ndarray) -> np.ndarray:
        kin = self.kin
        kin.update(q)
        return np.vstack([kin.tcp_position()[None, :], kin.sensor_positions()])

    def _tcp_twist_jacobian(self, q: np.ndarray, local: bool) -> np.ndarray:
        self.kin.update(q)
        return self.kin.tcp_twist_jacobian(local)

    @property
    def q_meas(self) -> np.ndarray | None:
        """The latest measured joint positions (None before the first joint state)."""
        return self._q

    def set_reference(self, waypoints: list[np.ndarray] | tuple, max_tcp_speed_m_s: float,
                      dwell_s: float = 0.0, stream: Any = None) -> None:
        """Follow ``waypoints`` from the arm's pose (now, or when the inputs next allow
        motion); empty: hold the pose.  ``stream``: a streamed reference with
        ``reset(q)`` and ``JointTrajectory.sample``'s interface, followed instead
        (controller/tasks.py).  The new reference starts at rest where the arm is; eq. 18
        bounds the change of command as always."""
        self._stream = stream
        self.waypoints = [np.asarray(w, float) for w in waypoints]
        self.max_tcp_speed = float(max_tcp_speed_m_s)
        self.dwell_s = float(dwell_s)
        self._wp_next = 0
        self.done = not self.waypoints
        if not self._halted and self._q is not None:
            self._plan(self._q)

    def _plan(self, q: np.ndarray, via: list[np.ndarray] | None = None) -> None:
        """Reference from the arm's pose (through ``via``, an escape's detour) through the
        waypoints not yet reached."""
        via = via or []
        self._detour_n = len(via)
        self._traj_base = self._wp_next - len(via)
        self.tau = 0.0
        self._next_arrival = 0.0
        if self._stream is not None:
            self._stream.reset(q)
            self.traj = self._stream
            return
        wps = self.waypoints
        rest = list(wps[self._wp_next:]) or [wps[-1] if wps else q.copy()]
        self.traj = JointTrajectory(
            [q, *via, *rest], self._points, self.max_tcp_speed, self.qd_max,
            self.a_joint, REF_TCP_ACCEL_FRACTION * self.a_cart, dwell_s=self.dwell_s)

    def _waypoint_reached(self) -> None:
        """Advance ``_wp_next`` past the waypoints the reference has reached."""
        assert self.traj is not None
        if self.tau + 1e-9 < self._next_arrival:
            return
        reached = self.traj.waypoints_reached(self.tau)  # in traj indexing, start = 0
        self._wp_next = max(self._wp_next, min(self._traj_base + reached,
                                               len(self.waypoints)))
        arrivals = self.traj.arrivals
        self._next_arrival = arrivals[reached + 1] if reached + 1 < len(arrivals) \
            else math.inf

    # -- the tick ------------------------------------------------------------------

    def step(self, t: float) -> tuple[dict[str, Any], dict[str, Any]]:
        """One control tick at time ``t``: (cmd/joint_velocity, controller/status)."""
        t = float(t)
        if self._t_last is None:
            dt = self.period
        else:
            dt = min(max(t - self._t_last, 1e-6), 2.0 * self.period)
        self._t_last = t
        self._t_now = t
        self.tick += 1
        self._status_extra = dict(_NO_RUN_STATUS)
        probs = self.input_problems(t)
        qd_prev = self.qd_cmd
        qp_info: dict[str, Any] = {"qp_status": "idle", "qp_ok": True, "qp_relaxed": False,
                                   "qp_iterations": 0, "qp_active": []}
        if probs:
            if not self._halted:
                self.vac.reset()
            self._halted = True
            self._stop(dt)
            self.reason = "; ".join(probs)
        else:
            assert self._q is not None
            if self._halted:
                self._halted = False
                self.vac.reset()
                self._plan(self._q)
                if self.baseline is not None:
                    self.baseline.reset()
            qp_info = self._run(dt) if self.baseline is None else self.baseline.run(self, dt)
        self._limit_command(qd_prev, t, dt)
        return self._cmd_payload(t), self._status_payload(t, qp_info)

    def _limit_command(self, qd_prev: np.ndarray, t: float, dt: float) -> None:
        """The last stage of every tick, whatever the law or the stop produced: each
        joint into its URDF velocity limit, eq. 15's position box with the braking bound,
        and eq. 18's acceleration box (``kernels.command_limits_into``, per joint: a
        joint braking for its position limit always gets the deceleration it needs, see
        docs/controller.md, "The last stage"); on a running tick also the TCP's
        acceleration (``controller.max_acceleration_m_s2``).  The position used is the
        arm's predicted position at ``t``: the latest joint state advanced by the
        commands since."""
        if self._q is None:
            q, lo, hi = self._q_est, -self._no_limit, self._no_limit
        else:
            if self._t_meas != self._q_est_src:
                self._q_est_src = self._t_meas
                assert self._t_meas is not None
                h = min(max(t - self._t_meas, 0.0), self.js_max_age)
                self._q_est = self._q + qd_prev * h
            else:
                self._q_est = self._q_est + qd_prev * dt
            q, lo, hi = self._q_est, self.q_lower, self.q_upper
        if self.mode == "run":  # kin was updated at self._q by _run
            J_tcp, dv = self.kin.arrays()[2][0], self.a_cart * dt
        else:  # a stop brakes at the joint limit: the shortest stop eq. 18 allows
            J_tcp, dv = self._no_jacobian, math.inf
        out = np.empty(6)
        self._braking = K.command_limits_into(q, qd_prev, self.qd_cmd, lo, hi, self.qd_max,
                                              self._a_joint, dt, J_tcp, dv, out)
        self.qd_cmd = out
        if self.mode != "run":
            self.mode = "stopping" if np.any(out) else "stopped"

    def stop_tick(self, t: float, dt: float) -> np.ndarray:
        """One controlled-stop tick outside ``step`` (the shell's shutdown stop at ``t``):
        toward zero under eq. 18, through the last stage; returns the command."""
        qd_prev = self.qd_cmd
        self._stop(dt)
        self._limit_command(qd_prev, t, dt)
        return self.qd_cmd.copy()

    def _stop(self, dt: float) -> None:
        self.qd_cmd = qpmod.controlled_stop(self.qd_cmd, self.a_joint, dt)
        self.mode = "stopping" if np.any(self.qd_cmd) else "stopped"

    def _run(self, dt: float) -> dict[str, Any]:
        assert self._q is not None and self.traj is not None
        kin = self.kin
        q = self._q
        ref = self.traj.sample(self.tau)
        kin.update(q)
        p_all, r_all, J_all = kin.arrays()
        x_tcp, J_tcp = p_all[0], J_all[0]
        P, Js = p_all[1:], J_all[1:]
        N = self._N
        N[:] = r_all[1:, :, 2]  # outward normals: the frames' z axes
        if self.memory is not None:
            self.memory.update(self._t_now, P, N, self._dist, self._mat, self._app)
            if self._escape_step(q, dt):
                return {"qp_status": "idle", "qp_ok": True, "qp_relaxed": False,
                        "qp_iterations": 0, "qp_active": []}

        # Obstacles: eq. 13 per board (computed as each reading arrived, with k_d = K0),
        # the forces on the stacked admittance, the nearest obstacle.  The paper's plain
        # VAC writes k_d for the current stiffness: the same law scaled by K(t) / K0.
        force = self._force
        F = self._F
        if self.paper_vac:
            F = self._F_used
            np.multiply(self._F, self.vac.k / self.k0, out=F)
        i_min, d_min, f_peak, robot_speed = K.obstacle_forces(
            self._neg_coupling, F, N, self._dist, self.d_lim, J_tcp, self._qd_meas,
            force)

        # Damping ratio (Fig. 8) and stiffness schedule (Sec. III-D).
        if self.fuzzy is not None:
            d_mm = DISTANCE_MM[1] if i_min < 0 else 1000.0 * d_min
            o_mm_s = 0.0 if i_min < 0 else 1000.0 * float(self._app[i_min])
            alpha = self.fuzzy.ratio(d_mm, robot_speed, o_mm_s)
        else:
            alpha = self.alpha0
        k_des = stiffness_schedule(d_min, f_peak, self.k0, self.d_des, self.d_lim)
        # A tick that does not execute (solver failure, non-finite command) leaves the
        # admittance, the tank and the monitor as they were (_undo).
        snap = (self.vac.snapshot(), self._last_vac, self.passivity_violations)
        vs = self.vac.step(force, k_des, alpha, dt)
        self._last_vac = vs
        if not vs.passive:
            self.passivity_violations += 1

        # Stacked tasks (eq. 14): TCP, sensor points along u_i = -n_i, posture; a board's
        # 1-D admittance at rest is cleared and its row weighs 0 (kernels.stack_tasks).
        Jst, x, w = self._J, self._x, self._w
        K.stack_tasks(TASK_GAIN_1_S, W_SENSOR, REST_POSITION_M, REST_SPEED_M_S, F,
                      self.vac.z, self.vac.zd, J_tcp, x_tcp, P, N, Js, ref.points,
                      ref.points_vel, q, ref.q, ref.qd, Jst, x, w)
        lb, ub = self._lb, self._ub
        K.joint_limit_bounds_into(q, self.q_lower, self.q_upper, self.qd_max, self._a_joint,
                                  True, dt, lb, ub)
        info: dict[str, Any]
        qd = self._qd_new
        if self.qp is None:
            v_allowed = None
            ok = K.dls_solve(Jst, x, w, self.mu, self._P, self._c, qd)
            info = {"qp_status": "dls" if ok else "dls_failed", "qp_ok": ok,
                    "qp_relaxed": False, "qp_iterations": 0, "qp_active": []}
            if not ok:
                self._undo(snap)
                self._stop(dt)
                self.reason = "dls failed"
                self._status_extra = self._run_status(ref, x_tcp, v_allowed)
                return info
            qd[:] = qpmod.scale_into_bounds(qd, self._neg_qd_max, self.qd_max)
            np.minimum(np.maximum(qd, lb, out=qd), ub, out=qd)   # eq. 15 per joint
        else:
            m, n_obs, v_allowed, known = self._constraints(Js, J_tcp, i_min, d_min, dt)
            # Eq. 19 below the stop distance demands a retreat that the speed limits
            # (eqs. 15-17) may not allow.  Relaxed to "no approach" (h >= 0), qd = 0 is
            # feasible, and the admittance still pushes the point away.  Known infeasible
            # (a retreat faster than eq. 17 lets that same point move: _constraints), the
            # relaxed problem is solved at once; else when the solver finds it so.
            relaxed = n_obs > 0 and known
            if relaxed:
                self.qp.count_infeasible()
            else:
                res = self.qp.solve_rows(Jst, x, w, lb, ub, m)
                relaxed = not res.ok and res.status == "primal_infeasible" and n_obs > 0
            if relaxed:
                h = self.qp.rows[1]
                np.maximum(h[:n_obs], 0.0, out=h[:n_obs])
                res = self.qp.solve_rows(Jst, x, w, lb, ub, m)
            info = {"qp_status": res.status, "qp_ok": res.ok, "qp_relaxed": relaxed,
                    "qp_iterations": res.iterations,
                    "qp_active": self._row_names(res.active, n_obs)
                    + [f"joint:{j}" for j in res.active_bounds]}
            if not res.ok:
                self._undo(snap)
                self._stop(dt)
                self.reason = f"qp {res.status}"
                self._status_extra = self._run_status(ref, x_tcp, v_allowed)
                return info
            qd[:] = res.qd

        # Eq. 18 (the TCP's acceleration: in the last stage, _limit_command).  The paper's
        # plain VAC has no acceleration limit of its own; the last stage's robot limits
        # (URDF velocity, position braking, the configured accelerations) still hold for
        # it as for every variant (docs/controller.md, "The last stage").
        qd_prev = self.qd_cmd
        out = np.empty(6)
        if self.paper_vac:
            out[:] = qd
        else:
            K.acceleration_limit_into(qd_prev, qd, self._a_joint, dt, out)
        if not math.isfinite(float(out @ out)):
            self._undo(snap)
            self._stop(dt)
            self.reason = "non-finite command"
            return info
        self.qd_cmd = out
        self.mode = "run"
        self.reason = ""
        self.tau = min(self.tau + dt, self.traj.duration)
        self._waypoint_reached()
        self.done = self._wp_next >= len(self.waypoints) and self.tau >= self.traj.duration
        self._status_extra = self._run_status(ref, x_tcp, v_allowed)
        return info

    def _undo(self, snap: tuple) -> None:
        """Undo this tick's admittance step (and the sensor rows' clearing): the tick does
        not execute, so the virtual system pauses for it, as the reference does."""
        vac_snap, self._last_vac, self.passivity_violations = snap
        self.vac.restore(vac_snap)
    def _escape_step(self, q: np.ndarray, dt: float) -> bool:
        """Stuck detection and escape (controller/escape.py), before this tick's solve.
        True: this tick holds (a controlled-stop tick) instead of solving."""
        assert self.stuck is not None and self.planner is not None and self.traj is not None
        wps = self.waypoints
        if self.done or self._wp_next >= len(wps):
            self.task_status = "done" if self.done else self.task_status
            return False
        t = self._t_now
        if self.task_status == "holding":
            if t < self._t_retry:
                self._stop(dt)
                self.reason = "stuck: no collision-free detour (holding)"
                return True
            return self._try_escape(q, dt)
        reached = self.traj.waypoints_reached(self.tau)
        if self.task_status == "escaping" and reached >= self._detour_n:
            self.task_status = "running"
        nxt = self.traj.waypoints[min(reached + 1, len(self.traj.waypoints) - 1)]
        if self.stuck.update(t, q, nxt, self._n_obs_last > 0):
            self.stuck_events += 1
            self.task_status = "stuck"
            return self._try_escape(q, dt)
        return False

    def _try_escape(self, q: np.ndarray, dt: float) -> bool:
        assert self.planner is not None and self.stuck is not None
        goal = np.asarray(self.waypoints[self._wp_next], float)
        via = self.planner.plan(q, goal)
        self._stop(dt)
        self.stuck.reset()
        if via is None:
            self.task_status = "holding"
            self._t_retry = self._t_now + escape_mod.RETRY_S
            self.reason = "stuck: no collision-free detour (holding)"
            return True
        self.escapes += 1
        self.task_status = "escaping"
        self.reason = f"stuck: detour through {len(via) - 1} via points"
        self.vac.reset()
        self._plan(q, via[:-1])
        return True

    def _row_names(self, rows: list[int], n_obs: int) -> list[str]:
        """The names of G rows ``rows`` of the last ``_constraints``."""
        ns, nv = self._n_sensor_rows, self._n_vlim_sensor
        cr = qpmod.CARTESIAN_ROWS
        obs_idx = self._obs_idx[:ns].tolist() if ns else []
        link_names = self.links.row_names() if self.links is not None and n_obs > ns else []
        out = []
        for i in rows:
            if i < ns:
                out.append(self._obs_names[obs_idx[i]])
            elif i < n_obs:
                out.append(link_names[i - ns])
            elif i - n_obs >= nv:
                out.append(_VLIM_LINK[i - n_obs - nv])
            else:
                r = i - n_obs
                out.append((_VLIM_TCP if r < cr else _VLIM_POINT)[r % cr])
        return out

    def _constraints(self, Js: np.ndarray, J_tcp: np.ndarray, i_min: int, d_min: float,
                     dt: float) -> tuple[int, int, float | None, bool]:
        """G qd <= h into the QP's row buffers: eq. 19 per sensor seeing an obstacle
        (first), eqs. 16-17 with +vlim on the TCP and on the sensor nearest to the obstacle.

        Returns the row count, the eq. 19 row count, the eq. 17 speed in force and whether
        the rows are known infeasible (an eq. 19 row beyond its own point's polytope).
        """
        assert self.qp is not None
        G, h = self.qp.rows
        known = False
        m = n_obs = self._n_sensor_rows = K.obstacle_rows_into(
            self._N, Js, self._dist_mm, self._metal, self._seen, self.qd_cmd, dt,
            *self._lim_args, G, h, self._obs_idx)
        if self.links is not None:
            # Issue 11: the stopping-distance bound on the sensor rows, then the
            # whole-link rows toward the memory (first with them, so that the
            # infeasibility relaxation covers them too).
            ssd.limit_sensor_rows(h, self._obs_idx, n_obs, self._dist_mm, self._metal,
                                  self._app, self.limits.human_stop_mm,
                                  self.limits.metal_stop_mm, ssd.LATENCY_S,
                                  ssd.STOP_DECEL_M_S2)
            m = n_obs = n_obs + self.links.rows_into(self.kin.data, self.qd_cmd, dt,
                                                     self._lim_args, G, h, n_obs)
        self._n_obs_last = n_obs
        v_allowed = None
        if self.use_vlim and i_min >= 0:
            v = qpmod.cartesian_speed_limit(1000.0 * d_min,
                                            MATERIAL_NAMES[int(self._mat[i_min])], self.limits)
            if math.isfinite(v):
                # Eq. 16 on the TCP (the paper's J) and on the sensor point nearest to the
                # obstacle: the part of the arm next to the person moves slowly too.
                v_allowed = v
                m = K.cartesian_rows_into(J_tcp, v, qpmod.FACES, qpmod.FACE_BOUNDS, G, h, m)
                m = K.cartesian_rows_into(Js[i_min], v, qpmod.FACES, qpmod.FACE_BOUNDS, G, h,
                                          m)
                if K.sensor_row_below_polytope(h, self._obs_idx, self._n_sensor_rows, i_min,
                                               self._N[i_min], v, qpmod.POLYTOPE_VERTICES,
                                               qpmod.FEAS_TOL):
                    known = True
        self._n_vlim_sensor = m - n_obs
        links = self.links
        if self.use_vlim and links is not None and links.n_rows:
            # Issue 11: eq. 16-17 on the link point nearest to the memory too, at its
            # pessimistic gap: the obstacle may be anywhere on that point's side, so the
            # point is slowed in every direction, not only along the row's u.
            v = qpmod.cartesian_speed_limit(1000.0 * max(float(links.row_dist[0]), 0.0),
                                            MATERIAL_NAMES[links.nearest_material()],
                                            self.limits)
            if math.isfinite(v):
                m = K.cartesian_rows_into(links.jx0, v, qpmod.FACES, qpmod.FACE_BOUNDS, G,
                                          h, m)
                if K.row_below_polytope(h[self._n_sensor_rows], links.nearest_direction(), v,
                                        qpmod.POLYTOPE_VERTICES, qpmod.FEAS_TOL):
                    known = True
        return m, n_obs, v_allowed, known

    # -- payloads ------------------------------------------------------------------

    def _run_status(self, ref: RefSample, x_tcp: np.ndarray,
                    v_allowed: float | None) -> dict[str, Any]:
        e = ref.points[0] - x_tcp
        z3 = self.vac.z[:3]
        return {
            "tcp_error_m": math.sqrt(float(e @ e)),
            "admittance_offset_m": math.sqrt(float(z3 @ z3)),
            "tcp_force_n": self._force[:3].tolist(),
            "sensor_force_n": {b: f for b, f in zip(
                self._bid_str, (self._F_used if self.paper_vac else self._F).tolist(),
                strict=True) if f > 0.0},
            "v_allowed_m_s": v_allowed,
        }

    def _memory_status(self) -> dict[str, Any]:
        """Issue 11's status fields (docs/topics.md); null without the additions."""
        mem, links = self.memory, self.links
        if mem is None or links is None:
            return dict(_NO_MEMORY_STATUS)
        out: dict[str, Any] = mem.status()
        gap = links.min_gap
        out.update({
            "memory_min_gap_mm": 1000.0 * gap if math.isfinite(gap) else None,
            "link_rows": links.n_rows, "task_status": self.task_status,
            "stuck_events": self.stuck_events, "escapes": self.escapes})
        return out

    def _cmd_payload(self, t: float) -> dict[str, Any]:
        msg = {"v": topics.SCHEMA_VERSION, "seq": self._seq_cmd, "t_pub": t,
               "qd": self.qd_cmd.tolist(), "algorithm": self.algorithm,
               "mode": self.mode, "reason": self.reason, "t_state": self._t_meas,
               "t_proximity": None, "t_proximity_arrival": None}
        if self._t_newest_rx > -math.inf:
            msg["t_proximity"] = self._t_newest_rx
            msg["t_proximity_arrival"] = self._t_newest_arrival
        self._seq_cmd += 1
        return msg

    def _status_payload(self, t: float, qp_info: dict[str, Any]) -> dict[str, Any]:
        i = int(self._dist.argmin())
        d = float(self._dist[i])
        if d < self.d_lim:
            nearest_mm: float | None = 1000.0 * d
            nearest_board: int | None = self.board_ids[i]
            nearest_mat = MATERIAL_NAMES[int(self._mat[i])]
            nearest_app: float | None = 1000.0 * float(self._app[i])
        else:
            nearest_mm = nearest_board = nearest_app = None
            nearest_mat = "none"
        oldest = self._oldest_age
        bad = [] if self._all_fresh else \
            [self.board_ids[j] for j in np.flatnonzero(self._bad).tolist()]
        vac = self.vac
        msg: dict[str, Any] = {
            "v": topics.SCHEMA_VERSION, "seq": self._seq_status, "t_pub": t,
            "mode": self.mode, "reason": self.reason, "algorithm": self.algorithm,
            "tick": self.tick, "t_state": self._t_meas,
            "traj_time_s": self.tau,
            # null without a trajectory and for a streamed reference (it has no end)
            "traj_duration_s": (self.traj.duration if self.traj is not None
                                and math.isfinite(self.traj.duration) else None),
            "waypoint_next": self._wp_next, "done": self.done,
            "tank_energy_j": self.tank.energy,
            "stiffness_n_m": vac.k, "damping_ns_m": vac.d, "mass_kg": vac.m,
            "alpha": vac.alpha, "damping_ratio": vac.alpha / 2.0,
            "nearest_mm": nearest_mm, "nearest_material": nearest_mat,
            "nearest_board": nearest_board, "nearest_approach_mm_s": nearest_app,
            "qd_cmd": self.qd_cmd.tolist(),
            "joint_state_age_s": None if self._t_js is None else t - self._t_js,
            "proximity_age_s": oldest if math.isfinite(oldest) else None,
            "boards_bad": bad,
            "malformed": dict(self.malformed), "dropped": dict(self.dropped),
            "passivity_violations": self.passivity_violations,
            "braking_joints": [j for j in range(6) if self._braking >> j & 1],
        }
        msg.update(qp_info)
        vs = self._last_vac
        if vs is None:
            msg.update(_NO_VAC_STATUS)
        else:
            ts = vs.tank
            msg.update({
                "stiffness_desired_n_m": vs.k_desired, "tank_sigma": ts.sigma,
                "tank_gamma": ts.gamma, "tank_limited": ts.limited, "tank_paid_j": ts.paid,
                "tank_stored_j": ts.stored, "tank_returned_j": ts.returned,
                "V_j": vs.v, "T_j": vs.t, "W_j": vs.w, "dW_j": vs.dw,
                "port_power_w": vs.port_power, "dissipated_power_w": vs.dissipated_power,
                "passive": vs.passive,
            })
        msg.update(self._status_extra)
        msg.update(self._memory_status())
        self._seq_status += 1
        return msg
