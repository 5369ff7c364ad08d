"""Real time agrees with lock-step on every shipped scenario (issue 17): the same outcome
class and the same encounter, the minimum sensor distance within ``TOLERANCE_MM``.

Lock-step is deterministic; a real-time run differs from it by the wall clock's jitter
(when each process's tick falls, which noise sample each board draws), so its figures
differ a little. ``TOLERANCE_MM`` is what that jitter may move the minimum distance by
(docs/realtime.md), not a margin found by trying: a scripted obstacle keyed to the wrong
clock missed the arm altogether (no reading at all), a controlled stop left it tens of mm
farther. Each controlled stop of the real-time run is reported with its reason.
"""

from __future__ import annotations

import pytest

from proxgate.sim import realtime
from proxgate.sim.lockstep import run_lockstep
from robot_iface.world import load_scenario, scenario_config, scenario_names

TOLERANCE_MM = 25.0
NICE = -10  # as the robot PC's real-time drop-ins (docs/realtime.md)


@pytest.mark.parametrize("name", scenario_names())
def test_realtime_run_agrees_with_lock_step(name: str) -> None:
    scenario = load_scenario(name)
    cfg = scenario_config(scenario)
    lock, _ = run_lockstep(cfg, scenario, seed=0)
    run = realtime.realtime_run(cfg, scenario, seed=0, nice=NICE)
    rt = run.result
    stops = "; ".join(f"{t:.2f} s {why}" for t, why in rt.stop_reasons) or "none"
    where = (f"{name}: lock-step {lock.outcome} {lock.min_sensor_distance_mm} mm, real time "
             f"{rt.outcome} {rt.min_sensor_distance_mm} mm; real-time controlled stops: {stops}; "
             f"machine {run.load}")
    assert rt.outcome == lock.outcome, where
    assert (rt.min_sensor_distance_mm is None) == (lock.min_sensor_distance_mm is None), where
    if lock.min_sensor_distance_mm is not None:
        assert abs(rt.min_sensor_distance_mm - lock.min_sensor_distance_mm) <= TOLERANCE_MM, where
