"""Speed of the CAN codec and of the simulated boards.

    .venv/bin/python benchmarks/bench_codec.py [--quick]

Per-call times are batch times / batch size (batches of 1000 calls); medians and p99 over
the batches. The baseline is cantools' own decode of the same frame from the same DBC,
measured in the same run. The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import statistics
import sys
import time

import cantools

from firmware_sim.board import Firmware
from protocol import codec
from proxgate import config


def bench(fn, batches: int, batch: int = 1000) -> dict[str, float]:
    per = []
    for _ in range(batches):
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        per.append((time.perf_counter() - t0) / batch * 1e6)
    per.sort()
    return {"median_us": statistics.median(per), "p99_us": per[min(len(per) - 1,
                                                                    int(len(per) * 0.99))]}


def machine() -> dict[str, object]:
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")),
                       cpu)
    except OSError:
        pass
    return {"python": sys.version.split()[0], "platform": platform.platform(), "cpu": cpu,
            "cpus": os.cpu_count(), "loadavg": os.getloadavg()[0]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer batches (a smoke run)")
    a = ap.parse_args()
    nb = 20 if a.quick else 200
    info = machine()
    print("machine:", ", ".join(f"{k}={v}" for k, v in info.items()))

    rnd = random.Random(1)
    frames = [codec.encode_data(rnd.randint(1, 11), rnd.randint(0, codec.CAP_RAW_MAX),
                                rnd.randint(0, codec.IND_RAW_MAX), 0, rnd.randint(0, 15))
              for _ in range(64)]
    it = iter(range(1 << 62))

    def dec():
        arb, data = frames[next(it) & 63]
        return codec.decode(arb, data)

    db = cantools.database.load_file(str(codec.DBC_PATH))
    msg = db.get_message_by_name("PgData")

    def dec_cantools():
        _arb, data = frames[next(it) & 63]
        return msg.decode(data)

    def enc():
        return codec.encode_data(3, 614316, 1927034, 0, 7)

    body = frames[0][1][1:]

    def crc():
        return codec.crc8(body, 3)

    res = {
        "decode_data": bench(dec, nb),
        "cantools_decode_data (baseline)": bench(dec_cantools, max(nb // 10, 5), 200),
        "encode_data": bench(enc, nb),
        "crc8_7_bytes": bench(crc, nb),
    }
    cfg = config.load()
    fw = Firmware(cfg, seed=0)
    sim_s = 2.0 if a.quick else 10.0
    steps = int(sim_s * 1000)
    t0 = time.perf_counter()
    n_frames = 0
    for k in range(steps):
        n_frames += len(fw.step(k * 0.001))
    wall = time.perf_counter() - t0
    res["firmware_11_boards_lockstep_1ms"] = {
        "sim_s": sim_s, "wall_s": wall, "realtime_factor": sim_s / wall,
        "frames": n_frames, "us_per_frame": wall / n_frames * 1e6}

    for k, v in res.items():
        print(f"{k:36s} " + "  ".join(f"{kk}={vv:.3f}" if isinstance(vv, float) else
                                      f"{kk}={vv}" for kk, vv in v.items()))
    ratio = (res["cantools_decode_data (baseline)"]["median_us"]
             / res["decode_data"]["median_us"])
    print(f"decode speed-up over cantools: {ratio:.1f}x; "
          f"decode-only ceiling {1e6 / res['decode_data']['median_us']:,.0f} frames/s")
    print(json.dumps({"benchmark": "bench_codec", "machine": info, "results": res,
                      "speedup_vs_cantools": ratio}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
