"""Generate ``protocol/test_vectors.json``: frames and the values they carry.

    .venv/bin/python -m protocol.gen_vectors [--check]

Each vector gives a frame as it appears on the bus (id, flags, data bytes in hex) and
either the decoded fields (``valid: true``) or the reason a receiver must reject it
(``valid: false``, one of ``codec.REASONS``). Any other implementation (the boards' C
firmware, a gateway in another language) can check itself against the file. ``--check``
exits 1 if the committed file differs from what this generator makes.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

from protocol import codec, e2e

OUT = Path(__file__).with_name("test_vectors.json")


def _frame(name: str, arb: int, data: bytes, *, ext: bool = False, rtr: bool = False,
           err: bool = False) -> dict[str, Any]:
    v: dict[str, Any] = {"name": name, "arbitration_id": arb, "is_extended_id": ext,
                         "is_remote_frame": rtr, "is_error_frame": err, "data": data.hex()}
    try:
        f = codec.decode(arb, data, is_extended_id=ext, is_remote_frame=rtr, is_error_frame=err)
    except codec.DecodeError as e:
        v.update(valid=False, reason=e.reason)
    else:
        kind = type(f).__name__.removesuffix("Frame").lower()
        v.update(valid=True, kind=kind, fields=asdict(f))
        if kind == "data":
            v["flag_names"] = codec.flag_names(f.flags)
    return v


def _with_crc(arb: int, body: bytes) -> bytes:
    """Seal arbitrary bytes 1..7 with a correct CRC (for bad_value vectors)."""
    return bytes((codec.crc8(body[1:], codec.data_id(arb)),)) + body[1:]


def build() -> dict[str, Any]:
    vs: list[dict[str, Any]] = []
    # data frames
    for board, cap, ind, flags, cnt, mode in [
        (1, 614316, 1927034, 0, 0, "normal"),
        (11, 614316, 1927034, 0, 14, "normal"),
        (15, codec.CAP_RAW_MAX, codec.IND_RAW_MAX, codec.FLAGS_MASK, 14, "normal"),
        (2, 0, 0, 0, 0, "normal"),
        (3, 601234, 0, 0, 7, "cap_only"),
        (4, 0, 1800000, 0, 8, "ind_only"),
    ] + [(i + 4, 500000 + 1111 * i, 1900000 - 777 * i, 1 << (i % 6), i, "normal")
         for i in range(1, 7)]:
        arb, data = codec.encode_data(board, cap, ind, flags, cnt, mode)
        vs.append(_frame(f"data board {board} counter {cnt} flags {flags:#x} {mode}", arb, data))
    rnd = random.Random(20240601)
    for i in range(16):
        arb, data = codec.encode_data(rnd.randint(1, 15), rnd.randint(0, codec.CAP_RAW_MAX),
                                      rnd.randint(0, codec.IND_RAW_MAX),
                                      rnd.randint(0, codec.FLAGS_MASK), rnd.randint(0, 14),
                                      rnd.choice(["normal", "cap_only", "ind_only"]))
        vs.append(_frame(f"data random {i}", arb, data))
    # status frames
    for board, state, fw, temp, errs, cnt, mode, rate in [
        (1, "boot", "1.0.0", 25.0, 0, 0, "normal", 100),
        (5, "operational", "1.2.17", 31.5, 3, 9, "normal", 100),
        (7, "fault", "15.15.255", -12.5, 255, 14, "cap_only", 1000),
        (9, "standby", "0.1.2", 63.5, 1, 1, "standby", 50),
        (15, "stopped", "2.0.1", -64.0, 0, 2, "ind_only", 1),
    ]:
        arb, data = codec.encode_status(board, state, fw, temp, errs, cnt, mode, rate)
        vs.append(_frame(f"status board {board} {state}", arb, data))
    # commands and acks
    for board, cmd, val, tok in [(1, "rebaseline", 0, 0), (6, "set_mode", 1, 17),
                                 (11, "set_rate", 200, 255), (12, 9, 0, 3)]:
        arb, data = codec.encode_command(board, cmd, val, tok)
        vs.append(_frame(f"command board {board} {cmd}", arb, data))
    for board, cmd, res, val, tok, val2 in [
        (1, "rebaseline", "ok", 614316, 0, 1927034), (6, "set_mode", "ok", 1, 17, 0),
        (11, "set_rate", "bad_value", 100, 255, 0), (12, 9, "unknown_command", 0, 3, 0),
        (2, "rebaseline", "busy", 0, 4, 0),
    ]:
        arb, data = codec.encode_ack(board, cmd, res, val, tok, val2)
        vs.append(_frame(f"ack board {board} {cmd} {res}", arb, data))
    # invalid frames
    arb, good = codec.encode_data(3, 614316, 1927034, 0, 5)
    vs.append(_frame("invalid: crc byte flipped", arb, bytes((good[0] ^ 0x01,)) + good[1:]))
    vs.append(_frame("invalid: payload bit flipped", arb, good[:4] + bytes((good[4] ^ 0x10,))
                     + good[5:]))
    vs.append(_frame("invalid: data frame of board 3 on board 4's id", arb + 1, good))
    sarb, sgood = codec.encode_status(3, "operational", "1.0.0", 25.0, 0, 5)
    vs.append(_frame("invalid: status frame on the data id (CRC Data ID differs)", arb, sgood))
    vs.append(_frame("invalid: dlc 7", arb, good[:7]))
    vs.append(_frame("invalid: dlc 0", arb, b""))
    vs.append(_frame("invalid: board 0", codec.DATA_BASE, good))
    vs.append(_frame("invalid: unknown id 0x110", 0x110, good))
    vs.append(_frame("invalid: extended id", arb, good, ext=True))
    vs.append(_frame("invalid: remote frame", arb, good, rtr=True))
    vs.append(_frame("invalid: error frame", arb, good, err=True))
    mode3 = bytearray(good)
    mode3[2] |= 0x0C  # Mode bits 18..19 = 3 (standby sends no data)
    vs.append(_frame("invalid: data frame with mode standby", arb, _with_crc(arb, bytes(mode3))))
    st1 = bytearray(sgood)
    st1[1] = (st1[1] & 0x0F) | 0x10  # State 1: no such state
    vs.append(_frame("invalid: status with unknown state code 1", sarb,
                     _with_crc(sarb, bytes(st1))))
    crc_checks = [
        {"data_id": 0x3231, "data": b"3456789".hex(),
         "crc": codec.crc8(b"3456789", 0x3231),
         "note": "Data ID bytes '1','2' + '3456789': the check string '123456789' with "
                 "P01's start 0x00 and no final XOR (CRC-8/SAE-J1850 proper gives 0x4B)"},
        {"data_id": 3, "data": good[1:].hex(), "crc": good[0]},
        {"data_id": codec.STATUS_BASE + 3, "data": sgood[1:].hex(), "crc": sgood[0]},
    ]
    return {
        "description": "proxgate CAN frame test vectors (docs/protocol.md); generated by "
                       "protocol/gen_vectors.py from protocol/proxgate.dbc",
        "protocol_version": codec.PROTOCOL_VERSION,
        "crc": {"width": 8, "poly": "0x1D", "init": "0x00", "xor_out": "0x00",
                "reflect": False, "input": "Data ID low byte, Data ID high byte, bytes 1..7",
                "profile": "AUTOSAR E2E Profile 1: CRC-8 SAE J1850 polynomial as P01 "
                           "computes it (start 0x00, no final XOR), Data ID mode BOTH, CRC "
                           "in byte 0, counter in bits 8..11",
                "checks": crc_checks},
        "e2e": _e2e_vectors(),
        "vectors": vs,
    }


def _sequence(name: str, counters: list[int | str], init: int = 2) -> dict[str, Any]:
    chk = e2e.P01Check(init)
    statuses = []
    for c in counters:
        if c == "reset":
            chk.reset()
            statuses.append("reset")
        else:
            statuses.append(chk.check(int(c)))
    return {"name": name, "max_delta_counter_init": init, "counters": counters,
            "statuses": statuses}


def _e2e_vectors() -> dict[str, Any]:
    """Counter sequences as a receiver sees them and the P01 check state of each frame
    ("reset": the receiver re-initialises, as the gateway does on a boot heartbeat)."""
    return {
        "profile": "AUTOSAR E2E Profile 1 receiver (E2E_P01Check), called once per "
                   "received frame",
        "counter_max": e2e.COUNTER_MAX,
        "counter_invalid": 15,
        "statuses": list(e2e.STATUSES),
        "usable": sorted(e2e.USABLE),
        "sequences": [
            _sequence("in order, with the wrap 14 -> 0", [12, 13, 14, 0, 1, 2]),
            _sequence("repeat (a frozen counter)", [3, 4, 4, 4, 5]),
            _sequence("jump within the max delta (frames lost)", [3, 4, 6, 9]),
            _sequence("jump beyond the max delta: wrong sequence until the counter comes "
                      "round to the last valid one (a receiver called per frame)",
                      [0, 1, 7, 8, 9, 10, 11, 12, 13, 14, 0, 1, 2, 3]),
            _sequence("jump across the wrap", [13, 14, 1, 2]),
            _sequence("max delta counter init 1: one lost frame is allowed", [5, 6, 8, 11],
                      init=1),
            _sequence("invalid counter 15", [5, 15, 6]),
            _sequence("boot: the board restarts at 0, the receiver resets on its boot "
                      "heartbeat", [9, 10, 11, "reset", 0, 1, 2]),
            _sequence("boot unnoticed: counter back to 0 without a reset", [9, 10, 11, 0, 1,
                                                                           2, 3, 4, 5]),
        ],
    }


def render() -> str:
    return json.dumps(build(), indent=1) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true",
                   help="do not write; exit 1 if the file is not up to date")
    a = p.parse_args(argv)
    text = render()
    if a.check:
        if not OUT.exists() or OUT.read_text() != text:
            print(f"{OUT} is out of date: run python -m protocol.gen_vectors", file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT} ({len(build()['vectors'])} vectors)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
