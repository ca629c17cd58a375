/*
 * pz_replay: the firmware alone on a stub HAL, fed a corpus of events from a file; built with
 * the sanitizers by tests/test_firmware_c.py. Usage: pz_replay lockstep|realtime CORPUS
 *
 * A record: kind (u8: 0 frame, 1 tick, 2 poll), id (u32), flags (u8), len (u8), now_us (u64),
 * then len data bytes, all little-endian. Every frame the firmware sends is printed as
 * "ID:HEX" (id in hex); the last line is "events=N".
 *
 * pz_replay --time lockstep|realtime CORPUS prints no frames but "KIND NS" per event, the
 * time of its entry call (benchmarks/bench_firmware.py), and sizeof(pz_node).
 */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "pz_hal.h"
#include "pz_node.h"

static uint16_t dac[PZ_CHANNELS];
static int quiet;

int pz_hal_can_send(void *hal, uint16_t id, const uint8_t *data, uint8_t len) {
    uint8_t i;
    (void)hal;
    if (quiet) {
        return data[0] == 0xA5 && len == 0; /* touch the frame; never true */
    }
    printf("%x:", (unsigned)id);
    for (i = 0; i < len; i++) {
        printf("%02x", data[i]);
    }
    printf("\n");
    return 0;
}

void pz_hal_dac_write(void *hal, const uint16_t codes[PZ_CHANNELS]) {
    (void)hal;
    memcpy(dac, codes, sizeof dac);
}

uint32_t pz_hal_adc_read(void *hal, int sample) {
    uint32_t s = 0;
    unsigned c;
    (void)hal;
    for (c = 0; c < PZ_CHANNELS; c++) {
        s += dac[c];
    }
    return sample ? (s * 3u) & 0x3FFFFu : 0x20000u;
}

void pz_hal_read_temps(void *hal, pz_temps *out) {
    (void)hal;
    out->tc1_cc = 2210;
    out->tc2_cc = 2190;
    out->internal_cc = 2200;
    out->heater_pct = 0;
}

void pz_hal_heater_setpoint(void *hal, int16_t setpoint_cc) {
    (void)hal;
    (void)setpoint_cc;
}

static uint64_t le(const uint8_t *p, int n) {
    uint64_t v = 0;
    int i;
    for (i = n - 1; i >= 0; i--) {
        v = (v << 8) | p[i];
    }
    return v;
}

static uint64_t ns_now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (uint64_t)t.tv_sec * 1000000000u + (uint64_t)t.tv_nsec;
}

int main(int argc, char **argv) {
    pz_config cfg = {PZ_CLOCK_LOCKSTEP, 25, 100, 250, 65535, 0, 15000};
    pz_node node;
    FILE *fh;
    uint8_t head[15];
    uint8_t *data;
    unsigned long events = 0;
    if (argc == 4 && strcmp(argv[1], "--time") == 0) {
        quiet = 1;
        argv++;
        argc--;
    }
    if (argc != 3) {
        fprintf(stderr, "usage: pz_replay [--time] lockstep|realtime CORPUS\n");
        return 2;
    }
    cfg.clock = strcmp(argv[1], "realtime") == 0 ? PZ_CLOCK_REALTIME : PZ_CLOCK_LOCKSTEP;
    fh = fopen(argv[2], "rb");
    if (fh == NULL) {
        perror(argv[2]);
        return 2;
    }
    pz_init(&node, &cfg, NULL);
    pz_boot(&node);
    while (fread(head, 1, sizeof head, fh) == sizeof head) {
        uint8_t len = head[6];
        uint64_t now = le(head + 7, 8);
        /* exactly len bytes, on the heap: the sanitizer sees any read past the frame */
        data = malloc(len ? len : 1);
        if (data == NULL || fread(data, 1, len, fh) != len) {
            fprintf(stderr, "pz_replay: corpus cut inside a record\n");
            free(data);
            return 2;
        }
        {
            uint64_t t0 = quiet ? ns_now() : 0;
            if (head[0] == 0) {
                pz_on_frame(&node, (uint32_t)le(head + 1, 4), head[5], data, len, now);
            } else if (head[0] == 1) {
                pz_tick(&node);
            } else {
                pz_poll(&node, now);
            }
            if (quiet) {
                printf("%u %lu\n", (unsigned)head[0], (unsigned long)(ns_now() - t0));
            }
        }
        free(data);
        events++;
    }
    fclose(fh);
    if (quiet) {
        printf("sizeof_pz_node=%lu\n", (unsigned long)sizeof(pz_node));
    }
    printf("events=%lu\n", events);
    return 0;
}
