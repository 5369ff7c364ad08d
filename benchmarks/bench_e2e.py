"""End-to-end latency: a CAN frame's receipt to the command that used it (issue 5).

    .venv/bin/python benchmarks/bench_e2e.py [--seconds 15] [--scenario static-metal]
        [--hub-frames 3000] [--nice N]

The whole stack runs in real time as separate processes (``proxgate.sim.realtime``:
router, can-hub, robot, firmware-sim, gateway, controller); every stamp is on the one
host clock, so each hop is a difference of message timestamps:

    board send -> gateway socket   the can-hub's forwarding (measured apart: a sender stamps
                                   each frame's data, the receiver's own kernel stamps its
                                   arrival, ``timestamps="local"``; baseline in the same run:
                                   one AF_UNIX datagram between two connected sockets)
    frame t_rx -> proximity t_pub  the frame's bus time (the hub's receive stamp, as vcan's)
                                   to its publication: the hub's forwarding and the gateway
                                   (decode, calibration, health, publication)
    proximity t_pub -> controller  zenoh through the router (the command's
                                   ``t_proximity_arrival`` minus that proximity's t_pub)
    controller receipt -> cmd t_pub  waiting for the next control tick, and the tick
    cmd t_pub -> robot receipt     zenoh again (the guard's ``t_last_valid`` in
                                   robot/status, 10 Hz, matched by the command's seq)

End to end: ``cmd.t_pub - cmd.t_proximity`` (the newest frame a command used), and per
frame (every proximity message): the first command that had taken it in.  Baseline for
the stack: the same frames' receipt at a plain subscriber (this process) - the transport
alone.  Prints machine info, p50 and p99 per hop, and one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import platform
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import can  # noqa: E402
from _machine import cpu_model  # noqa: E402  (benchmarks/ is on sys.path)

from proxgate import canhub  # noqa: E402
from proxgate.sim import realtime  # noqa: E402
from robot_iface.world import load_scenario, scenario_config  # noqa: E402


def machine_info() -> dict:
    cpu = cpu_model()
    return {"python": platform.python_version(), "platform": platform.platform(),
            "cpu": cpu, "cpus": os.cpu_count(),
            "loadavg": [round(x, 2) for x in os.getloadavg()]}


def ms(a) -> dict:
    x = np.asarray(a, dtype=float) * 1e3
    if x.size == 0:
        return {"n": 0}
    return {"p50_ms": round(float(np.percentile(x, 50)), 3),
            "p99_ms": round(float(np.percentile(x, 99)), 3),
            "max_ms": round(float(x.max()), 3), "n": int(x.size)}


# ---------------------------------------------------------------------------------------
# The hub's hop


def _stamp_loop(send, n: int, period: float) -> None:
    t0 = time.perf_counter()
    for i in range(n):
        send(struct.pack("<d", time.time()))
        lag = t0 + (i + 1) * period - time.perf_counter()
        if lag > 0:
            time.sleep(lag)


def bench_hub(n: int, period: float = 0.001) -> dict:
    """Latency of one frame through a can-hub process, and of one bare AF_UNIX datagram."""
    import tempfile

    d = tempfile.mkdtemp(prefix="bench-hub-")
    env = {**os.environ, canhub.ENV_DIR: d}
    hub = subprocess.Popen([sys.executable, "-m", "proxgate.cli", "can-hub", "--channel",
                            "bench"], env=env, stderr=subprocess.DEVNULL)
    try:
        canhub.wait_for_hub("bench", Path(d) / "bench", timeout=10)
        kw = {"channel": "bench", "directory": str(Path(d) / "bench")}
        tx = can.Bus(interface="hub", **kw)
        rx = can.Bus(interface="hub", timestamps="local", **kw)  # its own receipt
        lat: list[float] = []

        def reader() -> None:
            while len(lat) < n:
                m = rx.recv(2.0)
                if m is None:
                    return
                lat.append(m.timestamp - struct.unpack("<d", m.data)[0])

        th = threading.Thread(target=reader)
        th.start()
        _stamp_loop(lambda b: tx.send(can.Message(arbitration_id=0x100, data=b,
                                                  is_extended_id=False)), n, period)
        th.join(10)
        tx.shutdown()
        rx.shutdown()
    finally:
        hub.terminate()
        hub.wait(10)
    # baseline: two connected datagram sockets, kernel receive stamp on the reader
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    b.setsockopt(socket.SOL_SOCKET, canhub.SO_TIMESTAMPNS, 1)
    base: list[float] = []

    def base_reader() -> None:
        b.settimeout(2.0)
        while len(base) < n:
            try:
                data, anc, _, _ = b.recvmsg(64, canhub.ANC_SIZE)
            except TimeoutError:
                return
            sec, nsec = canhub.TIMESPEC.unpack_from(anc[0][2])
            base.append(sec + nsec * 1e-9 - struct.unpack("<d", data)[0])

    th = threading.Thread(target=base_reader)
    th.start()
    _stamp_loop(a.send, n, period)
    th.join(10)
    a.close()
    b.close()
    hub_ms, base_ms = ms(lat), ms(base)
    return {"hub": hub_ms, "direct_datagram": base_ms,
            "hub_vs_direct_p50": round(hub_ms["p50_ms"] / base_ms["p50_ms"], 2)
            if base_ms.get("p50_ms") else None}


# ---------------------------------------------------------------------------------------
# The stack


def bench_stack(cfg, scenario, seconds: float, nice: int | None = None) -> dict:
    stack = realtime.Stack(cfg, scenario, nice=nice)
    try:
        stack.start()
        t0 = time.time()
        m0 = realtime.cpu_times()
        time.sleep(seconds)
        t1 = time.time()
        load = realtime.machine_load(m0, realtime.cpu_times())
        stack.check_alive()
    finally:
        stack.close()
    cap = stack.capture

    def window(kind):
        return [(t, m) for t, _, m in cap.items(kind)
                if isinstance(m.get("t_pub"), float) and t0 <= m["t_pub"] <= t1]

    prox = window("proximity")
    cmds = [m for _, m in window("cmd/joint_velocity")
            if isinstance(m.get("t_proximity"), float)]
    status = [m for _, m in window("robot/status")]
    by_rx: dict[float, list[dict]] = defaultdict(list)
    for _, m in prox:
        by_rx[m["t_rx"]].append(m)
    gateway = [m["t_pub"] - m["t_rx"] for _, m in prox]
    transport = [t_recv - m["t_pub"] for t_recv, m in prox]  # to this process
    to_ctrl, in_ctrl, e2e_newest = [], [], []
    for c in cmds:
        p = by_rx.get(c["t_proximity"])
        e2e_newest.append(c["t_pub"] - c["t_proximity"])
        if p and isinstance(c.get("t_proximity_arrival"), float):
            to_ctrl.append(c["t_proximity_arrival"] - p[0]["t_pub"])
            in_ctrl.append(c["t_pub"] - c["t_proximity_arrival"])
    # per frame: the first command that had taken it in (t_proximity never decreases)
    keys = [c["t_proximity"] for c in cmds]
    per_frame = []
    for _, m in prox:
        i = bisect.bisect_left(keys, m["t_rx"])
        if i < len(cmds):
            per_frame.append(cmds[i]["t_pub"] - m["t_rx"])
    seq_pub = {c["seq"]: c["t_pub"] for _, c in window("cmd/joint_velocity")}
    to_robot = []
    for s in status:
        g = s.get("guard") or {}
        if g.get("last_seq") in seq_pub and isinstance(g.get("t_last_valid"), float):
            to_robot.append(g["t_last_valid"] - seq_pub[g["last_seq"]])
    modes = [m.get("mode") for m in cmds]
    return {
        "seconds": round(t1 - t0, 2), "machine_load": load,
        "frames": len(prox), "commands": len(cmds),
        "run_fraction": round(modes.count("run") / max(1, len(modes)), 3),
        "hops": {
            "frame_rx_to_proximity_pub": ms(gateway),
            "proximity_pub_to_controller": ms(to_ctrl),
            "controller_receipt_to_cmd_pub": ms(in_ctrl),
            "cmd_pub_to_robot_receipt": ms(sorted(set(to_robot))),
        },
        "e2e_newest_frame_to_cmd": ms(e2e_newest),
        "e2e_every_frame_to_first_cmd": ms(per_frame),
        "baseline_proximity_pub_to_plain_subscriber": ms(transport),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--scenario", default="static-metal")
    ap.add_argument("--hub-frames", type=int, default=3000)
    ap.add_argument("--nice", type=int, default=None,
                    help="niceness of the stack's processes (negative: root only), as the "
                    "robot PC's real-time drop-ins; default: normal priority")
    args = ap.parse_args()
    info = machine_info()
    print("machine:", json.dumps(info), flush=True)
    hub = bench_hub(args.hub_frames)
    print(f"can-hub hop (board send -> gateway socket), {hub['hub']['n']} frames at 1 kHz: "
          f"p50 {hub['hub']['p50_ms']} ms  p99 {hub['hub']['p99_ms']} ms; bare AF_UNIX "
          f"datagram p50 {hub['direct_datagram']['p50_ms']} ms  p99 "
          f"{hub['direct_datagram']['p99_ms']} ms (hub / bare p50 = "
          f"{hub['hub_vs_direct_p50']}x)", flush=True)
    scenario = load_scenario(args.scenario)
    cfg = scenario_config(scenario, None, {})
    st = bench_stack(cfg, scenario, args.seconds, args.nice)
    st["nice"] = args.nice
    print(f"whole stack, {st['seconds']} s of {args.scenario}: {st['frames']} frames, "
          f"{st['commands']} commands (mode run {st['run_fraction']:.0%}); machine: "
          f"{st['machine_load']}")
    for name, h in st["hops"].items():
        print(f"  {name:<32} p50 {h.get('p50_ms')} ms  p99 {h.get('p99_ms')} ms  "
              f"(n {h['n']})")
    e, f, b = (st["e2e_newest_frame_to_cmd"], st["e2e_every_frame_to_first_cmd"],
               st["baseline_proximity_pub_to_plain_subscriber"])
    print(f"  end to end, newest frame -> cmd  p50 {e['p50_ms']} ms  p99 {e['p99_ms']} ms")
    print(f"  end to end, every frame -> cmd   p50 {f['p50_ms']} ms  p99 {f['p99_ms']} ms")
    print(f"  baseline: proximity -> a plain subscriber  p50 {b['p50_ms']} ms  p99 "
          f"{b['p99_ms']} ms (end to end / transport p50 = "
          f"{round(e['p50_ms'] / b['p50_ms'], 1) if b.get('p50_ms') else None}x)", flush=True)
    print(json.dumps({"benchmark": "bench_e2e", "machine": info, "hub": hub, "stack": st}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
