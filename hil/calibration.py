"""What the bench knows of its electronics (the calibration sheet), in bench units.

The bench converts its commands to DAC codes and the ADC codes back to µm with these
numbers; it does not read them from the node. Defaults match the paper's bench
(Sec. II-B): 16-bit DAC 0-10 V, amplifier x10, 18-bit ADC 0-10 V, capacitive sensor
0.7 V/µm with 0 V at -1 µm.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class Calibration:
    sample_rate_hz: float = 2500.0
    dac_bits: int = 16
    dac_full_scale_v: float = 10.0
    amplifier_gain: float = 10.0
    adc_bits: int = 18
    adc_full_scale_v: float = 10.0
    sensor_v_per_um: float = 0.7
    sensor_zero_um: float = -1.0

    @property
    def ts(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def _dac_max(self) -> int:
        return (1 << self.dac_bits) - 1

    def volts_to_code(self, volts: float) -> int:
        v = 0.0 if volts < 0.0 else (100.0 if volts > 100.0 else volts)
        return int(v * self._dac_max / (self.dac_full_scale_v * self.amplifier_gain) + 0.5)

    def code_to_volts(self, code: int) -> float:
        return code / self._dac_max * self.dac_full_scale_v * self.amplifier_gain

    @property
    def um_per_code(self) -> float:
        return self.adc_full_scale_v / self.sensor_v_per_um / ((1 << self.adc_bits) - 1)

    def adc_to_um(self, code: int) -> float:
        return code * self.um_per_code + self.sensor_zero_um
