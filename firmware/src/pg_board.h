/* The firmware of one proximity board: boot -> operational (or standby) -> fault states,
 * data frames at their rate, heartbeats, commands and their acknowledgements
 * (docs/protocol.md), the behaviour of firmware_sim/board.py frame for frame.
 *
 * A pure core: time is an argument (nanoseconds since power-on), frames go out through
 * the CAN interface as they are made, samples come from the front-end interface. No
 * dynamic memory, no floating point. The fault hooks (pg_board_set_faults,
 * pg_board_hold_reset) are for simulation and stay unused on hardware. */
#ifndef PG_BOARD_H
#define PG_BOARD_H

#include <stdbool.h>
#include <stdint.h>

#include "pg_hal.h"

#define PG_BOOT_NS 100000000ull /* from reset to the first data frame */
#define PG_REBASELINE_SAMPLES 16u
#define PG_RATE_MIN_HZ 1u
#define PG_RATE_MAX_HZ 1000u
#define PG_BABBLE_PERIOD_NS 500000ull /* 2000 frames/s (firmware_sim/faults.py BABBLE_HZ) */
#define PG_BABBLE_MAX_PER_STEP 50u
#define PG_NEVER UINT64_MAX

/* Wire codes (from the DBC's value tables). */
#define PG_STATE_BOOT PROXGATE_PG_STATUS_STATE_BOOT_CHOICE
#define PG_STATE_OPERATIONAL PROXGATE_PG_STATUS_STATE_OPERATIONAL_CHOICE
#define PG_STATE_STANDBY PROXGATE_PG_STATUS_STATE_STANDBY_CHOICE
#define PG_STATE_FAULT PROXGATE_PG_STATUS_STATE_FAULT_CHOICE
#define PG_MODE_NORMAL PROXGATE_PG_DATA_MODE_NORMAL_CHOICE
#define PG_MODE_CAP_ONLY PROXGATE_PG_DATA_MODE_CAP_ONLY_CHOICE
#define PG_MODE_IND_ONLY PROXGATE_PG_DATA_MODE_IND_ONLY_CHOICE
#define PG_MODE_STANDBY PROXGATE_PG_DATA_MODE_STANDBY_CHOICE
#define PG_CMD_REBASELINE PROXGATE_PG_COMMAND_COMMAND_REBASELINE_CHOICE
#define PG_CMD_SET_MODE PROXGATE_PG_COMMAND_COMMAND_SET_MODE_CHOICE
#define PG_CMD_SET_RATE PROXGATE_PG_COMMAND_COMMAND_SET_RATE_CHOICE
#define PG_RESULT_OK PROXGATE_PG_ACK_RESULT_OK_CHOICE
#define PG_RESULT_BAD_VALUE PROXGATE_PG_ACK_RESULT_BAD_VALUE_CHOICE
#define PG_RESULT_BUSY PROXGATE_PG_ACK_RESULT_BUSY_CHOICE
#define PG_RESULT_UNKNOWN_COMMAND PROXGATE_PG_ACK_RESULT_UNKNOWN_COMMAND_CHOICE

typedef struct {
    uint8_t id; /* board id 1..15 */
    uint16_t rate_hz; /* data rate after boot */
    uint32_t heartbeat_mhz; /* heartbeat rate, millihertz */
    /* Simulation only (0 on hardware): the oscillator's error against the bus' time base
     * (ppb; each period is 1e9 / (1e9 + clock_ppb) of nominal), and the data slot's phase
     * after boot (a fraction of a period, 1e-9 units) so that boards do not all send at
     * once. */
    int32_t clock_ppb;
    uint32_t phase_ppb;
    uint8_t fw_major, fw_minor, fw_patch;
} pg_board_config_t;

/* Faults a simulated board shows while set (firmware_sim/faults.py). */
typedef struct {
    bool silent, freeze_counter, bad_crc, bad_dlc, babble;
    uint8_t sensor_flags; /* PG_FLAG_* raised in every data frame; state fault */
} pg_faults_t;

/* A schedule instant: ns plus rem/den of a ns (periods are exact rationals). */
typedef struct {
    uint64_t ns;
    uint64_t rem;
} pg_due_t;

typedef struct {
    uint64_t data, status, ack, babble, dropped_silent, tx_errors;
} pg_board_stats_t;

typedef struct {
    pg_board_config_t cfg;
    pg_can_if_t can;
    pg_frontend_if_t fe;
    pg_faults_t faults;
    bool was_frozen;
    uint8_t frozen_counter;
    bool off;
    uint64_t off_until;
    uint32_t boots;
    /* from power-on */
    bool booting;
    uint64_t boot_end;
    uint8_t data_counter, status_counter, mode, last_state;
    bool have_last_state;
    uint16_t rate_hz;
    uint64_t period_q, period_r, period_den; /* data period = q + r/den ns */
    uint64_t hb_period_ns;
    uint32_t error_count;
    bool rebaselining;
    uint8_t rb_n, rb_token;
    uint32_t rb_cap, rb_ind;
    pg_due_t next_data;
    uint64_t last_data_t, next_hb, next_babble;
    bool have_last_data;
    pg_can_frame_t last_data;
    pg_board_stats_t stats;
} pg_board_t;

/* Configure and power on at `now`. */
void pg_board_init(pg_board_t *b, const pg_board_config_t *cfg, const pg_can_if_t *can,
                   const pg_frontend_if_t *fe, uint64_t now);
/* Reset: counters, mode, rate, error count as after power-on (faults are kept). */
void pg_board_power_on(pg_board_t *b, uint64_t now);
/* Send what is due at `now`. */
void pg_board_step(pg_board_t *b, uint64_t now);
/* Handle a frame from the bus (commands to this board; anything else is ignored). */
void pg_board_receive(pg_board_t *b, const pg_can_frame_t *f, uint64_t now);
/* The earliest time at which pg_board_step can send or change state. */
uint64_t pg_board_next_wake(const pg_board_t *b);
/* When the next data frame is due (PG_NEVER if none is scheduled): a front end may start
 * its conversion for it. */
uint64_t pg_board_next_data(const pg_board_t *b);
uint8_t pg_board_state(const pg_board_t *b);
/* One turn of a main loop: every waiting frame received, then pg_board_step. */
void pg_board_poll(pg_board_t *b, const pg_time_if_t *time);

/* Simulation hooks. */
void pg_board_set_faults(pg_board_t *b, const pg_faults_t *f, uint64_t now);
/* Held in reset (silent, deaf) until `until`, then powers on. */
void pg_board_hold_reset(pg_board_t *b, uint64_t until);

#endif
