"""Speed of the pybullet robot world and of the command guard.

    .venv/bin/python benchmarks/bench_robot.py [--quick]

Per-call times in microseconds, medians and p99 over single calls (after a warm-up).
Measured: ``SimArm.step_tick`` (8 physics steps of 1 ms, scripted obstacles, contact
collection) with no obstacles and in the static-metal and two-humans-one-link scenarios;
``sense`` (11 boards x 37 rays in two rayTestBatch calls); ``joint_state``; the command guard's
``accept`` of a raw message plus ``output``; building a ``SimArm``.  The baseline, measured
in the same run, is 8 bare ``pybullet.stepSimulation`` calls on the same arm: the ratio is
what the world adds on top of the physics.  The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import pybullet as pb
from _machine import cpu_model  # noqa: E402  (benchmarks/ is on sys.path)

from common import config, topics
from robot_iface.command_guard import CommandGuard
from robot_iface.pybullet_arm import SimArm
from robot_iface.world import load_scenario, scenario_config


def stats(samples_s: list[float]) -> dict[str, float]:
    us = sorted(x * 1e6 for x in samples_s)
    return {"median_us": round(statistics.median(us), 2),
            "p99_us": round(us[min(len(us) - 1, int(len(us) * 0.99))], 2), "n": len(us)}


def timed(fn, n: int, warm: int = 20) -> dict[str, float]:
    for _ in range(warm):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return stats(out)


def machine() -> dict[str, object]:
    cpu = cpu_model(platform.processor())
    return {"python": sys.version.split()[0], "platform": platform.platform(), "cpu": cpu,
            "cpus": os.cpu_count(), "loadavg": os.getloadavg()[0],
            "pybullet": pb.getAPIVersion()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer samples (a smoke run)")
    a = ap.parse_args()
    n = 100 if a.quick else 1000
    info = machine()
    print("machine:", ", ".join(f"{k}={v}" for k, v in info.items()))
    res: dict[str, dict[str, float]] = {}
    cfg = config.load()

    arm = SimArm(cfg)
    arm.apply_velocity([0.2, 0.0, 0.0, 0.0, 0.0, 0.1])

    def bare() -> None:
        for _ in range(arm.substeps):
            pb.stepSimulation(physicsClientId=arm.client)

    res["baseline_8_bare_steps"] = timed(bare, n)
    res["step_tick_no_obstacles"] = timed(arm.step_tick, n)
    res["joint_state"] = timed(lambda: arm.joint_state(0.0), n)
    arm.close()

    for name in ("static-metal", "two-humans-one-link"):
        sc = load_scenario(name)
        with SimArm(scenario_config(sc), sc) as arm:
            arm.apply_velocity([-0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
            for _ in range(250):  # 2 s in: the approaching obstacles are moving
                arm.step_tick()
            res[f"step_tick_{name}"] = timed(arm.step_tick, n // 2, warm=5)
            res[f"sense_{name}"] = timed(arm.sense, n)

    g = CommandGuard.from_config(cfg)
    seq = iter(range(1 << 62))

    def guard_tick() -> None:
        k = next(seq)
        t = k * 0.008
        raw = topics.dumps({"v": 1, "seq": k, "t_pub": t, "qd": [0.1, 0.2, 0.0, 0.0, 0.0, 0.0],
                            "algorithm": "bench", "mode": "run", "reason": "", "t_state": t})
        g.accept(raw, t)
        g.output(t)

    res["guard_accept_raw_and_output"] = timed(guard_tick, n * 5)

    builds = []
    for _ in range(3 if a.quick else 10):
        t0 = time.perf_counter()
        SimArm(cfg).close()
        builds.append(time.perf_counter() - t0)
    res["build_simarm"] = stats(builds)

    for k, v in res.items():
        print(f"{k:34s} median {v['median_us']:10.1f} us   p99 {v['p99_us']:10.1f} us")
    base = res["baseline_8_bare_steps"]["median_us"]
    ratios = {k: round(v["median_us"] / base, 3) for k, v in res.items()
              if k.startswith("step_tick")}
    budget = 8000.0
    worst = max(res[k]["p99_us"] for k in res if k.startswith(("step_tick", "sense")))
    print(f"ratio step_tick / 8 bare steps: {ratios}")
    print(f"tick budget 8 ms: worst p99 of a tick or a sensing pass {worst:.0f} us")
    print(json.dumps({"bench": "robot", "machine": info, "results": res,
                      "ratio_vs_bare_steps": ratios, "tick_budget_us": budget}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
