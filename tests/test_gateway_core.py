"""The gateway's pure core: frames in, payloads out (no I/O, time as an argument)."""

from __future__ import annotations

import json
import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import config, topics
from gateway.core import DROP_REASONS, Gateway, GatewayParams
from protocol import codec, units

CFG = config.load()
ROBOT = CFG.robot
CAL = CFG.boards[0].calibration
A_H = CAL.cap_amplitude_ff["human"]
A_M = CAL.cap_amplitude_ff["metal"]
LAM = CAL.cap_decay_mm
BASE_C = 8000.0
BASE_L = units.NOMINAL_IND_RAW
T0 = 1000.0


def msg(aid: int, data: bytes, t: float, **kw: object) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=aid, data=data, is_extended_id=False, **kw)


class Board:
    """Frames of one simulated board (a test double of the firmware, nothing more)."""

    def __init__(self, bid: int):
        self.bid = bid
        self.counter = 0
        self.scounter = 0

    def data(self, t: float, d: float | None = None, material: str = "human",
             ind_ppm: float = 0.0, flags: int = 0, cap_ff: float | None = None) -> can.Message:
        if cap_ff is None:
            cap_ff = BASE_C
            if d is not None:
                cap_ff += (A_H if material == "human" else A_M) * math.exp(-d / LAM)
        ind_raw = ind_raw_for_ppm(ind_ppm)
        aid, data = codec.encode_data(self.bid, units.cap_ff_to_raw(cap_ff), ind_raw, flags,
                                      self.counter)
        self.counter = (self.counter + 1) % 15
        return msg(aid, data, t)

    def status(self, t: float, state: str = "operational", rate_hz: int = 100) -> can.Message:
        aid, data = codec.encode_status(self.bid, state, "1.2.3", 31.5, 0, self.scounter,
                                        rate_hz=rate_hz)
        self.scounter = (self.scounter + 1) % 15
        return msg(aid, data, t)


def ind_raw_for_ppm(ppm: float) -> int:
    return units.ind_uh_to_raw(units.ind_raw_to_uh(BASE_L) * (1.0 + ppm * 1e-6))


def by_key(out: list[tuple[str, dict]], kind: str) -> list[dict]:
    return [p for k, p in out if k.split("/")[2] == kind]


def started(boards: tuple[int, ...] = (3,), learn: bool = True) -> tuple[Gateway, dict, float]:
    """A gateway whose boards are operational, with their stored baselines verified."""
    gw = Gateway(CFG, t0=T0, baselines={b: (BASE_C, BASE_L) for b in boards})
    sims = {b: Board(b) for b in boards}
    t = T0
    for b in boards:
        gw.on_message(sims[b].status(t))
    for _ in range(20 if learn else 0):
        t += 0.01
        for b in boards:
            gw.on_message(sims[b].data(t))
    return gw, sims, t


# --------------------------------------------------------------------------- decoding


def test_the_gateway_decodes_data_frames_with_the_codecs_one_fast_path(monkeypatch) -> None:
    # the property test against cantools runs on codec.decode_data
    # (tests/test_protocol.py::test_decode_data_matches_cantools_on_random_frames); this
    # checks that the gateway's data frames really go through it
    import gateway.core as core

    seen: list[tuple[int, bytes]] = []

    def spy(aid: int, data: bytes) -> tuple[int, int, int, int, int] | None:
        seen.append((aid, bytes(data)))
        return codec.decode_data(aid, data)

    monkeypatch.setattr(core, "_decode_data", spy)
    gw = Gateway(CFG, t0=T0)
    aid, data = codec.encode_data(3, 600000, 1900000, 0, 0)
    out = gw.on_message(msg(aid, data, T0 + 0.01))
    assert seen == [(aid, data)]
    (p,) = by_key(out, "proximity")
    assert p["counter"] == 0


@settings(max_examples=200, deadline=None)
@given(cap=st.integers(1, codec.CAP_RAW_MAX), ind=st.integers(1, codec.IND_RAW_MAX),
       flags=st.integers(0, codec.FLAGS_MASK), counter=st.integers(0, 14))
def test_core_reports_the_decoded_fields(cap: int, ind: int, flags: int, counter: int) -> None:
    gw = Gateway(CFG, t0=T0)
    aid, data = codec.encode_data(5, cap, ind, flags, counter)
    out = gw.on_message(msg(aid, data, T0 + 0.01))
    (p,) = by_key(out, "proximity")
    assert p["counter"] == counter
    assert p["cap_ff"] == pytest.approx(units.cap_raw_to_ff(cap), rel=1e-10)
    assert p["sensor_flags"] == codec.flag_names(flags)
    assert p["board"] == 5 and p["t_rx"] == T0 + 0.01


def test_bad_frames_counted_by_reason_and_never_raised() -> None:
    gw, sims, t = started()
    b = sims[3]
    good = b.data(t + 0.01)
    bad_crc = bytearray(good.data)
    bad_crc[0] ^= 0x55
    cases = {
        "crc": msg(good.arbitration_id, bytes(bad_crc), t),
        "dlc": msg(good.arbitration_id, bytes(good.data[:7]), t),
        "unknown_id": msg(0x123, bytes(8), t),
        "extended_id": can.Message(timestamp=t, arbitration_id=0x103, data=bytes(8),
                                   is_extended_id=True),
        "remote_frame": msg(0x103, b"", t, is_remote_frame=True, dlc=8),
        "error_frame": can.Message(timestamp=t, arbitration_id=0x4, is_error_frame=True,
                                   data=bytes(8)),
        "unknown_board": Board(13).data(t),
    }
    for reason, m in cases.items():
        before = gw.counts()["dropped"][reason]
        out = gw.on_message(m)
        assert not by_key(out, "proximity")
        assert gw.counts()["dropped"][reason] == before + 1, reason
    c = gw.counts()
    assert c["total"] == sum(c["decoded"].values()) + sum(c["dropped"].values())
    assert set(c["dropped"]) == set(DROP_REASONS)


def test_alive_counter_checked_as_e2e_profile_1() -> None:
    """AUTOSAR E2E P01 on the data frames (gateway.e2e_max_delta_counter_init 2)."""
    gw, sims, t = started()
    b = sims[3]
    m1 = b.data(t + 0.01)
    assert by_key(gw.on_message(m1), "proximity")
    # the same counter again (a frozen counter): REPEATED, dropped
    m_rep = msg(m1.arbitration_id, bytes(m1.data), t + 0.015)
    assert not by_key(gw.on_message(m_rep), "proximity")
    assert gw.counts()["dropped"]["counter"] == 1
    # 2 frames lost: OK_SOME_LOST, used, 2 counted as lost
    for _ in range(2):
        b.data(t)
    assert by_key(gw.on_message(b.data(t + 0.02)), "proximity")
    assert gw.stats(t + 0.02)["counter_gaps"] == {"3": 2}
    # a jump of 6 right after a good frame: WRONG_SEQUENCE, dropped
    for _ in range(5):
        b.data(t)
    assert not by_key(gw.on_message(b.data(t + 0.025)), "proximity")
    assert gw.counts()["dropped"]["sequence"] == 1
    # counter 15 is not a P01 counter: ERROR, dropped (sealed by hand: encoders refuse it)
    raw = bytearray(b.data(t + 0.03).data)
    raw[1] = (raw[1] & 0xF0) | 15
    raw[0] = codec.crc8(bytes(raw[1:]), 3)
    assert not by_key(gw.on_message(msg(codec.DATA_BASE + 3, bytes(raw), t + 0.03)),
                      "proximity")
    assert gw.counts()["dropped"]["counter"] == 2
    # after a silence longer than the stale timeout the check starts again (INITIAL)
    for _ in range(7):
        b.data(t)
    assert by_key(gw.on_message(b.data(t + 0.5)), "proximity")
    # the wrap 14 -> 0 over many frames: all used
    n0 = gw.counts()["decoded"]["data"]
    for k in range(40):
        gw.on_message(b.data(t + 0.51 + 0.01 * k))
    assert gw.counts()["decoded"]["data"] == n0 + 40


def test_status_frames_counter_is_checked() -> None:
    """The heartbeat's counter is checked like the data frames': a repeated heartbeat (a
    transmit loop re-sending its last one) is no sign of life."""
    gw, sims, t = started()
    b = sims[3]
    hb = b.status(t + 0.1)
    gw.on_message(hb)
    assert gw.counts()["dropped"]["counter"] == 0
    n = gw.counts()["decoded"]["status"]
    for k in range(1, 6):  # the same heartbeat every 0.4 s
        gw.on_message(msg(hb.arbitration_id, bytes(hb.data), t + 0.1 + 0.4 * k))
        gw.on_message(b.data(t + 0.1 + 0.4 * k))
    assert gw.counts()["decoded"]["status"] == n
    assert gw.counts()["dropped"]["counter"] == 5
    # no valid heartbeat for 1.5 s: lost, although repeated ones (and data) kept coming
    gw.poll(t + 2.11)
    assert gw.health_state(3) == "lost"
    # a jump in the heartbeats' counter right after a good one: WRONG_SEQUENCE
    gw2, sims2, t2 = started()
    b2 = sims2[3]
    gw2.on_message(b2.status(t2 + 0.1))
    for _ in range(6):
        b2.status(t2)
    gw2.on_message(b2.status(t2 + 0.2))
    assert gw2.counts()["dropped"]["sequence"] == 1
    # a boot heartbeat restarts both checks: counter 0 is fine
    b2.scounter = b2.counter = 0
    gw2.on_message(b2.status(t2 + 0.3, "boot"))
    assert by_key(gw2.on_message(b2.data(t2 + 0.31)), "proximity")
    assert gw2.counts()["dropped"]["sequence"] == 1


def test_frozen_counter_is_a_fault_and_the_board_goes_stale() -> None:
    gw, sims, t = started()
    b = sims[3]
    frozen = b.data(t + 0.01)
    gw.on_message(frozen)
    health = []
    for k in range(1, 10):
        health += by_key(gw.on_message(msg(frozen.arbitration_id, bytes(frozen.data),
                                           t + 0.01 + 0.01 * k)), "health")
    states = [(h["state"], h["reason"]) for h in health]
    # no valid data for 3 periods: stale; the 5th repeat within 1 s: fault
    assert states == [("stale", "no_data"), ("fault", "bad_frames:counter")]


# --------------------------------------------------------------------------- measurement


@pytest.mark.parametrize("d", [5.0, 30.0, 80.0, 120.0, 160.0, 190.0])
def test_distance_of_a_human_matches_the_curve(d: float) -> None:
    gw, sims, t = started()
    p = None
    for k in range(5):
        (p,) = by_key(gw.on_message(sims[3].data(t + 0.01 * (k + 1), d, "human", 200.0)),
                      "proximity")
    assert p["material"] == "human" and p["material_confirmed"]
    # quantisation of the capacitance word (0.13 fF) is the only error
    dd = LAM * units.cap_lsb_ff() / (A_H * math.exp(-d / LAM))
    assert p["distance_mm"] == pytest.approx(d, abs=max(0.05, 2 * dd))
    assert p["health"] == "ok"


def test_metal_close_up_is_metal_as_a_hint_and_read_with_the_conservative_curve() -> None:
    gw, sims, t = started()
    outs = []
    for k in range(6):
        (p,) = by_key(gw.on_message(sims[3].data(t + 0.01 * (k + 1), 50.0, "metal", -5000.0)),
                      "proximity")
        outs.append(p)
    mats = [p["material"] for p in outs]
    assert mats[0] == "human"  # at once, as the safe class
    assert mats[-1] == "metal"
    assert mats.index("metal") == GatewayParams().debounce - 1
    # metal is a hint for the velocity limits; the distance stays on the human curve (a
    # metal verdict cannot rule out the hand holding it): nearer than it is, before and
    # after the verdict
    for p in outs:
        assert p["distance_mm"] == pytest.approx(50.0 - LAM * math.log(A_M / A_H), abs=0.1)


def test_metal_far_away_reads_as_human_nearer_than_it_is() -> None:
    gw, sims, t = started()
    for k in range(6):
        (p,) = by_key(gw.on_message(sims[3].data(t + 0.01 * (k + 1), 150.0, "metal", 0.0)),
                      "proximity")
    assert p["material"] == "human" and not p["material_confirmed"]
    assert p["distance_mm"] == pytest.approx(150.0 - LAM * math.log(A_M / A_H), abs=0.5)


def test_beyond_range_is_no_obstacle() -> None:
    gw, sims, t = started()
    (p,) = by_key(gw.on_message(sims[3].data(t + 0.01, 230.0, "human")), "proximity")
    assert p["distance_mm"] is None and p["material"] == "none"
    assert p["approach_speed_mm_s"] == 0.0


def test_approach_speed_of_an_approaching_hand() -> None:
    gw, sims, t = started()
    v = 250.0
    for k in range(40):
        tk = t + 0.01 * (k + 1)
        (p,) = by_key(gw.on_message(sims[3].data(tk, 180.0 - v * 0.01 * k, "human", 200.0)),
                      "proximity")
    assert p["approach_speed_mm_s"] == pytest.approx(v, rel=0.05)


def test_material_change_does_not_read_as_motion() -> None:
    gw, sims, t = started()
    speeds = []
    for k in range(30):
        ppm = -5000.0 if k >= 15 else 0.0
        (p,) = by_key(gw.on_message(sims[3].data(t + 0.01 * (k + 1), 30.0, "metal", ppm)),
                      "proximity")
        speeds.append(p["approach_speed_mm_s"])
    assert p["material"] == "metal"
    assert max(abs(s) for s in speeds) < 1.0


def test_stored_baseline_is_verified_at_start_never_replaced() -> None:
    gw = Gateway(CFG, t0=T0, baselines={3: (BASE_C, BASE_L)})
    b = Board(3)
    gw.on_message(b.status(T0))
    n = GatewayParams().verify_samples
    outs = []
    for k in range(n + 2):
        outs += gw.on_message(b.data(T0 + 0.01 * (k + 1), cap_ff=BASE_C + 0.5 * (k % 3)))
    prox = by_key(outs, "proximity")
    assert all(p["health"] == "unknown" for p in prox[:n - 1])
    assert prox[-1]["health"] == "ok" and prox[-1]["distance_mm"] is None
    assert gw.baseline_state(3) == "ok"
    # compared, not adopted (the drift filter has had two samples since: 30 s time constant)
    assert gw.calibration(3).cap_baseline_ff == pytest.approx(BASE_C, abs=0.01)
    states = [(h["state"], h["reason"]) for h in by_key(outs, "health")]
    assert states[-1] == ("ok", "") and ("unknown", "baseline") in states


def test_no_stored_baseline_is_never_ok_until_an_operator_rebaselines() -> None:
    gw = Gateway(CFG, t0=T0)  # the default config stores no baseline
    b = Board(3)
    gw.on_message(b.status(T0))
    outs = []
    for k in range(300):
        tk = T0 + 0.01 * (k + 1)
        if k % 50 == 0:
            outs += gw.on_message(b.status(tk))
        outs += gw.on_message(b.data(tk))
    prox = by_key(outs, "proximity")
    # nothing is learned: the nearest, most careful reading, and never ok
    assert all(p["health"] == "unknown" and p["distance_mm"] == 0.0 for p in prox)
    assert gw.baseline_state(3) == "missing" and gw.calibration(3).cap_baseline_ff is None
    (h,) = [p for k, p in gw.poll(T0 + 3.01) if k == topics.health(ROBOT, 3)]
    assert (h["state"], h["reason"], h["baseline"]) == ("unknown", "baseline", "missing")
    # the operator re-baselines (nothing in front): adopted, ok, and handed over to store
    fr = codec.decode(*_aid_data(gw.command(3, "rebaseline", 0, T0 + 3.01)))
    aid, data = codec.encode_ack(3, "rebaseline", "ok", units.cap_ff_to_raw(BASE_C), fr.token,
                                 BASE_L)
    gw.on_message(msg(aid, data, T0 + 3.2))
    assert gw.baseline_state(3) == "ok"
    assert gw.baseline_updates == {3: (pytest.approx(BASE_C, abs=0.1), BASE_L)}
    (p,) = by_key(gw.on_message(b.data(T0 + 3.21, 100.0)), "proximity")
    assert p["health"] == "ok" and p["distance_mm"] == pytest.approx(100.0, abs=0.5)


def test_sensor_error_flag_is_fault_and_cap_error_reads_nearest() -> None:
    gw, sims, t = started()
    out = gw.on_message(sims[3].data(t + 0.01, flags=codec.FLAG_BITS["cap_watchdog"]))
    (h,) = by_key(out, "health")
    assert (h["state"], h["reason"]) == ("fault", "sensor_error:cap_watchdog")
    (p,) = by_key(out, "proximity")
    assert p["health"] == "fault" and p["sensor_flags"] == ["cap_watchdog"]
    assert p["distance_mm"] == 0.0 and p["material"] == "human"
    # an inductive error leaves the distance valid, the material the safe default
    gw, sims, t = started()
    out = gw.on_message(sims[3].data(t + 0.01, 30.0, "metal", -5000.0,
                                     flags=codec.FLAG_BITS["ind_watchdog"]))
    (p,) = by_key(out, "proximity")
    assert p["material"] == "human" and p["health"] == "fault"
    assert p["distance_mm"] < 30.0


def test_babbling_board_is_rate_limited_and_others_unaffected() -> None:
    gw, sims, t = started(boards=(3, 4))
    prox = {3: 0, 4: 0}
    health3 = []
    for k in range(1, 201):  # 1 s: board 3 babbles at 2 kHz, board 4 sends at 100 Hz
        tk = t + 0.0005 * k
        out = gw.on_message(sims[3].data(tk, 100.0))
        health3 += by_key(out, "health")
        prox[3] += len(by_key(out, "proximity"))
        if k % 20 == 0:
            out = gw.on_message(sims[4].data(tk, 100.0))
            prox[4] += len(by_key(out, "proximity"))
            for h in by_key(out, "health"):
                assert h["state"] == "ok"
    assert prox[4] == 10
    assert gw.counts()["dropped"]["rate"] > 100
    assert prox[3] < 200 * 0.4
    assert any(h["reason"] == "babble" for h in health3)
    assert gw.health_state(4) == "ok"


# --------------------------------------------------------------------------- health, poll


def test_poll_publishes_changes_at_once_and_everything_at_1hz() -> None:
    gw, sims, t = started(boards=(3,))
    out = gw.poll(t + 0.035)
    (h,) = by_key(out, "health")
    assert (h["board"], h["state"], h["reason"]) == (3, "stale", "no_data")
    assert gw.poll(t + 0.04) == []
    out = gw.poll(T0 + 1.0)
    hs = by_key(out, "health")
    assert sorted(h["board"] for h in hs) == sorted(CFG.board_ids)
    (s,) = by_key(out, "gateway")
    assert s["frames_total"] == gw.counts()["total"]
    assert s["kernel_drops"] == 0
    out = gw.poll(T0 + 1.6)
    lost = {h["board"]: h for h in by_key(out, "health")}
    assert lost[3]["state"] == "lost" and lost[3]["reason"] == "no_heartbeat"
    # boards never heard of are lost too
    assert all(h["state"] == "lost" for h in lost.values())
    seqs = [h["seq"] for k, h in gw.poll(T0 + 2.0) if k == topics.health(ROBOT, 3)]
    assert seqs and seqs[0] > lost[3]["seq"]


def test_reboot_is_published_at_once() -> None:
    gw, sims, t = started()
    b = sims[3]
    gw.poll(t + 0.5)  # silent for 0.5 s -> stale
    b.counter = 0
    out = gw.on_message(b.status(t + 0.5, "boot"))
    (h,) = by_key(out, "health")
    assert (h["state"], h["reason"], h["reboots"]) == ("unknown", "reboot", 1)
    # counters reset at boot: the first frame with counter 0 is accepted
    assert by_key(gw.on_message(b.data(t + 0.51)), "proximity")
    out = gw.on_message(b.status(t + 0.52, "operational"))
    (h,) = by_key(out, "health")
    assert h["state"] == "ok"


def test_stats_frames_per_second() -> None:
    gw, sims, t = started(boards=(3, 4))
    gw.stats(t)
    for k in range(100):
        gw.on_message(sims[3].data(t + 0.01 * (k + 1)))
    s = gw.stats(t + 1.0)
    assert s["frames_per_s"]["3"] == pytest.approx(100.0)
    assert s["frames_per_s"]["4"] == 0.0


def _scripted_bus(seed: int, boards: tuple[int, ...], seconds: float):
    """A random 1 ms grid of bus events for ``boards``: data at 100 Hz (nothing near for
    the first 0.3 s, the baseline check), now and then sensor error flags, corrupt
    frames, counter jumps and silences; heartbeats every 0.5 s (now and then a boot, a
    fault, a rate change); link losses and commands: (t, kind, board, frame)."""
    import random

    rng = random.Random(seed)
    sims = {b: Board(b) for b in boards}
    silent_until = dict.fromkeys(boards, 0.0)
    phase = {b: rng.randrange(10) for b in boards}
    link_up_at = None
    events = []
    for k in range(int(seconds * 1000)):
        t = round(T0 + 0.001 * k, 9)
        for b in boards:
            s = sims[b]
            if t < silent_until[b]:
                continue
            if rng.random() < 0.0003:
                silent_until[b] = t + rng.choice((0.02, 0.05, 0.3, 1.2))
                continue
            if (k + phase[b]) % 10 == 0:
                r = rng.random()
                if r < 0.005:
                    m = s.data(t, flags=1)
                elif r < 0.01:
                    m = s.data(t)
                    m.data = bytearray(m.data)
                    m.data[-1] ^= 0xFF
                elif r < 0.015:
                    s.counter = (s.counter + 5) % 15
                    m = s.data(t)
                else:
                    near = k > 300 and rng.random() < 0.3
                    m = s.data(t, d=rng.choice((30.0, 80.0)) if near else None)
                events.append((t, "frame", b, m))
            if (k + phase[b]) % 500 == 0:
                state = rng.choices(("operational", "boot", "fault"), (30, 1, 1))[0]
                rate = rng.choices((100, 50), (30, 1))[0]
                events.append((t, "frame", b, s.status(t, state, rate_hz=rate)))
        r = rng.random()
        if link_up_at is None and r < 0.0003:
            events.append((t, "link_down", None, None))
            link_up_at = t + rng.choice((0.01, 0.1, 0.6))
        elif link_up_at is not None and t >= link_up_at:
            events.append((t, "link_up", None, None))
            link_up_at = None
        elif r > 0.999:
            events.append((t, "command", rng.choice(boards), None))
        events.append((t, "poll", None, None))
    return events


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_poll_skipping_a_quiet_time_publishes_what_polling_every_time_publishes(seed) -> None:
    boards = (3, 4, 5)
    # a command times out sooner than a board's data goes stale: only the command can end
    # a quiet time then
    params = GatewayParams(command_timeout_s=0.003)
    fast, full = (Gateway(CFG, params, baselines={b: (BASE_C, BASE_L) for b in boards})
                  for _ in range(2))
    for t, kind, board, frame in _scripted_bus(seed, boards, 4.0):
        outs = []
        for gw in (fast, full):
            if kind == "frame":
                outs.append(gw.on_message(frame))
            elif kind == "link_down":
                outs.append(gw.on_link_down(t))
            elif kind == "link_up":
                outs.append(gw.on_link_up(t))
            elif kind == "command":
                outs.append([gw.command(board, "set_rate", 100, t).data])
            else:
                if gw is full:
                    gw._quiet_until = -math.inf  # the work of every poll, done
                outs.append(gw.poll(t))
        assert outs[0] == outs[1], (t, kind, board)
    assert fast.counts() == full.counts()
    assert fast.stats(T0 + 5.0) == full.stats(T0 + 5.0)


# --------------------------------------------------------------------------- commands


def test_command_frame_and_ack_and_rebaseline() -> None:
    gw, sims, t = started()
    frame = gw.command(3, "rebaseline", 0, t, request_seq=7)
    fr = codec.decode(frame.arbitration_id, bytes(frame.data))
    assert isinstance(fr, codec.CommandFrame)
    assert (fr.board, fr.command) == (3, "rebaseline")
    new_c = BASE_C + 40.0
    new_l = ind_raw_for_ppm(300.0)
    cap_raw = units.cap_ff_to_raw(new_c)
    aid, data = codec.encode_ack(3, "rebaseline", "ok", cap_raw, fr.token, new_l)
    out = gw.on_message(msg(aid, data, t + 0.2))
    (ack,) = [p for k, p in out if k == topics.key(ROBOT, "gateway", "command_ack", 3)]
    assert (ack["result"], ack["request_seq"], ack["token"]) == ("ok", 7, fr.token)
    assert ack["latency_s"] == pytest.approx(0.2)
    cal = gw.calibration(3)
    assert cal.cap_baseline_ff == pytest.approx(units.cap_raw_to_ff(cap_raw))
    assert cal.ind_baseline_raw == new_l
    # the old baseline plus 40 fF is now nothing
    (p,) = by_key(gw.on_message(sims[3].data(t + 0.21, cap_ff=new_c)), "proximity")
    assert p["distance_mm"] is None


def test_only_the_gateways_own_pending_rebaseline_is_adopted() -> None:
    """A human at 60 mm must stay at 60 mm whatever re-baseline acks appear on the bus:
    another tool's (token not pending), one for another command, a late one."""
    gw, sims, t = started()
    b = sims[3]
    key_ack = topics.key(ROBOT, "gateway", "command_ack", 3)

    def reading(tk: float) -> dict:
        (p,) = by_key(gw.on_message(b.data(tk, 60.0, "human", 200.0)), "proximity")
        return p

    for k in range(5):
        p = reading(t + 0.01 * (k + 1))
    assert (round(p["distance_mm"]), p["material"], p["health"]) == (60, "human", "ok")
    t += 0.05
    # what a board averaging with the human in front would answer
    here_c = BASE_C + A_H * math.exp(-60.0 / LAM)
    cap_raw, ind_l = units.cap_ff_to_raw(here_c), ind_raw_for_ppm(200.0)

    def ack(tok: int, tk: float, command: str = "rebaseline") -> list[dict]:
        aid, data = codec.encode_ack(3, command, "ok", cap_raw, tok, ind_l)
        return [p for k, p in gw.on_message(msg(aid, data, tk)) if k == key_ack]

    # 1) unrequested: no request of ours pending
    ack(200, t + 0.01)
    assert reading(t + 0.02)["distance_mm"] == pytest.approx(60.0, abs=0.5)
    # 2) a pending set_rate answered by a rebaseline ack with its token: not ours either
    fr = codec.decode(*_aid_data(gw.command(3, "set_rate", 50, t + 0.02)))
    ack(fr.token, t + 0.03)
    assert reading(t + 0.04)["distance_mm"] == pytest.approx(60.0, abs=0.5)
    # 3) our own rebaseline, answered after its deadline (1 s + 16 samples): late
    fr = codec.decode(*_aid_data(gw.command(3, "rebaseline", 0, t + 0.04)))
    for k in range(5, 130):
        reading(t + 0.01 * k)
    (late,) = ack(fr.token, t + 1.31)
    assert late.get("late") is True
    p = reading(t + 1.32)
    assert p["distance_mm"] == pytest.approx(60.0, abs=0.5) and p["health"] == "ok"
    assert gw.stats(t + 1.32)["commands"]["rebaseline_acks_ignored"] == 3
    # 4) our own, in time: adopted (the operator asked for it)
    fr = codec.decode(*_aid_data(gw.command(3, "rebaseline", 0, t + 1.33)))
    (a,) = ack(fr.token, t + 1.5)
    assert a["result"] == "ok" and "late" not in a
    assert gw.calibration(3).cap_baseline_ff == pytest.approx(units.cap_raw_to_ff(cap_raw))


def _aid_data(m: can.Message) -> tuple[int, bytes]:
    return m.arbitration_id, bytes(m.data)


def test_command_timeout_and_rejections() -> None:
    gw, sims, t = started()
    frame = gw.command(3, "set_rate", 50, t, request_seq=9)
    out = gw.poll(t + 1.5)
    acks = [p for k, p in out if "command_ack" in k]
    assert [a["result"] for a in acks] == ["timeout"]
    # the board answers after all: reported, naming the request, marked late
    tok = codec.decode(frame.arbitration_id, bytes(frame.data)).token
    aid, data = codec.encode_ack(3, "set_rate", "ok", 50, tok)
    (late,) = [p for k, p in gw.on_message(msg(aid, data, t + 2.0)) if "command_ack" in k]
    assert (late["result"], late["request_seq"], late.get("late")) == ("ok", 9, True)
    assert gw.stats(t + 2.0)["commands"]["acks_unmatched"] == 0
    with pytest.raises(ValueError):
        gw.command(12, "rebaseline")
    with pytest.raises(ValueError):
        gw.command(3, "selfdestruct")
    frame, out = gw.on_command_request("3", b"not json", t)
    assert frame is None and out[0][1]["result"] == "rejected"
    frame, out = gw.on_command_request("3", json.dumps(
        {"v": 1, "seq": 4, "t_pub": t, "command": "set_mode", "value": True}), t)
    assert frame is None and out[0][1]["request_seq"] == 4
    frame, out = gw.on_command_request("x", b"{}", t)
    assert frame is None and out == []
    frame, out = gw.on_command_request("3", json.dumps(
        {"v": 1, "seq": 5, "t_pub": t, "command": "set_rate", "value": 50}), t)
    assert out == [] and codec.decode(frame.arbitration_id, bytes(frame.data)).value == 50
    assert gw.stats(t)["commands"]["rejected"] == 3


def test_set_rate_in_status_adapts_stale_timeout() -> None:
    gw, sims, t = started()
    gw.on_message(sims[3].status(t, rate_hz=20))
    gw.on_message(sims[3].data(t + 0.01))
    assert by_key(gw.poll(t + 0.01 + 0.1), "health") == []  # 3 periods at 20 Hz = 0.15 s
    (h,) = by_key(gw.poll(t + 0.01 + 0.16), "health")
    assert h["state"] == "stale"


# --------------------------------------------------------------------------- JSON


@settings(max_examples=200, deadline=None)
@given(d=st.one_of(st.none(), st.floats(0.0, 200.0)), speed=st.floats(-5000.0, 5000.0),
       ppm=st.floats(-1e5, 1e5), flags=st.integers(0, codec.FLAGS_MASK),
       mat=st.sampled_from(["none", "human", "metal"]), conf=st.booleans(),
       health=st.sampled_from(["ok", "stale", "lost", "fault", "unknown"]),
       t=st.floats(0.0, 2e9))
def test_proximity_json_template_parses_to_the_payload(d, speed, ppm, flags, mat, conf,
                                                       health, t) -> None:
    gw = Gateway(CFG)
    p = {"v": 1, "seq": 12, "t_pub": t, "board": 3, "t_rx": t, "counter": 4,
         "distance_mm": d, "material": mat, "material_confirmed": conf,
         "approach_speed_mm_s": speed, "cap_ff": 8123.4567, "ind_shift_ppm": ppm,
         "sensor_flags": codec.flag_names(flags), "health": health}
    got = json.loads(gw.encode(topics.proximity(ROBOT, 3), p))
    assert set(got) == set(p)
    for k, v in p.items():
        if isinstance(v, float):
            assert got[k] == pytest.approx(v, abs=1e-6 * max(1.0, abs(v)) + 0.05), k
        else:
            assert got[k] == v, k


def test_every_payload_the_core_produces_is_valid_json() -> None:
    gw, sims, t = started(boards=(3, 4))
    outs = []
    for k in range(150):
        outs += gw.on_message(sims[3].data(t + 0.01 * k, 50.0 + k, "metal", -3000.0))
    outs += gw.poll(t + 3.0)
    outs += gw.on_command_request("3", b"[]", t)[1]
    for key, p in outs:
        raw = gw.encode(key, p)
        back = topics.loads(raw)
        assert back["v"] == 1 and back["seq"] == p["seq"]


def test_warm_up_drift_is_tracked_so_nothing_stays_nothing() -> None:
    # a board warming up: +1.6 fF and +25 ppm per degC; 5 degC over 100 s would read as a
    # human at ~170 mm without tracking
    gw, sims, t = started()
    b = sims[3]
    for k in range(10_000):
        tk = t + 0.01 * (k + 1)
        warm = 5.0 * k / 10_000
        (p,) = by_key(gw.on_message(b.data(tk, cap_ff=BASE_C + 1.6 * warm,
                                           ind_ppm=25.0 * warm)), "proximity")
        assert p["distance_mm"] is None, (k, p)
    # and an object after the drift is measured against the drifted baseline
    for _ in range(5):
        tk += 0.01
        (p,) = by_key(gw.on_message(b.data(tk, cap_ff=BASE_C + 8.0 + A_H * math.exp(
            -100.0 / LAM), ind_ppm=125.0 + 200.0)), "proximity")
    # a first-order tracker lags a ramp by rate * tau
    lag = 1.6 * 5.0 / 100.0 * GatewayParams().baseline_track_tau_s
    expected = LAM * math.log(A_H / (A_H * math.exp(-100.0 / LAM) + lag))
    assert p["distance_mm"] == pytest.approx(expected, abs=0.5)
    assert expected < 100.0  # the lag reads nearer, the safe side
    assert p["material"] == "human" and p["material_confirmed"]


def test_on_message_encoded_renders_exactly_what_encode_renders() -> None:
    # two identical gateways, the same frames: the shell's path (on_message_encoded) and
    # the lock-step path (on_message + encode) publish the same bytes
    import random

    from test_gateway_malformed import random_frame

    rng = random.Random(5)
    a, sims_a, t = started(boards=(3, 4, 9))
    b, sims_b, _ = started(boards=(3, 4, 9))
    frames = []
    for k in range(3000):
        tk = t + 0.003 * k
        bid = (3, 4, 9)[k % 3]
        if rng.random() < 0.01:  # now and then garbage (faults, then recovery)
            frames.append(random_frame(rng, tk))
            continue
        d = None if k % 500 < 60 else 20.0 + (k % 200)
        mat = "metal" if bid == 9 else "human"
        ppm = -3000.0 if (mat == "metal" and d is not None and d < 50) else 50.0
        flags = codec.FLAG_BITS["ind_watchdog"] if k % 1499 == 0 else 0
        frames.append(sims_a[bid].data(tk, d, mat, ppm, flags))
    calls = [0]
    enc = a.encode

    def counting_encode(k: str, p: dict) -> bytes:
        calls[0] += 1
        return enc(k, p)

    a.encode = counting_encode  # type: ignore[method-assign]
    n_out = 0
    for m in frames:
        m2 = can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id,
                         data=m.data, is_extended_id=m.is_extended_id,
                         is_remote_frame=m.is_remote_frame, is_error_frame=m.is_error_frame,
                         dlc=m.dlc)
        got = a.on_message_encoded(m, m.timestamp + 1e-4)
        want = [(k, b.encode(k, p)) for k, p in b.on_message(m2, m.timestamp + 1e-4)]
        assert got == want
        n_out += len(got)
    # most of them took the fast path (rendered without a dict, never through encode)
    assert n_out > 2000 and calls[0] < n_out / 2
