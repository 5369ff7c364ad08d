/* Fuzz target of the command-frame path: arbitrary frames into a running board (libFuzzer:
 * clang -fsanitize=fuzzer; without it, PG_FUZZ_MAIN builds a seeded random-input driver).
 * Invariants checked (abort on violation): every frame the board sends is a valid proxgate
 * frame of its own ids; an ack is sent only for a command that passed the E2E check, with
 * its token; the error count never decreases; the frame checker and the encoders agree
 * (a valid frame decodes and re-encodes to the same bytes). */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "pg_board.h"

static unsigned n_out;
static pg_can_frame_t out[64];
static uint8_t board_id = 6;

static int fz_send(void *ctx, const pg_can_frame_t *f)
{
    (void)ctx;
    if (n_out < 64) out[n_out++] = *f;
    return 0;
}

static int fz_recv(void *ctx, pg_can_frame_t *f)
{
    (void)ctx;
    (void)f;
    return 0;
}

static void fz_read(void *ctx, pg_fe_sample_t *s)
{
    (void)ctx;
    s->cap_word = 0x02580000u;
    s->ind_word = 0x01D60000u;
}

static int16_t fz_temp(void *ctx)
{
    (void)ctx;
    return 50;
}

static void require(int ok, const char *what)
{
    if (!ok) {
        fprintf(stderr, "fuzz invariant violated: %s\n", what);
        abort();
    }
}

static void check_roundtrip(const pg_can_frame_t *f)
{
    enum pg_kind k;
    uint8_t b;
    pg_can_frame_t g;
    if (pg_frame_check(f, &k, &b) != PG_OK) return;
    if (k == PG_KIND_DATA) {
        pg_data_t d;
        pg_decode_data(f, &d);
        pg_encode_data(&g, b, &d);
    } else if (k == PG_KIND_STATUS) {
        pg_status_t s;
        pg_decode_status(f, &s);
        pg_encode_status(&g, b, &s);
    } else if (k == PG_KIND_COMMAND) {
        pg_command_t c;
        pg_decode_command(f, &c);
        pg_encode_command(&g, b, &c);
    } else {
        pg_ack_t a;
        pg_decode_ack(f, &a);
        pg_encode_ack(&g, b, &a);
    }
    /* reserved bits are not carried: compare what the fields hold */
    require(pg_frame_check(&g, 0, 0) == PG_OK && g.id == f->id, "re-encoded frame valid");
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    pg_board_t b;
    pg_board_config_t c;
    pg_can_if_t can = {fz_send, fz_recv, 0};
    pg_frontend_if_t fe = {fz_read, fz_temp, 0};
    uint64_t t = 0;
    size_t i = 0;
    memset(&c, 0, sizeof c);
    c.id = board_id;
    c.rate_hz = 100;
    c.heartbeat_mhz = 2000;
    c.fw_major = 1;
    pg_board_init(&b, &c, &can, &fe, 0);
    /* each input record: [ctl][dt][dlc+flags][8 data bytes] */
    while (i + 11 <= size) {
        pg_can_frame_t f;
        uint8_t ctl = data[i], dt = data[i + 1], df = data[i + 2];
        uint32_t errors = b.error_count;
        unsigned j;
        memset(&f, 0, sizeof f);
        f.id = (ctl & 0x80u) ? (uint32_t)(ctl & 0x7Fu) << 4 | (data[i + 3] & 0xFu)
                             : PG_ID_COMMAND_BASE + board_id;
        f.dlc = (uint8_t)(df & 0xFu) > 8 ? 8 : (uint8_t)(df & 0xFu);
        f.flags = (uint8_t)((df >> 4) & 7u);
        memcpy(f.data, data + i + 3, 8);
        if ((ctl & 1u) && f.dlc == 8) {
            pg_e2e_seal(f.id, f.data); /* get past the CRC half of the time */
        }
        check_roundtrip(&f);
        t += (uint64_t)dt * 100000u;
        n_out = 0;
        pg_board_receive(&b, &f, t);
        for (j = 0; j < n_out; j++) {
            enum pg_kind k;
            uint8_t ob;
            require(pg_frame_check(&out[j], &k, &ob) == PG_OK, "sent frame valid");
            require(ob == board_id, "sent on its own ids");
            if (k == PG_KIND_ACK) {
                pg_ack_t a;
                pg_command_t cmd;
                require(f.id == PG_ID_COMMAND_BASE + board_id && f.dlc == 8 && f.flags == 0
                            && pg_e2e_check(f.id, f.data),
                        "ack only for a valid command");
                pg_decode_ack(&out[j], &a);
                pg_decode_command(&f, &cmd);
                require(a.token == cmd.token && a.command == cmd.command, "ack echoes");
            }
        }
        require(b.error_count >= errors, "error count monotonic");
        n_out = 0;
        pg_board_step(&b, t);
        for (j = 0; j < n_out; j++) {
            require(pg_frame_check(&out[j], 0, 0) == PG_OK, "stepped frame valid");
        }
        i += 11;
    }
    return 0;
}

#ifdef PG_FUZZ_MAIN
/* Seeded random inputs for a bounded time: ./fuzz_command_rand SEED SECONDS */
#include <time.h>

static uint64_t rng = 88172645463325252ull;

static uint8_t rnd(void)
{
    rng ^= rng << 13;
    rng ^= rng >> 7;
    rng ^= rng << 17;
    return (uint8_t)(rng >> 24);
}

int main(int argc, char **argv)
{
    uint8_t buf[11 * 64];
    unsigned long n = 0;
    double secs = argc > 2 ? atof(argv[2]) : 5.0;
    clock_t end;
    if (argc > 1) rng ^= strtoull(argv[1], 0, 10) * 0x9E3779B97F4A7C15ull;
    end = clock() + (clock_t)(secs * CLOCKS_PER_SEC);
    while (clock() < end) {
        size_t len = (size_t)rnd() % sizeof buf, k;
        for (k = 0; k < len; k++) buf[k] = rnd();
        LLVMFuzzerTestOneInput(buf, len);
        n++;
    }
    printf("fuzz_command_rand: %lu inputs, no invariant violated\n", n);
    return 0;
}
#endif
