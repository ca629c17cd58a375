"""Shared memory between the bench and the records writer process: the files both map
(``Shared``) and the two rings in them, one producer (the bench) and one consumer (the
writer) each, neither of which ever waits: ``FrameRing`` for every frame (a full ring
loses the frame, counted), ``ItemRing`` for pickled batches of events (a batch that does
not fit stays with the bench for the next try; issue 22)."""
from __future__ import annotations

import mmap
import os
import struct
import tempfile
import uuid

import numpy as np

from firmware_model.protocol import Frame

ITEM_BATCH = 256            # items per pickled batch (a batch must fit the ring many times over)

# a frame in the ring: timestamp, id, flags, dlc, data length, data
_REC = struct.Struct("<dIBBBx64s")
_EXT, _RTR, _ERR, _FD, _BRS, _ESI, _RX = 1, 2, 4, 8, 16, 32, 64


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
