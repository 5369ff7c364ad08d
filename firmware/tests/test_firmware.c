/* Unit tests of the C firmware core: the E2E module and the frame codec against
 * protocol/test_vectors.json (build/vectors.h), the board against docs/protocol.md.
 * Prints each failure and "N passed, N failed"; exit status 1 on any failure. */
#include <stdio.h>
#include <string.h>

#include "pg_board.h"
#include "vectors.h"

static unsigned passed, failed;

#define CHECK(cond, ...)                                                                  \
    do {                                                                                  \
        if (cond) {                                                                       \
            passed++;                                                                     \
        } else {                                                                          \
            failed++;                                                                     \
            printf("FAIL %s:%d: %s: ", __FILE__, __LINE__, #cond);                        \
            printf(__VA_ARGS__);                                                          \
            printf("\n");                                                                 \
        }                                                                                 \
    } while (0)

/* --- E2E and codec against the shared vectors ------------------------------------------ */

static void test_crc_parameters_are_those_of_the_vectors(void)
{
    CHECK(VEC_CRC_WIDTH == 8, "width %d", VEC_CRC_WIDTH);
    CHECK(PG_E2E_CRC_POLY == VEC_CRC_POLY, "poly %#x vs %#x", PG_E2E_CRC_POLY, VEC_CRC_POLY);
    CHECK(PG_E2E_CRC_INIT == VEC_CRC_INIT, "init %#x vs %#x", PG_E2E_CRC_INIT, VEC_CRC_INIT);
    CHECK(PG_E2E_CRC_XOR_OUT == VEC_CRC_XOR_OUT, "xor-out %#x vs %#x", PG_E2E_CRC_XOR_OUT,
          VEC_CRC_XOR_OUT);
    CHECK(VEC_CRC_REFLECT == 0, "this CRC is not reflected");
}

static void test_crc_check_values(void)
{
    unsigned i;
    /* P01's CRC (poly 0x1D, start 0x00, no final XOR) has the parameters of the CRC
     * catalogue's CRC-8/GSM-A, whose check value over "123456789" is 0x37; here the first
     * two characters are the Data ID, low byte first */
    const uint8_t rest[] = {'3', '4', '5', '6', '7', '8', '9'};
    CHECK(pg_e2e_crc(0x3231u, rest, 7) == 0x37u, "got %#x", pg_e2e_crc(0x3231u, rest, 7));
    for (i = 0; i < sizeof CRC_CHECKS / sizeof CRC_CHECKS[0]; i++) {
        const struct crc_check *c = &CRC_CHECKS[i];
        uint8_t got = pg_e2e_crc((uint16_t)c->data_id, c->data, c->n);
        CHECK(got == c->crc, "check %u: data id %#x: %#x, expected %#x", i, c->data_id, got,
              c->crc);
    }
}

static void test_every_vector(void)
{
    unsigned i, valid = 0;
    for (i = 0; i < sizeof VECTORS / sizeof VECTORS[0]; i++) {
        const struct vec *v = &VECTORS[i];
        pg_can_frame_t f, g;
        enum pg_kind kind = PG_KIND_NONE;
        uint8_t board = 0;
        enum pg_reason r;
        memset(&f, 0, sizeof f);
        f.id = v->id;
        f.flags = v->flags;
        f.dlc = v->dlc;
        memcpy(f.data, v->data, v->dlc);
        r = pg_frame_check(&f, &kind, &board);
        CHECK((int)r == v->reason, "%s: reason %d, expected %d", v->name, (int)r, v->reason);
        if (v->reason != 0 || r != PG_OK) {
            continue;
        }
        valid++;
        CHECK((int)kind == v->kind, "%s: kind %d, expected %d", v->name, (int)kind, v->kind);
        if (kind == PG_KIND_DATA) {
            pg_data_t d;
            pg_decode_data(&f, &d);
            CHECK(d.counter == v->f[0] && d.flags == v->f[1] && d.mode == v->f[2]
                      && d.cap_raw == (uint32_t)v->f[3] && d.ind_raw == (uint32_t)v->f[4],
                  "%s: fields", v->name);
            pg_encode_data(&g, board, &d);
        } else if (kind == PG_KIND_STATUS) {
            pg_status_t s;
            pg_decode_status(&f, &s);
            CHECK(s.counter == v->f[0] && s.state == v->f[1] && s.fw_major == v->f[2]
                      && s.fw_minor == v->f[3] && s.fw_patch == v->f[4]
                      && s.temperature_half_c == v->f[5] && s.error_count == v->f[6]
                      && s.mode == v->f[7] && s.rate_hz == v->f[8],
                  "%s: fields", v->name);
            pg_encode_status(&g, board, &s);
        } else if (kind == PG_KIND_COMMAND) {
            pg_command_t c;
            pg_decode_command(&f, &c);
            CHECK(c.token == v->f[0] && c.command == v->f[1] && c.value == (uint32_t)v->f[2],
                  "%s: fields", v->name);
            pg_encode_command(&g, board, &c);
        } else {
            pg_ack_t a;
            pg_decode_ack(&f, &a);
            CHECK(a.token == v->f[0] && a.command == v->f[1] && a.result == v->f[2]
                      && a.value == (uint32_t)v->f[3] && a.value2 == (uint32_t)v->f[4],
                  "%s: fields", v->name);
            pg_encode_ack(&g, board, &a);
        }
        CHECK(g.id == f.id && g.dlc == 8 && memcmp(g.data, f.data, 8) == 0,
              "%s: re-encoded to other bytes", v->name);
    }
    CHECK(valid >= 40, "only %u valid vectors", valid);
}

static void test_counter_wraps(void)
{
    CHECK(pg_e2e_counter_next(PG_E2E_COUNTER_MODULO - 1u) == 0, "wrap");
    CHECK(pg_e2e_counter_prev(0) == PG_E2E_COUNTER_MODULO - 1u, "prev wrap");
    CHECK(pg_e2e_data_id(PG_ID_DATA_BASE + 3u) == 3u && pg_e2e_data_id(0x693u) == 0x693u,
          "data ids");
}

/* --- a board on a recording bus ------------------------------------------------------- */

#define LOG_MAX 4096
static pg_can_frame_t sent[LOG_MAX];
static unsigned n_sent;
static uint32_t fe_cap = 0x02580000u, fe_ind = 0x01D60000u; /* DATA words */
static uint32_t fe_alt; /* added to the cap DATA on odd reads */
static unsigned fe_reads;

static int rec_send(void *ctx, const pg_can_frame_t *f)
{
    (void)ctx;
    if (n_sent < LOG_MAX) {
        sent[n_sent++] = *f;
    }
    return 0;
}

static int rec_recv(void *ctx, pg_can_frame_t *f)
{
    (void)ctx;
    (void)f;
    return 0;
}

static void fe_read(void *ctx, pg_fe_sample_t *s)
{
    (void)ctx;
    s->cap_word = fe_cap + ((fe_reads & 1u) ? fe_alt : 0u);
    s->ind_word = fe_ind;
    fe_reads++;
}

static int16_t fe_temp(void *ctx)
{
    (void)ctx;
    return 61; /* 30.5 degC */
}

static void make_board(pg_board_t *b, uint8_t id)
{
    pg_board_config_t c;
    pg_can_if_t can = {rec_send, rec_recv, 0};
    pg_frontend_if_t fe = {fe_read, fe_temp, 0};
    memset(&c, 0, sizeof c);
    c.id = id;
    c.rate_hz = 100;
    c.heartbeat_mhz = 2000;
    c.phase_ppb = 250000000u;
    c.fw_major = 1;
    n_sent = 0;
    fe_reads = 0;
    fe_alt = 0;
    pg_board_init(b, &c, &can, &fe, 0);
}

static void run(pg_board_t *b, uint64_t from_ms, uint64_t to_ms)
{
    uint64_t t;
    for (t = from_ms; t < to_ms; t++) {
        pg_board_step(b, t * 1000000ull);
    }
}

static unsigned count_kind(enum pg_kind k, unsigned from)
{
    unsigned i, n = 0;
    for (i = from; i < n_sent; i++) {
        n += pg_e2e_kind(sent[i].id, 0) == k;
    }
    return n;
}

static const pg_can_frame_t *last_of(enum pg_kind k)
{
    unsigned i = n_sent;
    while (i-- > 0) {
        if (pg_e2e_kind(sent[i].id, 0) == k) {
            return &sent[i];
        }
    }
    return 0;
}

static void command(pg_board_t *b, uint64_t t_ms, uint8_t cmd, uint32_t value, uint8_t token)
{
    pg_command_t c;
    pg_can_frame_t f;
    c.token = token;
    c.command = cmd;
    c.value = value;
    pg_encode_command(&f, b->cfg.id, &c);
    pg_board_receive(b, &f, t_ms * 1000000ull);
}

static void test_boot_then_operational_at_rate(void)
{
    pg_board_t b;
    pg_status_t s;
    unsigned i, n_data = 0;
    uint8_t expect = 0;
    make_board(&b, 3);
    run(&b, 0, 1);
    CHECK(n_sent == 1 && sent[0].id == 0x693u, "boot heartbeat first, at once");
    pg_decode_status(&sent[0], &s);
    CHECK(s.state == PG_STATE_BOOT && s.counter == 0 && s.temperature_half_c == 61
              && s.fw_major == 1 && s.rate_hz == 100,
          "boot heartbeat fields");
    run(&b, 1, 100);
    CHECK(count_kind(PG_KIND_DATA, 0) == 0, "no data while booting");
    run(&b, 100, 1100);
    pg_decode_status(&sent[1], &s);
    CHECK(s.state == PG_STATE_OPERATIONAL, "operational announced at 100 ms");
    for (i = 0; i < n_sent; i++) {
        pg_data_t d;
        if (pg_e2e_kind(sent[i].id, 0) != PG_KIND_DATA) continue;
        CHECK(pg_frame_check(&sent[i], 0, 0) == PG_OK, "data frame %u valid", i);
        pg_decode_data(&sent[i], &d);
        CHECK(d.counter == expect, "counter %u, expected %u", d.counter, expect);
        CHECK(d.cap_raw == (0x02580000u >> 6) && d.ind_raw == (0x01D60000u >> 4)
                  && d.flags == 0 && d.mode == PG_MODE_NORMAL,
              "DATA[25:6] and DATA[25:4] sent");
        expect = pg_e2e_counter_next(expect);
        n_data++;
    }
    CHECK(n_data == 100, "100 data frames in the first second of operation, got %u", n_data);
    /* heartbeats at 2 Hz: boot (0 ms), operational (the change, 100 ms), then every
     * 500 ms from it (600 ms) */
    CHECK(count_kind(PG_KIND_STATUS, 0) == 3, "heartbeats %u", count_kind(PG_KIND_STATUS, 0));
}

static void test_front_end_error_bits_become_flags(void)
{
    pg_board_t b;
    pg_data_t d;
    make_board(&b, 2);
    fe_cap = 0x02580000u | PG_FE_CAP_ERR_WD;
    fe_ind = 0x01D60000u | PG_FE_IND_ERR_OR | PG_FE_IND_ERR_AE;
    run(&b, 0, 200);
    pg_decode_data(last_of(PG_KIND_DATA), &d);
    CHECK(d.flags == (PG_FLAG_CAP_WATCHDOG | PG_FLAG_IND_OVER_RANGE | PG_FLAG_IND_AMPLITUDE),
          "flags %#x", d.flags);
    CHECK(d.cap_raw == (0x02580000u >> 6), "error bits are not data bits");
    command(&b, 200, PG_CMD_SET_MODE, PG_MODE_CAP_ONLY, 9);
    run(&b, 200, 230);
    pg_decode_data(last_of(PG_KIND_DATA), &d);
    CHECK(d.ind_raw == 0 && d.flags == PG_FLAG_CAP_WATCHDOG && d.mode == PG_MODE_CAP_ONLY,
          "cap_only: IndRaw 0, only the capacitive flags");
    fe_cap = 0x02580000u;
    fe_ind = 0x01D60000u;
}

static void test_commands_and_acks(void)
{
    pg_board_t b;
    pg_ack_t a;
    pg_status_t s;
    pg_can_frame_t f;
    unsigned mark, n;
    make_board(&b, 5);
    command(&b, 50, PG_CMD_SET_RATE, 50, 1);
    pg_decode_ack(last_of(PG_KIND_ACK), &a);
    CHECK(a.result == PG_RESULT_BUSY && a.token == 1 && a.command == PG_CMD_SET_RATE,
          "busy while booting");
    run(&b, 0, 300);
    command(&b, 300, PG_CMD_SET_RATE, 50, 2);
    pg_decode_ack(last_of(PG_KIND_ACK), &a);
    CHECK(a.result == PG_RESULT_OK && a.value == 50 && a.token == 2, "set_rate ok");
    mark = n_sent;
    run(&b, 300, 1300);
    n = count_kind(PG_KIND_DATA, mark);
    CHECK(n == 50, "50 Hz after set_rate: %u", n);
    command(&b, 1300, PG_CMD_SET_RATE, 1001, 3);
    pg_decode_ack(last_of(PG_KIND_ACK), &a);
    CHECK(a.result == PG_RESULT_BAD_VALUE && a.value == 50, "rate 1001 refused, 50 in effect");
    command(&b, 1300, PG_CMD_SET_RATE, 0, 4);
    pg_decode_ack(last_of(PG_KIND_ACK), &a);
    CHECK(a.result == PG_RESULT_BAD_VALUE && a.value == 50, "rate 0 refused");
    command(&b, 1300, 9, 0, 5);
    pg_decode_ack(last_of(PG_KIND_ACK), &a);
    CHECK(a.result == PG_RESULT_UNKNOWN_COMMAND && a.command == 9 && a.value == 0,
          "unknown command code echoed");
    command(&b, 1300, PG_CMD_SET_MODE, 4, 6);
    pg_decode_ack(last_of(PG_KIND_ACK), &a);
    CHECK(a.result == PG_RESULT_BAD_VALUE && a.value == PG_MODE_NORMAL, "mode 4 refused");
    /* a command with a bad CRC: no ack, counted */
    mark = n_sent;
    {
        pg_command_t c = {7, PG_CMD_SET_MODE, PG_MODE_STANDBY};
        pg_encode_command(&f, 5, &c);
        f.data[0] ^= 1u;
        pg_board_receive(&b, &f, 1300000000ull);
        f.data[0] ^= 1u;
        f.dlc = 7;
        pg_board_receive(&b, &f, 1300000000ull);
        f.dlc = 8;
        f.id = 0x6A6u; /* another board's */
        pg_board_receive(&b, &f, 1300000000ull);
    }
    CHECK(n_sent == mark, "no answer to a corrupt or foreign command");
    CHECK(b.error_count == 6, "errors: 2 refused rates, unknown, bad mode, crc, dlc: %u",
          (unsigned)b.error_count);
    command(&b, 1300, PG_CMD_SET_MODE, PG_MODE_STANDBY, 8);
    pg_decode_status(last_of(PG_KIND_STATUS), &s);
    CHECK(s.state == PG_STATE_STANDBY && s.mode == PG_MODE_STANDBY && s.error_count == 6,
          "standby announced at once");
    mark = n_sent;
    run(&b, 1300, 2301); /* heartbeats at 1800 and 2300 ms */
    CHECK(count_kind(PG_KIND_DATA, mark) == 0 && count_kind(PG_KIND_STATUS, mark) == 2,
          "standby: heartbeats only");
    command(&b, 2300, PG_CMD_REBASELINE, 0, 10);
    pg_decode_ack(last_of(PG_KIND_ACK), &a);
    CHECK(a.result == PG_RESULT_BAD_VALUE && a.token == 10, "no rebaseline in standby");
}

static void test_rebaseline_averages_16_samples(void)
{
    pg_board_t b;
    pg_ack_t a;
    unsigned mark;
    make_board(&b, 7);
    run(&b, 0, 300);
    fe_alt = 1u << 6; /* CapRaw alternates n, n+1: mean n + 0.5, rounds to even */
    command(&b, 300, PG_CMD_REBASELINE, 0, 42);
    mark = n_sent;
    command(&b, 301, PG_CMD_SET_RATE, 10, 43);
    pg_decode_ack(last_of(PG_KIND_ACK), &a);
    CHECK(a.result == PG_RESULT_BUSY && a.token == 43, "busy while averaging");
    /* data at 102.5 ms + k 10 ms (phase 0.25): samples from 303 ms, the 16th at 453 ms */
    run(&b, 300, 453);
    CHECK(count_kind(PG_KIND_ACK, mark) == 1, "no ack before the 16th sample");
    run(&b, 453, 454);
    pg_decode_ack(last_of(PG_KIND_ACK), &a);
    {
        uint32_t n = 0x02580000u >> 6; /* even */
        CHECK(a.result == PG_RESULT_OK && a.token == 42 && a.command == PG_CMD_REBASELINE
                  && a.value == n && a.value2 == (0x01D60000u >> 4),
              "means: %u (expected %u) %u", (unsigned)a.value, (unsigned)n,
              (unsigned)a.value2);
    }
    fe_alt = 0;
}

static void test_faults(void)
{
    pg_board_t b;
    pg_faults_t f;
    pg_data_t d;
    pg_status_t s;
    unsigned mark, i, n_bad = 0;
    make_board(&b, 4);
    run(&b, 0, 500);
    memset(&f, 0, sizeof f);
    f.sensor_flags = PG_FLAG_IND_WATCHDOG;
    pg_board_set_faults(&b, &f, 500000000ull);
    run(&b, 500, 520);
    pg_decode_data(last_of(PG_KIND_DATA), &d);
    pg_decode_status(last_of(PG_KIND_STATUS), &s);
    CHECK(d.flags == PG_FLAG_IND_WATCHDOG && s.state == PG_STATE_FAULT, "sensor error: fault");
    memset(&f, 0, sizeof f);
    f.bad_crc = true;
    pg_board_set_faults(&b, &f, 520000000ull);
    mark = n_sent;
    run(&b, 520, 620);
    for (i = mark; i < n_sent; i++) {
        n_bad += pg_frame_check(&sent[i], 0, 0) == PG_R_CRC;
    }
    CHECK(n_bad == 10 && count_kind(PG_KIND_DATA, mark) == 10, "bad-crc on data frames only");
    memset(&f, 0, sizeof f);
    f.silent = true;
    pg_board_set_faults(&b, &f, 620000000ull);
    mark = n_sent;
    run(&b, 620, 720);
    CHECK(n_sent == mark, "silent");
    memset(&f, 0, sizeof f);
    pg_board_set_faults(&b, &f, 720000000ull);
    pg_board_hold_reset(&b, 800000000ull);
    mark = n_sent;
    command(&b, 750, PG_CMD_SET_RATE, 10, 1);
    run(&b, 720, 800);
    CHECK(n_sent == mark, "held in reset: silent and deaf");
    run(&b, 800, 801);
    pg_decode_status(last_of(PG_KIND_STATUS), &s);
    CHECK(s.state == PG_STATE_BOOT && s.counter == 0 && b.boots == 2, "boots again");
}

int main(void)
{
    test_crc_parameters_are_those_of_the_vectors();
    test_crc_check_values();
    test_every_vector();
    test_counter_wraps();
    test_boot_then_operational_at_rate();
    test_front_end_error_bits_become_flags();
    test_commands_and_acks();
    test_rebaseline_averages_16_samples();
    test_faults();
    printf("%u passed, %u failed\n", passed, failed);
    return failed ? 1 : 0;
}
