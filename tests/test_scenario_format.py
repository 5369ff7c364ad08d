"""Scenario format additions of issue 10: free ``tags``, a floor/table ``plane``,
obstacles that appear at ``appear_s``, and ``after_completion_s``; checked against
geometry (a board's reading of a plane is its height above it) and the run's clock."""

from __future__ import annotations

import pytest

from common import config
from common.config import ConfigError
from robot_iface.pybullet_arm import SimArm
from robot_iface.world import PARKED, parse_scenario

END_CAP = 10  # index of board 11 (end cap) in the default config; faces down at rest


def test_tags_are_free_metadata_and_errors_name_file_and_key():
    sc = parse_scenario({"name": "x", "tags": {"seed": 3, "motion": ["static"], "a": {"b": 1}}},
                        "x.yaml")
    assert sc.tags == {"seed": 3, "motion": ["static"], "a": {"b": 1}}
    with pytest.raises(ConfigError, match=r"^x.yaml: tags: expected a mapping"):
        parse_scenario({"name": "x", "tags": [1, 2]}, "x.yaml")
    with pytest.raises(ConfigError, match=r"^x.yaml: obstacles\[0\].appear_s: expected a "
                       r"number >= 0"):
        parse_scenario({"name": "x", "obstacles": [
            {"name": "s", "material": "metal", "shape": "sphere", "radius": 0.05,
             "pos": [1, 0, 0], "appear_s": -1}]}, "x.yaml")
    with pytest.raises(ConfigError, match=r"^x.yaml: after_completion_s: expected a finite number"):
        parse_scenario({"name": "x", "after_completion_s": "long"}, "x.yaml")
    with pytest.raises(ConfigError, match=r"^x.yaml: plane.material: expected one of"):
        parse_scenario({"name": "x", "plane": {"z": -0.01, "material": "wood"}}, "x.yaml")


def test_a_plane_under_the_base_must_be_below_it():
    with pytest.raises(ConfigError, match=r"plane.z: expected a height <= -0.005"):
        parse_scenario({"name": "x", "plane": {"z": 0.0}}, "x.yaml")
    floor = parse_scenario({"name": "x", "plane": {"z": -0.005}}, "x.yaml").obstacle("plane")
    assert floor.shape == "box" and floor.material == "plastic"
    assert floor.pos[2] + floor.size[2] / 2 == pytest.approx(-0.005)  # top face at z
    with SimArm(config.load(), parse_scenario({"name": "x", "plane": {"z": -0.005}},
                                              "x.yaml")) as arm:
        for _ in range(25):
            arm.step_tick()
        assert arm.contacts() == []  # the floor does not hold the base in contact
        assert arm.min_gap("plane") == pytest.approx(0.004, abs=0.002)  # mesh 1 mm below 0


def test_a_table_is_seen_at_the_boards_height_above_it():
    cfg = config.load()
    with SimArm(cfg) as arm:
        pos, nrm = arm.sensor_poses()
    x, y, zb = pos[END_CAP]
    assert nrm[END_CAP][2] == pytest.approx(-1.0, abs=1e-6)  # facing straight down
    top = zb - 0.12
    sc = parse_scenario({"name": "x", "plane": {"name": "table", "z": float(top),
                                                "size": [0.3, 0.3],
                                                "center": [float(x), float(y)],
                                                "material": "metal"}}, "x.yaml")
    with SimArm(cfg, sc) as arm:
        d, mat = arm.sense()[END_CAP]
    assert mat == "metal"
    assert d == pytest.approx(0.12, abs=1e-3)


def test_an_obstacle_is_absent_until_it_appears():
    cfg = config.load()
    with SimArm(cfg) as arm:
        pos, nrm = arm.sensor_poses()
    centre = pos[END_CAP] + nrm[END_CAP] * (0.08 + 0.03)  # surface 80 mm below the board
    # timing absolute: the scene's clock runs from the first tick (with the default,
    # task, it would start at the first velocity command, which this test never sends)
    sc = parse_scenario({"name": "x", "timing": "absolute", "obstacles": [
        {"name": "s", "material": "metal", "shape": "sphere", "radius": 0.03,
         "pos": [float(v) for v in centre], "appear_s": 0.1}]}, "x.yaml")
    with SimArm(cfg, sc) as arm:
        assert arm.sense()[END_CAP] == (None, "none")
        assert tuple(arm.obstacle_poses()["s"][0]) == pytest.approx(PARKED)
        while arm.time < 0.096:
            arm.step_tick()
            assert arm.sense()[END_CAP] == (None, "none")
        arm.step_tick()  # the tick that crosses 0.1 s
        d, mat = arm.sense()[END_CAP]
    assert mat == "metal" and d == pytest.approx(0.08, abs=2e-3)


def test_the_run_goes_on_after_completion_for_the_given_time():
    from proxgate.sim.lockstep import run_lockstep
    from robot_iface.world import scenario_config

    sc = parse_scenario({
        "name": "short", "duration_s": 8, "after_completion_s": 1.2,
        "config": {"trajectory": {"waypoints": [[0.0, -1.9, 1.9, -1.571, -1.571, 0.0],
                                                [0.2, -1.9, 1.9, -1.571, -1.571, 0.0]]}}},
        "short.yaml")
    r, _ = run_lockstep(scenario_config(sc), sc)
    assert r.completion_time_s is not None
    assert r.sim_time_s - r.completion_time_s == pytest.approx(1.2, abs=0.009)
