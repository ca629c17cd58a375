"""Model identification from recorded open-loop sweeps (``hil identify``).

Input: bus logs (.blf/.asc, decoded with the DBC) or run.rrd recordings of open-loop
drives in which the six operational channels carry the same voltage and the backups
are off. Output: a ``ModelDescription`` TOML that MPC, FFFB and the observers accept.

Model (eq. 1-4, trap 1): y = L[F] + offset, where L is x'' + (b/m) x' + (k/m) x =
(k/m) F (unit DC gain) and F = d33 (psi u - sum_i w_i H_i[u]). For fixed (k/m, b/m),
y is *linear* in (d33 psi, d33 w_1..N, offset), because each backlash output H_i[u]
is computed from u alone once the thresholds are fixed. The fit is therefore a variable
projection: an outer nonlinear least-squares fit of (k/m, b/m) (log-parametrised,
started at Table I), each evaluation solving the inner linear least-squares problem
exactly, with every regressor filtered through the exact ZOH of L.

* Thresholds: ``eq3`` (j_i = (i - 1)/N * u_max, eq. 3, the default), ``table``
  (Table I's) or ``refined`` (eq. 3's, then fitted to the data together with the
  dynamics: the paper's "exact values of thresholds can also be identified by
  open-loop test"; see _refine_thresholds).
* Identifiability (decision): an operator with threshold 0 is the identity,
  H_1[u] = u (eq. 3 gives j_1 = 0; Table I has j_1 = 1.4e-4 V). Its weight cannot be
  told apart from d33: d33 (psi u - w_1 u - ...) has one coefficient on u. The
  identified model sets w_1 = 0 and absorbs it: d33' = d33 (1 - w_1),
  w_i' = w_i / (1 - w_1), psi' = (psi - w_1) / (1 - w_1). Input-output behaviour, and
  therefore every controller and observer built on it, is the same; tests compare
  these identifiable combinations. The weights are constrained so that the inverse exists: if an
  unconstrained weight set makes a partial sum reach 1, the fit is redone with
  bounds |w_i| <= 0.9 (scipy lsq_linear).
* Temperatures: the logs are grouped by their internal thermocouple (NODE_TEMPS frames,
  or /temperature/internal_tc in a recording). Dynamics and weights come from the group
  closest to 22 °C, where psi = 1 by definition; every other group gets its own gain and
  psi(T) = gain(T) / gain(22 °C): a temperature-scheduled model.
* Transfer function: a second-order G(s) = g0 (k/m) / (s^2 + (b/m) s + k/m), with g0
  the least-squares linear gain from u to y (it holds the mean hysteresis slope, as the
  DC gain of eq. 20 does).
* Fit quality: the identified model simulated on every log, RMSE and MAXE in µm and in
  % of the identified stroke (0-100 V). The paper reaches 0.18 µm / 1.8 % at 22 °C.
* Refusals, each naming the log: shorter than 0.5 s; less than 10 V of excitation;
  sensor at the end of its range for more than 0.5 % of the samples (saturated); the
  operational channels not driven equally or a backup on; no dynamics in the data
  (the fit of k/m and b/m runs to its bounds).
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares, lsq_linear
from scipy.signal import lfilter

from controllers.lti import tf2ss, zoh
from controllers.model import PSI_MARGIN_C, PI_THRESHOLDS, ModelDescription
from firmware_model import protocol as P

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
BRIDGE_SETTLE = 8       # readings after a bridged period left out of the fit (see _assemble)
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
        sw = _from_rrd(path, cal, temperature_c)
    elif path.suffix in (".blf", ".asc"):
        sw = _from_bus_log(path, cal, temperature_c)
    else:
        raise IdentificationError(f"{path}: expected a bus log (.blf, .asc) or a recording (.rrd)")
    _refuse_closed_loop(sw)
    return sw


def _from_bus_log(path: Path, cal: Calibration, temperature_c: float | None) -> Sweep:
    """A bus log as a board writes it, read by the DBC alone.

    Alignment (decision): every NODE_SENSOR frame carries the node's Sample number s and
    the alive counter of the BENCH_CMD the node held over the period that ended at s. The
    held voltage is that command's, found as the last BENCH_CMD with that counter logged
    before the reading (after the last START, if the log has one); outside the running
    state the node drives 0 V, and so it does running after a START until its first
    command arrives (a real-time node samples from the START on). So nothing depends on where the Sample counter starts, on
    commands the node refused or never received, or on the order of the bench's
    retries. Duplicated readings (the same Sample twice, same content) are dropped and
    counted; two different readings for one Sample are refused. A lost reading leaves a
    hole in the data (left out of the fit) and its period's command unknown: see
    _assemble."""
    import can
    cmd = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)         # raw DAC codes, CRC checked
    sensor = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS)  # raw ADC code
    control = P.codec("NODE_CONTROL")
    temps = P.codec("NODE_TEMPS")
    held_by: dict[int, tuple] = {}      # unwrapped counter -> (per-layer volts or None if unequal, backups on)
    rows: dict[int, tuple] = {}         # unwrapped Sample -> (u held over the period ending there, ADC code)
    tcs: list[float] = []
    notes = {"duplicate_readings": 0, "bad_crc": 0, "commands_missing_by_counter": 0, "repeated_commands": 0,
             "readings_after_stop": 0, "repeated_starts": 0}
    rest = False                        # the log shows the node at rest before its first command
    started = False                     # a START is logged and no BENCH_CMD after it yet
    ran = stopped = False               # running readings seen; then one outside running: the end
    state = None                        # the node's state in its last reading
    holding = False                     # a reading since the START has named a logged command
    last = None                         # the last command's unwrapped counter
    prev_raw, base = None, 0
    unequal = backups = 0
    try:
        for msg in can.LogReader(str(path)):
            if msg.is_error_frame:
                continue
            fid = msg.arbitration_id
            data = bytes(msg.data)
            try:
                if fid == P.ID_CMD:
                    v = cmd.unpack(data)
                    if v is None:
                        notes["bad_crc"] += 1
                        continue
                    c = v[0]
                    d = 1 if last is None else (c - last) & 0xFF
                    if d == 0:
                        notes["repeated_commands"] += 1     # the node refuses a repeat: the first holds
                        continue
                    if last is not None and d <= 15:
                        notes["commands_missing_by_counter"] += d - 1
                    last = c if last is None else last + d
                    started = False
                    op = [v[2 + ch] for ch in OPERATIONAL]
                    volts = cal.code_to_volts(op[0]) if max(op) - min(op) <= 1 else None
                    held_by[last] = (volts, bool(v[1] & 0x81))
                    held_by.pop(last - 256, None)
                elif fid == P.ID_SENSOR:
                    v = sensor.unpack(data)
                    if v is None:
                        notes["bad_crc"] += 1
                        continue
                    raw = v[5]
                    if prev_raw is not None:
                        d = (raw - prev_raw) & 0xFFFFFFFF
                        base += d - (1 << 32) if d >= 1 << 31 else d
                    else:
                        base = raw
                    prev_raw = raw
                    state = v[1]
                    if stopped:
                        notes["readings_after_stop"] += 1
                        continue
                    if v[1] == P.STATE_RUNNING:
                        ran = True
                        # the echo names a command at most 127 behind the last logged one; one
                        # "ahead" of it was not logged (yet): unknown
                        back = None if last is None else (last - v[0]) & 0xFF
                        held = held_by.get(last - back) if back is not None and back < 128 else None
                        if held is not None:
                            holding = True
                        if held is None and (started or (rest and not holding and v[0] == 0)):
                            # before the node holds its first command (its echo is still the
                            # initial 0, though the bench's first one may be logged already)
                            u = 0.0          # running before the first command: the codes READY zeroed
                        elif held is None:
                            u = np.nan
                        elif held[1]:
                            backups += 1
                            u = np.nan
                        elif held[0] is None:
                            unequal += 1
                            u = np.nan
                        else:
                            u = held[0]
                    elif ran:
                        # stopped (STOP or SAFE): the node went to 0 V inside the period before
                        # this reading, at a moment no frame tells; the sweep ends before it
                        stopped = True
                        notes["readings_after_stop"] += 1
                        continue
                    else:
                        u = 0.0
                        if not held_by:
                            rest = True
                    row = (u, v[4])
                    old = rows.get(base)
                    if old is not None:
                        if old[1] != row[1]:
                            raise IdentificationError(
                                f"{path}: NODE_SENSOR Sample {raw} appears twice with different readings "
                                f"(ADC {old[1]} and {row[1]}); expected one reading per sample")
                        notes["duplicate_readings"] += 1
                        continue
                    rows[base] = row
                elif fid == P.ID_TEMPS:
                    if temps.crc_ok(data):
                        tcs.append(temps.decode(data)["InternalTc"])
                elif fid == P.ID_CONTROL and len(data) == control.length and control.crc_ok(data):
                    if control.decode(data)["Request"] == P.REQ_START and state == P.STATE_RUNNING:
                        notes["repeated_starts"] += 1   # the node refuses START while running
                    elif control.decode(data)["Request"] == P.REQ_START:
                        held_by.clear()      # commands from before the START were never held in this run
                        last = None
                        holding = False
                        rest = started = True   # a node STARTs from READY, at 0 V
            except P.ProtocolError as e:
                raise IdentificationError(f"{path}: frame 0x{fid:03x} does not match the DBC: {e}") from None
    except IdentificationError:
        raise
    except Exception as e:
        raise IdentificationError(f"{path}: not a readable bus log: {type(e).__name__}: {e}") from None
    if backups:
        raise IdentificationError(f"{path}: a backup channel is enabled in {backups} held command(s); expected "
                                  "open-loop sweeps on the six operational layers only")
    if unequal:
        raise IdentificationError(f"{path}: the operational channels are not driven equally in {unequal} held "
                                  "command(s); expected the same voltage on channels 2-7")
    if not rows:
        raise IdentificationError(f"{path}: no BENCH_CMD/NODE_SENSOR frames; expected a bench bus log")
    s = np.array(sorted(rows))
    u_s = np.array([rows[k][0] for k in s], dtype=float)
    codes = np.array([rows[k][1] for k in s], dtype=float)
    y_s = np.array([cal.adc_to_um(int(c)) for c in codes])
    adc_max = (1 << cal.adc_bits) - 1
    sat = float(np.mean((codes <= 0) | (codes >= adc_max)))
    temp = _temperature(path, float(np.median(tcs)) if tcs else None, temperature_c, "NODE_TEMPS frames")
    return _assemble(path, s, u_s, y_s, rest=rest, sat=sat, temperature_c=temp, ts=cal.ts, notes=notes)


def _temperature(path, found: float | None, given: float | None, what: str) -> float:
    if found is not None:
        return found
    if given is None:
        raise IdentificationError(f"{path}: no {what}, so the log's temperature is unknown; pass --temperature T "
                                  "(°C, used for the logs that carry none)")
    return float(given)


def _assemble(path, s: np.ndarray, u_s: np.ndarray, y_s: np.ndarray, *, rest: bool, sat: float,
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
    _check(sw, sat)
    return sw


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of every run of True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _from_rrd(path: Path, cal: Calibration, temperature_c: float | None) -> Sweep:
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
    temp = _temperature(path, float(np.nanmedian(tc[1])) if tc is not None and len(tc[1]) else None, temperature_c,
                        "/temperature/internal_tc")
    lo, hi = cal.adc_to_um(0), cal.adc_to_um((1 << cal.adc_bits) - 1)
    yy = y[np.isfinite(y)]
    sat = float(np.mean((yy <= lo + 1e-6) | (yy >= hi - 1e-6))) if len(yy) else 1.0
    return _assemble(path, ks, u_s, y_s, rest=True, sat=sat, temperature_c=temp, ts=cal.ts,
                     notes={"duplicate_readings": int(len(t_y) - len(ky))})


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


def _refuse_closed_loop(sw: Sweep) -> None:
    rho, z = closed_loop_statistic(sw)
    sw.notes["closed_loop_rho"] = rho
    if abs(rho) >= CLOSED_LOOP_RHO and abs(z) >= CLOSED_LOOP_Z:
        raise IdentificationError(
            f"{sw.path}: a closed-loop log: the command follows the sensor's noise (partial correlation "
            f"{rho:+.2f}, z {z:+.0f}), which biases a fit of the plant; this identification is for open-loop "
            "logs only; " + CLOSED_LOOP_HINT)


def _check(sw: Sweep, sat: float) -> None:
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


def backlash_outputs(u: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """H_i[u] of eq. (4) for every sample and operator (memory starts at 0).

    Computed per monotone run of u rather than per sample: while u does not fall,
    min(u_k + r, H_{k-1}) = H_{k-1} (H never leaves [u - r, u + r]), so
    H_k = max(H_start, u_k - r) over the whole run; while it falls, H_k = min(H_start,
    u_k + r). A sweep has a few hundred runs against thousands of samples, which makes
    threshold refinement (hundreds of evaluations) affordable. Equal to the per-sample
    recursion (tested)."""
    u = np.asarray(u, float)
    r = np.asarray(thresholds, float)
    n = len(u)
    out = np.empty((n, len(r)))
    if n == 0:
        return out
    out[0] = np.maximum(u[0] - r, np.minimum(u[0] + r, 0.0))
    if n == 1:
        return out
    step = np.sign(np.diff(u))
    nz = np.flatnonzero(step)
    if nz.size == 0:   # constant input: the state stays where sample 0 left it
        out[1:] = out[0]
        return out
    # a flat step keeps the direction before it (the first flat steps: the first direction)
    idx = np.maximum.accumulate(np.where(step != 0, np.arange(n - 1), 0))
    idx[:nz[0]] = nz[0]
    direction = step[idx]                                  # direction of the step into sample k + 1
    starts = np.flatnonzero(np.diff(direction)) + 1        # run boundaries, in step indices
    bounds = np.concatenate([[0], starts, [n - 1]]) + 1    # run j covers samples bounds[j]..bounds[j+1]-1
    h = out[0]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if direction[a - 1] > 0:
            np.maximum(h, u[a:b, None] - r, out=out[a:b])
        else:
            np.minimum(h, u[a:b, None] + r, out=out[a:b])
        h = out[b - 1]
    return out


def _filter_coeffs(k_m: float, b_m: float, ts: float):
    """lfilter coefficients of the exact ZOH of x'' + b_m x' + k_m x = k_m F, mapping
    F[k] (held over [k, k+1)) to x at sample k+1: with x_{k+1} = Ad x_k + Bd F_k,
    X(z) z = C adj(zI - Ad) Bd / det(zI - Ad) F(z)."""
    a = np.array([[0.0, 1.0], [-k_m, -b_m]])
    ad, bd = zoh(a, np.array([[0.0], [k_m]]), ts)
    b0, b1 = bd[0, 0], bd[1, 0]
    num = np.array([b0, ad[0, 1] * b1 - ad[1, 1] * b0])
    den = np.array([1.0, -np.trace(ad), np.linalg.det(ad)])
    return num, den


ZERO_THRESHOLD_V = 0.1  # operators below this threshold are the identity (absorbed, weight 0)


def _regressors(sw: Sweep, thresholds: np.ndarray) -> np.ndarray:
    """u and the outputs of the operators with a non-zero threshold."""
    h = backlash_outputs(sw.u, thresholds[thresholds >= ZERO_THRESHOLD_V])
    return np.column_stack([sw.u, h])


def _fit_linear(phi_f: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least squares of y on the filtered regressors plus a constant offset."""
    a = np.column_stack([phi_f, np.ones(len(y))])
    theta, *_ = np.linalg.lstsq(a, y, rcond=None)
    return theta


THRESHOLD_CHOICES = ("eq3", "table", "refined")
MIN_THRESHOLD_GAP_V = 0.5   # refined thresholds closer than this are collinear operators


def _variable_projection(ref: list[Sweep], ts: float):
    """residual(p, thr) of the sweeps at the reference temperature for log-dynamics p =
    (log k/m, log b/m) and thresholds thr, the linear parameters solved exactly inside.
    The regressors depend on the thresholds only: they are kept for the last thresholds
    seen (the dynamics fit never changes them; the refinement's steps in k/m and b/m
    reuse them)."""
    y = np.concatenate([sw.y[sw.measured] for sw in ref])
    masks = [sw.measured for sw in ref]
    last: dict = {}

    def regressors(thr):
        key = np.asarray(thr, float).tobytes()
        if key not in last:
            last.clear()
            last[key] = [_regressors(sw, thr) for sw in ref]
        return last[key]

    def residual(p, thr, want_theta=False):
        k_m, b_m = np.exp(p)
        num, den = _filter_coeffs(k_m, b_m, ts)
        phi = np.vstack([lfilter(num, den, r, axis=0)[m] for r, m in zip(regressors(thr), masks)])
        theta = _fit_linear(phi, y)
        res = phi @ theta[:-1] + theta[-1] - y
        return (res, theta) if want_theta else res
    return residual


def _refine_thresholds(residual, p: np.ndarray, thr0: np.ndarray, u_max: float,
                       say: Callable[[str], None] = lambda _msg: None):
    """Thresholds refined by the open-loop data (the paper: "the exact values of
    thresholds can also be identified by open-loop test"), with the dynamics refitted
    alongside and the weights still solved exactly inside.

    Decision: the operator at threshold 0 (the identity, absorbed into d33) stays fixed;
    the others move within [ZERO_THRESHOLD_V, u_max] (an operator at u_max never acts).
    The output is piecewise linear in each threshold, so the fit uses finite differences
    of 0.05 V, wider than the DAC's step. Thresholds that end up closer together than
    MIN_THRESHOLD_GAP_V describe one operator: the pair is kept (their weights split the
    same effect) and the report says how many such pairs there are."""
    live = thr0 >= ZERO_THRESHOLD_V
    x0 = np.concatenate([p, thr0[live]])
    lb = np.concatenate([np.log([1e5, 10.0]), np.full(live.sum(), ZERO_THRESHOLD_V)])
    ub = np.concatenate([np.log([1e9, 1e6]), np.full(live.sum(), u_max)])

    def thr_of(x):
        thr = thr0.copy()
        thr[live] = x[2:]
        return thr

    calls = [0, time.perf_counter() + 1.0]

    def fun(x):
        r = residual(x[:2], thr_of(x))
        calls[0] += 1
        if time.perf_counter() > calls[1]:
            calls[1] = time.perf_counter() + 1.0
            say(f"  refining: {calls[0]} evaluations, fit RMSE {np.sqrt(np.mean(r ** 2)):.4f} µm")
        return r

    sol = least_squares(fun, np.clip(x0, lb, ub), bounds=(lb, ub),
                        diff_step=np.concatenate([[1e-3, 1e-3], 0.05 / np.maximum(x0[2:], 1.0)]),
                        x_scale=np.concatenate([[1.0, 1.0], np.full(live.sum(), 10.0)]), max_nfev=200)
    thr = np.sort(thr_of(sol.x))
    return sol.x[:2], thr, int(np.sum(np.diff(thr[thr >= ZERO_THRESHOLD_V]) < MIN_THRESHOLD_GAP_V))


def identify(sweeps: list[Sweep], *, thresholds: str = "eq3", u_max: float = 100.0,
             progress: Callable[[str], None] | None = None) -> tuple[ModelDescription, dict]:
    """Identify the model; thresholds per ``eq3`` (the default), ``table`` (Table I) or
    ``refined`` (eq. 3 first, then fitted to the data: see _refine_thresholds).
    ``progress`` receives a line at each stage, and about once a second while the
    refinement runs (it takes seconds on long sweeps)."""
    say = progress or (lambda _msg: None)
    if not sweeps:
        raise IdentificationError("no sweeps to identify from")
    if thresholds in ("eq3", "refined"):
        thr = np.arange(N_OPERATORS) / N_OPERATORS * u_max
    elif thresholds == "table":
        thr = np.array(PI_THRESHOLDS)
    else:
        raise ConfigError(f"thresholds: expected one of {', '.join(THRESHOLD_CHOICES)}, got {thresholds!r}")
    groups: dict[float, list[Sweep]] = {}
    for sw in sweeps:
        groups.setdefault(round(sw.temperature_c), []).append(sw)
    t_ref = min(groups, key=lambda t: abs(t - 22.0))
    ref = groups[t_ref]
    ts = ref[0].ts
    residual = _variable_projection(ref, ts)
    say(f"fitting the dynamics and weights on {len(ref)} log(s) at {t_ref:g} °C "
        f"({sum(len(sw.u) for sw in ref):,} samples), thresholds {thresholds}")

    p0 = np.log([1.63e7, 6.07e3])
    lb, ub = np.log([1e5, 10.0]), np.log([1e9, 1e6])
    sol = least_squares(lambda p: residual(p, thr), p0, bounds=(lb, ub), x_scale=1.0, diff_step=1e-3)
    if np.any(np.isclose(sol.x, lb, rtol=1e-3)) or np.any(np.isclose(sol.x, ub, rtol=1e-3)):
        raise IdentificationError("the dynamics are not identifiable from these logs (k/m or b/m ran to its "
                                  "bound); include a step (step:0.05:0:50) or a 50-100 Hz sweep")
    refinement = None
    if thresholds == "refined":
        rms0 = float(np.sqrt(np.mean(residual(sol.x, thr) ** 2)))
        say(f"refining the thresholds from eq. (3)'s (fit RMSE {rms0:.4f} µm)")
        t0 = time.perf_counter()
        x, thr, merged = _refine_thresholds(residual, sol.x, thr, u_max, say)
        sol.x = x
        refinement = {"start": "eq3", "rmse_before_um": rms0,
                      "rmse_after_um": float(np.sqrt(np.mean(residual(x, thr) ** 2))), "merged_pairs": merged}
        say(f"refined in {time.perf_counter() - t0:.1f} s: fit RMSE {refinement['rmse_after_um']:.4f} µm")
    regs = [_regressors(sw, thr) for sw in ref]
    k_m, b_m = (float(v) for v in np.exp(sol.x))
    _, theta = residual(sol.x, thr, want_theta=True)
    live = thr >= ZERO_THRESHOLD_V
    gain, c = float(theta[0]), theta[1:-1]
    weights = np.zeros(len(thr))
    weights[live] = -c / gain
    slope = np.max(np.abs(np.cumsum(weights[np.argsort(thr)])))
    constrained = False
    if slope >= 0.95:
        constrained = True
        num, den = _filter_coeffs(k_m, b_m, ts)
        phi = np.vstack([lfilter(num, den, r, axis=0)[sw.measured] for r, sw in zip(regs, ref)])
        y = np.concatenate([sw.y[sw.measured] for sw in ref])
        a = np.column_stack([phi, np.ones(len(y))])
        n = phi.shape[1]
        # bounds on c = -gain w: |w| <= 0.9 with gain from the unconstrained fit
        lo = np.concatenate([[0.0], np.full(n - 1, -0.9 * gain), [-np.inf]])
        hi = np.concatenate([[np.inf], np.full(n - 1, 0.9 * gain), [np.inf]])
        theta = lsq_linear(a, y, bounds=(lo, hi)).x
        gain = float(theta[0])
        weights = np.zeros(len(thr))
        weights[live] = -theta[1:-1] / gain
    d33 = gain  # psi = 1 at the reference temperature
    # psi at the other temperatures: same dynamics and weights, own gain
    psi = {float(t_ref): 1.0}
    num, den = _filter_coeffs(k_m, b_m, ts)
    for t, sws in sorted(groups.items()):
        if t == t_ref:
            continue
        phi_u, phi_h, ys = [], [], []
        for sw in sws:
            r = lfilter(num, den, _regressors(sw, thr), axis=0)[sw.measured]
            phi_u.append(r[:, 0])
            phi_h.append(r[:, 1:] @ (-d33 * weights[live]))
            ys.append(sw.y[sw.measured])
        pu, ph, yy = np.concatenate(phi_u), np.concatenate(phi_h), np.concatenate(ys)
        a = np.column_stack([pu, np.ones(len(yy))])
        th, *_ = np.linalg.lstsq(a, yy - ph, rcond=None)
        psi[float(t)] = float(th[0] / d33)
    # a second-order G(s) with the least-squares linear gain from u to y
    y_lin = np.concatenate([lfilter(num, den, sw.u)[sw.measured] for sw in ref])
    y_all = np.concatenate([sw.y[sw.measured] for sw in ref])
    g0 = float(np.linalg.lstsq(np.column_stack([y_lin, np.ones(len(y_lin))]), y_all, rcond=None)[0][0])
    model = ModelDescription(k_m=k_m, b_m=b_m, kd33_m=d33 * 1e-6 * k_m, pi_weights=tuple(float(w) for w in weights),
                             pi_thresholds=tuple(float(r) for r in thr), g_num=(g0 * k_m,), g_den=(1.0, b_m, k_m),
                             psi={float(k): v for k, v in psi.items()},
                             source=f"hil identify: {len(sweeps)} log(s), {len(groups)} temperature(s), "
                                    f"reference {t_ref:g} °C, thresholds {thresholds}")
    model.validate("identified model")
    stroke = float(simulate_model(model, np.linspace(0, 100, 2001), ts, settle=True)[-1])
    fits = []
    for sw in sweeps:
        m = sw.measured
        yhat = simulate_model(model, sw.u, ts, psi=model.psi_at(sw.temperature_c))[m]
        off = float(np.mean(sw.y[m] - yhat))
        e = sw.y[m] - yhat - off
        fits.append({"log": sw.path, "temperature_c": sw.temperature_c, "samples": len(sw.u), **sw.notes,
                     "rmse_um": float(np.sqrt(np.mean(e ** 2))), "maxe_um": float(np.max(np.abs(e))),
                     "rmse_pct_stroke": float(100 * np.sqrt(np.mean(e ** 2)) / stroke),
                     "maxe_pct_stroke": float(100 * np.max(np.abs(e)) / stroke)})
    report = {"k_m": k_m, "b_m": b_m, "kd33_m": model.kd33_m, "d33_um_per_v": d33,
              "natural_frequency_hz": float(np.sqrt(k_m) / (2 * np.pi)), "damping": float(b_m / (2 * np.sqrt(k_m))),
              "pi_weights": list(model.pi_weights), "pi_thresholds": list(model.pi_thresholds),
              "weights_constrained": constrained, "thresholds": thresholds, "threshold_refinement": refinement,
              "psi": {str(k): v for k, v in psi.items()},
              "psi_valid_c": [min(psi) - PSI_MARGIN_C, max(psi) + PSI_MARGIN_C],
              "reference_temperature_c": float(t_ref), "stroke_um": stroke, "fits": fits}
    return model, report


def simulate_model(model: ModelDescription, u: np.ndarray, ts: float, psi: float = 1.0, settle: bool = False):
    """Output of the identified model for a drive u (µm, response to u[k] at k+1)."""
    thr = np.asarray(model.pi_thresholds)
    h = backlash_outputs(u, thr) @ np.asarray(model.pi_weights)
    f = model.d33_um_per_v * (psi * u - h)
    if settle:
        return f
    num, den = _filter_coeffs(model.k_m, model.b_m, ts)
    return lfilter(num, den, f)


MAX_PLOTTED_LOGS = 8


def plot_fit(model: ModelDescription, sweeps: list[Sweep], path: str | Path) -> Path:
    """A picture of the fit (the analogue of the paper's Fig. 4), one row per log (the
    first MAX_PLOTTED_LOGS): measured and model displacement over time, the model error,
    and the hysteresis loop (displacement against voltage, less the best straight line,
    since the loop is only ~2 % of the stroke wide). A last row sets the identified G(s)
    against the paper's eq. (20)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    path = Path(path)
    shown = sweeps[:MAX_PLOTTED_LOGS]
    fig, axes = plt.subplots(len(shown) + 1, 3, figsize=(13, 2.5 * (len(shown) + 1)), squeeze=False,
                             gridspec_kw={"width_ratios": [2.2, 2.2, 1.3]})
    _plot_transfer_functions(axes[-1], model, shown[0].ts, shown)
    for row, sw in zip(axes, shown):
        yhat = simulate_model(model, sw.u, sw.ts, psi=model.psi_at(sw.temperature_c))
        yhat = yhat + float(np.nanmean(sw.y - yhat))
        e = sw.y - yhat          # NaN where a reading was lost: a gap in the lines
        t = np.arange(1, len(sw.u) + 1) * sw.ts
        name = Path(sw.path).parent.name or Path(sw.path).name
        row[0].plot(t, sw.y, color="tab:blue", lw=1.0, label="measured")
        row[0].plot(t, yhat, color="tab:orange", lw=0.8, ls="--", label="model")
        row[0].set_title(f"{name}  ({sw.temperature_c:.1f} °C)", fontsize=9, loc="left")
        row[0].set_ylabel("µm")
        row[1].plot(t, 1e3 * e, color="tab:red", lw=0.6)
        row[1].set_title(f"model error: RMSE {np.sqrt(np.nanmean(e ** 2)):.4f} µm, MAXE {np.nanmax(np.abs(e)):.4f} µm",
                         fontsize=9, loc="left")
        row[1].set_ylabel("nm")
        # the loop is ~2 % of the stroke wide: show it against the best straight line; of a
        # sweep with many cycles (a chirp) only its first two loops, the slow ones (all of
        # them drawn over each other are a solid blob)
        m = sw.measured
        line = np.polyfit(sw.u[m], sw.y[m], 1)
        end, loops = _first_loops(sw.u, 2)
        row[2].plot(sw.u[:end], (sw.y - np.polyval(line, sw.u))[:end], color="tab:blue", lw=0.8)
        row[2].plot(sw.u[:end], (yhat - np.polyval(line, sw.u))[:end], color="tab:orange", lw=0.6, ls="--")
        row[2].set_title("hysteresis: y − best line in u" + (f" (first {loops})" if end < len(sw.u) else ""),
                         fontsize=9, loc="left")
        row[2].set_ylabel("µm")
        for ax in row:
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8, loc="upper left")
    axes[-2][0].set_xlabel("time (s)")
    axes[-2][1].set_xlabel("time (s)")
    axes[-2][2].set_xlabel("volts per layer (V)")
    more = f" (first {MAX_PLOTTED_LOGS} of {len(sweeps)} logs)" if len(sweeps) > len(shown) else ""
    fig.suptitle(f"identified model against the sweeps{more}: {model.source}", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _first_loops(u: np.ndarray, loops: int) -> tuple[int, int]:
    """(end, loops): the samples up to the end of the first ``loops`` loops of u (a loop:
    up and back down, two reversals), or all of them when u has no more than that."""
    d = np.diff(u)
    d = d[np.abs(d) > 1e-6 * max(float(np.ptp(u)), 1e-12)]
    idx = np.flatnonzero(np.abs(np.diff(u)) > 1e-6 * max(float(np.ptp(u)), 1e-12))
    if len(d) < 3:
        return len(u), 0
    rev = idx[1:][np.sign(d[1:]) != np.sign(d[:-1])]
    if len(rev) <= 2 * loops + 2:
        return len(u), 0
    return int(rev[2 * loops]) + 1, loops


FRF_SEGMENT = 1024        # samples per Welch segment: 2.4 Hz resolution at 2.5 kHz
FRF_MIN_COHERENCE = 0.9   # measured points drawn where the coherence reaches this


def measured_frf(sw: Sweep) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(f Hz, H1 = Pyu/Puu in µm/V, coherence) of a sweep by Welch's method (Hann
    segments of FRF_SEGMENT, half overlap, detrended); lost readings are interpolated for
    the estimate. H1 carries the hysteresis (it is the best linear fit at each frequency),
    so its gain sits near the loop's mean slope, as G(s)'s DC gain does."""
    from scipy.signal import coherence, csd, welch
    y = sw.y.copy()
    bad = ~np.isfinite(y)
    if bad.any():
        k = np.arange(len(y))
        y[bad] = np.interp(k[bad], k[~bad], y[~bad])
    n = min(FRF_SEGMENT, len(y) // 4)
    fs = 1.0 / sw.ts
    f, puu = welch(sw.u, fs=fs, nperseg=n, detrend="linear")
    _, puy = csd(sw.u, y, fs=fs, nperseg=n, detrend="linear")
    _, coh = coherence(sw.u, y, fs=fs, nperseg=n, detrend="linear")
    with np.errstate(divide="ignore", invalid="ignore"):
        h = puy / puu
    return f[1:], h[1:], coh[1:]


def _plot_transfer_functions(row, model: ModelDescription, ts: float, sweeps: list[Sweep] = ()) -> None:
    """Last row of plot_fit: the frequency response measured from the sweeps (H1 by
    Welch's method, points where the coherence is at least FRF_MIN_COHERENCE) against the
    identified G(s) and the paper's eq. (20) (trap 7: G(s) and Table I disagree), as
    magnitude, phase, and the coherence itself."""
    paper = ModelDescription()
    f = np.logspace(0, np.log10(0.5 / ts), 400)
    s_ = 2j * np.pi * f
    for md, label, style in ((model, "identified G(s)", dict(color="tab:orange")),
                             (paper, "paper's eq. (20)", dict(color="tab:gray", ls="--"))):
        g = np.polyval(md.g_num, s_) / np.polyval(md.g_den, s_)
        row[0].loglog(f, np.abs(g), label=label, **style)
        row[1].semilogx(f, np.degrees(np.unwrap(np.angle(g))), **style)
    colors = ("tab:blue", "tab:green", "tab:purple", "tab:brown")
    for i, sw in enumerate(sweeps[:len(colors)]):
        if len(sw.u) < 4 * 64:
            continue
        fm, h, coh = measured_frf(sw)
        good = (coh >= FRF_MIN_COHERENCE) & np.isfinite(h)
        name = Path(sw.path).parent.name or Path(sw.path).name
        row[2].semilogx(fm, coh, color=colors[i], lw=0.8, label=name)
        if good.sum() >= 3:
            row[0].loglog(fm[good], np.abs(h[good]), ".", ms=3, color=colors[i], label=f"measured: {name}")
            row[1].semilogx(fm[good], np.degrees(np.angle(h[good])), ".", ms=3, color=colors[i])
    row[0].set_title("frequency response: magnitude (µm/V)", fontsize=9, loc="left")
    row[0].set_xlabel("Hz")
    row[0].legend(fontsize=7, loc="lower left")
    row[1].set_title("phase (°)", fontsize=9, loc="left")
    row[1].set_xlabel("Hz")
    row[2].axhline(FRF_MIN_COHERENCE, color="grey", lw=0.7, ls=":")
    row[2].set_ylim(0, 1.05)
    row[2].set_title(f"coherence (points drawn from {FRF_MIN_COHERENCE:g})", fontsize=9, loc="left")
    row[2].set_xlabel("Hz")
    if sweeps:
        row[2].legend(fontsize=7, loc="lower left")
    for ax in row:
        ax.grid(alpha=0.3, which="both")


def identify_logs(paths, *, out: str | Path | None = None, thresholds: str = "eq3",
                  plot: str | Path | bool | None = None, progress: Callable[[str], None] | None = None,
                  temperature_c: float | None = None) -> dict:
    """Identify from log files. ``plot``: where to draw the fit (plot_fit); by default
    next to the model file (model.toml -> model.png) when ``out`` is given, ``False``
    for none. ``progress``: see identify(). ``temperature_c``: for logs that carry no
    temperature (refused without it)."""
    say = progress or (lambda _msg: None)
    sweeps = []
    for p in paths:
        sw = load_sweep(p, temperature_c=temperature_c)
        sweeps.append(sw)
        say(f"read {p}: {len(sw.u):,} samples from Sample {sw.first_sample} at {sw.temperature_c:.1f} °C"
            + _repairs(sw.notes))
    model, report = identify(sweeps, thresholds=thresholds, progress=progress)
    if out is not None:
        model.save(out)
        report["model_file"] = str(out)
    if plot is None or plot is True:
        plot = Path(out).with_suffix(".png") if out is not None else None
    if plot:
        report["plot"] = str(plot_fit(model, sweeps, plot))
    return report


def _repairs(notes: dict) -> str:
    """What was found in a log and done about it, for the progress line ('' if nothing)."""
    said = [(notes.get("duplicate_readings"), "duplicated reading(s) dropped"),
            (notes.get("missing_readings"), "lost reading(s) left out"),
            (notes.get("bridged_commands"), "period(s) with an unknown command bridged"),
            (notes.get("commands_missing_by_counter"), "command(s) missing by the alive counter"),
            (notes.get("bad_crc"), "frame(s) with a bad CRC ignored")]
    parts = [f"{n} {what}" for n, what in said if n]
    return f" ({'; '.join(parts)})" if parts else ""
