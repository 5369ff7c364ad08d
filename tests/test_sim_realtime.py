"""``proxgate sim --realtime``: the whole stack as separate processes over the can-hub.

One real-time run (4 s of static-metal, through the ``proxgate sim`` command's own code
path) shared by the module: the processes start and stop cleanly, the controller runs,
the arm follows the reference toward the goal as the lock-step run does, every board's
proximity reaches the subscribers at 100 Hz without gaps, and the metrics are sane.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
from collections import defaultdict
from contextlib import redirect_stdout

import numpy as np
import pytest

from proxgate.cli import build_parser
from proxgate.sim import cli as sim_cli
from proxgate.sim import realtime

DURATION_S = 4.0
# priority over the rest of a shared machine, as on the robot PC (docs/realtime.md)
NICE = -10


@pytest.fixture(scope="module")
def rt():
    """(exit code, printed JSON, RealtimeRun) of ``proxgate sim --realtime --duration 4
    --json`` run in this process, with the run kept for inspection."""
    runs: list[realtime.RealtimeRun] = []

    def keep(cfg, scenario, seed=0, duration_s=None, gui=False, touch_force_n=30.0,
             router=None, firmware="python", rt_priority=False):
        run = realtime.realtime_run(cfg, scenario, seed=seed, duration_s=duration_s, gui=gui,
                                    touch_force_n=touch_force_n, nice=NICE, router=router,
                                    firmware_args=["--impl", firmware],
                                    rt_priority=rt_priority)
        runs.append(run)
        return run.result, run.log

    mp = pytest.MonkeyPatch()
    mp.setattr(realtime, "run_realtime", keep)
    try:
        args = build_parser("sim").parse_args(
            ["sim", "--realtime", "--scenario", "static-metal", "--duration", str(DURATION_S),
             "--json"])
        out = io.StringIO()
        with redirect_stdout(out):
            rc = sim_cli.run(args)
    finally:
        mp.undo()
    return rc, json.loads(out.getvalue().strip().splitlines()[-1]), runs[0]


def window(run, kind):
    """Captured items of ``kind`` whose publication falls in the run's window."""
    return [(t, k, m) for t, k, m in run.capture.items(kind)
            if isinstance(m.get("t_pub"), float) and run.t0 <= m["t_pub"] <= run.t_end]


def test_every_process_ran_as_its_own_process_and_stopped_cleanly(rt) -> None:
    rc, _, run = rt
    assert rc == 0
    stack = run.stack
    names = [p.name for p in stack.history]
    assert names == ["router", "can-hub", "robot", "firmware-sim", "gateway", "controller"]
    pids = {p.popen.pid for p in stack.history}
    assert len(pids) == 6
    for p in stack.history:
        assert p.popen.returncode == 0, (p.name, p.popen.returncode)
    assert stack.cfg.can.interface == "hub"
    # the one config every process loaded carries the scenario's trajectory
    traj = stack.scenario.config["trajectory"]
    assert stack.cfg.trajectory.waypoints == tuple(tuple(map(float, w))
                                                   for w in traj["waypoints"])
    assert stack.cfg.trajectory.max_tcp_speed_m_s == traj["max_tcp_speed_m_s"]
    assert not stack.workdir.exists()  # a clean run leaves nothing behind


def test_the_controller_runs_and_the_arm_moves_toward_the_goal_as_in_lock_step(rt) -> None:
    _, _, run = rt
    log = run.log
    modes = log.mode
    # On a loaded machine the controller stops whenever a joint state or a proximity is
    # older than its limit (2 ticks, 3 sensor periods): the fail-safe, so the share of
    # run varies with the load; every stop must be for such a reason.
    assert modes.count("run") >= 0.2 * len(modes), \
        f"run in {modes.count('run')}/{len(modes)} ticks ({run.load})"
    reasons = {m["reason"] for _, _, m in window(run, "cmd/joint_velocity")
               if m["mode"] != "run"}
    for r in reasons:
        for part in r.split("; "):
            assert part in ("starting", "no joint state", "shutdown") or re.fullmatch(
                r"joint state stale \(.*\)|board \d+ (proximity stale \(.*\)|no proximity|"
                r"stale|unknown)", part), part
    from proxgate.sim.lockstep import run_lockstep

    _, ref = run_lockstep(run.stack.cfg, run.stack.scenario, duration_s=DURATION_S)
    # same start pose, and the TCP passes where the lock-step TCP passed
    assert np.allclose(log.tcp_xyz[0], ref.tcp_xyz[0], atol=0.01)
    path_ref = np.array(ref.tcp_xyz)
    nearest = [int(np.argmin(np.linalg.norm(path_ref - np.array(p), axis=1)))
               for p in log.tcp_xyz]
    worst = max(float(np.linalg.norm(path_ref[j] - np.array(p)))
                for j, p in zip(nearest, log.tcp_xyz, strict=True))
    assert worst < 0.05, f"the real-time TCP strays {worst:.3f} m from the lock-step path"
    # and gets along it: at least half as far as lock-step gets in the time the real-time
    # controller was running (each fail-safe stop costs a deceleration and a new start)
    run_ticks = modes.count("run")
    assert nearest[-1] >= 0.5 * min(run_ticks, len(ref.t) - 1), (nearest[-1], run_ticks)
    if run_ticks >= 0.9 * len(modes):
        progress_ref = ref.target_distance_m[0] - ref.target_distance_m[-1]
        progress = log.target_distance_m[0] - log.target_distance_m[-1]
        assert progress >= 0.5 * progress_ref, (progress, progress_ref)


def test_boards_are_fresh_at_100_hz_with_no_frame_lost(rt) -> None:
    _, _, run = rt
    # frames received at the gateway between the controller's start and 0.5 s before the
    # end (what was received then was published by the end, even behind a backlog)
    t_from, t_to = run.t0, run.t_end - 0.5
    span = t_to - t_from
    per: dict[int, list[dict]] = defaultdict(list)
    for _, _, m in run.capture.items("proximity"):
        if t_from <= m["t_rx"] <= t_to:
            per[m["board"]].append(m)
    assert sorted(per) == list(run.stack.cfg.board_ids)
    for b, msgs in per.items():
        rate = len(msgs) / span
        assert 90 <= rate <= 110, f"board {b}: {rate:.1f} Hz ({run.load})"
        counters = [m["counter"] for m in msgs]
        gaps = sum(((c1 - c0) % 15) - 1 for c0, c1 in zip(counters, counters[1:],
                                                          strict=False))
        assert gaps == 0, f"board {b}: {gaps} frames missing"
        assert all(m["health"] == "ok" for m in msgs)
        # t_rx is the gateway socket's receive time: before the publication, close to it
        lat = [m["t_pub"] - m["t_rx"] for m in msgs]
        assert min(lat) >= 0 and float(np.median(lat)) < 0.005
    # what the controller saw: every board fresh whenever it ran
    stat = [m for _, _, m in window(run, "controller/status")]
    running = [m for m in stat if m["mode"] == "run"]
    assert running
    assert all(m["boards_bad"] == [] for m in running)
    limit = run.stack.cfg.sensors.stale_periods / run.stack.cfg.sensors.rate_hz
    for m in running:
        age = m["proximity_age_s"]
        assert age is not None and age <= limit + 1e-6, {
            k: m.get(k) for k in ("tick", "mode", "reason", "proximity_age_s", "boards_bad",
                                  "joint_state_age_s")}
    assert stat[-1]["malformed"] == {} and stat[-1]["dropped"] == {}


def test_metrics_are_sane(rt) -> None:
    _, out, run = rt
    cfg = run.stack.cfg
    log = run.log
    assert out["scenario"] == "static-metal" and out["algorithm"] == cfg.controller.algorithm
    assert out["speed_m_s"] == 0.3 and out["seed"] == 0
    assert out == json.loads(json.dumps(run.result.as_json()))
    # one row per state/joints tick (125 Hz; a robot that falls behind skips ticks)
    assert abs(out["sim_time_s"] - DURATION_S) < 0.05
    states = [m for _, _, m in run.capture.items("state/joints")
              if 0.0 <= m["t_meas"] - run.t0 <= DURATION_S + 1e-9]
    assert len(log.t) == len(states)
    assert 0.5 * DURATION_S * 125 <= len(log.t) <= DURATION_S * 125 + 2, \
        f"{len(log.t)} robot ticks in {DURATION_S} s ({run.load})"
    assert all(b > a for a, b in zip(log.t, log.t[1:], strict=False))
    n = len(log.t)
    for f in ("min_sensor_distance_mm", "target_distance_m", "tcp_speed_m_s", "tcp_xyz",
              "mode",
              "peak_force_n", "contacts", "clearance"):
        assert len(getattr(log, f)) == n, f
    # the true clearance (world/clearance) on nearly every tick, of the scenario's box:
    # geometry, so never more than a board's reading of it (a board sits on the arm's
    # surface); 5 mm: truth comes at 100 Hz, clearance at 125 Hz, the arm moves meanwhile
    assert sum(1 for row in log.clearance if row) >= 0.9 * n
    assert out["min_clearance_obstacle"] == "box" and out["min_clearance_link"]
    assert 0.0 < out["min_clearance_mm"] < 500.0, out
    if out["min_sensor_distance_mm"] is not None:
        assert out["min_clearance_mm"] <= out["min_sensor_distance_mm"] + 5.0, out
    # the box is never touched; what the sensors' truth saw is the summary's minimum
    assert out["outcome"] == "clear" and out["peak_contact_force_n"] == 0.0
    seen = [d for d in log.min_sensor_distance_mm if d is not None]
    assert all(0.0 <= d <= cfg.sensors.max_range_mm for d in seen)
    assert out["min_sensor_distance_mm"] == (round(min(seen), 1) if seen else None)
    lo, hi = out["tank_energy_j"]
    assert cfg.controller.tank_min_j - 1e-9 <= lo <= hi <= cfg.controller.tank_max_j + 1e-9
    assert max(log.tcp_speed_m_s) < 1.5 * cfg.trajectory.max_tcp_speed_m_s
    assert all(math.isfinite(v) for v in log.target_distance_m)
    assert out["completion_time_s"] is None  # 4 s is not enough for the whole sweep
    assert run.malformed == {}


def test_the_run_config_is_the_merged_config_validated(tmp_path) -> None:
    """What every process of a run loads: base config + scenario + command line, checked."""
    import yaml

    from common.config import ConfigError
    from robot_iface.world import load_scenario, scenario_config

    sc = load_scenario("static-metal")
    cfg = scenario_config(sc, None, {"trajectory": {"max_tcp_speed_m_s": 1.0},
                                     "controller": {"algorithm": "vac+fuzzy"}})
    out = realtime.write_config(cfg, tmp_path / "run.yaml",
                                {"zenoh": {"router": "tcp/127.0.0.1:1234"}})
    assert out.trajectory == cfg.trajectory and out.trajectory.max_tcp_speed_m_s == 1.0
    assert out.controller.algorithm == "vac+fuzzy" and out.controller == cfg.controller
    assert out.zenoh.router == "tcp/127.0.0.1:1234" and out.path == str(tmp_path / "run.yaml")
    assert [b.id for b in out.boards] == [b.id for b in cfg.boards]
    assert np.allclose([b.normal for b in out.boards], [b.normal for b in cfg.boards])
    with pytest.raises(ConfigError, match=r"bad\.yaml: controller\.rate_hz"):
        realtime.write_config(cfg, tmp_path / "bad.yaml", {"controller": {"rate_hz": 5000}})
    # the robot's copy of the scenario: the same obstacles, no config of its own
    path = realtime.scenario_file(sc, tmp_path / "scenario.yaml")
    data = yaml.safe_load(path.read_text())
    assert "config" not in data and data["obstacles"] == yaml.safe_load(
        open(sc.path).read())["obstacles"]


def test_on_socketcan_the_processes_use_vcan0_and_no_hub(tmp_path) -> None:
    """The layout a host with vcan gets (``--can socketcan:vcan0``); not started here (no
    CAN in this kernel; the SocketCAN path itself is covered by the vcan HIL tests)."""
    from common.config import load

    stack = realtime.Stack(load(None, {"can": {"interface": "socketcan", "channel": "vcan0"}}),
                           None, can="socketcan", workdir=tmp_path)
    try:
        assert stack.can_kind == "socketcan" and stack.hub_dir is None
        assert (stack.cfg.can.interface, stack.cfg.can.channel) == ("socketcan", "vcan0")
        # not pointed at a hub of its own
        assert stack.env.get("PROXGATE_CANHUB_DIR") == os.environ.get("PROXGATE_CANHUB_DIR")
        for name in ("firmware-sim", "gateway"):
            argv = stack.argv(name)
            assert argv[argv.index("--can") + 1] == "socketcan:vcan0"
        assert "--scenario" not in stack.argv("robot")
    finally:
        stack.close()
    # without vcan0 on the host, a socketcan config falls back to a private hub channel
    msgs = io.StringIO()
    fallback = realtime.Stack(load(None, {"can": {"interface": "socketcan",
                                                  "channel": "nosuchcan0"}}),
                              None, workdir=tmp_path / "fb", log=msgs)
    try:
        assert fallback.can_kind == "hub" and fallback.cfg.can.interface == "hub"
        assert "no SocketCAN interface nosuchcan0" in msgs.getvalue()
        assert fallback.env["PROXGATE_CANHUB_DIR"] == str(tmp_path / "fb" / "hubs")
    finally:
        fallback.close()
