"""proxgate.canhub: the userspace CAN bus for processes on one host (AF_UNIX datagrams).

Many clients, order per sender, no loss in 20k frames/s bursts with enlarged buffers (and
exactly counted loss with a small one), client and hub restarts, every flag round trip,
hub-side filters, malformed datagrams counted and dropped, the ``proxgate can-hub``
command, and an unmodified proxgate shell (firmware-sim) on ``--can hub:NAME``.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
from collections import defaultdict
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.codec import DATA_BASE
from proxgate import canhub
from proxgate.canhub import Hub, HubBus, query_stats, wait_for_hub

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def hubdir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Every hub and bus of the test (and its subprocesses) under tmp_path."""
    d = tmp_path / "hubs"
    monkeypatch.setenv(canhub.ENV_DIR, str(d))
    return d


@pytest.fixture
def hub(hubdir: Path):
    with Hub("t") as h:
        yield h


def bus(channel: str = "t", **kw) -> HubBus:
    b = can.Bus(interface="hub", channel=channel, **kw)
    assert isinstance(b, HubBus)
    return b


def frame(i: int, sender: int = 0, arb: int = 0x100) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=False,
                       data=struct.pack("<IHxx", i, sender))


def drain(b: can.BusABC, idle: float = 0.3) -> list[can.Message]:
    out = []
    while (m := b.recv(idle)) is not None:
        out.append(m)
    return out


class Reader(threading.Thread):
    def __init__(self, b: can.BusABC):
        super().__init__(daemon=True)
        self.bus = b
        self.msgs: list[can.Message] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            m = self.bus.recv(0.05)
            if m is not None:
                self.msgs.append(m)

    def finish(self, idle: float = 0.5) -> list[can.Message]:
        n = -1
        while n != len(self.msgs):  # until nothing new for `idle`
            n = len(self.msgs)
            time.sleep(idle)
        self.stop.set()
        self.join(2)
        return self.msgs


def test_interface_is_registered_with_python_can(hub: Hub) -> None:
    assert "hub" in can.interfaces.VALID_INTERFACES
    with bus() as b:
        assert b.channel_info == "can-hub t"
        assert {"interface": "hub", "channel": "t"} in can.detect_available_configs("hub")


def test_many_clients_every_frame_to_every_other_client_in_order_per_sender(hub: Hub) -> None:
    n_clients, n_frames = 6, 300
    buses = [bus(name=f"c{i}") for i in range(n_clients)]
    readers = [Reader(b) for b in buses]
    for r in readers:
        r.start()
    senders = [threading.Thread(target=lambda b=b, k=k: [b.send(frame(i, k))
                                                         for i in range(n_frames)])
               for k, b in enumerate(buses)]
    for s in senders:
        s.start()
    for s in senders:
        s.join(10)
    try:
        for k, r in enumerate(readers):
            got = r.finish(0.3)
            per: dict[int, list[int]] = defaultdict(list)
            for m in got:
                i, sender = struct.unpack("<IHxx", m.data)
                per[sender].append(i)
            assert k not in per, "a client got its own frames back"
            assert set(per) == set(range(n_clients)) - {k}
            for sender, seq in per.items():
                assert seq == list(range(n_frames)), f"client {k} from {sender}: order/loss"
        st_ = hub.stats()
        assert st_["frames_in"] == n_clients * n_frames
        assert st_["frames_out"] == n_clients * n_frames * (n_clients - 1)
        assert st_["dropped"] == 0 and st_["malformed_total"] == 0
    finally:
        for b in buses:
            b.shutdown()


def _bursts(sender: can.BusABC, n: int, burst: int, period: float) -> float:
    """``n`` frames in bursts of ``burst`` back-to-back frames every ``period`` s; the
    average rate achieved."""
    t0 = time.perf_counter()
    for i in range(n):
        sender.send(frame(i))
        if (i + 1) % burst == 0:
            lag = t0 + (i + 1) / burst * period - time.perf_counter()
            if lag > 0:
                time.sleep(lag)
    return n / (time.perf_counter() - t0)


@pytest.fixture
def hub_process(hubdir: Path):
    """``proxgate can-hub`` in its own process, as in the real-time stack."""
    p = subprocess.Popen([sys.executable, "-m", "proxgate.cli", "can-hub", "--channel", "t"],
                         stderr=subprocess.DEVNULL, env=os.environ.copy())
    try:
        wait_for_hub("t", timeout=10)
        yield p
    finally:
        p.terminate()
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def test_no_loss_in_20k_frames_per_second_bursts_with_an_enlarged_buffer(
        hub_process: subprocess.Popen) -> None:
    """20 bursts of 1000 back-to-back frames, one every 50 ms (20k frames/s), through a
    hub process: a reader with a 16 MiB buffer gets every frame, in order."""
    sender = bus(name="sender")
    big = bus(name="big", receive_buffer_bytes=16 << 20)
    reader = Reader(big)
    reader.start()
    try:
        rate = _bursts(sender, 20_000, 1000, 0.05)
        got = reader.finish()
        seq = [struct.unpack("<I", m.data[:4])[0] for m in got]
        me = next(c for c in query_stats("t")["clients"] if c["name"] == "big")
        assert me["dropped"] == 0, f"{me['dropped']} dropped at {rate:.0f} frames/s"
        assert seq == list(range(20_000))
        assert me["tx"] == 20_000
    finally:
        sender.shutdown()
        big.shutdown()


def test_frames_carry_their_bus_time_even_when_the_hub_is_late(
        hub_process: subprocess.Popen) -> None:
    """The hub stamps each frame with the kernel's receive time at the hub (when it was
    sent), so a hub that is late to forward (here: stopped for 0.15 s) delays frames but
    does not bunch their stamps; ``timestamps="local"`` shows the delay instead."""
    sender = bus(name="sender")
    on_bus = Reader(bus(name="bus"))
    local = Reader(bus(name="local", timestamps="local"))
    on_bus.start()
    local.start()
    try:
        sent = []
        t0 = time.perf_counter()
        for i in range(300):  # 1 kHz
            if i == 100:
                hub_process.send_signal(signal.SIGSTOP)
                threading.Timer(0.15, hub_process.send_signal, (signal.SIGCONT,)).start()
            t = time.time()
            sender.send(can.Message(arbitration_id=0x100, is_extended_id=False,
                                    data=struct.pack("<d", t)))
            sent.append(t)
            lag = t0 + (i + 1) * 0.001 - time.perf_counter()
            if lag > 0:
                time.sleep(lag)
        got_bus, got_local = on_bus.finish(), local.finish()
        assert len(got_bus) == len(got_local) == 300
        d_bus = [m.timestamp - struct.unpack("<d", m.data)[0] for m in got_bus]
        d_local = [m.timestamp - struct.unpack("<d", m.data)[0] for m in got_local]
        assert min(d_bus) >= 0 and max(d_bus) < 0.005
        assert max(d_local) > 0.1  # forwarded only once the hub ran again
        assert all(b >= a for a, b in zip(d_bus, d_local, strict=True))
    finally:
        hub_process.send_signal(signal.SIGCONT)
        for b in (sender, on_bus.bus, local.bus):
            b.shutdown()


def test_a_client_that_does_not_read_loses_frames_counted_exactly(hub: Hub) -> None:
    sender = bus(name="sender")
    small = bus(name="small", receive_buffer_bytes=16 << 10)  # ~40 frames of kernel memory
    big = bus(name="big", receive_buffer_bytes=16 << 20)
    try:
        for i in range(3000):  # an instantaneous burst nobody reads meanwhile
            sender.send(frame(i))
        deadline = time.monotonic() + 10
        while hub.stats()["frames_in"] < 3000 and time.monotonic() < deadline:
            time.sleep(0.02)
        got_small = drain(small)
        got_big = drain(big)
        clients = {c["name"]: c for c in hub.stats()["clients"]}
        assert len(got_big) == 3000 and clients["big"]["dropped"] == 0
        assert 0 < len(got_small) < 3000
        assert clients["small"]["dropped"] == 3000 - len(got_small)
        seq = [struct.unpack("<I", m.data[:4])[0] for m in got_small]
        assert seq == sorted(seq) and seq[0] == 0  # what arrives keeps its order
    finally:
        for b in (sender, small, big):
            b.shutdown()


def test_flags_round_trip_and_receipt_timestamps(hub: Hub) -> None:
    msgs = [
        can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(range(8))),
        can.Message(arbitration_id=0x0, is_extended_id=False, data=b""),
        can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=b"\xaa\x55"),
        can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=6),
        can.Message(arbitration_id=0x18DA00F1, is_extended_id=True, is_remote_frame=True,
                    dlc=0),
        can.Message(arbitration_id=0x20000004 & 0x1FFFFFFF, is_error_frame=True,
                    is_extended_id=True, data=bytes([0, 0, 0x10, 0, 0, 0, 0, 0])),
        can.Message(arbitration_id=0x321, is_extended_id=False, is_fd=True,
                    bitrate_switch=True, error_state_indicator=True, data=bytes(range(64))),
        can.Message(arbitration_id=0x322, is_extended_id=False, is_fd=True, data=bytes(12)),
    ]
    with bus() as a, bus() as b, bus(receive_own_messages=True) as own:
        for m in msgs:
            t_send = time.time()
            a.send(m)
            r = b.recv(2.0)
            t_recv = time.time()
            assert r is not None
            for f in ("arbitration_id", "is_extended_id", "is_remote_frame",
                      "is_error_frame", "is_fd", "bitrate_switch", "error_state_indicator",
                      "dlc"):
                assert getattr(r, f) == getattr(m, f), (f, m, r)
            assert bytes(r.data) == bytes(m.data)
            assert r.is_rx and r.channel == "t"
            # stamped by the kernel at the hub's receipt: between the send and recv()
            assert t_send <= r.timestamp <= t_recv
            assert own.recv(2.0) is not None
        own.send(msgs[0])
        echo = own.recv(2.0)
        assert echo is not None and not echo.is_rx and echo.arbitration_id == 0x7FF
        assert a.recv(2.0).is_rx


def test_invalid_frames_are_refused_at_send(hub: Hub) -> None:
    with bus() as a:
        for m in (can.Message(arbitration_id=0x800, is_extended_id=False, data=b"x"),
                  can.Message(arbitration_id=0x1, is_extended_id=False, data=bytes(9)),
                  can.Message(arbitration_id=0x1, is_fd=True, data=bytes(13)),
                  can.Message(arbitration_id=0x1, is_extended_id=False, is_remote_frame=True,
                              dlc=9)):
            with pytest.raises(can.CanOperationError, match="not a valid CAN frame"):
                a.send(m)
    assert hub.stats()["frames_in"] == 0


def test_filters_apply_in_the_hub_and_error_frames_always_pass(hub: Hub) -> None:
    flt = [{"can_id": 0x700, "can_mask": 0x7F0, "extended": False}]
    with bus() as a, bus(name="filtered", can_filters=flt) as f:
        a.send(can.Message(arbitration_id=0x705, is_extended_id=False, data=b"1"))
        a.send(can.Message(arbitration_id=0x105, is_extended_id=False, data=b"2"))
        a.send(can.Message(arbitration_id=0x705, is_extended_id=True, data=b"3"))
        a.send(can.Message(arbitration_id=0x4, is_error_frame=True, is_extended_id=True,
                           data=bytes(8)))
        got = drain(f)
        assert [bytes(m.data) for m in got] == [b"1", bytes(8)]
        me = next(c for c in hub.stats()["clients"] if c["name"] == "filtered")
        assert me["filtered"] == 2 and me["filters"] == 1
        f.set_filters(None)  # taken over by the hub at once
        a.send(can.Message(arbitration_id=0x105, is_extended_id=False, data=b"4"))
        assert bytes(f.recv(2.0).data) == b"4"


def _raw_client(path: Path) -> socket.socket:
    """A client that registers by hand (to send what HubBus never would)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("")
    s.settimeout(2.0)
    s.sendto(canhub.HELLO.pack(canhub.K_HELLO, canhub.PROTOCOL_VERSION, 0, os.getpid(),
                               1 << 20) + b"raw", str(path))
    buf, addr = s.recvfrom(64)
    assert buf[0] == canhub.K_WELCOME
    s.connect(addr)
    s.send(bytes((canhub.K_PING,)))
    return s


def test_malformed_datagrams_are_counted_and_dropped(hub: Hub) -> None:
    good = canhub.encode_frame(frame(7))
    bad = {
        "short": good[:10],
        "kind": b"Z" + good[1:],
        "flags": good[:1] + bytes([0x80]) + good[2:],
        "id": canhub.FRAME.pack(canhub.K_FRAME, 0, 1, 0.0, 0x800) + b"x",
        "dlc": canhub.FRAME.pack(canhub.K_FRAME, 0, 5, 0.0, 0x100) + b"abc",
        "long": canhub.FRAME.pack(canhub.K_FRAME, canhub.F_FD, 64, 0.0, 0x100) + bytes(65),
        "fd_remote": canhub.FRAME.pack(canhub.K_FRAME, canhub.F_FD | canhub.F_RTR, 0, 0.0, 1),
        "timestamp": canhub.FRAME.pack(canhub.K_FRAME, 0, 0, float("nan"), 0x100),
        "filters": bytes((canhub.K_FILTERS, 0, 3, 0)) + bytes(5),
    }
    with bus(name="victim") as victim:
        raw = _raw_client(hub.path)
        try:
            for dgram in bad.values():
                raw.send(dgram)
            raw.send(b"")
            raw.send(good)
            m = victim.recv(2.0)
            assert m is not None and struct.unpack("<IHxx", m.data)[0] == 7
            assert victim.recv(0.3) is None  # nothing of the garbage was forwarded
            # garbage on the hub's own socket, from a stranger
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as stranger:
                stranger.sendto(good, str(hub.path))
                stranger.sendto(b"\x00\x01", str(hub.path))
            time.sleep(0.2)
            stats = hub.stats()
            for reason in set(bad) - {"kind"}:
                assert stats["malformed"].get(reason) == 1, (reason, stats["malformed"])
            assert stats["malformed"]["kind"] == 2  # "kind" and the empty datagram
            assert stats["malformed"]["main:frame"] == 1
            assert stats["malformed"]["main:kind"] == 1
            me = next(c for c in stats["clients"] if c["name"] == "raw")
            assert me["malformed"] == len(bad) + 1 and me["rx"] == 1
            assert stats["frames_in"] == 1
        finally:
            raw.close()
        # the hub still serves
        with bus() as late:
            late.send(frame(8))
            assert struct.unpack("<IHxx", victim.recv(2.0).data)[0] == 8


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=100))
def test_frame_check_never_crashes_and_valid_frames_decode(buf: bytes) -> None:
    reason = canhub.frame_error(buf)
    if reason is None:
        m = canhub.decode_frame(buf)
        assert canhub.encode_frame(m)[canhub.TS_OFFSET + 8:] == buf[canhub.TS_OFFSET + 8:]


@settings(max_examples=200, deadline=None)
@given(arb=st.integers(0, 0x1FFFFFFF), ext=st.booleans(), data=st.binary(max_size=8),
       remote=st.booleans(), dlc=st.integers(0, 8))
def test_encode_decode_round_trip(arb: int, ext: bool, data: bytes, remote: bool,
                                  dlc: int) -> None:
    if not ext:
        arb &= 0x7FF
    m = can.Message(arbitration_id=arb, is_extended_id=ext, is_remote_frame=remote,
                    data=None if remote else data, dlc=dlc if remote else None)
    buf = canhub.encode_frame(m, timestamp=12.5)
    assert canhub.frame_error(buf) is None
    r = canhub.decode_frame(buf)
    assert r.equals(can.Message(timestamp=12.5, arbitration_id=arb, is_extended_id=ext,
                                is_remote_frame=remote, data=None if remote else data,
                                dlc=dlc if remote else None, channel=None))


CLIENT = textwrap.dedent("""
    import struct, sys, time, can
    b = can.Bus(interface="hub", channel="t", name=sys.argv[1])
    print("up", flush=True)
    i = 0
    while True:
        b.send(can.Message(arbitration_id=0x200, is_extended_id=False,
                           data=struct.pack("<I", i)))
        i += 1
        m = b.recv(0.01)
        if m is not None and m.arbitration_id == 0x300:
            print("got", struct.unpack("<I", m.data)[0], flush=True)
""")


def _client(name: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", CLIENT, name], stdout=subprocess.PIPE,
                         text=True, env=os.environ.copy())
    assert p.stdout.readline().strip() == "up"
    return p


def test_a_killed_client_is_dropped_and_its_restart_joins(hub: Hub) -> None:
    with bus(name="peer") as peer:
        p1 = _client("restartable")
        try:
            assert peer.recv(3.0) is not None  # its frames arrive
            p1.send_signal(signal.SIGKILL)
            p1.wait(5)
            drain(peer, 0.2)
            peer.send(can.Message(arbitration_id=0x300, is_extended_id=False,
                                  data=struct.pack("<I", 1)))  # to the dead client: removed
            time.sleep(0.2)
            stats = hub.stats()
            assert stats["clients_gone"] == 1
            assert [c["name"] for c in stats["clients"]] == ["peer"]
            p2 = _client("restartable")
            try:
                first = peer.recv(3.0)
                assert first is not None and struct.unpack("<I", first.data)[0] == 0
                peer.send(can.Message(arbitration_id=0x300, is_extended_id=False,
                                      data=struct.pack("<I", 2)))
                assert p2.stdout.readline().split() == ["got", "2"]
            finally:
                p2.kill()
                p2.wait(5)
        finally:
            p1.kill()
            p1.wait(5)


def test_clients_register_again_when_the_hub_restarts(hubdir: Path) -> None:
    h1 = Hub("t").start()
    a = bus(name="a")
    b = bus(name="b")
    try:
        a.send(frame(1))
        assert b.recv(2.0) is not None
        h1.stop()  # says BYE: both register again once a new hub is up
        with pytest.raises(can.CanOperationError, match="no can-hub"):
            a.send(frame(2), timeout=0.05)
        assert b.recv(0.3) is None
        with Hub("t") as h2:
            deadline = time.monotonic() + 5
            got = None
            while got is None and time.monotonic() < deadline:
                try:
                    a.send(frame(3), timeout=0.2)
                except can.CanOperationError:
                    time.sleep(0.05)
                    continue
                got = b.recv(0.3)
            assert got is not None and struct.unpack("<IHxx", got.data)[0] == 3
            assert a.reconnects >= 1 and b.reconnects >= 1
            assert h2.stats()["clients_total"] == 2
    finally:
        a.shutdown()
        b.shutdown()


def test_one_hub_per_channel_and_a_killed_hubs_socket_is_replaced(hubdir: Path) -> None:
    with Hub("t"):
        with pytest.raises(canhub.HubError, match="already serves channel 't'"):
            Hub("t").open()
    # a hub that died without cleaning up leaves its socket file behind
    p = subprocess.Popen([sys.executable, "-m", "proxgate.cli", "can-hub", "--channel", "t"],
                         stderr=subprocess.PIPE, text=True, env=os.environ.copy())
    try:
        assert "channel t at" in p.stderr.readline()
        p.send_signal(signal.SIGKILL)
        p.wait(5)
    finally:
        p.kill()
    assert (hubdir / "t" / "hub.sock").exists()
    with Hub("t"), bus() as a, bus() as b:
        a.send(frame(5))
        assert b.recv(2.0) is not None
    assert not (hubdir / "t" / "hub.sock").exists()


def test_no_hub_is_a_clear_error(hubdir: Path) -> None:
    t0 = time.monotonic()
    with pytest.raises(can.CanInitializationError, match=r"no can-hub on channel 'nohub'.*"
                       r"proxgate can-hub --channel nohub"):
        bus("nohub", connect_timeout=0.2)
    assert time.monotonic() - t0 < 2.0
    with pytest.raises(can.CanInitializationError, match="channel"):
        bus("../etc")


def test_the_command_serves_reports_and_stops_on_sigterm(hubdir: Path) -> None:
    argv = [sys.executable, "-m", "proxgate.cli", "can-hub"]
    help_ = subprocess.run([*argv, "--help"], capture_output=True, text=True, check=True)
    for opt in ("--channel", "--dir", "--buffer-bytes", "--status-every", "--duration",
                "--stats", "vcan"):
        assert opt in help_.stdout
    p = subprocess.Popen([*argv, "--channel", "cli", "--status-every", "0.2"],
                         stderr=subprocess.PIPE, text=True, env=os.environ.copy())
    try:
        assert "channel cli at" in p.stderr.readline()
        wait_for_hub("cli", timeout=5)
        with bus("cli", name="x") as a, bus("cli") as b:
            a.send(frame(1))
            assert b.recv(2.0) is not None
            out = subprocess.run([*argv, "--channel", "cli", "--stats"], capture_output=True,
                                 text=True, check=True, env=os.environ.copy())
            stats = json.loads(out.stdout.strip().splitlines()[-1])
            assert stats["frames_in"] == 1 and stats["ids"] == {"100": 1}
            assert {c["name"] for c in stats["clients"]} >= {"x"}
            line = ""
            while "2 clients, frames in 1 " not in line:  # a status line, every 0.2 s
                line = p.stderr.readline()
                assert line, "the hub stopped printing"
            p.send_signal(signal.SIGTERM)
            assert p.wait(5) == 0
        err = p.stderr.read()
        assert "stopped. clients: x[" in err and "rx=1" in err
        assert not (hubdir / "cli" / "hub.sock").exists()
    finally:
        p.kill()
    none = subprocess.run([*argv, "--channel", "cli", "--stats"], capture_output=True,
                          text=True, env=os.environ.copy())
    assert none.returncode == 1 and "no hub answers" in none.stderr
    taken = subprocess.run([*argv, "--channel", "../x"], capture_output=True, text=True)
    assert taken.returncode == 2 and "channel" in taken.stderr


def test_an_unmodified_shell_runs_on_hub_channel(hub: Hub) -> None:
    """firmware-sim with ``--can hub:t``: all 11 boards' frames reach another client,
    every one the hub forwarded."""
    with bus(name="listener") as listener:
        reader = Reader(listener)
        reader.start()
        p = subprocess.run(
            [sys.executable, "-m", "proxgate.cli", "firmware-sim", "--can", "hub:t",
             "--timeline", str(REPO / "configs" / "timelines" / "example.yaml"),
             "--duration", "1.5"],
            capture_output=True, text=True, timeout=60, env=os.environ.copy())
        assert p.returncode == 0, p.stderr
        got = reader.finish(0.3)
        stats = hub.stats()
    per_id: dict[str, int] = defaultdict(int)
    for m in got:
        per_id[f"{m.arbitration_id:x}"] += 1
    data = {int(k, 16) & 0xF: n for k, n in per_id.items() if int(k, 16) & 0x7F0 == DATA_BASE}
    assert set(data) == set(range(1, 12))
    assert min(data.values()) > 100  # 100 Hz for 1.5 s
    assert stats["ids"] == dict(per_id)  # nothing the hub forwarded was lost
    assert stats["clients_total"] == 2  # the listener and the firmware-sim
    assert [c["name"] for c in stats["clients"]] == ["listener"]  # it said BYE on exit
