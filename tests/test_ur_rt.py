"""UR realtime packets and URScript lines: layouts, round trips, bad input (pure)."""

from __future__ import annotations

import math
import re
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_iface import ur_rt, ur_script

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
    with pytest.raises(ValueError, match=r"unknown UR realtime version '5\.9'.*1\.8"):
        ur_rt.layout("5.9")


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
    cmd = ur_script.parse_line(line)
    assert cmd.kind == "speedj" and cmd.t == pytest.approx(t, abs=5e-7)


def test_stopj_line() -> None:
    assert ur_script.stopj(8) == "stopj(8.000000)\n"
    assert ur_script.parse_line("stopj(2.5)").a == 2.5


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
    if math.isfinite(x) and x > 0:
        assert ur_script.parse_line(ur_script.stopj(x)).kind == "stopj"
    else:
        with pytest.raises(ValueError):
            ur_script.stopj(x)


def test_parse_line_tolerates_other_text() -> None:
    assert ur_script.parse_line("textmsg(\"hi\")").kind == "unknown"
    assert ur_script.parse_line("speedj([1,2,3],1)").kind == "unknown"
    c = ur_script.parse_line("speedj([1, 2, 3, 4, 5, 6], 1.2)")  # CB3 3.1 style: no t
    assert c.kind == "speedj" and c.t is None and c.qd == (1, 2, 3, 4, 5, 6)
