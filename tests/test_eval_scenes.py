"""The seeded scene generator: scenes in the documented format and within the UR10's
limits, and each a real test of the open-loop arm (checked here with the tests' own
open-loop run and pybullet's closest points, not the generator's check)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from common import config
from proxgate.eval import scenes
from robot_iface.pybullet_arm import SimArm
from robot_iface.world import OpenLoopPath, parse_scenario, scenario_config


@pytest.fixture(scope="module")
def generated():
    return [scenes.generate(11, i) for i in range(2)]


def test_scenes_are_deterministic_yaml_round_trippable_and_in_range(generated):
    again = scenes.generate(11, 1)
    assert yaml.safe_load(yaml.safe_dump(again)) == generated[1]
    urdf = SimArm(config.load())
    try:
        lo, hi, fk = urdf.q_lower, urdf.q_upper, urdf
        for data in generated:
            sc = parse_scenario(yaml.safe_load(yaml.safe_dump(data)), "gen.yaml")
            cfg = scenario_config(sc)
            assert 1 <= len(sc.obstacles) <= 3
            assert 0.3 <= cfg.trajectory.max_tcp_speed_m_s <= 1.0
            for q in cfg.trajectory.waypoints:
                assert np.all(np.asarray(q) > lo) and np.all(np.asarray(q) < hi)
                fk.reset(q)
                assert 0.15 <= fk.tcp_position()[2] <= 0.9
            assert {o.material for o in sc.obstacles} <= {"human", "metal", "plastic"}
    finally:
        urdf.close()


def test_every_obstacle_starts_clear_and_is_hit_or_comes_within_100_mm(generated):
    for data in generated:
        sc = parse_scenario(data, "gen.yaml")
        cfg = scenario_config(sc)
        tr = cfg.trajectory
        with SimArm(cfg) as fk_arm:
            def fk(q, a=fk_arm):
                a.reset(q)
                return a.tcp_position()
            path = OpenLoopPath(tr.waypoints, tr.max_tcp_speed_m_s, fk, fk_arm.qd_max,
                                tr.dwell_s)
        closest = {o.name: math.inf for o in sc.obstacles}
        entered = {}
        touched = set()
        with SimArm(cfg, sc) as arm:
            for o in sc.obstacles:
                if o.appear_s == 0.0:
                    entered[o.name] = arm.min_gap(o.name)
            while arm.time < path.duration:
                arm.apply_velocity(path.velocity(arm.time))
                t = arm.step_tick()
                for o in sc.obstacles:
                    if t >= o.appear_s:
                        g = arm.min_gap(o.name)
                        entered.setdefault(o.name, g)
                        closest[o.name] = min(closest[o.name], g)
                touched |= {c.obstacle for c in arm.contacts()}
        for o in sc.obstacles:
            assert entered[o.name] >= 0.2 - 0.01, (sc.name, o.name, entered[o.name])
            assert o.name in touched or closest[o.name] <= 0.1, (sc.name, o.name)


def test_speed_bands_cover_the_range():
    assert scenes.speed_band(0.3) == "0.3-0.5"
    assert scenes.speed_band(0.6) == "0.5-0.75"
    assert scenes.speed_band(1.0) == "0.75-1.0"
