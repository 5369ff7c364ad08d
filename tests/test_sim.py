"""proxgate sim in lock-step: the whole stack on the paper's six scenarios (issue 4)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from proxgate.sim import table
from proxgate.sim.lockstep import run_lockstep
from proxgate.sim.metrics import RunLog, outcome_of, summarise
from robot_iface.world import load_scenario, scenario_config, scenario_names

SCENARIOS = ["static-metal", "dynamic-human", "two-metals-one-link", "two-humans-one-link",
             "two-hands-two-links", "hand-touch"]
FULL = "vac+qp+fuzzy+vlim"


def run(name: str, algorithm: str = FULL, speed: float | None = None, seed: int = 0,
        duration: float | None = None):
    sc = load_scenario(name)
    over: dict = {"controller": {"algorithm": algorithm}}
    if speed is not None:
        over["trajectory"] = {"max_tcp_speed_m_s": speed}
    return run_lockstep(scenario_config(sc, None, over), sc, seed=seed, duration_s=duration)


def test_the_six_scenarios_ship() -> None:
    assert set(SCENARIOS) <= set(scenario_names())


@pytest.mark.parametrize("name", SCENARIOS)
def test_full_method_is_safe_and_completes_in_every_scenario(name: str) -> None:
    r, log = run(name)
    # hand-touch is the paper's intended contact: a touch with the arm slowed down
    assert r.outcome == ("touch" if name == "hand-touch" else "clear"), r.as_json()
    assert r.peak_contact_force_n <= 30.0
    assert r.completion_time_s is not None, r.as_json()
    assert r.min_sensor_distance_mm is not None and r.min_sensor_distance_mm < 200.0  # seen
    lo, hi = r.tank_energy_j
    assert 0.1 - 1e-9 <= lo <= hi <= 2.0 + 1e-9
    assert log.target_distance_m[-1] < 0.01
    if name == "hand-touch":
        # Fig. 15: the arm has nearly stopped when the hand touches it
        assert r.contact_tcp_speed_m_s is not None and r.contact_tcp_speed_m_s < 0.1


def test_same_seed_same_result_other_seed_other_noise() -> None:
    a, la = run("dynamic-human", duration=3.0, seed=7)
    b, lb = run("dynamic-human", duration=3.0, seed=7)
    c, lc = run("dynamic-human", duration=3.0, seed=8)
    strip = lambda r: {k: v for k, v in r.as_json().items() if k != "wall_time_s"}  # noqa: E731
    assert strip(a) == strip(b)
    assert la.tcp_xyz == lb.tcp_xyz and la.min_sensor_distance_mm == lb.min_sensor_distance_mm
    assert la.tcp_xyz != lc.tcp_xyz  # the sensor noise reaches the arm's motion


def _log(forces: list[float], material: str = "human", region: str | None = "hand_fingers",
         dt: float = 0.1, seen: dict | None = None) -> RunLog:
    """A log with one obstacle pressing on the forearm with ``forces`` per tick."""
    n = len(forces)
    return RunLog(
        t=[dt * (k + 1) for k in range(n)], min_sensor_distance_mm=[None] * n,
        target_distance_m=[1.0] * n, tcp_speed_m_s=[0.2] * n, tcp_xyz=[(0, 0, 0)] * n,
        tank_energy_j=[1.0] * n, mode=["run"] * n, peak_force_n=list(forces),
        contacts=[[{"link": "forearm_link", "obstacle": "ob", "material": material,
                    "body_region": region, "normal_force_n": f}] if f > 0 else []
                  for f in forces],
        clearance=[{"ob": (0.01 * (n - k) - 0.02, "forearm_link")} for k in range(n)],
        first_seen=seen or {}, obstacles=["ob"])


def _summary(log: RunLog):
    return summarise(log, scenario="s", algorithm="vac", speed=0.3, seed=0,
                     completion_time_s=None, wall_time_s=1.0)


def test_contacts_are_judged_by_iso_ts_15066_limits_of_their_body_region() -> None:
    # ISO/TS 15066 Annex A, hands and fingers: 140 N quasi-static, 280 N transient
    assert _summary(_log([0, 250.0, 250.0, 0])).outcome == "touch"  # 0.2 s: transient
    assert _summary(_log([0, 290.0, 0])).outcome == "collision"
    held = [0] + [150.0] * 8 + [0]  # 0.8 s at 150 N: quasi-static beyond 0.5 s
    r = _summary(_log(held))
    assert r.outcome == "collision"
    (e,) = r.contacts
    assert e.phase == "quasi-static" and e.limit_n == 140.0 and e.body_region == "hand_fingers"
    assert _summary(_log([0] + [130.0] * 8 + [0])).outcome == "touch"
    # chest: 140 N / 280 N too; abdomen 110 N quasi-static
    assert _summary(_log([0] + [120.0] * 8 + [0], region="abdomen")).outcome == "collision"
    # the face permits no transient contact: judged by its 65 N at once
    assert _summary(_log([0, 80.0, 0], region="face")).outcome == "collision"
    # metal: any contact above 10 N is a collision
    assert _summary(_log([0, 9.0, 0], "metal", None)).outcome == "touch"
    assert _summary(_log([0, 11.0, 0], "metal", None)).outcome == "collision"
    assert _summary(_log([0.0, 0.0])).outcome == "clear"
    assert outcome_of(30.5, True, 30.0) == "collision" and outcome_of(0.0, False) == "clear"


@pytest.mark.parametrize(("arm", "obstacle", "by"), [
    (0.25, 0.0, "arm"),        # the arm drives into a static obstacle
    (0.005, 0.3, "obstacle"),  # a hand comes into an arm standing still
    (0.1, 0.3, "obstacle"),    # both close, the obstacle more
    (0.3, 0.1, "arm"),
    (0.008, 0.0, "obstacle"),  # below 10 mm/s the arm did not drive into it
])
def test_who_closed_the_gap_is_the_larger_closing_speed_at_the_onset(
        arm: float, obstacle: float, by: str) -> None:
    log = _log([0, 50.0, 80.0, 0], "metal", None)
    log.contacts[1][0].update(arm_closing_m_s=arm, obstacle_closing_m_s=obstacle)
    log.contacts[2][0].update(arm_closing_m_s=0.0, obstacle_closing_m_s=0.0)  # not onset
    (c,) = _summary(log).as_json()["contacts"]
    assert (c["arm_closing_m_s"], c["obstacle_closing_m_s"]) == (arm, obstacle)
    assert c["closed_by"] == by


def test_result_has_true_clearance_first_detection_and_lead_time() -> None:
    r = _summary(_log([0, 0, 0, 50.0, 0], seen={"ob": (0.1, 6)}))
    js = r.as_json()
    assert js["version"] == 2 and "min_distance_mm" not in js
    assert js["min_clearance_mm"] == -10.0 and js["min_clearance_link"] == "forearm_link"
    assert js["clearance"]["ob"] == {"min_clearance_mm": -10.0, "link": "forearm_link",
                                     "t_s": 0.5}
    assert js["first_seen"]["ob"] == {"t_s": 0.1, "board": 6}
    (c,) = js["contacts"]
    assert c["t_start_s"] == 0.4 and c["lead_time_s"] == 0.3 and c["seen_in_time"]
    never = _summary(_log([0, 50.0, 0])).as_json()
    assert never["contacts"][0]["lead_time_s"] == "never seen"
    assert never["first_seen"] == {"ob": None}


def test_table_has_every_cell_beside_the_paper() -> None:
    results = table.run_table(lambda v, a: run("static-metal", a, v)[0])
    text = table.format_table(results)
    for (v, a), r in results.items():
        assert r.algorithm == a and r.speed_m_s == v
        assert table.PAPER[(v, a)] in text
        assert table.cell(r) in text
    # the paper's pattern where the simulation reproduces it (docs/scenarios.md, "Table
    # II"): plain VAC collides at both speeds, the QP with fuzzy damping is clear at both
    for v in table.SPEEDS:
        assert results[(v, "vac")].outcome == "collision"
        assert results[(v, "vac+qp+fuzzy")].outcome == "clear"
        assert results[(v, "vac+qp")].outcome in ("clear", "touch")
    assert results[(1.0, "vac+fuzzy")].outcome == "collision"
    js = table.table_json(results)
    assert len(js["table"]) == 8


def test_cli_json_and_plots(tmp_path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "proxgate.cli", "sim", "--scenario", "hand-touch",
         "--duration", "1.5", "--json", "--plot", str(tmp_path)],
        capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 1  # one JSON object, nothing else on stdout
    j = json.loads(lines[0])
    for k in ("outcome", "min_sensor_distance_mm", "min_clearance_mm", "clearance",
              "first_seen", "contacts", "completion_time_s", "peak_contact_force_n",
              "contact_tcp_speed_m_s", "tank_energy_j"):
        assert k in j
    assert j["sim_time_s"] == pytest.approx(1.5, abs=0.01)
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert len(pngs) == 3 and all(p.startswith("hand-touch_") for p in pngs)
    assert all((tmp_path / p).stat().st_size > 5000 for p in pngs)


def test_cli_rejects_unknown_scenario() -> None:
    out = subprocess.run([sys.executable, "-m", "proxgate.cli", "sim", "--scenario", "nope"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "scenario" in out.stderr and "static-metal" in out.stderr


def test_the_arm_starts_the_task_at_once() -> None:
    """The sensors are warmed up before the task clock starts (the boards boot and the
    gateway learns their baselines first), and a start pose on the first waypoint adds no
    dwell: the controller runs from the first tick and the TCP is under way within 0.1 s
    (it once stood still for the first 0.78 s of every run)."""
    r, log = run("static-metal", duration=0.3)
    assert log.mode[0] == "run"
    k = next(i for i, v in enumerate(log.tcp_speed_m_s) if v > 0.01)
    assert log.t[k] <= 0.1, log.t[k]
