"""Records of a run: rerun recording (run.rrd), bus log (bus.asc/.blf), metrics.json.

The rerun recording is written as the run goes: samples are sent in chunks
(hil.records.writer.CHUNK: 1 s of run time, and at least one a second of wall time on
the lock-step clock) with ``send_columns`` on the ``time`` duration timeline (no
per-sample log calls); rerun writes them from its own threads: its batcher hands what
it holds to the file every ``BATCH_TICK_S`` or ``BATCH_BYTES`` (a chunk is about 1.6 MB),
so a killed run still leaves a readable file up to about its last second (``hil
salvage`` then gives it its footer: hil.records.salvage). Only closing waits for the
file. The blueprint opens on the views an engineer
reads: tracking, error, channel voltages, fault estimate with r1/r2, p-hat, backups,
temperatures and the fault markers.
"""
from __future__ import annotations

import bisect
from pathlib import Path

import numpy as np

from hil.records import streams

#: rerun's batcher (its thread hands the stream to the file): at least every 50 ms or
#: 512 KiB. A flush with every chunk did this before and cost the loop 2-3 ms a chunk (it
#: waits on the batcher: 4 % of a 2 s MPC run's loop, benchmarks/bench_loop.py). With
#: rerun's defaults (200 ms, 2 MiB) a killed lock-step run's recording trailed its progress
#: by up to a chunk (0.92 s; benchmarks/kill_run.py, 6 kills); with these, by none in 16.
BATCH_TICK_S = 0.05
BATCH_BYTES = 512 * 1024
EVENT_LINES = 40     # events the events table shows (the last ones; the text log keeps all)
CHANNEL_WIDTHS = [5.0, 4.4, 3.8, 3.2, 2.6, 2.0, 1.4, 1.0]
CHANNEL_COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                  (140, 86, 75), (227, 119, 194), (127, 127, 127)]


def nice_range(lo: float, hi: float, pad: float = 0.08) -> tuple[float, float] | None:
    """A y range around [lo, hi] on which rerun's plot labels several ticks.

    The viewer labels grid lines only at powers of ten, and only where they are about 20
    px or more apart, which in a panel of 150-250 px is the largest power of ten that fits
    the range. A range holding one such tick (the paper run's tracking error, ±0.76 µm)
    showed one label, "0": it is widened to the next multiples of that power (±1 µm: -1,
    0, 1). More than MAX_TICKS of them are too close to label (p̂'s -3e6..6e6 µm/s²
    showed "0" only), and the next power of ten is used. ``pad`` is room on each side, as
    a fraction of the span."""
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return None
    span = max(hi - lo, 1e-3 * max(abs(lo), abs(hi)), 1e-9)
    mid = 0.5 * (lo + hi)
    lo, hi = min(lo, mid - span / 2) - pad * span, max(hi, mid + span / 2) + pad * span
    step = 10.0 ** np.floor(np.log10(hi - lo))
    if labelled_ticks(lo, hi) > MAX_TICKS:     # too close to be labelled: the next power of ten
        step *= 10.0
    if np.floor(hi / step) - np.ceil(lo / step) < 1:      # fewer than two labelled ticks
        lo, hi = min(lo, np.floor(lo / step) * step), max(hi, np.ceil(hi / step) * step)
        lo, hi = lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo)
    return float(lo), float(hi)


MAX_TICKS = 8   # labelled ticks a 150-250 px plot shows (about 20 px apart)


def labelled_ticks(lo: float, hi: float) -> int:
    """How many grid lines in [lo, hi] sit at multiples of the largest power of ten that
    fits the range (the ones the viewer labels)."""
    step = 10.0 ** np.floor(np.log10(hi - lo))
    return int(np.floor(hi / step + 1e-9) - np.ceil(lo / step - 1e-9) + 1)


def blueprint(closed_loop: bool = True, observer: bool = True, ranges: dict | None = None, timing: bool = False,
              zoom: tuple[float, float, str] | None = None):
    """The run's default blueprint. ``ranges`` maps view origin -> (lo, hi) so every
    plot opens on its data (the viewer's auto-fit does not always catch up). ``zoom``
    (t0, t1, title) adds the reference and the error over that span on their own, for the
    short fast segments (the paper's 50 and 100 Hz, 6 % of the run) that the full-run
    plots squeeze into a few pixels."""
    import rerun.blueprint as rrb
    ranges = ranges or {}

    def ts_view(origin, name, contents=None, y_range=None, legend=None, window=None):
        kw = {}
        y_range = y_range or ranges.get(origin)
        if y_range is not None:
            kw["axis_y"] = rrb.ScalarAxis(range=y_range, zoom_lock=False)
        if legend is not None:
            kw["plot_legend"] = legend
        if window is not None:
            kw["time_ranges"] = rrb.VisibleTimeRange("time", start=rrb.TimeRangeBoundary.absolute(seconds=window[0]),
                                                     end=rrb.TimeRangeBoundary.absolute(seconds=window[1]))
        return rrb.TimeSeriesView(origin=origin, name=name, contents=contents or f"{origin}/**", **kw)

    voltages = ts_view("/voltages", "Channel voltages (V); coinciding channels drawn narrower on top",
                       y_range=(-5.0, 105.0), legend=rrb.PlotLegend(corner="LeftTop", visible=True))
    if closed_loop:
        left = [ts_view("/tracking", "Reference vs displacement (µm)", legend=rrb.PlotLegend(corner="LeftTop"))]
        shares = [1.3]
        if zoom is not None:
            t0, t1, title = zoom
            left.append(rrb.Horizontal(
                ts_view("/tracking", f"{title}: reference vs displacement (µm)", window=(t0, t1),
                        contents=["/tracking/reference", "/tracking/sensor"], legend=rrb.PlotLegend(visible=False)),
                ts_view("/error", f"{title}: tracking error (µm)", window=(t0, t1),
                        legend=rrb.PlotLegend(visible=False))))
            shares.append(1.0)
        left += [ts_view("/error", "Tracking error (µm)", legend=rrb.PlotLegend(visible=False)), voltages]
        shares += [1.0, 1.4]
    else:
        left, shares = [ts_view("/tracking", "Displacement (µm)"), voltages], [1.0, 1.0]
    right, rshares = [], []
    if observer:
        right += [ts_view("/diagnosis/fault", "Fault estimate f̂a with r1, r2"),
                  ts_view("/backups", "Backup layers ON/OFF", y_range=(-0.1, 1.1)),
                  ts_view("/diagnosis/p_hat", "Temperature perturbation p̂ (µm/s²)",
                          legend=rrb.PlotLegend(visible=False))]
        rshares += [1.2, 0.8, 1.0]
    right.append(ts_view("/temperature", "Temperatures (°C)", legend=rrb.PlotLegend(corner="RightTop")))
    rshares.append(1.0)
    if timing:   # the real-time clock: loop latency per sample and the samples the node held
        right.append(ts_view("/timing", "Real time: latency (µs), missed samples"))
        rshares.append(1.0)
    right.append(rrb.Tabs(rrb.TextDocumentView(origin="/events_table", name="Events"),
                          rrb.TextLogView(origin="/events", name="Event log",
                                          # one entity: no path column, room for the text
                                          columns=rrb.TextLogColumns(timeline_columns=["time"],
                                                                     text_log_columns=["loglevel", "body"])),
                          active_tab=0))
    rshares.append(1.4)
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*left, row_shares=shares), rrb.Vertical(*right, row_shares=rshares),
                       column_shares=[3, 2]),
        rrb.TimePanel(timeline="time", play_state="following", expanded=False),
        collapse_panels=True,
    )


class _Column:
    """A Scalars column as ``rr.send_columns`` takes it (its descriptor and its arrow list
    array), the list array built here once (what ``rr.ComponentColumn`` builds again on
    every send)."""

    __slots__ = ("descriptor", "array")

    def __init__(self, descriptor, array):
        self.descriptor, self.array = descriptor, array

    def component_descriptor(self):
        return self.descriptor

    def as_arrow_array(self):
        return self.array


class RerunRecorder:
    """Buffered, batched rerun recording of one run."""

    def __init__(self, path: Path, *, run_id: str, closed_loop: bool, observer: bool,
                 thresholds=(-0.5, -0.6), strict: bool = False, ranges: dict | None = None, name: str | None = None,
                 timing: bool = False, zoom: tuple | None = None, live: str | None = None,
                 live_decimate: int = 1, live_idle: bool = False):
        """``live``: a rerun+http URL that also gets the recording as it is written
        (hil.records.live; run.rrd is the same either way); ``live_idle``: its relay at
        SCHED_IDLE while it keeps up (the real-time clock's records writer; live.py)."""
        import pyarrow as pa
        import rerun as rr
        self.rr, self._pa = rr, pa
        self._scalars_descriptor = rr.Scalars.descriptor_scalars()
        self._offsets: dict = {}     # row offsets (arrow) by chunk length
        self.path = Path(path)
        batcher = rr.ChunkBatcherConfig.DEFAULT()
        batcher.flush_tick, batcher.flush_num_bytes = BATCH_TICK_S, BATCH_BYTES
        self.rec = rr.RecordingStream("piezo-hil", recording_id=run_id, batcher_config=batcher)
        self._live = None
        self.live_decimate = int(live_decimate)
        if strict:
            rr.set_strict_mode(True)
        bp = blueprint(closed_loop, observer, ranges, timing, zoom)
        streams.save(self.rec, self.path, bp)
        if live:
            from hil.records.live import LiveStream, Tee
            self._live = LiveStream(live, run_id=run_id, blueprint=bp, idle=live_idle)
            self.rec = Tee(self.rec, self._live)
        if name:
            self.rec.send_recording_name(name)   # the viewer lists the run by it
        self.closed_loop, self.observer, self.thresholds = closed_loop, observer, thresholds
        self._styles()
        self._temps: list[tuple[float, float, float, float]] = []
        self._pending: list[tuple[float, str, str]] = []         # events for the next flush: (t, text, level)
        self._events: list[tuple[float, int, str, str]] = []     # the table's: (t, order, level, text), sorted
        self._n_events = 0

    def _styles(self) -> None:
        rr, rec = self.rr, self.rec
        style = lambda path, **kw: rec.log(path, rr.SeriesLines(**kw), static=True)  # noqa: E731
        style("tracking/reference", colors=[(150, 150, 150)], names=["reference"], widths=[2.0])
        style("tracking/sensor", colors=[(31, 119, 180)], names=["displacement (sensor)"])
        style("error/tracking", colors=[(214, 39, 40)], names=["r - y"])
        style("diagnosis/fault/f_hat", colors=[(44, 160, 44)], names=["f̂a"], widths=[2.0])
        style("diagnosis/fault/r1", colors=[(255, 127, 14)], names=["r1"])
        style("diagnosis/fault/r2", colors=[(214, 39, 40)], names=["r2"])
        style("diagnosis/p_hat", colors=[(148, 103, 189)], names=["p̂"])
        style("backups/backup1", colors=[(255, 127, 14)], names=["backup 1 (ch1)"])
        style("backups/backup2", colors=[(214, 39, 40)], names=["backup 2 (ch8)"])
        for i in range(8):   # later channels narrower: channels on the same command show as nested bands
            style(f"voltages/ch{i + 1}", colors=[CHANNEL_COLORS[i]], names=[f"ch{i + 1}"],
                  widths=[CHANNEL_WIDTHS[i]])
        for name, color in (("chamber_tc1", (255, 127, 14)), ("chamber_tc2", (214, 39, 40)),
                            ("internal_tc", (31, 119, 180))):
            style(f"temperature/{name}", colors=[color], names=[name])
        style("timing/latency_us", colors=[(31, 119, 180)], names=["latency µs (reading taken -> command)"])
        style("timing/frame_latency_us", colors=[(255, 127, 14)], names=["latency µs (reading sent -> command)"])
        style("timing/missed", colors=[(214, 39, 40)], names=["missed (1)"])
        for path, color, name in (("tracking/fault_true", (214, 39, 40), "true breakdown"),
                                  ("tracking/fault_detected", (44, 160, 44), "detected"),
                                  ("diagnosis/fault/true", (214, 39, 40), "true breakdown")):
            rec.log(path, rr.SeriesPoints(colors=[color], names=[name], markers=["cross"], marker_sizes=[8.0]),
                    static=True)

    def columns(self, t: np.ndarray, cols: dict) -> None:
        """Send one chunk of samples: ``cols`` maps entity path -> array like ``t``."""
        rr, rec = self.rr, self.rec
        if len(t) == 0:
            return
        idx = [rr.TimeColumn("time", duration=t)]
        if self._live is not None and self.live_decimate > 1:
            from hil.records.live import envelope
            for path, v in cols.items():      # the file every sample, the viewer each window's extremes
                rec.file.send_columns(path, indexes=idx, columns=self._scalars(v))
                i = envelope(v, self.live_decimate)
                self._live.put(("send_columns", (path,), {"indexes": [rr.TimeColumn("time", duration=t[i])],
                                                          "columns": self._scalars(v[i], keep=False)}))
        else:
            for path, v in cols.items():
                rec.send_columns(path, indexes=idx, columns=self._scalars(v))
        if self.observer:
            edges = [rr.TimeColumn("time", duration=np.array([t[0], t[-1]]))]
            for name, r in zip(("r1", "r2"), self.thresholds):
                rec.send_columns(f"diagnosis/fault/{name}", indexes=edges, columns=self._scalars(np.array([r, r])))
        self.flush(force=False)

    def _scalars(self, v, keep: bool = True) -> list:
        """``rr.Scalars.columns(scalars=v)`` (one scalar a row), built from its parts: the
        archetype's constructor and checks, and converting the row offsets to arrow on
        every send, were most of the Python time of a chunk's 20 ``send_columns`` (the
        chunks are the same: tests/test_bench.py). The offsets are kept, as arrow
        arrays, by length (``keep``: not for lengths that seldom come twice)."""
        pa = self._pa
        n = len(v)
        offsets = self._offsets.get(n)
        if offsets is None:
            offsets = pa.array(np.arange(n + 1, dtype=np.int32))
            if keep:       # (not the live view's envelopes: a length each)
                if len(self._offsets) >= 8:      # chunks of many lengths (wall-time chunks): keep a few
                    self._offsets.clear()
                self._offsets[n] = offsets
        values = pa.array(np.ascontiguousarray(v, dtype=np.float64))
        return [_Column(self._scalars_descriptor, pa.ListArray.from_arrays(offsets, values))]

    def temperatures(self, t: float, tc1: float, tc2: float, internal: float) -> None:
        self._temps.append((t, tc1, tc2, internal))

    def event(self, t: float, text: str, level: str = "INFO") -> None:
        """An event at run time ``t``: a TextLog at ``events``, and the run's events as a
        markdown table at ``events_table`` (static, rewritten by ``flush`` when events came,
        in time order: the ground-truth breakdowns are logged after the run). The viewer
        sized the text log's columns on its first, still empty frame, which cut every time
        to "+1…" and every text to a few letters; the document has no columns to size. It
        lists the last EVENT_LINES events; the log keeps all.

        Events are held until the next ``flush`` (with every chunk of samples, and at the
        end) and sent there in one ``send_columns``, as the temperatures are. Logged one by
        one, a real-time run on a loaded machine sent 50-100 a second (one per deadline-miss
        event), each a ``set_time`` and a ``log`` in the records writer, twice with a live
        viewer (hil.records.live), where rerun's network batcher sent each as a message of
        its own: the stream's work grew with the misses it caused (issue 27)."""
        self._pending.append((float(t), text, level))
        row = (t, self._n_events, level, text.replace("|", "/"))
        self._n_events += 1
        if len(self._events) < EVENT_LINES or row > self._events[0]:
            bisect.insort(self._events, row)
            del self._events[:-EVENT_LINES]       # the table shows the last EVENT_LINES by time

    def _send_events(self) -> None:
        rr, ev = self.rr, self._pending
        self._pending = []
        self.rec.send_columns("events", indexes=[rr.TimeColumn("time", duration=np.array([e[0] for e in ev]))],
                              columns=rr.TextLog.columns(text=[e[1] for e in ev], level=[e[2] for e in ev]))
        self._events_table()

    def _events_table(self) -> None:
        rows = self._events
        more = self._n_events - len(rows)
        self.rec.log("events_table", self.rr.TextDocument(
            "| time (s) | level | event |\n|---:|---|---|\n"
            + "\n".join(f"| {t:.4f} | {lv} | {tx} |" for t, _, lv, tx in rows)
            + (f"\n\n{more} earlier events: see the Event log tab" if more else ""), media_type="text/markdown"),
            static=True)

    def marker(self, path: str, t: float, value: float) -> None:
        self.rec.set_time("time", duration=t)
        self.rec.log(path, self.rr.Scalars(value))

    def flush(self, force: bool = True) -> None:
        """Send buffered temperatures and events; with ``force``, write the stream to disk
        now and wait until it is written (set-up, closing); else (with each chunk) leave
        that to rerun's batcher (module doc) and only tell the live view's thread to send
        what it has."""
        rr, rec = self.rr, self.rec
        if self._temps:
            arr = np.asarray(self._temps)
            idx = [rr.TimeColumn("time", duration=arr[:, 0])]
            for j, name in enumerate(("chamber_tc1", "chamber_tc2", "internal_tc"), start=1):
                rec.send_columns(f"temperature/{name}", indexes=idx, columns=self._scalars(arr[:, j]))
            self._temps.clear()
        if self._pending:
            self._send_events()
        if force:
            rec.flush(timeout_sec=10.0)
        elif self._live is not None:
            self._live.put(("flush", (), {}))

    def live_ready(self) -> bool | None:
        """Wait (bounded) for the live view's relay to be ready before the loop
        (live.LiveStream.wait_ready); None: no live view."""
        return None if self._live is None else self._live.wait_ready()

    def close(self) -> None:
        """Flushed, written, and the stream ended with its threads (hil.records.streams)."""
        self.flush()
        rec, self.rec = self.rec, None
        try:
            rec.disconnect()
        finally:
            del rec
            streams.sweep()
