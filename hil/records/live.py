"""A run's recording streamed to a viewer while it runs (``hil run --connect/--serve``).

The recording's calls (log, send_columns, set_time, the recording's name) go to run.rrd
as always and, through a bounded queue, to a second recording stream with the same
recording id, on a thread of its own, whose sink is rerun's gRPC client to ``url``
(a viewer, or the proxy ``hil run --serve`` starts). It runs wherever the records are
written: between periods on the lock-step clock, in the records writer process on the
real-time one, never in the control loop.

Decisions (rerun 0.41's gRPC sink, measured: setting it blocks 5 s while it cannot
connect, and a flush raises "gRPC has been unable to connect for 6s"):
- nothing the run does waits for the viewer: the queue is put to without blocking, and
  a full queue (a viewer slower than the run, a receiver that stops reading) drops the
  newest calls and counts them; the thread does the connecting and the sending;
- a viewer that cannot be reached, or is lost, ends the live stream for the rest of the
  run, with one line that says so; run.rrd and the run are not touched;
- a viewer that connects late to ``--serve``'s proxy gets what the proxy buffered
  (``--serve-memory``), which is rerun's server's own behaviour.
"""
from __future__ import annotations

import queue
import sys
import threading

from hil.records import streams

#: calls held for the viewer: about 25 s of run at one batch of columns a second (with
#: temperatures, events and markers between)
QUEUE = 1024
FORWARDED = ("log", "send_columns", "set_time", "send_recording_name")


def disconnect(rec) -> None:
    """End a live recording stream whatever state its viewer left it in."""
    if rec is not None:
        try:
            rec.disconnect()
        except Exception:
            pass


def url_problem(url) -> str | None:
    """Why ``url`` cannot be a live viewer's address (None: it can)."""
    if isinstance(url, str) and url.startswith(("rerun+http://", "rerun+https://")):
        return None
    return f"--connect: {url!r}: expected a viewer's URL, rerun+http://HOST:PORT/proxy"


class LiveStream:
    """The thread that sends a copy of the recording to ``url`` (see module doc)."""

    def __init__(self, url: str, *, run_id: str, blueprint, say=None, app_id: str = "piezo-hil"):
        self.url = url
        self.q: queue.Queue = queue.Queue(QUEUE)
        self.dropped = 0
        self.sent = 0
        self.lost: str | None = None
        self._say = say or (lambda s: print(f"hil run: {s}", file=sys.stderr, flush=True))
        streams.streaming()
        self._t = threading.Thread(target=self._main, args=(app_id, run_id, blueprint), name="hil-live", daemon=True)
        self._t.start()

    def put(self, call: tuple) -> None:
        if self.lost is not None:
            return
        try:
            self.q.put_nowait(call)
        except queue.Full:
            self.dropped += 1

    def _main(self, app_id: str, run_id: str, blueprint) -> None:
        import rerun as rr
        rec = None
        try:
            rec = rr.RecordingStream(app_id, recording_id=run_id)
            streams.set_sinks(rec, [rr.GrpcSink(self.url)], blueprint, app_id)
            while True:
                call = self.q.get()
                if call is None:
                    rec.flush(timeout_sec=5.0)
                    break
                name, args, kw = call
                if name == "flush":
                    rec.flush(timeout_sec=0.0)
                else:
                    getattr(rec, name)(*args, **kw)
                    self.sent += 1
        except Exception as e:       # the viewer unreachable or gone: the live stream ends, the run goes on
            self.lost = f"{type(e).__name__}: {e}"
            self._say(f"live view: the stream to {self.url} ended ({self.lost}); the run and its records go on")
            while True:              # let close() find the end marker
                try:
                    if self.q.get_nowait() is None:
                        break
                except queue.Empty:
                    break
        finally:
            disconnect(rec)

    def close(self, wait_s: float = 3.0) -> dict:
        """End the stream (what is queued is sent first, for up to ``wait_s``); returns
        what happened: sent, dropped, lost (None: the viewer got everything queued)."""
        try:
            self.q.put(None, timeout=wait_s)
        except queue.Full:
            pass
        self._t.join(wait_s)
        if self._t.is_alive() and self.lost is None:
            self.lost = f"still sending after {wait_s:.0f} s at the end of the run"
        if self.dropped:
            self._say(f"live view: {self.dropped} recording call(s) not sent to {self.url} (the viewer fell behind "
                      f"the run; run.rrd has them all)")
        return {"url": self.url, "sent": self.sent, "dropped": self.dropped, "lost": self.lost}


def envelope(v, n: int):
    """The samples of a series the live view gets when it is decimated by ``n``
    (``RunConfig.live_decimate``): of each window of ``n`` samples, the lowest and the
    highest, and the first NaN of a window that has one; their indices, in time order.

    Decisions: a peak detect, as a scope's display has, not every n-th sample: a deadline
    miss (``timing/missed`` 1 for one sample), a latency peak or a step shows in the live
    view as it happened; every point shown is a sample the run recorded, at its own time
    (never a mean the run did not have). A NaN is a reading that never came: kept, so a
    gap stays a gap. Windows start at the chunk's first sample. At most 3 points of n."""
    import numpy as np
    v = np.asarray(v, dtype=np.float64)
    m = len(v)
    if n <= 1 or m == 0:
        return np.arange(m)
    k = -(-m // n)
    w = np.full(k * n, np.nan)
    w[:m] = v
    w = w.reshape(k, n)
    real = (np.arange(k * n) < m).reshape(k, n)
    nan = np.isnan(w) & real
    finite = real & ~nan
    base = np.arange(k) * n
    lo = np.where(finite, w, np.inf).argmin(1) + base
    hi = np.where(finite, w, -np.inf).argmax(1) + base
    has = finite.any(1)
    gap = nan.any(1)
    out = np.concatenate([lo[has], hi[has], (nan.argmax(1) + base)[gap]])
    return np.unique(out)


class Tee:
    """A rerun recording stream that also feeds a ``LiveStream``: every call of
    ``FORWARDED`` goes to both, ``flush`` to the file now and to the viewer's thread
    without waiting, anything else to the file's stream only."""

    def __init__(self, rec, live: LiveStream):
        self._rec, self.live = rec, live

    def __getattr__(self, name):
        attr = getattr(self._rec, name)
        if name not in FORWARDED:
            return attr

        def both(*args, **kw):
            out = attr(*args, **kw)
            self.live.put((name, args, kw))
            return out
        return both

    @property
    def file(self):
        """The recording stream that writes run.rrd, on its own (calls that the viewer
        gets otherwise: hil.records.recording's decimated columns)."""
        return self._rec

    def flush(self, *args, **kw):
        out = self._rec.flush(*args, **kw)
        self.live.put(("flush", (), {}))
        return out

    def disconnect(self):
        self._rec.disconnect()
        self.summary = self.live.close()
