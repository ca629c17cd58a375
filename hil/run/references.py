"""Reference profiles (closed loop, µm) and open-loop drives (V) for a run.

Trap 2 (stroke). The paper's reference is 1-10 µm, but 0-100 V gives about 7 µm at
22 °C. The default ``paper`` profile keeps the paper's timing and spans 10-90 % of
the 22 °C stroke (0.70-6.29 µm), which leaves headroom for feedback at every
temperature psi >= 1; ``paper-literal`` is the printed 1-10 µm and saturates (the
run reports saturation). Errors are reported in µm and in % of the reference peak.

Paper profile (Sec. VI-D 4): 0-1 s ramp to the lower value and hold (settling, not
scored), 1 Hz for 1-3 s, 50 Hz for 3-3.06 s, 100 Hz for 3.06-3.21 s; each segment is
a whole number of periods of lo + (hi - lo)(1 - cos)/2, so the profile is continuous.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.errors import ConfigError

STROKE_22C_UM = 6.991  # 0-100 V at 22 °C, Table I (see firmware_model.params)
PAPER_LO, PAPER_HI = 0.1 * STROKE_22C_UM, 0.9 * STROKE_22C_UM


@dataclass
class Profile:
    """A sampled signal with named segments; ``values`` covers the run plus preview."""

    kind: str
    spec: str
    values: np.ndarray
    segments: list = field(default_factory=list)  # (name, t0, t1)
    duration_s: float = 0.0
    unit: str = "um"

    @property
    def peak(self) -> float:
        return float(np.max(np.abs(self.values)))


def _floats(spec: str, parts: list[str], names: list[str]) -> list[float]:
    if len(parts) != len(names):
        raise ConfigError(f"'{spec}': expected {':'.join(['kind'] + names)}, got {len(parts)} values")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ConfigError(f"'{spec}': expected numbers for {', '.join(names)}") from None
    for name, v in zip(names, vals):
        if not math.isfinite(v):
            raise ConfigError(f"'{spec}': {name}: expected a finite number, got {v}")
    return vals


def _time(n: int, ts: float) -> np.ndarray:
    return np.arange(n) * ts


def paper_profile(lo: float, hi: float, t: np.ndarray) -> np.ndarray:
    r = np.full_like(t, lo)
    ramp = t < 0.2
    r[ramp] = lo * (1 - np.cos(np.pi * t[ramp] / 0.2)) / 2
    for f, t0, t1 in ((1.0, 1.0, 3.0), (50.0, 3.0, 3.06), (100.0, 3.06, 3.21)):
        m = (t >= t0 - 1e-12) & (t < t1 - 1e-12)
        r[m] = lo + (hi - lo) * (1 - np.cos(2 * np.pi * f * (t[m] - t0))) / 2
    return r


PAPER_SEGMENTS = [("settle", 0.0, 1.0), ("1Hz", 1.0, 3.0), ("50Hz", 3.0, 3.06), ("100Hz", 3.06, 3.21)]


def reference(spec: str, *, ts: float, duration_s: float | None, preview: int = 16) -> Profile:
    """Parse ``--reference``: paper | paper-literal | sine:F:LO:HI | step:T:LO:HI | csv:PATH."""
    kind, _, rest = spec.partition(":")
    parts = rest.split(":") if rest else []
    if kind in ("paper", "paper-literal"):
        if parts:
            raise ConfigError(f"--reference {spec}: 'paper' takes no parameters")
        lo, hi = (PAPER_LO, PAPER_HI) if kind == "paper" else (1.0, 10.0)
        dur = duration_s or 3.21
        n = int(round(dur / ts)) + preview + 1
        t = _time(n, ts)
        segs = [(name, a, min(b, dur)) for name, a, b in PAPER_SEGMENTS if a < dur]
        return Profile(kind, spec, paper_profile(lo, hi, t), segs, dur)
    if kind == "sine":
        f, lo, hi = _floats(spec, parts, ["freq_hz", "lo_um", "hi_um"])
        if f <= 0:
            raise ConfigError(f"--reference {spec}: freq_hz: expected > 0")
        dur = duration_s or max(1.0, 5.0 / f)
        t = _time(int(round(dur / ts)) + preview + 1, ts)
        r = lo + (hi - lo) * (1 - np.cos(2 * np.pi * f * t)) / 2
        return Profile(kind, spec, r, [(f"{f:g}Hz", 0.0, dur)], dur)
    if kind == "step":
        t_step, lo, hi = _floats(spec, parts, ["t_s", "lo_um", "hi_um"])
        dur = duration_s or t_step + 0.1
        t = _time(int(round(dur / ts)) + preview + 1, ts)
        return Profile(kind, spec, np.where(t < t_step, lo, hi),
                       [("before", 0.0, min(t_step, dur)), ("after", min(t_step, dur), dur)], dur)
    if kind == "csv":
        t_in, v_in = _read_csv(rest, spec, "reference_um")
        dur = duration_s or float(t_in[-1])
        t = _time(int(round(dur / ts)) + preview + 1, ts)
        return Profile(kind, spec, np.interp(t, t_in, v_in), [("csv", 0.0, dur)], dur)
    raise ConfigError(f"--reference: expected paper, paper-literal, sine:F:LO:HI, step:T:LO:HI or csv:PATH, got {spec!r}")


def drive(spec: str, *, ts: float, duration_s: float | None) -> Profile:
    """Parse ``--drive`` (open loop, volts on the operational channels):
    sine:F:VLO:VHI | step:T:V0:V1 | chirp:F0:F1:VLO:VHI | csv:PATH (t_s, volts)."""
    kind, _, rest = spec.partition(":")
    parts = rest.split(":") if rest else []
    if kind == "sine":
        f, lo, hi = _floats(spec, parts, ["freq_hz", "v_lo", "v_hi"])
        dur = duration_s or max(1.0, 5.0 / f)
        t = _time(int(round(dur / ts)) + 1, ts)
        v = lo + (hi - lo) * (1 - np.cos(2 * np.pi * f * t)) / 2
        segs = [(f"{f:g}Hz", 0.0, dur)]
    elif kind == "step":
        t_step, v0, v1 = _floats(spec, parts, ["t_s", "v0", "v1"])
        dur = duration_s or t_step + 0.05
        t = _time(int(round(dur / ts)) + 1, ts)
        v = np.where(t < t_step, v0, v1)
        segs = [("step", 0.0, dur)]
    elif kind == "chirp":
        f0, f1, lo, hi = _floats(spec, parts, ["f0_hz", "f1_hz", "v_lo", "v_hi"])
        if f0 <= 0 or f1 <= 0:
            raise ConfigError(f"--drive {spec}: expected positive frequencies")
        dur = duration_s or 4.0
        t = _time(int(round(dur / ts)) + 1, ts)
        k = (f1 - f0) / dur  # linear chirp
        v = lo + (hi - lo) * (1 - np.cos(2 * np.pi * (f0 * t + 0.5 * k * t ** 2))) / 2
        segs = [(f"chirp {f0:g}-{f1:g}Hz", 0.0, dur)]
    elif kind == "csv":
        t_in, v_in = _read_csv(rest, spec, "volts")
        dur = duration_s or float(t_in[-1])
        t = _time(int(round(dur / ts)) + 1, ts)
        v = np.interp(t, t_in, v_in)
        segs = [("csv", 0.0, dur)]
    else:
        raise ConfigError(f"--drive: expected sine:F:VLO:VHI, step:T:V0:V1, chirp:F0:F1:VLO:VHI or csv:PATH, got {spec!r}")
    if np.any(v < 0) or np.any(v > 100):
        raise ConfigError(f"--drive {spec}: expected volts within 0-100 V, got {v.min():.3g}..{v.max():.3g} V")
    return Profile(kind, spec, v, segs, dur, unit="V")


def _read_csv(path: str, spec: str, what: str) -> tuple[np.ndarray, np.ndarray]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{spec}: no such CSV file '{path}'")
    t, v, lines = [], [], []
    try:
        text = p.read_text()
    except UnicodeDecodeError:
        raise ConfigError(f"{spec}: '{path}' is not a text CSV file (expected 't_s,{what}' rows)") from None
    for i, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or row[0].strip().startswith("#"):
            continue
        try:
            ti, vi = float(row[0]), float(row[1])
        except (ValueError, IndexError):
            if i == 1:
                continue  # header
            raise ConfigError(f"{path}:{i}: expected 't_s,{what}' numbers, got {row!r}") from None
        if not (math.isfinite(ti) and math.isfinite(vi)):
            raise ConfigError(f"{path}:{i}: expected finite 't_s,{what}' numbers, got {row!r}")
        t.append(ti)
        v.append(vi)
        lines.append(i)
    if len(t) < 2:
        raise ConfigError(f"{path}: expected at least two rows of 't_s,{what}', got {len(t)}")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        j = bad[0] + 1
        raise ConfigError(f"{path}:{lines[j]}: expected t_s to increase, got {t[j]:g} s after {t[j - 1]:g} s")
    return np.array(t), np.array(v)
