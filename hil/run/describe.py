"""How a run describes itself to its records: the recording's name, the first line of its
event log, the views' y ranges and the zoomed segments of its blueprint."""
from __future__ import annotations

from hil import versions
from hil.records.recording import nice_range


def recording_name(cfg, run_id: str, closed: bool) -> str:
    """The recording's name in the viewer: what the run is, at a glance."""
    what = f"{cfg.controller}+{cfg.observer}" if closed else f"open-loop {cfg.drive}"
    name = f"{what} {cfg.temperature_c:g}°C seed {cfg.seed} {cfg.clock} [{run_id[:8]}]"
    return f"{cfg.label}: {name}" if cfg.label else name


def fault_text(f) -> str:
    """A fault spec as the CLI takes it: 3@1.75, 3@max>1.4."""
    return f"{f.layer}@{'' if f.when == 'time' else f.when + '>'}{f.at_s:g}"


def description(cfg, *, run_id: str, closed: bool, faults, duration_s: float, bus: str) -> str:
    """The first line of the recording's event log: what this run is (short: the viewer's
    event table shows one line per entry)."""
    what = f"{cfg.controller}+{cfg.observer}, {cfg.reference}" if closed else f"open loop, {cfg.drive}"
    sched = ", ".join(fault_text(f) for f in faults)
    extra = f", bus faults {', '.join(cfg.bus_faults)}" if cfg.bus_faults else ""
    v = versions()
    return (f"run {run_id[:8]}: {what}, {cfg.temperature_c:g} °C, seed {cfg.seed}, {duration_s:g} s, "
            f"faults {sched or 'none'}{extra}, {cfg.clock} on {bus}; hil {v['hil']}, DBC {v['dbc']}")


def zoom(segments, duration_s: float):
    """(t0, t1, title) of the reference's short segments at the end of the run (each under
    10 % of it: the paper's 50 and 100 Hz), which the recording also shows on their own;
    None when there are none."""
    short = []
    for name, t0, t1 in reversed(segments):
        if t1 - t0 >= 0.1 * duration_s or t0 >= duration_s:
            break
        short.insert(0, (name, t0, min(t1, duration_s)))
    if not short or short[-1][2] - short[0][1] > 0.25 * duration_s:
        return None
    return short[0][1], short[-1][2], " and ".join(n for n, _, _ in short)


def view_ranges(peak: float, temperature_c: float) -> dict:
    """The views' y ranges, set before the run from the reference, on ranges the viewer
    labels (hil.records.recording.nice_range). p̂'s spikes at a breakdown (to -1.9e7 µm/s²
    in the paper run) leave its range: its band is read."""
    return {"/tracking": (-0.3, 1.15 * peak + 0.2), "/error": nice_range(-0.12 * peak, 0.12 * peak, pad=0),
            "/diagnosis/fault": (-1.3, 0.6), "/temperature": (temperature_c - 3.0, temperature_c + 3.0),
            "/diagnosis/p_hat": nice_range(-1.2e6, 1.2e6, pad=0)}
