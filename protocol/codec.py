"""Encode and decode proxgate CAN frames (docs/protocol.md).

The layouts are defined once, in ``proxgate.dbc``; at import this module reads the DBC
with cantools and derives the start bit and length of every signal, then decodes with
``int.from_bytes`` and shifts (a few microseconds a frame; cantools' own decode takes
~30 us and is the reference in the tests, not the hot path).

Every frame is 8 bytes, standard 11-bit id = base + board (1..15), protected with AUTOSAR
E2E Profile 1 (``protocol.e2e``): the P01 CRC-8 (SAE J1850 polynomial, start 0x00, no
final XOR) in byte 0 over the 2-byte Data ID (mode BOTH, low byte first) and bytes 1..7,
and a counter 0..14 in bits 8..11 of data and status frames. Data ID = board id for data
frames, = the CAN id for status, command and ack frames, so that no frame of one kind or
board passes the check as another.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cantools

from protocol import e2e

DBC_PATH = Path(__file__).with_name("proxgate.dbc")

# In 0x680..0x6DF: neither in CANopen's predefined connection set (CiA 301: NMT 0x000,
# SYNC/EMCY 0x080..0x0FF, TIME 0x100, PDOs 0x181..0x57F, SDO 0x581..0x67F, heartbeat
# 0x701..0x77F) nor among its restricted ids (0x001..0x07F, 0x101..0x180, 0x581..0x5FF,
# 0x601..0x67F, 0x6E0..0x6FF, 0x701..0x77F, 0x780..0x7FF). Data first: lowest id, highest
# arbitration priority.
DATA_BASE = 0x680
STATUS_BASE = 0x690
CMD_BASE = 0x6A0
ACK_BASE = 0x6B0
BOARD_MIN, BOARD_MAX = 1, 15
FRAME_LEN = 8
#: docs/protocol.md's version: 2 = AUTOSAR E2E Profile 1 exactly (CRC start 0x00, no final
#: XOR, counter 0..14) and ids outside CANopen's predefined connection set
PROTOCOL_VERSION = 2
COUNTER_MODULO = e2e.COUNTER_MODULO
COUNTER_MAX = e2e.COUNTER_MAX

REASONS = ("unknown_id", "extended_id", "remote_frame", "error_frame", "dlc", "crc",
           "bad_value")


class DecodeError(ValueError):
    """A frame that is not a valid proxgate frame; ``reason`` is one of ``REASONS``."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


# ---------------------------------------------------------------------------
# Layout from the DBC


@dataclass(frozen=True, slots=True)
class Field:
    start: int
    length: int
    signed: bool
    scale: float

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1


def _load_layouts(path: Path = DBC_PATH) -> tuple[dict[str, dict[str, Field]],
                                                   dict[str, dict[str, dict[int, str]]]]:
    db = cantools.database.load_file(str(path))
    by_id = {DATA_BASE: "data", STATUS_BASE: "status", CMD_BASE: "command", ACK_BASE: "ack"}
    layouts: dict[str, dict[str, Field]] = {}
    choices: dict[str, dict[str, dict[int, str]]] = {}
    for m in db.messages:
        kind = by_id.get(m.frame_id)
        if kind is None:
            raise RuntimeError(f"{path}: message {m.name} at unexpected id {m.frame_id:#x}")
        if m.length != FRAME_LEN or m.is_extended_frame:
            raise RuntimeError(f"{path}: message {m.name} must be 8 bytes, standard id")
        fields = {}
        used = 0
        for s in m.signals:
            if s.byte_order != "little_endian" or s.offset != 0:
                raise RuntimeError(f"{path}: {m.name}.{s.name}: little endian, offset 0 only")
            f = Field(s.start, s.length, s.is_signed, float(s.scale))
            bits = f.mask << f.start
            if bits & used or f.start + f.length > 64:
                raise RuntimeError(f"{path}: {m.name}.{s.name} overlaps or overflows")
            used |= bits
            fields[s.name] = f
            if s.choices:
                choices.setdefault(kind, {})[s.name] = {int(k): str(v)
                                                        for k, v in s.choices.items()}
        if fields.get("Crc") != Field(0, 8, False, 1.0):
            raise RuntimeError(f"{path}: {m.name}: the CRC must be byte 0")
        layouts[kind] = fields
    if set(layouts) != set(by_id.values()):
        raise RuntimeError(f"{path}: expected the messages at {sorted(by_id)}")
    _flag_layout(layouts["data"], path)
    return layouts, choices


_FLAG_SIGNALS = (("CapWatchdog", "cap_watchdog"), ("CapAmplitude", "cap_amplitude"),
                 ("IndUnderRange", "ind_under_range"), ("IndOverRange", "ind_over_range"),
                 ("IndWatchdog", "ind_watchdog"), ("IndAmplitude", "ind_amplitude"))


def _flag_layout(d: dict[str, Field], path: Path) -> tuple[int, int, dict[str, int]]:
    start = min(d[s].start for s, _ in _FLAG_SIGNALS)
    bits: dict[str, int] = {}
    for sig, name in _FLAG_SIGNALS:
        f = d[sig]
        if f.length != 1:
            raise RuntimeError(f"{path}: PgData.{sig} must be 1 bit")
        bits[name] = 1 << (f.start - start)
    width = len(_FLAG_SIGNALS)
    if sorted(bits.values()) != [1 << i for i in range(width)]:
        raise RuntimeError(f"{path}: PgData flag bits must be contiguous")
    return start, width, bits


LAYOUT, _CHOICES = _load_layouts()
_FLAGS_START, _FLAGS_WIDTH, FLAG_BITS = _flag_layout(LAYOUT["data"], DBC_PATH)
FLAGS_MASK = (1 << _FLAGS_WIDTH) - 1
# Flags that make the capacitive / inductive word of the same frame invalid.
CAP_ERROR_FLAGS = FLAG_BITS["cap_watchdog"] | FLAG_BITS["cap_amplitude"]
IND_ERROR_FLAGS = FLAGS_MASK & ~CAP_ERROR_FLAGS

MODES: dict[int, str] = dict(_CHOICES["data"]["Mode"])
MODE_CODES = {v: k for k, v in MODES.items()}
STATES: dict[int, str] = dict(_CHOICES["status"]["State"])
STATE_CODES = {v: k for k, v in STATES.items()}
COMMANDS: dict[int, str] = dict(_CHOICES["command"]["Command"])
COMMAND_CODES = {v: k for k, v in COMMANDS.items()}
RESULTS: dict[int, str] = dict(_CHOICES["ack"]["Result"])
RESULT_CODES = {v: k for k, v in RESULTS.items()}
UNKNOWN_COMMAND = "unknown"

CAP_RAW_MAX = LAYOUT["data"]["CapRaw"].mask
IND_RAW_MAX = LAYOUT["data"]["IndRaw"].mask
RATE_MAX_HZ = 1000


def flag_names(flags: int) -> list[str]:
    """Names of the flags set in a data frame's ``flags`` (in bit order)."""
    return [n for n, b in FLAG_BITS.items() if flags & b]


def flags_from_names(names: list[str] | tuple[str, ...]) -> int:
    try:
        return sum({FLAG_BITS[n] for n in names})
    except KeyError as e:
        raise ValueError(f"unknown sensor flag {e.args[0]!r}; known: {list(FLAG_BITS)}") from None


# ---------------------------------------------------------------------------
# CRC-8 with the SAE J1850 polynomial 0x1D as AUTOSAR E2E Profile 1 computes it: start
# value 0x00 and no final XOR (P01 calls the CRC library with start 0xFF and IsFirstCall
# FALSE, which undoes the library's 0xFF, then XORs the result with 0xFF), no reflection


def _crc_table() -> tuple[int, ...]:
    t = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        t.append(c)
    return tuple(t)


CRC_TABLE = _crc_table()
_CRC_INIT = 0x00
_CRC_XOR_OUT = 0x00


def crc8(data: bytes, data_id: int) -> int:
    """The P01 CRC-8 over the Data ID (2 bytes, low first) then ``data``.

    ``data`` is the frame without its CRC byte (bytes 1..7 for proxgate frames).
    """
    t = CRC_TABLE
    c = t[_CRC_INIT ^ (data_id & 0xFF)]
    c = t[c ^ ((data_id >> 8) & 0xFF)]
    for b in data:
        c = t[c ^ b]
    return c ^ _CRC_XOR_OUT


def data_id(arbitration_id: int) -> int:
    """The E2E Data ID of the frame with this CAN id."""
    return arbitration_id - DATA_BASE if DATA_BASE < arbitration_id <= DATA_BASE + BOARD_MAX \
        else arbitration_id


# CRC state after the two Data ID bytes, per CAN id: the hot path then runs 7 lookups.
_CRC_SEED: dict[int, int] = {}
for _b in range(BOARD_MIN, BOARD_MAX + 1):
    for _base in (DATA_BASE, STATUS_BASE, CMD_BASE, ACK_BASE):
        _did = data_id(_base + _b)
        _CRC_SEED[_base + _b] = CRC_TABLE[CRC_TABLE[_CRC_INIT ^ (_did & 0xFF)] ^ (_did >> 8)]


def _crc_frame(arbitration_id: int, d: bytes) -> int:
    t = CRC_TABLE
    c = t[_CRC_SEED[arbitration_id] ^ d[1]]
    c = t[c ^ d[2]]
    c = t[c ^ d[3]]
    c = t[c ^ d[4]]
    c = t[c ^ d[5]]
    c = t[c ^ d[6]]
    c = t[c ^ d[7]]
    return c ^ _CRC_XOR_OUT


# ---------------------------------------------------------------------------
# Frames


@dataclass(frozen=True, slots=True)
class DataFrame:
    board: int
    cap_raw: int
    ind_raw: int
    flags: int
    counter: int
    mode: str = "normal"


@dataclass(frozen=True, slots=True)
class StatusFrame:
    board: int
    state: str
    fw_version: str
    temperature_c: float
    error_count: int
    counter: int
    mode: str = "normal"
    rate_hz: int = 0


@dataclass(frozen=True, slots=True)
class CommandFrame:
    board: int
    command: str  # a name of COMMANDS, or UNKNOWN_COMMAND for a code the DBC does not name
    value: int
    token: int
    code: int = 0  # the command's code on the wire


@dataclass(frozen=True, slots=True)
class AckFrame:
    board: int
    command: str
    result: str
    value: int
    token: int
    value2: int = 0
    code: int = 0


Frame = DataFrame | StatusFrame | CommandFrame | AckFrame


def _fast_constructor(cls: type) -> object:
    """A positional constructor that sets the slots directly.

    A frozen dataclass' ``__init__`` goes through ``object.__setattr__`` by name per field
    (~2 us for a DataFrame here); the decoder builds one object per frame, so it sets
    the slot descriptors instead (same object, same equality and hashing).
    """
    names = [f for f in cls.__dataclass_fields__]
    env = {"_new": object.__new__, "_cls": cls}
    env.update({f"_s_{n}": getattr(cls, n).__set__ for n in names})
    body = "".join(f"    _s_{n}(o, {n})\n" for n in names)
    src = f"def make({', '.join(names)}):\n    o = _new(_cls)\n{body}    return o\n"
    exec(src, env)  # noqa: S102 - built from the dataclass' own field names
    return env["make"]


_mk_data = _fast_constructor(DataFrame)
_mk_status = _fast_constructor(StatusFrame)
_mk_command = _fast_constructor(CommandFrame)
_mk_ack = _fast_constructor(AckFrame)

_KIND_BY_ID: dict[int, tuple[int, int]] = {}
_K_DATA, _K_STATUS, _K_CMD, _K_ACK = range(4)
for _b in range(BOARD_MIN, BOARD_MAX + 1):
    _KIND_BY_ID[DATA_BASE + _b] = (_K_DATA, _b)
    _KIND_BY_ID[STATUS_BASE + _b] = (_K_STATUS, _b)
    _KIND_BY_ID[CMD_BASE + _b] = (_K_CMD, _b)
    _KIND_BY_ID[ACK_BASE + _b] = (_K_ACK, _b)

KNOWN_IDS = frozenset(_KIND_BY_ID)


def frame_kind(arbitration_id: int) -> tuple[str, int] | None:
    """``(kind, board)`` for a proxgate id (kind: data/status/command/ack), else None."""
    k = _KIND_BY_ID.get(arbitration_id)
    if k is None:
        return None
    return ("data", "status", "command", "ack")[k[0]], k[1]


def _sh(kind: str, name: str) -> tuple[int, int]:
    f = LAYOUT[kind][name]
    return f.start, f.mask


_D_CNT = _sh("data", "Counter")
_D_MODE = _sh("data", "Mode")
_D_CAP = _sh("data", "CapRaw")
_D_IND = _sh("data", "IndRaw")
_S_CNT = _sh("status", "Counter")
_S_STATE = _sh("status", "State")
_S_MAJ = _sh("status", "FwMajor")
_S_MIN = _sh("status", "FwMinor")
_S_PAT = _sh("status", "FwPatch")
_S_TEMP = _sh("status", "Temperature")
_S_TEMP_SCALE = LAYOUT["status"]["Temperature"].scale
_S_TEMP_BITS = LAYOUT["status"]["Temperature"].length
_S_ERR = _sh("status", "ErrorCount")
_S_MODE = _sh("status", "Mode")
_S_RATE = _sh("status", "RateHz")
_C_TOK = _sh("command", "Token")
_C_CMD = _sh("command", "Command")
_C_VAL = _sh("command", "Value")
_A_TOK = _sh("ack", "Token")
_A_CMD = _sh("ack", "Command")
_A_RES = _sh("ack", "Result")
_A_VAL = _sh("ack", "Value")
_A_VAL2 = _sh("ack", "Value2")
(_DN_SH, _DN_MASK), (_DM_SH, _DM_MASK) = _D_CNT, _D_MODE
(_DC_SH, _DC_MASK), (_DI_SH, _DI_MASK) = _D_CAP, _D_IND
_DATA_MODES = {k: v for k, v in MODES.items() if v != "standby"}  # standby sends no data

_from_bytes = int.from_bytes


def decode_data(arbitration_id: int,
                data: bytes | bytearray) -> tuple[int, int, int, int, int] | None:
    """``(board, cap_raw, ind_raw, flags, counter)`` of a valid data frame, else ``None``.

    The one fast decode of the 100 Hz data frames: ``decode`` builds its ``DataFrame``
    from it and the gateway calls it directly (tests/test_protocol.py checks it against
    cantools' reading of the DBC on random frames). ``None`` for anything that is not a
    data frame of a board 1..15 with DLC 8, a correct CRC and a mode that sends data;
    ``decode`` then says why. The alive counter's continuity is the receiver's (``E2E``).
    """
    if not _DATA_LO <= arbitration_id <= _DATA_HI or len(data) != 8:
        return None
    t = CRC_TABLE
    c = t[_CRC_SEED[arbitration_id] ^ data[1]]
    c = t[c ^ data[2]]
    c = t[c ^ data[3]]
    c = t[c ^ data[4]]
    c = t[c ^ data[5]]
    c = t[c ^ data[6]]
    if t[c ^ data[7]] ^ _CRC_XOR_OUT != data[0]:
        return None
    v = _from_bytes(data, "little")
    if (v >> _DM_SH) & _DM_MASK not in _DATA_MODES:
        return None
    return (arbitration_id - DATA_BASE, (v >> _DC_SH) & _DC_MASK, (v >> _DI_SH) & _DI_MASK,
            (v >> _FLAGS_START) & FLAGS_MASK, (v >> _DN_SH) & _DN_MASK)


_DATA_LO, _DATA_HI = DATA_BASE + BOARD_MIN, DATA_BASE + BOARD_MAX


def decode(arbitration_id: int, data: bytes | bytearray, *, is_extended_id: bool = False,
           is_remote_frame: bool = False, is_error_frame: bool = False) -> Frame:
    """Decode one frame, checking id, DLC, CRC and field values; raise ``DecodeError``.

    The alive counter's continuity is stateful and left to the receiver.
    """
    if is_error_frame:
        raise DecodeError("error_frame")
    if is_remote_frame:
        raise DecodeError("remote_frame")
    if is_extended_id:
        raise DecodeError("extended_id", f"{arbitration_id:#x}")
    k = _KIND_BY_ID.get(arbitration_id)
    if k is None:
        raise DecodeError("unknown_id", f"{arbitration_id:#x}")
    if k[0] == _K_DATA:
        f = decode_data(arbitration_id, data)
        if f is not None:
            mode = _DATA_MODES[(_from_bytes(data, "little") >> _DM_SH) & _DM_MASK]
            return _mk_data(f[0], f[1], f[2], f[3], f[4], mode)
    if len(data) != 8:
        raise DecodeError("dlc", f"{arbitration_id:#x}: {len(data)} bytes, expected 8")
    t = CRC_TABLE
    c = t[_CRC_SEED[arbitration_id] ^ data[1]]
    c = t[c ^ data[2]]
    c = t[c ^ data[3]]
    c = t[c ^ data[4]]
    c = t[c ^ data[5]]
    c = t[c ^ data[6]]
    if t[c ^ data[7]] ^ _CRC_XOR_OUT != data[0]:
        raise DecodeError("crc", f"{arbitration_id:#x}")
    v = _from_bytes(data, "little")
    kind, board = k
    if kind == _K_DATA:
        # decode_data accepted neither: id, DLC and CRC are fine, so the mode is not
        raise DecodeError("bad_value", f"{arbitration_id:#x}: mode")
    if kind == _K_STATUS:
        state = STATES.get((v >> _S_STATE[0]) & _S_STATE[1])
        if state is None:
            raise DecodeError("bad_value", f"{arbitration_id:#x}: state")
        t = (v >> _S_TEMP[0]) & _S_TEMP[1]
        if t >> (_S_TEMP_BITS - 1):
            t -= 1 << _S_TEMP_BITS
        fw = (f"{(v >> _S_MAJ[0]) & _S_MAJ[1]}.{(v >> _S_MIN[0]) & _S_MIN[1]}."
              f"{(v >> _S_PAT[0]) & _S_PAT[1]}")
        return _mk_status(board, state, fw, t * _S_TEMP_SCALE, (v >> _S_ERR[0]) & _S_ERR[1],
                           (v >> _S_CNT[0]) & _S_CNT[1], MODES[(v >> _S_MODE[0]) & _S_MODE[1]],
                           (v >> _S_RATE[0]) & _S_RATE[1])
    if kind == _K_CMD:
        code = (v >> _C_CMD[0]) & _C_CMD[1]
        return _mk_command(board, COMMANDS.get(code, UNKNOWN_COMMAND),
                            (v >> _C_VAL[0]) & _C_VAL[1], (v >> _C_TOK[0]) & _C_TOK[1], code)
    code = (v >> _A_CMD[0]) & _A_CMD[1]
    return _mk_ack(board, COMMANDS.get(code, UNKNOWN_COMMAND),
                    RESULTS[(v >> _A_RES[0]) & _A_RES[1]], (v >> _A_VAL[0]) & _A_VAL[1],
                    (v >> _A_TOK[0]) & _A_TOK[1], (v >> _A_VAL2[0]) & _A_VAL2[1], code)


def decode_message(msg: object) -> Frame:
    """Decode a ``can.Message`` (any object with python-can's Message attributes)."""
    return decode(msg.arbitration_id, msg.data, is_extended_id=msg.is_extended_id,  # type: ignore[attr-defined]
                  is_remote_frame=msg.is_remote_frame,  # type: ignore[attr-defined]
                  is_error_frame=msg.is_error_frame)  # type: ignore[attr-defined]


# ---------------------------------------------------------------------------
# Encoding (range-checked first: nothing wraps silently)


def _check_int(name: str, x: int, lo: int, hi: int) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or not lo <= x <= hi:
        raise ValueError(f"{name}: expected an integer in [{lo}, {hi}], got {x!r}")
    return x


def _check_board(board: int) -> int:
    return _check_int("board", board, BOARD_MIN, BOARD_MAX)


def _seal(arbitration_id: int, v: int) -> tuple[int, bytes]:
    body = v.to_bytes(8, "little")
    return arbitration_id, bytes((_crc_frame(arbitration_id, body),)) + body[1:]


def _mode_code(mode: str | int) -> int:
    if isinstance(mode, int) and not isinstance(mode, bool):
        if mode not in MODES:
            raise ValueError(f"mode: expected one of {sorted(MODES)}, got {mode!r}")
        return mode
    if mode not in MODE_CODES:
        raise ValueError(f"mode: expected one of {list(MODE_CODES)}, got {mode!r}")
    return MODE_CODES[mode]


_DATA_MODE_CODE = {**{v: k for k, v in _DATA_MODES.items()}, **{k: k for k in _DATA_MODES}}


def encode_data(board: int, cap_raw: int, ind_raw: int, flags: int, counter: int,
                mode: str | int = "normal") -> tuple[int, bytes]:
    m = _DATA_MODE_CODE.get(mode)
    # one combined check on the hot path; the detailed one names the bad argument
    if not (type(board) is int and type(cap_raw) is int and type(ind_raw) is int
            and type(flags) is int and type(counter) is int and m is not None
            and BOARD_MIN <= board <= BOARD_MAX and 0 <= cap_raw <= _DC_MASK
            and 0 <= ind_raw <= _DI_MASK and 0 <= flags <= FLAGS_MASK
            and 0 <= counter <= COUNTER_MAX):
        _check_board(board)
        if isinstance(mode, bool) or _mode_code(mode) not in _DATA_MODES:
            raise ValueError("mode: a board in standby sends no data frames")
        _check_int("counter", counter, 0, COUNTER_MAX)
        _check_int("flags", flags, 0, FLAGS_MASK)
        _check_int("cap_raw", cap_raw, 0, _DC_MASK)
        _check_int("ind_raw", ind_raw, 0, _DI_MASK)
        raise ValueError(f"bad data frame values {board, cap_raw, ind_raw, flags, counter}")
    arb = DATA_BASE + board
    body = ((counter << _DN_SH) | (flags << _FLAGS_START) | (m << _DM_SH)
            | (cap_raw << _DC_SH) | (ind_raw << _DI_SH)).to_bytes(8, "little")
    t = CRC_TABLE
    c = t[_CRC_SEED[arb] ^ body[1]]
    c = t[c ^ body[2]]
    c = t[c ^ body[3]]
    c = t[c ^ body[4]]
    c = t[c ^ body[5]]
    c = t[c ^ body[6]]
    c = t[c ^ body[7]] ^ _CRC_XOR_OUT
    return arb, bytes((c,)) + body[1:]


def parse_fw_version(fw_version: str) -> tuple[int, int, int]:
    parts = fw_version.split(".") if isinstance(fw_version, str) else []
    try:
        maj, mi, pa = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"fw_version: expected 'M.m.p', got {fw_version!r}") from None
    return (_check_int("fw_version major", maj, 0, _S_MAJ[1]),
            _check_int("fw_version minor", mi, 0, _S_MIN[1]),
            _check_int("fw_version patch", pa, 0, _S_PAT[1]))


TEMPERATURE_MIN_C = -(1 << (_S_TEMP_BITS - 1)) * _S_TEMP_SCALE
TEMPERATURE_MAX_C = ((1 << (_S_TEMP_BITS - 1)) - 1) * _S_TEMP_SCALE
ERROR_COUNT_MAX = _S_ERR[1]


def encode_status(board: int, state: str, fw_version: str, temperature_c: float,
                  error_count: int, counter: int, mode: str | int = "normal",
                  rate_hz: int = 0) -> tuple[int, bytes]:
    """Temperature is rounded to 0.5 degC and clamped to the field's range; the error count
    saturates at 255 (a board's counter keeps counting, the frame shows 'at least 255')."""
    _check_board(board)
    if state not in STATE_CODES:
        raise ValueError(f"state: expected one of {list(STATE_CODES)}, got {state!r}")
    maj, mi, pa = parse_fw_version(fw_version)
    if not isinstance(temperature_c, (int, float)) or temperature_c != temperature_c:
        raise ValueError(f"temperature_c: expected a number, got {temperature_c!r}")
    tq = round(min(max(temperature_c, TEMPERATURE_MIN_C), TEMPERATURE_MAX_C) / _S_TEMP_SCALE)
    if isinstance(error_count, bool) or not isinstance(error_count, int) or error_count < 0:
        raise ValueError(f"error_count: expected an integer >= 0, got {error_count!r}")
    v = ((_check_int("counter", counter, 0, COUNTER_MAX) << _S_CNT[0])
         | (STATE_CODES[state] << _S_STATE[0])
         | (maj << _S_MAJ[0]) | (mi << _S_MIN[0]) | (pa << _S_PAT[0])
         | ((tq & _S_TEMP[1]) << _S_TEMP[0])
         | (min(error_count, ERROR_COUNT_MAX) << _S_ERR[0])
         | (_mode_code(mode) << _S_MODE[0])
         | (_check_int("rate_hz", rate_hz, 0, _S_RATE[1]) << _S_RATE[0]))
    return _seal(STATUS_BASE + board, v)


def _command_code(command: str | int) -> int:
    if isinstance(command, int) and not isinstance(command, bool):
        return _check_int("command code", command, 0, _C_CMD[1])
    if command not in COMMAND_CODES:
        raise ValueError(f"command: expected one of {list(COMMAND_CODES)}, got {command!r}")
    return COMMAND_CODES[command]


def encode_command(board: int, command: str | int, value: int, token: int) -> tuple[int, bytes]:
    """``command``: a name of COMMANDS (or a raw code 0..15, for tests of unknown codes)."""
    _check_board(board)
    v = ((_check_int("token", token, 0, _C_TOK[1]) << _C_TOK[0])
         | (_command_code(command) << _C_CMD[0])
         | (_check_int("value", value, 0, _C_VAL[1]) << _C_VAL[0]))
    return _seal(CMD_BASE + board, v)


def encode_ack(board: int, command: str | int, result: str, value: int, token: int,
               value2: int = 0) -> tuple[int, bytes]:
    _check_board(board)
    if result not in RESULT_CODES:
        raise ValueError(f"result: expected one of {list(RESULT_CODES)}, got {result!r}")
    v = ((_check_int("token", token, 0, _A_TOK[1]) << _A_TOK[0])
         | (_command_code(command) << _A_CMD[0])
         | (RESULT_CODES[result] << _A_RES[0])
         | (_check_int("value", value, 0, _A_VAL[1]) << _A_VAL[0])
         | (_check_int("value2", value2, 0, _A_VAL2[1]) << _A_VAL2[0]))
    return _seal(ACK_BASE + board, v)


def counter_next(counter: int) -> int:
    """The next alive counter: 0..14, wrapping (P01; 15 is never sent)."""
    return (counter + 1) % COUNTER_MODULO


def counter_delta(prev: int, cur: int) -> int:
    """Frames advanced from ``prev`` to ``cur`` modulo 15 (1 = none lost, 0 = repeated)."""
    return (cur - prev) % COUNTER_MODULO
