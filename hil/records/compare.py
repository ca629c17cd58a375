"""``hil compare RUN RUN...``: runs side by side.

The metrics of each run (from its metrics.json) in one table, a column per run and, for
two runs, the difference B - A; and a recording (compare.rrd) that overlays the runs'
series, one view per quantity with one line per run, each named after its run
(controller+observer, temperature, seed, clock). Runs are named A, B, C, ... in the
table, with a legend."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hil.errors import ConfigError
from hil.records import streams
from hil.text import fmt

#: (entity in each run's recording, view title): the overlaid quantities
OVERLAID = (("tracking/sensor", "Displacement (µm)"), ("error/tracking", "Tracking error (µm)"),
            ("diagnosis/fault/f_hat", "Fault estimate f̂a"), ("voltages/ch2", "Channel 2 voltage (V)"))
COLORS = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189), (140, 86, 75),
          (227, 119, 194), (127, 127, 127))


def _metrics(run: Path) -> dict:
    path = run / "metrics.json" if run.is_dir() else run
    if not path.is_file():
        raise ConfigError(f"{run}: no metrics.json; expected a run folder of 'hil run'")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: not a readable metrics.json ({e})") from None


def rows(ms: list[dict]) -> list[tuple[str, list]]:
    """(label, value per run) for the metrics worth comparing; None where a run has none."""
    def get(m, *keys):
        for k in keys:
            if isinstance(m, dict):
                m = m.get(k)
            elif isinstance(m, list) and isinstance(k, int) and k < len(m):
                m = m[k]
            else:
                return None
        return m
    out = [("status", [m.get("status") for m in ms]),
           ("controller", [get(m, "run", "controller") for m in ms]),
           ("observer", [get(m, "run", "observer") for m in ms]),
           ("temperature °C", [get(m, "run", "temperature_c") for m in ms]),
           ("seed", [get(m, "run", "seed") for m in ms]),
           ("clock", [get(m, "run", "clock") for m in ms]),
           ("bumpless hand-over", [get(m, "run", "bumpless") for m in ms]),
           ("RMSE µm", [get(m, "tracking", "rmse_um") for m in ms]),
           ("MAXE µm", [get(m, "tracking", "maxe_um") for m in ms])]
    segs = []
    for m in ms:
        for s in get(m, "tracking", "segments") or []:
            if s["name"] not in segs and s["name"] != "settle":
                segs.append(s["name"])
    for name in segs:
        vals = []
        for m in ms:
            hit = [s for s in get(m, "tracking", "segments") or [] if s["name"] == name]
            vals.append(hit[0]["rmse_um"] if hit else None)
        out.append((f"RMSE {name} µm", vals))
    n_faults = max(len(m.get("faults") or []) for m in ms)
    for i in range(n_faults):
        for key, label in (("detection_delay_s", "detection ms"), ("convergence_s", "convergence ms")):
            vals = [get(m, "faults", i, key) for m in ms]
            out.append((f"fault {i + 1} {label}", [None if v is None else 1e3 * v for v in vals]))
    out += [("false alarms", [get(m, "diagnosis", "false_alarms") for m in ms]),
            ("missed", [get(m, "diagnosis", "missed") for m in ms]),
            ("saturation %", [None if get(m, "saturation", "fraction") is None else
                              100 * get(m, "saturation", "fraction") for m in ms]),
            ("readings lost", [get(m, "link", "lost") for m in ms]),
            ("x real time", [get(m, "timing", "realtime_factor") for m in ms]),
            ("verdict", [None if get(m, "verdict", "passed") is None else
                         ("PASS" if get(m, "verdict", "passed") else "FAIL") for m in ms])]
    return out


def table(runs: list[Path], ms: list[dict]) -> str:
    labels = [chr(ord("A") + i) for i in range(len(ms))]
    body = rows(ms)
    diff = len(ms) == 2
    head = ["metric", *labels] + (["B - A"] if diff else [])
    lines = []
    for label, vals in body:
        cells = [label, *map(fmt, vals)]
        if diff:
            a, b = vals
            num = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (a, b))
            d = (b - a) if num and label != "seed" else None
            if d is not None and abs(d) <= 1e-9 * max(abs(a), abs(b)):
                d = 0   # equal but for rounding (3.2 ms from two sample counts)
            cells.append("" if d is None else fmt(d))
        lines.append(cells)
    widths = [max(len(str(r[i])) for r in [head, *lines]) for i in range(len(head))]
    out = ["  ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
           for r in [head, *lines]]
    legend = [f"{lab}: {p}  ({(m.get('run') or {}).get('name') or '-'})" for lab, p, m in zip(labels, runs, ms)]
    return "\n".join(legend + [""] + out)


def overlay(runs: list[Path], ms: list[dict], out: Path) -> Path:
    """compare.rrd: each quantity of OVERLAID in one view, a line per run."""
    import rerun as rr
    import rerun.blueprint as rrb

    from hil.records.readback import rrd_series
    names = [(m.get("run") or {}).get("name") or str(p) for p, m in zip(runs, ms)]
    data = []
    for run in runs:
        rrd = run / "run.rrd" if run.is_dir() else run.with_name("run.rrd")
        data.append(rrd_series(rrd) if rrd.is_file() else {})
    views = []
    for ent, title in OVERLAID:   # each view opens on all its runs' data (the viewer's fit lags)
        vals = [d[f"/{ent}"][1] for d in data if f"/{ent}" in d]
        vals = np.concatenate(vals) if vals else np.zeros(0)
        vals = vals[np.isfinite(vals)]
        kw = {}
        if vals.size:
            lo, hi = float(vals.min()), float(vals.max())
            pad = 0.05 * (hi - lo) or 0.1
            kw["axis_y"] = rrb.ScalarAxis(range=(lo - pad, hi + pad), zoom_lock=False)
        views.append(rrb.TimeSeriesView(origin=f"/{ent}", name=title, **kw))
    bp = rrb.Blueprint(rrb.Grid(*views), rrb.TimePanel(timeline="time", play_state="following", expanded=False),
                       collapse_panels=True)
    rec = rr.RecordingStream("piezo-hil", recording_id=f"compare-{'-'.join(str(p) for p in runs)}"[:120])
    streams.save(rec, out, bp)
    rec.send_recording_name("hil compare: " + " | ".join(names))
    for i, (name, series) in enumerate(zip(names, data)):
        for ent, _title in OVERLAID:
            key = f"/{ent}"
            if key not in series:
                continue
            t, v = series[key]
            path = f"{ent}/{chr(ord('a') + i)}"
            rec.log(path, rr.SeriesLines(colors=[COLORS[i % len(COLORS)]], names=[f"{chr(ord('A') + i)}: {name}"]),
                    static=True)
            rec.send_columns(path, indexes=[rr.TimeColumn("time", duration=t)],
                             columns=rr.Scalars.columns(scalars=np.asarray(v, dtype=float)))
    rec.flush()
    rec.disconnect()
    del rec
    streams.sweep()
    return out


def compare(paths, out: str | Path | None = "compare.rrd") -> tuple[str, Path | None]:
    runs = [Path(p) for p in paths]
    if len(runs) < 2:
        raise ConfigError("expected at least two runs to compare")
    for r in runs:
        if not r.exists():
            raise ConfigError(f"{r}: no such run folder")
    ms = [_metrics(r) for r in runs]
    text = table(runs, ms)
    rrd = overlay(runs, ms, Path(out)) if out else None
    return text, rrd
