"""protocol/: codec round trips, test vectors, CRC, counters, cross-check with cantools."""

from __future__ import annotations

import json
from dataclasses import asdict

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import codec, gen_vectors, units

DB = cantools.database.load_file(str(codec.DBC_PATH))
MSG = {"data": DB.get_message_by_name("PgData"), "status": DB.get_message_by_name("PgStatus"),
       "command": DB.get_message_by_name("PgCommand"), "ack": DB.get_message_by_name("PgAck")}
VECTORS = json.loads((codec.DBC_PATH.parent / "test_vectors.json").read_text())


def crc8_bitwise(data: bytes, data_id: int) -> int:
    """An independent P01 CRC-8 (SAE J1850 polynomial, start 0x00, no final XOR), bit by
    bit, for checking the table version."""
    c = 0x00
    for byte in bytes((data_id & 0xFF, data_id >> 8)) + bytes(data):
        c ^= byte
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
    return c


boards = st.integers(codec.BOARD_MIN, codec.BOARD_MAX)
counters = st.integers(0, 14)


# --- CRC --------------------------------------------------------------------


def test_crc_standard_check_value():
    # the J1850 polynomial with start 0x00 and no final XOR (P01's) is catalogued as
    # CRC-8/GSM-A: check value of "123456789" 0x37; the Data ID supplies the first two
    # bytes (tests/test_e2e_p01.py checks against crccheck and autosar-e2e)
    assert codec.crc8(b"3456789", 0x3231) == 0x37
    assert crc8_bitwise(b"3456789", 0x3231) == 0x37


@given(st.binary(min_size=0, max_size=16), st.integers(0, 0xFFFF))
def test_crc_table_matches_bitwise(data, did):
    assert codec.crc8(data, did) == crc8_bitwise(data, did)


@given(boards, st.integers(0, codec.CAP_RAW_MAX), st.integers(0, codec.IND_RAW_MAX),
       st.integers(0, codec.FLAGS_MASK), counters, st.integers(8, 63), st.integers(1, 8))
def test_crc_detects_every_burst_up_to_8_bits(board, cap, ind, flags, cnt, start, width):
    arb, data = codec.encode_data(board, cap, ind, flags, cnt)
    width = min(width, 64 - start)
    pattern = ((1 << width) - 1) & ~0 | 1 | (1 << (width - 1))  # burst: first, last bit set
    bad = (int.from_bytes(data, "little") ^ (pattern << start)).to_bytes(8, "little")
    with pytest.raises(codec.DecodeError) as e:
        codec.decode(arb, bad)
    assert e.value.reason in ("crc", "bad_value")


def test_data_id_differs_per_kind_and_board():
    ids = [codec.data_id(base + b) for base in (codec.DATA_BASE, codec.STATUS_BASE,
                                                 codec.CMD_BASE, codec.ACK_BASE)
           for b in range(1, 16)]
    assert len(set(ids)) == len(ids)
    assert codec.data_id(codec.DATA_BASE + 7) == 7


@given(boards, st.integers(0, codec.CAP_RAW_MAX), st.integers(0, codec.IND_RAW_MAX), counters)
def test_frame_of_one_board_fails_on_another_id(board, cap, ind, cnt):
    arb, data = codec.encode_data(board, cap, ind, 0, cnt)
    other = codec.DATA_BASE + (board % 15) + 1
    with pytest.raises(codec.DecodeError, match="crc"):
        codec.decode(other, data)


# --- round trips ------------------------------------------------------------


@given(boards, st.integers(0, codec.CAP_RAW_MAX), st.integers(0, codec.IND_RAW_MAX),
       st.integers(0, codec.FLAGS_MASK), counters,
       st.sampled_from(["normal", "cap_only", "ind_only"]))
def test_data_round_trip(board, cap, ind, flags, cnt, mode):
    arb, data = codec.encode_data(board, cap, ind, flags, cnt, mode)
    assert arb == codec.DATA_BASE + board and len(data) == 8
    assert codec.decode(arb, data) == codec.DataFrame(board, cap, ind, flags, cnt, mode)


fw = st.tuples(st.integers(0, 15), st.integers(0, 15), st.integers(0, 255)).map(
    lambda t: f"{t[0]}.{t[1]}.{t[2]}")


@given(boards, st.sampled_from(list(codec.STATE_CODES)), fw,
       st.integers(-128, 127).map(lambda x: x * 0.5), st.integers(0, 255), counters,
       st.sampled_from(list(codec.MODE_CODES)), st.integers(0, 1023))
def test_status_round_trip(board, state, fwv, temp, errs, cnt, mode, rate):
    arb, data = codec.encode_status(board, state, fwv, temp, errs, cnt, mode, rate)
    assert arb == codec.STATUS_BASE + board
    assert codec.decode(arb, data) == codec.StatusFrame(board, state, fwv, temp, errs, cnt,
                                                        mode, rate)


@given(st.floats(-200, 200, allow_nan=False), st.integers(256, 10**6))
def test_status_clamps_temperature_and_saturates_errors(temp, errs):
    arb, data = codec.encode_status(1, "operational", "1.0.0", temp, errs, 0)
    f = codec.decode(arb, data)
    assert f.error_count == 255
    assert codec.TEMPERATURE_MIN_C <= f.temperature_c <= codec.TEMPERATURE_MAX_C
    clamped = min(max(temp, codec.TEMPERATURE_MIN_C), codec.TEMPERATURE_MAX_C)
    assert abs(f.temperature_c - clamped) <= 0.25


@given(boards, st.integers(0, 15), st.integers(0, 2**32 - 1), st.integers(0, 255))
def test_command_round_trip(board, code, value, token):
    arb, data = codec.encode_command(board, code, value, token)
    f = codec.decode(arb, data)
    assert (f.board, f.code, f.value, f.token) == (board, code, value, token)
    assert f.command == codec.COMMANDS.get(code, codec.UNKNOWN_COMMAND)
    assert arb == codec.CMD_BASE + board


@given(boards, st.integers(0, 15), st.sampled_from(list(codec.RESULT_CODES)),
       st.integers(0, 2**20 - 1), st.integers(0, 255), st.integers(0, 2**22 - 1))
def test_ack_round_trip(board, code, result, value, token, value2):
    arb, data = codec.encode_ack(board, code, result, value, token, value2)
    f = codec.decode(arb, data)
    assert (f.board, f.code, f.result, f.value, f.token, f.value2) == (
        board, code, result, value, token, value2)
    assert arb == codec.ACK_BASE + board


@pytest.mark.parametrize("call", [
    lambda: codec.encode_data(0, 1, 1, 0, 0),
    lambda: codec.encode_data(16, 1, 1, 0, 0),
    lambda: codec.encode_data(1, codec.CAP_RAW_MAX + 1, 1, 0, 0),
    lambda: codec.encode_data(1, -1, 1, 0, 0),
    lambda: codec.encode_data(1, 1, codec.IND_RAW_MAX + 1, 0, 0),
    lambda: codec.encode_data(1, 1, 1, 64, 0),
    lambda: codec.encode_data(1, 1, 1, 0, 16),
    lambda: codec.encode_data(1, 1, 1, 0, 0, "standby"),
    lambda: codec.encode_data(1, 1.0, 1, 0, 0),
    lambda: codec.encode_status(1, "dancing", "1.0.0", 20.0, 0, 0),
    lambda: codec.encode_status(1, "boot", "16.0.0", 20.0, 0, 0),
    lambda: codec.encode_status(1, "boot", "1.0", 20.0, 0, 0),
    lambda: codec.encode_status(1, "boot", "1.0.0", float("nan"), 0, 0),
    lambda: codec.encode_status(1, "boot", "1.0.0", 20.0, -1, 0),
    lambda: codec.encode_status(1, "boot", "1.0.0", 20.0, 0, 0, rate_hz=1024),
    lambda: codec.encode_command(1, "reboot", 0, 0),
    lambda: codec.encode_command(1, "set_rate", 2**32, 0),
    lambda: codec.encode_command(1, "set_rate", 100, 256),
    lambda: codec.encode_ack(1, "set_rate", "maybe", 0, 0),
    lambda: codec.encode_ack(1, "rebaseline", "ok", 2**20, 0),
])
def test_encode_rejects_out_of_range_instead_of_wrapping(call):
    with pytest.raises(ValueError):
        call()


def test_flags():
    assert codec.flag_names(0) == []
    assert codec.flag_names(codec.FLAGS_MASK) == list(codec.FLAG_BITS)
    assert codec.flags_from_names(["ind_watchdog", "cap_watchdog"]) == (
        codec.FLAG_BITS["ind_watchdog"] | codec.FLAG_BITS["cap_watchdog"])
    assert codec.CAP_ERROR_FLAGS & codec.IND_ERROR_FLAGS == 0
    assert codec.CAP_ERROR_FLAGS | codec.IND_ERROR_FLAGS == codec.FLAGS_MASK
    with pytest.raises(ValueError, match="unknown sensor flag"):
        codec.flags_from_names(["bogus"])


def test_counter_helpers():
    assert codec.counter_next(14) == 0 and codec.counter_next(3) == 4  # P01: 0..14
    assert codec.counter_delta(14, 0) == 1
    assert codec.counter_delta(4, 4) == 0
    assert codec.counter_delta(13, 1) == 3


# --- decode errors ----------------------------------------------------------


def test_each_reject_reason():
    arb, good = codec.encode_data(3, 1000, 2000, 0, 1)
    cases = {
        "error_frame": dict(is_error_frame=True),
        "remote_frame": dict(is_remote_frame=True),
        "extended_id": dict(is_extended_id=True),
    }
    for reason, kw in cases.items():
        with pytest.raises(codec.DecodeError) as e:
            codec.decode(arb, good, **kw)
        assert e.value.reason == reason
    for bad_id in (0x100, 0x110, 0x000, 0x7FF, 0x580, 0x6FF):
        with pytest.raises(codec.DecodeError) as e:
            codec.decode(bad_id, good)
        assert e.value.reason == "unknown_id"
    for n in range(8):
        with pytest.raises(codec.DecodeError) as e:
            codec.decode(arb, good[:n])
        assert e.value.reason == "dlc"
    with pytest.raises(codec.DecodeError) as e:
        codec.decode(arb, good + b"\0")
    assert e.value.reason == "dlc"
    assert set(codec.REASONS) >= {"unknown_id", "extended_id", "remote_frame", "error_frame",
                                  "dlc", "crc", "bad_value"}


@settings(max_examples=300)
@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_decode_never_raises_anything_but_decode_error(arb, data):
    try:
        f = codec.decode(arb, data)
    except codec.DecodeError as e:
        assert e.reason in codec.REASONS
    else:
        assert codec.frame_kind(arb) is not None and f.board == arb & 0xF


class _Msg:
    def __init__(self, arb, data, ext=False):
        self.arbitration_id, self.data, self.is_extended_id = arb, data, ext
        self.is_remote_frame = self.is_error_frame = False


def test_decode_message_uses_the_message_flags():
    arb, data = codec.encode_data(2, 5, 6, 0, 0)
    assert codec.decode_message(_Msg(arb, bytearray(data))).board == 2
    with pytest.raises(codec.DecodeError, match="extended_id"):
        codec.decode_message(_Msg(arb, data, ext=True))


# --- cross-check with cantools (the DBC is the reference) ---------------------


def _cantools_fields(kind: str, data: bytes) -> dict:
    return MSG[kind].decode(data, decode_choices=False, scaling=True)


def _expected_from_cantools(kind: str, board: int, s: dict) -> object:
    if kind == "data":
        flags = sum(codec.FLAG_BITS[n] << 0 for sig, n in codec._FLAG_SIGNALS if s[sig])
        return codec.DataFrame(board, s["CapRaw"], s["IndRaw"], flags, s["Counter"],
                               codec.MODES[s["Mode"]])
    if kind == "status":
        return codec.StatusFrame(board, codec.STATES[s["State"]],
                                 f"{s['FwMajor']}.{s['FwMinor']}.{s['FwPatch']}",
                                 float(s["Temperature"]), s["ErrorCount"], s["Counter"],
                                 codec.MODES[s["Mode"]], s["RateHz"])
    if kind == "command":
        return codec.CommandFrame(board, codec.COMMANDS.get(s["Command"], codec.UNKNOWN_COMMAND),
                                  s["Value"], s["Token"], s["Command"])
    return codec.AckFrame(board, codec.COMMANDS.get(s["Command"], codec.UNKNOWN_COMMAND),
                          codec.RESULTS[s["Result"]], s["Value"], s["Token"], s["Value2"],
                          s["Command"])


@settings(max_examples=400)
@given(st.sampled_from(["data", "status", "command", "ack"]), boards,
       st.binary(min_size=8, max_size=8))
def test_fast_decode_matches_cantools_on_random_frames(kind, board, body):
    base = {"data": codec.DATA_BASE, "status": codec.STATUS_BASE, "command": codec.CMD_BASE,
            "ack": codec.ACK_BASE}[kind]
    arb = base + board
    data = bytes((codec.crc8(body[1:], codec.data_id(arb)),)) + body[1:]
    s = _cantools_fields(kind, data)
    assert s["Crc"] == data[0]
    try:
        got = codec.decode(arb, data)
    except codec.DecodeError as e:
        assert e.reason == "bad_value"
        assert (kind == "data" and codec.MODES[s["Mode"]] == "standby") or (
            kind == "status" and s["State"] not in codec.STATES)
        return
    assert got == _expected_from_cantools(kind, board, s)


@settings(max_examples=600)
@given(st.integers(codec.DATA_BASE - 2, codec.DATA_BASE + 17), st.binary(min_size=0, max_size=9),
       st.booleans(), st.integers(0, 3))
def test_decode_data_matches_cantools_on_random_frames(arb, raw, seal, mode):
    """codec.decode_data (the gateway's data-frame path) against cantools' reading of the
    DBC and an independent bitwise CRC: same fields when valid, None otherwise."""
    data = bytearray(raw)
    if len(data) == 8:
        f = codec.LAYOUT["data"]["Mode"]
        v = int.from_bytes(data, "little")
        data = bytearray(((v & ~(f.mask << f.start)) | (mode << f.start)).to_bytes(8, "little"))
        if seal:
            data[0] = crc8_bitwise(bytes(data[1:]), (arb - codec.DATA_BASE) & 0xFFFF)
    data = bytes(data)
    got = codec.decode_data(arb, data)
    board = arb - codec.DATA_BASE
    if not (codec.BOARD_MIN <= board <= codec.BOARD_MAX and len(data) == 8
            and crc8_bitwise(data[1:], board & 0xFFFF) == data[0]):
        assert got is None
        return
    s = _cantools_fields("data", data)
    if s["Mode"] == 3:  # standby sends no data: not a data frame a receiver may use
        assert got is None
        return
    flags = sum(codec.FLAG_BITS[n] for sig, n in codec._FLAG_SIGNALS if s[sig])
    assert got == (board, s["CapRaw"], s["IndRaw"], flags, s["Counter"])
    # and codec.decode builds its DataFrame from the same function
    assert codec.decode(arb, data) == codec.DataFrame(*got, codec.MODES[s["Mode"]])


@given(boards, st.integers(0, codec.CAP_RAW_MAX), st.integers(0, codec.IND_RAW_MAX),
       st.integers(0, codec.FLAGS_MASK), counters, st.integers(0, 2))
def test_fast_encode_matches_cantools_encode(board, cap, ind, flags, cnt, mode):
    arb, data = codec.encode_data(board, cap, ind, flags, cnt, mode)
    sig = {"Crc": data[0], "Counter": cnt, "Mode": mode, "CapRaw": cap, "IndRaw": ind}
    sig.update({s: int(bool(flags & codec.FLAG_BITS[n])) for s, n in codec._FLAG_SIGNALS})
    assert MSG["data"].encode(sig, strict=True) == data


def test_layout_comes_from_the_dbc():
    for kind, m in MSG.items():
        for s in m.signals:
            f = codec.LAYOUT[kind][s.name]
            assert (f.start, f.length, f.signed) == (s.start, s.length, s.is_signed)
    assert codec.CAP_RAW_MAX == 2**20 - 1 and codec.IND_RAW_MAX == 2**22 - 1


def test_bad_dbc_is_refused(tmp_path):
    good = codec.DBC_PATH.read_text()
    p = tmp_path / "bad.dbc"
    p.write_text(good.replace("SG_ CapWatchdog : 12|1", "SG_ CapWatchdog : 62|1"))
    with pytest.raises(RuntimeError, match="contiguous"):
        codec._load_layouts(p)
    p.write_text(good.replace(" SG_ Crc : 0|8", " SG_ Chk : 0|8", 1))
    with pytest.raises(RuntimeError, match="CRC must be byte 0"):
        codec._load_layouts(p)


# --- test vectors -----------------------------------------------------------


def test_vectors_file_is_up_to_date():
    assert gen_vectors.main(["--check"]) == 0


def test_vectors_cover_every_kind_and_reason():
    vs = VECTORS["vectors"]
    assert {v["kind"] for v in vs if v["valid"]} == {"data", "status", "command", "ack"}
    assert {v["reason"] for v in vs if not v["valid"]} == set(codec.REASONS)


@pytest.mark.parametrize("v", VECTORS["vectors"], ids=lambda v: v["name"])
def test_vector(v):
    data = bytes.fromhex(v["data"])
    kw = dict(is_extended_id=v["is_extended_id"], is_remote_frame=v["is_remote_frame"],
              is_error_frame=v["is_error_frame"])
    if not v["valid"]:
        with pytest.raises(codec.DecodeError) as e:
            codec.decode(v["arbitration_id"], data, **kw)
        assert e.value.reason == v["reason"]
        return
    f = codec.decode(v["arbitration_id"], data, **kw)
    assert asdict(f) == v["fields"]
    # independent of the codec: the bitwise CRC and cantools' reading of the DBC agree
    assert crc8_bitwise(data[1:], codec.data_id(v["arbitration_id"])) == data[0]
    board = v["arbitration_id"] & 0xF
    assert _expected_from_cantools(v["kind"], board, _cantools_fields(v["kind"], data)) == f


def test_vector_crc_checks():
    for c in VECTORS["crc"]["checks"]:
        assert crc8_bitwise(bytes.fromhex(c["data"]), c["data_id"]) == c["crc"]


# --- units ------------------------------------------------------------------


@given(st.integers(400_000, 700_000))
def test_cap_raw_round_trip(raw):
    assert units.cap_ff_to_raw(units.cap_raw_to_ff(raw)) == raw


@given(st.integers(1_400_000, 2_600_000))
def test_ind_raw_round_trip(raw):
    assert units.ind_uh_to_raw(units.ind_raw_to_uh(raw)) == raw


@given(st.floats(0, 20_000), st.floats(0.5, 100))
def test_more_capacitance_gives_a_smaller_word(c, dc):
    assert units.cap_ff_to_raw(c + dc) <= units.cap_ff_to_raw(c)
    assert units.cap_ff_to_raw(c + 10 * units.cap_lsb_ff(c)) < units.cap_ff_to_raw(c)


def test_resolution_is_finer_than_the_noise():
    # the kept bits: one count is well below the RMS noise, so quantisation adds < 5 %
    lsb_c = units.cap_lsb_ff()
    assert 0.05 < lsb_c < units.CAP_NOISE_FF / 2
    assert (lsb_c**2 / 12) / units.CAP_NOISE_FF**2 < 0.05
    lsb_l = units.ind_lsb_ppm()
    assert 0.2 < lsb_l <= 1.5 * units.IND_NOISE_PPM
    assert (lsb_l**2 / 12) / units.IND_NOISE_PPM**2 < 0.1


def test_front_end_stays_inside_the_kept_bits():
    # f < f_ref/4 over the whole working range: nothing near up to metal at contact
    assert units.cap_ff_to_freq(0.0) < units.F_REF_HZ / 4
    assert units.ind_uh_to_freq(units.IND_L_H * 1e6 * 0.5) < units.F_REF_HZ / 4
    assert 0 < units.cap_ff_to_raw(units.CAP_PARASITIC_FF + 5000) < codec.CAP_RAW_MAX
    assert units.cap_ff_to_raw(0.0) < codec.CAP_RAW_MAX
    assert units.ind_uh_to_raw(units.IND_L_H * 1e6 * 0.5) < codec.IND_RAW_MAX
    assert units.NOMINAL_IND_RAW > codec.IND_RAW_MAX // 3


def test_ind_shift_ppm_sign():
    base = units.NOMINAL_IND_RAW
    lower_l = units.ind_uh_to_raw(units.IND_L_H * 1e6 * (1 - 1e-3))
    assert lower_l > base  # lower L, higher frequency, bigger word
    assert units.ind_shift_ppm(lower_l, base) == pytest.approx(-1000, abs=2)
    assert units.ind_shift_ppm(base, base) == 0.0
    with pytest.raises(ValueError):
        units.ind_raw_to_uh(0)
    with pytest.raises(ValueError):
        units.cap_raw_to_ff(0)


# --- identifiers ------------------------------------------------------------

# CiA 301 (CANopen application layer), the predefined connection set and the restricted
# CAN-IDs, for node ids 1..127
CANOPEN_PREDEFINED = [(0x000, 0x000, "NMT"), (0x080, 0x080, "SYNC"), (0x081, 0x0FF, "EMCY"),
                      (0x100, 0x100, "TIME"), (0x181, 0x57F, "PDO"), (0x581, 0x5FF, "SDO tx"),
                      (0x601, 0x67F, "SDO rx"), (0x701, 0x77F, "heartbeat")]
CANOPEN_RESTRICTED = [(0x001, 0x07F), (0x101, 0x180), (0x581, 0x5FF), (0x601, 0x67F),
                      (0x6E0, 0x6FF), (0x701, 0x77F), (0x780, 0x7FF)]


def test_ids_are_outside_canopens_predefined_connection_set():
    for aid in sorted(codec.KNOWN_IDS):
        for lo, hi, what in CANOPEN_PREDEFINED:
            assert not lo <= aid <= hi, f"{aid:#x} is CANopen's {what}"
        for lo, hi in CANOPEN_RESTRICTED:
            assert not lo <= aid <= hi, f"{aid:#x} is a CANopen restricted id"
    # data frames win arbitration over the other kinds
    assert max(codec.DATA_BASE + b for b in range(1, 16)) < min(
        base + 1 for base in (codec.STATUS_BASE, codec.CMD_BASE, codec.ACK_BASE))
    assert {m.frame_id for m in DB.messages} == {codec.DATA_BASE, codec.STATUS_BASE,
                                                 codec.CMD_BASE, codec.ACK_BASE}
