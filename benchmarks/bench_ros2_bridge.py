"""Does ``proxgate ros2`` slow proxgate's own path? Latency of proximity messages from a
publisher (as the gateway) to a subscriber (as the controller) through the robot's router,
without the bridge (baseline) and with it running, in the same run.

    .venv/bin/python benchmarks/bench_ros2_bridge.py [--messages 2000] [--rate 1100]

The publisher sends 11 boards' worth of proximity messages (default 1100/s, the gateway's
rate); the latency is the subscriber's receive time minus the payload's ``t_pub`` (one
clock). Prints the machine, medians and p99 of both, their ratio, and one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from _machine import cpu_model  # noqa: E402  (benchmarks/ is on sys.path)

from common import bus, topics  # noqa: E402
from common.config import ZenohConfig  # noqa: E402

R = "ur10"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_once(ep: str, n: int, rate: float) -> list[float]:
    zc = ZenohConfig(router=ep)
    pub_s, sub_s = bus.open_session(zc), bus.open_session(zc)
    lat: list[float] = []
    sub = sub_s.declare_subscriber(topics.proximity(R, "*"), lambda s: lat.append(
        time.time() - json.loads(s.payload.to_bytes())["t_pub"]))
    pubs = [pub_s.declare_publisher(topics.proximity(R, b)) for b in range(1, 12)]
    time.sleep(1.0)
    period = 1.0 / rate
    t_next = time.perf_counter()
    for i in range(n):
        b = i % 11
        t = time.time()
        pubs[b].put(topics.dumps({"v": 1, "seq": i // 11, "t_pub": t, "board": b + 1,
                                  "t_rx": t, "counter": 0, "distance_mm": 80.0,
                                  "material": "human", "material_confirmed": True,
                                  "approach_speed_mm_s": 0.0, "cap_ff": 0.0,
                                  "ind_shift_ppm": 0.0, "sensor_flags": [], "health": "ok"}))
        t_next += period
        time.sleep(max(0.0, t_next - time.perf_counter()))
    time.sleep(0.5)
    sub.undeclare()
    for p in pubs:
        p.undeclare()
    pub_s.close()
    sub_s.close()
    return lat


def stats(xs: list[float]) -> dict:
    s = sorted(xs)
    return {"received": len(s), "median_us": round(statistics.median(s) * 1e6, 1),
            "p99_us": round(s[min(len(s) - 1, int(0.99 * len(s)))] * 1e6, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--messages", type=int, default=2000)
    ap.add_argument("--rate", type=float, default=1100.0)
    args = ap.parse_args()
    info = {"python": platform.python_version(), "platform": platform.platform(),
            "cpu": cpu_model(), "cpus": os.cpu_count()}
    print(f"machine: {info}")
    ep = f"tcp/127.0.0.1:{free_port()}"
    py = sys.executable
    router = subprocess.Popen([py, "-m", "proxgate.cli", "router", "--router", ep,
                               "--listen", ep], cwd=ROOT, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    bridge = None
    try:
        time.sleep(2.0)
        base = stats(run_once(ep, args.messages, args.rate))
        print(f"without bridge: {base}")
        bridge = subprocess.Popen([py, "-m", "proxgate.cli", "ros2", "--router", ep,
                                   "--enable"], cwd=ROOT, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)
        time.sleep(4.0)
        withb = stats(run_once(ep, args.messages, args.rate))
        print(f"with bridge:    {withb}")
    finally:
        for p in (bridge, router):
            if p is not None:
                p.terminate()
                p.wait(10)
    ratio = {"median": round(withb["median_us"] / base["median_us"], 3),
             "p99": round(withb["p99_us"] / base["p99_us"], 3)}
    print(f"ratio with/without: {ratio}")
    print(json.dumps({"benchmark": "ros2_bridge", "machine": info, "messages": args.messages,
                      "rate_hz": args.rate, "without_bridge": base, "with_bridge": withb,
                      "ratio": ratio}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
