#include "pg_frame.h"

#include <string.h>

#include "proxgate.h"

static void seal(pg_can_frame_t *f, uint32_t id)
{
    f->id = id;
    f->dlc = PG_FRAME_LEN;
    f->flags = 0;
    f->data[0] = 0;
    pg_e2e_seal(id, f->data);
}

void pg_encode_data(pg_can_frame_t *f, uint8_t board, const pg_data_t *d)
{
    struct proxgate_pg_data_t m;
    proxgate_pg_data_init(&m);
    m.counter = (uint8_t)(d->counter & 0xFu);
    m.cap_watchdog = (uint8_t)((d->flags >> 0) & 1u);
    m.cap_amplitude = (uint8_t)((d->flags >> 1) & 1u);
    m.ind_under_range = (uint8_t)((d->flags >> 2) & 1u);
    m.ind_over_range = (uint8_t)((d->flags >> 3) & 1u);
    m.ind_watchdog = (uint8_t)((d->flags >> 4) & 1u);
    m.ind_amplitude = (uint8_t)((d->flags >> 5) & 1u);
    m.mode = (uint8_t)(d->mode & 3u);
    m.cap_raw = d->cap_raw & 0xFFFFFu;
    m.ind_raw = d->ind_raw & 0x3FFFFFu;
    memset(f->data, 0, sizeof f->data);
    (void)proxgate_pg_data_pack(f->data, &m, PG_FRAME_LEN);
    seal(f, PG_ID_DATA_BASE + board);
}

void pg_encode_status(pg_can_frame_t *f, uint8_t board, const pg_status_t *s)
{
    struct proxgate_pg_status_t m;
    proxgate_pg_status_init(&m);
    m.counter = (uint8_t)(s->counter & 0xFu);
    m.state = (uint8_t)(s->state & 0xFu);
    m.fw_major = (uint8_t)(s->fw_major & 0xFu);
    m.fw_minor = (uint8_t)(s->fw_minor & 0xFu);
    m.fw_patch = s->fw_patch;
    m.temperature = s->temperature_half_c;
    m.error_count = s->error_count;
    m.mode = (uint8_t)(s->mode & 3u);
    m.rate_hz = (uint16_t)(s->rate_hz & 0x3FFu);
    memset(f->data, 0, sizeof f->data);
    (void)proxgate_pg_status_pack(f->data, &m, PG_FRAME_LEN);
    seal(f, PG_ID_STATUS_BASE + board);
}

void pg_encode_command(pg_can_frame_t *f, uint8_t board, const pg_command_t *c)
{
    struct proxgate_pg_command_t m;
    proxgate_pg_command_init(&m);
    m.token = c->token;
    m.command = (uint8_t)(c->command & 0xFu);
    m.value = c->value;
    memset(f->data, 0, sizeof f->data);
    (void)proxgate_pg_command_pack(f->data, &m, PG_FRAME_LEN);
    seal(f, PG_ID_COMMAND_BASE + board);
}

void pg_encode_ack(pg_can_frame_t *f, uint8_t board, const pg_ack_t *a)
{
    struct proxgate_pg_ack_t m;
    proxgate_pg_ack_init(&m);
    m.token = a->token;
    m.command = (uint8_t)(a->command & 0xFu);
    m.result = (uint8_t)(a->result & 3u);
    m.value = a->value & 0xFFFFFu;
    m.value2 = a->value2 & 0x3FFFFFu;
    memset(f->data, 0, sizeof f->data);
    (void)proxgate_pg_ack_pack(f->data, &m, PG_FRAME_LEN);
    seal(f, PG_ID_ACK_BASE + board);
}

static bool state_known(uint8_t s)
{
    return s == PROXGATE_PG_STATUS_STATE_BOOT_CHOICE
        || s == PROXGATE_PG_STATUS_STATE_STOPPED_CHOICE
        || s == PROXGATE_PG_STATUS_STATE_OPERATIONAL_CHOICE
        || s == PROXGATE_PG_STATUS_STATE_STANDBY_CHOICE
        || s == PROXGATE_PG_STATUS_STATE_FAULT_CHOICE;
}

enum pg_reason pg_frame_check(const pg_can_frame_t *f, enum pg_kind *kind, uint8_t *board)
{
    enum pg_kind k;
    uint8_t b = 0;
    if (f->flags & PG_CAN_ERR) {
        return PG_R_ERROR_FRAME;
    }
    if (f->flags & PG_CAN_RTR) {
        return PG_R_REMOTE_FRAME;
    }
    if (f->flags & PG_CAN_EXT) {
        return PG_R_EXTENDED_ID;
    }
    k = pg_e2e_kind(f->id, &b);
    if (kind != 0) {
        *kind = k;
    }
    if (board != 0) {
        *board = b;
    }
    if (k == PG_KIND_NONE) {
        return PG_R_UNKNOWN_ID;
    }
    if (f->dlc != PG_FRAME_LEN) {
        return PG_R_DLC;
    }
    if (!pg_e2e_check(f->id, f->data)) {
        return PG_R_CRC;
    }
    if (k == PG_KIND_DATA) {
        pg_data_t d;
        pg_decode_data(f, &d);
        if (d.mode == PROXGATE_PG_DATA_MODE_STANDBY_CHOICE) {
            return PG_R_BAD_VALUE; /* a board in standby sends no data */
        }
    } else if (k == PG_KIND_STATUS) {
        pg_status_t s;
        pg_decode_status(f, &s);
        if (!state_known(s.state)) {
            return PG_R_BAD_VALUE;
        }
    }
    return PG_OK;
}

void pg_decode_data(const pg_can_frame_t *f, pg_data_t *d)
{
    struct proxgate_pg_data_t m;
    (void)proxgate_pg_data_unpack(&m, f->data, PG_FRAME_LEN);
    d->counter = m.counter;
    d->flags = (uint8_t)(m.cap_watchdog | m.cap_amplitude << 1 | m.ind_under_range << 2
                         | m.ind_over_range << 3 | m.ind_watchdog << 4 | m.ind_amplitude << 5);
    d->mode = m.mode;
    d->cap_raw = m.cap_raw;
    d->ind_raw = m.ind_raw;
}

void pg_decode_status(const pg_can_frame_t *f, pg_status_t *s)
{
    struct proxgate_pg_status_t m;
    (void)proxgate_pg_status_unpack(&m, f->data, PG_FRAME_LEN);
    s->counter = m.counter;
    s->state = m.state;
    s->fw_major = m.fw_major;
    s->fw_minor = m.fw_minor;
    s->fw_patch = m.fw_patch;
    s->temperature_half_c = m.temperature;
    s->error_count = m.error_count;
    s->mode = m.mode;
    s->rate_hz = m.rate_hz;
}

void pg_decode_command(const pg_can_frame_t *f, pg_command_t *c)
{
    struct proxgate_pg_command_t m;
    (void)proxgate_pg_command_unpack(&m, f->data, PG_FRAME_LEN);
    c->token = m.token;
    c->command = m.command;
    c->value = m.value;
}

void pg_decode_ack(const pg_can_frame_t *f, pg_ack_t *a)
{
    struct proxgate_pg_ack_t m;
    (void)proxgate_pg_ack_unpack(&m, f->data, PG_FRAME_LEN);
    a->token = m.token;
    a->command = m.command;
    a->result = m.result;
    a->value = m.value;
    a->value2 = m.value2;
}
