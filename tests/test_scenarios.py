"""Scenario files: the six Fig. 10 experiments load, their obstacles move as scripted, and
each is meaningful (without avoidance the arm hits an obstacle or comes within the
controller's desired distance of one); the format's errors name file and key."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import yaml

from common import config
from common.config import ConfigError
from robot_iface.pybullet_arm import SimArm
from robot_iface.world import (
    SCENARIO_DIR,
    ApproachTrack,
    OpenLoopPath,
    load_scenario,
    parse_scenario,
    resolve,
    scenario_config,
    scenario_names,
    waypoint_pose,
)

PAPER = ["static-metal", "dynamic-human", "two-metals-one-link", "two-humans-one-link",
         "two-hands-two-links", "hand-touch"]


def test_the_six_paper_scenarios_ship():
    assert scenario_names() == sorted(PAPER)


@dataclass
class Run:
    """An open-loop run of a scenario: the trajectory's joint velocities, no controller."""

    name: str
    dt: float
    t: list[float] = field(default_factory=list)
    pos: dict[str, list[np.ndarray]] = field(default_factory=dict)
    phase: dict[str, list[str | None]] = field(default_factory=dict)
    gap: dict[str, list[float]] = field(default_factory=dict)
    touching: dict[str, list[bool]] = field(default_factory=dict)
    truth: list[list[tuple[float | None, str]]] = field(default_factory=list)
    contacts: list[list] = field(default_factory=list)
    start_truth: list = field(default_factory=list)
    start_gap: dict[str, float] = field(default_factory=dict)
    tcp_speed: list[float] = field(default_factory=list)


_RUNS: dict[str, Run] = {}


def open_loop(name: str) -> Run:
    if name in _RUNS:
        return _RUNS[name]
    sc = load_scenario(name)
    cfg = scenario_config(sc)
    with SimArm(cfg) as fk_arm:
        def fk(q):
            fk_arm.reset(q)
            return fk_arm.tcp_position()

        tr = cfg.trajectory
        path = OpenLoopPath(tr.waypoints, tr.max_tcp_speed_m_s, fk, fk_arm.qd_max, tr.dwell_s)
    run = Run(name, 1.0 / cfg.controller.rate_hz)
    with SimArm(cfg, sc) as arm:
        names = [o.name for o in sc.obstacles]
        run.start_truth = arm.sense()
        run.start_gap = {n: arm.min_gap(n) for n in names}
        for n in names:
            run.pos[n], run.phase[n], run.gap[n], run.touching[n] = [], [], [], []
        for _ in range(int(round(sc.duration_s / arm.dt))):
            arm.apply_velocity(path.velocity(arm.time))
            t = arm.step_tick()
            run.t.append(t)
            poses = arm.obstacle_poses()
            cs = arm.contacts()
            for n in names:
                run.pos[n].append(poses[n][0])
                run.phase[n].append(arm.obstacle_phase(n))
                run.gap[n].append(arm.min_gap(n))
                run.touching[n].append(any(c.obstacle == n for c in cs))
            run.truth.append(arm.sense())
            run.contacts.append(cs)
            run.tcp_speed.append(arm.tcp_speed())
    _RUNS[name] = run
    return run


@pytest.mark.parametrize("name", PAPER)
def test_scenario_loads_with_its_trajectory_validated_through_the_config(name):
    raw = yaml.safe_load((SCENARIO_DIR / f"{name}.yaml").read_text())
    sc = load_scenario(name)
    assert sc.name == name and sc.description and sc.obstacles
    cfg = scenario_config(sc)
    tr = raw["config"]["trajectory"]
    assert [list(w) for w in cfg.trajectory.waypoints] == tr["waypoints"]
    assert cfg.trajectory.max_tcp_speed_m_s == tr["max_tcp_speed_m_s"]
    assert len(cfg.trajectory.waypoints) >= 2  # a pick and a place
    with SimArm(cfg) as arm:
        for o in sc.obstacles:
            if o.target is not None:
                assert o.target.link in arm.link_index


@pytest.mark.parametrize("name", PAPER)
def test_nothing_is_near_the_arm_at_the_start(name):
    run = open_loop(name)
    assert all(d is None for d, _ in run.start_truth)
    assert all(g > 0.2 for g in run.start_gap.values()), run.start_gap


@pytest.mark.parametrize("name", PAPER)
def test_without_avoidance_the_arm_hits_or_comes_within_the_desired_distance(name):
    cfg = scenario_config(load_scenario(name))
    desired = cfg.controller.desired_distance_mm / 1000.0
    run = open_loop(name)
    contact = next((k for k, cs in enumerate(run.contacts) if cs), None)
    nearest = min(min(run.gap[n]) for n in run.gap)
    assert contact is not None or nearest < desired
    seen = [min((d for d, _ in tr if d is not None), default=None) for tr in run.truth]
    near = next((k for k, d in enumerate(seen) if d is not None and d < desired), None)
    assert near is not None, "no sensor ever reports an obstacle within the desired distance"
    first_seen = next(k for k, d in enumerate(seen) if d is not None)
    if contact is not None:
        # the sensors see it coming: detected at least 0.2 s before the first contact
        assert (contact - first_seen) * run.dt >= 0.2
    if name in ("static-metal", "hand-touch", "dynamic-human"):
        assert contact is not None, f"{name}: the uncontrolled arm should hit the obstacle"


@pytest.mark.parametrize("name", PAPER)
def test_the_reported_material_is_the_obstacles(name):
    sc = load_scenario(name)
    mats = {o.material for o in sc.obstacles}
    run = open_loop(name)
    reported = {m for tr in run.truth for d, m in tr if d is not None}
    assert reported and reported <= mats


def _lerp_waypoints(o, t: float) -> np.ndarray:
    ts = [w.t for w in o.waypoints]
    if o.loop and t > ts[-1]:
        t = ts[0] + (t - ts[0]) % (ts[-1] - ts[0])
    return np.array([np.interp(t, ts, [w.pos[i] for w in o.waypoints]) for i in range(3)])


@pytest.mark.parametrize("name", PAPER)
def test_obstacles_move_as_scripted(name):
    sc = load_scenario(name)
    run = open_loop(name)
    for o in sc.obstacles:
        pos = np.array(run.pos[o.name])
        if o.motion == "static":
            assert np.allclose(pos, o.pos, atol=1e-9)
        elif o.motion == "waypoints":
            want = np.array([_lerp_waypoints(o, t) for t in run.t])
            assert np.allclose(pos, want, atol=1e-9)
            assert np.ptp(pos, axis=0).max() > 0.1  # it really moves
        else:
            _check_approach(o, run, pos)


def _check_approach(o, run: Run, pos: np.ndarray) -> None:
    phase = run.phase[o.name]
    t = np.array(run.t)
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert np.all(step <= o.speed_m_s * run.dt + 1e-9)  # never faster than scripted
    waiting = t < o.start_s - 1e-9
    assert np.allclose(pos[waiting], o.pos, atol=1e-12)
    assert "holding" in phase, f"{o.name} never reached the arm"
    k_hold = phase.index("holding")
    assert np.all(step[waiting[1:]] == 0.0)
    assert t[k_hold] > o.start_s
    moving = [k for k in range(1, k_hold) if step[k - 1] > 0]
    # at the scripted speed (a tracking obstacle curves within a tick: chord < arc)
    assert moving and np.allclose(step[moving[1:-1]], o.speed_m_s * run.dt, rtol=1e-3)
    # it stops within the tick (one physics substep) of reaching: the gap seen at the end
    # of that tick moved by at most what the arm did in the rest of the tick
    slack = 0.005
    if o.motion == "touch":
        first = run.touching[o.name].index(True)
        assert first in (k_hold - 1, k_hold)
        assert run.gap[o.name][k_hold] <= 1e-3
    else:
        assert (run.gap[o.name][k_hold] <= o.stop_distance_m + slack
                or run.touching[o.name][k_hold])
        assert min(run.gap[o.name][:k_hold - 1]) > o.stop_distance_m
    held = [k for k, p in enumerate(phase) if p == "holding"]
    assert np.allclose(pos[held], pos[k_hold], atol=1e-12)
    if o.hold_s is not None:
        # phases are seen at tick ends; the hold starts and ends within a tick
        assert len(held) * run.dt == pytest.approx(o.hold_s, abs=2 * run.dt)
        assert "retreating" in phase
        if "done" in phase:
            assert np.allclose(pos[phase.index("done"):], o.pos, atol=1e-9)


def test_open_loop_path_respects_the_tcp_speed_and_ends_on_the_last_waypoint():
    sc = load_scenario("static-metal")
    cfg = scenario_config(sc, overrides={"trajectory": {"max_tcp_speed_m_s": 1.0}})
    with SimArm(cfg) as arm:
        def fk(q):
            arm.reset(q)
            return arm.tcp_position()

        tr = cfg.trajectory
        path = OpenLoopPath(tr.waypoints, tr.max_tcp_speed_m_s, fk, arm.qd_max, tr.dwell_s)
        ts = np.arange(0.0, path.duration, 0.002)
        tcp = np.array([fk(path.position(t)) for t in ts])
        speed = np.linalg.norm(np.diff(tcp, axis=0), axis=1) / 0.002
        assert speed.max() <= 1.0 * 1.02
        assert speed.max() > 0.9  # and it does go that fast somewhere
        assert np.allclose(path.position(path.duration + 1.0), tr.waypoints[-1])
        assert np.any(path.velocity(0.01))  # no dwell at the start: the arm is there
        t1 = path.starts[0] + path.durations[0]
        assert not np.any(path.velocity(t1 + 0.5 * tr.dwell_s))  # it dwells where it arrives
        for t in ts[::50]:
            assert np.all(np.abs(path.velocity(t)) <= arm.qd_max + 1e-12)


# ---------------------------------------------------------------------------
# The format: a user's own file, errors naming file and key


def test_a_users_file_with_a_new_obstacle_and_motion_needs_no_code(tmp_path: Path):
    f = tmp_path / "my-cell.yaml"
    f.write_text(yaml.safe_dump({
        "name": "my-cell",
        "duration_s": 3,
        "timing": "absolute",   # motions from the first tick (no velocity is commanded)
        "config": {"trajectory": {"max_tcp_speed_m_s": 0.2}},
        "arm": {"q0": [0.0, -1.6, 1.9, -1.871, -1.571, 0.0]},
        "obstacles": [
            {"name": "ball", "material": "plastic", "shape": "sphere", "radius": 0.05,
             "motion": "waypoints", "loop": True,
             "waypoints": [{"t": 0.0, "pos": [0.8, 0.0, 0.5]},
                           {"t": 0.5, "pos": [0.8, 0.4, 0.5]},
                           {"t": 1.0, "pos": [0.8, 0.0, 0.5]}]},
            {"name": "post", "material": "metal", "shape": "cylinder", "radius": 0.03,
             "length": 0.8, "pos": [-0.6, 0.0, 0.4]},
        ],
    }))
    sc = load_scenario(str(f))
    assert resolve(str(f)) == f
    cfg = scenario_config(sc)
    assert cfg.trajectory.max_tcp_speed_m_s == 0.2
    ball = sc.obstacle("ball")
    with SimArm(cfg, sc) as arm:
        assert np.allclose(arm.joint_positions(), sc.q0, atol=1e-9)
        seen = {}
        for _ in range(200):
            t = arm.step_tick()
            seen[round(t, 3)] = arm.obstacle_poses()["ball"][0]
        # looping: the same place one period later, and where the waypoints say
        assert np.allclose(seen[0.4], seen[1.4]) and np.allclose(seen[0.2], seen[1.2])
        assert np.allclose(seen[0.4], _lerp_waypoints(ball, 0.4))
        assert np.allclose(arm.obstacle_poses()["post"][0], [-0.6, 0.0, 0.4])


def _bad(tmp_path: Path, doc: dict) -> ConfigError:
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError) as e:
        sc = load_scenario(str(f))
        scenario_config(sc)
    assert e.value.file == str(f)
    return e.value


BOX = {"name": "b", "material": "metal", "shape": "box", "size": [0.1, 0.1, 0.1],
       "pos": [1, 0, 0]}


@pytest.mark.parametrize("doc, key", [
    ({"obstacles": []}, "name"),
    ({"name": "x", "obstacle": []}, "obstacle"),
    ({"name": "x", "obstacles": [{**BOX, "material": "wood"}]}, "obstacles[0].material"),
    ({"name": "x", "obstacles": [{**BOX, "shape": "cone"}]}, "obstacles[0].shape"),
    ({"name": "x", "obstacles": [{k: v for k, v in BOX.items() if k != "size"}]},
     "obstacles[0].size"),
    ({"name": "x", "obstacles": [{**BOX, "size": [0.1, -0.1, 0.1]}]}, "obstacles[0].size[1]"),
    ({"name": "x", "obstacles": [{**BOX, "radius": 0.1}]}, "obstacles[0].radius"),
    ({"name": "x", "obstacles": [BOX, BOX]}, "obstacles[1].name"),
    ({"name": "x", "obstacles": [{**BOX, "motion": "teleport"}]}, "obstacles[0].motion"),
    ({"name": "x", "obstacles": [{**BOX, "motion": "approach"}]}, "obstacles[0].target"),
    ({"name": "x", "obstacles": [{**BOX, "motion": "approach", "target": {"link": "x"},
                                  "speed_m_s": 0}]}, "obstacles[0].speed_m_s"),
    ({"name": "x", "obstacles": [{**BOX, "loop": True}]}, "obstacles[0].loop"),
    ({"name": "x", "obstacles": [{**{k: v for k, v in BOX.items() if k != "pos"},
                                  "motion": "waypoints",
                                  "waypoints": [{"t": 1, "pos": [0, 0, 0]},
                                                {"t": 1, "pos": [1, 0, 0]}]}]},
     "obstacles[0].waypoints[1].t"),
    ({"name": "x", "obstacles": [{**BOX, "body_region": "chest"}]},
     "obstacles[0].body_region"),
    ({"name": "x", "obstacles": [{**BOX, "material": "human", "body_region": "elbow"}]},
     "obstacles[0].body_region"),
    ({"name": "x", "duration_s": 0}, "duration_s"),
    ({"name": "x", "arm": {"q0": [0, 0, 0]}}, "arm.q0"),
    ({"name": "x", "config": {"boards": []}}, "config.boards"),
    ({"name": "x", "config": {"trajectory": {"max_tcp_speed_m_s": 5.0}}},
     "config.trajectory.max_tcp_speed_m_s"),
    ({"name": "x", "config": {"trajectory": {"waypoints": [[0, 0, 0, 0, 0, 0]]}}},
     "config.trajectory.waypoints"),
    ({"name": "x", "config": {"controler": {"mass_kg": 1}}}, "config.controler"),
])
def test_errors_name_the_scenario_file_and_key(tmp_path, doc, key):
    e = _bad(tmp_path, doc)
    assert e.key == key


def test_a_human_obstacle_has_a_body_region_a_hand_by_default():
    hand = {**BOX, "material": "human"}
    sc = parse_scenario({"name": "x", "obstacles": [
        hand, {**hand, "name": "c", "body_region": "chest"}, BOX | {"name": "m"}]}, "x.yaml")
    assert [o.region for o in sc.obstacles] == ["hand_fingers", "chest", None]


def test_a_target_link_the_arm_does_not_have_is_an_error(tmp_path):
    doc = {"name": "x", "obstacles": [{**BOX, "motion": "touch",
                                       "target": {"link": "elbow_link"}}]}
    with pytest.raises(ConfigError, match=r"obstacles\[0\]\.target\.link"):
        parse_scenario(doc, "x.yaml", links=["forearm_link"])
    sc = parse_scenario(doc, "x.yaml")
    with pytest.raises(ConfigError, match=r"x\.yaml: obstacles\[0\]\.target\.link"):
        SimArm(config.load(), sc)


def test_unknown_scenario_name_lists_the_known_ones():
    with pytest.raises(ConfigError) as e:
        resolve("static-metl")
    assert "static-metal" in str(e.value) and e.value.key == "scenario"


def test_bad_yaml_names_the_file(tmp_path):
    f = tmp_path / "broken.yaml"
    f.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="broken.yaml"):
        load_scenario(str(f))


# ---------------------------------------------------------------------------
# The motion scripts as pure functions


def _obstacle(**kw):
    doc = {"name": "o", "material": "human", "shape": "sphere", "radius": 0.05, **kw}
    return parse_scenario({"name": "x", "obstacles": [doc]}, "x.yaml").obstacles[0]


def test_waypoint_pose_holds_before_and_after_and_interpolates_rpy():
    o = _obstacle(motion="waypoints", waypoints=[
        {"t": 1.0, "pos": [0, 0, 0], "rpy": [0, 0, 0]},
        {"t": 3.0, "pos": [2, 0, 0], "rpy": [0, 0, 1.0]}])
    assert np.allclose(waypoint_pose(o, 0.0)[0], [0, 0, 0])
    pos, rpy = waypoint_pose(o, 2.5)
    assert np.allclose(pos, [1.5, 0, 0]) and rpy[2] == pytest.approx(0.75)
    assert np.allclose(waypoint_pose(o, 9.0)[0], [2, 0, 0])


def test_approach_track_phases():
    o = _obstacle(motion="approach", pos=[1.0, 0.0, 0.0], target={"link": "l"},
                  start_s=0.5, speed_m_s=1.0, stop_distance_m=0.2, hold_s=0.3)
    tr = ApproachTrack(o)
    target = np.zeros(3)
    dt = 0.01
    t = 0.0
    log = []
    while t < 3.0:
        t = round(t + dt, 9)
        gap = float(np.linalg.norm(tr.pos - target)) - 0.05
        log.append((t, tr.update(t, dt, target, gap, touching=False), tr.phase))
    phases = [p for _, _, p in log]
    assert phases[0] == "waiting" and phases[-1] == "done"
    assert [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]] == [
        "waiting", "approaching", "holding", "retreating", "done"]
    k = phases.index("holding")
    # stopped with the gap at the stop distance (within one step)
    assert 0.2 - dt <= np.linalg.norm(log[k][1]) - 0.05 <= 0.2 + dt
    assert np.allclose(log[-1][1], [1.0, 0.0, 0.0])
    touch = ApproachTrack(_obstacle(motion="touch", pos=[1.0, 0, 0], target={"link": "l"}))
    touch.update(0.01, 0.01, target, 0.5, touching=False)
    assert touch.phase == "approaching"
    touch.update(0.02, 0.01, target, 0.5, touching=True)
    assert touch.phase == "holding"  # no hold_s: it stays
    p = touch.pos.copy()
    touch.update(5.0, 0.01, target, 0.5, touching=False)
    assert touch.phase == "holding" and np.array_equal(touch.pos, p)
