"""The numbers of metrics.json and their units (schema 1, docs/metrics.md), so that a limit
on a metric is checked before the run starts: a path that names no metric is refused
with the closest one, and a limit's unit is converted to the metric's where the
dimension matches (mm to µm, ms to s, % to a fraction) and refused where it does not.

Paths are written as a limit names them: a list's items by ``[]`` (``faults[].
detection_delay_s`` stands for ``faults[0]``, ``faults[*]``; ``tracking.segments[]``
for ``tracking.segments.100Hz``, the segment by its name).
"""
from __future__ import annotations

import difflib
import re

#: unit name -> (dimension, factor to the dimension's base unit)
UNITS = {
    "m": ("length", 1e6), "mm": ("length", 1e3), "µm": ("length", 1.0), "um": ("length", 1.0),
    "nm": ("length", 1e-3),
    "s": ("time", 1.0), "ms": ("time", 1e-3), "µs": ("time", 1e-6), "us": ("time", 1e-6),
    "min": ("time", 60.0),
    "fraction": ("fraction", 1.0), "%": ("fraction", 0.01),
    "°C": ("temperature", 1.0), "C": ("temperature", 1.0),
    "count": ("count", 1.0), "frames": ("count", 1.0), "samples": ("count", 1.0),
    "µm/s": ("speed", 1.0), "um/s": ("speed", 1.0), "nm/s": ("speed", 1e-3), "mm/s": ("speed", 1e3),
    "°C/min": ("heating", 1.0), "C/min": ("heating", 1.0),
    "1/s": ("rate", 1.0), "Hz": ("rate", 1.0), "bit/s": ("bitrate", 1.0),
    "": ("number", 1.0),
}

_COUNTS = "count"
_LAT = {"p50": "µs", "p99": "µs", "max": "µs"}

#: every number of metrics.json a limit may name, with its unit
METRICS: dict[str, str] = {
    "tracking.rmse_um": "µm", "tracking.maxe_um": "µm", "tracking.rmse_pct": "%", "tracking.maxe_pct": "%",
    "tracking.reference_peak_um": "µm",
    "tracking.segments[].rmse_um": "µm", "tracking.segments[].maxe_um": "µm", "tracking.segments[].rmse_pct": "%",
    "tracking.segments[].t0_s": "s", "tracking.segments[].t1_s": "s",
    "faults[].layer": "", "faults[].t_fault_s": "s", "faults[].t_detected_s": "s",
    "faults[].detection_delay_s": "s", "faults[].t_backup_on_s": "s", "faults[].backup_layer": "",
    "faults[].convergence_s": "s", "faults[].observable_at_s": "s", "faults[].observable_delay_s": "s",
    "diagnosis.backups_on[].t_s": "s", "diagnosis.backups_on[].backup_layer": "",
    "diagnosis.false_alarms": _COUNTS, "diagnosis.missed": _COUNTS, "diagnosis.unrecovered": _COUNTS,
    "drift.um_per_s": "µm/s", "drift.internal_tc_rise_c": "°C", "drift.internal_tc_rate_c_per_min": "°C/min",
    "saturation.samples_at_limit": _COUNTS, "saturation.fraction": "fraction", "saturation.clamped_frames": _COUNTS,
    "bus.frames": _COUNTS, "bus.tx_frames": _COUNTS, "bus.rx_frames": _COUNTS, "bus.load": "fraction",
    "bus.nominal_bitrate": "bit/s", "bus.data_bitrate": "bit/s", "bus.period_load": "fraction",
    **{f"link.{k}": _COUNTS for k in ("readings", "answered", "skipped", "lost", "duplicates", "stale",
                                      "not_applied", "blind", "send_errors", "bad_crc", "error_frames", "foreign",
                                      "late_flags", "clamped_flags")},
    "bus_faults[].count": _COUNTS,
    **{f"node.{k}": _COUNTS for k in ("late_commands", "clock_slips", "bad_crc", "bad_counter",
                                      "bad_unknown_id", "bad_length", "watchdog_trips")},
    "node.timer.ticks": _COUNTS, "node.timer.late_over_100us": _COUNTS, "node.timer.clock_slips": _COUNTS,
    **{f"node.timer.lateness_us.{k}": u for k, u in _LAT.items()},
    "timing.steps": _COUNTS, "timing.wall_s": "s", "timing.loop_s": "s", "timing.steps_per_s": "1/s",
    "timing.realtime_factor": "", "timing.deadline_misses": _COUNTS, "timing.miss_rate": "fraction",
    "timing.late_frames": _COUNTS, "timing.answered": _COUNTS,
    **{f"timing.latency_us.{k}": u for k, u in _LAT.items()},
    **{f"timing.latency_from_frame_us.{k}": u for k, u in _LAT.items()},
    **{f"controller_stats.{k}": _COUNTS for k in ("mpc_failures", "mpc_inaccurate", "mpc_solves", "mpc_exact",
                                                  "mpc_active_set", "mpc_active_set_first")},
    "records.bus_log_frames_lost": _COUNTS,
    "truth.temperature_c": "°C", "truth.psi": "",
    "run.temperature_c": "°C", "run.measured_temperature_c": "°C", "run.duration_s": "s",
    "run.planned_duration_s": "s",
}

#: lists whose items a path may name by their "name" (anything but an index or [*])
_NAMED = ("tracking.segments",)


def shape(path: str) -> str:
    """A limit's path in the schema's form: every index, ``[*]`` or named item as ``[]``."""
    out = re.sub(r"\[[^\]]*\]", "[]", path)
    for lst in _NAMED:
        if out.startswith(lst + ".") and not out.startswith(lst + "[]"):
            rest = out[len(lst) + 1:]
            _, _, tail = rest.partition(".")
            out = f"{lst}[]" + (f".{tail}" if tail else "")
    return out


def unit_of(path: str) -> str:
    """The unit of the metric ``path`` names; ValueError naming the closest if none."""
    key = shape(path)
    if key in METRICS:
        return METRICS[key]
    close = difflib.get_close_matches(key, METRICS, n=1, cutoff=0.6)
    hint = f"; did you mean {close[0]}?" if close else "; expected a metric of docs/metrics.md"
    raise ValueError(f"no metric {path} in metrics.json{hint}")


def convert(value: float, given: str, path: str) -> float:
    """``value`` in the unit ``given`` (empty: the metric's own) into the unit of the
    metric ``path``; ValueError when the dimensions differ or the unit is unknown."""
    unit = unit_of(path)
    if not given or given == unit:
        return value
    if given not in UNITS:
        raise ValueError(f"{path}: unknown unit {given!r}; expected {unit or 'no unit'} or another unit of "
                         f"its dimension")
    dim, factor = UNITS[given]
    want_dim, want_factor = UNITS[unit]
    if dim != want_dim:
        raise ValueError(f"{path} is in {unit or 'no unit'} ({want_dim}), not {given} ({dim})")
    return value * factor / want_factor
