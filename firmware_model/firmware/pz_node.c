/*
 * pz_node.c: the node's firmware (see pz_node.h). The behaviour is firmware_model/node.py's,
 * decision for decision; where the two could differ by their arithmetic, this file says
 * what it does and the Python does the same:
 *
 * - The 0-100 V clamp is on DAC codes: a code above cfg.code_limit (the highest code whose
 *   output is at most channel_max_v) is written as code_limit and sets Clamped. With the
 *   DBC's 16-bit codes and the default electronics (x10 of 0-10 V) code_limit is 65535:
 *   no command can ask for more than 100 V, and a corrupt register cannot either.
 * - The lock-step timeout counts integer microseconds: it trips when more than
 *   LockstepTimeout x 10 000 us have passed since the last valid command (or START).
 * - The chamber setpoint range is checked on the raw centi-degree value.
 * - Counters are 32-bit and saturate; NODE_STATUS reports them saturated at 65535
 *   (WatchdogTrips at 255), as the DBC's signals hold.
 */
#include "pz_node.h"

#include <string.h>

#include "pz_hal.h"

static const uint16_t crc_nibble[16] = {0x0000, 0x1021, 0x2042, 0x3063, 0x4084, 0x50A5, 0x60C6, 0x70E7,
                                        0x8108, 0x9129, 0xA14A, 0xB16B, 0xC18C, 0xD1AD, 0xE1CE, 0xF1EF};

uint16_t pz_crc16(const uint8_t *data, size_t len, uint16_t crc) {
    size_t i;
    for (i = 0; i < len; i++) {
        crc = (uint16_t)((crc << 4) ^ crc_nibble[((crc >> 12) ^ (data[i] >> 4)) & 0x0Fu]);
        crc = (uint16_t)((crc << 4) ^ crc_nibble[((crc >> 12) ^ (data[i] & 0x0Fu)) & 0x0Fu]);
    }
    return crc;
}

/* The E2E CRC of a payload: over its bytes without the two Crc bytes at crc_at, then the
 * frame id as two little-endian bytes (the data ID). */
static uint16_t e2e_crc(const uint8_t *data, size_t len, size_t crc_at, uint16_t id) {
    uint8_t data_id[2];
    uint16_t crc = pz_crc16(data, crc_at, 0xFFFFu);
    crc = pz_crc16(data + crc_at + 2, len - crc_at - 2, crc);
    data_id[0] = (uint8_t)(id & 0xFFu);
    data_id[1] = (uint8_t)(id >> 8);
    return pz_crc16(data_id, 2, crc);
}

static void put16(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
}

static void put32(uint8_t *p, uint32_t v) {
    put16(p, v & 0xFFFFu);
    put16(p + 2, v >> 16);
}

static uint16_t get16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

static uint32_t sat16(uint32_t v) { return v > 0xFFFFu ? 0xFFFFu : v; }

static void inc(uint32_t *c) {
    if (*c != 0xFFFFFFFFu) {
        (*c)++;
    }
}

static void seal_and_send(pz_node *n, uint16_t id, uint8_t *data, uint8_t len, size_t crc_at) {
    put16(data + crc_at, e2e_crc(data, len, crc_at, id));
    if (pz_hal_can_send(n->hal, id, data, len) == 0) {
        inc(&n->sent);
    }
}

static void send_status(pz_node *n) {
    uint8_t d[PZ_LEN_STATUS];
    uint64_t unknown;
    memset(d, 0, sizeof d);
    d[0] = (uint8_t)((n->state & 0x0Fu) | ((n->safe_reason & 0x0Fu) << 4));
    d[1] = n->state == PZ_STATE_RUNNING ? n->enable : 0u;
    d[2] = (uint8_t)(n->watchdog_trips > 255u ? 255u : n->watchdog_trips);
    unknown = (uint64_t)n->bad.unknown_id + n->bad.error_frames; /* error frames count as unknown ids */
    put16(d + 3, unknown > 0xFFFFu ? 0xFFFFu : (uint32_t)unknown);
    put16(d + 5, sat16(n->bad.wrong_length));
    put16(d + 7, sat16(n->bad.counter));
    put16(d + 9, sat16(n->bad.out_of_range));
    put32(d + 11, (uint32_t)(n->sample & 0xFFFFFFFFu));
    put16(d + 16, sat16(n->bad.crc));
    put16(d + 18, sat16(n->late_commands));
    put16(d + 20, sat16(n->clock_slips));
    seal_and_send(n, PZ_ID_STATUS, d, PZ_LEN_STATUS, 22);
}

static int32_t clamp32(int32_t v, int32_t lo, int32_t hi) { return v < lo ? lo : (v > hi ? hi : v); }

static void send_temps(pz_node *n) {
    uint8_t d[PZ_LEN_TEMPS];
    pz_temps t;
    memset(d, 0, sizeof d);
    pz_hal_read_temps(n->hal, &t);
    /* the DBC's ranges: -50..250 degC, 0..100 % */
    put16(d + 0, (uint16_t)(int16_t)clamp32(t.tc1_cc, -5000, 25000));
    put16(d + 2, (uint16_t)(int16_t)clamp32(t.tc2_cc, -5000, 25000));
    put16(d + 4, (uint16_t)(int16_t)clamp32(t.internal_cc, -5000, 25000));
    d[6] = (uint8_t)clamp32(t.heater_pct, 0, 100);
    seal_and_send(n, PZ_ID_TEMPS, d, PZ_LEN_TEMPS, 8);
}

static void send_sensor(pz_node *n, uint32_t adc) {
    uint8_t d[PZ_LEN_SENSOR];
    memset(d, 0, sizeof d);
    if (adc > 0x3FFFFu) {
        adc = 0x3FFFFu;
    }
    d[0] = n->cmd_counter;
    d[1] = (uint8_t)((n->state & 0x0Fu) | ((n->clamped & 1u) << 4) | ((n->late & 1u) << 5));
    d[2] = (uint8_t)(adc & 0xFFu);
    d[3] = (uint8_t)((adc >> 8) & 0xFFu);
    d[4] = (uint8_t)(adc >> 16);
    put32(d + 8, (uint32_t)(n->sample & 0xFFFFFFFFu));
    seal_and_send(n, PZ_ID_SENSOR, d, PZ_LEN_SENSOR, 6);
}

static void write_channels(pz_node *n);

/* Every channel to 0 V now: the held command is dropped and the DAC written at once, not at
 * the next sample (on the lock-step clock a silent bench brings no next sample). */
static void to_zero(pz_node *n) {
    memset(n->codes, 0, sizeof n->codes);
    n->enable = 0;
    write_channels(n);
}

static void trip(pz_node *n) {
    n->state = PZ_STATE_SAFE;
    n->safe_reason = PZ_SAFE_WATCHDOG;
    inc(&n->watchdog_trips);
    to_zero(n);
    send_status(n);
}

void pz_init(pz_node *n, const pz_config *cfg, void *hal) {
    memset(n, 0, sizeof *n);
    n->cfg = *cfg;
    if (n->cfg.status_every == 0) {
        n->cfg.status_every = 1;
    }
    n->hal = hal;
    n->state = PZ_STATE_BOOT;
    n->safe_reason = PZ_SAFE_NONE;
    n->watchdog_periods = cfg->watchdog_periods;
    n->lockstep_timeout_cs = cfg->lockstep_timeout_cs;
}

void pz_boot(pz_node *n) {
    if (n->state == PZ_STATE_BOOT) {
        n->state = PZ_STATE_READY;
        send_status(n);
        send_temps(n);
    }
}

/* The DAC codes of the period that starts now: 0 for disabled channels and in any state
 * but running, clamped to code_limit. */
static void write_channels(pz_node *n) {
    uint16_t out[PZ_CHANNELS];
    unsigned c;
    n->clamped = 0;
    for (c = 0; c < PZ_CHANNELS; c++) {
        uint16_t code = 0;
        if (n->state == PZ_STATE_RUNNING && ((n->enable >> c) & 1u)) {
            code = n->codes[c];
            if (code > n->cfg.code_limit) {
                code = n->cfg.code_limit;
                n->clamped = 1;
            }
        }
        out[c] = code;
    }
    pz_hal_dac_write(n->hal, out);
}

void pz_tick(pz_node *n) {
    uint32_t adc;
    if (n->state == PZ_STATE_BOOT) {
        return;
    }
    if (n->state == PZ_STATE_RUNNING) {
        if (n->cfg.clock == PZ_CLOCK_REALTIME) {
            n->late = n->cmd_fresh ? 0u : 1u;
            if (n->late) {
                inc(&n->since_valid);
                inc(&n->late_commands);
            }
        }
        if (n->since_valid > n->watchdog_periods) {
            trip(n);
        }
    }
    n->cmd_fresh = 0;
    write_channels(n);
    adc = pz_hal_adc_read(n->hal, 1);
    n->sample++;
    send_sensor(n, adc);
    if (n->sample % n->cfg.status_every == 0) {
        send_status(n);
        send_temps(n);
    }
}

void pz_poll(pz_node *n, uint64_t now_us) {
    if (n->cfg.clock == PZ_CLOCK_LOCKSTEP && n->state == PZ_STATE_RUNNING && now_us > n->valid_at_us &&
        now_us - n->valid_at_us > (uint64_t)n->lockstep_timeout_cs * 10000u) {
        trip(n);
    }
}

static int frame_shape_ok(pz_node *n, uint8_t flags, size_t len, size_t want) {
    if ((flags & PZ_FRAME_REMOTE) || !(flags & PZ_FRAME_FD) || len != want) {
        inc(&n->bad.wrong_length);
        return 0;
    }
    return 1;
}

static void on_control(pz_node *n, uint8_t flags, const uint8_t *d, size_t len, uint64_t now_us) {
    uint8_t req, wd, lt, setpoint_valid;
    int16_t setpoint;
    int changed = 0;
    if (!frame_shape_ok(n, flags, len, PZ_LEN_CONTROL)) {
        return;
    }
    if (e2e_crc(d, PZ_LEN_CONTROL, 6, PZ_ID_CONTROL) != get16(d + 6)) {
        inc(&n->bad.crc);
        return;
    }
    req = d[0];
    wd = d[1];
    setpoint = (int16_t)get16(d + 2);
    setpoint_valid = d[4] & 1u;
    lt = d[5];
    if (req > PZ_REQ_RESET || wd == 0 || lt == 0 ||
        (setpoint_valid && (setpoint < n->cfg.setpoint_min_cc || setpoint > n->cfg.setpoint_max_cc))) {
        inc(&n->bad.out_of_range);
        return;
    }
    n->watchdog_periods = wd;
    n->lockstep_timeout_cs = lt;
    if (setpoint_valid) {
        pz_hal_heater_setpoint(n->hal, setpoint);
    }
    if (req == PZ_REQ_START && n->state == PZ_STATE_READY) {
        n->state = PZ_STATE_RUNNING;
        changed = 1;
        /* the run's first reading: in lock-step the one sent now, in real time the next tick's */
        n->run_origin = n->sample + (n->cfg.clock == PZ_CLOCK_REALTIME ? 1u : 0u);
        n->since_valid = 0;
        n->valid_at_us = now_us;
        n->has_last = 0;
        n->resync_on = 0;
    } else if (req == PZ_REQ_STOP && n->state == PZ_STATE_RUNNING) {
        to_zero(n);
        n->state = PZ_STATE_READY;
        changed = 1;
    } else if (req == PZ_REQ_RESET && n->state == PZ_STATE_SAFE) {
        n->state = PZ_STATE_READY;
        n->safe_reason = PZ_SAFE_NONE;
        changed = 1;
    } else if (req != PZ_REQ_NONE) {
        inc(&n->bad.wrong_state);
    }
    if (changed) {
        send_status(n);
        if (n->state == PZ_STATE_RUNNING) {
            send_temps(n); /* the bench has the temperatures from the run's first sample */
            if (n->cfg.clock == PZ_CLOCK_LOCKSTEP) {
                /* lock-step: sample 0 of the run, read now (in real time the next tick brings it) */
                send_sensor(n, pz_hal_adc_read(n->hal, 0));
            }
        }
    }
}

/* The alive counter's freshness check (node.py's module doc); counts what it refuses. */
static int fresh(pz_node *n, uint8_t c) {
    uint8_t d, run;
    if (!n->has_last) {
        return 1;
    }
    d = (uint8_t)(c - n->last_counter);
    if (d == 1) {
        n->resync_on = 0;
        return 1;
    }
    inc(&n->bad.counter);
    if (d == 0) {
        return 0; /* stale repeat */
    }
    if (d <= PZ_MAX_COUNTER_DELTA) {
        n->resync_on = 0;
        return 1; /* the freshest command, after lost ones */
    }
    run = (n->resync_on && c == (uint8_t)(n->resync_counter + 1u)) ? (uint8_t)(n->resync_run + 1u) : 1u;
    if (run >= PZ_RESYNC_FRAMES) {
        n->resync_on = 0;
        return 1; /* the bench's new sequence */
    }
    n->resync_on = 1;
    n->resync_counter = c;
    n->resync_run = run;
    return 0;
}

static void on_cmd(pz_node *n, uint8_t flags, const uint8_t *d, size_t len, uint64_t now_us) {
    int valid = 0;
    unsigned c;
    if (frame_shape_ok(n, flags, len, PZ_LEN_CMD)) {
        if (e2e_crc(d, PZ_LEN_CMD, 18, PZ_ID_CMD) != get16(d + 18)) {
            inc(&n->bad.crc);
        } else if (fresh(n, d[0])) {
            if (n->state == PZ_STATE_RUNNING) {
                valid = 1;
                n->last_counter = n->cmd_counter = d[0];
                n->has_last = 1;
                n->enable = d[1];
                for (c = 0; c < PZ_CHANNELS; c++) {
                    n->codes[c] = get16(d + 2 + 2 * c);
                }
                n->since_valid = 0;
                n->valid_at_us = now_us;
                n->cmd_fresh = 1;
            } else {
                inc(&n->bad.wrong_state);
            }
        }
    }
    if (n->cfg.clock == PZ_CLOCK_LOCKSTEP && (n->state == PZ_STATE_RUNNING || n->state == PZ_STATE_SAFE)) {
        if (!valid && !n->cmd_fresh) {
            inc(&n->since_valid);
        }
        pz_tick(n);
    }
}

void pz_on_frame(pz_node *n, uint32_t id, uint8_t flags, const uint8_t *data, size_t len, uint64_t now_us) {
    if (flags & PZ_FRAME_ERROR) {
        inc(&n->bad.error_frames);
        return;
    }
    if (flags & PZ_FRAME_EXTENDED) {
        inc(&n->bad.unknown_id);
        return;
    }
    if (id == PZ_ID_CMD) {
        on_cmd(n, flags, data, len, now_us);
    } else if (id == PZ_ID_CONTROL) {
        on_control(n, flags, data, len, now_us);
    } else {
        inc(&n->bad.unknown_id);
    }
}
