"""Recording and monitoring cost: what `proxgate record` and `proxgate monitor` spend per
message, and how much disk a cell fills.

    .venv/bin/python benchmarks/bench_record.py [--messages N]

- record: ``McapRecorder.write_zenoh`` (JSON check, t_pub, channel lookup, rotation check,
  MCAP message) and ``write_can`` (frame to JSON) per message, against the bare
  ``mcap.Writer.add_message`` of the same bytes (the baseline: the MCAP library alone).
- disk: bytes per second of a full cell's traffic (11 boards x 100 Hz proximity, as many
  CAN frames, 125 Hz joint state, command and controller status, 100 Hz world truth) in a
  zstd-compressed file, and per hour.
- monitor: ``MonitorState.ingest`` of a proximity message against ``json.loads`` alone,
  and one ``snapshot``.

Budget: a cell produces about 2,700 messages/s; recording them must stay a small share of
one core (target: record_core_share <= 0.10, i.e. <= 37 us per message); a monitor
snapshot (redrawn 4 times a second) well under 10 ms. Candidate and baseline batches are
interleaved, so other load on the machine hits both alike. Prints machine info, medians
and p99, and one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import can  # noqa: E402
from _machine import cpu_model  # noqa: E402  (benchmarks/ is on sys.path)
from mcap.writer import Writer  # noqa: E402

from common import topics
from proxgate import mcap_io  # noqa: E402
from proxgate.monitor import MonitorState  # noqa: E402

R = "ur10"
T0 = 1_800_000_000.0


def machine_info() -> dict:
    cpu = cpu_model()
    return {"python": platform.python_version(), "platform": platform.platform(),
            "cpu": cpu, "cpus": os.cpu_count()}


def prox(board: int, seq: int, t: float) -> bytes:
    return topics.dumps({"v": 1, "seq": seq, "t_pub": t, "board": board, "t_rx": t - 2e-4,
                         "counter": seq % 16, "distance_mm": 123.4 + seq % 7,
                         "material": "human", "approach_speed_mm_s": 15.2, "cap_ff": 41.7,
                         "ind_shift_ppm": -3.1, "sensor_flags": [], "health": "ok"})


def timed(fn, n: int, batch: int = 100) -> list[float]:
    """Per-call seconds, measured over batches of ``batch`` calls."""
    out = []
    for b in range(n // batch):
        t = time.perf_counter()
        for i in range(batch):
            fn(b * batch + i)
        out.append((time.perf_counter() - t) / batch)
    return out


def paired(fn, base, n: int, batch: int = 100) -> tuple[list[float], list[float]]:
    """``timed`` of both, batches interleaved so that other load on the machine hits the
    candidate and its baseline alike."""
    a, b = [], []
    for k in range(n // batch):
        for fun, out in ((fn, a), (base, b)):
            t = time.perf_counter()
            for i in range(batch):
                fun(k * batch + i)
            out.append((time.perf_counter() - t) / batch)
    return a, b


def stats(xs: list[float]) -> dict:
    s = sorted(xs)
    return {"median_us": round(statistics.median(s) * 1e6, 3),
            "p99_us": round(s[min(len(s) - 1, int(0.99 * len(s)))] * 1e6, 3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--messages", type=int, default=50_000)
    args = ap.parse_args()
    n = args.messages
    info = machine_info()
    print(f"machine: {info}")
    payloads = [prox(1 + i % 11, i, T0 + i * 1e-3) for i in range(1000)]
    keys = [topics.proximity(R, 1 + i % 11) for i in range(1000)]
    frame = can.Message(timestamp=T0, arbitration_id=0x181, data=bytes(range(8)))
    results: dict = {}
    with tempfile.TemporaryDirectory() as d:
        rec = mcap_io.McapRecorder(d, "bench")
        buf = io.BytesIO()
        w = Writer(buf)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        chans = [w.register_channel(k, "json", sid) for k in sorted(set(keys))]
        rz, base = paired(
            lambda i: rec.write_zenoh(keys[i % 1000], payloads[i % 1000],
                                      int((T0 + i * 1e-4) * 1e9)),
            lambda i: w.add_message(chans[i % 11], int((T0 + i) * 1e-4 * 1e9),
                                    payloads[i % 1000], int((T0 + i) * 1e-4 * 1e9)), n)
        results["record_zenoh"] = stats(rz)
        results["baseline_mcap_add_message"] = stats(base)
        results["record_can"] = stats(timed(
            lambda i: rec.write_can(frame, "can0", int((T0 + i * 1e-4) * 1e9)), n))
        rec.close()
        w.finish()

        # disk: 10 s of a full cell's traffic, timestamps as a real cell would have them
        cell = mcap_io.McapRecorder(Path(d) / "cell", "cell")
        seconds = 10
        count = 0
        for tick in range(seconds * 1000):  # 1 ms steps
            t = T0 + tick * 1e-3
            tn = int(t * 1e9)
            if tick % 10 == 0:
                for b in range(1, 12):
                    cell.write_zenoh(topics.proximity(R, b), prox(b, tick // 10, t), tn)
                    cell.write_can(can.Message(timestamp=t, arbitration_id=0x180 + b,
                                               data=bytes((tick + b + k) % 256
                                                          for k in range(8))), "can0")
                    count += 2
                cell.write_zenoh(topics.world_truth(R), topics.dumps(
                    {"v": 1, "seq": tick, "t_pub": t, "sensors": {
                        str(b): {"distance_mm": 100.0 + b, "material": "human"}
                        for b in range(1, 12)}}), tn)
                count += 1
            if tick % 8 == 0:
                qd = [0.01 * ((tick + j) % 50) for j in range(6)]
                for key, msg in (
                        (topics.joint_state(R), {"t_meas": t, "q": qd, "qd": qd,
                                                 "source": "pybullet"}),
                        (topics.joint_velocity_cmd(R), {"qd": qd, "algorithm": "vac",
                                                        "mode": "run", "reason": "",
                                                        "t_state": t}),
                        (topics.controller_status(R), {"mode": "run",
                                                       "tank_energy_j": 1.0 + tick * 1e-6,
                                                       "stiffness_n_m": 1000.0,
                                                       "damping_ns_m": 200.0,
                                                       "qp_status": "solved",
                                                       "qp_active": []})):
                    cell.write_zenoh(key, topics.dumps({"v": 1, "seq": tick, "t_pub": t,
                                                        **msg}), tn)
                    count += 1
        files = cell.close()
        size = sum(f.stat().st_size for f in files)
        results["disk"] = {"messages_per_s": count / seconds,
                           "bytes_per_s": round(size / seconds),
                           "mb_per_hour": round(size / seconds * 3600 / 1e6, 1),
                           "bytes_per_message": round(size / count, 1)}

    st = MonitorState(R, [(b, f"b{b}") for b in range(1, 12)])
    mi, jl = paired(lambda i: st.ingest(keys[i % 1000], payloads[i % 1000], T0 + i * 1e-4),
                    lambda i: json.loads(payloads[i % 1000]), n)
    results["monitor_ingest"] = stats(mi)
    results["baseline_json_loads"] = stats(jl)
    snap = timed(lambda i: st.snapshot(T0 + n * 1e-4), 200, batch=10)
    results["monitor_snapshot"] = stats(snap)

    rz = results["record_zenoh"]["median_us"] / results["baseline_mcap_add_message"]["median_us"]
    rm = results["monitor_ingest"]["median_us"] / results["baseline_json_loads"]["median_us"]
    results["ratio_record_vs_mcap"] = round(rz, 2)
    results["ratio_monitor_vs_json_loads"] = round(rm, 2)
    per_s = results["disk"]["messages_per_s"]
    results["record_core_share"] = round(
        per_s * results["record_zenoh"]["median_us"] * 1e-6, 4)
    for k, v in results.items():
        print(f"{k:28s} {v}")
    print(json.dumps({"benchmark": "record", "machine": info, "messages": n, **results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
