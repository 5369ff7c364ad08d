/* proxgate-board: the boards' C firmware core (src/) on Linux, one process for one or all
 * boards of a bus (docs/firmware_sim.md, "The C firmware").
 *
 *   proxgate-board --can vcan0 [--duration S]     live: SocketCAN, CLOCK_MONOTONIC
 *   proxgate-board --hub PATH [--duration S]      live: the can-hub listening at PATH
 *   proxgate-board --trace                        virtual time and bus, for the tests
 *
 * The boards, their faults and their sensor front ends' conversions come as text records
 * on stdin, from the Python side that owns the physics (firmware_sim/cboard.py):
 *
 *   B board rate_hz heartbeat_mhz clock_ppb phase_ppb major minor patch   declare a board
 *   F board t_ns fault_bits sensor_flags reboot_until_ns|-1   fault state from t (edge)
 *   G                                                         start (t = 0 now)
 *   S board cap_word ind_word                                 a conversion (pg_hal.h words)
 *   T board temperature_half_c                                the board temperature
 *   STEP t_ns | RX t_ns id flags dlc hex                      --trace only: run / a frame in
 *
 * fault_bits: 1 silent, 2 freeze-counter, 4 bad-crc, 8 bad-dlc, 16 babble. Live, the
 * program asks for each data frame's conversion ahead of its time on stdout,
 * "Q board t_ns", and uses the newest conversion that has arrived when the frame is due;
 * --trace uses the conversions in order, one per data frame, and prints every frame sent
 * as "t_ns id dlc hex". Once a second (live) a line of frames/s per board on stderr; at
 * the end "firmware-sim: stopped after ...; frames sent B:N ...". Exit 0 after
 * --duration, on SIGTERM/SIGINT or at the end of stdin; 2 on a bad argument or record; 1
 * if the CAN channel cannot be opened. */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "pg_board.h"
#include "pg_canhub.h"
#include "pg_socketcan.h"

#define MAX_EDGES 64
#define FIFO_LEN 4096
#define WAKE_TICK_NS 2000000ull

typedef struct {
    uint64_t t;
    pg_faults_t faults;
    int64_t reboot_until; /* -1: none */
} edge_t;

typedef struct sim_board {
    bool used;
    pg_board_t core;
    pg_board_config_t cfg;
    edge_t edges[MAX_EDGES];
    unsigned n_edges, next_edge;
    pg_fe_sample_t fifo[FIFO_LEN];
    unsigned head, count;
    pg_fe_sample_t last;
    int16_t temp_half;
    uint64_t requested;
    uint64_t sent, sent_period, stale;
} sim_board_t;

static sim_board_t boards[PG_BOARD_MAX + 1];
static bool trace_mode;
static int can_fd = -1;
/* the live bus: SocketCAN (pg_socketcan.h) or a can-hub (pg_canhub.h) */
static int (*bus_send)(int, const pg_can_frame_t *) = pg_socketcan_send;
static int (*bus_recv)(int, pg_can_frame_t *) = pg_socketcan_recv;
static uint64_t trace_now;
static uint64_t commands, tx_errors;
static volatile sig_atomic_t stop_requested;
static char qbuf[4096];
static size_t qlen;
static uint64_t requests_dropped;

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

static uint64_t mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000ull + (uint64_t)ts.tv_nsec;
}

static void fail_record(const char *line, const char *why)
{
    fprintf(stderr, "proxgate-board: bad record on stdin: %s (%s)\n", line, why);
    exit(2);
}

/* --- HAL implementations ---------------------------------------------------------- */

static int can_send(void *ctx, const pg_can_frame_t *f)
{
    sim_board_t *sb = ctx;
    if (trace_mode) {
        unsigned i;
        printf("%llu %03x %u ", (unsigned long long)trace_now, (unsigned)f->id, f->dlc);
        for (i = 0; i < f->dlc; i++) {
            printf("%02x", f->data[i]);
        }
        printf("\n");
    } else if (bus_send(can_fd, f) < 0) {
        tx_errors++;
        return -1;
    }
    sb->sent++;
    sb->sent_period++;
    return 0;
}

static int can_recv_none(void *ctx, pg_can_frame_t *f)
{
    (void)ctx;
    (void)f;
    return 0; /* the shell reads the shared socket and hands frames to their board */
}

static void fe_read(void *ctx, pg_fe_sample_t *s)
{
    sim_board_t *sb = ctx;
    if (sb->count == 0) {
        sb->stale++; /* no new conversion: the converter's data register still holds the last */
    } else if (trace_mode) {
        sb->last = sb->fifo[sb->head];
        sb->head = (sb->head + 1u) % FIFO_LEN;
        sb->count--;
    } else {
        sb->last = sb->fifo[(sb->head + sb->count - 1u) % FIFO_LEN];
        sb->head = (sb->head + sb->count) % FIFO_LEN;
        sb->count = 0;
    }
    *s = sb->last;
}

static int16_t fe_temperature(void *ctx)
{
    return ((sim_board_t *)ctx)->temp_half;
}

/* --- records ------------------------------------------------------------------------ */

static sim_board_t *board_arg(const char *line, long b, bool must_exist)
{
    if (b < (long)PG_BOARD_MIN || b > (long)PG_BOARD_MAX) {
        fail_record(line, "board id 1..15");
    }
    if (must_exist && !boards[b].used) {
        fail_record(line, "board not declared by a B record");
    }
    return &boards[b];
}

static void start_boards(void)
{
    unsigned b;
    for (b = PG_BOARD_MIN; b <= PG_BOARD_MAX; b++) {
        sim_board_t *sb = &boards[b];
        pg_can_if_t can;
        pg_frontend_if_t fe;
        if (!sb->used) {
            continue;
        }
        can.send = can_send;
        can.recv = can_recv_none;
        can.ctx = sb;
        fe.read = fe_read;
        fe.temperature_half_c = fe_temperature;
        fe.ctx = sb;
        pg_board_init(&sb->core, &sb->cfg, &can, &fe, 0);
        sb->requested = PG_NEVER;
    }
}

static void apply_edges(sim_board_t *sb, uint64_t now)
{
    const edge_t *last = 0;
    while (sb->next_edge < sb->n_edges && sb->edges[sb->next_edge].t <= now) {
        last = &sb->edges[sb->next_edge++];
        if (last->reboot_until >= 0) {
            pg_board_hold_reset(&sb->core, (uint64_t)last->reboot_until);
        }
    }
    if (last != 0) {
        pg_board_set_faults(&sb->core, &last->faults, now);
    }
}

static void receive(const pg_can_frame_t *f, uint64_t now)
{
    uint32_t b = f->id - PG_ID_COMMAND_BASE;
    if (f->id > PG_ID_COMMAND_BASE && b <= PG_BOARD_MAX && boards[b].used) {
        commands++;
        pg_board_receive(&boards[b].core, f, now);
    }
}

static void step_all(uint64_t now)
{
    unsigned b;
    for (b = PG_BOARD_MIN; b <= PG_BOARD_MAX; b++) {
        if (boards[b].used) {
            apply_edges(&boards[b], now);
            pg_board_step(&boards[b].core, now);
        }
    }
}

static int hexval(char c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

/* Returns 1 on G. */
static int handle_record(char *line, bool started)
{
    char *p = line;
    char tag[8];
    int n = 0;
    if (sscanf(p, "%7s%n", tag, &n) != 1) {
        return 0; /* blank */
    }
    p += n;
    if (strcmp(tag, "B") == 0) {
        long b, rate, major, minor, patch;
        unsigned long hb, phase;
        long ppb;
        sim_board_t *sb;
        if (started) fail_record(line, "B after G");
        if (sscanf(p, "%ld %ld %lu %ld %lu %ld %ld %ld", &b, &rate, &hb, &ppb, &phase, &major,
                   &minor, &patch) != 8)
            fail_record(line, "B board rate_hz heartbeat_mhz clock_ppb phase_ppb M m p");
        sb = board_arg(line, b, false);
        if (rate < (long)PG_RATE_MIN_HZ || rate > (long)PG_RATE_MAX_HZ || hb == 0
            || ppb < -1000000 || ppb > 1000000 || phase >= 1000000000ul || major < 0
            || major > 15 || minor < 0 || minor > 15 || patch < 0 || patch > 255)
            fail_record(line, "rate 1..1000, heartbeat > 0, |ppb| <= 1e6, phase < 1e9, version");
        memset(sb, 0, sizeof *sb);
        sb->used = true;
        sb->cfg.id = (uint8_t)b;
        sb->cfg.rate_hz = (uint16_t)rate;
        sb->cfg.heartbeat_mhz = (uint32_t)hb;
        sb->cfg.clock_ppb = (int32_t)ppb;
        sb->cfg.phase_ppb = (uint32_t)phase;
        sb->cfg.fw_major = (uint8_t)major;
        sb->cfg.fw_minor = (uint8_t)minor;
        sb->cfg.fw_patch = (uint8_t)patch;
        sb->temp_half = 50;
    } else if (strcmp(tag, "F") == 0) {
        long b, until;
        unsigned long long t;
        unsigned bits, flags;
        sim_board_t *sb;
        edge_t *e;
        if (sscanf(p, "%ld %llu %u %u %ld", &b, &t, &bits, &flags, &until) != 5)
            fail_record(line, "F board t_ns fault_bits sensor_flags reboot_until_ns|-1");
        sb = board_arg(line, b, true);
        if (sb->n_edges >= MAX_EDGES) fail_record(line, "too many fault edges");
        if (sb->n_edges && sb->edges[sb->n_edges - 1].t > t) fail_record(line, "edges in order");
        e = &sb->edges[sb->n_edges++];
        e->t = t;
        e->faults.silent = bits & 1u;
        e->faults.freeze_counter = (bits >> 1) & 1u;
        e->faults.bad_crc = (bits >> 2) & 1u;
        e->faults.bad_dlc = (bits >> 3) & 1u;
        e->faults.babble = (bits >> 4) & 1u;
        e->faults.sensor_flags = (uint8_t)(flags & PG_FLAGS_MASK);
        e->reboot_until = until;
    } else if (strcmp(tag, "G") == 0) {
        return 1;
    } else if (strcmp(tag, "S") == 0) {
        long b;
        unsigned long cap, ind;
        sim_board_t *sb;
        if (sscanf(p, "%ld %lu %lu", &b, &cap, &ind) != 3) fail_record(line, "S board cap ind");
        sb = board_arg(line, b, true);
        if (sb->count == FIFO_LEN) fail_record(line, "conversion queue full");
        sb->fifo[(sb->head + sb->count) % FIFO_LEN].cap_word = (uint32_t)cap;
        sb->fifo[(sb->head + sb->count) % FIFO_LEN].ind_word = (uint32_t)ind;
        sb->count++;
    } else if (strcmp(tag, "T") == 0) {
        long b, half;
        if (sscanf(p, "%ld %ld", &b, &half) != 2) fail_record(line, "T board half_degrees");
        board_arg(line, b, true)->temp_half = (int16_t)(half < -128 ? -128 : half > 127 ? 127 : half);
    } else if (trace_mode && strcmp(tag, "STEP") == 0) {
        unsigned long long t;
        if (!started || sscanf(p, "%llu", &t) != 1) fail_record(line, "STEP t_ns after G");
        trace_now = t;
        step_all(t);
    } else if (trace_mode && strcmp(tag, "RX") == 0) {
        unsigned long long t;
        unsigned id, flags, dlc, i;
        char hex[40] = "";
        pg_can_frame_t f;
        if (!started || sscanf(p, "%llu %x %u %u %39s", &t, &id, &flags, &dlc, hex) < 4
            || dlc > 8 || strlen(hex) < 2u * dlc)
            fail_record(line, "RX t_ns id_hex flags dlc hex after G");
        memset(&f, 0, sizeof f);
        f.id = id;
        f.flags = (uint8_t)flags;
        f.dlc = (uint8_t)dlc;
        for (i = 0; i < dlc; i++) {
            int hi = hexval(hex[2 * i]), lo = hexval(hex[2 * i + 1]);
            if (hi < 0 || lo < 0) fail_record(line, "hex bytes");
            f.data[i] = (uint8_t)(hi << 4 | lo);
        }
        trace_now = t;
        receive(&f, t);
    } else {
        fail_record(line, "unknown record");
    }
    return 0;
}

/* Non-blocking line reader on stdin. Returns -1 at end of input. */
static char inbuf[1 << 16];
static size_t inlen;

static int read_records(bool started, int *go)
{
    ssize_t n = read(STDIN_FILENO, inbuf + inlen, sizeof inbuf - 1 - inlen);
    char *start, *nl;
    if (n == 0) {
        return -1;
    }
    if (n < 0) {
        return (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) ? 0 : -1;
    }
    inlen += (size_t)n;
    inbuf[inlen] = 0;
    start = inbuf;
    while ((nl = memchr(start, '\n', inlen - (size_t)(start - inbuf))) != 0) {
        *nl = 0;
        if (handle_record(start, started || *go)) {
            *go = 1;
            start = nl + 1;
            break; /* G: the caller starts the boards before the next records */
        }
        start = nl + 1;
    }
    inlen -= (size_t)(start - inbuf);
    memmove(inbuf, start, inlen);
    if (inlen == sizeof inbuf - 1) {
        fail_record("(line)", "too long");
    }
    return 1;
}

static void print_counts(const char *what, bool period)
{
    unsigned b;
    fprintf(stderr, "%s", what);
    for (b = PG_BOARD_MIN; b <= PG_BOARD_MAX; b++) {
        if (boards[b].used) {
            fprintf(stderr, " %u:%llu", b,
                    (unsigned long long)(period ? boards[b].sent_period : boards[b].sent));
            if (period) boards[b].sent_period = 0;
        }
    }
}

static int run_trace(void)
{
    int go = 0, r;
    setvbuf(stdout, 0, _IOFBF, 1 << 16);
    do {
        r = read_records(go != 0, &go);
        if (go == 1) {
            start_boards();
            go = 2;
            /* records after G in the same read */
            while (inlen && memchr(inbuf, '\n', inlen)) {
                char *nl = memchr(inbuf, '\n', inlen);
                size_t used = (size_t)(nl - inbuf) + 1u;
                *nl = 0;
                handle_record(inbuf, true);
                inlen -= used;
                memmove(inbuf, inbuf + used, inlen);
            }
        }
    } while (r >= 0);
    fflush(stdout);
    return 0;
}

static int run_live(const char *channel, const char *hub, uint64_t duration_ns)
{
    int go = 0, r = 0, eof = 0;
    uint64_t t0, now, next_log = 1000000000ull, stale_total;
    unsigned b;
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGTERM, &sa, 0);
    sigaction(SIGINT, &sa, 0);
    signal(SIGPIPE, SIG_IGN);
    if (hub != 0) {
        bus_send = pg_canhub_send;
        bus_recv = pg_canhub_recv;
        can_fd = pg_canhub_open(hub, 5000);
        if (can_fd < 0) {
            fprintf(stderr, "proxgate-board: cannot join the can-hub at %s: %s (start one "
                            "with `proxgate can-hub --channel NAME`)\n", hub, strerror(errno));
            return 1;
        }
    } else {
        can_fd = pg_socketcan_open(channel);
        if (can_fd < 0) {
            fprintf(stderr, "proxgate-board: cannot open CAN socketcan:%s: %s\n", channel,
                    strerror(errno));
            return 1;
        }
    }
    while (!go) { /* blocking until G */
        r = read_records(false, &go);
        if (r < 0) {
            fprintf(stderr, "proxgate-board: end of stdin before the G record\n");
            return 2;
        }
    }
    fcntl(STDIN_FILENO, F_SETFL, fcntl(STDIN_FILENO, F_GETFL) | O_NONBLOCK);
    fcntl(STDOUT_FILENO, F_SETFL, fcntl(STDOUT_FILENO, F_GETFL) | O_NONBLOCK);
    start_boards();
    t0 = mono_ns();
    /* records that came with G */
    while (inlen && memchr(inbuf, '\n', inlen)) {
        char *nl = memchr(inbuf, '\n', inlen);
        size_t used = (size_t)(nl - inbuf) + 1u;
        *nl = 0;
        handle_record(inbuf, true);
        inlen -= used;
        memmove(inbuf, inbuf + used, inlen);
    }
    while (!stop_requested) {
        pg_can_frame_t f;
        uint64_t wake;
        struct pollfd fds[1];
        struct timespec ts;
        now = mono_ns() - t0;
        if (duration_ns && now >= duration_ns) {
            break;
        }
        if (!eof && read_records(true, &go) < 0) {
            eof = 1; /* the feeder is gone: keep the last conversions until told to stop */
        }
        while (bus_recv(can_fd, &f) == 1) {
            receive(&f, now);
        }
        step_all(now);
        wake = now + 20000000ull; /* at least every 20 ms */
        for (b = PG_BOARD_MIN; b <= PG_BOARD_MAX; b++) {
            sim_board_t *sb = &boards[b];
            uint64_t w, nd;
            if (!sb->used) continue;
            nd = pg_board_next_data(&sb->core);
            if (nd != PG_NEVER && nd != sb->requested && qlen + 48u < sizeof qbuf) {
                qlen += (size_t)snprintf(qbuf + qlen, sizeof qbuf - qlen, "Q %u %llu\n", b,
                                         (unsigned long long)nd);
                sb->requested = nd;
            }
            w = pg_board_next_wake(&sb->core);
            if (w < wake) wake = w;
            if (sb->next_edge < sb->n_edges && sb->edges[sb->next_edge].t < wake)
                wake = sb->edges[sb->next_edge].t;
        }
        if (qlen) {
            /* never block on a slow feeder: a request it cannot take now is dropped, and
             * that frame uses the newest conversion there is */
            ssize_t w = write(STDOUT_FILENO, qbuf, qlen);
            if (w > 0 && (size_t)w < qlen) { /* finish the cut line next turn */
                memmove(qbuf, qbuf + w, qlen - (size_t)w);
                qlen -= (size_t)w;
            } else {
                requests_dropped += w < 0;
                qlen = 0;
            }
        }
        if (now >= next_log) {
            stale_total = 0;
            for (b = PG_BOARD_MIN; b <= PG_BOARD_MAX; b++) stale_total += boards[b].stale;
            fprintf(stderr, "firmware-sim t=%llus frames/s", (unsigned long long)(now / 1000000000ull));
            print_counts("", true);
            fprintf(stderr, " commands=%llu tx_errors=%llu stale_samples=%llu impl=c\n",
                    (unsigned long long)commands, (unsigned long long)tx_errors,
                    (unsigned long long)stale_total);
            next_log += 1000000000ull;
            if (next_log <= now) next_log = now + 1000000000ull;
        }
        /* boards due within WAKE_TICK_NS share one wake-up (a frame is at most that late;
         * each board keeps its own schedule, so its mean rate is exact) */
        if (wake < now + WAKE_TICK_NS) wake = now + WAKE_TICK_NS;
        if (next_log < wake) wake = next_log;
        if (duration_ns && duration_ns < wake) wake = duration_ns;
        now = mono_ns() - t0;
        if (wake <= now) continue;
        ts.tv_sec = (time_t)((wake - now) / 1000000000ull);
        ts.tv_nsec = (long)((wake - now) % 1000000000ull);
        /* a command wakes the loop; the feeder's answers are read at the next wake-up
         * (they matter only when their frame is due) */
        fds[0].fd = can_fd;
        fds[0].events = POLLIN;
        (void)ppoll(fds, 1, &ts, 0);
    }
    now = mono_ns() - t0;
    stale_total = 0;
    for (b = PG_BOARD_MIN; b <= PG_BOARD_MAX; b++) stale_total += boards[b].stale;
    fprintf(stderr, "firmware-sim: stopped after %llu.%01llus;",
            (unsigned long long)(now / 1000000000ull),
            (unsigned long long)(now % 1000000000ull / 100000000ull));
    print_counts(" frames sent", false);
    fprintf(stderr, " commands=%llu tx_errors=%llu stale_samples=%llu requests_dropped=%llu"
                    " impl=c\n",
            (unsigned long long)commands, (unsigned long long)tx_errors,
            (unsigned long long)stale_total, (unsigned long long)requests_dropped);
    if (hub != 0) {
        pg_canhub_close(can_fd);
    } else {
        close(can_fd);
    }
    return 0;
}

static void usage(void)
{
    fprintf(stderr, "usage: proxgate-board --can CHANNEL | --hub PATH [--duration S] | --trace\n"
                    "(records on stdin: see the head of firmware/linux/proxgate_board.c)\n");
}

int main(int argc, char **argv)
{
    const char *channel = 0, *hub = 0;
    uint64_t duration_ns = 0;
    int i;
    for (i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--trace") == 0) {
            trace_mode = true;
        } else if (strcmp(argv[i], "--can") == 0 && i + 1 < argc) {
            channel = argv[++i];
        } else if (strcmp(argv[i], "--hub") == 0 && i + 1 < argc) {
            hub = argv[++i];
        } else if (strcmp(argv[i], "--duration") == 0 && i + 1 < argc) {
            char *end;
            double d = strtod(argv[++i], &end);
            if (*end != 0 || !(d > 0) || d > 1e7) {
                fprintf(stderr, "proxgate-board: --duration: expected seconds > 0, got %s\n",
                        argv[i]);
                return 2;
            }
            duration_ns = (uint64_t)(d * 1e9);
        } else {
            usage();
            return 2;
        }
    }
    if (trace_mode) {
        return run_trace();
    }
    if ((channel == 0) == (hub == 0)) {
        usage();
        return 2;
    }
    return run_live(channel, hub, duration_ns);
}
