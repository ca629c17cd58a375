"""A run's recording streamed to a viewer while it runs (``hil run --connect/--serve``).

The recording's calls (log, send_columns, set_time, the recording's name) go to run.rrd
as always and, in batches through a bounded queue, to a thread of their own that passes them on to
the relay (hil.records.relay): a process of its own, the only one that holds a gRPC
connection to ``url`` (a viewer, or the proxy ``hil run --serve`` starts). The queue is
fed wherever the records are written: between periods on the lock-step clock, in the
records writer process on the real-time one, never in the control loop.

Decisions:
- nothing the run does waits for the viewer: the queue is put to without blocking, and
  a full queue (a viewer slower than the run, a relay that waits for its viewer) drops
  the newest batch of calls and counts its calls;
- the gRPC client lives in the relay, not here: rerun 0.41's client waits for a viewer
  that stopped reading without a time limit when it is disconnected, replaced or at the
  interpreter's exit, and no call bounds that wait (measured; relay module doc). The
  run ends the relay, so the run's process ends whatever the viewer does;
- a viewer that cannot be reached, that never answers, or that stops taking data for the
  relay's ``STALL_S`` ends the live stream for the rest of the run, with one line that
  says so; run.rrd and the run are not touched;
- the relay runs at SCHED_OTHER at the niceness of the process that feeds it (the run's
  on the lock-step clock, where the run waits for nobody), except the real-time records
  writer's relay, which is scheduled as the writer itself is (process._Backlog): at
  SCHED_IDLE, taking only CPU time the bench and the node leave, while it keeps up; at
  SCHED_OTHER (the writer's +10) once a call has waited ``OVERDUE_S`` for it, until the
  queue is empty again, so that on a machine with no idle time the viewer still gets the
  run as it runs (at SCHED_IDLE to the end, a relay beside two busy loops had not even
  imported rerun 20 s into a run, and its viewer got the run only at its end); and at
  SCHED_OTHER from the recording's close on, so that what it holds reaches the viewer
  within the close's wait. At SCHED_OTHER nice +10 throughout, the relay cost a
  real-time run under normal scheduling 1.60x the misses without a viewer
  (bench_realtime, 4 rounds); idle until the close, 1.03x and 1.02x (two runs; 0.88x
  and 0.65x under SCHED_FIFO). Where the process may not take a child back from
  SCHED_IDLE (no root, no RLIMIT_NICE for it: process.can_leave_idle) the relay stays at
  SCHED_OTHER;
- the run's set-up waits for the relay to be ready, rerun imported and its stream open,
  before the loop starts (LiveStream.wait_ready, from the records writer's ``ready``; up
  to ``START_S`` on the lock-step clock, ``IDLE_START_S`` for the real-time writer's
  idle relay, left at SCHED_IDLE): the relay's start, 0.5 s of CPU here, most of it
  rerun's import, ran beside the loop's first half second (beside a real-time loop it
  took 1.2-1.4 s of CPU, at SCHED_IDLE and then lifted as overdue). Measured on the
  lock-step clock (bench_live, 16 rounds, 20 s runs, 2026-12-24): with a viewer that
  stops reading, the loop 1.10x none's without the wait, 1.04x with it; the set-up 0.3 s
  longer (2 s longer where nothing answers: the relay's probe, after which the run says
  the stream ended, before its loop); on the real-time clock, LiveStream.wait_ready;
- the calls go to the relay in batches: held until the recording's next ``flush`` (each
  chunk of samples, the set-up's end, the close), then put in the queue and written to
  the relay's pipe at once (or once ``BATCH`` calls are held), instead of one put, one
  wake of the live thread and one pipe write per call (about 25 a chunk). QUEUE bounds
  the calls held, not the batches: a batch that does not fit is dropped whole and its
  calls counted. With the relay's watchdog waiting at each flush frame (relay module
  doc), bench_realtime's live side under normal scheduling, 24 rounds a side alternated
  with the version before (2026-12-25, 11:38-11:58): each round's live / bench a median
  of 1.11 against 1.22 (one-sided Mann-Whitney p = 0.10: a lead, not a finding); the
  rounds' misses pooled 1.16x against 1.07x, the version before's total carried by one
  round whose bench side missed 1373 (0.2-0.35 thousand in the others);
- a viewer that connects late to ``--serve``'s proxy gets what the proxy buffered
  (``--serve-memory``), which is rerun's server's own behaviour.
"""
from __future__ import annotations

import os
import queue
import subprocess
import sys
import threading
import time

#: calls held for the viewer: about 25 s of run at one batch of columns a second (with
#: temperatures, events and markers between)
QUEUE = 1024
#: calls held before a flush at most: a batch goes to the relay without waiting for one
BATCH = 256
#: beyond the close's wait, for a relay still starting (a Python with rerun to import: 1 s
#: here, several on a loaded machine, where a 1 s run's relay was killed before it had
#: connected and its viewer got nothing). A stalled viewer does not use it: the relay's
#: own last flush is bounded by the close's wait, and it ends after it.
START_S = 10.0
#: the real-time writer's idle relay: how long the run's set-up waits for it to be ready
IDLE_START_S = 3.0
#: a call waited this long (wall seconds) for an idle relay: the relay leaves SCHED_IDLE
#: until it has caught up (the records writer's own OVERDUE_S)
OVERDUE_S = 0.8
_now = time.monotonic
FORWARDED = ("log", "send_columns", "set_time", "send_recording_name")


def url_problem(url) -> str | None:
    """Why ``url`` cannot be a live viewer's address (None: it can)."""
    if isinstance(url, str) and url.startswith(("rerun+http://", "rerun+https://")):
        return None
    return f"--connect: {url!r}: expected a viewer's URL, rerun+http://HOST:PORT/proxy"


class Relay:
    """The relay process (hil.records.relay) for one recording stream to ``url``:
    ``send(obj)`` passes one frame (blocking: call it from a thread that may wait),
    ``end(wait_s)`` ends the input and returns the relay's last line."""

    def __init__(self, url: str, *, app_id: str, recording_id: str | None, blueprint, wait_s: float = 3.0,
                 idle: bool = False):
        """``recording_id`` None: only finished recordings (``("rrd", ...)`` frames) go
        through; ``idle``: the relay starts at SCHED_IDLE (``lift`` ends it)."""
        from hil.records import relay
        relay.picklable_descriptors()
        self._frame = relay.frame
        self.idle = idle
        self.final = False
        self._policy_lock = threading.Lock()
        here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env = dict(os.environ, RUST_LOG="off", RERUN_ANALYTICS="0",
                   PYTHONPATH=os.pathsep.join(x for x in (here, os.environ.get("PYTHONPATH")) if x))
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.records.relay", "--wait", f"{wait_s:g}"]
                                     + (["--idle"] if idle else []),
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        self._early = b""         # what wait_ready read of stdout (end reads the rest)
        self.send((url, app_id, recording_id, blueprint))

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the relay's ``ready`` (rerun imported, the stream
        open); False: it said something else first (``lost ...``: it has ended), ended,
        or is still starting."""
        import select
        fd = self.proc.stdout.fileno()
        deadline = _now() + timeout_s
        while b"\n" not in self._early:
            left = deadline - _now()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                return False
            part = os.read(fd, 4096)
            if not part:
                return False
            self._early += part
        return self._early.split(b"\n", 1)[0] == b"ready"

    def lift(self, final: bool = False) -> None:
        """Every thread of an idle relay to SCHED_OTHER (its niceness unchanged); ``final``:
        for good (the recording's close), ``rest`` does nothing after it."""
        with self._policy_lock:
            self.final = self.final or final
            if self.idle:
                self._set(os.SCHED_OTHER)
                self.idle = False

    def rest(self) -> None:
        """Every thread of the relay back to SCHED_IDLE (unless lifted for good)."""
        with self._policy_lock:
            if not self.idle and not self.final:
                self._set(os.SCHED_IDLE)
                self.idle = True

    def _set(self, policy: int) -> None:
        from hil.records.process import schedule_threads
        schedule_threads(self.proc.pid, policy)    # rerun's threads in the relay, one by one

    def send(self, obj) -> None:
        """Raises OSError (BrokenPipeError) once the relay has ended."""
        self.send_many([obj])

    def send_many(self, objs) -> None:
        """Several frames in one write (LiveStream's batches: module doc)."""
        self.proc.stdin.write(b"".join(self._frame(o) for o in objs))
        self.proc.stdin.flush()

    def end(self, wait_s: float) -> str:
        """Tell the relay to send what it holds within ``wait_s``, wait that long and
        ``START_S`` more for it to end (killed after), and return its last line ('' if it
        said nothing)."""
        try:
            self.send(("end", wait_s))
        except (OSError, ValueError):
            pass
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=wait_s + START_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            self.proc.stdout.close()
            return ""
        out = self._early + self.proc.stdout.read()
        self.proc.stdout.close()
        lines = out.decode(errors="replace").strip().splitlines()
        return lines[-1] if lines else ""


class LiveStream:
    """The thread that passes a copy of the recording to the relay for ``url`` (see
    module doc)."""

    def __init__(self, url: str, *, run_id: str, blueprint, say=None, app_id: str = "piezo-hil",
                 wait_s: float = 3.0, idle: bool = False):
        """``idle``: the relay at SCHED_IDLE while it keeps up, lifted when a call is
        overdue and at ``close`` (module doc), where the process can take it back."""
        from hil.records.process import can_leave_idle
        self.url = url
        self._idle = idle and can_leave_idle()
        self._closing = False
        self._waiting_since: float | None = None    # the put time of the call being sent
        self.q: queue.Queue = queue.Queue()       # (put time, calls, their count less flushes); None: the end
        self._batch: list = []                     # calls held until the next flush (put)
        self._held = 0                             # calls in the queue, at most QUEUE
        self._count = threading.Lock()
        self.dropped = 0
        self.sent = 0
        self.lost: str | None = None
        self._wait_s = wait_s
        self._relay: Relay | None = None
        self._said = False
        self._started = threading.Event()    # the relay process exists (or could not be started)
        self._say = say or (lambda s: print(f"hil run: {s}", file=sys.stderr, flush=True))
        self._t = threading.Thread(target=self._main, args=(app_id, run_id, blueprint), name="hil-live", daemon=True)
        self._t.start()

    def put(self, call: tuple) -> None:
        """One recording call for the viewer. Held until the next ``flush`` call (the
        recording's: with each chunk of samples, and at the set-up's and the close's end),
        which sends what is held to the relay as one batch (module doc); a batch also goes
        when ``BATCH`` calls are held."""
        if self.lost is not None:
            return
        self._batch.append(call)
        if call[0] == "flush" or len(self._batch) >= BATCH:
            self._ship()

    def _ship(self) -> None:
        batch, self._batch = self._batch, []
        n = sum(c[0] != "flush" for c in batch)
        now = _now()
        with self._count:
            full = self._held + n > QUEUE
            if not full:
                self._held += n
        if full:
            self.dropped += n
        else:
            self.q.put((now, batch, n))
        relay, since = self._relay, self._waiting_since
        if self._idle and relay is not None and relay.idle and since is not None and now - since > OVERDUE_S:
            relay.lift()                  # overdue: the relay's turn until it has caught up (module doc)

    def wait_ready(self, timeout_s: float = START_S) -> bool:
        """Before the run's loop: wait up to ``timeout_s`` for the relay to have imported
        rerun and opened its stream (True), so that its start (0.5 s of CPU here, most of
        it rerun's import) is the set-up's and not the loop's: beside a 1.3 s lock-step
        loop on two cores it cost the loop ~1.1x (benchmarks/bench_live.py). False: not
        ready in time, or its viewer cannot be reached (the stream's end is said as
        always); the run goes on either way.

        An idle relay (the real-time writer's) is waited for up to ``IDLE_START_S``
        only, and left at SCHED_IDLE: while the bench waits for its writer, the CPU the
        set-up leaves is the relay's. Not waited for, it started beside the loop, took
        1.2-1.4 s of CPU to be ready there (0.4 s when it starts in the set-up: it ran
        beside two busy cores) and was lifted as overdue once in most runs; each round's
        live/bench misses in alternated ``bench_realtime.py`` runs (2 x 3 rounds of 6 s,
        both modes, 2026-12-25) had a median of 1.64 without the wait, 1.32 with it.
        (Tried before: the relay lifted to SCHED_OTHER for the wait and rested after it;
        under ``tests/test_live.py`` at ``-n 2`` the node's 100 ms watchdog tripped in 3
        real-time runs of 5 passes; this wait changes no policy.)"""
        if self._idle:
            timeout_s = min(timeout_s, IDLE_START_S)
        deadline = _now() + timeout_s
        if not self._started.wait(timeout_s) or self._relay is None:
            return False
        return self._relay.wait_ready(max(deadline - _now(), 0.0))

    def _lose(self, why: str) -> None:
        self.lost = why
        if self._said:
            return
        self._said = True
        self._say(f"live view: the stream to {self.url} ended ({why}); the run and its records go on")

    def _main(self, app_id: str, run_id: str, blueprint) -> None:
        relay = None
        try:
            try:
                relay = self._relay = Relay(self.url, app_id=app_id, recording_id=run_id, blueprint=blueprint,
                                            wait_s=self._wait_s, idle=self._idle)
            finally:
                self._started.set()
            if self._closing:      # close() came while the relay started: it may not have seen it
                relay.lift(final=True)
            while True:
                item = self.q.get()
                if item is None:
                    break
                self._waiting_since, calls, n = item
                relay.send_many(calls)
                with self._count:
                    self._held -= n
                self.sent += n
                if self.q.empty():
                    self._waiting_since = None
                    if self._idle and not relay.idle and not relay.final:
                        relay.rest()       # caught up: back to CPU time nobody else wants
        except Exception as e:       # the relay gone (its viewer lost, or a call it could not take)
            self.lost = f"{type(e).__name__}: {e}"
        finally:
            self._drain()
            if relay is not None:
                relay.lift(final=True)
                last = relay.end(self._wait_s if self.lost is None else 1.0)
                if last.startswith("lost "):
                    self.lost = last[5:]
                elif last.startswith("done "):
                    self.sent = int(last.split()[1])
                elif self.lost is None:
                    self.lost = f"still sending after {self._wait_s:.0f} s at the end of the run"
            if self.lost is not None:
                self._lose(self.lost)

    def _drain(self) -> None:
        if self.lost is None:
            return
        while True:              # let close() find the end marker
            try:
                if self.q.get_nowait() is None:
                    break
            except queue.Empty:
                break

    def close(self, wait_s: float | None = None) -> dict:
        """End the stream (what is queued is sent first, for up to ``wait_s``, default the
        constructor's); returns what happened: sent, dropped, lost (None: the viewer got
        everything queued)."""
        wait_s = self._wait_s = self._wait_s if wait_s is None else wait_s
        t0 = time.monotonic()
        self._closing = True
        if self._relay is not None:
            self._relay.lift(final=True)     # the run is over: what the relay holds goes now
        if self._batch and self.lost is None:
            self._ship()                  # what came after the last flush
        self.q.put(None)
        self._t.join(max(wait_s - (time.monotonic() - t0), 0.0) + START_S + 2.0)
        if self._t.is_alive():
            if self.lost is None:
                self._lose(f"still sending after {wait_s:.0f} s at the end of the run")
            relay = self._relay
            if relay is not None:          # the run ends with its relay, whatever it was doing
                relay.proc.kill()
                relay.proc.wait()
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
