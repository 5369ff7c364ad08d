"""firmware_sim.board: the boards' firmware core, driven in lock-step with simulated time."""

from __future__ import annotations

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import config
from common.config import ConfigError
from firmware_sim.board import BOOT_S, REBASELINE_SAMPLES, Board, Firmware
from firmware_sim.faults import BABBLE_HZ, REBOOT_SILENT_S, Fault, parse_fault_spec
from protocol import codec, units

CFG = config.load()
DT = 0.001


def board(bid: int = 3, seed: int = 0, faults=(), cfg=CFG) -> Board:
    return Board(cfg.board(bid), cfg.sensors, seed, faults=faults)


def run(target, t_end: float, t_start: float = 0.0, commands=None):
    """Step ``target`` at 1 ms from t_start to t_end; ``commands``: {t_ms: [msg]}.

    Returns [(t, msg)] of everything it sent, commands' acks included.
    """
    out = []
    commands = commands or {}
    k0, k1 = round(t_start / DT), round(t_end / DT)
    for k in range(k0, k1 + 1):
        t = k * DT
        for m in commands.get(k, []):
            out += [(t, r) for r in target.receive(m, t)]
        out += [(t, m) for m in target.step(t)]
    return out


def cmd(bid: int, command, value: int = 0, token: int = 1) -> can.Message:
    arb, data = codec.encode_command(bid, command, value, token)
    return can.Message(arbitration_id=arb, data=data, is_extended_id=False)


def decoded(frames, kind=None):
    res = []
    for t, m in frames:
        f = codec.decode_message(m)
        if kind is None or isinstance(f, kind):
            res.append((t, f))
    return res


def window(frames, t0, t1):
    return [(t, m) for t, m in frames if t0 <= t < t1]


# --- normal operation ---------------------------------------------------------


def test_boot_then_operational_then_data_at_rate():
    frames = run(board(), 3.0)
    st_ = decoded(frames, codec.StatusFrame)
    assert st_[0][0] == 0.0 and st_[0][1].state == "boot"
    assert st_[1][1].state == "operational" and st_[1][0] == pytest.approx(BOOT_S)
    assert all(s.state == "operational" for _, s in st_[1:])
    assert all(s.fw_version == "1.0.0" and s.rate_hz == 100 and s.mode == "normal"
               for _, s in st_)
    data = decoded(frames, codec.DataFrame)
    assert data[0][0] > BOOT_S
    in_2s = [t for t, _ in data if 1.0 <= t < 3.0]
    assert 199 <= len(in_2s) <= 201  # 100 Hz (crystal within 30 ppm)
    hb = [t for t, _ in st_ if 1.0 <= t < 3.0]
    assert len(hb) == 4  # heartbeat_hz 2
    counters = [f.counter for _, f in data]
    assert all(codec.counter_delta(a, b) == 1 for a, b in zip(counters, counters[1:],
                                                                strict=False))
    assert counters[0] == 0
    sc = [s.counter for _, s in st_]
    assert sc == [i % 15 for i in range(len(sc))]
    assert all(m.arbitration_id == codec.DATA_BASE + 3 for _, m in frames
               if isinstance(codec.decode_message(m), codec.DataFrame))


def test_every_board_of_the_config_sends_valid_frames():
    fw = Firmware(CFG, seed=4)
    frames = run(fw, 1.2)
    boards = {codec.decode_message(m).board for _, m in frames}
    assert boards == set(CFG.board_ids)
    for b in CFG.board_ids:
        ids = {m.arbitration_id for _, m in frames if m.arbitration_id & 0xF == b}
        assert ids == {codec.DATA_BASE + b, codec.STATUS_BASE + b}
    # boards are not in phase: their first data frames are spread over a period
    firsts = sorted({min(t for t, m in frames if m.arbitration_id == codec.DATA_BASE + b)
                     for b in CFG.board_ids})
    assert len(firsts) >= 4 and firsts[-1] - firsts[0] >= 0.004


def test_step_is_cheap_and_idempotent_when_nothing_is_due():
    b = board()
    assert b.step(0.0)  # boot heartbeat
    assert b.step(0.0) == []
    assert b.next_wake == pytest.approx(BOOT_S)
    assert b.step(BOOT_S - 1e-6) == []
    assert b.step(BOOT_S)  # operational heartbeat
    w = b.next_wake
    assert b.step(w - 1e-9) == [] and b.step(w) != []


def test_deterministic_per_seed():
    a = [(t, bytes(m.data)) for t, m in run(Firmware(CFG, seed=7), 1.0)]
    b = [(t, bytes(m.data)) for t, m in run(Firmware(CFG, seed=7), 1.0)]
    c = [(t, bytes(m.data)) for t, m in run(Firmware(CFG, seed=8), 1.0)]
    assert a == b and a != c


def test_data_follows_the_truth():
    b = board()
    run(b, 0.5)
    far = [f.cap_raw for _, f in decoded(run(b, 1.0, 0.501), codec.DataFrame)]
    b.set_truth(20.0, "human")
    near = [f.cap_raw for _, f in decoded(run(b, 1.5, 1.001), codec.DataFrame)]
    assert max(near) < min(far)  # more capacitance, lower frequency, smaller word
    shift = units.cap_raw_to_ff(sum(near) / len(near)) - units.cap_raw_to_ff(
        sum(far) / len(far))
    assert shift == pytest.approx(420 * 2.718281828 ** (-20 / 45), rel=0.02)
    b.set_truth(350.0, "metal")  # out of the field: the baseline again
    again = [f.cap_raw for _, f in decoded(run(b, 2.0, 1.501), codec.DataFrame)]
    assert abs(sum(again) / len(again) - sum(far) / len(far)) < 2


def test_truth_source_is_read_at_sample_time():
    b = board()
    seen = []
    b.truth_source = lambda t: (seen.append(t), (30.0, "metal"))[1]
    data = decoded(run(b, 0.5), codec.DataFrame)
    assert seen == [t for t, _ in data]
    base_ind = b.model.baseline_raw()[1]
    assert all(f.ind_raw > base_ind * 1.002 for _, f in data)  # metal: L down


def test_temperature_reported_and_drifting():
    b = board()
    hb = decoded(run(b, 1.0), codec.StatusFrame)
    assert hb[0][1].temperature_c == 25.0
    b.temperature_override = 40.0
    hb = decoded(run(b, 2.0, 1.001), codec.StatusFrame)
    assert all(s.temperature_c == 40.0 for _, s in hb)
    assert b.temperature_c(0.0) == 40.0
    b.temperature_override = None
    assert b.temperature_c(300.0) == pytest.approx(25.0 + 6.0 * (1 - 2.718281828 ** -1))


# --- commands and acks -----------------------------------------------------------


def test_set_rate_changes_the_data_rate_and_acks():
    b = board()
    frames = run(b, 3.0, commands={1000: [cmd(3, "set_rate", 50, token=9)]})
    acks = decoded(frames, codec.AckFrame)
    assert [(a.command, a.result, a.value, a.token) for _, a in acks] == [
        ("set_rate", "ok", 50, 9)]
    assert acks[0][0] == 1.0
    data = [t for t, _ in decoded(frames, codec.DataFrame)]
    assert 99 <= sum(1 for t in data if 2.0 <= t < 3.0) * 2 <= 101
    assert all(s.rate_hz == 50 for t, s in decoded(frames, codec.StatusFrame) if t > 1.0)


@pytest.mark.parametrize("value", [0, 1001, 2**31])
def test_set_rate_out_of_range_is_refused(value):
    b = board()
    frames = run(b, 1.6, commands={1000: [cmd(3, "set_rate", value, token=4)]})
    (_, a), = decoded(frames, codec.AckFrame)
    assert (a.result, a.value, a.token) == ("bad_value", 100, 4)
    assert sum(1 for t, _ in decoded(frames, codec.DataFrame) if 1.0 < t <= 1.5) == 50
    hb = decoded(frames, codec.StatusFrame)[-1][1]
    assert hb.error_count == 1


def test_set_mode_cap_only_ind_only_standby():
    b = board()
    frames = run(b, 4.0, commands={
        500: [cmd(3, "set_mode", 1, 1)], 1000: [cmd(3, "set_mode", 2, 2)],
        1500: [cmd(3, "set_mode", 3, 3)], 2500: [cmd(3, "set_mode", 0, 4)],
        3000: [cmd(3, "set_mode", 7, 5)]})
    acks = [(a.value, a.result) for _, a in decoded(frames, codec.AckFrame)]
    assert acks == [(1, "ok"), (2, "ok"), (3, "ok"), (0, "ok"), (0, "bad_value")]
    data = decoded(frames, codec.DataFrame)
    cap_only = [f for t, f in data if 0.5 < t < 1.0]
    assert cap_only and all(f.mode == "cap_only" and f.ind_raw == 0 and f.cap_raw > 0
                            for f in cap_only)
    ind_only = [f for t, f in data if 1.0 < t < 1.5]
    assert ind_only and all(f.mode == "ind_only" and f.cap_raw == 0 and f.ind_raw > 0
                            for f in ind_only)
    assert not [t for t, _ in data if 1.5 <= t < 2.5]  # standby: no data
    normal = [f for t, f in data if t > 2.5]
    assert normal and all(f.mode == "normal" for f in normal)
    hb = decoded(frames, codec.StatusFrame)
    # the state change is announced at once, with the ack
    assert (1.5, "standby") in [(t, s.state) for t, s in hb]
    assert (2.5, "operational") in [(t, s.state) for t, s in hb]
    assert all(s.state == "standby" for t, s in hb if 1.5 <= t < 2.5)


def test_rebaseline_averages_the_next_16_samples():
    b = board()
    b.set_truth(120.0, "human")
    frames = run(b, 1.5, commands={1000: [cmd(3, "rebaseline", 0, token=42)]})
    (ta, ack), = decoded(frames, codec.AckFrame)
    assert (ack.command, ack.result, ack.token) == ("rebaseline", "ok", 42)
    after = [f for t, f in decoded(frames, codec.DataFrame) if 1.0 <= t <= ta]
    assert len(after) == REBASELINE_SAMPLES
    assert ack.value == round(sum(f.cap_raw for f in after) / 16)
    assert ack.value2 == round(sum(f.ind_raw for f in after) / 16)
    assert 0.15 <= ta - 1.0 <= 0.17


def test_commands_while_averaging_are_busy():
    b = board()
    frames = run(b, 1.5, commands={1000: [cmd(3, "rebaseline", 0, 1)],
                                   1050: [cmd(3, "set_rate", 20, 2), cmd(3, "rebaseline", 0, 3)]})
    acks = [(a.token, a.command, a.result) for _, a in decoded(frames, codec.AckFrame)]
    assert acks == [(2, "set_rate", "busy"), (3, "rebaseline", "busy"), (1, "rebaseline", "ok")]
    assert b.rate_hz == 100


def test_rebaseline_in_standby_is_refused():
    b = board()
    frames = run(b, 1.2, commands={500: [cmd(3, "set_mode", 3, 1)],
                                   1000: [cmd(3, "rebaseline", 0, 2)]})
    acks = [(a.token, a.result) for _, a in decoded(frames, codec.AckFrame)]
    assert acks == [(1, "ok"), (2, "bad_value")]


def test_unknown_command_and_bad_frames():
    b = board()
    arb, good = codec.encode_command(3, "set_rate", 10, 5)
    bad_crc = can.Message(arbitration_id=arb, data=bytes((good[0] ^ 1,)) + good[1:],
                          is_extended_id=False)
    short = can.Message(arbitration_id=arb, data=good[:6], is_extended_id=False)
    other = cmd(4, "set_rate", 10, 6)
    frames = run(b, 1.6, commands={1000: [cmd(3, 9, 0, 7), bad_crc, short, other]})
    acks = [(a.token, a.command, a.code, a.result) for _, a in decoded(frames, codec.AckFrame)]
    assert acks == [(7, "unknown", 9, "unknown_command")]
    assert b.rate_hz == 100
    hb = decoded(frames, codec.StatusFrame)[-1][1]
    assert hb.error_count == 3  # unknown code, bad CRC, bad DLC; the other board's is not ours


def test_commands_during_boot_are_busy():
    b = board()
    frames = run(b, 0.3, commands={50: [cmd(3, "set_rate", 10, 1)]})
    assert [(a.result) for _, a in decoded(frames, codec.AckFrame)] == ["busy"]


def test_firmware_routes_commands_to_their_board():
    fw = Firmware(CFG, seed=0)
    frames = run(fw, 1.2, commands={1000: [cmd(6, "set_rate", 25, 3)]})
    (_, a), = decoded(frames, codec.AckFrame)
    assert a.board == 6 and fw.boards[6].rate_hz == 25 and fw.boards[5].rate_hz == 100
    assert fw.receive(can.Message(arbitration_id=0x123, data=bytes(8)), 1.3) == []


# --- faults ---------------------------------------------------------------------------


def data_times(frames, bid=3):
    return [t for t, m in frames if m.arbitration_id == codec.DATA_BASE + bid]


def test_fault_silent():
    frames = run(board(faults=[Fault(3, "silent", 1.0, 0.5)]), 2.0)
    assert not window(frames, 1.0, 1.5)
    assert len(data_times(window(frames, 1.5, 2.0))) >= 49
    data = decoded(frames, codec.DataFrame)
    before = [f.counter for t, f in data if t < 1.0][-1]
    after = [f.counter for t, f in data if t >= 1.5][0]
    assert codec.counter_delta(before, after) != 1  # the firmware kept counting


def test_fault_silent_also_drops_acks():
    b = board(faults=[Fault(3, "silent", 1.0, None)])
    frames = run(b, 1.5, commands={1200: [cmd(3, "set_rate", 50, 1)]})
    assert not window(frames, 1.0, 2.0)
    assert b.rate_hz == 50  # obeyed, just not heard


def test_fault_freeze_counter():
    frames = run(board(faults=[Fault(3, "freeze-counter", 1.0, 0.5)]), 2.0)
    data = decoded(frames, codec.DataFrame)
    frozen = {f.counter for t, f in data if 1.0 <= t < 1.5}
    assert len(frozen) == 1
    last_before = [f.counter for t, f in data if t < 1.0][-1]
    assert frozen == {last_before}
    after = [f.counter for t, f in data if t >= 1.5]
    assert all(codec.counter_delta(a, b) == 1 for a, b in zip(after, after[1:], strict=False))


def test_fault_bad_crc():
    frames = run(board(faults=[Fault(3, "bad-crc", 1.0, 0.5)]), 2.0)
    reasons = []
    for t, m in frames:
        try:
            codec.decode_message(m)
            reasons.append((t, "ok"))
        except codec.DecodeError as e:
            reasons.append((t, e.reason))
    bad = [t for t, r in reasons if r == "crc"]
    assert len(bad) >= 49 and all(1.0 <= t < 1.5 for t in bad)
    assert all(len(m.data) == 8 for _, m in frames)


def test_fault_bad_dlc():
    frames = run(board(faults=[Fault(3, "bad-dlc", 1.0, 0.5)]), 2.0)
    short = [t for t, m in frames if len(m.data) != 8]
    assert len(short) >= 49 and all(1.0 <= t < 1.5 for t in short)
    assert all(m.dlc == 7 for _, m in frames if len(m.data) == 7)
    assert all(m.arbitration_id == codec.DATA_BASE + 3 for _, m in frames if len(m.data) == 7)


def test_fault_babble():
    frames = run(board(faults=[Fault(3, "babble", 1.0, 0.5)]), 2.0)
    rate = len(data_times(window(frames, 1.0, 1.5))) / 0.5
    assert BABBLE_HZ <= rate <= BABBLE_HZ + 150
    assert len(data_times(window(frames, 1.5, 2.0))) <= 51
    # same bytes again: a stuck transmit loop
    burst = [bytes(m.data) for t, m in window(frames, 1.2, 1.201)]
    assert len(set(burst)) == 1


def test_fault_sensor_error():
    b = board(faults=[Fault(3, "sensor-error", 1.0, 0.5, flag="ind_watchdog")])
    frames = run(b, 2.0)
    data = decoded(frames, codec.DataFrame)
    flagged = [(t, f) for t, f in data if f.flags]
    assert flagged and all(1.0 <= t < 1.5 for t, _ in flagged)
    assert all(codec.flag_names(f.flags) == ["ind_watchdog"] for _, f in flagged)
    hb = decoded(frames, codec.StatusFrame)
    assert (1.0, "fault") in [(t, s.state) for t, s in hb]
    assert (1.5, "operational") in [(t, s.state) for t, s in hb]
    assert hb[-1][1].error_count == len(flagged)


def test_fault_sensor_error_default_flag_from_cli():
    f = parse_fault_spec("3:sensor-error:1.0")
    frames = run(board(faults=[f]), 1.3)
    flags = {d.flags for t, d in decoded(frames, codec.DataFrame) if t >= 1.0}
    assert flags == {codec.FLAG_BITS["cap_watchdog"]}


def test_fault_reboot():
    b = board(faults=[Fault(3, "reboot", 1.0, 99.0)])
    frames = run(b, 2.5, commands={800: [cmd(3, "set_rate", 50, 1)],
                                   1200: [cmd(3, "set_rate", 20, 2)]})
    assert not window(frames, 1.0, 1.0 + REBOOT_SILENT_S)
    hb = decoded(frames, codec.StatusFrame)
    t_boot = 1.0 + REBOOT_SILENT_S
    boot = [(t, s) for t, s in hb if s.state == "boot"]
    assert [t for t, _ in boot] == pytest.approx([0.0, t_boot])
    assert boot[1][1].counter == 0 and boot[1][1].error_count == 0
    assert boot[1][1].rate_hz == 100  # settings back to their defaults
    op = [t for t, s in hb if s.state == "operational" and t > t_boot]
    assert op[0] == pytest.approx(t_boot + BOOT_S)
    data = decoded(frames, codec.DataFrame)
    after = [f.counter for t, f in data if t > t_boot]
    assert after[0] == 0
    assert all(t >= t_boot + BOOT_S for t, _ in data if t > 1.0)
    acks = [(a.token, a.result) for _, a in decoded(frames, codec.AckFrame)]
    assert acks == [(1, "ok")]  # the command during the reset went unheard
    assert b.boots == 2 and b.rate_hz == 100


def test_faults_on_one_board_leave_the_others_alone():
    fw = Firmware(CFG, seed=1, faults=[Fault(5, "silent", 0.0, None), Fault(6, "bad-crc", 0.0)])
    frames = run(fw, 1.0)
    assert not [m for _, m in frames if m.arbitration_id & 0xF == 5]
    bad6 = 0
    for _, m in frames:
        if m.arbitration_id & 0xF not in (5, 6):
            codec.decode_message(m)
        elif m.arbitration_id == codec.DATA_BASE + 6:
            with pytest.raises(codec.DecodeError, match="crc"):
                codec.decode_message(m)
            bad6 += 1
    assert bad6 >= 89


@settings(max_examples=25, deadline=None)
@given(st.sampled_from(["silent", "freeze-counter", "bad-crc", "bad-dlc", "babble",
                        "sensor-error", "reboot"]),
       st.floats(0.0, 1.0), st.one_of(st.none(), st.floats(0.01, 1.0)), st.integers(0, 99))
def test_any_fault_ends_and_the_board_recovers(kind, at, dur, seed):
    dur = dur if kind != "reboot" else None
    b = board(seed=seed, faults=[Fault(3, kind, at, dur if dur is not None else 0.5)])
    end = at + (REBOOT_SILENT_S + BOOT_S if kind == "reboot" else 0.5 if dur is None else dur)
    frames = run(b, end + 0.6)
    tail = decoded(window(frames, end + 0.05, end + 0.6), codec.DataFrame)
    assert 50 <= len(tail) <= 56
    counters = [f.counter for _, f in tail]
    assert all(codec.counter_delta(a, c) == 1 for a, c in zip(counters, counters[1:],
                                                               strict=False))
    assert all(f.flags == 0 for _, f in tail)


def test_fault_validation():
    with pytest.raises(ValueError, match="kind"):
        Fault(3, "explode", 1.0)
    with pytest.raises(ValueError, match="at_s"):
        Fault(3, "silent", -1.0)
    with pytest.raises(ValueError, match="duration_s"):
        Fault(3, "silent", 1.0, 0.0)
    with pytest.raises(ValueError, match="flag"):
        Fault(3, "sensor-error", 1.0, flag="bogus")
    with pytest.raises(ValueError, match="board 4"):
        board().add_fault(Fault(4, "silent", 1.0))
    assert parse_fault_spec("5:silent:2.0:3.0") == Fault(5, "silent", 2.0, 3.0)
    assert parse_fault_spec("9:reboot:4") == Fault(9, "reboot", 4.0, None)
    for bad in ("5:silent", "x:silent:1", "5:explode:1", "16:silent:1", "5:silent:a",
                "5:silent:1:2:3", "5:silent:1:-2"):
        with pytest.raises(ConfigError) as e:
            parse_fault_spec(bad)
        assert e.value.file == "--fault"
    with pytest.raises(ValueError, match="not simulated"):
        Firmware(CFG, boards=[1, 2], faults=[Fault(3, "silent", 0.0)])
    with pytest.raises(ValueError, match="not in the config"):
        Firmware(CFG, boards=[1, 12])


def test_fault_added_later_is_applied():
    b = board()
    run(b, 0.5)
    b.add_fault(Fault(3, "silent", 0.8, 0.2))
    frames = run(b, 1.2, 0.501)
    assert not window(frames, 0.8, 1.0) and window(frames, 1.0, 1.2)
