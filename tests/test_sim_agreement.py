"""Real time agrees with lock-step on every shipped scenario (issue 17), with either
firmware in the firmware-sim process (issue 14: the C firmware on the can-hub gives the
same outcome as the Python one): the same outcome class and the same encounter, the
minimum sensor distance within ``TOLERANCE_MM``.

Lock-step is deterministic; a real-time run differs from it by the wall clock's jitter
(when each process's tick falls, which noise sample each board draws), so its figures
differ a little. ``TOLERANCE_MM`` is what that jitter may move the minimum distance by
(docs/realtime.md), not a margin found by trying: a scripted obstacle keyed to the wrong
clock missed the arm altogether (no reading at all), a controlled stop left it tens of mm
farther.

A controlled stop changes the run (the arm stops and resumes on a new plan; one stop at
6.92 s moves static-metal's closest approach from 53 to 78 mm, in lock-step as in real
time). So each controlled stop of the real-time run is reported with its reason, and is
explained by replaying it: the real-time run is compared with a lock-step run that stops
at the same instants (``lockstep.replay_stops``). Without stops that is the plain
lock-step run.
"""

from __future__ import annotations

import shutil
import sys

import pytest

from proxgate.sim import realtime
from proxgate.sim.lockstep import replay_stops, run_lockstep
from robot_iface.world import load_scenario, scenario_config, scenario_names

TOLERANCE_MM = 25.0
NICE = -10  # with SCHED_FIFO loop threads, as the robot PC's real-time drop-ins
# (scripts/install-robot-pc --realtime; docs/realtime.md, "Real time against lock-step")
_LOCK: dict[str, object] = {}  # lock-step is deterministic: one run per scenario


@pytest.mark.parametrize("firmware", ["python", "c"])
@pytest.mark.parametrize("name", scenario_names())
def test_realtime_run_agrees_with_lock_step(name: str, firmware: str) -> None:
    scenario = load_scenario(name)
    cfg = scenario_config(scenario)
    if name not in _LOCK:
        _LOCK[name] = run_lockstep(cfg, scenario, seed=0)[0]
    lock = _LOCK[name]
    run = realtime.realtime_run(cfg, scenario, seed=0, nice=NICE, keep=True,
                                firmware_args=["--impl", firmware], rt_priority=True)
    try:
        fw_log = (run.stack.workdir / "firmware-sim.log").read_text(errors="replace")
    finally:
        shutil.rmtree(run.stack.workdir, ignore_errors=True)
    # the run had the firmware it was meant to have
    assert ("(C firmware)" in fw_log and "impl=c" in fw_log) == (firmware == "c"), fw_log
    rt = run.result
    stops = "; ".join(f"{t:.2f} s {why}" for t, why in rt.stop_reasons) or "none"
    if rt.stop_reasons:  # the same stops in lock-step
        ref = run_lockstep(cfg, scenario, seed=0,
                           hooks=replay_stops(cfg, [t for t, _ in rt.stop_reasons]))[0]
    else:
        ref = lock
    where = (f"{name} ({firmware} firmware): lock-step {lock.outcome} "
             f"{lock.min_sensor_distance_mm} mm, with the real-time stops {ref.outcome} "
             f"{ref.min_sensor_distance_mm} mm; real time {rt.outcome} "
             f"{rt.min_sensor_distance_mm} mm; real-time controlled stops: {stops}; "
             f"machine {run.load}")
    print(where, file=sys.stderr)
    assert all(why for _, why in rt.stop_reasons), where  # every stop says why
    # true geometry, lock-step only (docs/realtime.md). A lock-step run (the plain one, or
    # the one with the real-time stops) that passed closer than the jitter's reach is a
    # near miss: whether real time passes or grazes is then the noise's, and so is whether
    # the replayed stops turn it into a graze (two-metals-one-link: 21.6 mm at wrist_2,
    # which no board covers; 2.3 to 21.6 mm over seeds 0-6 in lock-step alone)
    near = [r.min_clearance for r in (lock, ref)
            if r.outcome == "clear" and r.min_clearance is not None
            and r.min_clearance.min_m is not None
            and 1000.0 * r.min_clearance.min_m < TOLERANCE_MM]
    lock = ref
    if near:
        mc = min(near, key=lambda c: c.min_m)
        print(f"{name}: lock-step near miss ({1000.0 * mc.min_m:.1f} mm true clearance "
              f"at {mc.link}): real time {rt.outcome}, with the real-time stops "
              f"{ref.outcome}", file=sys.stderr)
    else:
        assert rt.outcome == lock.outcome, where
    assert (rt.min_sensor_distance_mm is None) == (lock.min_sensor_distance_mm is None), where
    if lock.min_sensor_distance_mm is not None:
        assert abs(rt.min_sensor_distance_mm - lock.min_sensor_distance_mm) <= TOLERANCE_MM, where


def test_replayed_stops_stop_the_lock_step_run_there() -> None:
    """``replay_stops``: one controlled stop per replayed instant, at the next tick after
    the joint state's age passes its limit, for the reason the input fail-safe gives."""
    scenario = load_scenario("static-metal")
    cfg = scenario_config(scenario)
    dt = 1.0 / cfg.controller.rate_hz
    limit = cfg.controller.joint_state_max_age_ticks * dt
    res, _ = run_lockstep(cfg, scenario, seed=0, duration_s=8.0,
                          hooks=replay_stops(cfg, [3.0, 6.92]))
    assert [why.split(" (")[0] for _, why in res.stop_reasons] == ["joint state stale"] * 2
    for (t, _), t0 in zip(res.stop_reasons, [3.0, 6.92], strict=True):
        assert t0 + limit - 1e-6 <= t <= t0 + limit + dt + 1e-6, res.stop_reasons
