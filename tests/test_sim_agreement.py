"""Real time agrees with lock-step on every shipped scenario (issue 17), with either
firmware in the firmware-sim process (issue 14: the C firmware on the can-hub gives the
same outcome as the Python one): the same outcome class and the same encounter, the
minimum sensor distance and the true clearance (geometry: the robot's ``world/clearance``)
within ``TOLERANCE_MM``.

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
             f"{lock.min_sensor_distance_mm} mm, true {_mm(lock)}; with the real-time stops "
             f"{ref.outcome} {ref.min_sensor_distance_mm} mm, true {_mm(ref)}; real time "
             f"{rt.outcome} {rt.min_sensor_distance_mm} mm, true {_mm(rt)}; real-time "
             f"controlled stops: {stops}; machine {run.load}")
    print(where, file=sys.stderr)
    assert all(why for _, why in rt.stop_reasons), where  # every stop says why
    # A lock-step run (the plain one, or the one with the real-time stops) that passed
    # closer than the jitter's reach is a near miss: whether real time passes or grazes is
    # then the noise's, and so is whether the replayed stops turn it into a graze
    # (two-metals-one-link: 21.6 mm at wrist_2, which no board covers; 2.3 to 21.6 mm over
    # seeds 0-6 in lock-step alone). The true clearances must agree all the same.
    near = [r for r in (lock, ref) if r.outcome == "clear"
            and _gap(r) is not None and 1000.0 * _gap(r) < TOLERANCE_MM]
    refs = [ref, lock] if near else [ref]
    if near:
        print(f"{name}: lock-step near miss ({_mm(near[0])} true clearance): real time "
              f"{rt.outcome}, with the real-time stops {ref.outcome}", file=sys.stderr)
    else:
        assert rt.outcome == ref.outcome, where
    # the encounter: the true clearance (geometry, docs/topics.md world/clearance) and the
    # boards' closest reading
    assert _gap(rt) is not None and _gap(ref) is not None, where
    assert any(abs(_gap(rt) - _gap(r)) * 1000.0 <= TOLERANCE_MM for r in refs), where
    assert (rt.min_sensor_distance_mm is None) == (ref.min_sensor_distance_mm is None), where
    if ref.min_sensor_distance_mm is not None:
        assert abs(rt.min_sensor_distance_mm - ref.min_sensor_distance_mm) <= TOLERANCE_MM, where


def _gap(r) -> float | None:
    """The run's smallest true clearance [m], 0 in contact (a depth is the contact
    model's, not a clearance); None when no obstacle came within the 0.5 m cutoff."""
    mc = r.min_clearance
    return None if mc is None or mc.min_m is None else max(0.0, mc.min_m)


def _mm(r) -> str:
    g = _gap(r)
    return "none" if g is None else f"{1000.0 * g:.1f} mm at {r.min_clearance.link}"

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
