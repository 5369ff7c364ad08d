"""Malformed input: 100,000+ random frames into the gateway core, no I/O.

Random ids (proxgate ids, any 11-bit id, 29-bit ids), random DLC and bytes, error frames,
remote frames, a share of frames with a valid CRC (so that field checks, counters and the
classifier run too) and bursts of valid frames from one board (babble).  Nothing may
raise, every frame must be counted either as decoded (by kind) or as dropped (by
reason), and nothing may be published from a dropped frame: no proximity, no ack (at
most the health of its board, whose fault state the drop may change).
"""

from __future__ import annotations

import json
import random

import can

from common import config
from gateway.core import DECODED_KINDS, DROP_REASONS, Gateway
from protocol import codec

N_FRAMES = 120_000


def random_frame(rng: random.Random, t: float) -> can.Message:
    r = rng.random()
    ext = False
    err = False
    rtr = False
    if r < 0.35:  # a proxgate id, possibly of an unconfigured board
        base = rng.choice((codec.DATA_BASE, codec.DATA_BASE, codec.STATUS_BASE,
                           codec.ACK_BASE, codec.CMD_BASE))
        aid = base + rng.randint(0, 16)
    elif r < 0.75:
        aid = rng.randint(0, 0x7FF)
    elif r < 0.85:
        aid = rng.randint(0, 0x1FFFFFFF)
        ext = True
    elif r < 0.93:
        aid = rng.randint(0, 0x1FFFFFFF)
        err = True
    else:
        aid = rng.randint(0, 0x7FF)
        rtr = True
    n = 8 if rng.random() < 0.6 else rng.randint(0, 8)
    data = bytearray(rng.getrandbits(8) for _ in range(n))
    if n == 8 and not (ext or err or rtr) and rng.random() < 0.6 and aid in codec.KNOWN_IDS:
        data[0] = codec.crc8(bytes(data[1:]), codec.data_id(aid))
    if rtr:
        return can.Message(timestamp=t, arbitration_id=aid, is_extended_id=False,
                           is_remote_frame=True, dlc=n)
    return can.Message(timestamp=t, arbitration_id=aid, is_extended_id=ext,
                       is_error_frame=err, data=bytes(data), dlc=n)


def test_random_frames_never_raise_and_are_all_accounted_for() -> None:
    rng = random.Random(20260412)
    cfg = config.load()
    gw = Gateway(cfg, t0=0.0)
    t = 0.0
    published = 0
    rejected_with_output = 0
    burst = 0
    for i in range(N_FRAMES):
        t += rng.choice((0.0, 1e-5, 1e-4, 1e-3))
        if burst == 0 and rng.random() < 0.001:
            burst = 200  # a babbling board: valid frames with counters, back to back
            bb = rng.choice(cfg.board_ids)
        if burst:
            burst -= 1
            aid, data = codec.encode_data(bb, rng.randint(0, codec.CAP_RAW_MAX),
                                          rng.randint(0, codec.IND_RAW_MAX),
                                          rng.randint(0, codec.FLAGS_MASK), burst % 15)
            m = can.Message(timestamp=t, arbitration_id=aid, data=data, is_extended_id=False)
        else:
            m = random_frame(rng, t)
        dropped_before = sum(gw.dropped.values())
        bus_before = gw.bus_state
        out = gw.on_message(m)
        if sum(gw.dropped.values()) > dropped_before:
            kind = codec.frame_kind(m.arbitration_id) if not (m.is_extended_id
                                                              or m.is_error_frame) else None
            for key, payload in out:
                assert key.split("/")[2] == "health", (key, m)
                if m.is_error_frame or bus_before == "bus_off":
                    # a change of the controller's bus state (error passive, bus-off, and
                    # the first well-formed frame after a bus-off) is every board's health
                    # (docs/gateway.md, "CAN link: down, bus-off, error frames")
                    assert gw.bus_state != bus_before, (key, m)
                    assert payload["bus_state"] == gw.bus_state, (key, m)
                    assert sorted(p["board"] for _, p in out) == sorted(cfg.board_ids)
                else:
                    assert kind is not None and payload["board"] == kind[1], (key, m)
            rejected_with_output += bool(out)
        published += len(out)
        if i % 1000 == 0:
            out += gw.poll(t)
            # what the gateway would publish stays valid JSON
            for key, payload in out:
                json.loads(gw.encode(key, payload))
    c = gw.counts()
    assert c["total"] == N_FRAMES
    assert sum(c["decoded"].values()) + sum(c["dropped"].values()) == N_FRAMES
    assert set(c["decoded"]) == set(DECODED_KINDS)
    assert set(c["dropped"]) == set(DROP_REASONS)
    # the mix really exercised the checks and the decoders
    for reason in ("unknown_id", "extended_id", "remote_frame", "error_frame", "dlc", "crc",
                   "counter", "sequence", "rate", "unknown_board"):
        assert c["dropped"][reason] > 0, reason
    for kind in DECODED_KINDS:
        assert c["decoded"][kind] > 0, kind
    assert published > 0
    # the drops did change boards' health (so the check above saw publications)
    assert rejected_with_output > 0
    stats = gw.stats(t)
    assert stats["frames_total"] == N_FRAMES
