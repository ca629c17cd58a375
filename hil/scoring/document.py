"""The metrics document of a run (metrics.json, schema 1; keys in docs/metrics.md), built
from what the run measured: the trace, the link's and the node's counts, the records'
frame counts and the node's ground truth. ``RunFacts`` holds those as plain values; the
run fills it (hil.run.engine) and ``document`` turns it into the dict, verdict included,
valid JSON whatever the run did (no NaN: null)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from firmware_model import protocol as P

from hil.jsonio import json_safe
from hil.scoring import metrics as M
from hil.scoring.verdict import verdict

#: controller_stats' keys: the MPC's solver counts (null for the other controllers)
CONTROLLER_STATS = ("mpc_failures", "mpc_inaccurate", "mpc_solves", "mpc_exact", "mpc_active_set",
                    "mpc_active_set_first")


@dataclass
class RunFacts:
    """Everything the document is made of (see the module doc)."""
    status: str
    error: str | None
    run: dict                      # metrics.json "run": what the run was asked to do
    records: dict                  # metrics.json "records": the files and the log's time base
    k: int                         # samples run
    ts: float
    trace: object                  # hil.records.trace.Trace
    reference: np.ndarray | None   # closed loop: the reference (µm), else None
    drive: np.ndarray | None       # open loop: the drive (V), else None
    segments: list = field(default_factory=list)
    peak: float = 0.0
    observer: bool = False         # a fault observer ran: faults can be detected
    thresholds: tuple = (-0.5, -0.6)
    truth: dict = field(default_factory=dict)
    link: dict = field(default_factory=dict)
    link_periods: int = 0          # commands sent (fallbacks take bus time too)
    misses_are_deadlines: bool = False
    bus_counts: dict = field(default_factory=dict)
    bus_faults: list = field(default_factory=list)
    node_status: dict | None = None
    temps: list = field(default_factory=list)
    wall_s: float = 0.0
    loop_s: float | None = None
    hygiene: dict | None = None
    controller_stats: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    miss_rate_limit: float | None = None
    limits: list = field(default_factory=list)


def document(f: RunFacts) -> dict:
    k = f.k
    y = f.trace.y[:k]
    valid = np.isfinite(y)
    closed = f.reference is not None
    m = {
        "schema": M.SCHEMA,
        "status": f.status,
        "error": f.error,
        "run": f.run,
        "records": f.records,
        "tracking": _tracking(f, valid),
        **_faults(f, valid),
        "drift": None if closed else drift(f, valid),
        "saturation": _saturation(f, valid),
        "bus": _bus(f),
        "link": f.link,
        "bus_faults": f.bus_faults,
        "node": node_counts(f.node_status, f.truth),
        "timing": _timing(f),
        "controller_stats": {key: f.controller_stats.get(key) for key in CONTROLLER_STATS},
        "warnings": list(f.warnings),
        "truth": {"temperature_c": f.truth.get("temperature_c"), "psi": f.truth.get("psi"),
                  "alive": f.truth.get("alive"), "bad_frames": f.truth.get("bad_frames")},
    }
    m["verdict"] = verdict(m, miss_rate_limit=f.miss_rate_limit, limits=f.limits)
    return json_safe(m)


def _error(f: RunFacts) -> np.ndarray:
    return f.reference[:f.k] - f.trace.y[:f.k] if f.reference is not None else np.zeros(0)


def _tracking(f: RunFacts, valid: np.ndarray) -> dict:
    if f.reference is None or not valid.any():
        return {"rmse_um": None, "maxe_um": None, "segments": []}
    t = f.trace.t[:f.k]
    return M.tracking_metrics(t[valid], _error(f)[valid], f.segments, f.peak)


NO_TRUTH = "unknown: no ground truth (a node without a simulation channel)"


def _faults(f: RunFacts, valid: np.ndarray) -> dict:
    """``faults`` (per true breakdown) and ``diagnosis``; without an observer nothing is
    detected, and the diagnosis is null. Without ground truth (a real board: no simulation
    channel) the true breakdowns are unknown, so ``faults`` is null and so are the missed
    and false counts (decision: never a 0 the bench cannot know); what the bench itself
    decided is given instead, labelled as such: ``diagnosis.backups_on``, each backup it
    switched on and when (the detection times of its own observer)."""
    tr, k = f.trace, f.k
    if "faults" not in f.truth:
        diag = {"false_alarms": None, "missed": None, "unrecovered": None, "truth": NO_TRUTH}
        if f.observer:
            b = tr.backups[:k] > 0.5
            diag["backups_on"] = [{"backup_layer": 1 if j == 0 else 8, "t_s": float(tr.t[np.flatnonzero(b[:, j])[0]])}
                                  for j in range(b.shape[1] if b.size else 0) if b[:, j].any()]
        return {"faults": None, "diagnosis": diag}
    truth_faults = f.truth["faults"]
    if f.observer and valid.any():
        faults, diag = M.fault_metrics(tr.t[:k][valid], _error(f)[valid], tr.f_hat[:k][valid],
                                       tr.backups[:k][valid] > 0.5, truth_faults, f.thresholds, f.ts,
                                       u=tr.u[:k][valid])
    else:
        faults = [{"layer": x["layer"], "t_fault_s": x["t_fault_s"], "t_detected_s": None, "t_backup_on_s": None,
                   "backup_layer": None, "convergence_s": None} for x in truth_faults]
        diag = {"false_alarms": 0 if f.observer else None, "missed": len(faults) if f.observer else None}
    return {"faults": faults, "diagnosis": diag}


def _saturation(f: RunFacts, valid: np.ndarray) -> dict:
    u = f.trace.u[:f.k]
    done = u[np.isfinite(u)]
    sat = int(np.sum((done <= 0.0) | (done >= 100.0))) if f.reference is not None else 0
    return {"samples_at_limit": sat, "fraction": sat / max(int(valid.sum()), 1),
            "clamped_frames": f.link.get("clamped_flags", 0)}


def _bus(f: RunFacts) -> dict:
    c = f.bus_counts or {}
    n_tx, n_rx, shapes = c.get("tx", 0), c.get("rx", 0), c.get("shapes") or {}
    dur = max(f.k, f.link_periods, 1) * f.ts          # fallbacks take bus time too
    return {"frames": n_tx + n_rx, "tx_frames": n_tx, "rx_frames": n_rx,
            "load": P.bus_load(shapes, dur) if shapes else 0.0,
            "nominal_bitrate": 1_000_000, "data_bitrate": 5_000_000, "period_load": P.period_load()}


def _timing(f: RunFacts) -> dict:
    k, tr = f.k, f.trace
    lat = tr.latency[:k][np.isfinite(tr.latency[:k])] * 1e6
    flat = tr.frame_latency[:k][np.isfinite(tr.frame_latency[:k])] * 1e6
    misses = f.link.get("not_applied", 0) if f.misses_are_deadlines else 0
    return {"steps": k, "wall_s": f.wall_s, "loop_s": f.loop_s,
            "steps_per_s": k / f.loop_s if f.loop_s else None,
            "realtime_factor": (k * f.ts) / f.loop_s if f.loop_s else None,
            "deadline_misses": misses, "miss_rate": misses / k if f.misses_are_deadlines and k else None,
            "late_frames": f.link.get("late_flags", 0), "answered": f.link.get("answered", 0),
            "latency_us": _percentiles(lat), "latency_from_frame_us": _percentiles(flat),
            "hygiene": f.hygiene or None}


def _percentiles(us: np.ndarray) -> dict | None:
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)),
            "max": float(us.max())} if us.size else None


def node_counts(status: dict | None, truth: dict) -> dict:
    """The node's own counts: its last NODE_STATUS (what a real board reports) and, for the
    virtual node, its exact counts and timer figures from the simulation channel."""
    s = status or {}
    out = {"late_commands": s.get("LateCommands"), "clock_slips": s.get("ClockSlips"),
           "bad_crc": s.get("BadCrc"), "bad_counter": s.get("BadCounter"),
           "bad_unknown_id": s.get("BadUnknownId"), "bad_length": s.get("BadLength"),
           "watchdog_trips": s.get("WatchdogTrips"), "state": P.STATE_NAMES.get(s.get("State"))}
    bad = truth.get("bad_frames") or {}
    if bad:                                       # exact, to the end of the run (NODE_STATUS: at 10 Hz)
        out["bad_unknown_id"] = bad.get("unknown_id", 0) + bad.get("error_frames", 0)
        out["bad_length"] = bad.get("wrong_length")
    if truth.get("late_commands") is not None:   # the simulation channel has the exact counts
        out["late_commands"] = truth["late_commands"]
        out["clock_slips"] = truth.get("clock_slips")
        out["watchdog_trips"] = truth.get("watchdog_trips")
        out["state"] = truth.get("state")
    if truth.get("timer"):
        out["timer"] = truth["timer"]
    # which firmware ran (c or python): the virtual node says so; a real board's is its own (None)
    out["firmware"] = truth.get("firmware")
    return out


def drift(f: RunFacts, valid: np.ndarray) -> dict:
    """Open loop: the displacement's drift (least-squares slope, µm/s) and the internal
    thermocouple's trend, each reported only where it means something (decision, issue
    14): the displacement's slope only under a constant drive (a hold: under a sine or a
    step the slope of the whole record is the drive's, not a drift), the thermocouple's
    rate only when it stands out of its noise (more than 3 standard errors of the fitted
    slope; at a constant temperature the fit is noise). ``note`` says why a value is null."""
    k = f.k
    temps = np.array(f.temps) if f.temps else np.zeros((0, 4))
    drv = f.drive[:k]
    const = k > 10 and float(np.ptp(drv)) < 1e-9
    t, y = f.trace.t[:k][valid], f.trace.y[:k][valid]
    out = {"um_per_s": float(np.polyfit(t, y, 1)[0]) if const and len(t) > 10 else None,
           "internal_tc_rise_c": float(temps[-1, 3] - temps[0, 3]) if len(temps) > 1 else None,
           "internal_tc_rate_c_per_min": None, "note": []}
    if not const:
        out["note"].append("no displacement drift: the drive is not constant")
    if len(temps) > 10:
        slope, se = _slope_se(temps[:, 0], temps[:, 3])
        if abs(slope) > 3 * se:
            out["internal_tc_rate_c_per_min"] = 60 * slope
        else:
            out["note"].append("no thermocouple rate: its trend is within its noise (3 standard errors)")
    out["note"] = "; ".join(out["note"]) or None
    return out


def _slope_se(t: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of y(t) and its standard error."""
    tc = t - t.mean()
    sxx = float(np.sum(tc * tc))
    slope = float(np.sum(tc * (y - y.mean())) / sxx)
    resid = y - (y.mean() + slope * tc)
    se = float(np.sqrt(np.sum(resid * resid) / max(len(t) - 2, 1) / sxx))
    return slope, se
