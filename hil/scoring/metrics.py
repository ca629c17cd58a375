"""Scoring of a run against the node's ground truth: metrics.json (schema 1).

Definitions (decisions where the paper is silent):

* Tracking error e = r - y with y the sensor reading the bench sees. RMSE/MAXE per
  reference segment and overall over every segment except ``settle``; also in % of
  the reference peak (the paper's 5.36 %).
* Detection: the k-th true breakdown is detected at the first sample after it where
  f-hat < r_k (r1 for the first backup, r2 for the second); ``t_backup_on_s`` is the
  sample where the latched backup state turned on (one sample later, eq. 16 uses
  f-hat(t - ts)). A fault with no crossing before the next fault or the run's end
  is missed. A backup switched on with no unanswered true fault before it is a false
  alarm.
* Convergence (Table IV): from backup activation until |e| stays below
  max(0.05 µm, 1.2 x max|e| over the 20 ms before the fault) for 10 ms.
* Observability (decision, issue 14): a breakdown at a low drive changes the output by
  little (one layer of d33 (u - h) / n: 0.28 µm at 25 V) and the fault signal of eq. (5),
  G = kd33 (u - h) / n, shrinks with the drive, so no observer can see it before the drive
  returns. ``observable_at_s`` is the first sample at or after the breakdown at which the
  command on the operational layers is at least U_OBSERVABLE = 25 V (a quarter of full
  scale: G at a quarter of its mid-stroke value); ``observable_delay_s`` is the detection
  counted from there. ``detection_delay_s`` stays counted from the breakdown itself.
"""
from __future__ import annotations

import numpy as np

SCHEMA = 1
U_OBSERVABLE = 25.0


def _rm(e: np.ndarray) -> tuple[float | None, float | None]:
    if e.size == 0:
        return None, None
    return float(np.sqrt(np.mean(e ** 2))), float(np.max(np.abs(e)))


def tracking_metrics(t: np.ndarray, e: np.ndarray, segments, ref_peak: float) -> dict:
    segs = []
    scored = np.zeros(t.shape, bool)
    for name, t0, t1 in segments:
        m = (t >= t0 - 1e-9) & (t < t1 - 1e-9)
        rmse, maxe = _rm(e[m])
        segs.append({"name": name, "t0_s": t0, "t1_s": t1, "rmse_um": rmse, "maxe_um": maxe,
                     "rmse_pct": None if rmse is None else 100 * rmse / ref_peak})
        if name != "settle":
            scored |= m
    rmse, maxe = _rm(e[scored])
    return {"rmse_um": rmse, "maxe_um": maxe,
            "rmse_pct": None if rmse is None or ref_peak == 0 else 100 * rmse / ref_peak,
            "maxe_pct": None if maxe is None or ref_peak == 0 else 100 * maxe / ref_peak,
            "reference_peak_um": ref_peak, "segments": segs}


def convergence_time(t: np.ndarray, e: np.ndarray, t_fault: float, t_on: float, ts: float,
                     hold_s: float = 0.010) -> float | None:
    pre = (t >= t_fault - 0.020) & (t < t_fault)
    band = max(0.05, 1.2 * float(np.max(np.abs(e[pre])))) if pre.any() else 0.05
    hold = max(1, int(round(hold_s / ts)))
    i0 = int(np.searchsorted(t, t_on - 1e-12))
    bad = np.abs(e[i0:]) >= band
    if bad.size < hold:
        return None
    # first index j such that bad[j:j+hold] is all False
    run = 0
    for j, b in enumerate(bad):
        run = 0 if b else run + 1
        if run >= hold:
            return float(t[i0 + j - hold + 1] - t_on)
    return None


def fault_metrics(t: np.ndarray, e: np.ndarray, f_hat: np.ndarray, backups: np.ndarray, truth_faults: list,
                  thresholds, ts: float, u: np.ndarray | None = None) -> tuple[list, dict]:
    faults = sorted(truth_faults, key=lambda f: f["t_fault_s"])
    on_times = []
    for k in range(backups.shape[1] if backups.size else 0):
        idx = np.flatnonzero(backups[:, k])
        on_times.append(float(t[idx[0]]) if idx.size else None)
    out, used = [], set()
    for i, f in enumerate(faults):
        tf = f["t_fault_s"]
        t_next = faults[i + 1]["t_fault_s"] if i + 1 < len(faults) else np.inf
        row = {"layer": f["layer"], "t_fault_s": tf, "t_detected_s": None, "t_backup_on_s": None,
               "backup_layer": None, "convergence_s": None, "detection_delay_s": None,
               "observable_at_s": None, "observable_delay_s": None}
        if u is not None:
            k0 = int(np.searchsorted(t, tf - 1e-12))
            above = np.flatnonzero(u[k0:] >= U_OBSERVABLE)
            row["observable_at_s"] = float(t[k0 + above[0]]) if above.size else None
        # the first backup not yet used that switched on after this fault, before the next one
        for k, t_on in enumerate(on_times):
            if k in used or t_on is None or not tf <= t_on < t_next + 1e-9:
                continue
            used.add(k)
            thr = thresholds[k]
            m = (t >= tf) & (f_hat < thr)
            t_det = float(t[np.flatnonzero(m)[0]]) if m.any() else t_on
            row.update(t_detected_s=t_det, t_backup_on_s=t_on, backup_layer=1 if k == 0 else 8,
                       detection_delay_s=t_det - tf,
                       convergence_s=convergence_time(t, e, tf, t_on, ts) if e.size else None)
            if row["observable_at_s"] is not None:
                row["observable_delay_s"] = max(t_det - row["observable_at_s"], 0.0)
            break
        out.append(row)
    false_alarms = sum(1 for k, t_on in enumerate(on_times) if t_on is not None and k not in used)
    missed = sum(1 for r in out if r["t_detected_s"] is None)
    return out, {"false_alarms": false_alarms, "missed": missed,
                 "unrecovered": max(0, len(faults) - len(on_times)) if faults else 0}
