"""Universal Robots realtime-interface packets (port 30003): layouts, parse, build (pure).

A realtime packet is a big-endian int32 total length (the 4 length bytes included) followed
by big-endian doubles.  The field list depends on the controller's software version; the
packet's length tells the versions apart:

=========  ======  ===================================================================
layout     bytes   controllers
=========  ======  ===================================================================
1.6        756     CB2 1.6
1.7        764     CB2 1.7
1.8        812     CB2 1.8 (the paper's UR10)
3.0        1044    CB3 3.0 and 3.1
3.2        1060    CB3 3.2 to 3.4
3.5        1108    CB3 3.5 to 3.9, e-Series 5.0 to 5.3: 3.2 + elbow position, velocity
3.10       1116    CB3 3.10+, e-Series 5.4+: 3.5 + safety status
3.10+      longer  a later layout (e-Series 5.9+ ?): its 3.10 prefix (``strict=False``)
=========  ======  ===================================================================

Every layout from 3.2 on begins with the 3.2 layout (UR appends fields), so a packet
longer than the ones tabled here is read by its known prefix, the rest counted as
``extra_bytes``, in the backend; ``strict=True`` (the tests) refuses it.  A stream parser
takes such a length only when the next packet has the same header.

The layouts follow UR's "Remote control via TCP/IP" client-interface tables (their byte
offsets; ur_modern_driver's rt_state parser agrees up to ``safety_mode``).  Every field is
sent as a double, including ``digital_input_bits`` and the mode fields, so the packet is
``>i`` + ``n`` x ``>d``.  The one table below (``LAYOUTS``) drives :func:`parse` and
:func:`build`.

:class:`RTStreamParser` reassembles packets from arbitrary TCP chunks and resynchronises
after garbage: it never raises on bad input, it counts and drops.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

# ---------------------------------------------------------------------------
# The layout table (defined once)

_HEAD = (
    ("time", 1),
    ("q_target", 6),
    ("qd_target", 6),
    ("qdd_target", 6),
    ("i_target", 6),
    ("m_target", 6),
    ("q_actual", 6),
    ("qd_actual", 6),
    ("i_actual", 6),
)
_CB2_BODY = (
    ("tool_accelerometer_values", 3),
    ("unused", 15),
    ("tcp_force", 6),
    ("tool_vector_actual", 6),
    ("tcp_speed_actual", 6),
    ("digital_input_bits", 1),
    ("motor_temperatures", 6),
    ("controller_timer", 1),
    ("test_value", 1),
)
_CB3_BODY = (
    ("i_control", 6),
    ("tool_vector_actual", 6),
    ("tcp_speed_actual", 6),
    ("tcp_force", 6),
    ("tool_vector_target", 6),
    ("tcp_speed_target", 6),
    ("digital_input_bits", 1),
    ("motor_temperatures", 6),
    ("controller_timer", 1),
    ("test_value", 1),
    ("robot_mode", 1),
    ("joint_modes", 6),
    ("safety_mode", 1),
    ("reserved_1", 6),
    ("tool_accelerometer_values", 3),
    ("reserved_2", 6),
    ("speed_scaling", 1),
    ("linear_momentum_norm", 1),
    ("software_only_1", 1),
    ("software_only_2", 1),
    ("v_main", 1),
    ("v_robot", 1),
    ("i_robot", 1),
    ("v_actual", 6),
)

_FIELDS: dict[str, tuple[tuple[str, int], ...]] = {
    "1.6": _HEAD + _CB2_BODY,
    "1.7": _HEAD + _CB2_BODY + (("robot_mode", 1),),
    "1.8": _HEAD + _CB2_BODY + (("robot_mode", 1), ("joint_modes", 6)),
    "3.0": _HEAD + _CB3_BODY,
    "3.2": _HEAD + _CB3_BODY + (("digital_outputs", 1), ("program_state", 1)),
}
_FIELDS["3.5"] = _FIELDS["3.2"] + (("elbow_position", 3), ("elbow_velocity", 3))
_FIELDS["3.10"] = _FIELDS["3.5"] + (("safety_status", 1),)

# Fields the backend needs: a packet whose values here are not finite is malformed.
REQUIRED_FINITE = ("time", "q_actual", "qd_actual")


@dataclass(frozen=True)
class Layout:
    """One version's packet layout: ordered (name, count) fields, all doubles."""

    version: str
    fields: tuple[tuple[str, int], ...]
    n_doubles: int = field(init=False)
    length: int = field(init=False)
    offsets: Mapping[str, int] = field(init=False)  # index of the first double
    struct: struct.Struct = field(init=False, repr=False, compare=False)
    prefix: bool = False  # a longer layout than tabled, read by its known fields

    def __post_init__(self) -> None:
        offs: dict[str, int] = {}
        i = 0
        for name, count in self.fields:
            if name in offs:
                raise ValueError(f"layout {self.version}: duplicate field {name}")
            offs[name] = i
            i += count
        object.__setattr__(self, "n_doubles", i)
        object.__setattr__(self, "length", 4 + 8 * i)
        object.__setattr__(self, "offsets", MappingProxyType(offs))
        object.__setattr__(self, "struct", struct.Struct(f">i{i}d"))

    def count(self, name: str) -> int:
        return dict(self.fields)[name]


LAYOUTS: Mapping[str, Layout] = MappingProxyType(
    {v: Layout(v, f) for v, f in _FIELDS.items()})
BY_LENGTH: Mapping[int, Layout] = MappingProxyType({lo.length: lo for lo in LAYOUTS.values()})
# Versions the backend reads; 1.6 has no robot mode (never streams), 1.7 no joint modes.
SUPPORTED_VERSIONS = ("1.8", "3.0", "3.2", "3.5", "3.10")
# Software versions -> the layout they send (the table above).
VERSION_ALIASES = MappingProxyType({
    "3.1": "3.0", "3.3": "3.2", "3.4": "3.2",
    **{f"3.{m}": "3.5" for m in range(6, 10)},
    **{f"3.{m}": "3.10" for m in range(11, 16)},
    **{f"5.{m}": "3.5" for m in range(0, 4)},
    **{f"5.{m}": "3.10" for m in range(4, 9)},
})
LONGEST = LAYOUTS["3.10"]  # the prefix of longer, untabled layouts
MAX_PACKET = 4096  # bytes: a longer "packet" is garbage, not a future layout
_PREFIX_CACHE: dict[int, Layout] = {}


def prefix_layout(n: int) -> Layout | None:
    """The layout of an untabled packet length ``n``: the 3.10 fields and an opaque tail,
    if ``n`` can be one (longer than 3.10, whole doubles, at most :data:`MAX_PACKET`)."""
    if n in BY_LENGTH or not LONGEST.length < n <= MAX_PACKET or (n - 4) % 8:
        return None
    lo = _PREFIX_CACHE.get(n)
    if lo is None:
        lo = Layout(f"{LONGEST.version}+", LONGEST.fields
                    + (("extra", (n - LONGEST.length) // 8),), prefix=True)
        _PREFIX_CACHE[n] = lo
    return lo


def layout(version: str) -> Layout:
    """The layout of a software version (``"1.8"``, ``"3.1"`` ...), else ``ValueError``."""
    v = VERSION_ALIASES.get(version, version)
    try:
        return LAYOUTS[v]
    except KeyError:
        known = sorted({*LAYOUTS, *VERSION_ALIASES})
        raise ValueError(f"unknown UR realtime version {version!r}: expected one of "
                         f"{known}") from None


# ---------------------------------------------------------------------------
# Parse and build


class PacketError(ValueError):
    """A realtime packet is malformed (unknown length, truncated, non-finite fields)."""


@dataclass(frozen=True)
class RTPacket:
    """A parsed realtime packet: ``values[name]`` is a float (count 1) or a tuple."""

    layout: Layout
    values: Mapping[str, float | tuple[float, ...]]

    @property
    def version(self) -> str:
        return self.layout.version

    @property
    def extra_bytes(self) -> int:
        """Bytes past the known fields (a layout longer than tabled)."""
        return 8 * self.layout.count("extra") if self.layout.prefix else 0

    @property
    def time(self) -> float:
        return float(self.values["time"])  # type: ignore[arg-type]

    @property
    def q_actual(self) -> tuple[float, ...]:
        return self.values["q_actual"]  # type: ignore[return-value]

    @property
    def qd_actual(self) -> tuple[float, ...]:
        return self.values["qd_actual"]  # type: ignore[return-value]

    def get(self, name: str, default: object = None) -> object:
        return self.values.get(name, default)


def parse(data: bytes | bytearray | memoryview, expected: Layout | None = None,
          strict: bool = True) -> RTPacket:
    """Parse one whole packet; the layout is chosen by its length header.

    Raises :class:`PacketError` if the length is unknown (with ``strict=False``: unless it
    can be a longer layout, :func:`prefix_layout`), differs from ``expected``, does not
    match ``len(data)``, or if a field the backend relies on is not finite.
    """
    mv = memoryview(data)
    if len(mv) < 4:
        raise PacketError(f"packet of {len(mv)} bytes: shorter than its length header")
    (n,) = struct.unpack_from(">i", mv, 0)
    lo = BY_LENGTH.get(n)
    if lo is None and not strict:
        lo = prefix_layout(n)
    if lo is None:
        raise PacketError(f"unknown packet length {n}: expected one of {sorted(BY_LENGTH)}"
                          + ("" if strict else f" or a longer one (<= {MAX_PACKET})"))
    if expected is not None and lo is not expected:
        raise PacketError(f"packet length {n} (version {lo.version}), expected "
                          f"{expected.length} (version {expected.version})")
    if len(mv) != n:
        raise PacketError(f"packet header says {n} bytes, got {len(mv)}")
    doubles = lo.struct.unpack(mv)[1:]
    values: dict[str, float | tuple[float, ...]] = {}
    for name, count in lo.fields:
        i = lo.offsets[name]
        values[name] = doubles[i] if count == 1 else tuple(doubles[i:i + count])
    for name in REQUIRED_FINITE:
        v = values[name]
        if not all(math.isfinite(x) for x in (v if isinstance(v, tuple) else (v,))):
            raise PacketError(f"field {name} is not finite: {v!r}")
    return RTPacket(lo, MappingProxyType(values))


def build(version: str | Layout, values: Mapping[str, float | Sequence[float]]) -> bytes:
    """Pack a packet of ``version``; fields not given are 0.0.

    ``ValueError`` for an unknown field name or a wrong number of values.
    """
    lo = version if isinstance(version, Layout) else layout(version)
    flat = [0.0] * lo.n_doubles
    for name, v in values.items():
        if name not in lo.offsets:
            raise ValueError(f"version {lo.version} has no field {name!r}")
        count = lo.count(name)
        seq: Iterable[float]
        if count == 1:
            if isinstance(v, Sequence):
                raise ValueError(f"field {name!r} takes one number, got {v!r}")
            seq = (v,)
        else:
            if not isinstance(v, Sequence) or len(v) != count:
                raise ValueError(f"field {name!r} takes {count} numbers, got {v!r}")
            seq = v
        i = lo.offsets[name]
        for k, x in enumerate(seq):
            flat[i + k] = float(x)
    return lo.struct.pack(lo.length, *flat)


# ---------------------------------------------------------------------------
# Stream reassembly

_HEADERS = {struct.pack(">i", n): lo for n, lo in BY_LENGTH.items()}


@dataclass
class StreamStats:
    packets: int = 0
    bytes_in: int = 0
    bytes_dropped: int = 0  # skipped while resynchronising
    resyncs: int = 0        # times the parser lost the packet boundary
    malformed: int = 0      # packets with a valid length but bad contents
    last_bad_header: int | None = None  # the length field last seen where no packet began
    prefix_packets: int = 0  # packets of an untabled longer layout, read by their prefix

    def as_dict(self) -> dict[str, int | None]:
        return dict(self.__dict__)


class RTStreamParser:
    """Reassemble realtime packets from TCP chunks, resynchronising after garbage.

    ``feed(chunk)`` returns the whole, valid packets completed by the chunk.  Once a
    packet has been accepted the stream's layout is locked (a controller does not change
    version mid-connection); a header of another length then counts as garbage.
    Resynchronisation scans for the next 4-byte header of the locked (or any known)
    length.  The buffer never holds more than one packet plus a header.
    """

    def __init__(self, expected: Layout | None = None, strict: bool = False) -> None:
        self.expected = expected
        self.strict = strict
        self.locked: Layout | None = expected
        self.stats = StreamStats()
        self._buf = bytearray()
        self._in_sync = True

    def reset(self) -> None:
        """Forget partial data (a new connection); keep the stats and an explicit layout."""
        self._buf.clear()
        self.locked = self.expected
        self._in_sync = True

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def _header_ok(self, pos: int) -> Layout | None | bool:
        """The layout whose header starts at ``pos``; None if none; False if it may be an
        untabled longer layout but the next header is not in the buffer yet."""
        head = bytes(self._buf[pos:pos + 4])
        lo = _HEADERS.get(head)
        if lo is None and not self.strict and len(head) == 4:
            lo = prefix_layout(struct.unpack(">i", head)[0])
            if lo is not None and self.locked is not lo:
                # taken only when the packet after it has the same header
                nxt = bytes(self._buf[pos + lo.length:pos + lo.length + 4])
                if len(nxt) < 4:
                    return False
                if nxt != head:
                    return None
        if lo is None or (self.locked is not None and lo is not self.locked):
            return None
        return lo

    def _drop(self, n: int) -> None:
        if n:
            if self._in_sync:
                self.stats.resyncs += 1
                self._in_sync = False
            self.stats.bytes_dropped += n
            del self._buf[:n]

    def _resync(self) -> None:
        """Drop bytes up to the next plausible header (keep a possible partial one)."""
        buf = self._buf
        start = 1
        while start + 4 <= len(buf):
            if self._header_ok(start) is not None:  # a header, or maybe one (False)
                self._drop(start)
                return
            start += 1
        # no header in the buffer: keep the last 3 bytes, they may begin one
        self._drop(max(1, len(buf) - 3))

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[RTPacket]:
        self.stats.bytes_in += len(chunk)
        self._buf += chunk
        out: list[RTPacket] = []
        while len(self._buf) >= 4:
            lo = self._header_ok(0)
            if lo is False:
                break  # wait for the next header
            if lo is None:
                (self.stats.last_bad_header,) = struct.unpack_from(">i", self._buf, 0)
                self._resync()
                continue
            assert isinstance(lo, Layout)
            if len(self._buf) < lo.length:
                break
            try:
                pkt = parse(bytes(self._buf[:lo.length]), self.locked or lo,
                            strict=self.strict)
            except PacketError:
                # A header-looking prefix with non-finite contents: treat as garbage.
                self.stats.malformed += 1
                self._resync()
                continue
            del self._buf[:lo.length]
            self._in_sync = True
            self.locked = lo
            self.stats.packets += 1
            self.stats.prefix_packets += lo.prefix
            out.append(pkt)
        return out
