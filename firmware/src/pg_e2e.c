#include "pg_e2e.h"

enum pg_kind pg_e2e_kind(uint32_t can_id, uint8_t *board)
{
    static const uint32_t bases[4] = {PG_ID_DATA_BASE, PG_ID_STATUS_BASE, PG_ID_COMMAND_BASE,
                                      PG_ID_ACK_BASE};
    unsigned k;
    for (k = 0; k < 4u; k++) {
        if (can_id >= bases[k] + PG_BOARD_MIN && can_id <= bases[k] + PG_BOARD_MAX) {
            if (board != 0) {
                *board = (uint8_t)(can_id - bases[k]);
            }
            return (enum pg_kind)k;
        }
    }
    return PG_KIND_NONE;
}

uint16_t pg_e2e_data_id(uint32_t can_id)
{
    if (can_id > PG_ID_DATA_BASE && can_id <= PG_ID_DATA_BASE + PG_BOARD_MAX) {
        return (uint16_t)(can_id - PG_ID_DATA_BASE);
    }
    return (uint16_t)can_id;
}

static uint8_t crc_byte(uint8_t c, uint8_t b)
{
    unsigned i;
    c ^= b;
    for (i = 0; i < 8u; i++) {
        c = (c & 0x80u) ? (uint8_t)((uint8_t)(c << 1) ^ PG_E2E_CRC_POLY) : (uint8_t)(c << 1);
    }
    return c;
}

uint8_t pg_e2e_crc(uint16_t data_id, const uint8_t *bytes, unsigned n)
{
    uint8_t c = (uint8_t)PG_E2E_CRC_INIT;
    unsigned i;
    c = crc_byte(c, (uint8_t)(data_id & 0xFFu));
    c = crc_byte(c, (uint8_t)(data_id >> 8));
    for (i = 0; i < n; i++) {
        c = crc_byte(c, bytes[i]);
    }
    return (uint8_t)(c ^ PG_E2E_CRC_XOR_OUT);
}

void pg_e2e_seal(uint32_t can_id, uint8_t data[PG_FRAME_LEN])
{
    data[0] = pg_e2e_crc(pg_e2e_data_id(can_id), data + 1, PG_FRAME_LEN - 1u);
}

bool pg_e2e_check(uint32_t can_id, const uint8_t data[PG_FRAME_LEN])
{
    return data[0] == pg_e2e_crc(pg_e2e_data_id(can_id), data + 1, PG_FRAME_LEN - 1u);
}

uint8_t pg_e2e_counter_next(uint8_t counter)
{
    return (uint8_t)((counter + 1u) % PG_E2E_COUNTER_MODULO);
}

uint8_t pg_e2e_counter_prev(uint8_t counter)
{
    return (uint8_t)((counter + PG_E2E_COUNTER_MODULO - 1u) % PG_E2E_COUNTER_MODULO);
}
