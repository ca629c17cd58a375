/*
 * pz_node: the amplifier/sensor node's firmware, portable C99 (piezo-hil DBC protocol 2).
 *
 * Freestanding: no dynamic allocation, nothing of libc beyond <stdint.h>, <stddef.h> and
 * <string.h>; all state is in one fixed-size struct pz_node that the caller owns.
 * Integer arithmetic only: DAC codes, ADC codes, centi-degrees, microseconds.
 *
 * The firmware is driven through four entry points, which a board calls from its
 * drivers and the simulator calls from Python (firmware_model/firmware/_pzfw.c):
 *
 *   pz_boot        once, when the board has started (sends NODE_STATUS and NODE_TEMPS)
 *   pz_on_frame    every CAN frame received (also error frames), with the time now
 *   pz_tick        the sample clock (real-time clock: every 0.4 ms from a timer)
 *   pz_poll        between frames, with the time now (lock-step wall-clock watchdog)
 *
 * On the lock-step clock pz_on_frame itself runs the sample a BENCH_CMD advances.
 * None of them may be re-entered: a board that receives frames in an interrupt queues
 * them and calls pz_on_frame from the same context as pz_tick (see docs/firmware.md).
 *
 * The firmware reaches the hardware only through the functions of pz_hal.h.
 */
#ifndef PZ_NODE_H
#define PZ_NODE_H

#include <stddef.h>
#include <stdint.h>

#define PZ_CHANNELS 8

/* frame ids (DBC) */
#define PZ_ID_CONTROL 0x010u
#define PZ_ID_CMD 0x100u
#define PZ_ID_SENSOR 0x101u
#define PZ_ID_STATUS 0x180u
#define PZ_ID_TEMPS 0x181u

/* payload lengths (DBC) */
#define PZ_LEN_CONTROL 8u
#define PZ_LEN_CMD 20u
#define PZ_LEN_SENSOR 12u
#define PZ_LEN_STATUS 24u
#define PZ_LEN_TEMPS 12u

/* pz_on_frame flags */
#define PZ_FRAME_EXTENDED 0x01u /* 29-bit id */
#define PZ_FRAME_REMOTE 0x02u
#define PZ_FRAME_FD 0x04u
#define PZ_FRAME_ERROR 0x08u /* an error frame reported by the controller */

enum { PZ_STATE_BOOT = 0, PZ_STATE_READY = 1, PZ_STATE_RUNNING = 2, PZ_STATE_SAFE = 3 };
enum { PZ_REQ_NONE = 0, PZ_REQ_START = 1, PZ_REQ_STOP = 2, PZ_REQ_RESET = 3 };
enum { PZ_SAFE_NONE = 0, PZ_SAFE_WATCHDOG = 1, PZ_SAFE_REQUEST = 2, PZ_SAFE_FAULT = 3 };
enum { PZ_CLOCK_LOCKSTEP = 0, PZ_CLOCK_REALTIME = 1 };

#define PZ_MAX_COUNTER_DELTA 15u /* freshness window of the alive counter */
#define PZ_RESYNC_FRAMES 3u      /* consecutive in-sequence refused commands that resynchronise */

/* What a board is built with (its electronics and defaults). */
typedef struct {
    uint8_t clock;               /* PZ_CLOCK_LOCKSTEP or PZ_CLOCK_REALTIME */
    uint8_t watchdog_periods;    /* default until NODE_CONTROL sets it (1..255) */
    uint8_t lockstep_timeout_cs; /* default lock-step timeout, centiseconds (1..255) */
    uint16_t status_every;       /* samples between heartbeats (NODE_STATUS + NODE_TEMPS) */
    uint16_t code_limit;         /* highest DAC code whose channel output is <= the 100 V clamp */
    int16_t setpoint_min_cc;     /* chamber setpoint range, centi-degrees C */
    int16_t setpoint_max_cc;
} pz_config;

/* Bad frames, per class; never reset (NODE_STATUS reports them saturated at 65535). */
typedef struct {
    uint32_t unknown_id, wrong_length, crc, counter, out_of_range, wrong_state, error_frames;
} pz_bad;

typedef struct {
    pz_config cfg;
    void *hal; /* handed to every pz_hal_* call */
    uint8_t state, safe_reason;
    uint8_t watchdog_periods, lockstep_timeout_cs;
    uint8_t enable;                  /* channel enable mask of the held command */
    uint16_t codes[PZ_CHANNELS];     /* DAC codes of the held command */
    uint8_t has_last, last_counter;  /* the last applied command's alive counter */
    uint8_t resync_on, resync_counter, resync_run;
    uint8_t cmd_counter;             /* the counter of the command held (NODE_SENSOR Counter) */
    uint8_t cmd_fresh, late, clamped;
    uint32_t since_valid;            /* sample periods without a valid command */
    uint64_t valid_at_us;            /* when the last valid command (or START) came */
    uint64_t sample;                 /* the node's sample number (NODE_SENSOR Sample, mod 2^32) */
    uint64_t run_origin;             /* the sample of the run's first reading */
    uint32_t watchdog_trips, late_commands, clock_slips;
    uint32_t sent;                   /* frames handed to pz_hal_can_send */
    pz_bad bad;
} pz_node;

/* The temperatures a heartbeat reports: centi-degrees C, heater duty in percent. */
typedef struct {
    int32_t tc1_cc, tc2_cc, internal_cc;
    int32_t heater_pct;
} pz_temps;

void pz_init(pz_node *n, const pz_config *cfg, void *hal);
void pz_boot(pz_node *n);
void pz_on_frame(pz_node *n, uint32_t id, uint8_t flags, const uint8_t *data, size_t len, uint64_t now_us);
void pz_tick(pz_node *n);
void pz_poll(pz_node *n, uint64_t now_us);

/* CRC-16/CCITT-FALSE (poly 0x1021), continuing from crc (0xFFFF to start). */
uint16_t pz_crc16(const uint8_t *data, size_t len, uint16_t crc);

#endif
