"""``hil export``: a run's records as tables for the tools people analyse in.

From a run folder (or a run.rrd and its bus log beside it):

* ``samples``: every series of the recording on the sample clock (time_s, then one column
  per series: tracking_sensor, voltages_ch1, diagnosis_fault_f_hat, ...), one row a sample;
  a value the run never had (a lost reading) stays empty/NaN.
* ``temperature`` (and any other slower series, grouped by their common time): the same,
  one row per logged time.
* ``events``: time_s, level, text of the event log.
* ``bus_<MESSAGE>``: every frame of the bus log, decoded with the DBC in physical units
  (time_s on the run's clock, rx, then the signals), one table per message.

Every column carries its unit: in a CSV file's header after its name ("tracking_sensor
[µm]", "time_s [s]"; no brackets: no unit), in a Parquet file as each field's metadata
(``unit``), in MDF4 as each channel's unit.

Formats: CSV (one file per table), Parquet (pyarrow comes with rerun), or MDF4 (``mdf``:
one ``run.mf4`` with a channel group per table, named after it, every channel with its
unit; needs asammdf, ``pip install -e '.[mdf]'``), which automotive measurement tools
(CANape, INCA, asammdfgui, MDF viewers) open."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.errors import ConfigError

FORMATS = ("csv", "parquet", "mdf")

# the recording's series by entity prefix -> unit (the bus tables take theirs from the DBC)
SERIES_UNITS = (("tracking_fault", ""), ("tracking_", "µm"), ("error_", "µm"), ("voltages_", "V"),
                ("backups_", ""), ("diagnosis_p_hat", "µm/s²"), ("diagnosis_", ""), ("temperature_", "°C"),
                ("timing_latency", "µs"), ("timing_frame_latency", "µs"))


def unit_of(table: str, column: str) -> str:
    """The unit of one exported column: from the DBC for ``bus_*`` tables, else by the
    series' entity (f̂a, r1, r2, the backups and the markers are dimensionless)."""
    if column == "time_s":
        return "s"
    if table.startswith("bus_"):
        from firmware_model import protocol as P
        try:
            sig = P.load_database().get_message_by_name(table[4:]).get_signal_by_name(column)
        except KeyError:
            return ""
        return sig.unit or ""
    return next((u for prefix, u in SERIES_UNITS if column.startswith(prefix)), "")


def _column(entity: str) -> str:
    return entity.strip("/").replace("/", "_")


def _sources(run: Path) -> tuple[Path, Path | None]:
    if run.is_dir():
        rrd = run / "run.rrd"
        logs = [run / n for n in ("bus.blf", "bus.asc") if (run / n).is_file()]
    else:
        rrd, logs = run, [p for p in (run.with_name("bus.blf"), run.with_name("bus.asc")) if p.is_file()]
    if not rrd.is_file():
        raise ConfigError(f"{run}: no run.rrd; expected a run folder of 'hil run' or a run.rrd")
    return rrd, (logs[0] if logs else None)


def tables(run: str | Path) -> dict[str, dict[str, np.ndarray | list]]:
    """name -> {column: values} for every table of a run (see the module doc)."""
    from hil.records.readback import recording_problem, rrd_events, rrd_series
    rrd, log = _sources(Path(run))
    problem = recording_problem(rrd)
    if problem:
        raise ConfigError(f"{rrd}: {problem}")
    series = rrd_series(rrd)
    groups: dict[bytes, list[str]] = {}
    for name, (t, _v) in series.items():
        groups.setdefault(np.ascontiguousarray(t).tobytes(), []).append(name)
    out: dict[str, dict] = {}
    ordered = sorted(groups.values(), key=lambda names: -len(series[names[0]][0]))
    for i, names in enumerate(ordered):
        t = series[names[0]][0]
        if len(t) < 2 and i:
            continue        # a threshold drawn as a line, not a series
        top = "samples" if i == 0 else _column(names[0]).split("_")[0]
        while top in out:
            top += "_"
        out[top] = {"time_s": t, **{_column(n): series[n][1] for n in names}}
    ev = rrd_events(rrd)
    out["events"] = {"time_s": np.array([e[0] for e in ev]), "level": [e[1] for e in ev], "text": [e[2] for e in ev]}
    if log is not None:
        out.update(_bus_tables(log))
    return out


def _bus_tables(log: Path) -> dict[str, dict]:
    from firmware_model import protocol as P
    from hil.records.readback import run_frames
    db = P.load_database()
    rows: dict[str, list] = {}
    for msg in run_frames(log):
        if msg.is_error_frame:
            continue
        try:
            m = db.get_message_by_frame_id(msg.arbitration_id)
        except KeyError:
            continue
        try:
            d = m.decode(bytes(msg.data), decode_choices=False)
        except Exception:
            continue
        rows.setdefault(m.name, []).append((msg.timestamp, msg.is_rx, d))
    out = {}
    for name, lst in rows.items():
        cols = list(lst[0][2])
        table = {"time_s": np.array([r[0] for r in lst]), "rx": np.array([r[1] for r in lst])}
        for c in cols:
            a = np.array([r[2].get(c, np.nan) for r in lst], dtype=float)
            table[c] = a.astype(np.int64) if np.all(np.isfinite(a)) and np.all(a == np.round(a)) else a
        out[f"bus_{name}"] = table
    return out


def export(run: str | Path, fmt: str = "csv", out: str | Path | None = None) -> list[Path]:
    """Write the run's tables into ``out`` (default RUN/export); returns the files."""
    if fmt == "mdf":
        _asammdf()      # a missing extra is said before the run is read
    if fmt not in FORMATS:
        raise ConfigError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    run = Path(run)
    if not run.exists():
        raise ConfigError(f"{run}: no such run folder or recording")
    tabs = tables(run)
    dest = Path(out) if out is not None else (run if run.is_dir() else run.parent) / "export"
    dest.mkdir(parents=True, exist_ok=True)
    if fmt == "mdf":
        return [_write_mdf(dest / "run.mf4", tabs)]
    files = []
    for name, cols in tabs.items():
        if fmt == "csv":
            path = dest / f"{name}.csv"
            _write_csv(path, cols, name)
        else:
            path = dest / f"{name}.parquet"
            _write_parquet(path, cols, name)
        files.append(path)
    return files


def header(table: str, column: str) -> str:
    """A CSV column's header: its name and, in brackets, its unit ("tracking_sensor [µm]")."""
    unit = unit_of(table, column)
    return f"{column} [{unit}]" if unit else column


def _write_parquet(path: Path, cols: dict, table: str) -> None:
    """Columns by their plain names, each field's unit in its metadata (b"unit"), as
    pyarrow and pandas read it back (``schema.field(name).metadata``)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    arrays, fields = [], []
    for k, v in cols.items():
        arr = pa.array(np.asarray(v) if not isinstance(v, list) else v)
        unit = unit_of(table, k)
        fields.append(pa.field(k, arr.type, metadata={b"unit": unit.encode()} if unit else None))
        arrays.append(arr)
    pq.write_table(pa.Table.from_arrays(arrays, schema=pa.schema(fields)), path)


def _write_csv(path: Path, cols: dict, table: str) -> None:
    import csv
    names = list(cols)
    n = len(cols[names[0]])
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow([header(table, c) for c in names])
        data = [cols[c] for c in names]
        for i in range(n):
            row = []
            for c in data:
                v = c[i]
                if isinstance(v, (float, np.floating)):
                    row.append("" if not np.isfinite(v) else repr(float(v)))
                elif isinstance(v, (bool, np.bool_)):
                    row.append(int(v))
                else:
                    row.append(v)
            w.writerow(row)


def _asammdf():
    try:
        import asammdf
    except ImportError:
        raise ConfigError("--format mdf: needs the 'asammdf' package (pip install -e '.[mdf]')") from None
    return asammdf


def _write_mdf(path: Path, tabs: dict) -> Path:
    """One MDF 4.10 file: a channel group per table (acquisition name = the table's name),
    its time_s the group's master channel, text columns as UTF-8 strings, booleans as 0/1."""
    asammdf = _asammdf()
    mdf = asammdf.MDF(version="4.10")
    for name, cols in tabs.items():
        t = np.asarray(cols["time_s"], dtype=float)
        if len(t) == 0:
            continue
        signals = []
        for col, v in cols.items():
            if col == "time_s":
                continue
            if isinstance(v, list):   # text
                a = np.array([str(x).encode("utf-8") for x in v])
                signals.append(asammdf.Signal(a, t, name=col, encoding="utf-8"))
                continue
            a = np.asarray(v)
            if a.dtype == bool:
                a = a.astype(np.uint8)
            signals.append(asammdf.Signal(a, t, name=col, unit=unit_of(name, col)))
        mdf.append(signals, acq_name=name, comment=f"piezo-hil {name}")
    mdf.save(path, overwrite=True)
    mdf.close()
    return path
