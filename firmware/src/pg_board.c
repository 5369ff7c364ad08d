#include "pg_board.h"

#include <string.h>

#define PG_STATE_OFF 0xFFu /* held in reset: not a wire state */
#define NS_PER_S 1000000000ull

static bool due(uint64_t now, pg_due_t d)
{
    return now > d.ns || (now == d.ns && d.rem == 0);
}

static pg_due_t after(const pg_board_t *b, uint64_t t)
{
    pg_due_t d;
    d.ns = t + b->period_q;
    d.rem = b->period_r;
    return d;
}

static void set_rate(pg_board_t *b, uint16_t rate_hz)
{
    /* period = 1 / (rate * (1 + ppb 1e-9)) s = 1e18 / (rate (1e9 + ppb)) ns, kept exact */
    uint64_t den = (uint64_t)rate_hz * (uint64_t)((int64_t)NS_PER_S + b->cfg.clock_ppb);
    b->rate_hz = rate_hz;
    b->period_den = den;
    b->period_q = NS_PER_S * NS_PER_S / den;
    b->period_r = NS_PER_S * NS_PER_S % den;
}

static uint64_t heartbeat_period(const pg_board_config_t *c)
{
    /* 1 / (heartbeat (1 + ppb 1e-9)) s = 1e21 / (mHz (1e9 + ppb)) ns */
    uint64_t osc = (uint64_t)((int64_t)NS_PER_S + c->clock_ppb);
    uint64_t a = NS_PER_S * NS_PER_S / osc;
    uint64_t r = NS_PER_S * NS_PER_S % osc;
    uint64_t x = 1000u * a + 1000u * r / osc;
    return c->heartbeat_mhz ? x / c->heartbeat_mhz : PG_NEVER;
}

void pg_board_power_on(pg_board_t *b, uint64_t now)
{
    b->boots++;
    b->off = false;
    b->off_until = 0;
    b->booting = true;
    b->boot_end = now + PG_BOOT_NS;
    b->data_counter = 0;
    b->status_counter = 0;
    b->frozen_counter = 0;
    b->mode = PG_MODE_NORMAL;
    set_rate(b, b->cfg.rate_hz);
    b->error_count = 0;
    b->rebaselining = false;
    b->rb_n = 0;
    b->rb_token = 0;
    b->rb_cap = b->rb_ind = 0;
    b->next_data.ns = PG_NEVER;
    b->next_data.rem = 0;
    b->last_data_t = now;
    b->next_hb = now;
    b->next_babble = PG_NEVER;
    b->have_last_data = false;
    b->have_last_state = false;
}

void pg_board_init(pg_board_t *b, const pg_board_config_t *cfg, const pg_can_if_t *can,
                   const pg_frontend_if_t *fe, uint64_t now)
{
    memset(b, 0, sizeof *b);
    b->cfg = *cfg;
    if (b->cfg.rate_hz < PG_RATE_MIN_HZ) {
        b->cfg.rate_hz = PG_RATE_MIN_HZ;
    } else if (b->cfg.rate_hz > PG_RATE_MAX_HZ) {
        b->cfg.rate_hz = PG_RATE_MAX_HZ;
    }
    b->can = *can;
    b->fe = *fe;
    b->hb_period_ns = heartbeat_period(&b->cfg);
    pg_board_power_on(b, now);
}

uint8_t pg_board_state(const pg_board_t *b)
{
    if (b->off) {
        return PG_STATE_OFF;
    }
    if (b->booting) {
        return PG_STATE_BOOT;
    }
    if (b->mode == PG_MODE_STANDBY) {
        return PG_STATE_STANDBY;
    }
    if (b->faults.sensor_flags) {
        return PG_STATE_FAULT;
    }
    return PG_STATE_OPERATIONAL;
}

static void emit(pg_board_t *b, const pg_can_frame_t *f)
{
    if (b->faults.silent) {
        b->stats.dropped_silent++;
        return;
    }
    if (b->can.send(b->can.ctx, f) < 0) {
        b->stats.tx_errors++;
    }
}

static void count_error(pg_board_t *b)
{
    if (b->error_count < UINT32_MAX) {
        b->error_count++;
    }
}

static void send_status(pg_board_t *b, uint64_t now, uint8_t state)
{
    pg_status_t s;
    pg_can_frame_t f;
    int16_t t = b->fe.temperature_half_c(b->fe.ctx);
    s.counter = b->status_counter;
    s.state = state;
    s.fw_major = b->cfg.fw_major;
    s.fw_minor = b->cfg.fw_minor;
    s.fw_patch = b->cfg.fw_patch;
    s.temperature_half_c = (int8_t)(t < -128 ? -128 : t > 127 ? 127 : t);
    s.error_count = (uint8_t)(b->error_count > 255u ? 255u : b->error_count);
    s.mode = b->mode;
    s.rate_hz = b->rate_hz > PG_RATE_MAX_HZ ? PG_RATE_MAX_HZ : b->rate_hz;
    pg_encode_status(&f, b->cfg.id, &s);
    b->status_counter = pg_e2e_counter_next(b->status_counter);
    b->next_hb = now + b->hb_period_ns;
    b->stats.status++;
    emit(b, &f);
}

static void send_ack(pg_board_t *b, uint8_t command, uint8_t result, uint32_t value,
                     uint8_t token, uint32_t value2)
{
    pg_ack_t a;
    pg_can_frame_t f;
    a.token = token;
    a.command = command;
    a.result = result;
    a.value = value;
    a.value2 = value2;
    pg_encode_ack(&f, b->cfg.id, &a);
    b->stats.ack++;
    emit(b, &f);
}

/* sum / n rounded half to even (Python's round, as firmware_sim/board.py) */
static uint32_t mean_rounded(uint32_t sum, uint32_t n)
{
    uint32_t q = sum / n, r = sum % n;
    if (2u * r > n || (2u * r == n && (q & 1u))) {
        q++;
    }
    return q;
}

static uint32_t fe_raw(uint32_t data, unsigned shift, uint32_t max)
{
    /* the front ends are sized for DATA < 2^26 (docs/protocol.md); beyond, saturate */
    return data > 0x3FFFFFFul ? max : data >> shift;
}

static void send_data(pg_board_t *b)
{
    pg_fe_sample_t s;
    pg_data_t d;
    pg_can_frame_t f;
    uint8_t flags = 0;
    uint32_t cap, ind;
    b->fe.read(b->fe.ctx, &s);
    cap = fe_raw(s.cap_word & PG_FE_DATA_MASK, 6, 0xFFFFFu);
    ind = fe_raw(s.ind_word & PG_FE_DATA_MASK, 4, 0x3FFFFFu);
    if (s.cap_word & PG_FE_CAP_ERR_WD) flags |= PG_FLAG_CAP_WATCHDOG;
    if (s.cap_word & PG_FE_CAP_ERR_AW) flags |= PG_FLAG_CAP_AMPLITUDE;
    if (s.ind_word & PG_FE_IND_ERR_UR) flags |= PG_FLAG_IND_UNDER_RANGE;
    if (s.ind_word & PG_FE_IND_ERR_OR) flags |= PG_FLAG_IND_OVER_RANGE;
    if (s.ind_word & PG_FE_IND_ERR_WD) flags |= PG_FLAG_IND_WATCHDOG;
    if (s.ind_word & PG_FE_IND_ERR_AE) flags |= PG_FLAG_IND_AMPLITUDE;
    flags |= b->faults.sensor_flags;
    if (b->mode == PG_MODE_CAP_ONLY) {
        ind = 0;
        flags &= PG_CAP_ERROR_FLAGS;
    } else if (b->mode == PG_MODE_IND_ONLY) {
        cap = 0;
        flags &= PG_IND_ERROR_FLAGS;
    }
    if (flags) {
        count_error(b);
    }
    d.counter = b->faults.freeze_counter ? b->frozen_counter : b->data_counter;
    b->data_counter = pg_e2e_counter_next(b->data_counter);
    d.flags = flags;
    d.mode = b->mode;
    d.cap_raw = cap;
    d.ind_raw = ind;
    pg_encode_data(&f, b->cfg.id, &d);
    if (b->faults.bad_crc) {
        f.data[0] ^= 0x5Au;
    }
    if (b->faults.bad_dlc) {
        f.dlc = 7;
    }
    b->last_data = f;
    b->have_last_data = true;
    b->stats.data++;
    emit(b, &f);
    if (b->rebaselining) {
        b->rb_cap += cap;
        b->rb_ind += ind;
        b->rb_n++;
        if (b->rb_n >= PG_REBASELINE_SAMPLES) {
            b->rebaselining = false;
            send_ack(b, PG_CMD_REBASELINE, PG_RESULT_OK, mean_rounded(b->rb_cap, b->rb_n),
                     b->rb_token, mean_rounded(b->rb_ind, b->rb_n));
        }
    }
}

void pg_board_step(pg_board_t *b, uint64_t now)
{
    uint8_t state;
    if (b->off) {
        if (now < b->off_until) {
            b->rebaselining = false;
            return;
        }
        pg_board_power_on(b, now);
    }
    if (b->booting && now >= b->boot_end) {
        uint64_t x = (uint64_t)b->cfg.phase_ppb * NS_PER_S; /* phase x period */
        b->booting = false;
        b->next_data.ns = now + x / b->period_den;
        b->next_data.rem = x % b->period_den;
        b->last_data_t = now;
    }
    state = pg_board_state(b);
    if (!b->have_last_state || state != b->last_state || now >= b->next_hb) {
        b->last_state = state;
        b->have_last_state = true;
        send_status(b, now, state);
    }
    if (!b->booting && b->mode != PG_MODE_STANDBY && due(now, b->next_data)) {
        send_data(b);
        b->last_data_t = now;
        b->next_data.ns += b->period_q;
        b->next_data.rem += b->period_r;
        if (b->next_data.rem >= b->period_den) {
            b->next_data.rem -= b->period_den;
            b->next_data.ns++;
        }
        if (due(now, b->next_data)) { /* fell behind: resynchronise, no burst */
            b->next_data = after(b, now);
        }
    }
    if (b->faults.babble && now >= b->next_babble && b->have_last_data) {
        unsigned n = 0;
        while (now >= b->next_babble && n < PG_BABBLE_MAX_PER_STEP) {
            emit(b, &b->last_data);
            b->next_babble += PG_BABBLE_PERIOD_NS;
            n++;
        }
        if (b->next_babble <= now) {
            b->next_babble = now + PG_BABBLE_PERIOD_NS;
        }
        b->stats.babble += n;
    } else if (b->faults.babble && !b->have_last_data) {
        b->next_babble = now + PG_BABBLE_PERIOD_NS;
    }
}

void pg_board_receive(pg_board_t *b, const pg_can_frame_t *f, uint64_t now)
{
    pg_command_t c;
    uint8_t state;
    if (f->id != PG_ID_COMMAND_BASE + b->cfg.id || (f->flags & (PG_CAN_EXT | PG_CAN_ERR))) {
        return;
    }
    if (b->off && now < b->off_until) {
        return; /* resetting: nothing is heard */
    }
    if (pg_frame_check(f, 0, 0) != PG_OK) {
        count_error(b); /* not acknowledged: its token cannot be trusted */
        return;
    }
    pg_decode_command(f, &c);
    if (b->booting || b->rebaselining) {
        send_ack(b, c.command, PG_RESULT_BUSY, 0, c.token, 0);
    } else if (c.command == PG_CMD_REBASELINE) {
        if (b->mode == PG_MODE_STANDBY) {
            count_error(b);
            send_ack(b, c.command, PG_RESULT_BAD_VALUE, 0, c.token, 0);
        } else {
            b->rebaselining = true;
            b->rb_n = 0;
            b->rb_cap = b->rb_ind = 0;
            b->rb_token = c.token;
        }
    } else if (c.command == PG_CMD_SET_MODE) {
        if (c.value <= PG_MODE_STANDBY) {
            b->mode = (uint8_t)c.value;
            send_ack(b, c.command, PG_RESULT_OK, c.value, c.token, 0);
        } else {
            count_error(b);
            send_ack(b, c.command, PG_RESULT_BAD_VALUE, b->mode, c.token, 0);
        }
    } else if (c.command == PG_CMD_SET_RATE) {
        if (c.value >= PG_RATE_MIN_HZ && c.value <= PG_RATE_MAX_HZ) {
            pg_due_t n;
            set_rate(b, (uint16_t)c.value);
            n = after(b, b->last_data_t);
            if (due(now, n)) {
                n.ns = now;
                n.rem = 0;
            }
            b->next_data = n;
            send_ack(b, c.command, PG_RESULT_OK, c.value, c.token, 0);
        } else {
            count_error(b);
            send_ack(b, c.command, PG_RESULT_BAD_VALUE, b->rate_hz, c.token, 0);
        }
    } else {
        count_error(b);
        send_ack(b, c.command, PG_RESULT_UNKNOWN_COMMAND, 0, c.token, 0);
    }
    state = pg_board_state(b);
    if ((!b->have_last_state || state != b->last_state) && !b->booting) {
        b->last_state = state;
        b->have_last_state = true;
        send_status(b, now, state);
    }
}

uint64_t pg_board_next_data(const pg_board_t *b)
{
    if (b->off || b->booting || b->mode == PG_MODE_STANDBY) {
        return PG_NEVER;
    }
    return b->next_data.ns + (b->next_data.rem ? 1u : 0u);
}

uint64_t pg_board_next_wake(const pg_board_t *b)
{
    uint64_t w;
    if (b->off) {
        return b->off_until;
    }
    w = b->next_hb;
    if (b->booting) {
        if (b->boot_end < w) {
            w = b->boot_end;
        }
    } else if (pg_board_next_data(b) < w) {
        w = pg_board_next_data(b);
    }
    if (b->faults.babble && b->next_babble < w) {
        w = b->next_babble;
    }
    return w;
}

void pg_board_poll(pg_board_t *b, const pg_time_if_t *time)
{
    pg_can_frame_t f;
    uint64_t now = time->now_ns(time->ctx);
    while (b->can.recv(b->can.ctx, &f) == 1) {
        pg_board_receive(b, &f, now);
    }
    pg_board_step(b, now);
}

void pg_board_set_faults(pg_board_t *b, const pg_faults_t *f, uint64_t now)
{
    bool was_babbling = b->faults.babble;
    b->faults = *f;
    b->faults.sensor_flags &= PG_FLAGS_MASK;
    if (b->faults.freeze_counter && !b->was_frozen) {
        b->frozen_counter = pg_e2e_counter_prev(b->data_counter);
    }
    b->was_frozen = b->faults.freeze_counter;
    if (b->faults.babble && !was_babbling) {
        b->next_babble = now;
    }
}

void pg_board_hold_reset(pg_board_t *b, uint64_t until)
{
    b->off = true;
    b->off_until = until;
}
