"""A BLF (Vector binary logging format) writer for the run's bus log, built for the
lock-step hot path.

Why not ``can.BLFWriter``: it spends about 3 µs of Python per frame (channel parsing,
a DLC lookup, three ``struct`` packs and a list of pieces per object); two frames a
period made the bus log 15-30 % of the MPC loop. Here each frame is one precompiled
``struct`` pack into the current container (about 0.5 µs). The file is the same
format python-can writes and reads: the tests read it back with ``can.LogReader``
and decode it with the DBC, and compare it message by message with ``can.BLFWriter``
on the same frames.

Format facts used (Vector BLF, as python-can reads it): a 144-byte file header
("LOGG", sizes, object count, start/stop time as SYSTEMTIME), then LOG_CONTAINER
objects (type 10) holding zlib-deflated runs of objects; each object is "LOBJ" with a
V1 header (timestamp in ns from the file's start, flag TIME_ONE_NANS). Frames are
CAN_MESSAGE (type 1), CAN_FD_MESSAGE (type 100) and CAN_ERROR_EXT (type 73).
Containers hold at most 128 KiB uncompressed and an object may continue in the next
container. The header is rewritten with the sizes and counts on ``stop()``; a killed
run leaves every container written readable (the header then still says 0 objects,
which the reader does not need). A flight recorder (issue 25): what has come in is
written as a container, full or not, at least every ``FLUSH_EVERY_S`` of wall time, so
a run killed at any moment loses at most about its last second of frames (a lock-step
run fills a container in about 0.1 s, a real-time one in about 0.2 s; a slow or quiet
bus would otherwise keep up to 128 KiB, seconds of frames, in memory).

Full containers are deflated and written by one background thread, in order: zlib
releases the GIL, so compression runs on the other core while the loop goes on. An
error there (disk full) is raised by the next call or by ``stop()``.
"""
from __future__ import annotations

import datetime
import os
import struct
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

try:
    if os.environ.get("PIEZO_HIL_PURE_PYTHON"):
        raise ImportError("PIEZO_HIL_PURE_PYTHON is set")
    from hil.records import _blfenc
except ImportError:     # an install without a compiler: the same bytes from the Python loop
    _blfenc = None

FILE_HEADER = struct.Struct("<4sLBBBBBBBBQQLL8H8H")
FILE_HEADER_SIZE = 144
APPLICATION_ID = 5
OBJ_BASE = struct.Struct("<4sHHLL")            # signature, header size, header version, object size, type
OBJ_V1 = struct.Struct("<LHHQ")                 # flags, client index, object version, timestamp
CONTAINER = struct.Struct("<H6xL4x")            # compression method, uncompressed size
HEAD = OBJ_BASE.size + OBJ_V1.size              # 32
# one struct per frame object: base header + V1 header + body
FD_OBJ = struct.Struct("<4sHHLL" "LHHQ" "HBBLLBBB5x64s")   # body: channel, flags, dlc, id, frame length,
CAN_OBJ = struct.Struct("<4sHHLL" "LHHQ" "HBBL8s")         # bit count, FD flags, valid bytes, data
ERR_OBJ = struct.Struct("<4sHHLL" "LHHQ" "HHLBBBxLLH2x8s")
CAN_MESSAGE, LOG_CONTAINER, CAN_ERROR_EXT, CAN_FD_MESSAGE = 1, 10, 73, 100
TIME_ONE_NANS = 2
ZLIB_DEFLATE, NO_COMPRESSION = 2, 0
EXT_ID = 0x80000000
REMOTE, DIR = 0x80, 0x1
EDL, BRS, ESI = 0x1, 0x2, 0x4
MAX_CONTAINER = 128 * 1024
FLUSH_EVERY_S = 1.0     # wall seconds between containers, at the most
# CAN FD data length -> DLC code
_FD_DLC = [n if n <= 8 else next(i for i, L in enumerate((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
                                  if L >= n) for n in range(65)]


SHAPES = 2 * 65 * 8     # frame counts by direction, data bytes (0-64), FD, BRS, extended id


def shape_index(msg) -> int:
    """The counter of ``msg``'s direction and protocol.frame_shape in the bus log's table
    (the same formula as _blfenc.c). A frame's data beyond 64 bytes, more than any CAN FD
    frame carries, is neither logged nor counted (decision: python-can lets a Message hold
    more, no bus delivers it)."""
    return ((((65 if msg.is_rx else 0) + min(len(msg.data), 64)) * 2 + bool(msg.is_fd)) * 4
            + 2 * bool(msg.bitrate_switch) + bool(msg.is_extended_id))


#: a time before this (1990-01-01) is not a Unix time but a run's clock from 0
UNIX_TIME_FROM = 631152000.0


def _systemtime(ts: float | None) -> tuple:
    if ts is None or ts < UNIX_TIME_FROM:   # not a Unix time: unknown
        return (0,) * 8
    t = datetime.datetime.fromtimestamp(round(ts, 3), tz=datetime.timezone.utc)
    return t.year, t.month, t.isoweekday() % 7, t.day, t.hour, t.minute, t.second, t.microsecond // 1000


class FastBLFWriter:
    """``on_message_received(msg)`` / ``stop()``, like python-can's writers; logs every
    frame on ``channel`` (the run's log holds one bus)."""

    def __init__(self, path: str | Path, *, channel: int = 1, compression_level: int = 1,
                 started: float | None = None):
        """``started``: the wall-clock time (time.time()) that frames stamped on a run's
        clock from 0 count from; the header's start and stop dates are then that plus the
        first and the last frame's time (hil.records.buslog.BusLog)."""
        self.started = started or 0.0
        self.file = open(path, "wb")
        self.channel = channel
        self.level = compression_level
        self.object_count = 0
        self.uncompressed_size = FILE_HEADER_SIZE
        self.start: float | None = None
        self.last: float | None = None
        self._parts: list[bytes] = []
        self._size = 0
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="blf-writer")
        self._pool.submit(int)   # start the writer thread now, not in the middle of a run's loop
        self._pending: list = []
        self._container_at = time.monotonic()
        self._write_header(FILE_HEADER_SIZE)
        self.file.flush()   # a run killed before its first container still leaves a BLF file

    def on_message_received(self, msg) -> None:
        self.write((msg,))

    def write(self, msgs, counts=None) -> None:
        """Log frames in order (the bench hands over a recording chunk's worth at once:
        one tight loop over the batch costs about half of a call per frame made while
        the control loop runs, whose own work keeps the caches busy in between).
        ``counts``: the bus log's table of frames by direction and shape (``shape_index``),
        counted here in the same pass. The objects are built in C (_blfenc.c, 0.2 µs a
        frame against 0.85 µs for this loop and 0.4 µs for the counting) where it is
        built; the Python loop gives the same bytes (tested)."""
        if not msgs:
            return
        start = self.start
        if start is None:   # the file's time origin, kept to the ms (SYSTEMTIME's resolution)
            start = self.start = int(msgs[0].timestamp * 1000) / 1000
        if _blfenc is not None and not self.pure_python:
            blob = _blfenc.encode(msgs, start, self.channel, counts)
            self._parts.append(blob)
            self._size += len(blob)
        else:
            self._size += self._python_objects(msgs, start, counts)
        self.last = msgs[-1].timestamp
        self.object_count += len(msgs)
        if self._size >= MAX_CONTAINER:
            self._flush()
        else:
            self.sync()

    pure_python = False   # True: the Python loop even where _blfenc is built (the tests compare the two)

    def _python_objects(self, msgs, start: float, counts) -> int:
        """The BLF objects of ``msgs`` appended to the current container; their size."""
        append = self._parts.append
        chan = self.channel
        fd_pack, can_pack, err_pack = FD_OBJ.pack, CAN_OBJ.pack, ERR_OBJ.pack
        fd_dlc = _FD_DLC
        size = 0
        for msg in msgs:
            tns = int((msg.timestamp - start) * 1e9)
            if tns < 0:
                tns = 0
            arb = msg.arbitration_id | EXT_ID if msg.is_extended_id else msg.arbitration_id
            flags = REMOTE if msg.is_remote_frame else 0
            if not msg.is_rx:
                flags |= DIR
            data = bytes(msg.data[:64])
            if msg.is_error_frame:
                obj = err_pack(b"LOBJ", HEAD, 1, ERR_OBJ.size, CAN_ERROR_EXT, TIME_ONE_NANS, 0, 0, tns,
                               chan, 0, 0, 0, 0, fd_dlc[min(msg.dlc, 64)], 0, arb, 0, data)
            elif msg.is_fd:
                fd = EDL | (BRS if msg.bitrate_switch else 0) | (ESI if msg.error_state_indicator else 0)
                obj = fd_pack(b"LOBJ", HEAD, 1, FD_OBJ.size, CAN_FD_MESSAGE, TIME_ONE_NANS, 0, 0, tns,
                              chan, flags, fd_dlc[min(msg.dlc, 64)], arb, 0, 0, fd, len(data), data)
            else:
                obj = can_pack(b"LOBJ", HEAD, 1, CAN_OBJ.size, CAN_MESSAGE, TIME_ONE_NANS, 0, 0, tns,
                               chan, flags, msg.dlc, arb, data)
            append(obj)
            size += len(obj)
            if counts is not None:
                counts[shape_index(msg)] += 1
        return size

    def sync(self) -> None:
        """Write what has come in as a container if the last was written ``FLUSH_EVERY_S``
        ago or more (BusLog calls it at every flush, frames or none)."""
        if self._size and time.monotonic() - self._container_at >= FLUSH_EVERY_S:
            self._flush(partial=True)

    def _flush(self, partial: bool = False) -> None:
        """Hand full containers (and, when closing or ``partial``, the rest) to the writer thread."""
        if not self._size:
            return
        self._container_at = time.monotonic()
        buf = b"".join(self._parts)
        while buf:
            raw, buf = buf[:MAX_CONTAINER], buf[MAX_CONTAINER:]
            if len(raw) < MAX_CONTAINER and not (self._closing or partial):
                buf = raw   # keep a partial container for later
                break
            self._check()
            self._pending.append(self._pool.submit(self._write_container, raw))
        self._parts = [buf] if buf else []
        self._size = len(buf)

    def _check(self) -> None:
        """Raise what the writer thread raised; forget finished writes."""
        while self._pending and self._pending[0].done():
            self._pending.pop(0).result()

    def _write_container(self, raw: bytes) -> None:
        payload = zlib.compress(raw, self.level) if self.level else raw
        method = ZLIB_DEFLATE if self.level else NO_COMPRESSION
        size = OBJ_BASE.size + CONTAINER.size + len(payload)
        self.file.write(OBJ_BASE.pack(b"LOBJ", OBJ_BASE.size, 1, size, LOG_CONTAINER)
                        + CONTAINER.pack(method, len(raw)) + payload + b"\x00" * (size % 4))
        self.file.flush()
        self.uncompressed_size += OBJ_BASE.size + CONTAINER.size + len(raw)

    _closing = False

    def _write_header(self, file_size: int) -> None:
        self.file.write(FILE_HEADER.pack(b"LOGG", FILE_HEADER_SIZE, APPLICATION_ID, 0, 0, 0, 2, 6, 8, 1, file_size,
                                         self.uncompressed_size, self.object_count, 0,
                                         *_systemtime(self._dated(self.start)), *_systemtime(self._dated(self.last))))
        self.file.write(b"\x00" * (FILE_HEADER_SIZE - FILE_HEADER.size))

    def _dated(self, ts: float | None) -> float | None:
        return ts + self.started if ts is not None and ts < UNIX_TIME_FROM else ts

    def stop(self) -> None:
        if self.file.closed:
            return
        self._closing = True
        try:
            try:
                self._flush()
            finally:             # a write that failed (a full disk) must not leave the thread behind
                self._pool.shutdown(wait=True)
            for f in self._pending:
                f.result()
            size = self.file.tell()
            self.file.seek(0)
            self._write_header(size)
        finally:
            self.file.close()
