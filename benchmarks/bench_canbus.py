"""The can-hub against python-can's ``udp_multicast``, as the real-time stack uses a bus (issue 9).

    .venv/bin/python benchmarks/bench_canbus.py [--seconds 6] [--repeats 3]

Both buses in one run, in the same private network namespace, with the stack's own code
on them: the sender is ``proxgate firmware-sim``'s shell (``firmware_sim.cli.Shell``: the
firmware core's 11 boards at 100 Hz plus heartbeats, its receive thread with the command
filter), every frame's send time logged by a wrapper around ``bus.send``; the receivers
are two processes that open the bus as the gateway and the recorder do
(``gateway.canio.open_can``) and log every frame with their wall-clock receipt time
(after ``recv`` returned) and the frame's ``Message.timestamp``.  Phases, alternating the
buses:

    steady     11 boards x 100 Hz, two receivers: loss (frames logged as sent and never
               received, matched by id and data in order), latency send -> receipt
               p50/p99, what Message.timestamp is (taken when, relative to send/receipt)
    babble     the same plus a process sending one id as fast as it can: the other
               boards' loss and latency, the babbler's rate, drops counted where the bus
               counts them (hub: per client; udp: the socket's drop count in /proc/net/udp)
    kill-*     SIGKILL of the sender, of a receiver, of the hub (hub only: udp_multicast
               has no central process) at 2 s, the process started again at 3 s: what the
               others see (the gap in receipts, send errors, whether the hub noticed),
               and whether and how fast the bus carries frames again

udp_multicast sends to a multicast group by the host's routing table and joins it on the
interface that table names (python-can sets neither IP_MULTICAST_IF nor the join's
interface), so on a host with a default route its traffic leaves by that interface.  The
benchmark therefore never opens it in the host's namespace: it records the host's route
for the group (``ip route get``, which sends nothing), then re-runs itself under
``unshare -n`` (``-rn`` when not root), checks that the namespace holds only ``lo``, and
adds the route ``224.0.0.0/4 dev lo`` that python-can's bus needs there.  The hub (AF_UNIX
only) runs in the same namespace so that both share the conditions.  Prints the machine,
p50/p99 per bus and the ratio udp_multicast / hub, and one JSON object on the last line.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import resource
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
from _machine import cpu_model  # noqa: E402  (benchmarks/ is on sys.path)

GROUP = "239.74.163.2"           # python-can's DEFAULT_GROUP_IPv4
PORT = 43113                     # python-can's default port
GROUP6 = "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173"  # python-can's default channel
HUB_CHANNEL = "bench"
BABBLE_ID = 0x10F                # a data id no board of the config has
BUSES = {"hub": f"hub:{HUB_CHANNEL}", "udp_multicast": f"udp_multicast:{GROUP}"}
ROLE_READY = "ready"


# ---------------------------------------------------------------------------------------
# Helpers


def machine_info() -> dict[str, Any]:
    from importlib.metadata import version

    return {"cpu": cpu_model(platform.processor()), "cores": os.cpu_count(),
            "python": platform.python_version(), "platform": platform.platform(),
            "python-can": version("python-can"),
            "loadavg": [round(x, 2) for x in os.getloadavg()]}


def pct(a: list[float], scale: float = 1e3) -> dict[str, Any]:
    x = np.asarray(a, dtype=float) * scale
    if x.size == 0:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None, "n": 0}
    return {"p50_ms": round(float(np.percentile(x, 50)), 3),
            "p99_ms": round(float(np.percentile(x, 99)), 3),
            "max_ms": round(float(x.max()), 3), "n": int(x.size)}


def cpu_self() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def cpu_of(pid: int) -> float | None:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def udp_drops(sock_fd: int) -> int | None:
    """The kernel's drop count of one UDP socket (the last column of /proc/net/udp)."""
    try:
        inode = os.readlink(f"/proc/self/fd/{sock_fd}").strip("socket:[]")
        for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
            f = line.split()
            if f[9] == inode:
                return int(f[-1])
    except (OSError, IndexError, ValueError):
        pass
    return None


def interfaces() -> list[str]:
    """Network interfaces of this process' namespace (netlink: /sys may be the host's)."""
    return sorted(name for _, name in socket.if_nameindex())


# ---------------------------------------------------------------------------------------
# Roles (child processes)


class _RecordingBus:
    """A python-can bus whose successful sends are logged with the wall time before send."""

    def __init__(self, bus: Any):
        self._bus = bus
        self.log: list[tuple[int, str, float]] = []

    def send(self, msg: Any, timeout: float | None = None) -> None:
        t = time.time()
        self._bus.send(msg, timeout=timeout)
        self.log.append((msg.arbitration_id, bytes(msg.data).hex(), t))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


def _split(spec: str) -> tuple[str, str]:
    iface, _, chan = spec.partition(":")
    return iface, chan


def role_sender(a: argparse.Namespace) -> None:
    from firmware_sim.cli import Shell, build_firmware, open_bus
    from proxgate import config as cfgmod
    from proxgate.common import StopFlag

    iface, chan = _split(a.bus)
    cfg = cfgmod.load(None, {"can": {"interface": iface, "channel": chan}})
    fw = build_firmware(cfg, list(cfg.board_ids), 0, [], None)
    bus = _RecordingBus(open_bus(cfg))
    shell = Shell(fw, bus, log=io.StringIO())  # type: ignore[arg-type]
    stop = StopFlag().install()
    print(ROLE_READY, flush=True)
    try:
        shell.run(stop, a.duration)
    finally:
        Path(a.out).write_text(json.dumps({
            "sent": bus.log, "tx_errors": shell.tx_errors, "cpu_s": cpu_self()}))
        bus.shutdown()


def role_receiver(a: argparse.Namespace) -> None:
    from gateway.canio import open_can
    from proxgate.common import StopFlag
    from proxgate.config import CanConfig

    iface, chan = _split(a.bus)
    cio = open_can(CanConfig(interface=iface, channel=chan), ids=())
    stop = StopFlag().install()
    rec: list[tuple[int, str, float, float]] = []
    babble = 0
    errors = 0
    print(ROLE_READY, flush=True)
    end = time.monotonic() + a.duration
    while not stop.is_set() and time.monotonic() < end:
        try:
            frames = cio.recv(0.1)
        except Exception:  # noqa: BLE001 - a bus error is a finding, counted
            errors += 1
            time.sleep(0.01)
            continue
        t = time.time()
        for m in frames:
            if m.arbitration_id == BABBLE_ID:
                babble += 1
            else:
                rec.append((m.arbitration_id, bytes(m.data).hex(), t, m.timestamp))
    bus = getattr(cio, "bus", None)
    drops = udp_drops(bus.fileno()) if iface == "udp_multicast" and bus is not None else None
    Path(a.out).write_text(json.dumps({"rec": rec, "babble": babble, "errors": errors,
                                       "kernel_drops": drops, "cpu_s": cpu_self()}))
    cio.close()


def role_babbler(a: argparse.Namespace) -> None:
    import can

    from proxgate.common import StopFlag

    iface, chan = _split(a.bus)
    bus = can.Bus(interface=iface, channel=chan)
    m = can.Message(arbitration_id=BABBLE_ID, data=bytes(range(8)), is_extended_id=False)
    stop = StopFlag().install()
    sent = errors = 0
    print(ROLE_READY, flush=True)
    t0 = time.monotonic()
    while not stop.is_set() and time.monotonic() - t0 < a.duration:
        try:
            bus.send(m, timeout=0.01)
            sent += 1
        except can.CanError:
            errors += 1
    dt = time.monotonic() - t0
    Path(a.out).write_text(json.dumps({"sent": sent, "errors": errors, "seconds": dt,
                                       "cpu_s": cpu_self()}))
    bus.shutdown()


ROLES = {"sender": role_sender, "receiver": role_receiver, "babbler": role_babbler}


# ---------------------------------------------------------------------------------------
# Orchestration (inside the namespace)


class Proc:
    def __init__(self, role: str, bus: str, duration: float, workdir: Path, tag: str,
                 env: dict[str, str]):
        self.out = workdir / f"{tag}.json"
        self.out.unlink(missing_ok=True)
        self.p = subprocess.Popen(
            [sys.executable, __file__, "--role", role, "--bus", bus, "--duration",
             str(duration), "--out", str(self.out), "--tag", tag],
            stdout=subprocess.PIPE, stderr=open(workdir / f"{tag}.log", "w"), text=True,
            env=env)
        self.t_start = time.time()
        self.t_ready = 0.0
        self.log = workdir / f"{tag}.log"

    def wait_ready(self) -> Proc:
        line = self.p.stdout.readline().strip() if self.p.stdout else ""
        if line != ROLE_READY:
            self.p.kill()
            raise RuntimeError(f"{self.out.stem} did not start: {self.log.read_text()[-2000:]}")
        self.t_ready = time.time()
        return self

    def kill(self) -> float:
        t = time.time()
        self.p.kill()
        self.p.wait(10)
        return t

    def stop(self, timeout: float = 15.0) -> dict[str, Any] | None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
        try:
            self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait(5)
        try:
            return json.loads(self.out.read_text())
        except (OSError, ValueError):
            return None


class Hub:
    def __init__(self, env: dict[str, str], workdir: Path):
        from proxgate import canhub

        self.env, self.workdir = env, workdir
        self.p = subprocess.Popen([sys.executable, "-m", "proxgate.cli", "can-hub", "--channel",
                                   HUB_CHANNEL, "--status-every", "0"], env=env,
                                  stderr=open(workdir / "hub.log", "a"))
        canhub.wait_for_hub(HUB_CHANNEL, Path(env[canhub.ENV_DIR]) / HUB_CHANNEL, 15)
        self.t_up = time.time()

    def stats(self) -> dict[str, Any] | None:
        from proxgate import canhub

        try:
            return canhub.query_stats(HUB_CHANNEL, Path(self.env[canhub.ENV_DIR]) / HUB_CHANNEL)
        except (OSError, TimeoutError):
            return None

    def stop(self) -> float | None:
        cpu = cpu_of(self.p.pid)
        self.p.terminate()
        try:
            self.p.wait(10)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait(5)
        return cpu


def match(sent: list, rec: list, t0: float = -1e18) -> tuple[int, list, list, list]:
    """Frames of ``sent`` (id, data, t) found in ``rec`` (id, data, t_rx, ts), in order per
    id, among those sent before each receipt: (matched, t_rx - t_send, ts - t_send,
    t_rx - ts).  Frames received before ``t0`` are left out."""
    by_id: dict[int, list[tuple[str, float]]] = {}
    for i, d, t in sent:
        by_id.setdefault(i, []).append((d, t))
    pos = dict.fromkeys(by_id, 0)
    lat, ts_send, rx_ts = [], [], []
    n = 0
    for i, d, t_rx, ts in rec:
        lst = by_id.get(i)
        if lst is None or t_rx < t0:
            continue
        k = pos[i]
        while k < len(lst) and lst[k][1] <= t_rx and lst[k][0] != d:
            k += 1  # a frame sent and not received (lost)
        if k == len(lst) or lst[k][1] > t_rx:
            continue  # not a frame of this sender: left unmatched
        pos[i] = k + 1
        t_send = lst[k][1]
        n += 1
        lat.append(t_rx - t_send)
        ts_send.append(ts - t_send)
        rx_ts.append(t_rx - ts)
    return n, lat, ts_send, rx_ts


def receiver_summary(sent: list, res: dict[str, Any] | None, t0: float = -1e18,
                     t1: float = 1e18) -> dict[str, Any]:
    """Loss and latency of the frames sent between t0 and t1 at one receiver."""
    if res is None:
        return {"error": "no result (process died?)"}
    window = [s for s in sent if t0 <= s[2] <= t1]
    n, lat, ts_send, rx_ts = match(window, res["rec"], t0)
    stamped = sum(1 for r in res["rec"] if r[3] and r[3] > 0)
    return {"sent": len(window), "received": n, "lost": len(window) - n,
            "loss_pct": round(100.0 * (len(window) - n) / max(1, len(window)), 4),
            "latency": pct(lat), "timestamp_available":
            round(stamped / max(1, len(res["rec"])), 4),
            "stamp_minus_send": pct(ts_send), "receipt_minus_stamp": pct(rx_ts),
            "babble_received": res["babble"], "kernel_drops": res["kernel_drops"],
            "recv_errors": res["errors"], "cpu_s": round(res["cpu_s"], 3)}


def run_phase(bus: str, seconds: float, workdir: Path, env: dict[str, str], *,
              babble: bool = False, kill: str | None = None) -> dict[str, Any]:
    """One phase on one bus; ``kill``: 'sender', 'receiver' or 'hub' at 2 s, back at 3 s."""
    spec = BUSES[bus]
    hub = Hub(env, workdir) if bus == "hub" else None
    forever = 3600.0  # receivers and babbler run until SIGTERM
    out: dict[str, Any] = {}
    try:
        rx = {n: Proc("receiver", spec, forever, workdir, f"{bus}-{n}", env)
              for n in ("gateway", "recorder")}
        bab = Proc("babbler", spec, forever, workdir, f"{bus}-babbler", env) if babble else None
        for p in (*rx.values(), bab):
            if p is not None:
                p.wait_ready()
        # a killed process takes seconds to start again on a loaded machine: then the sender
        # runs until 3 s after the restarted process is ready
        snd = Proc("sender", spec, forever if kill else seconds, workdir, f"{bus}-sender",
                   env).wait_ready()
        t_begin = snd.t_ready
        events: dict[str, float] = {}
        extra: dict[str, Any] = {}
        if kill:
            time.sleep(max(0.0, t_begin + 2.0 - time.time()))
            if kill == "sender":
                events["killed"] = snd.kill()
            elif kill == "receiver":
                events["killed"] = rx["recorder"].kill()
            elif kill == "hub" and hub is not None:
                events["killed"] = time.time()
                hub.p.kill()
                hub.p.wait(5)
            time.sleep(max(0.0, t_begin + 3.0 - time.time()))
            if hub is not None and kill != "hub":
                st = hub.stats()  # did the hub notice the dead client?
                extra["hub_clients_after_kill"] = (
                    None if st is None else [c["name"] for c in st["clients"]])
                extra["hub_clients_gone"] = None if st is None else st.get("clients_gone")
            events["restart"] = time.time()
            if kill == "sender":
                snd = Proc("sender", spec, forever, workdir, f"{bus}-sender2",
                           env).wait_ready()
                events["restarted_ready"] = snd.t_ready
            elif kill == "receiver":
                rx["recorder2"] = Proc("receiver", spec, forever, workdir,
                                       f"{bus}-recorder2", env).wait_ready()
                events["restarted_ready"] = rx["recorder2"].t_ready
            elif kill == "hub" and hub is not None:
                hub = Hub(env, workdir)
                events["restarted_ready"] = hub.t_up
        if kill:
            time.sleep(max(0.0, events["restarted_ready"] + 3.0 - time.time()))
        else:
            snd.p.wait(seconds + 60)
        sres = snd.stop()
        time.sleep(0.5)  # let the last frames arrive
        hub_stats = hub.stats() if hub is not None else None
        bres = bab.stop() if bab is not None else None
        rres = {n: p.stop() for n, p in rx.items()}
        if kill == "receiver":
            rres.pop("recorder")  # SIGKILLed: no result
        sent = sres["sent"] if sres else []
        out = {"bus": bus, "sender": {"frames": len(sent),
                                      "tx_errors": sres["tx_errors"] if sres else None,
                                      "cpu_s": round(sres["cpu_s"], 3) if sres else None}}
        if sent:
            span = sent[-1][2] - sent[0][2]
            out["sender"]["rate_fps"] = round(len(sent) / max(span, 1e-9), 1)
        if bres is not None:
            out["babbler"] = {"sent": bres["sent"], "errors": bres["errors"],
                              "rate_fps": round(bres["sent"] / max(bres["seconds"], 1e-9)),
                              "cpu_s": round(bres["cpu_s"], 3)}
        if kill:
            out["events"] = {k: round(v - t_begin, 3) for k, v in events.items()}
            out.update(extra)
            out["receivers"] = {n: kill_summary(r, events, sent, kill, n)
                                for n, r in rres.items()}
        else:
            out["receivers"] = {n: receiver_summary(sent, r) for n, r in rres.items()}
        if hub_stats is not None:
            out["hub"] = {"dropped": hub_stats.get("dropped"),
                          "clients": {c["name"]: {"dropped": c["dropped"], "rx": c["rx"],
                                                  "tx": c["tx"]}
                                      for c in hub_stats["clients"]}}
    finally:
        if hub is not None:
            cpu = hub.stop()
            if out:
                out.setdefault("hub", {})["cpu_s"] = None if cpu is None else round(cpu, 3)
    return out


def kill_summary(res: dict[str, Any] | None, events: dict[str, float], sent: list,
                 kill: str, name: str) -> dict[str, Any]:
    if res is None:
        return {"error": "no result"}
    times = sorted(r[2] for r in res["rec"])
    # r: the restarted process is ready (its bus open; the hub answering)
    k, r = events["killed"], events["restarted_ready"]
    before = [t for t in times if t <= k]
    after = [t for t in times if t > r]
    gaps = np.diff(times) if len(times) > 1 else np.array([0.0])
    d: dict[str, Any] = {
        "frames": len(times),
        "longest_gap_s": round(float(gaps.max()), 3),
        "last_frame_before_kill_s": round(k - before[-1], 4) if before else None,
        "frames_between_kill_and_restart": sum(1 for t in times if k < t <= r),
        "first_frame_after_restart_s": round(after[0] - r, 3) if after else None,
        "recovered": bool(after), "recv_errors": res["errors"]}
    if kill != "sender" and sent:
        # the restarted receiver: the frames sent once it was ready
        t0 = events["restarted_ready"] if name == "recorder2" else -1e18
        s = receiver_summary(sent, res, t0=t0)
        d.update({"sent": s["sent"], "lost": s["lost"], "latency": s["latency"]})
    return d


def udp_behaviour() -> dict[str, Any]:
    """What python-can's udp_multicast bus does here (inside the lo-only namespace)."""
    import can
    import msgpack

    a = can.Bus(interface="udp_multicast", channel=GROUP)
    b = can.Bus(interface="udp_multicast", channel=GROUP)
    try:
        bound = a._multicast._socket.getsockname()
        a.send(can.Message(arbitration_id=0x123, data=b"own", is_extended_id=False))
        got_b, got_a = b.recv(1.0), a.recv(0.5)
        # a plain unicast datagram to the port, from any local process (any host that
        # reaches the port): python-can takes it as a frame
        u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        u.sendto(msgpack.packb({"arbitration_id": 0x7FF, "data": b"inject",
                                "is_extended_id": False, "timestamp": 0.0},
                               use_bin_type=True), ("127.0.0.1", PORT))
        u.close()
        inj = [m for m in (a.recv(0.5), b.recv(0.5)) if m is not None]
        return {"bound_to": f"{bound[0]}:{bound[1]}",
                "other_bus_received": got_b is not None,
                "sender_receives_own_frame": got_a is not None,
                "own_frame_is_rx": bool(got_a.is_rx) if got_a is not None else None,
                "unicast_datagram_taken_as_frame": any(m.arbitration_id == 0x7FF
                                                       for m in inj)}
    finally:
        a.shutdown()
        b.shutdown()


def capacity(bus: str, env: dict[str, str], workdir: Path, n: int = 20000) -> dict[str, Any]:
    """Frames a receiver that does not read keeps (a stalled gateway), opened as the
    gateway opens it (hub: HubBus' default 4 MiB; udp_multicast: the kernel's default
    SO_RCVBUF, which python-can does not set), and how long that is at 11 x 100 Hz."""
    import can

    hub = Hub(env, workdir) if bus == "hub" else None
    iface, chan = _split(BUSES[bus])
    try:
        rx = can.Bus(interface=iface, channel=chan)
        tx = can.Bus(interface=iface, channel=chan)
        m = can.Message(arbitration_id=0x101, data=bytes(range(8)), is_extended_id=False)
        errors = 0
        for _ in range(n):
            try:
                tx.send(m, timeout=1.0)
            except can.CanError:
                errors += 1
        time.sleep(1.0)  # the hub forwards what it has
        kept = 0
        while rx.recv(0.5) is not None:
            kept += 1
        tx.shutdown()
        rx.shutdown()
    finally:
        if hub is not None:
            hub.stop()
    return {"sent": n - errors, "kept": kept,
            "seconds_at_1100_fps": round(kept / 1100.0, 3)}


def hub_access(env: dict[str, str], workdir: Path) -> dict[str, Any]:
    from proxgate import canhub

    h = Hub(env, workdir)
    try:
        p = Path(env[canhub.ENV_DIR]) / HUB_CHANNEL
        return {"dir_mode": oct(stat.S_IMODE(p.stat().st_mode)),
                "socket_mode": oct(stat.S_IMODE((p / canhub.SOCKET_NAME).stat().st_mode)),
                "address_family": "AF_UNIX"}
    finally:
        h.stop()


def ratio(u: float | None, h: float | None) -> float | None:
    if u is None or h is None or h == 0:
        return None
    return round(u / h, 3)


def summarize(phases: list[dict[str, Any]], kind: str) -> dict[str, Any]:
    """Per bus: pooled loss, median over repeats of each receiver's p50/p99."""
    out: dict[str, Any] = {}
    for bus in BUSES:
        ps = [p for p in phases if p["bus"] == bus]
        rs = [r for p in ps for r in p["receivers"].values() if "sent" in r]

        def med(key: str, sub: str, rs: list = rs) -> float | None:
            v = [r[key][sub] for r in rs if r[key][sub] is not None]
            return float(np.median(v)) if v else None

        sent = sum(r["sent"] for r in rs)
        lost = sum(r["lost"] for r in rs)
        out[bus] = {
            "repeats": len(ps), "frames_sent_x_receivers": sent, "lost": lost,
            "loss_pct": round(100.0 * lost / max(1, sent), 4),
            "latency_p50_ms": med("latency", "p50_ms"),
            "latency_p99_ms": med("latency", "p99_ms"),
            "latency_max_ms": max((r["latency"]["max_ms"] for r in rs
                                   if r["latency"]["max_ms"] is not None), default=None),
            "stamp_minus_send_p50_ms": med("stamp_minus_send", "p50_ms"),
            "receipt_minus_stamp_p50_ms": med("receipt_minus_stamp", "p50_ms"),
            "timestamp_available": min(r["timestamp_available"] for r in rs),
            "receiver_cpu_s": float(np.median([r["cpu_s"] for r in rs])),
            "sender_cpu_s": float(np.median([p["sender"]["cpu_s"] for p in ps])),
            "sender_rate_fps": float(np.median([p["sender"].get("rate_fps", 0.0)
                                                for p in ps])),
            "hub_cpu_s": (float(np.median([p["hub"]["cpu_s"] for p in ps]))
                          if bus == "hub" else 0.0)}
        if kind == "babble":
            out[bus]["babbler_rate_fps"] = float(np.median([p["babbler"]["rate_fps"]
                                                            for p in ps]))
            out[bus]["babble_received_per_receiver"] = int(np.median(
                [r["babble_received"] for r in rs]))
            out[bus]["drops_counted"] = (
                sum(c["dropped"] for p in ps for c in p["hub"]["clients"].values())
                if bus == "hub" else sum(r["kernel_drops"] or 0 for r in rs))
    u, h = out["udp_multicast"], out["hub"]
    out["ratio_udp_over_hub"] = {k: ratio(u[k], h[k]) for k in
                                 ("latency_p50_ms", "latency_p99_ms", "receiver_cpu_s")}
    return out


def inner(a: argparse.Namespace) -> dict[str, Any]:
    names = interfaces()
    if names != ["lo"]:
        raise SystemExit(f"bench_canbus: refusing to send multicast: this network namespace "
                         f"has {names}, not only lo")
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    import can

    try:  # a namespace with only lo has no route for the group: python-can's bus fails
        can.Bus(interface="udp_multicast", channel=GROUP).shutdown()
        without_route = "opens"
    except can.CanError as e:
        without_route = f"{type(e).__name__}: {e}"
    subprocess.run(["ip", "route", "add", "224.0.0.0/4", "dev", "lo"], check=True)
    route = subprocess.run(["ip", "route", "get", GROUP], capture_output=True,
                           text=True).stdout.split("\n")[0].strip()
    if " dev lo" not in route:
        raise SystemExit(f"bench_canbus: the group's route is not lo: {route}")
    workdir = Path(tempfile.mkdtemp(prefix="bench-canbus-"))
    env = {**os.environ, "PROXGATE_CANHUB_DIR": str(workdir / "hub")}
    res: dict[str, Any] = {"namespace_interfaces": names,
                           "udp_without_multicast_route": without_route,
                           "route_in_namespace": route}
    try:
        res["udp_behaviour"] = udp_behaviour()
        res["hub_access"] = hub_access(env, workdir)
        os.environ["PROXGATE_CANHUB_DIR"] = env["PROXGATE_CANHUB_DIR"]
        res["stalled_receiver"] = {bus: capacity(bus, env, workdir) for bus in BUSES}
        print("stalled receiver:", json.dumps(res["stalled_receiver"]), flush=True)
        steady, babble = [], []
        for i in range(a.repeats if "load" in a.phases else 0):
            order = list(BUSES) if i % 2 == 0 else list(reversed(BUSES))
            for bus in order:
                steady.append(run_phase(bus, a.seconds, workdir, env))
                print(f"steady {bus} #{i + 1}: " + json.dumps(
                    {n: {k: r[k] for k in ("lost", "latency")}
                     for n, r in steady[-1]["receivers"].items()}), flush=True)
            for bus in order:
                babble.append(run_phase(bus, a.seconds, workdir, env, babble=True))
                print(f"babble {bus} #{i + 1}: babbler {babble[-1]['babbler']['rate_fps']} "
                      "frames/s; " + json.dumps(
                          {n: {k: r[k] for k in ("lost", "latency", "babble_received")}
                           for n, r in babble[-1]["receivers"].items()}), flush=True)
        kills = []
        cases = (("hub", "sender"), ("udp_multicast", "sender"), ("hub", "receiver"),
                 ("udp_multicast", "receiver"), ("hub", "hub"))
        for bus, kill in cases if "kill" in a.phases else ():
            kills.append({"kill": kill, **run_phase(bus, a.seconds, workdir, env, kill=kill)})
            print(f"kill {kill} on {bus}: " + json.dumps(kills[-1]), flush=True)
        if steady:
            res.update({"steady": summarize(steady, "steady"),
                        "babble": summarize(babble, "babble"),
                        "steady_runs": steady, "babble_runs": babble})
        res["kill"] = kills
    finally:
        if not a.keep:
            shutil.rmtree(workdir, ignore_errors=True)
    return res


# ---------------------------------------------------------------------------------------
# Outside the namespace


def host_route() -> dict[str, Any]:
    """Where udp_multicast's traffic would go on this host, found without sending."""
    out: dict[str, Any] = {"interfaces": interfaces()}
    for fam, grp, cmd in ((socket.AF_INET, GROUP, ["ip", "route", "get", GROUP]),
                          (socket.AF_INET6, GROUP6, ["ip", "-6", "route", "get", GROUP6])):
        r = subprocess.run(cmd, capture_output=True, text=True)
        out[grp] = (r.stdout or r.stderr).split("\n")[0].strip()
        s = socket.socket(fam, socket.SOCK_DGRAM)
        try:
            s.connect((grp, PORT))  # UDP connect picks the route and source; sends nothing
            out[grp + " source"] = s.getsockname()[0]
        except OSError as e:
            out[grp + " source"] = f"{e}"
        finally:
            s.close()
    return out


def print_report(res: dict[str, Any]) -> None:
    print("machine:", json.dumps(res["machine"]))
    print("host route for python-can's default groups (nothing sent):",
          json.dumps(res["host_route"]))
    print("in the private namespace:", json.dumps(
        {k: res[k] for k in ("namespace_interfaces", "udp_without_multicast_route",
                             "route_in_namespace", "udp_behaviour", "hub_access",
                             "stalled_receiver")}))
    for kind in ("steady", "babble"):
        if kind not in res:
            continue
        s = res[kind]
        print(f"\n{kind}: 11 boards x 100 Hz" + (" + one babbling sender" if kind == "babble"
                                                 else "") + ", two receivers")
        print(f"  {'bus':14s} {'loss %':>8s} {'lost':>6s} {'p50 ms':>8s} {'p99 ms':>8s} "
              f"{'max ms':>8s} {'stamp-send':>10s} {'rx cpu s':>8s} {'hub cpu s':>9s}")
        for bus in BUSES:
            b = s[bus]
            cols = [(b["loss_pct"], 8, 3), (b["lost"], 6, 0), (b["latency_p50_ms"], 8, 3),
                    (b["latency_p99_ms"], 8, 3), (b["latency_max_ms"], 8, 2),
                    (b["stamp_minus_send_p50_ms"], 10, 3), (b["receiver_cpu_s"], 8, 2),
                    (b["hub_cpu_s"], 9, 2)]
            print(f"  {bus:14s} " + " ".join(
                f"{'-':>{w}s}" if v is None else f"{v:{w}.{d}f}" for v, w, d in cols))
            print(f"  {'':14s} the 11 boards sent {b['sender_rate_fps']:.0f} frames/s "
                  "(firmware-sim's shell; 1100 due)")
            if kind == "babble":
                print(f"  {'':14s} babbler {b['babbler_rate_fps']:.0f} frames/s, "
                      f"{b['babble_received_per_receiver']} received per receiver, "
                      f"drops counted {b['drops_counted']}")
        print("  ratio udp_multicast / hub:", json.dumps(s["ratio_udp_over_hub"]))
    print("\nprocess deaths (SIGKILL at 2 s, started again at 3 s; 'first frame' counts from "
          "the restarted process being ready):")
    for k in res["kill"]:
        rx = {n: {x: r.get(x) for x in ("longest_gap_s", "frames_between_kill_and_restart",
                                        "first_frame_after_restart_s", "recovered", "lost")}
              for n, r in k["receivers"].items()}
        print(f"  {k['kill']:9s} {k['bus']:14s} sender tx_errors {k['sender']['tx_errors']}; "
              f"hub saw clients {k.get('hub_clients_after_kill')}; {json.dumps(rx)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=6.0, help="per phase (default 6)")
    ap.add_argument("--repeats", type=int, default=3, help="steady and babble phases per bus")
    ap.add_argument("--keep", action="store_true", help="keep the processes' logs")
    ap.add_argument("--save", metavar="FILE", help="also write every run's figures there")
    ap.add_argument("--phases", default="load,kill",
                    help="load (steady and babble), kill, or both (default load,kill)")
    ap.add_argument("--role", choices=sorted(ROLES), help=argparse.SUPPRESS)
    ap.add_argument("--bus", help=argparse.SUPPRESS)
    ap.add_argument("--duration", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--tag", help=argparse.SUPPRESS)
    ap.add_argument("--inner", metavar="FILE", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role:
        sys.argv[0] = a.tag  # the name a hub client registers with
        ROLES[a.role](a)
        return
    if a.inner:
        res = inner(a)
        Path(a.inner).write_text(json.dumps(res))
        return
    try:
        import msgpack  # noqa: F401
    except ImportError:
        raise SystemExit("bench_canbus: python-can's udp_multicast needs msgpack (the test "
                         "extra of pyproject.toml): .venv/bin/pip install msgpack") from None
    res: dict[str, Any] = {"machine": machine_info(), "host_route": host_route()}
    with tempfile.TemporaryDirectory(prefix="bench-canbus-ns-") as d:
        out = Path(d) / "inner.json"
        unshare = ["unshare", "-n"] if os.geteuid() == 0 else ["unshare", "-rn"]
        argv = [*unshare, sys.executable, __file__, "--inner", str(out), "--seconds",
                str(a.seconds), "--repeats", str(a.repeats), "--phases", a.phases]
        argv += ["--keep"] if a.keep else []
        r = subprocess.run(argv)
        if r.returncode != 0 or not out.exists():
            raise SystemExit(f"bench_canbus: the namespace run failed ({r.returncode}); "
                             "it needs root or unprivileged user namespaces (unshare -rn)")
        res.update(json.loads(out.read_text()))
    res["machine"]["loadavg_after"] = [round(x, 2) for x in os.getloadavg()]
    if a.save:
        Path(a.save).write_text(json.dumps(res, indent=1))
    print_report(res)
    print(json.dumps({k: v for k, v in res.items() if k not in ("steady_runs", "babble_runs")}))


if __name__ == "__main__":
    main()
