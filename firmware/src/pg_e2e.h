/* End-to-end protection of proxgate frames (docs/protocol.md, "Integrity"): the CAN ids,
 * the CRC, the Data ID and the alive counter, in this one module and driven by the
 * constants below, so that a change of the protection is a change here (and of
 * protocol/proxgate.dbc for the ids); tests/test_firmware_c.py checks every constant and
 * every frame of protocol/test_vectors.json against it. */
#ifndef PG_E2E_H
#define PG_E2E_H

#include <stdbool.h>
#include <stdint.h>

#include "proxgate.h" /* cantools, from protocol/proxgate.dbc: the base ids */

/* Frame ids: base + board, board 1..15 (the DBC holds each message at its base id). */
#define PG_ID_DATA_BASE PROXGATE_PG_DATA_FRAME_ID
#define PG_ID_STATUS_BASE PROXGATE_PG_STATUS_FRAME_ID
#define PG_ID_COMMAND_BASE PROXGATE_PG_COMMAND_FRAME_ID
#define PG_ID_ACK_BASE PROXGATE_PG_ACK_FRAME_ID
#define PG_BOARD_MIN 1u
#define PG_BOARD_MAX 15u
#define PG_FRAME_LEN 8u

/* CRC-8 SAE J1850 as AUTOSAR E2E Profile 1 computes it (start 0x00, no final XOR, no
 * reflection; protocol/codec.py). Input: the Data ID
 * low byte, the Data ID high byte, then bytes 1..7 of the frame; the CRC is byte 0. */
#define PG_E2E_CRC_POLY 0x1Du
#define PG_E2E_CRC_INIT 0x00u
#define PG_E2E_CRC_XOR_OUT 0x00u
/* Alive counter of data and status frames: 0 .. PG_E2E_COUNTER_MODULO - 1, +1 per frame. */
#define PG_E2E_COUNTER_MODULO 15u

enum pg_kind { PG_KIND_NONE = -1, PG_KIND_DATA = 0, PG_KIND_STATUS, PG_KIND_COMMAND,
               PG_KIND_ACK };

/* The kind and board of a standard id, PG_KIND_NONE if it is not a proxgate id. */
enum pg_kind pg_e2e_kind(uint32_t can_id, uint8_t *board);
/* The Data ID of a frame: the board id for data frames, the CAN id for the others. */
uint16_t pg_e2e_data_id(uint32_t can_id);
/* CRC over the Data ID then n bytes. */
uint8_t pg_e2e_crc(uint16_t data_id, const uint8_t *bytes, unsigned n);
/* Writes byte 0 of an 8-byte frame of this id. */
void pg_e2e_seal(uint32_t can_id, uint8_t data[PG_FRAME_LEN]);
/* Whether byte 0 of an 8-byte frame of this id is its CRC. */
bool pg_e2e_check(uint32_t can_id, const uint8_t data[PG_FRAME_LEN]);
uint8_t pg_e2e_counter_next(uint8_t counter);
uint8_t pg_e2e_counter_prev(uint8_t counter);

#endif
