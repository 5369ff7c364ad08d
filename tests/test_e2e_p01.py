"""AUTOSAR E2E Profile 1, checked against implementations that are not ours.

- the CRC against ``crccheck``'s CRC-8/SAE-J1850 (P01 runs it from a start value of 0x00
  and undoes its final XOR) and the AUTOSAR CRC library of the ``autosar-e2e`` package;
- every frame the codec seals, and every frame of the test vectors, against
  ``autosar-e2e``'s ``e2e_p01_check`` (Data ID mode BOTH, CRC byte 0, counter in the low
  nibble of byte 1), and the sender's counter against ``e2e_p01_protect``'s;
- the receiver's check states against the transitions of AUTOSAR's E2E_P01Check (the
  package implements the protection and the CRC check only), on the sequences of
  protocol/test_vectors.json (repeat, jump, wrap, boot).
"""

from __future__ import annotations

import json

import e2e.crc
import e2e.p01
import pytest
from crccheck.crc import Crc8SaeJ1850
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import codec
from protocol import e2e as pe2e

VECTORS = json.loads((codec.DBC_PATH.parent / "test_vectors.json").read_text())
KNOWN = sorted(codec.KNOWN_IDS)


def p01_crc_crccheck(data: bytes, data_id: int) -> int:
    """P01's CRC from crccheck's CRC-8/SAE-J1850: start 0x00, its final XOR undone."""
    msg = bytes((data_id & 0xFF, data_id >> 8)) + data
    return Crc8SaeJ1850.calc(msg, initvalue=0x00) ^ 0xFF


def test_crccheck_is_the_standard_sae_j1850() -> None:
    assert Crc8SaeJ1850.calc(b"123456789") == 0x4B  # the catalogue's check value


@settings(max_examples=300)
@given(st.binary(min_size=0, max_size=16), st.integers(0, 0xFFFF))
def test_crc_matches_crccheck_and_the_autosar_crc_library(data: bytes, did: int) -> None:
    ours = codec.crc8(data, did)
    assert ours == p01_crc_crccheck(data, did)
    msg = bytes((did & 0xFF, did >> 8)) + data
    # the AUTOSAR CRC library as P01 calls it: start 0xFF, IsFirstCall FALSE, then ^ 0xFF
    assert ours == e2e.crc.calculate_crc8(msg, start_value=0xFF, first_call=False) ^ 0xFF


@settings(max_examples=300)
@given(st.sampled_from(KNOWN), st.binary(min_size=8, max_size=8))
def test_every_sealed_frame_passes_autosar_e2e_p01_check(arb: int, body: bytes) -> None:
    data = bytes((codec.crc8(body[1:], codec.data_id(arb)),)) + body[1:]
    ok = e2e.p01.e2e_p01_check(bytearray(data), codec.data_id(arb),
                               data_id_mode=e2e.p01.E2E_P01_DATAID_BOTH)
    # the package refuses the counter value 15 as P01 does (our check: ERROR)
    assert ok == (data[1] & 0x0F <= pe2e.COUNTER_MAX)
    if not ok:
        assert pe2e.P01Check().check(data[1] & 0x0F) == pe2e.ERROR
        return
    bad = bytes((data[0] ^ 0x01,)) + data[1:]
    assert not e2e.p01.e2e_p01_check(bytearray(bad), codec.data_id(arb))


@pytest.mark.parametrize("v", [v for v in VECTORS["vectors"] if v["valid"]],
                         ids=lambda v: v["name"])
def test_vector_crc_per_autosar_e2e(v: dict) -> None:
    data = bytes.fromhex(v["data"])
    did = codec.data_id(v["arbitration_id"])
    assert p01_crc_crccheck(data[1:], did) == data[0]
    if v["kind"] in ("data", "status"):  # command and ack carry a token, not a counter
        assert e2e.p01.e2e_p01_check(bytearray(data), did)


def test_sender_counter_runs_as_autosar_e2e_protect() -> None:
    """Our data frames' counter sequence and CRCs are what e2e_p01_protect makes of the
    same payload: 0..14, then 0 (15 is never sent)."""
    buf = bytearray(8)
    cnt = 0
    for _ in range(40):
        aid, ours = codec.encode_data(3, 600000, 1900000, 0, cnt)
        buf[1:] = ours[1:]
        buf[1] &= 0xF0
        buf[1] |= (cnt - 1) % 15  # protect increments the counter before it seals
        e2e.p01.e2e_p01_protect(buf, codec.data_id(aid), increment_counter=True)
        assert bytes(buf) == ours
        cnt = pe2e.counter_next(cnt)
        assert cnt <= pe2e.COUNTER_MAX


# --- the receiver's states ------------------------------------------------------------


def p01_reference(counters: list[int], init: int) -> list[str]:
    """E2E_P01Check's transitions, written from the specification's state chart."""
    out = []
    max_delta, last, first = 0, 0, True
    for c in counters:
        max_delta = min(max_delta + 1, 14)
        if c > 14:
            out.append("error")
            continue
        if first:
            first, max_delta, last = False, init, c
            out.append("initial")
            continue
        delta = c - last if c >= last else 15 + c - last
        if delta == 1:
            max_delta, last = init, c
            out.append("ok")
        elif delta == 0:
            out.append("repeated")
        elif delta <= max_delta:
            max_delta, last = init, c
            out.append("ok_some_lost")
        else:
            out.append("wrong_sequence")
    return out


@pytest.mark.parametrize("seq", VECTORS["e2e"]["sequences"], ids=lambda s: s["name"])
def test_vector_sequences(seq: dict) -> None:
    chk = pe2e.P01Check(seq["max_delta_counter_init"])
    got = []
    for c in seq["counters"]:
        if c == "reset":
            chk.reset()
            got.append("reset")
            continue
        got.append(chk.check(c))
    assert got == seq["statuses"]
    # and the specification's chart agrees (for sequences without a receiver reset)
    if "reset" not in seq["counters"]:
        assert p01_reference(seq["counters"], seq["max_delta_counter_init"]) == got


@settings(max_examples=300)
@given(st.lists(st.integers(0, 15), min_size=1, max_size=60), st.integers(1, 14))
def test_check_states_follow_the_specification(counters: list[int], init: int) -> None:
    chk = pe2e.P01Check(init)
    assert [chk.check(c) for c in counters] == p01_reference(counters, init)


def test_vectors_cover_every_state_and_the_named_cases() -> None:
    seqs = VECTORS["e2e"]["sequences"]
    assert {s for q in seqs for s in q["statuses"]} >= set(pe2e.STATUSES)
    names = " ".join(q["name"] for q in seqs)
    for case in ("repeat", "jump", "wrap", "boot"):
        assert case in names
    assert VECTORS["e2e"]["counter_max"] == pe2e.COUNTER_MAX == 14
    assert VECTORS["crc"]["init"] == "0x00" and VECTORS["crc"]["xor_out"] == "0x00"
