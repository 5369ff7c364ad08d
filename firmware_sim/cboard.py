"""``proxgate firmware-sim --impl c``: the boards' C firmware (``firmware/``) on SocketCAN
or a can-hub, its sensor front ends fed by this module (docs/firmware_sim.md, "The C firmware").

The physics stays defined once, in Python: the same ``Board`` objects as the Python
firmware are built (seeded sensor model, crystal error, data slot phase, truth source,
temperature), but only as the C boards' environment. ``firmware/build/proxgate-board``
runs the protocol (states, schedule, commands, faults, frames) and asks, ahead of each
data frame, for that frame's conversion (``Q board t_ns`` on its stdout); this module
answers with the converters' register words and the board temperature (``S``/``T`` on
its stdin). The record format is described at the head of
``firmware/linux/proxgate_board.c``.
"""

from __future__ import annotations

import math
import os
import select
import subprocess
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any, TextIO

from common import sdnotify
from common.canhub_path import hub_socket
from firmware_sim.board import Board, Firmware
from firmware_sim.faults import Fault
from protocol import codec

REPO = Path(__file__).resolve().parent.parent
BINARY = REPO / "firmware" / "build" / "proxgate-board"

# fault bits of an F record (proxgate_board.c)
FAULT_BITS = {"silent": 1, "freeze-counter": 2, "bad-crc": 4, "bad-dlc": 8, "babble": 16}
# converter register bits (firmware/src/pg_hal.h): FDC2214 DATA_CHx, LDC1614 DATA_MSB_CHx
CAP_WORD_BITS = {"cap_watchdog": 1 << 29, "cap_amplitude": 1 << 28}
IND_WORD_BITS = {"ind_under_range": 1 << 31, "ind_over_range": 1 << 30,
                 "ind_watchdog": 1 << 29, "ind_amplitude": 1 << 28}


def binary() -> Path:
    """The built program, or a one-line error saying how to build it."""
    exe = Path(os.environ.get("PROXGATE_BOARD_BIN", BINARY))
    if not os.access(exe, os.X_OK):
        raise FileNotFoundError(f"{exe}: the C firmware is not built; run scripts/setup "
                                f"(or make -C firmware)")
    return exe


def ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


def temperature_half(temperature_c: float) -> int:
    """The status frame's temperature code (0.5 degC, clamped), as codec.encode_status."""
    t = min(max(temperature_c, codec.TEMPERATURE_MIN_C), codec.TEMPERATURE_MAX_C)
    return round(t / 0.5)


def words(cap_data: int, ind_data: int, flags: int) -> tuple[int, int]:
    """The two converters' (MSB << 16 | LSB) register words for DATA words and flags."""
    names = codec.flag_names(flags)
    cap = cap_data | sum(b for n, b in CAP_WORD_BITS.items() if n in names)
    ind = ind_data | sum(b for n, b in IND_WORD_BITS.items() if n in names)
    return cap, ind


def board_record(b: Board) -> str:
    maj, mi, pa = codec.parse_fw_version(b.fw_version)
    hb_mhz = int(round(1.0 / (b._hb_period * b._clock) * 1000.0))
    return (f"B {b.id} {int(round(b._default_rate))} {hb_mhz} "
            f"{int(round((b._clock - 1.0) * 1e9))} {min(int(round(b._phase * 1e9)), 999999999)} "
            f"{maj} {mi} {pa}")


def fault_records(board: int, faults: Iterable[Fault]) -> list[str]:
    """F records: the faults in effect from each edge on (Board._apply_faults' rule)."""
    fs = [f for f in faults if f.board == board]
    edges = sorted({f.at_s for f in fs} | {f.end_s for f in fs if math.isfinite(f.end_s)})
    done: set[int] = set()
    out = []
    for e in edges:
        active = [f for f in fs if f.at_s <= e < f.end_s]
        bits = sum({FAULT_BITS[f.kind] for f in active if f.kind in FAULT_BITS})
        flags = codec.flags_from_names([f.flag for f in active if f.kind == "sensor-error"])
        until = -1
        for i, f in enumerate(fs):
            if f.kind == "reboot" and i not in done and f.at_s <= e:
                done.add(i)
                until = ns(f.end_s)
        out.append(f"F {board} {ns(e)} {bits} {flags} {until}")
    return out


def conversion(b: Board, t: float) -> list[str]:
    """S and T records: board ``b``'s conversion and temperature at ``t`` (seconds)."""
    src = b.truth_source
    d, mat = src(t) if src is not None else b.truth
    cd, ld, flags = b.model.sample_data(d, mat, b._temperature_fast(t))
    cap, ind = words(cd, ld, flags)
    return [f"S {b.id} {cap} {ind}", f"T {b.id} {temperature_half(b.temperature_c(t))}"]


def start_records(fw: Firmware, faults: Iterable[Fault]) -> list[str]:
    faults = list(faults)
    recs = [board_record(b) for b in fw.boards.values()]
    for bid in fw.boards:
        recs += fault_records(bid, faults)
    recs.append("G")
    for b in fw.boards.values():  # the converters' first conversion, at power-on
        recs += conversion(b, 0.0)
    return recs


def bus_argv(interface: str, channel: str) -> list[str]:
    """proxgate-board's bus options for a config's ``can.interface`` and ``can.channel``:
    SocketCAN by interface name, a can-hub by its socket's path (the one rule of
    common.canhub_path, so that the C program finds the hub where every python-can client
    does)."""
    if interface == "socketcan":
        return ["--can", channel]
    if interface == "hub":
        return ["--hub", str(hub_socket(channel))]
    raise ValueError(f"the C firmware runs on socketcan or hub, not {interface}")


class CShell:
    """Runs proxgate-board on a SocketCAN channel or a can-hub and answers its conversion
    requests."""

    def __init__(self, fw: Firmware, faults: list[Fault], channel: str, *,
                 duration: float | None = None, feed: Any = None, log: TextIO | None = None,
                 interface: str = "socketcan"):
        self.fw, self.faults, self.channel, self.duration = fw, faults, channel, duration
        self.interface = interface
        self.feed = feed
        self.log = log if log is not None else sys.stderr
        self.requests = 0
        self.skipped = 0  # requests not answered: a newer one of the board came with them
        self._feed_version = 0

    def run(self, stop: Any) -> int:
        argv = [str(binary()), *bus_argv(self.interface, self.channel)]
        if self.duration is not None:
            argv += ["--duration", repr(float(self.duration))]
        proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                bufsize=0)
        assert proc.stdin is not None and proc.stdout is not None
        # the bus schedule before the physics: where the CPU is short (the VM), the C boards
        # send on time with the newest conversion rather than wait for this process
        try:
            os.nice(5)
        except OSError:
            pass
        out_fd, in_fd = proc.stdout.fileno(), proc.stdin.fileno()
        buf = b""
        next_wd = time.monotonic() + 1.0
        try:
            os.write(in_fd, ("\n".join(start_records(self.fw, self.faults)) + "\n").encode())
            while True:
                if stop.is_set() and proc.poll() is None:
                    proc.terminate()
                if time.monotonic() >= next_wd:
                    sdnotify.watchdog()
                    next_wd = time.monotonic() + 1.0
                r, _, _ = select.select([out_fd], [], [], 0.1)
                if not r:
                    if proc.poll() is not None:
                        break
                    continue
                chunk = os.read(out_fd, 65536)
                if not chunk:
                    break
                buf += chunk
                *lines, buf = buf.split(b"\n")
                self._sync_truth()
                # the newest request per board only: a board sends with the newest
                # conversion it has, so where this process fell behind (the VM) answering
                # the older ones would only feed it old truth, later and later
                newest: dict[int, int] = {}
                for ln in lines:
                    parts = ln.split()
                    if len(parts) == 3 and parts[0] == b"Q":
                        bid, t_ns = int(parts[1]), int(parts[2])
                        if bid in self.fw.boards:
                            self.requests += 1
                            if bid in newest:
                                self.skipped += 1
                            newest[bid] = max(t_ns, newest.get(bid, t_ns))
                answer: list[str] = []
                for bid, t_ns in newest.items():
                    answer += conversion(self.fw.boards[bid], t_ns * 1e-9)
                if answer:
                    try:
                        os.write(in_fd, ("\n".join(answer) + "\n").encode())
                    except BrokenPipeError:
                        break
        finally:
            if proc.poll() is None:
                proc.terminate()
            rc = proc.wait()
            proc.stdin.close()
            proc.stdout.close()
        return rc

    def _sync_truth(self) -> None:
        feed = self.feed
        if feed is not None and feed.version != self._feed_version:
            self._feed_version = feed.version
            self.fw.set_truth(feed.latest)
