"""``hil-local``: a python-can bus between the objects of one process.

Semantics of python-can's ``virtual`` interface (every bus on a channel receives every
frame sent on it by the others, with a fresh timestamp and ``is_rx`` set; filters apply;
``receive_own_messages``), at a fraction of its cost per frame: ``virtual`` deep-copies
each frame through ``copy.deepcopy`` and passes it through a locked ``queue.Queue``,
which made python-can's virtual bus 25-27 % of the lock-step loop (issue 17's profile).
Here a receiver gets a slot-by-slot copy (its own ``bytearray`` of the data, so neither
side can change the other's frame) appended to a ``collections.deque``, whose append and
popleft are atomic in CPython: no lock on the frame path. A receiver that waits
(``recv`` with a timeout) sleeps on a condition that senders notify only while someone
waits. The same back-to-back suite as ``virtual`` runs on it (tests/test_interfaces.py).
"""
from __future__ import annotations

import threading
import time
from collections import deque

import can
from can import BusABC, CanOperationError
from can.typechecking import AutoDetectedConfig

from firmware_model.protocol import Frame, _frame

_channels: dict[str, list["LocalBus"]] = {}
_channels_lock = threading.Lock()   # joining and leaving a channel only


def copy_frame(msg: can.Message, timestamp: float, channel, is_rx: bool) -> Frame:
    """An equal, independent frame (slot by slot; the data in a new bytearray)."""
    new = object.__new__(Frame)
    new.timestamp = timestamp
    new.arbitration_id = msg.arbitration_id
    new.is_extended_id = msg.is_extended_id
    new.is_remote_frame = msg.is_remote_frame
    new.is_error_frame = msg.is_error_frame
    new.channel = channel
    new.dlc = msg.dlc
    new.data = bytearray(msg.data)
    new.is_fd = msg.is_fd
    new.is_rx = is_rx
    new.bitrate_switch = msg.bitrate_switch
    new.error_state_indicator = msg.error_state_indicator
    return new


def _retarget(peers: list) -> None:
    """Each bus's targets on a channel whose members changed (under ``_channels_lock``): a
    frame goes to every other bus, and to the sender too if it receives its own."""
    for bus in peers:
        bus._targets = tuple((p, p is not bus) for p in peers if p is not bus or bus.receive_own_messages)


class LocalBus(BusABC):
    """See the module doc. ``rx_queue_size`` > 0 bounds the receive queue (the oldest
    frames are dropped when it is full, as ``virtual`` does)."""

    def __init__(self, channel: str = "hil-local", *, receive_own_messages: bool = False, rx_queue_size: int = 0,
                 preserve_timestamps: bool = False, **kwargs) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_id = channel
        self.channel_info = f"hil-local channel {channel}"
        self.receive_own_messages = receive_own_messages
        self.preserve_timestamps = preserve_timestamps
        self._queue: deque = deque(maxlen=rx_queue_size or None)
        self._cond = threading.Condition(threading.Lock())
        self._waiting = False
        self._open = True
        self._targets: tuple = ()    # (peer, is_rx) of every bus a frame sent here goes to
        with _channels_lock:
            self._peers = _channels.setdefault(channel, [])
            self._peers.append(self)
            _retarget(self._peers)

    def _check_if_open(self) -> None:
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            self._check_if_open()
        ts = msg.timestamp if self.preserve_timestamps else time.time()
        chan = self.channel_id
        for peer, is_rx in self._targets:
            peer._queue.append(copy_frame(msg, ts, chan, is_rx))
            if peer._waiting:
                with peer._cond:
                    peer._cond.notify()

    def send_fd(self, frame_id: int, data) -> None:
        """``send(protocol.fd_frame(frame_id, data))`` (tested equal) without building the
        sender's frame first: each receiver's is built from the bytes (the in-process node
        sends its frames so; it keeps none of them)."""
        if not self._open:
            self._check_if_open()
        ts = time.time()
        chan = self.channel_id
        n = len(data)
        for peer, is_rx in self._targets:
            peer._queue.append(_frame(ts, frame_id, False, False, False, chan, n, bytearray(data), True, is_rx, True,
                                      False))
            if peer._waiting:
                with peer._cond:
                    peer._cond.notify()

    def _recv_internal(self, timeout: float | None):
        self._check_if_open()
        q = self._queue
        if q:
            return q.popleft(), False
        if timeout is not None and timeout <= 0:
            return None, False
        end = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            self._waiting = True
            try:
                while not q and self._open:
                    left = None if end is None else end - time.monotonic()
                    if left is not None and left <= 0:
                        break
                    self._cond.wait(left)
            finally:
                self._waiting = False
        self._check_if_open()
        return (q.popleft(), False) if q else (None, False)

    def recv(self, timeout: float | None = None):
        """BusABC.recv; without filters a queued frame is returned at once, and a poll
        (timeout 0) of an empty queue returns None at once (every lock-step period ends
        both sides' drain with one such poll)."""
        if self._filters is None and self._open:
            q = self._queue
            if q:
                return q.popleft()
            if timeout is not None and timeout <= 0:
                return None
        return super().recv(timeout)

    def shutdown(self) -> None:
        super().shutdown()
        if self._open:
            self._open = False
            with _channels_lock:
                self._peers.remove(self)
                _retarget(self._peers)
                self._targets = ()
                if not self._peers:
                    _channels.pop(self.channel_id, None)
            with self._cond:
                self._cond.notify_all()

    @staticmethod
    def _detect_available_configs() -> list[AutoDetectedConfig]:
        with _channels_lock:
            names = list(_channels)
        return [{"interface": "hil-local", "channel": ch} for ch in names or ["hil-local"]]


def open_channels() -> dict[str, int]:
    """Channel name -> open buses on it (for tests that check nothing is left open)."""
    with _channels_lock:
        return {k: len(v) for k, v in _channels.items()}
