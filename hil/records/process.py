"""Writing a run's records: run.rrd and the bus log, from the trace (hil.run.period.Trace),
the frames and the events.

``RecordWriter`` does the writing. On the lock-step clock the loop calls it between
periods (every 2 s of samples), which costs the loop nothing it waits for. On the
real-time clock nothing of it runs on the control path: ``RecordProcess`` keeps the trace
in shared memory, puts every frame in a shared ring (one ``struct.pack_into``), the events
in a second one, and a writer process reads them and runs ``RecordWriter`` (issue 12:
writing run.rrd and the bus log must never delay an answer to a sample). The writer dies
with the bench (it is told by its pipe closing, and by SIGTERM from the kernel on Linux),
and still closes its files first, so a killed run leaves readable records up to its last
half second.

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

import mmap
import os
import signal
import struct
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from firmware_model.protocol import Frame
from firmware_model.rt import PARENT_ENV

from hil.run.period import Trace
from hil.records.recording import BusLog, RerunRecorder

CHUNK = {"realtime": 2500, "lockstep": 5000}   # samples per recording chunk (see RerunRecorder)
WRITER_POLL_S = 0.05
RING_FRAMES = 1 << 16
ITEM_RING_BYTES = 1 << 20   # pickled event batches: about 10,000 events of 100 bytes
ITEM_BATCH = 256            # items per pickled batch (a batch must fit the ring many times over)

# a frame in the ring: timestamp, id, flags, dlc, data length, data
_REC = struct.Struct("<dIBBBx64s")
_EXT, _RTR, _ERR, _FD, _BRS, _ESI, _RX = 1, 2, 4, 8, 16, 32, 64


class RecordWriter:
    """Writes the trace, the frames and the events of one run (see module doc)."""

    def __init__(self, out: Path, trace: Trace, *, run_id: str, name: str, closed: bool, observer: bool,
                 reference: np.ndarray | None, ranges: dict, log_format: str, strict: bool, clock: str,
                 thresholds=(-0.5, -0.6), blf: str = "fast", zoom: tuple | None = None):
        self.out = Path(out)
        self.trace = trace
        self.closed, self.observer, self.clock = closed, observer, clock
        self.reference = reference
        self.rec = RerunRecorder(self.out / "run.rrd", run_id=run_id, name=name, closed_loop=closed,
                                 observer=observer, strict=strict, ranges=ranges, timing=clock == "realtime",
                                 thresholds=thresholds, zoom=zoom)
        self.buslog = BusLog(self.out / f"bus.{log_format}", blf=blf)
        self.flushed = 0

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


class FrameRing:
    """Frames in shared memory: the bench puts, the writer process takes (single producer,
    single consumer; the counts are int64 words: put count at 0, taken count at 1)."""

    def __init__(self, shm: "Shared", capacity: int):
        self.shm, self.capacity = shm, capacity
        self.head = np.ndarray((2,), dtype=np.int64, buffer=shm.buf[:16])
        self.buf = shm.buf[16:16 + capacity * _REC.size]
        self._pack = _REC.pack_into
        self.lost = 0

    @staticmethod
    def size(capacity: int) -> int:
        return 16 + capacity * _REC.size

    def put(self, msg) -> None:
        i = int(self.head[0])
        if i - int(self.head[1]) >= self.capacity:
            self.lost += 1            # the writer fell a whole ring behind: the log loses this frame
            return
        flags = ((_EXT if msg.is_extended_id else 0) | (_RTR if msg.is_remote_frame else 0)
                 | (_ERR if msg.is_error_frame else 0) | (_FD if msg.is_fd else 0)
                 | (_BRS if msg.bitrate_switch else 0) | (_ESI if msg.error_state_indicator else 0)
                 | (_RX if msg.is_rx else 0))
        data = bytes(msg.data)
        self._pack(self.buf, (i % self.capacity) * _REC.size, msg.timestamp, msg.arbitration_id, flags,
                   msg.dlc, len(data), data)
        self.head[0] = i + 1

    def take(self) -> list:
        i, w = int(self.head[1]), int(self.head[0])
        out = []
        for j in range(i, w):
            ts, arb, flags, dlc, n, data = _REC.unpack_from(self.buf, (j % self.capacity) * _REC.size)
            f = object.__new__(Frame)
            f.timestamp, f.arbitration_id, f.dlc, f.channel = ts, arb, dlc, None
            f.is_extended_id, f.is_remote_frame = bool(flags & _EXT), bool(flags & _RTR)
            f.is_error_frame, f.is_fd = bool(flags & _ERR), bool(flags & _FD)
            f.bitrate_switch, f.error_state_indicator = bool(flags & _BRS), bool(flags & _ESI)
            f.is_rx = bool(flags & _RX)
            f.data = bytearray(data[:n])
            out.append(f)
        self.head[1] = w
        return out


class ItemRing:
    """Pickled batches of items (events, temperatures, markers) in shared memory, one
    producer (the bench) and one consumer (the writer). A batch is a 4-byte length and its
    bytes, written at the put count modulo the capacity (wrapping around its end); the put
    and taken counts are int64 words at 0 and 8, counted in bytes, each written by one side
    only and only after the bytes it covers (x86 keeps stores in order). ``put`` refuses a
    batch that does not fit the free space (the caller keeps it and tries again later);
    nothing waits."""

    def __init__(self, shm: "Shared", capacity: int):
        self.capacity = capacity
        self.head = np.ndarray((2,), dtype=np.int64, buffer=shm.buf[:16])
        self.buf = shm.buf[16:16 + capacity]

    @staticmethod
    def size(capacity: int) -> int:
        return 16 + capacity

    def _write(self, at: int, data: bytes) -> None:
        i = at % self.capacity
        n = min(len(data), self.capacity - i)
        self.buf[i:i + n] = data[:n]
        if n < len(data):
            self.buf[:len(data) - n] = data[n:]

    def _read(self, at: int, n: int) -> bytes:
        i = at % self.capacity
        m = min(n, self.capacity - i)
        out = bytes(self.buf[i:i + m])
        return out + bytes(self.buf[:n - m]) if m < n else out

    def put(self, payload: bytes) -> bool:
        w, r = int(self.head[0]), int(self.head[1])
        need = 4 + len(payload)
        if need > self.capacity - (w - r):
            return False
        self._write(w, struct.pack("<I", len(payload)))
        self._write(w + 4, payload)
        self.head[0] = w + need
        return True

    def take(self) -> list[bytes]:
        r, w = int(self.head[1]), int(self.head[0])
        out = []
        while r < w:
            (n,) = struct.unpack("<I", self._read(r, 4))
            out.append(self._read(r + 4, n))
            r += 4 + n
        self.head[1] = r
        return out


def pickled_batches(items: list, limit: int) -> list[bytes]:
    """``items`` pickled in batches of at most ITEM_BATCH items and ``limit`` bytes each
    (a batch over the limit is split; a single item over it is its own batch)."""
    import pickle
    out, i = [], 0
    while i < len(items):
        j = min(i + ITEM_BATCH, len(items))
        data = pickle.dumps(items[i:j], protocol=pickle.HIGHEST_PROTOCOL)
        while len(data) > limit and j - i > 1:
            j = i + (j - i) // 2
            data = pickle.dumps(items[i:j], protocol=pickle.HIGHEST_PROTOCOL)
        out.append(data)
        i = j
    return out


class Shared:
    """A memory-mapped file both processes map (``buf``): in /dev/shm where there is one,
    else in the temporary folder (POSIX shared memory needs /dev/shm, which e.g. a minimal
    VM's root file system lacks)."""

    def __init__(self, size: int, name: str | None = None):
        if name is None:
            base = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else \
                tempfile.gettempdir()
            name = os.path.join(base, f"hil-{os.getpid()}-{uuid.uuid4().hex[:12]}")
            with open(name, "wb") as f:
                f.truncate(max(size, 8))
            self.owner = True
        else:
            self.owner = False
        self.name = name
        self._f = open(name, "r+b")
        self._mm = mmap.mmap(self._f.fileno(), 0)
        self.buf = memoryview(self._mm)

    def close(self) -> None:
        try:
            self.buf.release()
            self._mm.close()
        except (BufferError, ValueError):
            pass        # arrays still map it: the mapping goes with them
        self._f.close()

    def unlink(self) -> None:
        try:
            os.unlink(self.name)
        except FileNotFoundError:
            pass

    def release(self, nbytes: int) -> None:
        """Drop this process's mapping of the first ``nbytes`` (whole pages): the data stays
        in the shared file and is read back from it if touched again. The writer does this
        for the samples it has written, so its resident memory does not grow with the run as
        it reads the trace (by 340 kB/s: 250 -> 450 MB over a 10 min run, issue 22's soak)."""
        n = (nbytes // mmap.PAGESIZE) * mmap.PAGESIZE
        if n > 0 and hasattr(self._mm, "madvise"):
            try:
                self._mm.madvise(mmap.MADV_DONTNEED, 0, min(n, len(self._mm)))
            except (OSError, ValueError):
                pass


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
                                     stdin=subprocess.DEVNULL, env={**os.environ, PARENT_ENV: str(os.getpid())})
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

    def apply(self, items) -> None:
        self._items.extend(items)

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
        self.ok = hasattr(os, "SCHED_IDLE") and self._can_return() and self._set(True)

    @staticmethod
    def _can_return() -> bool:
        """Leaving SCHED_IDLE for SCHED_OTHER at its nice value needs root or an RLIMIT_NICE
        that allows that nice value; without it the writer never goes idle (it could not
        come back to catch up)."""
        if os.geteuid() == 0:
            return True
        try:
            import resource
            return resource.getrlimit(resource.RLIMIT_NICE)[0] >= 20 - os.getpriority(os.PRIO_PROCESS, 0)
        except (ImportError, OSError, AttributeError):
            return False

    def _set(self, idle: bool) -> bool:
        """Every thread of the writer (rerun writes from threads of its own, started before
        this; a policy set with pid 0 is the calling thread's only)."""
        policy = os.SCHED_IDLE if idle else os.SCHED_OTHER
        try:
            tids = [int(t) for t in os.listdir("/proc/self/task")]
        except OSError:
            tids = [0]
        try:
            os.sched_setscheduler(0, policy, os.sched_param(0))
        except OSError:
            return False
        for tid in tids:
            try:
                os.sched_setscheduler(tid, policy, os.sched_param(0))
            except OSError:
                pass          # a thread that has just ended
        self.idle = idle
        return True

    def release(self) -> None:
        if self.ok and self.idle:
            self._set(False)

    def update(self) -> None:
        if not self.ok:
            return
        backlog = int(self.ring.head[0]) - int(self.ring.head[1])
        if self.idle and backlog > self.ring.capacity // 2:
            self._set(False)
        elif not self.idle and backlog < self.ring.capacity // 8:
            self._set(True)


def _affinity(cpus) -> None:
    try:
        os.sched_setaffinity(0, cpus)
    except OSError:
        pass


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
        writer = RecordWriter(Path(out), trace, **kw)
        # Started on any CPU: the bench waits for "ready", so its CPU is free (pinned to the
        # node's, whose SCHED_FIFO polling leaves a quarter of it, the writer took 6.4 s to
        # start and 4 s to close a 0.4 s run, against about 1 s). During the run, SCHED_IDLE
        # keeps it off the bench's time; where it cannot be had, it goes beside the node.
        policy = _Backlog(ring)
        everywhere = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        if setup.get("cpu") is not None and not policy.ok and everywhere is not None:
            _affinity([setup["cpu"]])
        conn.send("ready")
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
            policy.update()
            take_items()
            writer.frames(ring.take())
            k = int(trace.progress[0])
            now = time.monotonic()
            if k - writer.flushed >= chunk or (k > writer.flushed and now - last_flush > 1.0):
                writer.samples(k)
                last_flush = now
                for name, m in mem.items():     # written: not needed here any more (Shared.release)
                    if name != "progress":
                        m.release(writer.flushed * Trace.bytes_per_sample(name))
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
