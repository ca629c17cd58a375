"""Parameters of the virtual node: the DPSA of Table I and the bench electronics.

Units inside the node: displacement in µm, time in s, voltage in V (per channel,
after the x10 amplifier), temperature in °C.

Decisions on the paper's traps (DESIGN.md):

* Trap 1, units of the hysteresis h. h is read as a *volt-equivalent* quantity:
  the static output is x = d33 * (psi * u - h(u)) with d33 = (kd33/m)/(k/m)
  = 1.1 / 1.63e7 m/V = 0.0675 µm/V. With Table I this gives 0.00 to 6.99 µm over
  0-100 V and a loop 0.155 µm (2.2 % of stroke) wide; read in µm, the loop would be
  24 % wide with a branch that slopes downwards, which no stack does.
* Trap 2, stroke. Every channel is limited to 0-100 V (the stack's limit), so the
  stroke is about 7 µm at 22 °C, not the 10 µm of the text. The reference profiles
  of the bench default to 10-90 % of the 22 °C stroke (see hil.run.references); the
  paper's literal 1-10 µm stays available and saturates, which the bench reports.
* Trap 8, psi(T). Only Fig. 3 describes it. The default is a monotone cubic (PCHIP)
  through psi = 1.030, 1.000, 1.004, 1.071, 1.150 at 19, 22, 23, 40, 60 °C, with
  its minimum 1 at 22 °C, extended linearly outside 19-60 °C. It is a node
  parameter (``psi_points``), so campaigns can vary it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Table I, Prandtl-Ishlinskii weights (dimensionless) and thresholds (V).
PI_WEIGHTS = (0.039, -0.055, -0.025, -0.021, -0.020, 0.294, -0.264, -0.008, 0.009)
PI_THRESHOLDS = (1.4e-4, 6.699, 20.477, 34.741, 45.494, 49.584, 51.794, 74.585, 78.652)

#: Default psi(T) support points (°C, -), DESIGN.md trap 8.
PSI_POINTS = ((19.0, 1.030), (22.0, 1.000), (23.0, 1.004), (40.0, 1.071), (60.0, 1.150))

N_CHANNELS = 8
#: Channel (0-based) of backup layer 1 and 2: eq. (16) puts them first and last.
BACKUP_CHANNELS = (0, 7)
OPERATIONAL_CHANNELS = (1, 2, 3, 4, 5, 6)


@dataclass(frozen=True, kw_only=True)
class PlantParams:
    """The DPSA physics, eq. (1)-(4), Table I (22 °C, no breakdown).

    k_m [1/s^2], b_m [1/s], kd33_m [m/(s^2 V)] as in Table I; n_nominal is the
    number of operational layers n. Each layer contributes 1/n of the nominal
    output at equal voltage.
    """

    k_m: float = 1.63e7
    b_m: float = 6.07e3
    kd33_m: float = 1.1
    n_nominal: int = 6
    pi_weights: tuple[float, ...] = PI_WEIGHTS
    pi_thresholds: tuple[float, ...] = PI_THRESHOLDS
    psi_points: tuple[tuple[float, float], ...] = PSI_POINTS
    #: Below 22 °C the loop broadens (Sec. II-C): the PI weights are scaled by
    #: 1 + cold_hysteresis_per_c * (22 - T). 0.08/°C makes the 19 °C loop 24 % wider.
    cold_hysteresis_per_c: float = 0.08
    #: Thermal expansion: dx_th/dt = alpha * dT_body/dt. alpha = 2.4 µm/°C gives the
    #: constant 0.04 µm/s the paper measures while heating at 1 °C/min (Sec. II-C, Fig. 3f).
    #: Decision: 22 -> 60 °C would be 91 µm, beyond any capacitive sensor's range, so the
    #: sensor is zeroed (x_th = 0) after every soak and fast-forward, as an operator zeroes
    #: it before a measurement; within a run, expansion accumulates. expansion_tau_s adds
    #: an optional relaxation of the mount (inf = none, the default).
    expansion_um_per_c: float = 2.4
    expansion_tau_s: float = float("inf")
    #: Bounded unmodelled disturbance d(t), in µm of equivalent static output.
    disturbance_um: float = 0.005
    #: Sensor noise, µm RMS (white, Gaussian, seeded).
    noise_um: float = 0.003

    @property
    def d33_um_per_v(self) -> float:
        """Static gain of the six-layer stack, µm/V: (kd33/m)/(k/m) in µm."""
        return self.kd33_m / self.k_m * 1e6

    @property
    def natural_frequency_hz(self) -> float:
        return float(np.sqrt(self.k_m) / (2 * np.pi))

    @property
    def damping_ratio(self) -> float:
        return float(self.b_m / (2 * np.sqrt(self.k_m)))

    def validate(self) -> None:
        if len(self.pi_weights) != len(self.pi_thresholds):
            raise ValueError(
                f"pi_weights has {len(self.pi_weights)} entries but pi_thresholds has "
                f"{len(self.pi_thresholds)}; expected the same number of backlash operators")
        if any(r < 0 for r in self.pi_thresholds):
            raise ValueError("pi_thresholds: expected thresholds >= 0 V")
        if self.k_m <= 0 or self.b_m <= 0 or self.kd33_m <= 0:
            raise ValueError("k_m, b_m, kd33_m: expected positive values")
        temps = [t for t, _ in self.psi_points]
        if sorted(temps) != temps or len(set(temps)) != len(temps):
            raise ValueError("psi_points: expected strictly increasing temperatures")


@dataclass(frozen=True, kw_only=True)
class ElectronicsParams:
    """Bench electronics of Sec. II-B, as the board's firmware sees them."""

    sample_rate_hz: float = 2500.0
    dac_bits: int = 16
    dac_full_scale_v: float = 10.0      # DAC 0-10 V
    amplifier_gain: float = 10.0        # x10 -> 0-100 V
    channel_max_v: float = 100.0        # hard clamp of every channel
    adc_bits: int = 18
    adc_full_scale_v: float = 10.0
    #: Capacitive sensor: 0.7 V/µm, 0 V at -1 µm (range -1 .. 13.29 µm). With this
    #: sensitivity the paper's k_i = 1000 on bench signals (sensor V in, DAC V out)
    #: is 1000 * 0.7 * 10 = 7000 V/(µm s) on physical signals (trap 3).
    sensor_v_per_um: float = 0.7
    sensor_zero_um: float = -1.0

    @property
    def ts(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def dac_max_code(self) -> int:
        return (1 << self.dac_bits) - 1

    @property
    def adc_max_code(self) -> int:
        return (1 << self.adc_bits) - 1

    def volts_to_dac(self, volts: float) -> int:
        """Channel volts (after amplifier) to the DAC code that produces them."""
        v = min(max(volts, 0.0), self.channel_max_v)
        return int(round(v / (self.dac_full_scale_v * self.amplifier_gain) * self.dac_max_code))

    def dac_to_volts(self, code: int) -> float:
        code = min(max(int(code), 0), self.dac_max_code)
        v = code / self.dac_max_code * self.dac_full_scale_v * self.amplifier_gain
        return min(max(v, 0.0), self.channel_max_v)

    def um_to_adc(self, um: float) -> int:
        """The ADC code of a displacement, clamped to the converter's range; a reading
        that is not a number (never expected) reads as code 0, so no value can make the
        node's sensor frame fail."""
        return self.adc_function()(um)

    def adc_function(self):
        """``um_to_adc`` as a function of its own with the parameters bound (the node
        converts a reading every period; the attribute and property lookups were half of
        it): the same operations in the same order, so the same codes."""
        zero, v_per_um, full_scale, top = self.sensor_zero_um, self.sensor_v_per_um, self.adc_full_scale_v, \
            self.adc_max_code

        def to_adc(um: float) -> int:
            v = (um - zero) * v_per_um / full_scale * top
            if not v > 0.0:
                return 0
            if v >= top:
                return top
            return int(round(v))
        return to_adc

    def adc_to_um(self, code: int) -> float:
        return code / self.adc_max_code * self.adc_full_scale_v / self.sensor_v_per_um + self.sensor_zero_um


@dataclass(frozen=True, kw_only=True)
class ChamberParams:
    """Temperature chamber of Sec. II-B: heater with its own controller.

    The air follows the setpoint at most at heat_rate (the paper heats at 1 °C/min)
    and cools passively at cool_rate; the actuator body lags the air (tau_body) and
    the thread-mounted internal thermocouple lags the body (tau_internal_tc).
    """

    ambient_c: float = 22.0
    heat_rate_c_per_s: float = 1.0 / 60.0
    cool_rate_c_per_s: float = 0.5 / 60.0
    tau_air_s: float = 20.0
    tau_body_s: float = 60.0
    tau_internal_tc_s: float = 8.0
    chamber_tc_offsets_c: tuple[float, float] = (0.3, -0.2)
    tc_noise_c: float = 0.05
    setpoint_min_c: float = 0.0
    setpoint_max_c: float = 150.0


@dataclass(frozen=True, kw_only=True)
class NodeConfig:
    plant: PlantParams = field(default_factory=PlantParams)
    electronics: ElectronicsParams = field(default_factory=ElectronicsParams)
    chamber: ChamberParams = field(default_factory=ChamberParams)
    #: Periods without a valid command before the watchdog puts the node to safe state.
    watchdog_periods: int = 25
    #: Heartbeat/status frame every this many samples (100 ms at 2.5 kHz).
    status_every: int = 250
