"""The whole stack in deterministic lock-step: world -> firmware -> CAN -> gateway ->
controller -> robot, on one simulated clock, as fast as the machine allows.

Every arrow carries what it carries on the robot: the firmware cores emit CAN frames
(``can.Message`` with the bytes of protocol/proxgate.dbc), the gateway core decodes them,
and the JSON payloads it would publish on zenoh are encoded (``on_message_encoded``, the
daemon's path) and parsed again before the controller core sees them; the controller's
commands go through the robot interface's command guard. Only the transports (SocketCAN,
zenoh) are left out, so the same seed gives the same run.

Timing: physics at ``robot_iface.physics_hz`` (1 kHz) in ``substeps`` per control tick
(125 Hz); the boards' firmware and the gateway at 1 ms resolution; the world's ground
truth is sampled once per control tick and held by the boards until the next one.

Start-up: the boards boot (0.1 s) and the gateway learns each board's baseline before it
calls the board ``ok``; until then the controller holds the arm (health ``unknown``).
On a real cell the sensors are powered long before a task starts, so the stack is warmed
up first (``warm_up``: the boards, the gateway and the controller's inputs run with the
world frozen at scenario time 0) and the task clock starts once the controller would
run: the scenario time (``scenario_t``, what the results report) is the stack's clock
minus the warm-up.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from common import topics
from common.config import Config
from controller.core import ControllerCore
from firmware_sim.board import Firmware, with_factory_baselines
from gateway.core import Gateway
from proxgate.sim import cull
from proxgate.sim.metrics import TOUCH_FORCE_N, RunLog, RunResult, summarise
from robot_iface.command_guard import CommandGuard
from robot_iface.pybullet_arm import SimArm
from robot_iface.world import Scenario

FIRMWARE_DT = 0.001
# Longest warm-up before the task clock starts anyway (the controller then stays stopped
# and the run shows why).
WARM_UP_MAX_S = 5.0


@dataclass
class Hooks:
    """Optional observers called once per tick (plots, tests), and an injected input gap:
    ``withhold_joint_state(t)`` true at scenario time ``t`` keeps that tick's joint state
    from the controller (as a late message on the robot PC would)."""

    on_tick: Callable[[float, LockstepStack], None] | None = None
    withhold_joint_state: Callable[[float], bool] | None = None


def replay_stops(cfg: Config, times_s: Sequence[float]) -> Hooks:
    """Hooks that make a lock-step run stop where a real-time run stopped: from each
    scenario time in ``times_s`` the joint state is withheld for
    ``joint_state_max_age_ticks`` + 1 ticks, so the input fail-safe makes its controlled
    stop at the last of them and the arm resumes as after any stop (docs/realtime.md, "Real time
    against lock-step").  Whatever input was stale in the real-time run, the stop is the
    same controlled stop."""
    dt = 1.0 / cfg.controller.rate_hz
    # one tick more than the limit: the age must pass it, not reach it; a half-open window
    # of n ticks' length holds n ticks of the grid (eps: the ticks' rounding)
    window, eps = (cfg.controller.joint_state_max_age_ticks + 1) * dt, 1e-6
    starts = sorted(float(t) for t in times_s)
    return Hooks(withhold_joint_state=lambda t: any(
        t0 - eps <= t < t0 + window - eps for t0 in starts))


class LockstepStack:
    def __init__(self, cfg: Config, scenario: Scenario, algorithm: str | None = None,
                 seed: int = 0, gui: bool = False):
        # the gateway is given the simulated boards' baselines, as a calibration gives
        # them, never left to read them off the bus
        cfg = with_factory_baselines(cfg, seed)
        self.cfg = cfg
        self.scenario = scenario
        self.algorithm = algorithm or cfg.controller.algorithm
        self.seed = seed
        self.arm = SimArm(cfg, scenario, gui=gui)
        cull.warm_up()
        self.arm.board_filter, self.arm.ray_filter = cull.boards, cull.rays
        self.firmware = Firmware(cfg, seed=seed)
        self.gateway = Gateway(cfg)
        self.controller = ControllerCore(cfg, algorithm=self.algorithm)
        self.guard = CommandGuard.from_config(cfg, qd_max=self.arm.qd_max)
        self.dt = 1.0 / cfg.controller.rate_hz
        self.fw_steps = max(1, int(round(self.dt / FIRMWARE_DT)))
        self.t = 0.0          # the stack's clock (firmware, gateway, controller)
        self.t0 = 0.0         # the stack's clock at scenario time 0 (after the warm-up)
        self.warmed_up = False
        self.tick = 0
        self.last_cmd: dict[str, Any] | None = None
        self.last_status: dict[str, Any] | None = None
        self.last_truth: dict[str, Any] | None = None
        self.withhold_joint_state: Callable[[float], bool] | None = None
        self.delivered = {"proximity": 0, "health": 0, "frames": 0, "malformed": 0}
        # which obstacle each board's field last held (the world's truth), to name what a
        # board's report is of; the first report of each obstacle: (scenario t, board)
        self._board_obstacle: dict[int, str] = {}
        self.first_seen: dict[str, tuple[float, int]] = {}
        self._prox_prefix = topics.key(cfg.robot, "proximity") + "/"
        self._health_prefix = topics.key(cfg.robot, "health") + "/"
        self._set_truth(self.arm.truth(0.0))

    # -- the arrows ------------------------------------------------------------------

    def _set_truth(self, truth: dict[str, Any]) -> None:
        self.last_truth = truth
        for bid, name in zip(self.arm.board_ids, self.arm.sensed_obstacles, strict=False):
            if name is not None:
                self._board_obstacle[bid] = name
        self.firmware.set_truth({
            int(bid): (s.get("distance_mm"), s.get("material") or "none")
            for bid, s in truth["sensors"].items()})

    def _deliver(self, outputs: list[tuple[str, dict[str, Any]]], t: float) -> None:
        encode = self.gateway.encode
        self._deliver_raw([(key, encode(key, payload)) for key, payload in outputs], t)

    def _deliver_raw(self, outputs: list[tuple[str, bytes]], t: float) -> None:
        for key, raw in outputs:
            if key.startswith(self._prox_prefix):
                msg = topics.loads(raw)
                self.controller.on_proximity(msg, t)
                self.delivered["proximity"] += 1
                if msg.get("distance_mm") is not None and msg.get("material") != "none":
                    name = self._board_obstacle.get(msg.get("board"))
                    if name is not None and name not in self.first_seen:
                        # during the warm-up the world stands at scenario time 0
                        t_sc = round(t - self.t0, 9) if self.tick else 0.0
                        self.first_seen[name] = (t_sc, int(msg["board"]))
            elif key.startswith(self._health_prefix):
                self.controller.on_health(topics.loads(raw), t)
                self.delivered["health"] += 1

    def _firmware_and_gateway(self, t0: float) -> None:
        """Run the boards and the gateway over (t0, t0 + dt] at 1 ms resolution."""
        firmware, gateway = self.firmware, self.gateway
        # only the boards' own steps move their wake-up time
        wake = firmware.next_wake
        for i in range(1, self.fw_steps + 1):
            ts = round(t0 + i * FIRMWARE_DT, 9)
            if ts >= wake:
                frames = firmware.step(ts)
                wake = firmware.next_wake
                for msg in frames:
                    msg.timestamp = ts
                    self.delivered["frames"] += 1
                    self._deliver_raw(gateway.on_message_encoded(msg, ts), ts)
            polled = gateway.poll(ts)
            if polled:
                self._deliver(polled, ts)

    @property
    def scenario_t(self) -> float:
        """Scenario time [s]: the arm's clock, 0 when the task starts."""
        return self.arm.time

    def warm_up(self) -> float:
        """Run the boards and the gateway, the world frozen at scenario time 0, until every
        board's readings reach the controller fresh and ``ok`` (at most
        ``WARM_UP_MAX_S``); the controller gets the readings but does not tick (its first
        joint state comes with the first ``step``).  Returns the warm-up's length [s].
        ``step`` calls it once, first."""
        if self.warmed_up:
            return self.t0
        self.warmed_up = True
        # The stack starts in a clear cell, as the daemon is started (its boards'
        # stored baselines verified against readings with nothing near, docs/gateway.md);
        # the scene's obstacles are there from scenario time 0.  A scene that put one in
        # a board's field during the start would have that board rightly fault
        # (baseline mismatch) and the arm never move.
        self.firmware.set_truth({int(b): (None, "none") for b in self.arm.board_ids})
        n_max = int(round(WARM_UP_MAX_S / self.dt))
        for k in range(n_max):
            t = round(k * self.dt, 9)
            boards = [p for p in self.controller.input_problems(t) if "joint state" not in p]
            if not boards:
                break
            self._firmware_and_gateway(t)
        self.t0 = self.t = round(k * self.dt, 9)
        self._set_truth(self.arm.truth(0.0))
        return self.t0

    def step(self) -> None:
        """One control tick: state -> controller -> guard -> physics -> sensing -> CAN."""
        if not self.warmed_up:
            self.warm_up()
        t = self.t
        js = self.arm.joint_state(t)
        if self.withhold_joint_state is None or not self.withhold_joint_state(self.scenario_t):
            self.controller.on_joint_state(topics.loads(topics.dumps(js)), t)
        cmd, status = self.controller.step(t)
        self.last_cmd, self.last_status = cmd, status
        self.guard.accept(topics.dumps(cmd), t)
        self.arm.apply_velocity(self.guard.output(t))
        self.arm.step_tick()
        self.tick += 1
        self.t = round(self.t0 + self.tick * self.dt, 9)
        self._set_truth(self.arm.truth(self.scenario_t))
        self._firmware_and_gateway(t)

    def close(self) -> None:
        self.arm.close()

    def send_frame(self, msg: can.Message) -> None:  # pragma: no cover - used by tools
        self._deliver_raw(self.gateway.on_message_encoded(msg, self.t), self.t)


def _min_truth_mm(truth: dict[str, Any] | None) -> float | None:
    if not truth:
        return None
    ds = [s.get("distance_mm") for s in truth["sensors"].values()]
    ds = [d for d in ds if d is not None]
    return min(ds) if ds else None


def run_lockstep(cfg: Config, scenario: Scenario, algorithm: str | None = None,
                 seed: int = 0, duration_s: float | None = None, gui: bool = False,
                 touch_force_n: float = TOUCH_FORCE_N,
                 hooks: Hooks | None = None) -> tuple[RunResult, RunLog]:
    """Run one scenario to its end, or to the trajectory's completion plus the scenario's
    ``after_completion_s``."""
    stack = LockstepStack(cfg, scenario, algorithm, seed, gui)
    if hooks is not None:
        stack.withhold_joint_state = hooks.withhold_joint_state
    duration = duration_s if duration_s is not None else scenario.duration_s
    goal = np.array(cfg.trajectory.waypoints[-1], dtype=float)
    log = RunLog(obstacles=[o.name for o in scenario.obstacles])
    log.first_seen = stack.first_seen
    completion: float | None = None
    wall0 = time.perf_counter()
    try:
        goal_xyz = _tcp_at(stack, goal)
        n_ticks = int(round(duration / stack.dt))
        for _ in range(n_ticks):
            stack.step()
            contacts = stack.arm.contacts()
            peak = max((c.normal_force_n for c in contacts), default=0.0)
            tcp = stack.arm.tcp_position()
            status = stack.last_status or {}
            log.t.append(stack.scenario_t)
            log.min_sensor_distance_mm.append(_min_truth_mm(stack.last_truth))
            log.clearance.append(stack.arm.clearances())
            log.target_distance_m.append(float(np.linalg.norm(tcp - goal_xyz)))
            log.tcp_speed_m_s.append(stack.arm.tcp_speed())
            log.tcp_xyz.append((float(tcp[0]), float(tcp[1]), float(tcp[2])))
            if "tank_energy_j" in status:
                log.tank_energy_j.append(float(status["tank_energy_j"]))
            log.mode.append(str((stack.last_cmd or {}).get("mode", "run")))
            log.reason.append(str((stack.last_cmd or {}).get("reason", "")))
            log.peak_force_n.append(peak)
            log.contacts.append([c.as_dict() for c in contacts])
            if hooks and hooks.on_tick:
                hooks.on_tick(stack.scenario_t, stack)
            if completion is None and getattr(stack.controller, "done", False) \
                    and log.target_distance_m[-1] < 0.01:
                completion = stack.scenario_t
            if completion is not None and \
                    stack.scenario_t >= completion + getattr(scenario, "after_completion_s", 0.5):
                break
    finally:
        stack.close()
    result = summarise(log, scenario=scenario.name, algorithm=stack.algorithm,
                       speed=cfg.trajectory.max_tcp_speed_m_s, seed=seed,
                       completion_time_s=completion,
                       wall_time_s=time.perf_counter() - wall0, touch_force_n=touch_force_n)
    return result, log


def _tcp_at(stack: LockstepStack, q: np.ndarray) -> np.ndarray:
    """TCP position at joint configuration ``q`` (controller kinematics: same model)."""
    kin = stack.controller.kin
    kin.update(q)
    p = np.array(kin.tcp_position(), dtype=float)
    kin.update(stack.arm.joint_positions())
    return p
