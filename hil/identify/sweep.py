"""A log as a sweep (``load_sweep``): the drive held over every period and the reading at
its end, from a bus log (hil.identify.buslog) or a recording (hil.identify.rrd), and what
a log must hold to identify from.

* Refusals, each naming the log: shorter than 0.5 s; less than 10 V of excitation;
  sensor at the end of its range for more than 0.5 % of the samples (saturated); the
  operational channels not driven equally or a backup on; no dynamics in the data
  (the fit of k/m and b/m runs to its bounds).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.calibration import Calibration
from hil.errors import ConfigError

MIN_SECONDS = 0.5
MIN_EXCITATION_V = 10.0
N_OPERATORS = 9
OPERATIONAL = (1, 2, 3, 4, 5, 6)


class IdentificationError(ConfigError):
    """The data cannot identify the model (names the log and why)."""


@dataclass
class Sweep:
    path: str
    u: np.ndarray        # per-layer volts held over [k, k+1)
    y: np.ndarray        # sensor µm at sample k+1 (the response to u[k]); NaN: no reading (left out of the fit)
    temperature_c: float
    ts: float
    first_sample: int = 0                              # the node's Sample number of u[0]'s period start
    notes: dict = field(default_factory=dict)          # what the log held and what was done about it

    @property
    def measured(self) -> np.ndarray:
        return np.isfinite(self.y)


# What a log must hold, and what is done when it does not (decisions; README "Logs for
# identification" says the same for users):
MAX_BRIDGE = 3          # consecutive periods whose command is unknown, bridged by interpolation
MAX_BRIDGED = 0.01      # ... and at most this share of the samples; more: refused with the counts
BRIDGE_SETTLE = 8       # readings after a bridged period left out of the fit (see assemble)
MAX_START_V = 1.0       # a log that does not show the node at rest first must start below this
CLOSED_LOOP_RHO = 0.2   # |partial correlation| of the command's innovation with the reading's
CLOSED_LOOP_Z = 5.0     # ... and its z score (rho sqrt(n)) from which a log is closed-loop
CLOSED_LOOP_LAGS = 8


def load_sweep(path: str | Path, cal: Calibration | None = None, temperature_c: float | None = None) -> Sweep:
    """One log as a sweep. ``temperature_c``: for logs without a temperature (no
    NODE_TEMPS frames, no /temperature/internal_tc); such a log is refused without it."""
    cal = cal or Calibration()
    path = Path(path)
    if path.is_dir():   # a run folder: its bus log (or, failing that, its recording)
        found = [path / n for n in ("bus.blf", "bus.asc", "run.rrd") if (path / n).is_file()]
        if not found:
            raise IdentificationError(f"{path}: a folder without bus.blf, bus.asc or run.rrd; expected a run "
                                      "folder of 'hil run' or a log file")
        path = found[0]
    if not path.is_file():
        raise IdentificationError(f"{path}: no such file")
    if path.suffix == ".rrd":
        from hil.identify.rrd import from_rrd
        sw = from_rrd(path, cal, temperature_c)
    elif path.suffix in (".blf", ".asc"):
        from hil.identify.buslog import from_bus_log
        sw = from_bus_log(path, cal, temperature_c)
    else:
        raise IdentificationError(f"{path}: expected a bus log (.blf, .asc) or a recording (.rrd)")
    refuse_closed_loop(sw)
    return sw


def temperature(path, found: float | None, given: float | None, what: str) -> float:
    if found is not None:
        return found
    if given is None:
        raise IdentificationError(f"{path}: no {what}, so the log's temperature is unknown; pass --temperature T "
                                  "(°C, used for the logs that carry none)")
    return float(given)


def assemble(path, s: np.ndarray, u_s: np.ndarray, y_s: np.ndarray, *, rest: bool, sat: float,
              temperature_c: float, ts: float, notes: dict) -> Sweep:
    """The sweep from per-sample data: ``u_s[i]`` the voltage held over the period that
    ended at sample ``s[i]`` (NaN: unknown), ``y_s[i]`` the reading at ``s[i]`` (NaN:
    none). Samples absent from ``s`` are lost readings.

    Decisions: the sweep runs from the first period whose command is known to the last;
    the model starts from rest with the hysteresis memory empty there, so a log must
    show the node at rest first (a START, or readings outside the running state) or
    begin below MAX_START_V. Inside, a missing reading is left out of the fit (exact);
    a period whose command is unknown (its reading, which named the command, was lost,
    or the command is not in the log) is bridged by linear interpolation between its
    neighbours when at most MAX_BRIDGE periods in a row and MAX_BRIDGED of the sweep
    are, and refused with the counts otherwise. The bridge is a guess (at a step, such as
    the run's end, the midpoint is far from either side), so the readings it can move,
    from the bridged period to BRIDGE_SETTLE samples after it, are left out of the fit
    too: one period's voltage is forgotten by then (the stack's impulse response at 643 Hz,
    damping 0.75, has decayed to 1e-4 after 8 samples), and the interpolated value, lying
    between its neighbours, adds no extremum to the hysteresis memory."""
    lo, hi = int(s[0]), int(s[-1])
    n = hi - lo
    if n > 50_000_000:
        raise IdentificationError(f"{path}: the Sample numbers span {n} samples; expected one run's log")
    big_u = np.full(n + 1, np.nan)
    big_y = np.full(n + 1, np.nan)
    big_u[s - lo] = u_s
    big_y[s - lo] = y_s
    u, y = big_u[1:], big_y[1:]          # k: the period [lo + k, lo + k + 1) and the reading at its end
    known = np.isfinite(u)
    if not known.any():
        raise IdentificationError(f"{path}: no reading names a command that is in the log; expected the bench's "
                                  "BENCH_CMD frames and the node's NODE_SENSOR frames of one run")
    a, b = int(np.argmax(known)), int(len(known) - np.argmax(known[::-1]))
    u, y, known = u[a:b].copy(), y[a:b], known[a:b]
    first = lo + a
    if not rest and u[0] > MAX_START_V:
        raise IdentificationError(
            f"{path}: begins in the middle of a drive ({u[0]:.1f} V at Sample {first}): the actuator's motion and "
            f"hysteresis there are unknown; expected a log that starts at rest (from the run's START, or below "
            f"{MAX_START_V:g} V)")
    gaps = _runs(~known)
    bridged = int((~known).sum())
    longest = max((r[1] - r[0] for r in gaps), default=0)
    if longest > MAX_BRIDGE or bridged > MAX_BRIDGED * len(u):
        raise IdentificationError(
            f"{path}: {bridged} of {len(u)} periods have an unknown command ({len(gaps)} gap(s), the longest "
            f"{longest} samples); expected at most {MAX_BRIDGE} in a row and {100 * MAX_BRIDGED:g} % of the log "
            "(lost NODE_SENSOR frames or BENCH_CMD frames missing from the log): record the sweep again")
    missing = int((~np.isfinite(y)).sum())
    y = y.copy()
    if bridged:
        k = np.arange(len(u))
        u[~known] = np.interp(k[~known], k[known], u[known])
        for g0, g1 in gaps:
            y[g0:g1 + BRIDGE_SETTLE] = np.nan
    notes = {**notes, "first_sample": first, "samples": len(u), "missing_readings": missing,
             "bridged_commands": bridged, "bridged_gaps": len(gaps),
             "left_out_after_bridges": int((~np.isfinite(y)).sum()) - missing}
    sw = Sweep(str(path), u, y, float(temperature_c), ts, first, notes)
    check(sw, sat)
    return sw


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of every run of True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


CLOSED_LOOP_HINT = ("expected open-loop drives: hil run --controller open-loop --drive chirp:1:100:0:100 "
                    "(or sine:1:0:100, step:0.05:0:60)")


def closed_loop_statistic(sw: Sweep, lags: int = CLOSED_LOOP_LAGS) -> tuple[float, float]:
    """How much the command follows the sensor: the partial correlation rho of u[k] with
    the reading the controller had when it computed it (the sensor at sample k, y[k-1]),
    both regressed on the last ``lags`` commands and readings before (so the sweep's own
    shape and the plant's response to it drop out), and its z score rho sqrt(n).

    An open-loop drive does not depend on the sensor: |rho| < 0.03 on the bench's sine,
    chirp and step drives; a closed loop feeds the reading's noise into the command:
    |rho| > 0.99 for PID, MPC and FFFB at the default noise, 0.27 for PID with no sensor
    noise at all (the ADC's steps alone). Decision: closed-loop from |rho| >=
    CLOSED_LOOP_RHO with |z| >= CLOSED_LOOP_Z (tested on both kinds of logs)."""
    u, y = sw.u, sw.y
    n = len(u)
    if n <= 2 * lags + 10:
        return 0.0, 0.0
    k = np.arange(lags + 1, n)
    cols = [u[k - i] for i in range(1, lags + 1)] + [y[k - 1 - i] for i in range(1, lags + 1)]
    reg = np.column_stack(cols + [np.ones(len(k))])
    target_u, target_y = u[k], y[k - 1]
    ok = np.all(np.isfinite(reg), axis=1) & np.isfinite(target_y)
    if ok.sum() <= 4 * lags:
        return 0.0, 0.0
    reg, target_u, target_y = reg[ok], target_u[ok], target_y[ok]

    def resid(t):
        th, *_ = np.linalg.lstsq(reg, t, rcond=None)
        return t - reg @ th
    eu, ey = resid(target_u), resid(target_y)
    su, sy = float(np.std(eu)), float(np.std(ey))
    if su < 1e-9 or sy < 1e-12:          # nothing left to correlate (a constant drive)
        return 0.0, 0.0
    rho = float(np.mean((eu - eu.mean()) * (ey - ey.mean())) / (su * sy))
    return rho, rho * float(np.sqrt(len(eu)))


def refuse_closed_loop(sw: Sweep) -> None:
    rho, z = closed_loop_statistic(sw)
    sw.notes["closed_loop_rho"] = rho
    if abs(rho) >= CLOSED_LOOP_RHO and abs(z) >= CLOSED_LOOP_Z:
        raise IdentificationError(
            f"{sw.path}: a closed-loop log: the command follows the sensor's noise (partial correlation "
            f"{rho:+.2f}, z {z:+.0f}), which biases a fit of the plant; this identification is for open-loop "
            "logs only; " + CLOSED_LOOP_HINT)


def check(sw: Sweep, sat: float) -> None:
    dur = len(sw.u) * sw.ts
    if dur < MIN_SECONDS:
        raise IdentificationError(f"{sw.path}: too short ({dur:.3f} s); expected at least {MIN_SECONDS} s of sweep")
    span = float(np.ptp(sw.u))
    if span < MIN_EXCITATION_V:
        raise IdentificationError(f"{sw.path}: no excitation (the drive spans {span:.2f} V); expected at least "
                                  f"{MIN_EXCITATION_V:g} V, e.g. sine:1:0:100 or chirp:1:100:0:100")
    if sat > 0.005:
        raise IdentificationError(f"{sw.path}: saturated: the sensor sits at the end of its range in "
                                  f"{100 * sat:.1f} % of the samples; expected a sweep inside the sensor range")
    if sw.measured.sum() < 0.5 * len(sw.y):
        raise IdentificationError(f"{sw.path}: readings for only {sw.measured.sum()} of {len(sw.y)} samples; "
                                  "expected a log with most of its NODE_SENSOR frames")
