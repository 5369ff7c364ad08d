"""UR realtime packets and URScript lines: layouts, round trips, bad input (pure)."""

from __future__ import annotations

import math
import re
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_iface import ur_rt, ur_script
from robot_iface.fake_ur import parse_urscript

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
any_float = st.floats(width=64)  # NaN and infinities included


def values_for(lo: ur_rt.Layout) -> st.SearchStrategy[dict]:
    fields = {}
    for name, count in lo.fields:
        fields[name] = finite if count == 1 else st.lists(finite, min_size=count,
                                                          max_size=count)
    return st.fixed_dictionaries(fields)


# -- layouts ----------------------------------------------------------------------------


@pytest.mark.parametrize("version, length", [
    ("1.6", 756), ("1.7", 764), ("1.8", 812), ("3.0", 1044), ("3.1", 1044),
    ("3.2", 1060), ("3.3", 1060)])
def test_layout_lengths_are_the_documented_packet_sizes(version: str, length: int) -> None:
    lo = ur_rt.layout(version)
    assert lo.length == length
    assert lo.struct.size == length
    assert len(ur_rt.build(version, {})) == length


def test_common_prefix_and_version_specific_offsets() -> None:
    # time, then 8 six-vectors, at the same byte offsets in every version
    for lo in ur_rt.LAYOUTS.values():
        assert lo.offsets["time"] == 0
        assert lo.offsets["q_actual"] == 1 + 5 * 6
        assert lo.offsets["qd_actual"] == 1 + 6 * 6
    cb2, cb3 = ur_rt.layout("1.8"), ur_rt.layout("3.2")
    # byte offsets (4-byte header + 8 per double) of fields from the UR tables
    assert 4 + 8 * cb2.offsets["tcp_force"] == 540
    assert 4 + 8 * cb2.offsets["joint_modes"] == 764
    assert 4 + 8 * cb3.offsets["tcp_force"] == 540
    assert 4 + 8 * cb3.offsets["joint_modes"] == 764
    assert 4 + 8 * cb3.offsets["speed_scaling"] == 940
    assert 4 + 8 * cb3.offsets["v_actual"] == 996
    assert 4 + 8 * cb3.offsets["program_state"] == 1052


def test_unknown_version_names_the_known_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown UR realtime version '9\.9'.*1\.8"):
        ur_rt.layout("9.9")


# -- build and parse --------------------------------------------------------------------


@pytest.mark.parametrize("version", sorted(ur_rt.LAYOUTS))
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_pack_parse_round_trip(version: str, data: st.DataObject) -> None:
    lo = ur_rt.layout(version)
    vals = data.draw(values_for(lo))
    raw = ur_rt.build(version, vals)
    assert len(raw) == lo.length
    assert struct.unpack(">i", raw[:4])[0] == lo.length
    pkt = ur_rt.parse(raw)
    assert pkt.version == version
    for name, v in vals.items():
        got = pkt.values[name]
        assert got == (tuple(v) if isinstance(v, list) else v), name
    assert pkt.q_actual == tuple(vals["q_actual"])
    assert pkt.time == vals["time"]


def test_parse_reads_big_endian_doubles_at_the_right_place() -> None:
    lo = ur_rt.layout("1.8")
    doubles = [float(i) for i in range(lo.n_doubles)]
    raw = struct.pack(">i", 812) + struct.pack(f">{lo.n_doubles}d", *doubles)
    pkt = ur_rt.parse(raw)
    assert pkt.time == 0.0
    assert pkt.q_actual == (31.0, 32.0, 33.0, 34.0, 35.0, 36.0)
    assert pkt.qd_actual == (37.0, 38.0, 39.0, 40.0, 41.0, 42.0)
    assert pkt.values["joint_modes"] == tuple(float(i) for i in range(95, 101))


def test_build_rejects_unknown_fields_and_wrong_counts() -> None:
    with pytest.raises(ValueError, match="no field 'speed_scaling'"):
        ur_rt.build("1.8", {"speed_scaling": 1.0})  # CB3 only
    with pytest.raises(ValueError, match="takes 6 numbers"):
        ur_rt.build("1.8", {"q_actual": [1.0, 2.0]})
    with pytest.raises(ValueError, match="takes one number"):
        ur_rt.build("3.2", {"time": [1.0]})


@pytest.mark.parametrize("raw, msg", [
    (b"", "shorter than its length header"),
    (b"\x00\x00", "shorter than its length header"),
    (struct.pack(">i", 800) + bytes(796), "unknown packet length 800"),
    (ur_rt.build("1.8", {})[:-8], "header says 812 bytes, got 804"),
    (ur_rt.build("1.8", {}) + b"\x00", "header says 812 bytes, got 813"),
])
def test_parse_rejects_malformed_packets(raw: bytes, msg: str) -> None:
    with pytest.raises(ur_rt.PacketError, match=msg):
        ur_rt.parse(raw)


@pytest.mark.parametrize("name", ["time", "q_actual", "qd_actual"])
@given(bad=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_parse_rejects_non_finite_state(name: str, bad: float) -> None:
    lo = ur_rt.layout("1.8")
    v = bad if lo.count(name) == 1 else [0.0, 0.0, bad, 0.0, 0.0, 0.0]
    with pytest.raises(ur_rt.PacketError, match=f"{name} is not finite"):
        ur_rt.parse(ur_rt.build(lo, {name: v}))


def test_parse_checks_the_expected_layout() -> None:
    raw = ur_rt.build("3.2", {})
    assert ur_rt.parse(raw, ur_rt.layout("3.2")).version == "3.2"
    with pytest.raises(ur_rt.PacketError, match="expected 812"):
        ur_rt.parse(raw, ur_rt.layout("1.8"))


# -- stream reassembly ------------------------------------------------------------------


def stream(version: str, n: int) -> tuple[bytes, list[float]]:
    times = [0.008 * i for i in range(n)]
    raw = b"".join(ur_rt.build(version, {"time": t, "q_actual": [t] * 6}) for t in times)
    return raw, times


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    cuts = sorted({c % (len(data) + 1) for c in cuts})
    edges = [0, *cuts, len(data)]
    return [data[a:b] for a, b in zip(edges, edges[1:], strict=False)]


@pytest.mark.parametrize("version", ur_rt.SUPPORTED_VERSIONS)
@settings(max_examples=60, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=20_000), max_size=40))
def test_stream_reassembles_arbitrary_chunks(version: str, cuts: list[int]) -> None:
    raw, times = stream(version, 8)
    p = ur_rt.RTStreamParser()
    got = []
    for c in chunked(raw, cuts):
        got += p.feed(c)
    assert [x.time for x in got] == times
    assert p.stats.packets == 8 and p.stats.resyncs == 0 and p.stats.bytes_dropped == 0
    assert p.buffered == 0


def test_stream_byte_by_byte() -> None:
    raw, times = stream("1.8", 3)
    p = ur_rt.RTStreamParser()
    got = []
    for i in range(len(raw)):
        got += p.feed(raw[i:i + 1])
    assert [x.time for x in got] == times


@settings(max_examples=80, deadline=None)
@given(garbage=st.binary(min_size=1, max_size=3000),
       cuts=st.lists(st.integers(min_value=0, max_value=10_000), max_size=20))
def test_stream_resyncs_after_garbage_and_never_raises(garbage: bytes, cuts: list[int]) -> None:
    before, t_before = stream("1.8", 2)
    after = b"".join(ur_rt.build("1.8", {"time": 10.0 + i}) for i in range(3))
    p = ur_rt.RTStreamParser()
    got = []
    for c in chunked(before + garbage + after, cuts):
        got += p.feed(c)
    times = [x.time for x in got]
    # everything before the garbage is intact; the packets after it are found again
    # (garbage may swallow at most the first one, when it ends in a fake header)
    assert times[:2] == t_before
    assert times[-2:] == [11.0, 12.0]
    assert all(math.isfinite(t) for t in times)
    assert p.buffered <= ur_rt.layout("1.8").length + 4


def test_stream_counts_resyncs_and_dropped_bytes() -> None:
    good = ur_rt.build("1.8", {"time": 1.0})
    p = ur_rt.RTStreamParser()
    got = p.feed(good + b"garbage!" + good)
    assert [x.time for x in got] == [1.0, 1.0]
    assert p.stats.resyncs == 1
    assert p.stats.bytes_dropped == 8
    assert p.stats.last_bad_header == struct.unpack(">i", b"garb")[0]


def test_stream_locks_to_the_first_version() -> None:
    p = ur_rt.RTStreamParser()
    got = p.feed(ur_rt.build("1.8", {"time": 1.0}) + ur_rt.build("3.2", {"time": 2.0})
                 + ur_rt.build("1.8", {"time": 3.0}))
    assert [(x.version, x.time) for x in got] == [("1.8", 1.0), ("1.8", 3.0)]
    assert p.stats.last_bad_header == 1060
    p.reset()  # a new connection may be a different controller
    assert [x.version for x in p.feed(ur_rt.build("3.2", {}))] == ["3.2"]


def test_stream_with_expected_version_ignores_other_lengths() -> None:
    p = ur_rt.RTStreamParser(ur_rt.layout("3.0"))
    assert p.feed(ur_rt.build("1.8", {})) == []
    assert [x.version for x in p.feed(ur_rt.build("3.0", {}))] == ["3.0"]


def test_stream_drops_a_packet_with_non_finite_joints_and_recovers() -> None:
    bad = ur_rt.build("1.8", {"time": 1.0, "qd_actual": [math.nan] * 6})
    good = ur_rt.build("1.8", {"time": 2.0})
    p = ur_rt.RTStreamParser()
    got = p.feed(bad + good)
    assert [x.time for x in got] == [2.0]
    assert p.stats.malformed == 1


def test_stream_garbage_without_header_keeps_memory_bounded() -> None:
    p = ur_rt.RTStreamParser()
    for _ in range(100):
        assert p.feed(b"\xff" * 4096) == []
    assert p.buffered <= 3
    assert p.stats.bytes_dropped >= 100 * 4096 - 3


# -- URScript ---------------------------------------------------------------------------

NUM = r"-?\d+\.\d{6}"
SPEEDJ_RE = re.compile(rf"^speedj\(\[({NUM}), ({NUM}), ({NUM}), ({NUM}), ({NUM}), ({NUM})\], "
                       rf"({NUM}), ({NUM})\)\n$")


@given(qd=st.lists(st.floats(min_value=-3.2, max_value=3.2), min_size=6, max_size=6),
       a=st.floats(min_value=0.01, max_value=40.0),
       t=st.floats(min_value=0.008, max_value=0.2))
def test_speedj_line_syntax_and_precision(qd: list[float], a: float, t: float) -> None:
    line = ur_script.speedj(qd, a, t)
    m = SPEEDJ_RE.match(line)
    assert m, line
    vals = [float(x) for x in m.groups()]
    for got, want in zip(vals, [*qd, a, t], strict=True):
        assert abs(got - want) <= 5e-7
    assert "-0.000000" not in line
    cmd = parse_urscript(line)  # the fake controller's grammar (UR's script manual)
    assert cmd.kind == "speedj", cmd.error
    assert cmd.t == pytest.approx(t, abs=5e-7) and cmd.a == pytest.approx(a, abs=5e-7)
    assert cmd.qd == pytest.approx(qd, abs=5e-7)


def test_speedj_and_stopj_lines_as_written_by_hand() -> None:
    # the exact text, written out: 6 decimals, ", " separators, one statement per line
    assert ur_script.speedj([0.1, -0.2, 0, 0, 1e-9, 3.2], 8, 0.04) == (
        "speedj([0.100000, -0.200000, 0.000000, 0.000000, 0.000000, 3.200000], "
        "8.000000, 0.040000)\n")
    assert ur_script.speedj([-1e-9] * 6, 1.5, 0.2) == (
        "speedj([0.000000, 0.000000, 0.000000, 0.000000, 0.000000, 0.000000], "
        "1.500000, 0.200000)\n")
    assert ur_script.stopj(8) == "stopj(8.000000)\n"


# Calls as UR's script manual writes them (its examples for speedj and stopj), and
# variants a controller accepts: the fake's grammar must take them.
@pytest.mark.parametrize("line, kind, qd, a, t", [
    ("speedj([0.2,0.3,0.1,0.05,0,0],0.5,0.5)", "speedj", (0.2, 0.3, 0.1, 0.05, 0, 0), 0.5,
     0.5),
    ("speedj([0.2, 0.3, 0.1, 0.05, 0, 0], 0.5, 0.5)\n", "speedj",
     (0.2, 0.3, 0.1, 0.05, 0, 0), 0.5, 0.5),
    ("speedj([1, 2, 3, 4, 5, 6], 1.2)", "speedj", (1, 2, 3, 4, 5, 6), 1.2, None),  # 3.x
    ("stopj(2)", "stopj", (), 2.0, None),
    ("  stopj( .5 )  ", "stopj", (), 0.5, None),
    ("movej([0,1.57,-1.57,3.14,-1.57,1.57], a=1.4, v=1.05)", "error", (), 0.0, None),
    ("movej([0,1.57,-1.57,3.14,-1.57,1.57],1.4,1.05)", "unknown", (), 0.0, None),
])
def test_fake_grammar_accepts_the_manuals_calls(line: str, kind: str, qd: tuple,
                                                a: float, t: float | None) -> None:
    c = parse_urscript(line)
    assert c.kind == kind, c.error
    if kind in ("speedj", "stopj"):
        assert c.qd == qd and c.a == a and c.t == t


@pytest.mark.parametrize("line, why", [
    ("speedj([0.1, 0, 0, 0, 0, 0] 8.0, 0.04)", "syntax"),       # missing comma
    ("speedj([0.1, 0, 0, 0, 0, 0, 8.0, 0.04)", "syntax"),       # missing bracket
    ("speedj([0.1, 0, 0, 0, 0, 0], 8.0, 0.04))", "syntax"),     # extra parenthesis
    ("speedj([0.1, 0, 0, 0, 0, 0], 8.0, 0.04) stopj(1)", "syntax"),  # two statements
    ("speedj([nan, 0, 0, 0, 0, 0], 8.0, 0.04)", "syntax"),
    ("speedj([inf, 0, 0, 0, 0, 0], 8.0, 0.04)", "syntax"),
    ("speedj([1e-3, 0, 0, 0, 0, 0], 8.0, 0.04)", "syntax"),      # no exponents
    ("speedj([0.1, 0, 0, 0, 0], 8.0, 0.04)", "6 numbers"),
    ("speedj([0.1, 0, 0, 0, 0, 0])", "arguments"),
    ("speedj([0.1, 0, 0, 0, 0, 0], 0.0, 0.04)", "a must be > 0"),
    ("stopj()", "arguments"),
    ("stopj(-1)", "a must be > 0"),
    ("stopj([1])", "numbers"),
    ("stopj(1,)", "syntax"),
    ("", "syntax"),
])
def test_fake_grammar_rejects_malformed_lines(line: str, why: str) -> None:
    c = parse_urscript(line)
    assert c.kind == "error" and why in c.error, c


@pytest.mark.parametrize("qd, a, t, msg", [
    ([0.0] * 5, 1.0, 0.04, "expected 6"),
    ([0.0, math.nan, 0, 0, 0, 0], 1.0, 0.04, r"qd\[1\]: expected a finite"),
    ([0.0, 0, 0, 0, 0, math.inf], 1.0, 0.04, r"qd\[5\]: expected a finite"),
    ([0.0] * 6, 0.0, 0.04, "a: expected a number > 0"),
    ([0.0] * 6, 1.0, -0.1, "t: expected a number > 0"),
    ([0.0] * 6, math.nan, 0.04, "a: expected a finite"),
    (["x", 0, 0, 0, 0, 0], 1.0, 0.04, r"qd\[0\]: expected a number"),
])
def test_speedj_rejects_bad_values(qd: list, a: float, t: float, msg: str) -> None:
    with pytest.raises(ValueError, match=msg):
        ur_script.speedj(qd, a, t)


@given(x=any_float)
def test_stopj_never_formats_a_non_finite_or_non_positive_a(x: float) -> None:
    # the controller must get a positive number: 1e-6 or more is written as such, and
    # anything below 4e-7 (written as 0.000000) must be refused, as must NaN/inf/<= 0
    if math.isfinite(x) and x >= 1e-6:
        assert parse_urscript(ur_script.stopj(x)).kind == "stopj"
    elif not math.isfinite(x) or x < 4e-7:
        with pytest.raises(ValueError):
            ur_script.stopj(x)
    else:  # rounds to 0.000000 or 0.000001: refused or written as a positive number
        try:
            line = ur_script.stopj(x)
        except ValueError:
            return
        assert parse_urscript(line).a > 0


# -- fixed packet samples per controller version ------------------------------------------
#
# CB2 1.8: the 101 doubles of one real 812-byte packet from a CB2 1.8 UR controller at rest,
# as printed (6 significant digits) in a public UR socket example's README, in packet
# order: time; q/qd/qdd/i/m target; q/qd/i actual; tool accelerometer (3); 15 unused;
# TCP force; tool vector; TCP speed; digital inputs; motor temperatures; controller
# timer; test value; robot mode; joint modes.
CB2_18_REAL = (
    [1504.03]
    + [1.0455, -3.01912, 1.7993, -1.92682, 0.516014, -0.0157411]
    + [0.0] * 6 + [0.0] * 6
    + [2.53846e-17, 2.51047, -0.420212, 0.0179899, -0.000153302, 0.0]
    + [3.24469e-16, 32.2933, -5.39032, 0.178921, -0.00152608, 0.0]
    + [1.0455, -3.0191, 1.79928, -1.92684, 0.516016, -0.0157542]
    + [0.0] * 6
    + [-0.141234, 2.34493, -1.05589, 0.0838773, 0.218081, -0.247057]
    + [9.97947, 0.497475, 0.860093]
    + [0.0] * 15
    + [-26.8163, -4.86466, -16.7654, 2.40645, 7.18445, -1.81036]
    + [0.32087, 0.193182, 0.603869, -1.22156, 1.20834, -1.22965]
    + [0.0] * 6
    + [0.0]
    + [30.1, 29.0, 28.5, 31.2, 34.3, 35.2]
    + [0.025572, 8.0, 0.0]
    + [253.0] * 6
)


def test_cb2_1_8_real_packet_sample() -> None:
    assert len(CB2_18_REAL) == 101
    raw = struct.pack(">i101d", 812, *CB2_18_REAL)
    p = ur_rt.parse(raw)
    assert p.version == "1.8"
    assert p.time == 1504.03
    assert p.q_actual == (1.0455, -3.0191, 1.79928, -1.92684, 0.516016, -0.0157542)
    assert p.qd_actual == (0.0,) * 6
    assert p.values["q_target"] == (1.0455, -3.01912, 1.7993, -1.92682, 0.516014, -0.0157411)
    assert p.values["m_target"][1] == 32.2933  # shoulder lift holds the arm's weight
    assert p.values["i_actual"] == (-0.141234, 2.34493, -1.05589, 0.0838773, 0.218081,
                                    -0.247057)
    assert p.values["tool_accelerometer_values"] == (9.97947, 0.497475, 0.860093)  # ~g
    assert p.values["tcp_force"][0] == -26.8163
    assert p.values["tool_vector_actual"] == (0.32087, 0.193182, 0.603869, -1.22156,
                                              1.20834, -1.22965)
    assert p.values["tcp_speed_actual"] == (0.0,) * 6
    assert p.values["motor_temperatures"] == (30.1, 29.0, 28.5, 31.2, 34.3, 35.2)
    assert p.values["controller_timer"] == 0.025572
    assert p.values["test_value"] == 8.0
    assert p.values["robot_mode"] == 0.0  # ROBOT_RUNNING_MODE (CB2)
    assert p.values["joint_modes"] == (253.0,) * 6  # JOINT_RUNNING_MODE


# CB3: byte offsets of UR's published realtime table (header included), written out here
# independently of ur_rt.  ur_modern_driver's robot_state_RT.cpp agrees up to safety_mode
# (812) but then reads tool_accelerometer_values right after it, skipping the two 6-double
# blocks "used by Universal Robots software only" (820, 892) that the table lists.
CB3_TABLE = [
    ("time", 4, 1), ("q_target", 12, 6), ("qd_target", 60, 6), ("qdd_target", 108, 6),
    ("i_target", 156, 6), ("m_target", 204, 6), ("q_actual", 252, 6),
    ("qd_actual", 300, 6), ("i_actual", 348, 6), ("i_control", 396, 6),
    ("tool_vector_actual", 444, 6), ("tcp_speed_actual", 492, 6), ("tcp_force", 540, 6),
    ("tool_vector_target", 588, 6), ("tcp_speed_target", 636, 6),
    ("digital_input_bits", 684, 1), ("motor_temperatures", 692, 6),
    ("controller_timer", 740, 1), ("test_value", 748, 1), ("robot_mode", 756, 1),
    ("joint_modes", 764, 6), ("safety_mode", 812, 1), ("tool_accelerometer_values", 868, 3),
    ("speed_scaling", 940, 1), ("linear_momentum_norm", 948, 1), ("v_main", 972, 1),
    ("v_robot", 980, 1), ("i_robot", 988, 1), ("v_actual", 996, 6),
]
CB3_32_EXTRA = [("digital_outputs", 1044, 1), ("program_state", 1052, 1)]


@pytest.mark.parametrize("version, length, table", [
    ("3.0", 1044, CB3_TABLE), ("3.2", 1060, CB3_TABLE + CB3_32_EXTRA)])
def test_cb3_packet_sample_from_the_published_table(version: str, length: int,
                                                    table: list) -> None:
    # every double holds its own byte offset: a field read from the wrong place shows
    n = (length - 4) // 8
    raw = struct.pack(f">i{n}d", length, *(float(4 + 8 * i) for i in range(n)))
    p = ur_rt.parse(raw)
    assert p.version == version
    for name, offset, count in table:
        want = tuple(float(offset + 8 * k) for k in range(count))
        got = p.values[name]
        assert (got if isinstance(got, tuple) else (got,)) == want, name


# -- CB3 3.5+ and e-Series: longer layouts, read by their documented prefix ---------------

# software version -> packet length, from UR's tables (written out, not from ur_rt)
SOFTWARE_LENGTHS = {"1.8": 812, "3.0": 1044, "3.1": 1044, "3.2": 1060, "3.3": 1060,
                    "3.4": 1060, "3.5": 1108, "3.9": 1108, "3.10": 1116, "3.15": 1116,
                    "5.0": 1108, "5.3": 1108, "5.4": 1116, "5.8": 1116}


@pytest.mark.parametrize("software, length", sorted(SOFTWARE_LENGTHS.items()))
def test_software_versions_map_to_their_packet_length(software: str, length: int) -> None:
    assert ur_rt.layout(software).length == length


def test_longer_layouts_begin_with_the_3_2_layout_and_add_the_documented_fields() -> None:
    base = ur_rt.layout("3.2")
    for v in ("3.5", "3.10"):
        lo = ur_rt.layout(v)
        assert lo.fields[:len(base.fields)] == base.fields
    # byte offsets (header included) of the fields after program_state (1052)
    assert 4 + 8 * ur_rt.layout("3.5").offsets["elbow_position"] == 1060
    assert 4 + 8 * ur_rt.layout("3.5").offsets["elbow_velocity"] == 1084
    assert 4 + 8 * ur_rt.layout("3.10").offsets["safety_status"] == 1108


def untabled(n_extra: int, t: float = 1.0, safety_mode: float = 1.0) -> bytes:
    """A packet of a layout longer than 3.10: 3.10's fields, then n_extra doubles."""
    base = ur_rt.build("3.10", {"time": t, "q_actual": [0.5] * 6, "robot_mode": 7.0,
                                "safety_mode": safety_mode})
    n = len(base) + 8 * n_extra
    return struct.pack(">i", n) + base[4:] + struct.pack(f">{n_extra}d", *[9.0] * n_extra)


def test_untabled_longer_packet_strict_refused_lenient_read_by_prefix() -> None:
    raw = untabled(3)
    assert len(raw) == 1140
    with pytest.raises(ur_rt.PacketError, match="unknown packet length 1140"):
        ur_rt.parse(raw)
    p = ur_rt.parse(raw, strict=False)
    assert p.version == "3.10+" and p.extra_bytes == 24
    assert p.q_actual == (0.5,) * 6 and p.values["robot_mode"] == 7.0
    assert p.values["safety_mode"] == 1.0
    for bad in (struct.pack(">i", 1141) + bytes(1137),   # not whole doubles
                struct.pack(">i", 8196) + bytes(8192)):  # longer than any packet
        with pytest.raises(ur_rt.PacketError):
            ur_rt.parse(bad, strict=False)


def test_stream_takes_an_untabled_length_only_when_the_next_header_repeats_it() -> None:
    a, b, c = untabled(3, 1.0), untabled(3, 1.008), untabled(3, 1.016)
    lenient = ur_rt.RTStreamParser()
    assert lenient.feed(a) == []  # one packet alone could be garbage: wait for the next
    got = lenient.feed(b)  # confirmed, and locked: the second one is whole too
    assert [p.time for p in got] == [1.0, 1.008]
    got = lenient.feed(c)  # locked: no more waiting
    assert [p.time for p in got] == [1.016]
    assert lenient.stats.prefix_packets == 3 and lenient.stats.resyncs == 0
    strict = ur_rt.RTStreamParser(strict=True)
    assert strict.feed(a + b + c) == [] and strict.stats.resyncs >= 1
    # a plausible longer header followed by something else is garbage
    g = ur_rt.RTStreamParser()
    out = g.feed(a + b"\x00" * 1200 + ur_rt.build("3.2", {"time": 5.0}))
    assert [p.version for p in out] == ["3.2"] and g.stats.resyncs == 1


def test_stream_garbage_with_plausible_long_headers_keeps_memory_bounded() -> None:
    p = ur_rt.RTStreamParser()
    junk = struct.pack(">i", 1140) + b"\x01" * 60
    for _ in range(500):
        p.feed(junk)
        assert p.buffered <= ur_rt.MAX_PACKET + 4 + len(junk)
