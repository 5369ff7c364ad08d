"""ControllerCore: fail-safe transitions, malformed input, and lock-step closed loops.

The closed loops integrate the commanded velocity (q += qd dt) and compute each board's
distance to fake obstacle points from the same kinematic model: no physics, no network,
no clock, so they run faster than real time and deterministically.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import config, topics
from common.config import ALGORITHMS, MEMORY_METHOD, PAPER_ALGORITHMS
from controller.core import ControllerCore
from controller.kinematics import Kinematics

HOME = [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]
CONE_M = 0.15          # lateral radius within which a board sees a point in front of it
_CFG = config.load()
_KIN = Kinematics(_CFG)  # shared by the property test's many cores


@pytest.fixture(scope="module")
def cfg() -> config.Config:
    return config.load()


@pytest.fixture(scope="module")
def cfg_hold() -> config.Config:
    return config.load(overrides={"trajectory": {"waypoints": [HOME, HOME]}})


class Loop:
    """Lock-step loop: a core, a kinematic arm (q += qd dt) and fake obstacles."""

    def __init__(self, cfg: config.Config, algorithm: str | None = None) -> None:
        self.cfg = cfg
        self.core = ControllerCore(cfg, algorithm=algorithm)
        self.world = Kinematics(cfg)           # the "real" arm, separate from the core's
        self.dt = 1.0 / cfg.controller.rate_hz
        self.q = np.array(cfg.trajectory.waypoints[0], dtype=float)
        self.qd = np.zeros(6)
        self.t = 0.0
        self.k = 0
        self.obstacles: list[tuple[np.ndarray, str, np.ndarray]] = []  # point, material, vel
        self.send_joints = True
        self.silent_boards: set[int] = set()
        self.health: dict[int, str] = {}
        self.follow: tuple[int, float, str] | None = None  # board, distance [m], material
        self.cmds: list[dict[str, Any]] = []
        self.statuses: list[dict[str, Any]] = []

    def board_point(self, board: int) -> tuple[np.ndarray, np.ndarray]:
        self.world.update(self.q)
        i = self.world.board_index[board]
        return self.world.sensor_positions()[i], self.world.sensor_normals()[i]

    def put_obstacle(self, board: int, distance_m: float, material: str = "metal",
                     velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        p, n = self.board_point(board)
        self.obstacles.append((p + distance_m * n, material, np.asarray(velocity, float)))

    def measure(self) -> dict[int, tuple[float | None, str, float]]:
        """Per board: distance [mm] to the nearest obstacle in front, material, approach."""
        w = self.world
        w.update(self.q)
        P, N = w.sensor_positions(), w.sensor_normals()
        out: dict[int, tuple[float | None, str, float]] = {}
        for b, i in w.board_index.items():
            best: tuple[float | None, str, float] = (None, "none", 0.0)
            for o, mat, vel in self.obstacles:
                r = o - P[i]
                along = float(r @ N[i])
                lateral = float(np.linalg.norm(r - along * N[i]))
                if 0.0 < along < 0.2 and lateral < CONE_M \
                        and (best[0] is None or 1000 * along < best[0]):
                    best = (1000.0 * along, mat, -1000.0 * float(vel @ N[i]))
            out[b] = best
        if self.follow is not None:             # an obstacle that keeps its distance
            b, d, mat = self.follow
            out[b] = (1000.0 * d, mat, 0.0)
        return out

    def prox(self, board: int, d: float | None, mat: str, app: float,
             health: str = "ok") -> dict[str, Any]:
        return {"v": 1, "seq": self.k, "t_pub": self.t, "board": board, "t_rx": self.t,
                "counter": self.k % 16, "distance_mm": d, "material": mat,
                "approach_speed_mm_s": app, "cap_ff": 0.0, "ind_shift_ppm": 0.0,
                "sensor_flags": [], "health": health}

    def joints(self) -> dict[str, Any]:
        return {"v": 1, "seq": self.k, "t_pub": self.t, "t_meas": self.t,
                "q": self.q.tolist(), "qd": self.qd.tolist(), "source": "test"}

    def feed(self) -> None:
        if self.send_joints:
            self.core.on_joint_state(self.joints(), self.t)
        m = self.measure()
        for b in self.cfg.board_ids:
            if b in self.silent_boards:
                continue
            d, mat, app = m[b]
            self.core.on_proximity(self.prox(b, d, mat, app, self.health.get(b, "ok")),
                                   self.t)

    def tick(self) -> tuple[dict[str, Any], dict[str, Any]]:
        self.feed()
        cmd, status = self.core.step(self.t)
        topics.dumps(cmd)                       # always valid JSON (no NaN / inf)
        topics.dumps(status)
        self.cmds.append(cmd)
        self.statuses.append(status)
        self.qd = np.array(cmd["qd"])
        self.q = self.q + self.qd * self.dt
        for i, (o, mat, vel) in enumerate(self.obstacles):
            self.obstacles[i] = (o + vel * self.dt, mat, vel)
        self.k += 1
        self.t = round(self.k * self.dt, 9)
        return cmd, status

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds / self.dt))):
            self.tick()

    def check_limits(self) -> None:
        """Commanded speeds and accelerations within the limits, over the whole run."""
        qd = np.array([c["qd"] for c in self.cmds])
        qd_max = self.core.qd_max
        assert np.all(np.abs(qd) <= qd_max + 1e-9)
        if self.core.paper_vac:
            return  # the paper gives plain VAC no acceleration limit (eq. 18 is the QP's)
        acc = np.abs(np.diff(np.vstack([np.zeros(6), qd]), axis=0)) / self.dt
        assert acc.max() <= self.cfg.controller.max_joint_acceleration_rad_s2 * (1 + 1e-9)


# --- fail-safe ----------------------------------------------------------------------

def test_stopped_until_every_input_has_arrived(cfg: config.Config) -> None:
    lp = Loop(cfg)
    lp.send_joints = False
    lp.silent_boards = set(cfg.board_ids)
    cmd, st = lp.tick()
    assert cmd["mode"] == "stopped" and "no joint state" in cmd["reason"]
    assert cmd["qd"] == [0.0] * 6 and cmd["t_state"] is None
    lp.send_joints = True
    cmd, st = lp.tick()
    assert cmd["mode"] == "stopped"
    assert "board 1 no proximity" in cmd["reason"]
    assert sorted(st["boards_bad"]) == sorted(cfg.board_ids)
    lp.silent_boards = {4}
    assert lp.tick()[0]["mode"] == "stopped"
    lp.silent_boards = set()
    cmd, st = lp.tick()
    assert cmd["mode"] == "run" and cmd["reason"] == "" and st["boards_bad"] == []
    assert cmd["t_state"] == pytest.approx(lp.t - lp.dt)


def _moving(lp: Loop, seconds: float = 1.0) -> None:
    lp.run(seconds)
    assert lp.cmds[-1]["mode"] == "run"
    assert np.abs(lp.cmds[-1]["qd"]).max() > 0.2


def _assert_controlled_stop(lp: Loop, start: int) -> None:
    """From tick ``start`` on: stopping, decelerating within the limit, then stopped."""
    cmds = lp.cmds[start:]
    assert cmds[0]["mode"] == "stopping"
    a = lp.cfg.controller.max_joint_acceleration_rad_s2
    prev = np.array(lp.cmds[start - 1]["qd"])
    seen_stopped = False
    for c in cmds:
        qd = np.array(c["qd"])
        assert np.abs(qd - prev).max() <= a * lp.dt * (1 + 1e-9)
        # decelerating along the same direction: never speeding up, never reversing
        assert np.all(np.abs(qd) <= np.abs(prev) + 1e-12)
        assert np.all(qd * prev >= 0.0)
        if c["mode"] == "stopped":
            seen_stopped = True
            assert not any(c["qd"])
        else:
            assert not seen_stopped and c["mode"] == "stopping"
        prev = qd
    assert seen_stopped


def test_stale_joint_state_leads_to_a_controlled_stop(cfg: config.Config) -> None:
    lp = Loop(cfg)
    _moving(lp)
    lp.send_joints = False
    # the last state came at the previous tick: ages 1 and 2 ticks are still fresh
    assert lp.tick()[0]["mode"] == "run"
    assert lp.tick()[0]["mode"] == "run"
    start = len(lp.cmds)
    lp.run(0.5)
    _assert_controlled_stop(lp, start)
    assert "joint state stale" in lp.cmds[-1]["reason"]
    # stays stopped while stale; resumes once fresh
    lp.run(0.2)
    assert all(c["mode"] == "stopped" for c in lp.cmds[-20:])
    lp.send_joints = True
    cmd, st = lp.tick()
    assert cmd["mode"] == "run"
    # the reference restarts from where the arm stopped: no jump to the old path
    assert st["tcp_error_m"] < 1e-6
    lp.run(8.0)
    assert lp.core.done
    assert np.abs(lp.q - np.array(cfg.trajectory.waypoints[-1])).max() < 2e-3
    lp.check_limits()


def test_joint_state_age_limit_is_exactly_two_ticks(cfg: config.Config) -> None:
    lp = Loop(cfg)
    lp.run(0.1)
    lp.core.on_joint_state(lp.joints(), lp.t)
    t0 = lp.t
    two = 2 * lp.dt
    assert lp.core.step(t0 + two)[0]["mode"] == "run"
    assert lp.core.step(t0 + two + 1e-4)[0]["mode"] != "run"


@pytest.mark.parametrize("state", ["lost", "fault", "stale", "unknown"])
def test_lost_or_faulty_board_stops_until_it_is_back(cfg: config.Config, state: str) -> None:
    lp = Loop(cfg)
    _moving(lp)
    lp.core.on_health({"v": 1, "seq": 0, "t_pub": lp.t, "board": 6, "state": state,
                       "reason": "test", "since": lp.t, "t_last_frame": None,
                       "board_state": None, "fw_version": None, "temperature_c": None,
                       "board_errors": None}, lp.t)
    lp.silent_boards = {6}                     # a lost board sends nothing
    start = len(lp.cmds)
    lp.run(0.6)
    _assert_controlled_stop(lp, start)
    assert f"board 6 {state}" in lp.cmds[-1]["reason"]
    assert 6 in lp.statuses[-1]["boards_bad"]
    lp.silent_boards = set()                   # frames again, health "ok" in them
    assert lp.tick()[0]["mode"] == "run"


def test_fault_reported_in_the_proximity_payload_stops(cfg: config.Config) -> None:
    lp = Loop(cfg)
    _moving(lp)
    lp.health[9] = "fault"
    start = len(lp.cmds)
    lp.run(0.6)
    _assert_controlled_stop(lp, start)
    lp.health.clear()
    assert lp.tick()[0]["mode"] == "run"


def test_stale_proximity_leads_to_a_controlled_stop(cfg: config.Config) -> None:
    lp = Loop(cfg)
    _moving(lp)
    lp.silent_boards = {7}
    # 3 sensor periods = 30 ms: frames 8, 16, 24 ms old are fresh; 32 ms is stale
    for _ in range(3):
        assert lp.tick()[0]["mode"] == "run"
    start = len(lp.cmds)
    lp.run(0.6)
    _assert_controlled_stop(lp, start)
    assert "board 7 proximity stale" in lp.cmds[-1]["reason"]
    lp.silent_boards = set()
    assert lp.tick()[0]["mode"] == "run"


def test_backlogged_proximity_is_stale_however_recent_its_arrival(cfg: config.Config) -> None:
    lp = Loop(cfg)
    lp.run(0.1)
    assert lp.cmds[-1]["mode"] == "run"
    lp.core.on_joint_state(lp.joints(), lp.t)
    for b in cfg.board_ids:
        msg = lp.prox(b, None, "none", 0.0)
        msg["t_rx"] = lp.t - 1.0                # received by the gateway 1 s ago
        lp.core._t_rx_last[lp.core._row[b]] = -math.inf
        lp.core.on_proximity(msg, lp.t)
    cmd, _ = lp.core.step(lp.t)
    assert cmd["mode"] != "run" and "proximity stale" in cmd["reason"]


# --- malformed and out-of-order input ---------------------------------------------

def test_malformed_messages_are_counted_per_key_and_ignored(cfg: config.Config) -> None:
    lp = Loop(cfg)
    lp.run(0.2)
    core = lp.core
    q_before = core._q.copy()
    dist_before = core._dist.copy()
    good_js = lp.joints()
    bad_js = [dict(good_js, v=2), dict(good_js, q=[0.0] * 5), dict(good_js, qd=None),
              dict(good_js, q=[math.nan] * 6), dict(good_js, t_meas="now"),
              dict(good_js, qd=[True] * 6), "not a dict"]
    for m in bad_js:
        core.on_joint_state(m, lp.t)             # type: ignore[arg-type]
    good = lp.prox(3, 50.0, "human", 0.0)
    bad_prox = [dict(good, board=99), dict(good, board="3"), dict(good, distance_mm="far"),
                dict(good, material="wood"), dict(good, approach_speed_mm_s=math.inf),
                dict(good, health="great"), dict(good, t_rx=None), dict(good, v=0)]
    for m in bad_prox:
        core.on_proximity(m, lp.t)
    core.on_health({"v": 1, "board": 3, "state": "sleepy"}, lp.t)
    core.on_health({"v": 1, "board": 42, "state": "lost"}, lp.t)
    core.count_malformed("proximity/5", "not JSON")     # what the shell reports
    assert core.malformed["state/joints"] == len(bad_js)
    assert core.malformed["proximity/3"] == 6
    assert core.malformed["proximity/99"] == 1           # not a board of the config
    assert core.malformed["proximity"] == 1              # board "3" is no board id
    assert core.malformed["health/3"] == 1 and core.malformed["health/42"] == 1
    assert core.malformed["proximity/5"] == 1
    assert np.array_equal(core._q, q_before)
    assert np.array_equal(core._dist, dist_before)
    assert all(h == "ok" for h in core._health)
    cmd, st = core.step(lp.t)
    assert cmd["mode"] == "run"
    assert st["malformed"] == core.malformed


def test_older_states_and_frames_are_dropped(cfg: config.Config) -> None:
    lp = Loop(cfg)
    lp.run(0.2)
    core = lp.core
    q = core._q.copy()
    old = dict(lp.joints(), t_meas=lp.t - 1.0, q=[0.0] * 6)
    core.on_joint_state(old, lp.t)
    assert np.array_equal(core._q, q)
    frame = lp.prox(2, 20.0, "human", 0.0)
    frame["t_rx"] = lp.t - 1.0
    core.on_proximity(frame, lp.t)
    assert math.isinf(core._dist[core._row[2]])
    assert core.dropped == {"state/joints": 1, "proximity/2": 1}


def test_same_inputs_same_outputs(cfg: config.Config) -> None:
    runs = []
    for _ in range(2):
        lp = Loop(cfg)
        lp.put_obstacle(5, 0.07, "human", velocity=(0.0, 0.0, 0.0))
        lp.run(1.0)
        runs.append([topics.dumps(c) + topics.dumps(s) for c, s in zip(lp.cmds, lp.statuses,
                                                                      strict=True)])
    assert runs[0] == runs[1]


# --- closed loop ------------------------------------------------------------------

@pytest.mark.parametrize("algorithm", PAPER_ALGORITHMS)  # baselines: test_baselines.py
def test_tracks_the_trajectory_to_the_end_without_obstacles(cfg: config.Config,
                                                            algorithm: str) -> None:
    lp = Loop(cfg, algorithm)
    goal = np.array(cfg.trajectory.waypoints[-1])
    for _ in range(int(10.0 / lp.dt)):
        lp.tick()
        if lp.core.done:
            break
    assert lp.core.done
    lp.run(0.5)
    assert np.abs(lp.q - goal).max() < 1e-3
    assert all(c["mode"] == "run" for c in lp.cmds)
    assert max(s["tcp_error_m"] for s in lp.statuses) < 5e-3
    assert all(s["passive"] for s in lp.statuses)
    # TCP speed of the arm itself stays at the configured maximum
    x = []
    for q in np.cumsum([np.array(cfg.trajectory.waypoints[0])]
                       + [np.array(c["qd"]) * lp.dt for c in lp.cmds], axis=0):
        lp.world.update(q)
        x.append(lp.world.tcp_position())
    v = np.linalg.norm(np.diff(np.array(x), axis=0), axis=1) / lp.dt
    assert v.max() <= cfg.trajectory.max_tcp_speed_m_s * 1.03
    lp.check_limits()


@pytest.mark.parametrize("algorithm", [*PAPER_ALGORITHMS, MEMORY_METHOD])
@pytest.mark.parametrize("board", [5, 11])
def test_moves_the_sensor_away_from_an_obstacle(cfg_hold: config.Config, algorithm: str,
                                                board: int) -> None:
    lp = Loop(cfg_hold, algorithm)
    lp.run(0.1)
    lp.put_obstacle(board, 0.06, "metal")
    d = []
    for _ in range(int(2.0 / lp.dt)):
        m = lp.measure()[board][0]
        d.append(m)
        lp.tick()
    assert all(x is not None for x in d)
    d = np.array(d, dtype=float)
    assert d.min() >= 60.0 - 0.5                 # it never comes closer
    if lp.core.paper_vac:
        # eq. 13 at k_d = K(t): with K lowered to K_min the push is ten times weaker than
        # at K0, and the TCP and posture tasks keep more of the compromise: the paper's
        # plain VAC yields, but less (docs/controller.md, "Plain VAC")
        assert d[int(1.0 / lp.dt)] > 70.0
        assert 70.0 < d[-1] < cfg_hold.controller.desired_distance_mm
    else:
        assert d[int(0.5 / lp.dt)] > 80.0            # it moved away quickly
        assert d[-1] == pytest.approx(cfg_hold.controller.desired_distance_mm, abs=15.0)
    st = lp.statuses[-1]
    assert st["nearest_board"] == board and st["nearest_material"] == "metal"
    assert st["stiffness_n_m"] < cfg_hold.controller.stiffness_n_m
    assert all(s["passive"] for s in lp.statuses)
    lp.check_limits()
    # obstacle gone: stiffness restored through the tank, arm back on its path
    lp.obstacles.clear()
    lp.run(3.0)
    st = lp.statuses[-1]
    assert st["stiffness_n_m"] == pytest.approx(cfg_hold.controller.stiffness_n_m)
    assert st["tcp_error_m"] < 1e-3
    assert np.abs(lp.q - np.array(HOME)).max() < 1e-2
    assert min(s["tank_energy_j"] for s in lp.statuses) >= cfg_hold.controller.tank_min_j
    lp.check_limits()


@pytest.mark.parametrize("algorithm", ["vac", "vac+fuzzy", "vac-k0", "vac+qp"])
def test_eq13_gain_is_the_current_stiffness_in_the_papers_plain_vac(
        cfg_hold: config.Config, algorithm: str) -> None:
    """Eq. 13, F = k_d (d_desired + delta_d - d): the paper's plain VAC takes k_d as the
    current stiffness K(t) (the one applied over the last tick); the project's readings
    (vac-k0, and the QP variants) a fixed k_d = K0 = 1000 N/m."""
    lp = Loop(cfg_hold, algorithm)
    lp.run(0.1)
    lp.put_obstacle(5, 0.06, "metal")
    k_prev, checked = None, 0
    for _ in range(int(1.0 / lp.dt)):
        d = lp.measure()[5][0] / 1000.0
        _, st = lp.tick()
        f = st["sensor_force_n"].get("5")
        intrusion = cfg_hold.controller.desired_distance_mm / 1000.0 - d
        if f is not None and k_prev is not None:
            k_d = k_prev if lp.core.paper_vac else cfg_hold.controller.stiffness_n_m
            assert f == pytest.approx(k_d * intrusion, rel=1e-9)
            checked += 1
        k_prev = st["stiffness_n_m"]
    assert checked > 50
    assert lp.core.paper_vac == (algorithm in ("vac", "vac+fuzzy"))
    assert k_prev < 0.5 * cfg_hold.controller.stiffness_n_m  # K was lowered: the gains differ


def test_keeps_away_from_an_approaching_human(cfg_hold: config.Config) -> None:
    lp = Loop(cfg_hold, "vac+qp+fuzzy")
    lp.run(0.1)
    p, n = lp.board_point(11)
    # a hand 190 mm in front of the end cap, approaching at 0.2 m/s for 0.7 s
    lp.obstacles.append((p + 0.19 * n, "human", -0.2 * n))
    ds = []
    for k in range(int(2.0 / lp.dt)):
        if k == int(0.7 / lp.dt):
            o, mat, _ = lp.obstacles[0]
            lp.obstacles[0] = (o, mat, np.zeros(3))
        ds.append(lp.measure()[11][0])
        lp.tick()
    d = np.array([x for x in ds if x is not None])
    assert d.min() > 60.0             # the hand alone would have come to 50 mm
    assert any(s["alpha"] < 2.0 for s in lp.statuses)   # fuzzy: agile while approaching
    lp.check_limits()


def test_vlim_is_slower_near_a_human_than_near_metal(cfg: config.Config) -> None:
    # A hand (or a metal part) that stays 150 mm in front of the end cap while the arm
    # follows its trajectory at 0.3 m/s: beyond d_desired, so no repulsion; only eqs.
    # 16-17 differ: 1 /s * 0.15 m = 0.15 m/s near a human, 3 /s * 0.15 m near metal.
    speeds = {}
    for mat in ("human", "metal"):
        lp = Loop(cfg, "vac+qp+fuzzy+vlim")
        lp.run(0.6)
        lp.follow = (11, 0.15, mat)
        tcp = []
        for _ in range(int(0.8 / lp.dt)):
            lp.world.update(lp.q)
            tcp.append(lp.world.tcp_position())
            lp.tick()
        v = np.linalg.norm(np.diff(np.array(tcp), axis=0), axis=1) / lp.dt
        limits = [s["v_allowed_m_s"] for s in lp.statuses[-len(tcp):]]
        assert all(x is not None for x in limits)
        # after braking (within the acceleration limit), the TCP obeys eq. 16
        settled = int(0.3 / lp.dt)
        for vi, lim in zip(v[settled:], limits[settled:], strict=False):
            assert vi <= lim * 1.001        # finite differences on a curved path
        speeds[mat] = float(v[settled:].max())
        lp.check_limits()
    assert speeds["human"] <= 0.15 * 1.001
    assert speeds["metal"] > 0.25


@pytest.mark.parametrize("board", [5, 11])
def test_backs_off_slowly_from_a_touching_human(cfg_hold: config.Config, board: int) -> None:
    # 10 mm: eq. 19 demands a retreat eq. 16's human speed floor cannot give (the QP is
    # infeasible as posed); the core relaxes eq. 19 to "no approach" instead of stopping
    # against the person, and the admittance pushes the point away within the limit.
    lp = Loop(cfg_hold, "vac+qp+fuzzy+vlim")
    lp.run(0.1)
    lp.put_obstacle(board, 0.01, "human")
    tcp = []
    for _ in range(int(1.5 / lp.dt)):
        lp.world.update(lp.q)
        tcp.append(lp.world.tcp_position())
        lp.tick()
    run = lp.statuses[int(0.1 / lp.dt):]
    assert all(c["mode"] == "run" for c in lp.cmds)
    assert all(s["qp_ok"] for s in run)
    assert lp.measure()[board][0] > 60.0
    v = np.linalg.norm(np.diff(np.array(tcp), axis=0), axis=1) / lp.dt
    lim = [s["v_allowed_m_s"] for s in lp.statuses[-len(tcp):]]
    # (finite differences of the TCP path: its curvature within a tick, < 0.5 %)
    assert all(vi <= li * 1.005 for vi, li in zip(v, lim, strict=False) if li is not None)
    lp.check_limits()


def test_runs_at_500_hz() -> None:
    cfg = config.load(overrides={"controller": {"rate_hz": 500},
                                 "trajectory": {"waypoints": [HOME, HOME]}})
    lp = Loop(cfg, "vac+qp+fuzzy+vlim")
    assert lp.dt == pytest.approx(0.002)
    lp.run(0.05)
    lp.put_obstacle(5, 0.06, "metal")
    d = []
    for _ in range(int(1.0 / lp.dt)):
        d.append(lp.measure()[5][0])
        lp.tick()
    assert min(d) >= 59.5 and d[-1] > 85.0
    assert all(s["passive"] for s in lp.statuses)
    lp.check_limits()
    # 2 ticks at 500 Hz are 4 ms
    lp.send_joints = False
    assert [lp.tick()[0]["mode"] for _ in range(3)][:2] == ["run", "run"]
    assert "joint state stale" in lp.cmds[-1]["reason"]


def test_full_trajectory_at_one_metre_per_second(cfg: config.Config) -> None:
    fast = config.load(overrides={"trajectory": {"max_tcp_speed_m_s": 1.0}})
    slow = Loop(cfg, "vac+qp+fuzzy")
    lp = Loop(fast, "vac+qp+fuzzy")
    for loop in (slow, lp):
        for _ in range(int(10.0 / loop.dt)):
            loop.tick()
            if loop.core.done:
                break
        assert loop.core.done
        loop.check_limits()
    assert lp.t < slow.t                   # faster reference, sooner done


# --- properties over random inputs ------------------------------------------------

board_input = st.tuples(st.one_of(st.none(), st.floats(0.0, 250.0)),
                        st.sampled_from(["human", "metal", "plastic"]),
                        st.floats(-800.0, 800.0))


tick_input = st.tuples(st.lists(board_input, min_size=11, max_size=11),
                       st.booleans(),                        # the joint state arrives
                       st.one_of(st.none(), st.sampled_from(_CFG.board_ids)))  # silent


@settings(max_examples=40, deadline=None)
@given(algorithm=st.sampled_from(ALGORITHMS),
       dq=st.lists(st.floats(-0.4, 0.4), min_size=6, max_size=6),
       ticks=st.lists(tick_input, min_size=3, max_size=30))
def test_limits_and_tank_bounds_hold_for_any_inputs(algorithm: str, dq: list[float],
                                                    ticks) -> None:
    """Random poses, readings and dropouts (joint state or a board silent for a tick):
    in every mode the command is finite, within the speed limits and eq. 18."""
    cfg = _CFG
    core = ControllerCore(cfg, kin=_KIN, algorithm=algorithm)
    q = np.array(HOME) + np.array(dq)
    qd = np.zeros(6)
    dt = 1.0 / cfg.controller.rate_hz
    prev = np.zeros(6)
    a = cfg.controller.max_joint_acceleration_rad_s2
    tank_lo, tank_hi = cfg.controller.tank_min_j, cfg.controller.tank_max_j
    for k, (boards, joints, silent) in enumerate(ticks):
        t = k * dt
        if joints or k == 0:
            core.on_joint_state({"v": 1, "seq": k, "t_pub": t, "t_meas": t,
                                 "q": q.tolist(), "qd": qd.tolist(), "source": "test"}, t)
        for b, (d, mat, app) in zip(cfg.board_ids, boards, strict=True):
            if b == silent and k > 0:
                continue
            core.on_proximity({"v": 1, "seq": k, "t_pub": t, "board": b, "t_rx": t,
                               "counter": 0, "distance_mm": d,
                               "material": mat if d is not None else "none",
                               "approach_speed_mm_s": app, "cap_ff": 0.0,
                               "ind_shift_ppm": 0.0, "sensor_flags": [], "health": "ok"}, t)
        cmd, status = core.step(t)
        qd = np.array(cmd["qd"])
        assert np.all(np.isfinite(qd))
        assert np.all(np.abs(qd) <= core.qd_max + 1e-9)
        if not core.paper_vac or cmd["mode"] != "run":  # eq. 18, and every stop's ramp
            assert np.abs(qd - prev).max() <= a * dt * (1 + 1e-9) + 1e-12
        assert tank_lo - 1e-12 <= status["tank_energy_j"] <= tank_hi + 1e-12
        assert status["passive"] in (True, None)          # None: not run yet
        assert cmd["mode"] == "run" or not any(np.abs(qd) > np.abs(prev) + 1e-12)
        topics.dumps(status)
        prev = qd
        q = q + qd * dt



@pytest.mark.parametrize("board, material", [(9, "human"), (9, "metal"), (7, "metal")])
def test_the_link_point_nearest_to_the_memory_keeps_eq17s_speed(cfg: config.Config,
                                                                board: int,
                                                                material: str) -> None:
    """Issue 11: with a remembered obstacle, the link point nearest to it moves no faster,
    in any direction, than eq. 17 allows at its (pessimistic) gap: 1.0 /s x gap, at least
    0.05 m/s, for a person, 3.0 /s x gap, at least 0.1 m/s, for metal (docs/controller.md,
    "Speed of the nearest link point").  The point's speed is taken from finite
    differences of pinocchio's placements under the QP's solution, not from the core's
    Jacobian.  (A row alone bounds only the speed toward the cap: 0.4-0.8 m/s here.)"""
    import pinocchio as pin

    lp = Loop(cfg, MEMORY_METHOD)
    lp.put_obstacle(board, 0.15, material)
    model = lp.core.kin.model
    data = model.createData()
    gain, floor = (1.0, 0.05) if material == "human" else (3.0, 0.1)
    checked, binding = 0, False
    for _ in range(int(4.0 / lp.dt)):
        q = lp.q.copy()
        cmd, _ = lp.tick()
        links = lp.core.links
        if not links.n_rows or cmd["mode"] != "run":
            continue
        fid = model.getFrameId(links.link_names[int(links.row_link[0])], pin.FrameType.BODY)
        pin.framesForwardKinematics(model, data, q)
        x = links.row_x[0].copy()
        x_link = data.oMf[fid].actInv(x)
        # the QP's solution (eq. 18's acceleration limit may follow a bound that has just
        # tightened over a few ticks: that is the braking, not this bound)
        pin.framesForwardKinematics(model, data, q + lp.core._qd_new * 1e-6)
        v = float(np.linalg.norm(data.oMf[fid].act(x_link) - x)) / 1e-6
        limit = max(gain * max(float(links.row_dist[0]), 0.0), floor)
        assert v <= limit * (1.0 + 1e-4) + 1e-6, (v, limit)
        checked += 1
        binding = binding or v > 0.95 * limit
    assert checked > 50 and binding   # the limit was reached, not only kept


@pytest.mark.parametrize("checks", ["both", "sensor", "link"])
def test_a_retreat_eq17_cannot_give_is_relaxed_without_the_failing_solve(
        cfg: config.Config, monkeypatch: pytest.MonkeyPatch, checks: str) -> None:
    """A person closing on board 9 at 0.3 m/s: eq. 19 soon asks its point (and the
    nearest link point) to retreat faster than eq. 17's speed limit lets that point move.
    The core knows it from the rows (controller.qp.beyond_polytope) and solves the relaxed
    problem at once.  With either check alone or both, its commands and counters are those
    of the solver-found path (the checks switched off), with one piqp solve fewer in each
    tick a check knew; with both, every relaxed tick of the scene was known."""
    from controller import kernels as K
    from controller import qp as qpmod

    def run(sensor: bool, link: bool) -> tuple[list, int, int, dict[str, int], int]:
        piqp_solves = [0]
        solve_rows = qpmod.SafetyQP.solve_rows

        known = [0]
        count_infeasible = qpmod.SafetyQP.count_infeasible

        def counted(self, *a):  # noqa: ANN001, ANN202
            piqp_solves[0] += 1
            return solve_rows(self, *a)

        def known_infeasible(self) -> None:  # noqa: ANN001
            known[0] += 1
            count_infeasible(self)
        with monkeypatch.context() as mp:
            mp.setattr(qpmod.SafetyQP, "solve_rows", counted)
            mp.setattr(qpmod.SafetyQP, "count_infeasible", known_infeasible)
            if not link:
                mp.setattr(K, "row_below_polytope", lambda *a: False)
            if not sensor:
                mp.setattr(K, "sensor_row_below_polytope", lambda *a: False)
            lp = Loop(cfg, MEMORY_METHOD)
            lp.put_obstacle(9, 0.15, "human", velocity=tuple(-0.3 * lp.board_point(9)[1]))
            out = []
            for _ in range(int(2.0 / lp.dt)):
                cmd, st = lp.tick()
                out.append((cmd["qd"], cmd["mode"], st["qp_status"], st["qp_relaxed"]))
            qp = lp.core.qp
            return out, piqp_solves[0], qp.solves, dict(qp.failures_by_status), known[0]

    slow, piqp_slow, solves_slow, fail_slow, known_slow = run(False, False)
    fast, piqp_fast, solves_fast, fail_fast, known = run(checks != "link", checks != "sensor")
    relaxed = sum(1 for *_, r in slow if r)
    assert relaxed > 100 and known_slow == 0   # a scene of retreats eq. 17 cannot give
    assert fast == slow and fail_fast == fail_slow and solves_fast == solves_slow
    assert known > 0 and piqp_slow - piqp_fast == known
    if checks == "both":
        assert known == relaxed
