"""The period's command as DAC codes, compiled (numba): kept apart from hil.calibration,
whose numbers a configuration check needs without loading the compiler."""
from __future__ import annotations

from numba import njit

LIMIT_V = 100.0   # a channel's command is clamped to 0-LIMIT_V volts before conversion


@njit("UniTuple(int64, 8)(float64[::1], float64)", cache=True, nogil=True)
def channel_codes(volts, code_per_v):  # pragma: no cover - compiled
    """The eight channel volts -> DAC codes, each clamped to 0-100 V first (what
    ``Calibration.volts_to_code`` does per value; NaN gives 0)."""
    c = [0] * 8
    for i in range(8):
        v = volts[i]
        if v > LIMIT_V:
            v = LIMIT_V
        c[i] = int(v * code_per_v + 0.5) if v > 0.0 else 0
    return (c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7])


@njit("UniTuple(int64, 8)(float64[:, ::1], int64, float64[::1], float64, float64)", cache=True, nogil=True)
def command_codes(volts, k, row, u, code_per_v):  # pragma: no cover - compiled
    """One period's command: the channel volts row * u (eq. 16's selection times the
    tracking command) written to ``volts[k]`` (the run's record) and returned as DAC
    codes, exactly as ``channel_codes`` converts them."""
    for i in range(8):
        volts[k, i] = row[i] * u
    return channel_codes(volts[k], code_per_v)
