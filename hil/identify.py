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
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares, lsq_linear
from scipy.signal import lfilter

from controllers.lti import tf2ss, zoh
from controllers.model import PI_THRESHOLDS, ModelDescription
from firmware_model import protocol as P

from .calibration import Calibration
from .errors import ConfigError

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
    y: np.ndarray        # sensor µm at sample k+1 (the response to u[k])
    temperature_c: float
    ts: float


def load_sweep(path: str | Path, cal: Calibration | None = None) -> Sweep:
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
        return _from_rrd(path, cal)
    if path.suffix not in (".blf", ".asc"):
        raise IdentificationError(f"{path}: expected a bus log (.blf, .asc) or a recording (.rrd)")
    import can
    cmd = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)         # raw DAC codes, CRC checked
    sensor = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS)  # raw ADC code
    temps = P.codec("NODE_TEMPS")
    us, ys, tcs = [], {}, []
    try:
        for msg in can.LogReader(str(path)):
            if msg.is_error_frame:
                continue
            fid = msg.arbitration_id
            try:
                if fid == P.ID_CMD:
                    v = cmd.unpack(bytes(msg.data))
                    if v is None:
                        continue     # a frame with a bad CRC carries nothing
                    codes = v[2:10]
                    if v[1] & 0x81:
                        raise IdentificationError(f"{path}: a backup channel is enabled; expected open-loop "
                                                  "sweeps on the six operational layers only")
                    op = [codes[c] for c in OPERATIONAL]
                    if max(op) - min(op) > 1:
                        raise IdentificationError(f"{path}: the operational channels are not driven equally; "
                                                  "expected the same voltage on channels 2-7")
                    us.append(cal.code_to_volts(op[0]))
                elif fid == P.ID_SENSOR:
                    v = sensor.unpack(bytes(msg.data))
                    if v is None:
                        continue
                    ys[v[5]] = v[4]
                elif fid == P.ID_TEMPS:
                    tcs.append(temps.decode(bytes(msg.data))["InternalTc"])
            except P.ProtocolError as e:
                raise IdentificationError(f"{path}: frame 0x{fid:03x} does not match the DBC: {e}") from None
    except IdentificationError:
        raise
    except Exception as e:
        raise IdentificationError(f"{path}: not a readable bus log: {type(e).__name__}: {e}") from None
    if not ys or not us:
        raise IdentificationError(f"{path}: no BENCH_CMD/NODE_SENSOR frames; expected a bench bus log")
    n = min(len(us), max(ys))   # u[k] answered sample k; its response is sample k+1
    codes = np.array([ys.get(k + 1, -1) for k in range(n)], dtype=float)
    ok = codes >= 0
    adc_max = (1 << cal.adc_bits) - 1
    sat = np.mean((codes[ok] <= 0) | (codes[ok] >= adc_max)) if ok.any() else 1.0
    u = np.array(us[:n])[ok]
    y = np.array([cal.adc_to_um(c) for c in codes[ok]])
    sw = Sweep(str(path), u, y, float(np.median(tcs)) if tcs else 22.0, cal.ts)
    _check(sw, sat)
    return sw


def _from_rrd(path: Path, cal: Calibration) -> Sweep:
    from .readback import rrd_series
    try:
        s = rrd_series(path)
    except Exception as e:
        raise IdentificationError(f"{path}: not a readable rerun recording: {e}") from None
    need = ["/voltages/ch2", "/tracking/sensor"]
    for k in need:
        if k not in s:
            raise IdentificationError(f"{path}: recording has no {k}; expected a run.rrd of 'hil run'")
    if "/voltages/ch1" in s and np.any(s["/voltages/ch1"][1] > 0):
        raise IdentificationError(f"{path}: a backup channel is driven; expected open-loop sweeps on the six "
                                  "operational layers only")
    t_u, u = s["/voltages/ch2"]
    t_y, y = s["/tracking/sensor"]
    n = min(len(u), len(y)) - 1
    temp = float(np.median(s["/temperature/internal_tc"][1])) if "/temperature/internal_tc" in s else 22.0
    lo, hi = cal.adc_to_um(0), cal.adc_to_um((1 << cal.adc_bits) - 1)
    sat = float(np.mean((y <= lo + 1e-6) | (y >= hi - 1e-6)))
    sw = Sweep(str(path), u[:n], y[1:n + 1], temp, cal.ts)
    _check(sw, sat)
    return sw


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
    y = np.concatenate([sw.y for sw in ref])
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
        phi = np.vstack([lfilter(num, den, r, axis=0) for r in regressors(thr)])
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
        phi = np.vstack([lfilter(num, den, r, axis=0) for r in regs])
        y = np.concatenate([sw.y for sw in ref])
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
            r = lfilter(num, den, _regressors(sw, thr), axis=0)
            phi_u.append(r[:, 0])
            phi_h.append(r[:, 1:] @ (-d33 * weights[live]))
            ys.append(sw.y)
        pu, ph, yy = np.concatenate(phi_u), np.concatenate(phi_h), np.concatenate(ys)
        a = np.column_stack([pu, np.ones(len(yy))])
        th, *_ = np.linalg.lstsq(a, yy - ph, rcond=None)
        psi[float(t)] = float(th[0] / d33)
    # a second-order G(s) with the least-squares linear gain from u to y
    y_lin = np.concatenate([lfilter(num, den, sw.u) for sw in ref])
    y_all = np.concatenate([sw.y for sw in ref])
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
        yhat = simulate_model(model, sw.u, ts, psi=model.psi_at(sw.temperature_c))
        off = float(np.mean(sw.y - yhat))
        e = sw.y - yhat - off
        fits.append({"log": sw.path, "temperature_c": sw.temperature_c, "samples": len(sw.u),
                     "rmse_um": float(np.sqrt(np.mean(e ** 2))), "maxe_um": float(np.max(np.abs(e))),
                     "rmse_pct_stroke": float(100 * np.sqrt(np.mean(e ** 2)) / stroke),
                     "maxe_pct_stroke": float(100 * np.max(np.abs(e)) / stroke)})
    report = {"k_m": k_m, "b_m": b_m, "kd33_m": model.kd33_m, "d33_um_per_v": d33,
              "natural_frequency_hz": float(np.sqrt(k_m) / (2 * np.pi)), "damping": float(b_m / (2 * np.sqrt(k_m))),
              "pi_weights": list(model.pi_weights), "pi_thresholds": list(model.pi_thresholds),
              "weights_constrained": constrained, "thresholds": thresholds, "threshold_refinement": refinement,
              "psi": {str(k): v for k, v in psi.items()},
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
    _plot_transfer_functions(axes[-1], model, shown[0].ts)
    for row, sw in zip(axes, shown):
        yhat = simulate_model(model, sw.u, sw.ts, psi=model.psi_at(sw.temperature_c))
        yhat = yhat + float(np.mean(sw.y - yhat))
        e = sw.y - yhat
        t = np.arange(1, len(sw.u) + 1) * sw.ts
        name = Path(sw.path).parent.name or Path(sw.path).name
        row[0].plot(t, sw.y, color="tab:blue", lw=1.0, label="measured")
        row[0].plot(t, yhat, color="tab:orange", lw=0.8, ls="--", label="model")
        row[0].set_title(f"{name}  ({sw.temperature_c:.1f} °C)", fontsize=9, loc="left")
        row[0].set_ylabel("µm")
        row[1].plot(t, 1e3 * e, color="tab:red", lw=0.6)
        row[1].set_title(f"model error: RMSE {np.sqrt(np.mean(e ** 2)):.4f} µm, MAXE {np.max(np.abs(e)):.4f} µm",
                         fontsize=9, loc="left")
        row[1].set_ylabel("nm")
        # the loop is ~2 % of the stroke wide: show it against the best straight line
        line = np.polyfit(sw.u, sw.y, 1)
        row[2].plot(sw.u, sw.y - np.polyval(line, sw.u), color="tab:blue", lw=0.8)
        row[2].plot(sw.u, yhat - np.polyval(line, sw.u), color="tab:orange", lw=0.6, ls="--")
        row[2].set_title("hysteresis: y − best line in u", fontsize=9, loc="left")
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


def _plot_transfer_functions(row, model: ModelDescription, ts: float) -> None:
    """Last row of plot_fit: the identified G(s) against the paper's eq. (20) (trap 7:
    G(s) and Table I disagree), as magnitude, phase and the response to a 1 V step."""
    paper = ModelDescription()
    f = np.logspace(0, np.log10(0.5 / ts), 400)
    s_ = 2j * np.pi * f
    t = np.arange(0, 0.006, ts / 10)
    for md, label, style in ((model, "identified G(s)", dict(color="tab:orange")),
                             (paper, "paper's eq. (20)", dict(color="tab:gray", ls="--"))):
        g = np.polyval(md.g_num, s_) / np.polyval(md.g_den, s_)
        row[0].loglog(f, np.abs(g), label=label, **style)
        row[1].semilogx(f, np.degrees(np.unwrap(np.angle(g))), **style)
        a, b, c, d = tf2ss(md.g_num, md.g_den)
        ad, bd = zoh(a, b, ts / 10)
        x, y = np.zeros(a.shape[0]), []
        for _ in t:
            y.append(float(c[0] @ x + d[0, 0]))
            x = ad @ x + bd[:, 0]
        row[2].plot(1e3 * t, y, **style)
    row[0].set_title("frequency response: magnitude (µm/V)", fontsize=9, loc="left")
    row[0].set_xlabel("Hz")
    row[0].legend(fontsize=8, loc="lower left")
    row[1].set_title("phase (°)", fontsize=9, loc="left")
    row[1].set_xlabel("Hz")
    row[2].set_title("response to a 1 V step (µm)", fontsize=9, loc="left")
    row[2].set_xlabel("ms")
    for ax in row:
        ax.grid(alpha=0.3, which="both")


def identify_logs(paths, *, out: str | Path | None = None, thresholds: str = "eq3",
                  plot: str | Path | bool | None = None, progress: Callable[[str], None] | None = None) -> dict:
    """Identify from log files. ``plot``: where to draw the fit (plot_fit); by default
    next to the model file (model.toml -> model.png) when ``out`` is given, ``False``
    for none. ``progress``: see identify()."""
    say = progress or (lambda _msg: None)
    sweeps = []
    for p in paths:
        sweeps.append(load_sweep(p))
        say(f"read {p}: {len(sweeps[-1].u):,} samples at {sweeps[-1].temperature_c:.1f} °C")
    model, report = identify(sweeps, thresholds=thresholds, progress=progress)
    if out is not None:
        model.save(out)
        report["model_file"] = str(out)
    if plot is None or plot is True:
        plot = Path(out).with_suffix(".png") if out is not None else None
    if plot:
        report["plot"] = str(plot_fit(model, sweeps, plot))
    return report
