"""The bench's bus log: every frame it sends and receives, in a python-can log format (BLF,
the default, or ASC), with the frames counted by direction and shape for the bus load."""
from __future__ import annotations

from array import array
from collections import Counter
from pathlib import Path

import can

from hil.records.blf import SHAPES, UNIX_TIME_FROM, FastBLFWriter, shape_index

BLF_COMPRESSION = 1  # zlib level of the BLF containers (level 6, the default, cost 1 µs more a frame)


class BusLog:
    """The bench's bus traffic: every frame it sends and receives, in a python-can log
    format (.blf, the default, or .asc), and the frames counted by direction and shape
    for the bus load.

    Logging a frame is one list append (``append``, or calling the log); ``flush()``
    writes what was collected. The loop flushes every 256 periods, with every
    recording chunk and on any exit, so a killed run loses at most the last ~0.2 s:
    writing a batch in one tight loop cost far less than writing each frame in the
    middle of the control period (MPC loop: ~5 µs a period less, measured). The BLF
    writer puts what it holds on disk at least once a second (hil.records.blf); the ASC
    file is flushed at every flush. Logged frames must not change afterwards (the bench logs the frames it
    received and the ones it built to send, and neither is touched again).
    """

    def __init__(self, path: Path, blf: str = "fast", started: float | None = None):
        """``started``: the run's wall-clock start (time.time()), the date the log's header
        carries (its measurement start, which CANoe and python-can's tools show), while the
        frames' own times stay on the run's clock from 0 (decision, issue 24: the log's
        start was the epoch, 1970). A reader adds the header's start to every frame's time
        (python-can's BLFReader does); hil.records.readback.run_frames takes it off again."""
        self.path = Path(path)
        if self.path.suffix == ".blf":
            self.writer = (FastBLFWriter(self.path, compression_level=BLF_COMPRESSION, started=started)
                           if blf == "fast" else can.BLFWriter(str(self.path), compression_level=BLF_COMPRESSION))
        elif self.path.suffix == ".asc":
            self.writer = _DatedASCWriter(str(self.path), started)
        else:
            raise ValueError(f"bus log: expected a .asc or .blf path, got {self.path}")
        self._batch: list = []
        self.append = self._batch.append
        self.frames = 0
        self._counts = array("q", bytes(8 * SHAPES))   # frames by blf.shape_index(direction, shape)

    def __call__(self, msg: can.Message) -> None:
        self._batch.append(msg)

    @property
    def shapes(self) -> dict[bool, Counter]:
        """is_rx -> protocol.frame_shape (n_bytes, is_fd, brs, extended) -> frames logged."""
        out: dict[bool, Counter] = {False: Counter(), True: Counter()}
        for i, n in enumerate(self._counts):
            if n:
                rest, ext = divmod(i, 2)
                rest, brs = divmod(rest, 2)
                rest, fd = divmod(rest, 2)
                rx, nbytes = divmod(rest, 65)
                out[bool(rx)][(nbytes, bool(fd), bool(brs), bool(ext))] = n
        return out

    @property
    def tx_frames(self) -> int:
        return sum(self._counts[:SHAPES // 2])

    @property
    def rx_frames(self) -> int:
        return sum(self._counts[SHAPES // 2:])

    def flush(self) -> None:
        """Write the collected frames and count them (the batch is emptied even if
        writing fails, so a full disk does not make the next flush repeat frames)."""
        batch = self._batch
        if batch:
            try:
                if isinstance(self.writer, FastBLFWriter):
                    self.writer.write(batch, counts=self._counts)   # it counts them as it writes them
                else:
                    counts = self._counts
                    for m in batch:
                        counts[shape_index(m)] += 1
                    if isinstance(self.writer, can.BLFWriter):
                        for m in batch:
                            self.writer.on_message_received(m)
                    else:
                        # ASC numbers channels from the name's digits: a virtual bus called
                        # 'piezo-hil-1a2b70041' is not channel 1a2b70041. The log holds one
                        # bus, logged as the writer's default channel.
                        for m in batch:
                            m.channel = None
                            self.writer.on_message_received(m)
                self.frames += len(batch)
            finally:
                batch.clear()
        elif isinstance(self.writer, FastBLFWriter):
            self.writer.sync()
        f = getattr(self.writer, "file", None)
        if f is not None and hasattr(f, "flush") and self.path.suffix == ".asc":
            f.flush()

    def close(self) -> None:
        try:
            self.flush()
        finally:
            self.writer.stop()


class _DatedASCWriter(can.ASCWriter):
    """python-can's ASC writer whose "Begin Triggerblock" carries the run's wall-clock start
    (``started``) for frames stamped on the run's clock: each line's time stays relative to
    the first frame, as the writer writes it."""

    def __init__(self, path: str, started: float | None):
        super().__init__(path)
        self._shift = started or 0.0

    def log_event(self, message: str, timestamp: float | None = None) -> None:
        if timestamp is not None and timestamp < UNIX_TIME_FROM:
            timestamp += self._shift
        super().log_event(message, timestamp)
