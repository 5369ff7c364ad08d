"""The DBC as a C implementation would use it: cantools' generated C pack/unpack, plus a
C CRC-8, checked against protocol/test_vectors.json (what the boards' firmware will do)."""

from __future__ import annotations

import json
import shutil
import subprocess

import cantools
import pytest
from cantools.database.can.c_source import generate

from protocol import codec

VECTORS = json.loads((codec.DBC_PATH.parent / "test_vectors.json").read_text())["vectors"]
KINDS = {"data": 0, "status": 1, "command": 2, "ack": 3}

MAIN_C = r"""
#include <stdio.h>
#include <stdint.h>
#include <string.h>
#include "proxgate.h"

/* AUTOSAR E2E P01 CRC-8 (SAE J1850 polynomial 0x1D, start 0x00, no final XOR) over the
   Data ID (LE) and bytes 1..7 */
static uint8_t crc8(uint16_t data_id, const uint8_t *d) {
    uint8_t buf[9] = {(uint8_t)(data_id & 0xFF), (uint8_t)(data_id >> 8)};
    memcpy(buf + 2, d + 1, 7);
    uint8_t c = 0x00;
    for (int i = 0; i < 9; i++) {
        c ^= buf[i];
        for (int b = 0; b < 8; b++) c = (c & 0x80) ? (uint8_t)((c << 1) ^ 0x1D) : (uint8_t)(c << 1);
    }
    return c;
}

struct vec { uint16_t id; int kind; uint8_t data[8]; };
static const struct vec V[] = {
@VECTORS@
};

int main(void) {
    for (unsigned i = 0; i < sizeof V / sizeof V[0]; i++) {
        const struct vec *v = &V[i];
        uint16_t board = v->id & 0xF;
        uint16_t did = v->kind == 0 ? board : v->id;
        uint8_t out[8] = {0};
        int crc_ok = crc8(did, v->data) == v->data[0];
        printf("%u crc_ok=%d", i, crc_ok);
        if (v->kind == 0) {
            struct proxgate_pg_data_t m;
            proxgate_pg_data_unpack(&m, v->data, 8);
            unsigned flags = m.cap_watchdog | m.cap_amplitude << 1 | m.ind_under_range << 2
                | m.ind_over_range << 3 | m.ind_watchdog << 4 | m.ind_amplitude << 5;
            printf(" counter=%u flags=%u mode=%u cap_raw=%u ind_raw=%u", m.counter, flags,
                   m.mode, (unsigned)m.cap_raw, (unsigned)m.ind_raw);
            proxgate_pg_data_pack(out, &m, 8);
        } else if (v->kind == 1) {
            struct proxgate_pg_status_t m;
            proxgate_pg_status_unpack(&m, v->data, 8);
            printf(" counter=%u state=%u fw=%u.%u.%u temp2=%d errors=%u mode=%u rate=%u",
                   m.counter, m.state, m.fw_major, m.fw_minor, m.fw_patch, m.temperature,
                   m.error_count, m.mode, m.rate_hz);
            proxgate_pg_status_pack(out, &m, 8);
        } else if (v->kind == 2) {
            struct proxgate_pg_command_t m;
            proxgate_pg_command_unpack(&m, v->data, 8);
            printf(" token=%u code=%u value=%u", m.token, m.command, (unsigned)m.value);
            proxgate_pg_command_pack(out, &m, 8);
        } else {
            struct proxgate_pg_ack_t m;
            proxgate_pg_ack_unpack(&m, v->data, 8);
            printf(" token=%u code=%u result=%u value=%u value2=%u", m.token, m.command,
                   m.result, (unsigned)m.value, (unsigned)m.value2);
            proxgate_pg_ack_pack(out, &m, 8);
        }
        printf(" repack_ok=%d\n", memcmp(out, v->data, 8) == 0);
    }
    return 0;
}
"""


@pytest.fixture(scope="module")
def c_results(tmp_path_factory):
    cc = shutil.which("cc") or shutil.which("gcc")
    assert cc, "a C compiler is needed for the generated-C check"
    d = tmp_path_factory.mktemp("csrc")
    db = cantools.database.load_file(str(codec.DBC_PATH))
    h, c, _, _ = generate(db, "proxgate", "proxgate.h", "proxgate.c", "fuzzer.c")
    (d / "proxgate.h").write_text(h)
    (d / "proxgate.c").write_text(c)
    chosen = [v for v in VECTORS if v["valid"] or v["reason"] in ("crc", "bad_value")]
    rows = []
    for v in chosen:
        kind = v["kind"] if v["valid"] else codec.frame_kind(v["arbitration_id"])[0]
        data = ", ".join(f"0x{b:02x}" for b in bytes.fromhex(v["data"]))
        rows.append(f"    {{0x{v['arbitration_id']:x}, {KINDS[kind]}, {{{data}}}}},")
    (d / "main.c").write_text(MAIN_C.replace("@VECTORS@", "\n".join(rows)))
    exe = d / "check"
    subprocess.run([cc, "-std=c99", "-Wall", "-Werror", "-O1", "-o", str(exe), str(d / "main.c"),
                    str(d / "proxgate.c")], check=True, capture_output=True, text=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout
    parsed = []
    for line in out.splitlines():
        parts = line.split()
        parsed.append({k: v for k, v in (p.split("=") for p in parts[1:])})
    assert len(parsed) == len(chosen)
    return list(zip(chosen, parsed, strict=True))


def test_c_crc_agrees_with_the_vectors(c_results):
    for v, r in c_results:
        assert r["crc_ok"] == ("0" if not v["valid"] and v["reason"] == "crc" else "1"), v["name"]


def test_c_unpack_and_pack_agree_with_the_vectors(c_results):
    n = 0
    for v, r in c_results:
        assert r["repack_ok"] == "1", v["name"]
        if not v["valid"]:
            continue
        f = v["fields"]
        n += 1
        if v["kind"] == "data":
            assert (int(r["counter"]), int(r["flags"]), codec.MODES[int(r["mode"])],
                    int(r["cap_raw"]), int(r["ind_raw"])) == (
                f["counter"], f["flags"], f["mode"], f["cap_raw"], f["ind_raw"]), v["name"]
        elif v["kind"] == "status":
            assert (int(r["counter"]), codec.STATES[int(r["state"])], r["fw"],
                    int(r["temp2"]) * 0.5, int(r["errors"]), codec.MODES[int(r["mode"])],
                    int(r["rate"])) == (
                f["counter"], f["state"], f["fw_version"], f["temperature_c"],
                f["error_count"], f["mode"], f["rate_hz"]), v["name"]
        elif v["kind"] == "command":
            assert (int(r["token"]), int(r["code"]), int(r["value"])) == (
                f["token"], f["code"], f["value"]), v["name"]
        else:
            assert (int(r["token"]), int(r["code"]), codec.RESULTS[int(r["result"])],
                    int(r["value"]), int(r["value2"])) == (
                f["token"], f["code"], f["result"], f["value"], f["value2"]), v["name"]
    assert n >= 40
