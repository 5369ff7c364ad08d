/* proxgate frames: encode (board side) and check/decode (any receiver), with the
 * cantools-generated pack/unpack of protocol/proxgate.dbc (firmware/gen/) and the E2E
 * protection of pg_e2e.h. Integer arithmetic only. */
#ifndef PG_FRAME_H
#define PG_FRAME_H

#include <stdbool.h>
#include <stdint.h>

#include "pg_e2e.h"

#define PG_CAN_EXT 0x1u /* extended (29-bit) id */
#define PG_CAN_RTR 0x2u /* remote frame */
#define PG_CAN_ERR 0x4u /* error frame */

typedef struct {
    uint32_t id;
    uint8_t dlc; /* bytes in data, 0..8 */
    uint8_t flags; /* PG_CAN_* */
    uint8_t data[8];
} pg_can_frame_t;

/* Why a frame is not a valid proxgate frame (codec.REASONS in this order, after OK). */
enum pg_reason { PG_OK = 0, PG_R_UNKNOWN_ID, PG_R_EXTENDED_ID, PG_R_REMOTE_FRAME,
                 PG_R_ERROR_FRAME, PG_R_DLC, PG_R_CRC, PG_R_BAD_VALUE };

/* Sensor error flags of a data frame (bits 12..17 of PgData, in this order). */
#define PG_FLAG_CAP_WATCHDOG 0x01u
#define PG_FLAG_CAP_AMPLITUDE 0x02u
#define PG_FLAG_IND_UNDER_RANGE 0x04u
#define PG_FLAG_IND_OVER_RANGE 0x08u
#define PG_FLAG_IND_WATCHDOG 0x10u
#define PG_FLAG_IND_AMPLITUDE 0x20u
#define PG_FLAGS_MASK 0x3Fu
#define PG_CAP_ERROR_FLAGS (PG_FLAG_CAP_WATCHDOG | PG_FLAG_CAP_AMPLITUDE)
#define PG_IND_ERROR_FLAGS (PG_FLAGS_MASK & ~PG_CAP_ERROR_FLAGS)

typedef struct {
    uint8_t counter, flags, mode;
    uint32_t cap_raw, ind_raw;
} pg_data_t;

typedef struct {
    uint8_t counter, state, fw_major, fw_minor, fw_patch;
    int8_t temperature_half_c; /* 0.5 degC per count */
    uint8_t error_count, mode;
    uint16_t rate_hz;
} pg_status_t;

typedef struct {
    uint8_t token, command;
    uint32_t value;
} pg_command_t;

typedef struct {
    uint8_t token, command, result;
    uint32_t value, value2;
} pg_ack_t;

/* Encoders: the frame of `board`, sealed (CRC in byte 0), DLC 8. Values wider than their
 * field are the caller's error; they are masked to the field, never spill over. */
void pg_encode_data(pg_can_frame_t *f, uint8_t board, const pg_data_t *d);
void pg_encode_status(pg_can_frame_t *f, uint8_t board, const pg_status_t *s);
void pg_encode_command(pg_can_frame_t *f, uint8_t board, const pg_command_t *c);
void pg_encode_ack(pg_can_frame_t *f, uint8_t board, const pg_ack_t *a);

/* The checks of codec.decode (id, flags, DLC, CRC, field codes), in its order; `kind` and
 * `board` are set when the id is a proxgate id. */
enum pg_reason pg_frame_check(const pg_can_frame_t *f, enum pg_kind *kind, uint8_t *board);
/* Unpack a frame that passed pg_frame_check as its kind. */
void pg_decode_data(const pg_can_frame_t *f, pg_data_t *d);
void pg_decode_status(const pg_can_frame_t *f, pg_status_t *s);
void pg_decode_command(const pg_can_frame_t *f, pg_command_t *c);
void pg_decode_ack(const pg_can_frame_t *f, pg_ack_t *a);

#endif
