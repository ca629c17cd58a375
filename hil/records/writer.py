"""Writing a run's records to its folder: run.rrd from the trace (hil.records.trace) and
the events, the bus log from the frames. ``RecordWriter`` does the writing wherever it
runs; ``LocalRecords`` runs it in the bench's own process between periods (the lock-step
clock), where it costs the loop nothing it waits for. On the real-time clock the same
writer runs in a process of its own (hil.records.process).

Both give the run the same calls (the records sink): ``trace``, ``log(frame)``,
``apply(items)``, ``start()``, ``between(k)`` (the periodic work between periods),
``close(k)`` -> the frame counts ({"tx", "rx", "shapes"}) and ``frames_lost``.
"""
from __future__ import annotations

import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from hil.jsonio import JsonTemplate, write_text_atomic

from hil.records.buslog import BusLog
from hil.records.recording import RerunRecorder
from hil.records.trace import Trace

#: samples per recording chunk: 1 s of run time on both clocks (rerun keeps about 0.25 kB per
#: chunk for the file's footer). With each chunk the bus log is flushed and metrics.json's
#: progress written, and rerun's batcher puts the chunk in the file within 50 ms of wall time
#: (hil.records.recording.BATCH_TICK_S), so a killed run's recording, bus log and progress
#: agree to about a second of run time (issue 25; the lock-step clock had 2 s chunks)
CHUNK = {"realtime": 2500, "lockstep": 2250}   # lock-step: taken every 256 periods, so every 2304 (0.92 s)


class RecordWriter:
    """Writes the trace, the frames and the events of one run (see module doc)."""

    def __init__(self, out: Path, trace: Trace, *, run_id: str, name: str, closed: bool, observer: bool,
                 reference: np.ndarray | None, ranges: dict, log_format: str, strict: bool, clock: str,
                 thresholds=(-0.5, -0.6), blf: str = "fast", zoom: tuple | None = None,
                 started: float | None = None, running: dict | None = None, live: str | None = None,
                 live_decimate: int = 1, live_idle: bool = False):
        """``running``: the run's metrics.json while it runs (status running); with each
        chunk it is rewritten with ``progress`` (see ``samples``)."""
        self.out = Path(out)
        self.running = running
        self._metrics = None      # metrics.json with progress, its fixed part encoded once
        self.trace = trace
        self.closed, self.observer, self.clock = closed, observer, clock
        self.reference = reference
        self.rec = RerunRecorder(self.out / "run.rrd", run_id=run_id, name=name, closed_loop=closed,
                                 observer=observer, strict=strict, ranges=ranges, timing=clock == "realtime",
                                 thresholds=thresholds, zoom=zoom, live=live,
                                 live_decimate=live_decimate, live_idle=live_idle)
        self.buslog = BusLog(self.out / f"bus.{log_format}", blf=blf, started=started)
        self.flushed = 0

    def ready(self) -> None:
        """Before the loop: what the first chunk would otherwise do in it, once: encoding
        metrics.json's fixed part (the first progress write took 3.4-8.1 ms of a 2 s MPC
        run's loop, 1.0-2.2 ms after this), and rerun's first write to the file, which also
        puts the blueprint and the series' styles on disk before the first sample. And the
        live view's relay started (its import of rerun), if there is one (live.py)."""
        if self.running is not None and self._metrics is None:
            self._metrics = JsonTemplate(self.running, "progress")
        self.rec.flush(force=True)
        self.rec.live_ready()

    def samples(self, k: int) -> None:
        """Send samples [flushed, k) to the recording and flush the bus log."""
        i0 = self.flushed
        if k > i0:
            tr = self.trace
            sl = slice(i0, k)
            cols = {"tracking/sensor": tr.y[sl]}
            if self.closed:
                r = self.reference[sl]
                cols.update({"tracking/reference": r, "error/tracking": r - tr.y[sl]})
                if self.observer:
                    cols.update({"diagnosis/fault/f_hat": tr.f_hat[sl], "diagnosis/p_hat": tr.p_hat[sl],
                                 "backups/backup1": tr.backups[sl, 0], "backups/backup2": tr.backups[sl, 1]})
            for i in range(8):
                cols[f"voltages/ch{i + 1}"] = tr.volts[sl, i]
            if self.clock == "realtime":
                cols["timing/latency_us"] = tr.latency[sl] * 1e6
                cols["timing/frame_latency_us"] = tr.frame_latency[sl] * 1e6
                cols["timing/missed"] = tr.missed[sl]
            self.rec.columns(tr.t[sl], cols)
            self.flushed = k
        self.buslog.flush()
        self.progress(k)

    def progress(self, k: int) -> None:
        """metrics.json, while the run runs: how far it got (issue 25: a killed run's folder
        said ``running`` and nothing more), with every chunk. ``samples``: the samples
        handed to the recording and the bus log by now. Not fsync'ed (a killed process's
        writes are the kernel's; a power loss keeps the one before)."""
        if self.running is None:
            return
        if self._metrics is None:
            self._metrics = JsonTemplate(self.running, "progress")
        write_text_atomic(self.out / "metrics.json", fsync=False, text=self._metrics.text({
            "samples": int(k), "run_time_s": float(k * self.trace.ts), "bus_log_frames": self.buslog.frames,
            "updated_at": datetime.now(timezone.utc).isoformat(timespec="milliseconds")}))

    def frames(self, batch) -> None:
        for m in batch:
            self.buslog(m)

    def apply(self, items) -> None:
        """Events, temperatures and markers: ("event", t, text, level), ("temps", t, a, b, c),
        ("marker", path, t, value)."""
        for it in items:
            if it[0] == "event":
                self.rec.event(it[1], it[2], it[3])
            elif it[0] == "temps":
                self.rec.temperatures(*it[1:])
            elif it[0] == "marker":
                self.rec.marker(*it[1:])

    def close(self) -> None:
        try:
            self.buslog.close()
        finally:
            self.rec.close()

    def counts(self) -> dict:
        """The frames written, by direction and shape (the bus load is computed from them)."""
        log = self.buslog
        return {"tx": log.tx_frames, "rx": log.rx_frames, "shapes": dict(log.shapes[False] + log.shapes[True])}


class LocalRecords:
    """The records sink of the lock-step clock: ``RecordWriter`` in this process, a chunk
    of the recording every CHUNK samples between periods and the bus log flushed at every
    other call, so the bus log on disk lags by at most a few hundred periods."""

    frames_lost = 0

    def __init__(self, out: Path, trace: Trace, **kw):
        self.writer = RecordWriter(out, trace, **kw)
        self.trace = trace
        self.log = self.writer.buslog.append
        self.apply = self.writer.apply
        self._written = 0
        self._chunk = CHUNK["lockstep"]
        self._chunk_at = time.monotonic()

    def start(self) -> None:
        self.writer.ready()

    def between(self, k: int) -> None:
        """A chunk every CHUNK samples or every second of wall time, whichever comes first
        (a run slower than real time still puts a chunk on disk every second)."""
        now = time.monotonic()
        if k > self._written and (k - self._written >= self._chunk or now - self._chunk_at >= 1.0):
            self.writer.samples(k)
            self._written, self._chunk_at = k, now
        else:
            self.writer.buslog.flush()

    def close(self, k: int) -> dict:
        self.writer.samples(k)
        self.writer.close()
        return self.writer.counts()
