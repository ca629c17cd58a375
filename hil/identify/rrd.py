"""A run.rrd of ``hil run`` as a sweep."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.calibration import Calibration
from hil.identify.sweep import CLOSED_LOOP_HINT, IdentificationError, Sweep, assemble, temperature


def from_rrd(path: Path, cal: Calibration, temperature_c: float | None) -> Sweep:
    """A run.rrd of ``hil run``: samples placed by their time on the ``time`` timeline
    (k = t / ts); the voltages recorded are what the node held (NaN where that is
    unknown), the sensor NaN where the reading was missed."""
    from hil.records.readback import rrd_series
    try:
        s = rrd_series(path)
    except Exception as e:
        raise IdentificationError(f"{path}: not a readable rerun recording: {e}") from None
    need = ["/voltages/ch2", "/tracking/sensor"]
    for k in need:
        if k not in s:
            raise IdentificationError(f"{path}: recording has no {k}; expected a run.rrd of 'hil run'")
    if "/voltages/ch1" in s and np.any(np.nan_to_num(s["/voltages/ch1"][1]) > 0):
        raise IdentificationError(f"{path}: a backup channel is driven; expected open-loop sweeps on the six "
                                  "operational layers only")
    if "/tracking/reference" in s:
        raise IdentificationError(f"{path}: a closed-loop run (it tracks a reference): the command follows the "
                                  "sensor's noise, which biases the fit; " + CLOSED_LOOP_HINT)
    t_u, u = s["/voltages/ch2"]
    t_y, y = s["/tracking/sensor"]
    ku, ky = np.rint(np.asarray(t_u) / cal.ts).astype(np.int64), np.rint(np.asarray(t_y) / cal.ts).astype(np.int64)
    ku, iu = np.unique(ku, return_index=True)
    ky, iy = np.unique(ky, return_index=True)
    u, y = np.asarray(u, float)[iu], np.asarray(y, float)[iy]
    # sample-s form: the voltage held over the period that ended at s is volts[s - 1]
    ks = np.union1d(ku + 1, ky)
    u_s = np.full(len(ks), np.nan)
    y_s = np.full(len(ks), np.nan)
    u_s[np.searchsorted(ks, ku + 1)] = u
    y_s[np.searchsorted(ks, ky)] = y
    tc = s.get("/temperature/internal_tc")
    temp = temperature(path, float(np.nanmedian(tc[1])) if tc is not None and len(tc[1]) else None, temperature_c,
                        "/temperature/internal_tc")
    lo, hi = cal.adc_to_um(0), cal.adc_to_um((1 << cal.adc_bits) - 1)
    yy = y[np.isfinite(y)]
    sat = float(np.mean((yy <= lo + 1e-6) | (yy >= hi - 1e-6))) if len(yy) else 1.0
    return assemble(path, ks, u_s, y_s, rest=True, sat=sat, temperature_c=temp, ts=cal.ts,
                     notes={"duplicate_readings": int(len(t_y) - len(ky))})
