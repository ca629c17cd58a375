"""The real-time clock's records: written by a process of their own, never on the control
path (issue 12: writing run.rrd and the bus log must never delay an answer to a sample).

``RecordProcess`` keeps the trace in shared memory, puts every frame in a shared ring (one
``struct.pack_into``), the events in a second one (hil.records.rings), and a writer
process (``python -m hil.records.process``) reads them and runs the same ``RecordWriter``
as the lock-step clock. The writer dies with the bench (it is told by its pipe closing,
and by SIGTERM from the kernel on Linux), and still closes its files first, so a killed
run leaves readable records up to its last second.

Nothing the bench does during the run waits for the writer (issue 22). The events went
over the writer's socket, and a writer that did not read for a while (it runs on the CPU
time the bench and the node leave) let that socket fill: the bench's next send blocked
for 0.2-10 s, the node's 100 ms watchdog tripped, and every real-time run longer than
about 25 s failed on a loaded machine (seen with py-spy: the bench in
``Connection._send``). Both rings are in shared memory and never block: a frame that
finds the frame ring full is lost from the log and counted (``records.bus_log_frames_lost``),
a batch of events that finds the item ring full waits in the bench for the next try. The
socket carries only the set-up, "ready", the close and the writer's answer.
"""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from firmware_model.rt import PARENT_ENV

from hil.records.rings import ITEM_BATCH, FrameRing, ItemRing, Shared, pickled_batches  # noqa: F401
from hil.records.trace import Trace
from hil.records.writer import CHUNK, RecordWriter

WRITER_POLL_S = 0.05
RING_FRAMES = 1 << 16
ITEM_RING_BYTES = 1 << 20   # pickled event batches: about 10,000 events of 100 bytes


def _trace_memory(n: int, create: bool, names: dict | None = None) -> dict:
    sizes = Trace.nbytes(n)
    if create:
        return {k: Shared(v) for k, v in sizes.items()}
    return {k: Shared(0, names[k]) for k in sizes}


class RecordProcess:
    """The real-time run's records, written by a process of their own (module doc). The
    bench fills ``trace``, calls ``log(frame)`` per frame, ``apply(items)`` for events,
    ``samples(k)`` now and then (only publishes k) and ``close()`` at the end.

    The writer is started as ``python -m hil.records.process`` (not with multiprocessing, whose
    spawn re-imports the caller's main module: a user's script without a main guard would
    run again in the child); bench and writer talk over a socket pair, pickled messages."""

    def __init__(self, out: Path, n: int, ts: float, writer_kw: dict, cpu: int | None = None):
        import socket
        import subprocess
        import sys
        from multiprocessing.connection import Connection
        self._mem = _trace_memory(n, True)
        self.trace = Trace.on_buffers(n, ts, {k: m.buf for k, m in self._mem.items()})
        self.trace.clear()
        self._ring_mem = Shared(FrameRing.size(RING_FRAMES))
        self.ring = FrameRing(self._ring_mem, RING_FRAMES)
        self.ring.head[:] = 0
        self.log = self.ring.put
        self._items_mem = Shared(ItemRing.size(ITEM_RING_BYTES))
        self.items = ItemRing(self._items_mem, ITEM_RING_BYTES)
        self.items.head[:] = 0
        self._items: list = []          # items since the last samples()
        self._batches: list = []        # pickled batches the item ring had no room for (the writer is behind)
        mine, theirs = socket.socketpair()
        self._conn = Connection(mine.detach())
        fd = theirs.fileno()
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.records.process", str(fd)], pass_fds=(fd,),
                                     stdin=subprocess.DEVNULL, env=writer_env(os.environ))
        theirs.close()
        self._conn.send({"out": str(out), "n": n, "ts": ts, "names": {k: m.name for k, m in self._mem.items()},
                         "ring": self._ring_mem.name, "items": self._items_mem.name, "kw": writer_kw, "cpu": cpu})
        self._started = False

    def _wait(self, timeout: float, what: str) -> None:
        """Wait for the writer's answer while it lives: a slow machine (importing rerun takes
        a minute in an emulated VM) waits, a dead writer is reported at once."""
        import time
        end = time.monotonic() + timeout
        while not self._conn.poll(0.25):
            code = self.proc.poll()
            if code is not None and not self._conn.poll(0):
                raise RuntimeError(f"the records writer process exited (code {code}) before it {what}")
            if time.monotonic() > end:
                raise RuntimeError(f"the records writer process has not {what} after {timeout:g} s")

    def wait_ready(self, timeout: float = 600.0) -> None:
        if self._started:
            return
        self._wait(timeout, "started")
        try:
            msg = self._conn.recv()
        except EOFError:
            raise RuntimeError(f"the records writer process exited at start (code {self.proc.poll()})") from None
        if msg != "ready":
            raise RuntimeError(f"the records writer process failed to start: {msg}")
        self._started = True

    def start(self) -> None:
        self.wait_ready()

    @property
    def frames_lost(self) -> int:
        """Frames the bus log lost: the writer fell a whole ring behind (never waited for)."""
        return self.ring.lost

    def apply(self, items) -> None:
        self._items.extend(items)

    def between(self, k: int) -> None:
        """Between periods: publish how far the trace is filled and hand over the events."""
        self.samples(k)

    def samples(self, k: int) -> None:
        """Publish that the trace holds samples [0, k) and hand the batched events to the
        item ring, as many as it has room for (never waits: see the module doc)."""
        self.trace.progress[0] = k
        if self._items:
            self._batches += pickled_batches(self._items, ITEM_RING_BYTES // 8)
            self._items = []
        while self._batches and self.items.put(self._batches[0]):
            self._batches.pop(0)

    def close(self, k: int) -> dict:
        """Tell the writer to write up to sample k and close; returns its frame counts
        ({"tx", "rx", "shapes"}, as BusLog counts them)."""
        try:
            self.trace.progress[0] = k
            import pickle
            left = [it for b in self._batches for it in pickle.loads(b)] + self._items
            self._conn.send(("close", left, k))
            self._batches, self._items = [], []
            while True:      # (a run that failed before wait_ready finds "ready" first)
                self._wait(600.0, "closed its files")
                try:
                    ans = self._conn.recv()
                except EOFError:
                    raise RuntimeError(f"the records writer process died (code {self.proc.poll()})") from None
                if ans != "ready":
                    break
            if not (isinstance(ans, tuple) and ans[0] == "closed"):
                raise RuntimeError(f"the records writer process failed: {ans}")
            return ans[1]
        finally:
            try:
                self.proc.wait(10)
            except Exception:
                self.proc.kill()
            self._conn.close()
            self.trace.detach()            # the run reads the trace after this: private copies
            self.ring.head = self.ring.buf = None
            self.items.head = self.items.buf = None
            for m in (*self._mem.values(), self._ring_mem, self._items_mem):
                m.close()
                m.unlink()


def writer_env(environ) -> dict:
    """The writer process's environment: the bench's, with the bench's pid (PARENT_ENV) and
    rerun's allocator (mimalloc) told to give freed memory back at once
    (``MIMALLOC_PURGE_DELAY=0``, unless the user set it). With mimalloc's default delay the
    writer of a real-time run grew 6.9 MB from 1 min to 4 min, and 20.5 MB (12.9 %) from
    1 min to the end of a 10-minute soak; with no delay 2.7 MB over the same 4-minute run
    (issue 22: growth under 10 %), and 8.6 MB (5.9 %) over a 10-minute soak. Why pages freed
    a second apart were not given back under the default delay (mimalloc purges lazily, from
    later calls into it) was not measured; what the setting changes was."""
    env = {**environ, PARENT_ENV: str(os.getpid())}
    env.setdefault("MIMALLOC_PURGE_DELAY", "0")
    return env


def can_leave_idle() -> bool:
    """Whether this process may put itself (or a child) at SCHED_IDLE and take it back to
    SCHED_OTHER at its nice value: that needs root or an RLIMIT_NICE that allows that nice
    value; without it the writer never goes idle (it could not come back to catch up), nor
    does the live view's relay (hil.records.live)."""
    if not hasattr(os, "SCHED_IDLE"):
        return False
    if os.geteuid() == 0:
        return True
    try:
        import resource
        return resource.getrlimit(resource.RLIMIT_NICE)[0] >= 20 - os.getpriority(os.PRIO_PROCESS, 0)
    except (ImportError, OSError, AttributeError):
        return False


def schedule_threads(pid, policy: int) -> None:
    """``policy`` for every thread of process ``pid`` ("self": this one). A policy is a
    thread's own (one set with pid 0 is the calling thread's only); threads started later
    inherit their creator's."""
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        tids = [0 if pid == "self" else pid]
    for tid in tids:
        try:
            os.sched_setscheduler(tid, policy, os.sched_param(0))
        except OSError:
            pass          # a thread that has just ended


class _Backlog:
    """The writer's scheduling: SCHED_IDLE (Linux) while the frame ring is less than half
    full, so it runs only on CPU time the bench and the node leave; normal (nice +10) from
    half full until it has caught up to an eighth, so the ring does not overflow on a
    machine with no time to spare (an emulated VM). With the writer on SCHED_IDLE the
    bench missed 1.77x the bare loop under SCHED_OTHER (median of 5 alternated pairs of
    10 s runs), against 2.71x at nice +10 alone; 210 against 332 misses per 10^4."""

    def __init__(self, ring: FrameRing):
        self.ring = ring
        self.idle = False
        self.ok = can_leave_idle() and self._set(True)

    def _set(self, idle: bool) -> bool:
        """Every thread of the writer (rerun writes from threads of its own, started before
        this; a policy set with pid 0 is the calling thread's only)."""
        policy = os.SCHED_IDLE if idle else os.SCHED_OTHER
        try:
            os.sched_setscheduler(0, policy, os.sched_param(0))
        except OSError:
            return False
        schedule_threads("self", policy)
        self.idle = idle
        return True

    def release(self) -> None:
        if self.ok and self.idle:
            self._set(False)

    def update(self, overdue: bool = False) -> None:
        """``overdue``: a chunk has waited more than a second (issue 25: the records on disk
        must trail the run by about a second at most, and a writer that a busy machine left
        no idle time wrote nothing until the run ended): normal scheduling until written."""
        if not self.ok:
            return
        backlog = int(self.ring.head[0]) - int(self.ring.head[1])
        if self.idle and (overdue or backlog > self.ring.capacity // 2):
            self._set(False)
        elif not self.idle and not overdue and backlog < self.ring.capacity // 8:
            self._set(True)


def _affinity(cpus) -> None:
    try:
        os.sched_setaffinity(0, cpus)
    except OSError:
        pass


#: a chunk waited this long (wall seconds): the writer leaves SCHED_IDLE to write it
OVERDUE_S = 0.8


def _follow(conn, writer, trace, ring, take_items, mem, policy, stop) -> tuple[int | None, bool]:
    """The writer's loop during the run: items, frames and every CHUNK samples (or each
    second) written, until the close message (final: the samples run) or the bench is gone
    (orphan)."""
    chunk = CHUNK["realtime"]
    final = None
    orphan = False
    last_flush = time.monotonic()
    while not stop["now"]:
        try:
            if conn.poll(WRITER_POLL_S):
                msg = conn.recv()        # the close (its items come after the ring's)
                take_items()
                writer.apply(msg[1])
                if msg[0] == "close":
                    final = msg[2]
                    break
        except (EOFError, OSError):
            orphan = True
            break      # the bench is gone: write what it published and close
        k = int(trace.progress[0])
        now = time.monotonic()
        policy.update(overdue=k > writer.flushed and now - last_flush > OVERDUE_S)
        take_items()
        writer.frames(ring.take())
        if k - writer.flushed >= chunk or (k > writer.flushed and now - last_flush > 1.0):
            writer.samples(k)
            last_flush = now
            for name, m in mem.items():     # written: not needed here any more (Shared.release)
                if name != "progress":
                    m.release(writer.flushed * Trace.bytes_per_sample(name))
    return final, orphan


def _writer_main(fd: int) -> None:
    """The writer process: records what the bench publishes until told to close (or until
    the bench is gone), then closes the files."""
    from multiprocessing.connection import Connection
    conn = Connection(fd)
    setup = conn.recv()
    out, n, ts, names, ring_name, items_name, kw = (setup[k] for k in ("out", "n", "ts", "names", "ring", "items",
                                                                       "kw"))
    import os
    from firmware_model.rt import die_with_parent
    die_with_parent()
    try:
        os.nice(10)   # the records wait; the bench's control process and the node must not
    except OSError:
        pass
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *a: stop.update(now=True))
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the bench's to handle
    mem = _trace_memory(n, False, names)
    ring_mem = Shared(0, ring_name)
    items_mem = Shared(0, items_name)
    writer = None
    try:
        import pickle
        trace = Trace.on_buffers(n, ts, {k: m.buf for k, m in mem.items()})
        ring = FrameRing(ring_mem, RING_FRAMES)
        items = ItemRing(items_mem, ITEM_RING_BYTES)

        def take_items():
            for b in items.take():
                writer.apply(pickle.loads(b))
        writer = RecordWriter(Path(out), trace, **kw, live_idle=True)   # the writer's relay idles (live.py)
        writer.ready()
        from hil.records.salvage import RunLock
        RunLock(Path(out))     # the run's lock, shared with the bench, for as long as this process lives
        # Started on any CPU: the bench waits for "ready", so its CPU is free (pinned to the
        # node's, whose SCHED_FIFO polling leaves a quarter of it, the writer took 6.4 s to
        # start and 4 s to close a 0.4 s run, against about 1 s). During the run, SCHED_IDLE
        # keeps it off the bench's time; where it cannot be had, it goes beside the node.
        policy = _Backlog(ring)
        everywhere = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        if setup.get("cpu") is not None and not policy.ok and everywhere is not None:
            _affinity([setup["cpu"]])
        conn.send("ready")
        final, orphan = _follow(conn, writer, trace, ring, take_items, mem, policy, stop)
        policy.release()       # the run is over: nothing to yield to, all CPUs to finish on
        if everywhere is not None:
            _affinity(everywhere)
        take_items()
        writer.frames(ring.take())
        writer.samples(int(trace.progress[0]) if final is None else final)
        log = writer.buslog
        counts = {"tx": log.tx_frames, "rx": log.rx_frames,
                  "shapes": dict(log.shapes[False] + log.shapes[True])}
        writer.close()
        writer = None
        if orphan or stop["now"]:   # nobody is left to remove the mapped files
            for m in (*mem.values(), ring_mem, items_mem):
                m.unlink()
        try:
            conn.send(("closed", counts))
        except OSError:
            pass
    except Exception as e:  # tell the bench; it records the failure
        try:
            conn.send(f"{type(e).__name__}: {e}")
        except OSError:
            pass
    finally:
        if writer is not None:
            try:
                writer.close()
            except Exception:
                pass
        # the mappings are not closed here: the trace's arrays still use them, and the
        # process ends now (the bench unlinks the files)


if __name__ == "__main__":
    import sys
    _writer_main(int(sys.argv[1]))
    # Every file is closed and the bench has its answer. The interpreter's own teardown
    # took 3 s here (measured: atexit reached 2 ms after the answer, the process gone 3.1 s
    # later), all of it time the bench waits in close(): skip it.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
