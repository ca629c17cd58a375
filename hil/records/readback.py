"""Read a run's records back: run.rrd through rerun's own reader, the bus log through
python-can's LogReader decoded with the shipped DBC. Used by tests and ``hil identify``."""
from __future__ import annotations

import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import can
import numpy as np

from firmware_model import protocol as P


class TruncatedRecordingWarning(UserWarning):
    """The recording ends inside a message (a killed run); what came before it is read."""


def salvage_recording(path: str | Path, dest: str | Path) -> Path:
    """Copy every complete message of ``path`` into a valid recording at ``dest`` with
    rerun's own ``rerun rrd merge --continue-on-error``: for a run killed while rerun
    was writing, whose file ends inside a message (rerun's reader and viewer refuse it
    as a whole)."""
    dest = Path(dest)
    r = subprocess.run([sys.executable, "-m", "rerun_cli", "rrd", "merge", "--continue-on-error", str(path),
                        "-o", str(dest)], capture_output=True, text=True)
    if r.returncode != 0 or not dest.exists():
        raise RuntimeError(f"{path}: rerun could not salvage the recording: {r.stderr.strip()[-300:]}")
    return dest


def recording_problem(path: str | Path) -> str | None:
    """None if rerun's reader takes the recording, else its error (a killed run's file
    cut inside a message)."""
    from rerun.chunk import RrdReader
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # a missing footer alone is fine
        try:
            RrdReader(str(path)).recordings()
        except RuntimeError as e:
            return str(e)
    return None


def _chunks(path: str | Path) -> list:
    """Every chunk of the recording's first store, with ``rerun.chunk.RrdReader``.

    A file without a footer (a killed run) reads as it is, one killed before its first
    store's first message as no chunks (issue 25: a campaign's resume crashed on such a
    case folder with "No recording store found"). A run killed while rerun was
    writing can also leave half a message at the end, which rerun's reader refuses as a
    whole; then the complete messages are salvaged into a temporary copy
    (``salvage_recording``), that copy is read, and a ``TruncatedRecordingWarning``
    says so."""
    from rerun.chunk import RrdReader

    def read(p):
        try:
            return RrdReader(str(p)).stream().to_chunks()
        except ValueError as e:      # killed before rerun wrote any of the recording: nothing in it
            if "No recording store" in str(e):
                return []
            raise
    try:
        return read(path)
    except RuntimeError as e:
        first = e
    with tempfile.TemporaryDirectory() as d:
        try:
            fixed = salvage_recording(path, Path(d) / "salvaged.rrd")
        except RuntimeError as e:
            raise RuntimeError(f"{path}: cannot read the recording ({first}); {e}") from first
        warnings.warn(f"{path}: the recording ends inside a message (the run was killed while it was being "
                      f"written); reading the complete messages before it ({first})", TruncatedRecordingWarning,
                      stacklevel=3)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # the salvaged copy's own notes are not the caller's
            return read(fixed)


def _timed_batches(path: str | Path, entities=None):
    """(entity path, record batch, time s) of every temporal chunk on the ``time``
    timeline (see ``_chunks`` for footerless and truncated files); with ``entities``,
    of those entity paths only."""
    for chunk in _chunks(path):
        if chunk.is_static or (entities is not None and str(chunk.entity_path) not in entities):
            continue
        rb = chunk.to_record_batch()
        if "time" not in rb.schema.names:
            continue
        t = np.asarray(rb.column("time").cast("int64").to_numpy(zero_copy_only=False), dtype=float) * 1e-9
        yield str(chunk.entity_path), rb, t


def _scalars(arr) -> np.ndarray:
    """One float a row from a Scalars column (a list array): NaN where a row has none."""
    import pyarrow.compute as pc
    lengths = pc.list_value_length(arr)
    if arr.null_count == 0 and pc.all(pc.equal(lengths, 1)).as_py():     # the usual case: one value a row
        return np.asarray(arr.flatten().to_numpy(zero_copy_only=False), dtype=float)
    return np.array([x[0] if x else np.nan for x in arr.to_pylist()], dtype=float)


def rrd_series(path: str | Path, entities=None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """entity path -> (time s, value) of every scalar series in a recording (or of the
    ``entities`` given, e.g. ``{"/diagnosis/fault/f_hat"}``), sorted by time."""
    parts: dict[str, list] = {}
    for entity, rb, t in _timed_batches(path, entities):
        col = next((n for n in rb.schema.names if n.endswith("Scalars:scalars")), None)
        if col is None:
            continue
        v = _scalars(rb.column(col))
        parts.setdefault(entity, []).append((t, v))
    out = {}
    for k, lst in parts.items():
        t = np.concatenate([a for a, _ in lst])
        v = np.concatenate([b for _, b in lst])
        o = np.argsort(t, kind="stable")
        out[k] = (t[o], v[o])
    return out


def rrd_events(path: str | Path, entity: str = "/events") -> list[tuple[float, str, str]]:
    """(time s, level, text) of every TextLog entry at ``entity``, sorted by time."""
    out = []
    for path_, rb, t in _timed_batches(path):
        if path_ != entity or "TextLog:text" not in rb.schema.names:
            continue
        texts = [x[0] if x else "" for x in rb.column("TextLog:text").to_pylist()]
        levels = ([x[0] if x else "" for x in rb.column("TextLog:level").to_pylist()]
                  if "TextLog:level" in rb.schema.names else [""] * len(texts))
        out += list(zip(t.tolist(), levels, texts))
    return sorted(out, key=lambda e: e[0])


def run_frames(path: str | Path):
    """The frames of a .blf/.asc bus log with their times from the log's start: a BLF
    reader adds the header's start date to every frame (the run's wall-clock start, for a
    log of this bench: hil.records.buslog.BusLog), which is taken off again; ASC times are
    read relative to the log's start already. An absolute time of today holds about 0.2 µs
    (a float of 1.8e9 s), so the difference is rounded to 1 µs: the run's clock to within
    what its log can say (lock-step samples are 400 µs apart)."""
    from hil.records.blf import UNIX_TIME_FROM
    reader = can.LogReader(str(path))
    start = getattr(reader, "start_timestamp", None) if isinstance(reader, can.BLFReader) else None
    if not start or start < UNIX_TIME_FROM:
        yield from reader
        return
    for msg in reader:
        msg.timestamp = round(msg.timestamp - start, 6)
        yield msg


def bus_frames(path: str | Path, names=("NODE_SENSOR", "BENCH_CMD")) -> dict[str, list[dict]]:
    """Decode a .blf/.asc bus log with the DBC: message name -> list of signal dicts
    (each with ``_t`` the frame's time from the log's start: the run's clock)."""
    db = P.load_database()
    wanted = {db.get_message_by_name(n).frame_id: n for n in names}
    out: dict[str, list[dict]] = {n: [] for n in names}
    for msg in run_frames(path):
        name = wanted.get(msg.arbitration_id)
        if name is None or msg.is_error_frame:
            continue
        d = P.codec(name).decode(bytes(msg.data))
        d["_t"] = msg.timestamp
        d["_rx"] = msg.is_rx
        out[name].append(d)
    return out
