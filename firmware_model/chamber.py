"""Temperature chamber (Sec. II-B): heater with its own controller and three thermocouples.

The heater's controller ramps the air towards the setpoint, limited to heat_rate when
heating and cool_rate when cooling (first order with tau_air near the setpoint). The
actuator body follows the air with tau_body; the thread-mounted internal
thermocouple follows the body with tau_internal_tc (it lags, but it is the reading the
paper calibrates against). The two chamber thermocouples read the air with a fixed
offset and noise. Exact first-order updates, valid for any dt.
"""
from __future__ import annotations

import math

import numpy as np

from .params import ChamberParams


class Chamber:
    def __init__(self, params: ChamberParams, rng: np.random.Generator):
        self.p = params
        self.rng = rng
        self.air = self.body = self.internal = self.setpoint = params.ambient_c
        self.heater_duty = 0.0

    def soak_at(self, temp_c: float) -> None:
        """Ground truth set directly: the chamber has soaked at temp_c (sim port)."""
        self.air = self.body = self.internal = self.setpoint = float(temp_c)

    def set_setpoint(self, temp_c: float) -> None:
        if not self.p.setpoint_min_c <= temp_c <= self.p.setpoint_max_c:
            raise ValueError(
                f"chamber setpoint: expected {self.p.setpoint_min_c}..{self.p.setpoint_max_c} °C, got {temp_c}")
        self.setpoint = float(temp_c)

    def step(self, dt: float) -> float:
        """Advance by dt seconds; returns the body temperature."""
        p = self.p
        err = self.setpoint - self.air
        rate = err / p.tau_air_s
        rate = min(rate, p.heat_rate_c_per_s) if rate > 0 else max(rate, -p.cool_rate_c_per_s)
        step = rate * dt
        self.air = self.air + step if abs(step) < abs(err) else self.setpoint
        self.heater_duty = min(1.0, max(0.0, rate / p.heat_rate_c_per_s)) if rate > 0 else 0.0
        self.body += (self.air - self.body) * (1.0 - math.exp(-dt / p.tau_body_s))
        self.internal += (self.body - self.internal) * (1.0 - math.exp(-dt / p.tau_internal_tc_s))
        return self.body

    def readings(self) -> tuple[float, float, float]:
        """(chamber TC1, chamber TC2, internal TC) in °C, as the board reads them."""
        n = self.p.tc_noise_c
        o1, o2 = self.p.chamber_tc_offsets_c
        noise = self.rng.normal(0.0, n, 3).tolist() if n > 0 else [0.0, 0.0, 0.0]   # floats: the same sums
        return (self.air + o1 + noise[0], self.air + o2 + noise[1], self.internal + noise[2])
