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
"""
from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares, lsq_linear
from scipy.signal import lfilter

from controllers.model import PSI_MARGIN_C, PI_THRESHOLDS, ModelDescription

from hil.errors import ConfigError
from hil.identify import THRESHOLD_CHOICES
from hil.identify.pimodel import ZERO_THRESHOLD_V, filter_coeffs, regressors, simulate_model
from hil.identify.sweep import N_OPERATORS, IdentificationError, Sweep, load_sweep


def _fit_linear(phi_f: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least squares of y on the filtered regressors plus a constant offset."""
    a = np.column_stack([phi_f, np.ones(len(y))])
    theta, *_ = np.linalg.lstsq(a, y, rcond=None)
    return theta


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

    def cached(thr):
        key = np.asarray(thr, float).tobytes()
        if key not in last:
            last.clear()
            last[key] = [regressors(sw, thr) for sw in ref]
        return last[key]

    def residual(p, thr, want_theta=False):
        k_m, b_m = np.exp(p)
        num, den = filter_coeffs(k_m, b_m, ts)
        phi = np.vstack([lfilter(num, den, r, axis=0)[m] for r, m in zip(cached(thr), masks)])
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
    k_m, b_m = (float(v) for v in np.exp(sol.x))
    _, theta = residual(sol.x, thr, want_theta=True)
    d33, weights, constrained = _weights(theta, ref, thr, k_m, b_m, ts)   # psi = 1 at the reference temperature
    psi = _psi(groups, t_ref, thr, weights, d33, k_m, b_m, ts)
    num, den = filter_coeffs(k_m, b_m, ts)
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
    fits = [_fit_quality(model, sw, ts, stroke) for sw in sweeps]
    report = {"k_m": k_m, "b_m": b_m, "kd33_m": model.kd33_m, "d33_um_per_v": d33,
              "natural_frequency_hz": float(np.sqrt(k_m) / (2 * np.pi)), "damping": float(b_m / (2 * np.sqrt(k_m))),
              "pi_weights": list(model.pi_weights), "pi_thresholds": list(model.pi_thresholds),
              "weights_constrained": constrained, "thresholds": thresholds, "threshold_refinement": refinement,
              "psi": {str(k): v for k, v in psi.items()},
              "psi_valid_c": [min(psi) - PSI_MARGIN_C, max(psi) + PSI_MARGIN_C],
              "reference_temperature_c": float(t_ref), "stroke_um": stroke, "fits": fits}
    return model, report


def _weights(theta: np.ndarray, ref: list[Sweep], thr: np.ndarray, k_m: float, b_m: float, ts: float):
    """(d33, weights, constrained) from the linear parameters of the dynamics fit; if a
    partial sum of the weights reaches 0.95 (the inverse would not exist), the linear fit
    again with |w_i| <= 0.9."""
    live = thr >= ZERO_THRESHOLD_V
    gain, c = float(theta[0]), theta[1:-1]
    weights = np.zeros(len(thr))
    weights[live] = -c / gain
    slope = np.max(np.abs(np.cumsum(weights[np.argsort(thr)])))
    if slope < 0.95:
        return gain, weights, False
    num, den = filter_coeffs(k_m, b_m, ts)
    phi = np.vstack([lfilter(num, den, regressors(sw, thr), axis=0)[sw.measured] for sw in ref])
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
    return gain, weights, True


def _psi(groups: dict, t_ref: float, thr, weights, d33: float, k_m: float, b_m: float, ts: float) -> dict:
    """psi at every temperature of the logs: the same dynamics and weights, each group's own gain."""
    live = thr >= ZERO_THRESHOLD_V
    psi = {float(t_ref): 1.0}
    num, den = filter_coeffs(k_m, b_m, ts)
    for t, sws in sorted(groups.items()):
        if t == t_ref:
            continue
        phi_u, phi_h, ys = [], [], []
        for sw in sws:
            r = lfilter(num, den, regressors(sw, thr), axis=0)[sw.measured]
            phi_u.append(r[:, 0])
            phi_h.append(r[:, 1:] @ (-d33 * weights[live]))
            ys.append(sw.y[sw.measured])
        pu, ph, yy = np.concatenate(phi_u), np.concatenate(phi_h), np.concatenate(ys)
        a = np.column_stack([pu, np.ones(len(yy))])
        th, *_ = np.linalg.lstsq(a, yy - ph, rcond=None)
        psi[float(t)] = float(th[0] / d33)
    return psi


def _fit_quality(model: ModelDescription, sw: Sweep, ts: float, stroke: float) -> dict:
    """The identified model simulated on one log: RMSE and MAXE in µm and in % of the stroke."""
    m = sw.measured
    yhat = simulate_model(model, sw.u, ts, psi=model.psi_at(sw.temperature_c))[m]
    off = float(np.mean(sw.y[m] - yhat))
    e = sw.y[m] - yhat - off
    return {"log": sw.path, "temperature_c": sw.temperature_c, "samples": len(sw.u), **sw.notes,
            "rmse_um": float(np.sqrt(np.mean(e ** 2))), "maxe_um": float(np.max(np.abs(e))),
            "rmse_pct_stroke": float(100 * np.sqrt(np.mean(e ** 2)) / stroke),
            "maxe_pct_stroke": float(100 * np.max(np.abs(e)) / stroke)}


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
        from hil.identify.plot import plot_fit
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
