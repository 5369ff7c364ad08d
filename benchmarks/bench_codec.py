"""Speed of the CAN codec and of the simulated boards.

    .venv/bin/python benchmarks/bench_codec.py [--quick]

Per-call times are batch times / batch size (batches of 500 calls, the functions
interleaved batch by batch); medians and p99 over the batches. The baseline is cantools'
own decode of the same frames from the same DBC, measured in the same run (and cantools
plus the CRC check and typed frame the codec delivers). The last line of output is one JSON object.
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
from _machine import cpu_model  # noqa: E402  (benchmarks/ is on sys.path)

from common import config
from firmware_sim.board import Firmware
from protocol import codec


def bench_interleaved(fns: dict[str, object], rounds: int, batch: int = 500
                      ) -> dict[str, dict[str, float]]:
    """One batch of each function per round, so that a busy machine slows all alike."""
    per: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(batch):
                fn()
            per[k].append((time.perf_counter() - t0) / batch * 1e6)
    out = {}
    for k, v in per.items():
        v.sort()
        out[k] = {"median_us": statistics.median(v),
                  "p99_us": v[min(len(v) - 1, int(len(v) * 0.99))]}
    return out


def machine() -> dict[str, object]:
    cpu = cpu_model(platform.processor())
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

    def dec_cantools_full():
        # what a cantools-based receiver needs for the same result: CRC check + typed frame
        arb, data = frames[next(it) & 63]
        if codec.crc8(data[1:], codec.data_id(arb)) != data[0]:
            raise ValueError("crc")
        s = msg.decode(data, decode_choices=False)
        flags = sum(b for sig, name in codec._FLAG_SIGNALS if s[sig]
                    for b in (codec.FLAG_BITS[name],))
        return codec.DataFrame(arb - codec.DATA_BASE, s["CapRaw"], s["IndRaw"], flags,
                               s["Counter"], codec.MODES[s["Mode"]])

    def enc():
        return codec.encode_data(3, 614316, 1927034, 0, 7)

    body = frames[0][1][1:]

    def crc():
        return codec.crc8(body, 3)

    res = bench_interleaved({
        "decode_data": dec,
        "cantools_decode_data (baseline)": dec_cantools,
        "cantools_decode+crc+frame": dec_cantools_full,
        "encode_data": enc,
        "crc8_7_bytes": crc,
    }, nb)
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
    ratio_full = (res["cantools_decode+crc+frame"]["median_us"]
                  / res["decode_data"]["median_us"])
    print(f"decode speed-up over cantools' decode alone: {ratio:.1f}x, over cantools with "
          f"the same checks and result: {ratio_full:.1f}x; "
          f"decode-only ceiling {1e6 / res['decode_data']['median_us']:,.0f} frames/s")
    print(json.dumps({"benchmark": "bench_codec", "machine": info, "results": res,
                      "speedup_vs_cantools": ratio,
                      "speedup_vs_cantools_same_result": ratio_full}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
