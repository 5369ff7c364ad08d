#!/usr/bin/env python3
"""Gateway benchmark: decode-to-publish throughput on one core, and receipt-to-delivery
latency to a zenoh subscriber in another process.

    .venv/bin/python benchmarks/bench_gateway.py [--frames N] [--repeat R]

Run natively (not in the vcan VM).  It starts ``proxgate router`` on a free port and a
subscriber process (both pinned to the other core when there is one), pins itself to one
core, and measures on the same synthetic frames (11 boards, objects of both materials
moving in and out of range):

- baseline: cantools' ``Database.decode_message`` (decode only, no checks beyond it),
  beside ``protocol.codec.decode`` and the gateway's own data-frame checks, decode only;
- the core alone: ``Gateway.on_message`` (checks, calibration, classifier, speed, health,
  the payload as a dict: the lock-step path);
- core + JSON: ``Gateway.on_message_encoded``, the payload rendered (the daemon's path);
- full: core + JSON + zenoh ``put`` on a session connected to the router, with the
  subscriber counting deliveries (throughput in wall-clock time and in this thread's CPU
  time, delivered fraction);
- the same-run zenoh baseline: ``json.dumps`` of a 9-field message + ``put`` and nothing
  else (NOTES.md section 2 measured 178,000 msgs/s for it), on the same publishers,
  router and subscriber.  The issue's 100,000 frames/s is 0.56 of NOTES' figure; the
  full path's fraction of today's baseline says whether the gateway or the machine of
  the moment is the limit;
- latency: frames paced at the real bus load (11 boards x 100 Hz), each stamped at
  receipt (``t_rx`` = time.time() just before ``on_message``); the subscriber's receive
  time minus ``t_rx``: p50, p99, max; and the same for a bare put carrying its ``t_rx``
  on the same route (what zenoh and the machine cost without the gateway).  Kernel-to-
  user time of a real socket is not in it.

Prints machine info, the medians of the repeats (and p99 of the per-repeat rates), a
cProfile breakdown of the full path, and one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import os
import platform
import pstats
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import can  # noqa: E402
import cantools  # noqa: E402
from _machine import cpu_model  # noqa: E402  (benchmarks/ is on sys.path)

from common import config, topics  # noqa: E402
from gateway.cli import Publishers, publish_batch  # noqa: E402
from gateway.core import Gateway  # noqa: E402
from protocol import codec, units  # noqa: E402

TARGET_FPS = 100_000
TARGET_P99_US = 500.0
NOTES_JSON_PUT_FPS = 178_000  # NOTES.md section 2: json.dumps + zenoh put, all delivered
BUS_LOAD_FPS = 1100.0  # 11 boards x 100 Hz


def machine_info() -> dict[str, Any]:
    cpu = cpu_model(platform.processor())
    from importlib.metadata import version

    try:
        load = [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        load = []
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "platform": platform.platform(), "zenoh": version("eclipse-zenoh"),
            "python_can": can.__version__, "cantools": cantools.__version__,
            # other work on the machine while it ran (1, 5, 15 min): the figures scale
            # with it, the ratios much less
            "loadavg": load}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_frames(cfg: config.Config, n: int, t0: float) -> list[can.Message]:
    """Data frames of every board at 100 Hz each: objects approach and leave, human and
    metal (inductive shift at close range), some nothing in range."""
    frames = []
    boards = cfg.board_ids
    cal = cfg.boards[0].calibration
    base_c = units.CAP_PARASITIC_FF
    l0 = units.IND_L_H * 1e6
    counters = dict.fromkeys(boards, 0)
    for i in range(n):
        b = boards[i % len(boards)]
        k = i // len(boards)
        t = t0 + k * 0.01 + (i % len(boards)) * 1e-4
        phase = (k * 0.004 + b * 0.37) % 2.0
        d = 10.0 + 230.0 * abs(1.0 - phase)  # 10..240 mm, in and out of range
        mat = "metal" if b % 3 == 0 else "human"
        c = base_c
        ind = l0
        if d <= cfg.sensors.max_range_mm:
            c += cal.cap_amplitude_ff[mat] * math.exp(-d / cal.cap_decay_mm)
            if mat == "metal":
                ind *= 1.0 - 0.25 * math.exp(-d / 8.0)
            else:
                ind *= 1.0 + 5e-4 * math.exp(-d / cal.cap_decay_mm)
        c += 0.3 * math.sin(i * 1.7)  # deterministic "noise"
        aid, data = codec.encode_data(b, units.cap_ff_to_raw(c), units.ind_uh_to_raw(ind), 0,
                                      counters[b])
        counters[b] = (counters[b] + 1) % 15  # P01: 0..14
        frames.append(can.Message(timestamp=t, arbitration_id=aid, data=data,
                                  is_extended_id=False))
    return frames


def heartbeats(cfg: config.Config, t: float) -> list[can.Message]:
    out = []
    for b in cfg.board_ids:
        aid, data = codec.encode_status(b, "operational", "1.0.0", 30.0, 0, 0, rate_hz=100)
        out.append(can.Message(timestamp=t, arbitration_id=aid, data=data,
                               is_extended_id=False))
    return out


def fresh_gateway(cfg: config.Config, frames: list[can.Message]) -> Gateway:
    """A gateway past start-up: heartbeats seen, the frames' baselines given (as stored)
    and verified (those frames are not part of the measurement)."""
    base = (units.cap_raw_to_ff(units.cap_ff_to_raw(units.CAP_PARASITIC_FF)),
            float(units.ind_uh_to_raw(units.IND_L_H * 1e6)))
    t0 = frames[0].timestamp
    gw = Gateway(cfg, t0=t0 - 1.0, baselines=dict.fromkeys(cfg.board_ids, base))
    for m in heartbeats(cfg, t0 - 1.0):
        gw.on_message(m)
    cap, ind = units.cap_ff_to_raw(base[0]), int(base[1])
    for k in range(20):  # nothing in front: the stored baselines are verified
        for b in cfg.board_ids:
            aid, data = codec.encode_data(b, cap, ind, 0, (k - 20) % 15)  # ends at 14
            gw.on_message(can.Message(timestamp=t0 - 0.5 + 0.01 * k, arbitration_id=aid,
                                      data=data, is_extended_id=False))
    assert all(gw.baseline_state(b) == "ok" for b in cfg.board_ids)
    return gw


def rate(n: int, dt: float) -> float:
    return n / dt if dt > 0 else float("inf")


def p99(xs: list[float]) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(math.ceil(0.99 * len(s))) - 1)]


def p50_p99(xs: list[float]) -> tuple[float, float]:
    """(median, p99) of the samples; nan for none."""
    return (statistics.median(xs), p99(xs)) if xs else (math.nan, math.nan)


def bench_cantools(frames: list[can.Message], repeat: int) -> list[float]:
    db = cantools.database.load_file(str(codec.DBC_PATH))
    # cantools knows the template id of each message: map board ids onto it
    dec = db.decode_message
    sub = [(m.arbitration_id & ~0xF, bytes(m.data)) for m in frames]
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        for fid, data in sub:
            dec(fid, data)
        out.append(rate(len(sub), time.perf_counter() - t))
    return out


def bench_decoders(frames: list[can.Message], repeat: int) -> tuple[list[float], list[float]]:
    """protocol.codec.decode (the general decoder) and protocol.codec.decode_data (the one
    fast data-frame decode, the gateway's path), decode only."""
    sub = [(m.arbitration_id, bytes(m.data)) for m in frames]
    dec = codec.decode
    fast = codec.decode_data
    out_codec, out_fast = [], []
    for _ in range(repeat):
        t = time.perf_counter()
        for aid, data in sub:
            dec(aid, data)
        out_codec.append(rate(len(sub), time.perf_counter() - t))
        t = time.perf_counter()
        for aid, data in sub:
            fast(aid, data)
        out_fast.append(rate(len(sub), time.perf_counter() - t))
    return out_codec, out_fast


def restamp(frames: list[can.Message], dt0: float) -> None:
    for m in frames:
        m.timestamp += dt0


def bench_core(cfg: config.Config, frames: list[can.Message], repeat: int,
               encode: bool) -> list[float]:
    out = []
    span = frames[-1].timestamp - frames[0].timestamp + 1.0
    for r in range(repeat):
        gw = fresh_gateway(cfg, frames)
        on = gw.on_message_encoded if encode else gw.on_message
        t = time.perf_counter()
        for m in frames:
            on(m)
        out.append(rate(len(frames), time.perf_counter() - t))
        restamp(frames, span)
        assert gw.counts()["decoded"]["data"] >= len(frames) * 0.99, gw.counts()
        del r
    return out


class Subscriber:
    def __init__(self, endpoint: str, cpu: int | None):
        argv = [sys.executable, str(Path(__file__).resolve()), "--subscriber", endpoint]
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stdin=subprocess.PIPE,
                                  text=True, preexec_fn=_pin(cpu))
        line = self.p.stdout.readline()
        if line.strip() != "ready":
            raise RuntimeError(f"subscriber did not start: {line!r}")

    def ask(self, cmd: str) -> dict[str, Any]:
        self.p.stdin.write(cmd + "\n")
        self.p.stdin.flush()
        return json.loads(self.p.stdout.readline())

    def close(self) -> None:
        try:
            self.p.stdin.write("quit\n")
            self.p.stdin.flush()
            self.p.wait(10)
        except Exception:  # noqa: BLE001
            self.p.kill()
            self.p.wait(10)


def _pin(cpu: int | None) -> Any:
    if cpu is None or not hasattr(os, "sched_setaffinity"):
        return None
    return lambda: os.sched_setaffinity(0, {cpu})


def subscriber_main(endpoint: str) -> int:
    """The subscriber process: counts throughput samples, timestamps latency samples."""
    from common import bus
    from common.config import ZenohConfig

    state = {"n": 0, "lat": []}

    def on_thr(_sample: Any) -> None:
        state["n"] += 1

    def on_lat(sample: Any) -> None:
        state["lat"].append((time.time(), sample.payload.to_bytes()))

    with bus.open_session(ZenohConfig(router=endpoint)) as s:
        s1 = s.declare_subscriber("proxgate/bench/proximity/*", on_thr)
        s2 = s.declare_subscriber("proxgate/benchlat/proximity/*", on_lat)
        print("ready", flush=True)
        for line in sys.stdin:
            cmd = line.strip()
            if cmd == "count":
                time.sleep(1.0)  # let the last samples arrive
                print(json.dumps({"n": state["n"]}), flush=True)
                state["n"] = 0
            elif cmd == "latency":
                time.sleep(1.0)
                lat = [t - json.loads(raw)["t_rx"] for t, raw in state["lat"]]
                state["lat"] = []
                print(json.dumps({"lat": lat}), flush=True)
            elif cmd == "quit":
                break
        s1.undeclare()
        s2.undeclare()
    return 0


def _publishers(session: Any, robot: str, boards: list[int] | tuple[int, ...]) -> dict:
    """The gateway daemon's own proximity publishers (``gateway.cli.Publishers``)."""
    pubs = Publishers(session, robot)
    return {k: pubs.get(k) for k in (topics.proximity(robot, b) for b in boards)}


def bench_full(cfg: config.Config, frames: list[can.Message], repeat: int, session: Any,
               sub: Subscriber) -> tuple[list[float], list[float], list[float], int]:
    """Core + JSON + put: (wall-clock rates, rates in this thread's CPU time, delivered
    fractions, messages published per repeat)."""
    rates, cpu_rates, delivered = [], [], []
    span = frames[-1].timestamp - frames[0].timestamp + 1.0
    published = 0
    for _ in range(repeat):
        gw = fresh_gateway(cfg, frames)
        pubs = _publishers(session, cfg.robot, cfg.board_ids)
        on = gw.on_message_encoded  # the shell's path (gateway/cli.py)
        n = [0]

        def put(msgs: list[tuple[str, bytes]], pubs: dict = pubs, n: list[int] = n) -> None:
            for k, raw in msgs:
                pub = pubs.get(k)
                if pub is not None:
                    pub.put(raw)
                    n[0] += 1

        c = time.thread_time()
        t = time.perf_counter()
        # the shell's grouping: the whole list is one backlog, put PUT_GROUP at a time
        publish_batch(frames, on, put)
        n_pub = n[0]
        rates.append(rate(len(frames), time.perf_counter() - t))
        cpu_rates.append(rate(len(frames), time.thread_time() - c))
        got = sub.ask("count")["n"]
        delivered.append(got / n_pub if n_pub else 0.0)
        published = n_pub
        for pub in pubs.values():
            pub.undeclare()
        restamp(frames, span)
    return rates, cpu_rates, delivered, published


def bench_json_put(cfg: config.Config, n: int, repeat: int, session: Any,
                   sub: Subscriber) -> tuple[list[float], list[float], list[float]]:
    """The same-run baseline of NOTES.md section 2: json.dumps of a 9-field message and a
    zenoh put, nothing else, on the same publishers, router and subscriber.  (wall-clock
    rates, CPU-time rates, delivered fractions)."""
    rates, cpu_rates, delivered = [], [], []
    dumps = json.dumps
    for _ in range(repeat):
        pubs = list(_publishers(session, cfg.robot, cfg.board_ids).values())
        nb = len(pubs)
        c = time.thread_time()
        t = time.perf_counter()
        for i in range(n):
            pubs[i % nb].put(dumps({"v": 1, "seq": i, "t_pub": 1.0e9, "board": i % nb,
                                    "t_rx": 1.0e9, "distance_mm": 123.4, "material": "human",
                                    "approach_speed_mm_s": 12.5, "health": "ok"}))
        rates.append(rate(n, time.perf_counter() - t))
        cpu_rates.append(rate(n, time.thread_time() - c))
        delivered.append(sub.ask("count")["n"] / n)
        for pub in pubs:
            pub.undeclare()
    return rates, cpu_rates, delivered


def _paced(n: int, fn: Any) -> None:
    period = 1.0 / BUS_LOAD_FPS
    start = time.perf_counter()
    for i in range(n):
        # sleep, never spin: a spinning loop would take the core from zenoh's own threads
        # (with --pin process they share it), which is not how the daemon behaves
        wait = start + i * period - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        fn(i)


def bench_latency(cfg_lat: config.Config, session: Any, sub: Subscriber,
                  seconds: float) -> tuple[list[float], list[float]]:
    """Receipt-to-delivery at the bus's rate: (the gateway's path, the same-run baseline:
    a bare put of a message carrying its t_rx on the same publishers and route)."""
    n = int(BUS_LOAD_FPS * seconds)
    frames = make_frames(cfg_lat, n, time.time())
    gw = fresh_gateway(cfg_lat, frames)
    pubs = _publishers(session, cfg_lat.robot, cfg_lat.board_ids)
    time.sleep(0.5)

    def gateway_frame(i: int) -> None:
        m = frames[i]
        # receipt: the gateway gets the frame now (the frame's simulated time is kept
        # for the core's timeouts, shifted to the wall clock)
        m.timestamp = time.time()
        for k, raw in gw.on_message_encoded(m, m.timestamp):
            pub = pubs.get(k)
            if pub is not None:
                pub.put(raw)

    plist = list(pubs.values())

    def bare(i: int) -> None:
        plist[i % len(plist)].put(b'{"t_rx": %r}' % time.time())

    _paced(n, gateway_frame)
    lat = sub.ask("latency")["lat"]
    _paced(n, bare)
    lat_bare = sub.ask("latency")["lat"]
    for pub in pubs.values():
        pub.undeclare()
    return lat, lat_bare


def profile_full(cfg: config.Config, frames: list[can.Message], session: Any,
                 sub: Subscriber) -> str:
    gw = fresh_gateway(cfg, frames)
    pubs = _publishers(session, cfg.robot, cfg.board_ids)

    def loop() -> None:
        on = gw.on_message_encoded
        for m in frames:
            for k, raw in on(m):
                pubs[k].put(raw)

    prof = cProfile.Profile()
    prof.runcall(loop)
    sub.ask("count")
    for pub in pubs.values():
        pub.undeclare()
    s = io.StringIO()
    st = pstats.Stats(prof, stream=s)
    st.sort_stats("tottime").print_stats(12)
    return s.getvalue()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=110_000,
                    help="frames per throughput repeat (default 110000)")
    ap.add_argument("--repeat", type=int, default=5, help="repeats (default 5)")
    ap.add_argument("--latency-s", type=float, default=10.0,
                    help="seconds of paced frames for the latency (default 10)")
    ap.add_argument("--pin", choices=("process", "thread"), default="thread",
                    help="thread (default): the gateway's decode-to-publish loop (its one "
                    "Python thread) on one core, zenoh's I/O threads free, as in the "
                    "daemon and in NOTES.md's json+put figure; process: zenoh's threads "
                    "on that core too")
    ap.add_argument("--others", choices=("other-core", "any"), default="other-core",
                    help="where router and subscriber run: pinned to the other core "
                    "(default) or wherever the scheduler puts them")
    ap.add_argument("--subscriber", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.subscriber:
        return subscriber_main(args.subscriber)

    from common import bus
    from common.config import ZenohConfig

    info = machine_info()
    print("machine:", json.dumps(info))
    if info["loadavg"] and info["loadavg"][0] > 0.5 * (os.cpu_count() or 1):
        print(f"WARNING: load average {info['loadavg'][0]} before the run: other work "
              "competes for the cores, expect slower and noisier figures")
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
    mine, other = cores[0], (cores[1] if len(cores) > 1 else None)
    if args.others == "any":
        other = None
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {mine})
    print(f"gateway on cpu {mine} (pin: {args.pin}); router and subscriber on cpu {other}")
    cfg = config.load(overrides={"robot": "bench"})
    cfg_lat = config.load(overrides={"robot": "benchlat"})
    frames = make_frames(cfg, args.frames, 1_000_000.0)

    n_ct = min(len(frames), 30_000)
    ct = bench_cantools(frames[:n_ct], args.repeat)
    dec_codec, dec_fast = bench_decoders(frames[:n_ct], args.repeat)
    core = bench_core(cfg, frames, args.repeat, encode=False)
    core_json = bench_core(cfg, frames, args.repeat, encode=True)

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "proxgate.cli", "router", "--router", ep,
                               "--listen", ep], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, preexec_fn=_pin(other), cwd=REPO)
    sub = None
    try:
        for _ in range(200):
            try:
                socket.create_connection(("127.0.0.1", port), 0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        sub = Subscriber(ep, other)
        if args.pin == "thread" and hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, set(cores))  # zenoh's threads inherit this mask
        with bus.open_session(ZenohConfig(router=ep)) as session:
            if hasattr(os, "sched_setaffinity"):
                os.sched_setaffinity(0, {mine})  # this (Python) thread only
            time.sleep(1.0)
            full, full_cpu, delivered, published = bench_full(cfg, frames, args.repeat,
                                                              session, sub)
            base, base_cpu, base_deliv = bench_json_put(cfg, len(frames), args.repeat,
                                                        session, sub)
            lat, lat_bare = bench_latency(cfg_lat, session, sub, args.latency_s)
            prof = profile_full(cfg, frames[:50_000], session, sub)
    finally:
        if sub is not None:
            sub.close()
        router.terminate()
        router.wait(10)

    def line(name: str, xs: list[float]) -> str:
        med = statistics.median(xs)
        return (f"{name:<44} median {med:>10,.0f} frames/s  ({1e6 / med:6.2f} us/frame)"
                f"  worst-repeat {min(xs):>10,.0f}")

    print(line("cantools decode_message (baseline)", ct))
    print(line("protocol.codec.decode (decode only)", dec_codec))
    print(line("protocol.codec.decode_data (the gateway's path)", dec_fast))
    print(line("gateway core, dict payloads (on_message)", core))
    print(line("gateway core + JSON (on_message_encoded)", core_json))
    print(line("gateway core + JSON + zenoh put (full)", full))
    print(line("  the same, this thread's CPU time", full_cpu))
    print(line("json.dumps + zenoh put alone (baseline)", base))
    print(line("  the same, this thread's CPU time", base_cpu))
    lat_us = [x * 1e6 for x in lat]
    p50, p99v = p50_p99(lat_us)
    b50, b99 = p50_p99([x * 1e6 for x in lat_bare])
    print(f"delivered to the subscriber: full median {statistics.median(delivered):.1%} of "
          f"{published} published per repeat; baseline {statistics.median(base_deliv):.1%}")
    print(f"receipt-to-delivery latency at {BUS_LOAD_FPS:.0f} frames/s: n={len(lat_us)} "
          f"p50 {p50:.0f} us, p99 {p99v:.0f} us, max {max(lat_us):.0f} us; a bare put on the "
          f"same route (baseline): p50 {b50:.0f} us, p99 {b99:.0f} us")
    print("profile of the full path (50k frames), by own time:")
    print("\n".join(prof.splitlines()[:30]))
    full_med = statistics.median(full)
    cpu_med = statistics.median(full_cpu)
    base_med = statistics.median(base)
    ratio = full_med / base_med
    # NOTES.md's figure for the baseline is 178,000 msgs/s; the target, 100,000 frames/s,
    # is 0.56 of it: the same fraction of today's baseline is the target at today's speed
    rel_target = TARGET_FPS / NOTES_JSON_PUT_FPS
    scaled_target = rel_target * base_med
    print(f"targets: decode-to-publish {full_med:,.0f} frames/s wall-clock "
          f"(>= {TARGET_FPS:,}: {full_med >= TARGET_FPS}), {cpu_med:,.0f} frames/s of this "
          f"core's CPU time (>= {TARGET_FPS:,}: {cpu_med >= TARGET_FPS}); "
          f"{ratio:.2f} of the baseline in the same run (target {rel_target:.2f} = "
          f"{TARGET_FPS:,} / NOTES' {NOTES_JSON_PUT_FPS:,}: {ratio >= rel_target}); "
          f"latency p99 {p99v:.0f} us (<= {TARGET_P99_US:.0f}: {p99v <= TARGET_P99_US}), "
          f"{p99v - b99:+.0f} us over the bare put's p99")
    result = {
        "bench": "gateway",
        "machine": info,
        "frames_per_repeat": len(frames),
        "repeats": args.repeat,
        "pin": args.pin,
        "others": args.others,
        "cantools_decode_fps_median": round(statistics.median(ct)),
        "codec_decode_fps_median": round(statistics.median(dec_codec)),
        "gateway_decode_fps_median": round(statistics.median(dec_fast)),
        "core_fps_median": round(statistics.median(core)),
        "core_json_fps_median": round(statistics.median(core_json)),
        "full_fps_median": round(full_med),
        "full_fps_worst": round(min(full)),
        "full_cpu_fps_median": round(cpu_med),
        "full_us_per_frame_median": round(1e6 / full_med, 3),
        "json_put_fps_median": round(base_med),
        "json_put_cpu_fps_median": round(statistics.median(base_cpu)),
        "full_over_json_put": round(ratio, 3),
        "scaled_target_fps": round(scaled_target),
        "speedup_full_vs_cantools_decode": round(full_med / statistics.median(ct), 2),
        "delivered_fraction_median": round(statistics.median(delivered), 4),
        "latency_load_fps": BUS_LOAD_FPS,
        "latency_samples": len(lat_us),
        "latency_p50_us": round(p50, 1),
        "latency_p99_us": round(p99v, 1),
        "latency_max_us": round(max(lat_us), 1) if lat_us else None,
        "bare_put_latency_p50_us": round(b50, 1),
        "bare_put_latency_p99_us": round(b99, 1),
        "target_fps": TARGET_FPS,
        "target_p99_us": TARGET_P99_US,
        "meets_fps_target": full_med >= TARGET_FPS,
        "meets_fps_target_cpu_time": cpu_med >= TARGET_FPS,
        "meets_fps_target_vs_baseline": ratio >= rel_target,
        "meets_latency_target": p99v <= TARGET_P99_US,
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
