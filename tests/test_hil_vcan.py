"""Multi-process hardware-in-the-loop test on SocketCAN vcan0.

``proxgate router`` (free port), ``proxgate gateway`` and ``proxgate firmware-sim`` run as
separate processes; the firmware simulator plays one scripted timeline on all 11 boards
with a different fault on each of seven of them.  The test watches both sides: a raw
reader on vcan0 (python-can, independent of the gateway's own socket code) records every
frame on the bus, and a zenoh subscriber records everything the gateway publishes.  It
checks every board's distance and material against the timeline's ground truth, that
every valid data frame on the bus came out as exactly one proximity message (none lost,
none invented, also while a board babbles), and that each injected fault is seen.  One
shared run per module keeps the VM time to a few minutes.

Run where the kernel has vcan (``sudo modprobe vcan``), else in the VM:
``scripts/vcan-run .venv/bin/python -m pytest -q -m vcan tests/test_hil_vcan.py``.
Every test runs twice: against the Python firmware and against the C one
(``firmware-sim --impl c``, firmware/). It fails (never skips) when vcan0 is missing.
In the VM Python is ~17x slower and the simulated boards cannot keep 100 frames/s (nor,
at times, any schedule): there the run uses 10 frames/s and generous timeouts (a config
written by the test; every per-period threshold of the gateway follows
``sensors.rate_hz``), and the checks are about correctness against what was really on
the bus, never about rates or deadlines.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import pytest
import yaml
from conftest import (
    IN_VM,
    SLOWDOWN,
    Collector,
    DrainObserver,
    ProcessManager,
    Router,
    open_raw_can,
    proxgate_argv,
    read_raw_can,
)

from common import config, topics
from firmware_sim.board import with_factory_baselines
from protocol import codec

pytestmark = pytest.mark.vcan

CFG = config.load()
ROBOT = CFG.robot
CAL = CFG.boards[0].calibration
LAM = CAL.cap_decay_mm
A_H = CAL.cap_amplitude_ff["human"]
A_M = CAL.cap_amplitude_ff["metal"]
# the same capacitance shift read with the human curve: this much nearer (docs/gateway.md)
METAL_AS_HUMAN_MM = LAM * math.log(A_M / A_H)

# sensors: section of the run's config (natively the defaults)
SENSORS = ({"rate_hz": 10, "stale_periods": 10, "heartbeat_timeout_s": 6.0,
            "fault_window_s": 2.0} if IN_VM else {})
RATE_HZ = SENSORS.get("rate_hz", CFG.sensors.rate_hz)
HB_TIMEOUT_S = SENSORS.get("heartbeat_timeout_s", CFG.sensors.heartbeat_timeout_s)
FAULT_WINDOW_S = SENSORS.get("fault_window_s", CFG.sensors.fault_window_s)
DURATION_S = 18.0
SEED = 7
REBASELINE_AT_S = 11.0
H = "human"
M = "metal"

# Ground truth: every board sees nothing for 2 s (the gateway verifies the stored
# baselines), then what follows.  Boards 4..10 carry one fault each.
TIMELINE: dict[str, Any] = {
    "duration_s": DURATION_S,
    "boards": {
        1: [{"t": 0, "distance_mm": None, "material": "none"},
            {"t": 2, "distance_mm": 150, "material": H},
            {"t": 5, "distance_mm": 150, "material": H},
            {"t": 8, "distance_mm": 40, "material": H},  # approach at 36.7 mm/s
            {"t": 11, "distance_mm": None, "material": "none"}],
        2: [{"t": 0, "distance_mm": None, "material": "none"},
            {"t": 2, "distance_mm": 30, "material": M},
            {"t": 6, "distance_mm": 120, "material": M},  # metal, too far for inductance
            {"t": 10, "distance_mm": None, "material": "none"}],
        3: [{"t": 0, "distance_mm": None, "material": "none"},
            {"t": 2, "distance_mm": 80, "material": H},
            {"t": 10, "distance_mm": None, "material": "none"}],
        **{b: [{"t": 0, "distance_mm": None, "material": "none"},
               {"t": 2, "distance_mm": 120, "material": H}] for b in range(4, 11)},
        11: [{"t": 0, "distance_mm": None, "material": "none"},
             {"t": 2, "distance_mm": 15, "material": M},
             {"t": 6, "distance_mm": 60, "material": H},
             {"t": 10, "distance_mm": 190, "material": H}],
    },
    "faults": [
        {"board": 4, "kind": "silent", "at_s": 4.0, "duration_s": 10.0},
        {"board": 5, "kind": "bad-crc", "at_s": 4.0, "duration_s": 2.0},
        {"board": 6, "kind": "bad-dlc", "at_s": 4.0, "duration_s": 2.0},
        {"board": 7, "kind": "babble", "at_s": 5.0, "duration_s": 1.5},
        {"board": 8, "kind": "reboot", "at_s": 5.0},
        {"board": 9, "kind": "freeze-counter", "at_s": 4.0, "duration_s": 2.0},
        {"board": 10, "kind": "sensor-error", "at_s": 4.0, "duration_s": 2.0},
    ],
}
# (start, end) of each fault (timeline seconds)
FAULT_WINDOWS = {4: (4.0, 14.0), 5: (4.0, 6.0), 6: (4.0, 6.0), 7: (5.0, 6.5), 8: (5.0, 5.6),
                 9: (4.0, 6.0), 10: (4.0, 6.0)}
RECOVER_S = FAULT_WINDOW_S + 0.5  # a fault is held for fault_window_s after its last sign
# The test's time base is the first frame on the bus, a little after the simulator's t = 0
# (its first loop turn; in a loaded VM tens of ms): frames this close to a change of truth
# or a fault's start are not judged.
EDGE_S = 0.3


def truth(board: int, t: float) -> tuple[float | None, str]:
    """The timeline's truth (the firmware simulator's rule: linear between keypoints)."""
    pts = TIMELINE["boards"][board]
    cur = None
    for i, p in enumerate(pts):
        if p["t"] <= t:
            cur = i
    if cur is None:
        return None, "none"
    p = pts[cur]
    if p["distance_mm"] is None:
        return None, "none"
    if cur + 1 < len(pts) and pts[cur + 1]["distance_mm"] is not None:
        q = pts[cur + 1]
        a = (t - p["t"]) / (q["t"] - p["t"])
        return p["distance_mm"] + a * (q["distance_mm"] - p["distance_mm"]), p["material"]
    return p["distance_mm"], p["material"]


def expected(d: float | None, mat: str) -> tuple[float | None, str] | None:
    """What the gateway must report for a truth, or None where either answer is right.

    Metal is told apart only close up (inductive range); farther away it is reported as
    the safe class, human. Its distance is read with the human curve either way (the most
    conservative one: a metal verdict cannot rule out a hand holding metal; docs/gateway.md,
    "Which curve"): nearer than it is, by the constant ``METAL_AS_HUMAN_MM``.
    """
    if d is None:
        return None, "none"
    if mat == H:
        return d, H
    if d <= 45.0:
        return max(0.0, d - METAL_AS_HUMAN_MM), M
    if d >= 70.0:
        return max(0.0, d - METAL_AS_HUMAN_MM), H
    return None


def tolerance_mm(d_reported: float) -> float:
    # 6 sigma of the 0.3 fF capacitive noise plus ~0.6 fF of warm-up drift, through the
    # curve's slope at that distance, plus 3 mm
    shift = A_H * math.exp(-d_reported / LAM)
    return 3.0 + LAM * (6 * 0.3 + 0.6) / shift


class BusObserver:
    """Every frame on vcan0, from a raw socket of its own (not the gateway's code): a
    large forced receive buffer, kernel timestamps, and the kernel's drop count for this
    socket, which must stay 0 for the comparisons to hold."""

    def __init__(self, channel: str):
        self.sock = open_raw_can(channel)
        self.sock.settimeout(0.2)
        self.frames: list[can.Message] = []
        self.drops = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg, drops = read_raw_can(self.sock)
            except TimeoutError:
                continue
            except OSError:
                return
            if drops is not None:
                self.drops = drops
            self.frames.append(msg)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10)
        self.sock.close()


@dataclass
class Run:
    t0: float
    items: list[tuple[float, str, dict[str, Any]]]
    bus: list[can.Message]
    gateway_rc: int
    firmware_rc: int
    logs: dict[str, str]
    _prox: dict[int, list[dict[str, Any]]] = field(default_factory=dict)

    def payloads(self, key: str) -> list[dict[str, Any]]:
        return [p for _, k, p in self.items if k == key]

    def prox(self, board: int) -> list[dict[str, Any]]:
        if board not in self._prox:
            self._prox[board] = self.payloads(topics.proximity(ROBOT, board))
        return self._prox[board]

    def health(self, board: int) -> list[dict[str, Any]]:
        return self.payloads(topics.health(ROBOT, board))

    def stats(self) -> list[dict[str, Any]]:
        return self.payloads(topics.gateway_stats(ROBOT))

    def rel(self, t: float) -> float:
        return t - self.t0


@pytest.fixture(scope="module")
def vcan0() -> str:
    if not Path("/sys/class/net/vcan0").exists():
        pytest.fail("no vcan0 here: run natively after `sudo modprobe vcan` and "
                    "`ip link add vcan0 type vcan`, or in the VM via scripts/vcan-run")
    return "vcan0"


def write_config(cfg_path: Path, sensors: dict[str, Any]) -> Path:
    """The default config with ``sensors`` updated and the simulated boards' baselines in
    it, as a calibration writes them: the gateway is given them, it does not read them off
    the bus."""
    cfg_data = yaml.safe_load(Path(CFG.path).read_text())
    cfg_data["sensors"].update(sensors)
    cfg_path.write_text(yaml.safe_dump(cfg_data))
    given = with_factory_baselines(config.load(cfg_path), SEED)
    for b in cfg_data["boards"]:
        cal = given.board(b["id"]).calibration
        b.setdefault("calibration", {}).update(cap_baseline_ff=cal.cap_baseline_ff,
                                               ind_baseline=cal.ind_baseline)
    cfg_path.write_text(yaml.safe_dump(cfg_data))
    config.load(cfg_path)  # valid
    return cfg_path


@pytest.fixture(scope="module", params=["python", "c"])
def run(request: pytest.FixtureRequest, vcan0: str, module_procs: ProcessManager,
        zenoh_router: Router, zenoh_session: Any) -> Run:
    """One run of the whole timeline per firmware implementation (``--impl``)."""
    tl = module_procs.log_dir / "timeline.yaml"
    tl.write_text(yaml.safe_dump(TIMELINE))
    cfg_path = write_config(module_procs.log_dir / "config.yaml", SENSORS)
    col = Collector(zenoh_session, f"proxgate/{ROBOT}/**")
    ep = zenoh_router.endpoint
    gw = module_procs.start("gateway", proxgate_argv(
        "gateway", "--config", str(cfg_path), "--can", f"socketcan:{vcan0}", "--router", ep,
        "--status-every", "2", "--state-dir", str(module_procs.log_dir / "state")))
    gw.wait_for(r"proxgate gateway: up", timeout=60 * SLOWDOWN)
    obs = BusObserver(vcan0)
    try:
        fw = module_procs.start("firmware-sim", proxgate_argv(
            "firmware-sim", "--config", str(cfg_path), "--can", f"socketcan:{vcan0}",
            "--timeline", str(tl), "--seed", str(SEED), "--impl", request.param))
        # the boards power on at the simulator's t = 0 with a boot heartbeat
        end = time.monotonic() + 60 * SLOWDOWN
        while not obs.frames and time.monotonic() < end and fw.alive():
            time.sleep(0.01)
        assert obs.frames, f"nothing on {vcan0}:\n{fw.log()[-3000:]}"
        t0 = obs.frames[0].timestamp
        # an operator re-baselines board 3 while nothing is in front of it
        delay = t0 + REBASELINE_AT_S - time.time()
        if delay > 0:
            time.sleep(delay)
        zenoh_session.put(topics.gateway_command(ROBOT, 3), json.dumps(
            {"v": 1, "seq": 1, "t_pub": time.time(), "command": "rebaseline", "value": 0}))
        fw_rc = fw.wait(timeout=(DURATION_S + 60) * SLOWDOWN)
        time.sleep(min(SLOWDOWN, 5.0))  # the last frames through gateway and router
        gw_rc = gw.stop(timeout=30 * SLOWDOWN)
    finally:
        obs.close()
        col.close()
    items = sorted(col.items(), key=lambda it: it[0])
    # for a post-mortem: everything this run saw (the log dir is kept when a test fails)
    with open(module_procs.log_dir / f"samples-{request.param}.jsonl", "w") as f:
        for t, k, p in items:
            f.write(json.dumps({"t": t, "key": k, "p": p}, default=repr) + "\n")
    with open(module_procs.log_dir / f"bus-{request.param}.log", "w") as f:
        for m in obs.frames:
            f.write(f"{m.timestamp:.6f} {m.arbitration_id:03x} {bytes(m.data).hex()}\n")
    assert obs.drops == 0, f"the test's own bus reader lost {obs.drops} frames"
    return Run(t0, items, obs.frames, gw_rc, fw_rc,
               {"gateway": gw.log(), "firmware-sim": fw.log()})


def valid_data_frames(run: Run) -> dict[int, list[codec.DataFrame | Any]]:
    """Per board, the data frames on the bus the gateway must publish: valid id, DLC and
    CRC, and a new alive counter (a repeat is dropped; counters restart at boot)."""
    out: dict[int, list[tuple[float, codec.DataFrame]]] = defaultdict(list)
    last: dict[int, int | None] = {}
    for m in run.bus:
        try:
            f = codec.decode_message(m)
        except codec.DecodeError:
            continue
        if isinstance(f, codec.StatusFrame) and f.state == "boot":
            last[f.board] = None
        if not isinstance(f, codec.DataFrame):
            continue
        if last.get(f.board) is not None and f.counter == last[f.board]:
            continue
        last[f.board] = f.counter
        out[f.board].append((m.timestamp, f))
    return out


def test_processes_ran_and_exited_cleanly(run: Run) -> None:
    assert run.firmware_rc == 0
    assert run.gateway_rc == 0, run.logs["gateway"][-3000:]
    assert "proxgate gateway: stopped" in run.logs["gateway"]
    assert "raw socket" in run.logs["gateway"]  # the tuned SocketCAN reader, not python-can
    assert run.stats()[-1]["kernel_drops"] == 0


def unpublished(run: Run, board: int, t_from: float = -1e9,
                t_to: float = 1e9) -> tuple[list[tuple[float, int]], int, int]:
    """Valid data frames of ``board`` on the bus (timeline seconds in [t_from, t_to]) with
    no proximity message of the same counter and receive time; and the number of
    proximity messages with no such frame, and of frames looked at."""
    bus = [(ts, f) for ts, f in valid_data_frames(run)[board] if t_from <= run.rel(ts) <= t_to]
    pub: dict[int, list[float]] = defaultdict(list)
    for p in run.prox(board):
        if t_from - 0.01 <= run.rel(p["t_rx"]) <= t_to + 0.01:
            pub[p["counter"]].append(p["t_rx"])
    missing = []
    for ts, f in bus:
        cands = pub.get(f.counter, [])
        hit = next((x for x in cands if abs(x - ts) < 1e-3), None)
        if hit is None:
            missing.append((round(run.rel(ts), 3), f.counter))
        else:
            cands.remove(hit)
    return missing, sum(len(v) for v in pub.values()), len(bus)


@pytest.mark.parametrize("board", CFG.board_ids)
def test_every_valid_frame_is_published_once(run: Run, board: int) -> None:
    missing, extra, n = unpublished(run, board)
    assert n >= 10
    assert not missing and extra == 0, (f"board {board}: {len(missing)} of {n} valid frames "
                                        f"not published {missing[:10]}, {extra} extra")
    seqs = [p["seq"] for p in run.prox(board)]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def windows(board: int) -> list[tuple[float, float]]:
    """Time windows (s of the timeline) where the board's truth must be reported."""
    if board in FAULT_WINDOWS:
        a, b = FAULT_WINDOWS[board]
        return [(2.6, a - EDGE_S), (b + RECOVER_S, DURATION_S - 0.3)]
    return [(2.6, DURATION_S - 0.3)]


@pytest.mark.parametrize("board", CFG.board_ids)
def test_distance_and_material_match_the_ground_truth(run: Run, board: int) -> None:
    checked = 0
    bad = []
    keypoints = [k["t"] for k in TIMELINE["boards"][board]]
    settle = max(0.3, 5.0 / RATE_HZ)  # debounce, presence hysteresis
    for a, b in windows(board):
        for p in run.prox(board):
            t = run.rel(p["t_rx"])
            if not a <= t <= b or any(-EDGE_S < t - k < settle for k in keypoints):
                continue
            exp = expected(*truth(board, t))
            if exp is None:
                continue
            d_exp, m_exp = exp
            checked += 1
            if p["material"] != m_exp or p["health"] != "ok":
                bad.append((round(t, 3), p["material"], m_exp, p["health"]))
            elif d_exp is None:
                if p["distance_mm"] is not None:
                    bad.append((round(t, 3), p["distance_mm"], None))
            else:
                # a ramp's truth at t_rx is uncertain by the clocks' offset (~20 ms)
                d1, d2 = truth(board, t - 0.02)[0], truth(board, t + 0.02)[0]
                slope = abs(d2 - d1) if d1 is not None and d2 is not None else 0.0
                if p["distance_mm"] is None or abs(p["distance_mm"] - d_exp) > \
                        tolerance_mm(d_exp) + slope:
                    bad.append((round(t, 3), p["distance_mm"], round(d_exp, 1)))
    assert checked >= 10
    assert not bad, f"board {board}: {len(bad)} of {checked} wrong, first {bad[:10]}"


def test_approach_speed_of_the_approaching_hand(run: Run) -> None:
    # from the third frame of an unbroken run on (a gap restarts the filter)
    prox = [p for p in run.prox(1) if 5.0 <= run.rel(p["t_rx"]) <= 7.9]
    gap = 4.0 / RATE_HZ
    speeds = [c["approach_speed_mm_s"] for a, b, c in zip(prox, prox[1:], prox[2:],
                                                          strict=False)
              if c["t_rx"] - a["t_rx"] < 2 * gap and run.rel(a["t_rx"]) > 5.5]
    assert len(speeds) >= 5
    med = sorted(speeds)[len(speeds) // 2]
    assert med == pytest.approx(110.0 / 3.0, rel=0.25)
    still = [p["approach_speed_mm_s"] for p in run.prox(3) if 3.0 <= run.rel(p["t_rx"]) <= 9.5]
    assert abs(sorted(still)[len(still) // 2]) < 3.0


def states(run: Run, board: int) -> list[tuple[float, str, str]]:
    """(t, state, reason) of each change of the board's health while the boards ran."""
    out: list[tuple[float, str, str]] = []
    for h in run.health(board):
        if not 0.0 <= run.rel(h["t_pub"]) <= DURATION_S - 0.2:
            continue
        if not out or (h["state"], h["reason"]) != out[-1][1:]:
            out.append((run.rel(h["t_pub"]), h["state"], h["reason"]))
    return out


def test_silent_board_goes_stale_then_lost_then_recovers(run: Run) -> None:
    seq = [(t, s, r) for t, s, r in states(run, 4) if t > 3.0]
    sr = [(s, r) for _, s, r in seq]
    assert ("stale", "no_data") in sr and ("lost", "no_heartbeat") in sr, seq
    i_stale = sr.index(("stale", "no_data"))
    i_lost = sr.index(("lost", "no_heartbeat"))
    assert i_stale < i_lost
    assert sr[-1] == ("ok", ""), seq
    # lost no earlier than the heartbeat timeout after its last heartbeat on the bus
    last_hb = max(m.timestamp for m in run.bus if m.arbitration_id == codec.STATUS_BASE + 4
                  and run.rel(m.timestamp) < 4.5)
    lost = next(h for h in run.health(4) if h["state"] == "lost" and run.rel(h["since"]) > 3)
    assert lost["since"] >= last_hb + HB_TIMEOUT_S
    # and back once it talks again
    assert seq[-1][0] > FAULT_WINDOWS[4][1]


@pytest.mark.parametrize("board,reason,fault", [(5, "crc", "bad_frames:crc"),
                                                (6, "dlc", "bad_frames:dlc"),
                                                (9, "counter", "bad_frames:counter")])
def test_bad_frames_are_counted_by_reason_and_fault_the_board(run: Run, board: int,
                                                              reason: str, fault: str) -> None:
    last = run.stats()[-1]
    n = last["bad_frames"].get(str(board), {}).get(reason, 0)
    # as many as were on the bus
    on_bus = 0
    for m in run.bus:
        if m.arbitration_id != codec.DATA_BASE + board:
            continue
        try:
            codec.decode_message(m)
        except codec.DecodeError as e:
            on_bus += e.reason == reason
    if reason == "counter":
        frames = [codec.decode_message(m) for m in run.bus
                  if m.arbitration_id == codec.DATA_BASE + board]
        on_bus = sum(1 for a, b in zip(frames, frames[1:], strict=False)
                     if a.counter == b.counter)
    assert n == on_bus and n >= 5, (n, on_bus, last["bad_frames"])
    assert last["dropped"][reason] >= n
    sr = [(s, r) for _, s, r in states(run, board)]
    assert ("fault", fault) in sr
    assert sr[-1] == ("ok", "")


def test_babbling_board_does_not_starve_the_others(run: Run) -> None:
    last = run.stats()[-1]
    # the babble re-sends the latest frame: counted as repeated alive counters, dropped
    assert last["bad_frames"].get("7", {}).get("counter", 0) >= 20
    assert ("fault", "bad_frames:counter") in [(s, r) for _, s, r in states(run, 7)]
    babble = [m for m in run.bus if m.arbitration_id == codec.DATA_BASE + 7
              and 5.0 <= run.rel(m.timestamp) <= 6.5]
    others = [m for m in run.bus if m.arbitration_id != codec.DATA_BASE + 7
              and 5.0 <= run.rel(m.timestamp) <= 6.5]
    assert len(babble) > len(others) / 11  # it did babble (the VM sends what it can)
    # every valid frame of the others during the babble was published
    for b in CFG.board_ids:
        if b != 7:
            missing, _, n = unpublished(run, b, 5.0, 6.5)
            assert not missing, (b, n, missing[:10])
    # and the babbler's own fresh frames still came through
    assert any(5.0 <= run.rel(p["t_rx"]) <= 6.5 for p in run.prox(7))


def test_reboot_is_noticed(run: Run) -> None:
    seq = states(run, 8)
    assert any(r == "reboot" for _, _, r in seq), seq
    assert max(h["reboots"] for h in run.health(8)) == 1
    assert seq[-1][1:] == ("ok", "")


def test_sensor_error_is_a_fault(run: Run) -> None:
    sr = [(s, r) for _, s, r in states(run, 10)]
    # the board also reports state fault in its heartbeat: either reason is right
    assert ("fault", "sensor_error:cap_watchdog") in sr or ("fault", "board_fault") in sr, sr
    flagged = [p for p in run.prox(10) if "cap_watchdog" in p["sensor_flags"]]
    assert len(flagged) >= 5
    # the capacitive word is invalid: the nearest, most careful reading, never "nothing"
    assert all(p["health"] == "fault" and p["distance_mm"] == 0.0 for p in flagged)
    assert any(h["board_state"] == "fault" for h in run.health(10))
    assert sr[-1] == ("ok", "")


def test_healthy_boards_never_lost_and_stats_published(run: Run) -> None:
    for b in (1, 2, 3, 11):
        assert "lost" not in [s for t, s, _ in states(run, b) if t > 1.0], states(run, b)
    stats = run.stats()
    assert len(stats) >= DURATION_S * 0.5
    mid = [s for s in stats if 3.0 < run.rel(s["t_pub"]) < DURATION_S]
    assert mid and max(s["frames_per_s"]["1"] for s in mid) > 0.2 * RATE_HZ
    c = stats[-1]
    assert c["frames_total"] == sum(c["decoded"].values()) + sum(c["dropped"].values())
    # the kernel filter passes every frame of the boards (not the gateway's own commands)
    assert c["frames_total"] == sum(1 for m in run.bus
                                    if not codec.CMD_BASE < m.arbitration_id < codec.CMD_BASE + 16)


def test_rebaseline_command_round_trip(run: Run) -> None:
    acks = run.payloads(topics.key(ROBOT, "gateway", "command_ack", 3))
    got = [(a["command"], a["result"], a["request_seq"]) for a in acks]
    # in the slow VM the board may answer after the gateway's timeout: then it says so
    # and still reports the late answer for the same request
    assert got in ([("rebaseline", "ok", 1)],
                   [("rebaseline", "timeout", 1), ("rebaseline", "ok", 1)]), got
    ok = acks[-1]
    assert ok.get("late", False) == (len(acks) == 2)
    # the command frame was on the bus, and the board's ack
    assert any(m.arbitration_id == codec.CMD_BASE + 3 for m in run.bus)
    t_ack = ok["t_pub"]
    before = [h["cap_baseline_ff"] for h in run.health(3)
              if run.rel(h["t_pub"]) < REBASELINE_AT_S]
    after = [h["cap_baseline_ff"] for h in run.health(3) if h["t_pub"] > t_ack]
    assert before and after
    # nothing was near: the board's average is the old baseline within noise and drift
    assert after[0] == pytest.approx(before[-1], abs=1.5)
    assert all(p["distance_mm"] is None for p in run.prox(3) if p["t_rx"] > t_ack)


# --- the full rate through the gateway (issue 14) -----------------------------------

FULL_S = 14.0
FULL_WINDOW = (3.0, 13.0)  # timeline seconds judged (10 s): after the boards' first truth
#: the issue's floor: messages per board and second that reach a subscriber within the window
FULL_DELIVERED_PER_S = 95.0


def full_rate_truth(board: int) -> tuple[float, str]:
    """From t = 2 s on: metal close up on the even boards, a hand farther on the odd ones."""
    return (30.0 + board, M) if board % 2 == 0 else (40.0 + 8.0 * board, H)


def test_gateway_publishes_every_frame_of_11_boards_at_100_hz_from_the_c_firmware(
        vcan0: str, module_procs: ProcessManager, zenoh_router: Router,
        zenoh_session: Any) -> None:
    """The C firmware at the boards' nominal 100 Hz on vcan0 and the Python gateway on the
    same bus, in the default config (no slowed rates): the kernel drops no frame on the
    gateway's socket, every data frame on the bus comes out as one proximity message at a
    zenoh subscriber, each with the right distance and material, and at least 95 of each
    board's messages a second reach the subscriber within the window (the issue's floor;
    the gateway's puts run in their own thread, docs/firmware_sim.md "Full rate on
    vcan0")."""
    tl = module_procs.log_dir / "full_rate.yaml"
    tl.write_text(yaml.safe_dump({"duration_s": FULL_S, "boards": {
        b: [{"t": 0.0, "distance_mm": None, "material": "none"},
            {"t": 2.0, "distance_mm": full_rate_truth(b)[0], "material": full_rate_truth(b)[1]}]
        for b in CFG.board_ids}}))
    cfg_path = write_config(module_procs.log_dir / "full_rate_config.yaml", {})
    col = Collector(zenoh_session, f"proxgate/{ROBOT}/**")
    gw = module_procs.start("gateway-full-rate", proxgate_argv(
        "gateway", "--config", str(cfg_path), "--can", f"socketcan:{vcan0}", "--router",
        zenoh_router.endpoint, "--status-every", "2",
        "--state-dir", str(module_procs.log_dir / "state-full-rate")))
    gw.wait_for(r"proxgate gateway: up", timeout=60 * SLOWDOWN)
    t_start = time.monotonic()
    obs = DrainObserver(vcan0)  # read after the run: no CPU taken from it in the VM
    try:
        fw = module_procs.start("firmware-sim-full-rate", proxgate_argv(
            "firmware-sim", "--config", str(cfg_path), "--can", f"socketcan:{vcan0}",
            "--timeline", str(tl), "--seed", str(SEED), "--impl", "c"))
        assert fw.wait(timeout=(FULL_S + 60) * SLOWDOWN) == 0, fw.log()[-3000:]
        t_bus_end = time.monotonic()
        # until the gateway has worked off what queued on its socket: no proximity for
        # 3 s (health and stats go on)
        prox = topics.proximity(ROBOT, 1)[:-1]
        n, t_last, end = -1, time.monotonic(), time.monotonic() + 20 * SLOWDOWN
        while time.monotonic() < end and time.monotonic() - t_last < 3.0:
            time.sleep(0.5)
            m = len(col.items(prox))
            if m != n:
                n, t_last = m, time.monotonic()
        t_drained = t_last
        assert gw.stop(timeout=30 * SLOWDOWN) == 0, gw.log()[-3000:]
    finally:
        frames, obs_drops = obs.drain()
        col.close()
    t_stopped = time.monotonic()
    assert frames and obs_drops == 0, (obs_drops, fw.log()[-3000:])
    t0 = frames[0].timestamp
    lo, hi = FULL_WINDOW
    items = col.items()
    figures, bad, missing = {}, {}, {}
    for b in CFG.board_ids:
        msgs = [p for _, k, p in items if k == topics.proximity(ROBOT, b)
                and lo <= p["t_rx"] - t0 <= hi]
        # every data frame on the bus in the window (inside it by a margin: receive
        # stamps differ by microseconds) as one message: same counter, same receive time
        pub: dict[int, list[float]] = defaultdict(list)
        for p in msgs:
            pub[p["counter"]].append(p["t_rx"])
        unmatched = []
        for m in frames:
            if m.arbitration_id == codec.DATA_BASE + b and \
                    lo + 0.01 <= m.timestamp - t0 <= hi - 0.01:
                c = codec.decode_data(m.arbitration_id, m.data)[4]
                hit = next((x for x in pub.get(c, []) if abs(x - m.timestamp) < 1e-3), None)
                if hit is None:
                    unmatched.append((round(m.timestamp - t0, 3), c))
                else:
                    pub[c].remove(hit)
        if unmatched:
            missing[b] = unmatched[:5]
        d_exp, m_exp = expected(*full_rate_truth(b))
        wrong = [(round(p["t_rx"] - t0, 3), p["distance_mm"], p["material"], p["health"])
                 for p in msgs if p["material"] != m_exp or p["health"] != "ok"
                 or p["distance_mm"] is None
                 or abs(p["distance_mm"] - d_exp) > tolerance_mm(d_exp)]
        on_bus = sum(1 for m in frames if m.arbitration_id == codec.DATA_BASE + b
                     and lo <= m.timestamp - t0 <= hi)
        figures[b] = (round(len(msgs) / (hi - lo), 1), round(on_bus / (hi - lo), 1), len(wrong))
        if wrong:
            bad[b] = wrong[:5]
    stats = [p for _, k, p in items if k == topics.gateway_stats(ROBOT)]
    late = [t_recv - p["t_rx"] for t_recv, k, p in items
            if k.startswith(topics.proximity(ROBOT, 1)[:-1]) and lo <= p["t_rx"] - t0 <= hi]
    rt_rate = {b: round(sum(1 for t_recv, k, p in items if k == topics.proximity(ROBOT, b)
                            and lo <= p["t_rx"] - t0 <= hi and t_recv <= t0 + hi + 0.1)
                        / (hi - lo), 1) for b in CFG.board_ids}
    # the subscriber's receive rate: the window's messages of a board over the time they
    # took to arrive (a backlog that only delays them does not lower it; falling behind does)
    rx_rate = {}
    for b in CFG.board_ids:
        tr = sorted(t_recv for t_recv, k, p in items if k == topics.proximity(ROBOT, b)
                    and lo <= p["t_rx"] - t0 <= hi)
        rx_rate[b] = round((len(tr) - 1) / (tr[-1] - tr[0]), 1) if len(tr) > 1 else 0.0
    lag_lo = [t_recv - p["t_rx"] for t_recv, k, p in items if k.startswith(
        topics.proximity(ROBOT, 1)[:-1]) and lo <= p["t_rx"] - t0 <= lo + 0.2]
    lag_hi = [t_recv - p["t_rx"] for t_recv, k, p in items if k.startswith(
        topics.proximity(ROBOT, 1)[:-1]) and hi - 0.2 <= p["t_rx"] - t0 <= hi]
    print(f"full rate through the gateway: received at the subscriber (msgs/s over the "
          f"time the window's messages took to arrive) {rx_rate}; lateness at the window's "
          f"start {sorted(lag_lo)[len(lag_lo) // 2] if lag_lo else None} s, at its end "
          f"{sorted(lag_hi)[len(lag_hi) // 2] if lag_hi else None} s")
    print(f"full rate through the gateway, {hi - lo:.0f} s window: board: (proximity msgs/s, "
          f"data frames/s on the bus, wrong) {figures}; delivered within the window (msgs/s) "
          f"{rt_rate}; receipt at the subscriber after the frame: median "
          f"{sorted(late)[len(late) // 2] if late else None:.3f} s, max "
          f"{max(late, default=0):.3f} s; the last message {t_drained - t_bus_end:.1f} s after "
          f"the boards stopped; run {t_stopped - t_start:.0f} s, analysis "
          f"{time.monotonic() - t_stopped:.0f} s; gateway kernel_drops "
          f"{stats[-1].get('kernel_drops') if stats else None}")
    assert stats and stats[-1]["kernel_drops"] == 0, (stats[-1:], gw.log()[-2000:])
    assert not bad, bad
    assert not missing, missing
    slow = {b: r for b, r in rt_rate.items() if r < FULL_DELIVERED_PER_S}
    assert not slow, (f"boards delivered to the subscriber at under "
                      f"{FULL_DELIVERED_PER_S} msgs/s within the window", slow, rx_rate)

