/* The board core's three hardware interfaces (docs/firmware_sim.md, "Porting"). A port
 * fills these structs with its own functions; `ctx` is passed back unchanged. */
#ifndef PG_HAL_H
#define PG_HAL_H

#include <stdint.h>

#include "pg_frame.h"

/* CAN controller. send: queue one frame, 0 on success, < 0 if refused (counted as a
 * transmit error, never retried: the next frame carries fresher data). recv: 1 and the
 * frame if one is waiting, else 0; never blocks. */
typedef struct {
    int (*send)(void *ctx, const pg_can_frame_t *f);
    int (*recv)(void *ctx, pg_can_frame_t *f);
    void *ctx;
} pg_can_if_t;

/* Monotonic time since power-on in nanoseconds (the board's own oscillator). */
typedef struct {
    uint64_t (*now_ns)(void *ctx);
    void *ctx;
} pg_time_if_t;

/* One conversion of both channels, as the converters' drivers read it: the DATA_MSB and
 * DATA_LSB registers of the channel as one word, (MSB << 16) | LSB.
 *   cap (FDC2214 DATA_CHx): bit 29 ERR_WD, bit 28 ERR_AW, bits 27..0 DATA
 *   ind (LDC1614 DATA_MSB_CHx): bit 31 ERR_UR, bit 30 ERR_OR, bit 29 ERR_WD, bit 28 ERR_AE,
 *   bits 27..0 DATA */
typedef struct {
    uint32_t cap_word;
    uint32_t ind_word;
} pg_fe_sample_t;

#define PG_FE_CAP_ERR_WD (1ul << 29)
#define PG_FE_CAP_ERR_AW (1ul << 28)
#define PG_FE_IND_ERR_UR (1ul << 31)
#define PG_FE_IND_ERR_OR (1ul << 30)
#define PG_FE_IND_ERR_WD (1ul << 29)
#define PG_FE_IND_ERR_AE (1ul << 28)
#define PG_FE_DATA_MASK 0x0FFFFFFFul

/* Sensor front end. read: the latest conversion (called once per data frame).
 * temperature_half_c: the board temperature next to the front ends, 0.5 degC per count
 * (what the status frame carries; a port converts its sensor's reading). */
typedef struct {
    void (*read)(void *ctx, pg_fe_sample_t *s);
    int16_t (*temperature_half_c)(void *ctx);
    void *ctx;
} pg_frontend_if_t;

#endif
