"""The run's per-sample record (``Trace``): preallocated arrays, filled by the period
(hil.run.period) and read by the records writer, in this process or from shared memory
by the writer process while the loop fills them."""
from __future__ import annotations

import numpy as np


class Trace:
    """The run's per-sample record, preallocated for ``n`` samples (arrays only: the
    real-time writer process reads them from shared memory while the loop fills them).

    Index k is the node's sample k: ``y[k]`` its reading (NaN: never received),
    ``volts[k]``/``u[k]`` the command the node held over [k, k+1) (NaN: unknown),
    ``f_hat``/``p_hat``/``backups`` the controller's state after reading k, ``latency[k]``
    reading received -> command sent in s (NaN: not answered), ``frame_latency[k]`` the
    reading's bus timestamp (on hil-ipc the node's send time; on SocketCAN the kernel's
    receive time) -> command sent, which also sees a bench that was not running when the
    reading came (real time only; NaN elsewhere), ``missed[k]`` 1 where the
    node held the previous command because the bench's answer to k-1 was late or absent.
    """

    FIELDS = {"y": (), "u": (), "volts": (8,), "f_hat": (), "p_hat": (), "backups": (2,), "latency": (),
              "frame_latency": (), "missed": (), "progress": ()}

    def __init__(self, n: int, ts: float, buffers: dict | None = None):
        self.n, self.ts = n, ts
        self.t = np.arange(n) * ts
        for name, shape in self.FIELDS.items():
            size = 1 if name == "progress" else n
            arr = buffers[name] if buffers else np.empty((size, *shape))
            setattr(self, name, arr)
        if not buffers:
            self.clear()

    def clear(self) -> None:
        for name in ("y", "u", "volts", "latency", "frame_latency"):
            getattr(self, name)[:] = np.nan
        for name in ("f_hat", "p_hat", "backups", "missed", "progress"):
            getattr(self, name)[:] = 0.0

    def detach(self) -> None:
        """Copy every array out of the buffers it lives in (before shared memory goes)."""
        for name in self.FIELDS:
            setattr(self, name, np.array(getattr(self, name)))

    @classmethod
    def bytes_per_sample(cls, name: str) -> int:
        return 8 * int(np.prod(cls.FIELDS[name] or (1,)))

    @classmethod
    def nbytes(cls, n: int) -> dict:
        return {name: 8 * (1 if name == "progress" else n) * int(np.prod(shape or (1,)))
                for name, shape in cls.FIELDS.items()}

    @classmethod
    def on_buffers(cls, n: int, ts: float, bufs: dict) -> "Trace":
        """A Trace whose arrays live in ``bufs`` (name -> buffer, e.g. shared memory)."""
        arrays = {name: np.ndarray((1 if name == "progress" else n, *shape), dtype=float, buffer=bufs[name])
                  for name, shape in cls.FIELDS.items()}
        return cls(n, ts, arrays)
