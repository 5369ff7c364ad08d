"""Whole-stack simulation: lock-step speed and the real-time controller's tick jitter (issue 4).

    .venv/bin/python benchmarks/bench_sim.py [--scenario static-metal] [--lockstep-s 6]
        [--repeats 3] [--realtime-s 15] [--no-realtime] [--nice N]

- lock-step: ``run_lockstep`` on a 6 s scenario, ``--repeats`` times: simulated seconds
  per wall second (median over the runs), and per CPU second of the process (the real-time
  factor of one core, target 5x: issue 10) beside a bare pybullet step loop on the same
  arm and obstacles (physics alone, the floor no stack can beat); the wall time of each
  control tick (p50,
  p99; every core: physics, sensing, 11 boards' firmware at 1 ms, gateway, controller,
  guard).  Baseline, same run: the pybullet physics and sensing alone (``SimArm``: apply
  the command, 8 x 1 ms substeps, ray-cast truth) per tick, so the ratio says what the
  other cores cost on top.
- real-time: the stack of ``proxgate.sim.realtime`` (router, can-hub, robot, firmware-sim,
  gateway, controller: separate processes) for ``--realtime-s`` seconds: the controller's
  tick jitter (wake-up after the tick's deadline, from the ``loop.jitter_us`` of every
  ``controller/status``) and the command period (gaps between ``cmd/joint_velocity``
  ``t_pub``), p50 and p99, missed deadlines, the CPU each process used.  Baseline, same
  run and same load: a bare 125 Hz loop on absolute deadlines (sleep, nothing else) in
  its own process beside the stack, so the ratio says what is the controller's own and
  what the machine's.

Speed is reported, not asserted.  Prints machine info, medians and p99, and one JSON
object as the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from robot_iface.quiet_import import import_quietly  # noqa: E402

import_quietly("pybullet")

from _machine import cpu_model  # noqa: E402  (benchmarks/ is on sys.path)

from proxgate.sim import realtime  # noqa: E402
from proxgate.sim.lockstep import Hooks, run_lockstep  # noqa: E402
from robot_iface.pybullet_arm import SimArm  # noqa: E402
from robot_iface.world import load_scenario, scenario_config  # noqa: E402

BARE_LOOP = r"""
import json, sys, time
period, n = float(sys.argv[1]), int(sys.argv[2])
t0 = time.monotonic(); late = []
for k in range(1, n + 1):
    d = t0 + k * period
    w = d - time.monotonic()
    if w > 0:
        time.sleep(w)
    late.append(time.monotonic() - d)
print(json.dumps(late))
"""


def machine_info() -> dict:
    cpu = cpu_model()
    return {"python": platform.python_version(), "platform": platform.platform(),
            "cpu": cpu, "cpus": os.cpu_count(), "loadavg": [round(x, 2) for x in
                                                           os.getloadavg()]}


def pct(a: list[float] | np.ndarray, scale: float = 1.0, nd: int = 3) -> dict:
    x = np.asarray(a, dtype=float) * scale
    if x.size == 0:
        return {"n": 0}
    return {"p50": round(float(np.percentile(x, 50)), nd),
            "p99": round(float(np.percentile(x, 99)), nd),
            "max": round(float(x.max()), nd), "n": int(x.size)}


def cpu_seconds(pid: int) -> float | None:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


# ---------------------------------------------------------------------------------------


def bare_pybullet(cfg, scenario, duration: float) -> dict:
    """The floor: the same arm and obstacles, pybullet's physics steps alone (velocity
    motors set once per tick, no sensing, no stack), simulated seconds per CPU second."""
    import pybullet as pb

    arm = SimArm(cfg, scenario)
    n = int(round(duration * cfg.controller.rate_hz))
    try:
        c0, w0 = time.process_time(), time.perf_counter()
        for k in range(n):
            qd = [0.3 if (k // 200) % 2 == 0 else -0.3, 0.0, 0.0, 0.0, 0.0, 0.0]
            pb.setJointMotorControlArray(arm.robot, arm.joints, pb.VELOCITY_CONTROL,
                                         targetVelocities=qd, forces=arm.effort_max.tolist(),
                                         physicsClientId=arm.client)
            for _ in range(arm.substeps):
                pb.stepSimulation(physicsClientId=arm.client)
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    finally:
        arm.close()
    return {"per_core_x_realtime": round(duration / cpu, 1),
            "wall_x_realtime": round(duration / wall, 1)}


def bench_lockstep(cfg, scenario, duration: float, repeats: int) -> dict:
    speeds, ticks_ms, walls, per_core = [], [], [], []
    run_lockstep(cfg, scenario, duration_s=0.2)  # compile and load once: not timed
    for _ in range(repeats):
        last = [time.perf_counter()]

        def on_tick(t, stack, last=last):
            now = time.perf_counter()
            ticks_ms.append((now - last[0]) * 1e3)
            last[0] = now

        t0, c0 = time.perf_counter(), time.process_time()
        result, log = run_lockstep(cfg, scenario, duration_s=duration,
                                   hooks=Hooks(on_tick=on_tick))
        wall = time.perf_counter() - t0
        # CPU seconds of this process: the factor one core gives, whatever the load
        per_core.append(result.sim_time_s / (time.process_time() - c0))
        walls.append(wall)
        speeds.append(result.sim_time_s / result.wall_time_s)
    # the physics and sensing alone, as many ticks
    arm = SimArm(cfg, scenario)
    n = int(round(duration * cfg.controller.rate_hz))
    qd = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    phys_ms, clear_ms = [], []
    try:
        for k in range(n):
            t = time.perf_counter()
            arm.apply_velocity(qd if (k // 200) % 2 == 0 else -qd)
            arm.step_tick()
            arm.truth(k / cfg.controller.rate_hz)
            arm.contacts()
            phys_ms.append((time.perf_counter() - t) * 1e3)
            # the true-clearance query step_tick makes once per tick (timed again alone)
            t = time.perf_counter()
            arm._update_clearance()
            clear_ms.append((time.perf_counter() - t) * 1e3)
    finally:
        arm.close()
    tick = pct(ticks_ms)
    phys = pct(phys_ms)
    clear = pct(clear_ms)
    return {
        "scenario": scenario.name, "sim_s": duration, "repeats": repeats,
        "speed_x_realtime": {"median": round(float(np.median(speeds)), 2),
                             "min": round(min(speeds), 2), "max": round(max(speeds), 2)},
        "per_core_x_realtime": {"median": round(float(np.median(per_core)), 2),
                                "min": round(min(per_core), 2),
                                "max": round(max(per_core), 2)},
        "bare_pybullet": bare_pybullet(cfg, scenario, duration),
        "target_per_core_x_realtime": 5.0,
        "wall_s": [round(w, 3) for w in walls],
        "tick_ms": tick, "physics_tick_ms": phys, "clearance_query_ms": clear,
        "clearance_vs_physics_p50": round(clear["p50"] / phys["p50"], 3)
        if phys["p50"] else None,
        "tick_vs_physics_p50": round(tick["p50"] / phys["p50"], 2) if phys["p50"] else None,
    }


def bench_realtime(cfg, scenario, seconds: float, nice: int | None = None) -> dict:
    period = 1.0 / cfg.controller.rate_hz
    stack = realtime.Stack(cfg, scenario, nice=nice)
    try:
        stack.start()
        cap = stack.capture
        cpu0 = {p.name: cpu_seconds(p.popen.pid) for p in stack.history}
        bare = subprocess.Popen([sys.executable, "-c", BARE_LOOP, str(period),
                                 str(int(seconds / period))], stdout=subprocess.PIPE,
                                text=True)
        t0 = time.time()
        m0 = realtime.cpu_times()
        out, _ = bare.communicate(timeout=seconds + 60)
        t1 = time.time()
        load = realtime.machine_load(m0, realtime.cpu_times())
        cpu1 = {p.name: cpu_seconds(p.popen.pid) for p in stack.history}
        stack.check_alive()
    finally:
        stack.close()
    bare_late_ms = [x * 1e3 for x in json.loads(out)]
    status = [m for _, _, m in cap.items("controller/status")
              if isinstance(m.get("t_pub"), float) and t0 <= m["t_pub"] <= t1]
    cmds = [m["t_pub"] for _, _, m in cap.items("cmd/joint_velocity")
            if isinstance(m.get("t_pub"), float) and t0 <= m["t_pub"] <= t1]
    jitter_ms = [m["loop"]["jitter_us"] / 1e3 for m in status if "loop" in m]
    gaps_ms = np.diff(cmds) * 1e3
    modes = [m["mode"] for m in status]
    loop0 = next(m["loop"] for m in status if "loop" in m)
    loop1 = status[-1]["loop"]
    cpu = {n: round((cpu1[n] - cpu0[n]) / (t1 - t0), 3) for n in cpu0
           if cpu0[n] is not None and cpu1.get(n) is not None}
    jit = pct(jitter_ms)
    base = pct(bare_late_ms)
    return {
        "seconds": round(t1 - t0, 2), "rate_hz": cfg.controller.rate_hz,
        "controller_jitter_ms": jit, "bare_loop_jitter_ms": base,
        "jitter_p99_vs_bare_loop": round(jit["p99"] / base["p99"], 2) if base["p99"] else None,
        "cmd_period_ms": pct(gaps_ms),
        "cmd_period_abs_error_ms": pct(np.abs(gaps_ms - period * 1e3)),
        "missed_deadlines": loop1["missed_deadlines"] - loop0["missed_deadlines"],
        "ticks": loop1["ticks"] - loop0["ticks"],
        "compute_ms": pct([m["loop"]["compute_us"] / 1e3 for m in status if "loop" in m]),
        "run_fraction": round(modes.count("run") / max(1, len(modes)), 3),
        "status_window_jitter_p99_us": loop1.get("jitter_p99_us"),
        "cpu_cores_per_process": cpu,
        "machine_load": load,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="static-metal")
    ap.add_argument("--lockstep-s", type=float, default=6.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--realtime-s", type=float, default=15.0)
    ap.add_argument("--no-realtime", action="store_true")
    ap.add_argument("--nice", type=int, default=None,
                    help="niceness of the stack's processes (negative: root only), as the "
                    "robot PC's real-time drop-ins; default: normal priority")
    args = ap.parse_args()
    info = machine_info()
    print("machine:", json.dumps(info), flush=True)
    scenario = load_scenario(args.scenario)
    cfg = scenario_config(scenario, None, {})

    ls = bench_lockstep(cfg, scenario, args.lockstep_s, args.repeats)
    print(f"lock-step {ls['scenario']}, {ls['sim_s']} s simulated x {ls['repeats']}: "
          f"{ls['speed_x_realtime']['median']}x real time (median; "
          f"{ls['speed_x_realtime']['min']}-{ls['speed_x_realtime']['max']})", flush=True)
    bare = ls["bare_pybullet"]
    print(f"  per core (CPU time): {ls['per_core_x_realtime']['median']}x real time "
          f"(target 5x); bare pybullet step loop, same arm and obstacles: "
          f"{bare['per_core_x_realtime']}x (lock-step / bare = "
          f"{ls['per_core_x_realtime']['median'] / bare['per_core_x_realtime']:.3f})",
          flush=True)
    print(f"  tick wall time   p50 {ls['tick_ms']['p50']} ms  p99 {ls['tick_ms']['p99']} ms",
          flush=True)
    print(f"  physics alone    p50 {ls['physics_tick_ms']['p50']} ms  p99 "
          f"{ls['physics_tick_ms']['p99']} ms  (whole tick / physics = "
          f"{ls['tick_vs_physics_p50']}x)", flush=True)
    print(f"  true-clearance query (once per tick, in the physics tick)  p50 "
          f"{ls['clearance_query_ms']['p50']} ms  p99 {ls['clearance_query_ms']['p99']} ms  "
          f"({ls['clearance_vs_physics_p50']} of the physics tick)", flush=True)
    rt = None
    if not args.no_realtime:
        rt = bench_realtime(cfg, scenario, args.realtime_s, args.nice)
        rt["nice"] = args.nice
        j, b = rt["controller_jitter_ms"], rt["bare_loop_jitter_ms"]
        print(f"real time, whole stack as processes, {rt['seconds']} s at {rt['rate_hz']} Hz"
              f"{'' if args.nice is None else f', nice {args.nice}'}:", flush=True)
        print(f"  controller tick jitter  p50 {j['p50']} ms  p99 {j['p99']} ms  max {j['max']} "
              f"ms ({rt['ticks']} ticks, {rt['missed_deadlines']} missed deadlines)")
        print(f"  bare 125 Hz loop beside it  p50 {b['p50']} ms  p99 {b['p99']} ms "
              f"(controller p99 / bare p99 = {rt['jitter_p99_vs_bare_loop']}x)")
        print(f"  command period  p50 {rt['cmd_period_ms']['p50']} ms  p99 "
              f"{rt['cmd_period_ms']['p99']} ms; |error| p99 "
              f"{rt['cmd_period_abs_error_ms']['p99']} ms; tick compute p50 "
              f"{rt['compute_ms']['p50']} ms p99 {rt['compute_ms']['p99']} ms; "
              f"mode run {rt['run_fraction']:.0%}")
        print("  CPU (cores) per process: " + ", ".join(
            f"{n} {c}" for n, c in rt["cpu_cores_per_process"].items()), flush=True)
        print(f"  machine meanwhile: {rt['machine_load']}", flush=True)
    print(json.dumps({"benchmark": "bench_sim", "machine": info, "lockstep": ls,
                      "realtime": rt}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
