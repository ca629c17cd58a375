/*
 * pz_hal: what the firmware needs from a board. A board implements these with its drivers;
 * the simulator (firmware_model/firmware/_pzfw.c) implements them with the Python plant.
 * ``hal`` is the pointer given to pz_init. None of them may call back into the firmware.
 */
#ifndef PZ_HAL_H
#define PZ_HAL_H

#include <stdint.h>

#include "pz_node.h"

/* Queue one CAN FD frame (11-bit id, bit-rate switch) for sending. Must not block: a full
 * queue or a bus-off drops the frame (return nonzero); the bench sees the gap. */
int pz_hal_can_send(void *hal, uint16_t id, const uint8_t *data, uint8_t len);

/* Latch the channels' DAC codes for the sample period that starts now. Disabled channels
 * arrive as 0 and every code is at most the config's code_limit. */
void pz_hal_dac_write(void *hal, const uint16_t codes[PZ_CHANNELS]);

/* The sensor's ADC code at the end of the period the last pz_hal_dac_write started
 * (sample = 1), or now, with no period run (sample = 0: the reading sent on a lock-step
 * START). At most 2^18 - 1. */
uint32_t pz_hal_adc_read(void *hal, int sample);

/* The thermocouples and the heater duty, for a NODE_TEMPS. */
void pz_hal_read_temps(void *hal, pz_temps *out);

/* A new chamber setpoint (centi-degrees C, inside the config's range). */
void pz_hal_heater_setpoint(void *hal, int16_t setpoint_cc);

#endif
