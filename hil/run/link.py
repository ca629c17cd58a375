"""The bench's end of the bus: it sends commands and takes frames, stamps each with the
run's time (``TimeBase``, owned by the clock), logs every frame and decodes readings.

    take(timeout) -> readings      send(frame, t)      after()      drain(timeout)

* ``take`` waits for the first reading and then takes whatever is queued. Other frames on
  the way never end the wait: a NODE_STATUS that came before the reading used to return no
  reading, and the clock sent a fallback for a sample whose reading was still to come (one
  strict miss per heartbeat on the real-time clock, one extra sample per heartbeat in
  lock-step against a node process; issue 22). NODE_STATUS and NODE_TEMPS go to
  ``on_other``: at once, or, when the time base defers them (real time), after the
  period's command is sent (``after``), so a heartbeat never costs the sample it comes
  with.
* The time stamped on every logged frame is the run's: on the lock-step clock the sample
  time (a reading's own Sample number, the command's sample), on the real-time clock the
  bus time from the first running reading (``TimeBase``).
"""
from __future__ import annotations

import time

import can

from firmware_model import protocol as P
from hil.errors import BusTimeoutError


class LockstepTime:
    """Lock-step: every frame is stamped with sample time (sample index / 2.5 kHz): a
    reading with its own Sample number, the others with the sample the loop is at
    (``now``). The bus-fault wrapper counts the bench's periods."""

    defer_others = False     # handled as they come: nothing waits on a lock-step node

    def __init__(self, ts: float):
        self.ts = ts
        self.now = 0.0        # the current sample time (set by the clock before each send)

    def run_time(self, periods: int) -> float:
        return periods * self.ts

    def reading(self, msg, v, sample0) -> float:
        return ((v[5] - sample0) & 0xFFFFFFFF) * self.ts if sample0 is not None else 0.0

    def frame(self, msg) -> float:
        return self.now

    def sent(self, t: float) -> float:
        return t

    def event(self, t: float) -> float:
        """An injected bus fault's time on the recording: the sample time (``t`` counts the
        bench's periods, which run ahead of it while commands are lost)."""
        return self.now


class RealtimeTime:
    """Real time: the bus time, in seconds from the first running reading's (``origin``,
    wall time: time.time). A frame's own timestamp is used where it has one (on hil-ipc the
    sender's send time, on SocketCAN the kernel's receive time), the wall time otherwise;
    everything before the first reading is at 0. NODE_STATUS and NODE_TEMPS are deferred
    (module doc)."""

    defer_others = True

    def __init__(self, ts: float):
        self.ts = ts
        self.origin: float | None = None

    def run_time(self, periods: int) -> float:
        return 0.0 if self.origin is None else time.time() - self.origin

    def reading(self, msg, v, sample0) -> float:
        if self.origin is None and v[1] == P.STATE_RUNNING:
            self.origin = msg.timestamp or time.time()
        return self.frame(msg)

    def frame(self, msg) -> float:
        if self.origin is None:
            return 0.0
        return (msg.timestamp if msg is not None and msg.timestamp else time.time()) - self.origin

    def sent(self, t: float) -> float:
        return time.time() - self.origin if self.origin is not None else t

    def event(self, t: float) -> float:
        return t


class Link:
    """See the module doc. ``log(frame)`` records a frame (the records' bus log),
    ``on_other(msg)`` handles NODE_STATUS/NODE_TEMPS, ``stats`` counts what the bus did
    (hil.run.period.LinkStats); ``pump`` (lock-step, a node in this process) runs the node
    before each take."""

    def __init__(self, bus, *, pump, log, on_other, stats, time_base):
        self.bus = bus
        self.pump = pump
        self.log = log
        self.on_other = on_other
        self.stats = stats
        self.time = time_base
        self.ts = time_base.ts
        self.unpack = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS).raw_unpack
        self.sensor_len = P.codec("NODE_SENSOR").length
        self.periods = 0           # commands sent (the bus faults' clock on lock-step)
        self.pending: list = []    # STATUS/TEMPS frames deferred to after()
        self.stamps: list = []     # the bus timestamp of each reading of the last take (frame latency)
        self.heard_after = 0       # NODE_STATUS/NODE_TEMPS frames since the last reading

    def silent_error(self, node_timeout_s: float, what: str = "") -> BusTimeoutError:
        """The run's end when no NODE_SENSOR frame came for ``node_timeout_s``: a node whose
        heartbeat (NODE_STATUS, NODE_TEMPS) still arrives is alive and only its sensor frames
        are missing (a bus fault, a filter, a gateway); one that sends nothing is gone."""
        head = (f"no NODE_SENSOR frame (id 0x{P.ID_SENSOR:03x}) from the node for {node_timeout_s:g} s{what} "
                f"on {self.bus.channel_info}")
        if self.heard_after:
            return BusTimeoutError(f"{head}, while its NODE_STATUS/NODE_TEMPS frames still arrive ({self.heard_after} "
                                   f"since its last reading): the node is alive and only its sensor frames are "
                                   f"missing (a bus fault, a filter or a gateway dropping id 0x{P.ID_SENSOR:03x})")
        return BusTimeoutError(f"{head}, nor any other frame from it (no NODE_STATUS heartbeat either): the node is "
                               "silent on this bus (stopped, disconnected, or all its frames blocked)")

    def clock(self) -> float:
        """The run's time, for the bus-fault wrapper."""
        return self.time.run_time(self.periods)

    def send(self, frame, t: float) -> bool:
        """Send a BENCH_CMD for the sample at time ``t``; a send the bus refuses is counted
        (bus-off, a full queue), never raised."""
        try:
            self.bus.send(frame)
        except can.CanError:
            self.stats.send_errors += 1
            return False
        finally:
            self.periods += 1
        frame.timestamp = self.time.sent(t)
        frame.is_rx = False   # logged as the bench's own (Tx) frame
        self.log(frame)
        return True

    def send_control(self, frame) -> None:
        self.bus.send(frame)
        frame.timestamp = self.time.frame(None)
        frame.is_rx = False
        self.log(frame)

    def take(self, timeout: float, sample0, spin_s: float = 0.0, max_frames: int = 1 << 30) -> list:
        """Readings (NODE_SENSOR field tuples) that arrive within ``timeout`` s: the first
        reading waited for, then whatever is queued (module doc). ``spin_s``: block only
        until ``spin_s`` before the timeout, then poll (a blocked receiver's wake-up is most
        of the round trip: hil.run.clocks). ``max_frames``: return after that many frames
        even if more are queued (a bench that cannot keep up must still answer something
        before the node's watchdog trips; a pumped take, lock-step, takes all the node sent
        for the one command). The bus timestamp of each reading returned is in ``stamps``
        (same order)."""
        bus = self.bus
        out = []
        self.stamps.clear()
        if self.pump is not None:    # lock-step, the node in this process: pumped, then what it sent
            self.pump()
            recv, one = bus.recv, self._one
            msg = recv(0.0)
            while msg is not None:
                one(msg, out, sample0)
                msg = recv(0.0)
            return out
        perf = time.perf_counter
        end = perf() + timeout

        def wait():
            left = end - perf()
            if left <= 0:
                return bus.recv(0.0)
            if spin_s:
                m = bus.recv(max(left - spin_s, 0.0))
                while m is None and perf() < end:
                    m = bus.recv(0.0)
                return m
            return bus.recv(left)

        msg = wait() if timeout > 0 else bus.recv(0.0)
        n = 0
        while msg is not None:
            self._one(msg, out, sample0)
            n += 1
            if n >= max_frames:
                break
            msg = bus.recv(0.0)
            if msg is None and not out and timeout > 0:
                msg = wait()           # only other frames so far: the reading is still to come
        return out

    def after(self) -> None:
        """Handle the frames ``take`` deferred (module doc)."""
        pending = self.pending
        while pending:
            msg = pending.pop(0)
            self.log(msg)
            self.on_other(msg)

    def drain(self, timeout: float, sample0) -> None:
        """Take and log every frame that comes within ``timeout`` s (the node's last frames
        after STOP: its answer), deferred ones included."""
        deadline = time.monotonic() + timeout
        while True:
            msg = self.bus.recv(max(deadline - time.monotonic(), 0.0))
            if msg is None:
                break
            self._one(msg, [], sample0)
        self.after()

    def _one(self, msg, out: list, sample0) -> None:
        fid = msg.arbitration_id
        if fid == P.ID_SENSOR and not msg.is_error_frame and not msg.is_remote_frame and len(msg.data) == self.sensor_len:
            v = self.unpack(msg.data)
            if v is None:
                self.stats.bad_crc += 1
                msg.timestamp = self.time.frame(msg)
            else:
                self.heard_after = 0
                self.stamps.append(msg.timestamp)
                msg.timestamp = self.time.reading(msg, v, sample0)
                out.append(v)
            self.log(msg)
            return
        msg.timestamp = self.time.frame(msg)
        if msg.is_error_frame:
            self.log(msg)
            self.stats.error_frames += 1
        elif fid in (P.ID_STATUS, P.ID_TEMPS):
            self.heard_after += 1
            if self.time.defer_others:
                self.pending.append(msg)
            else:
                self.log(msg)
                self.on_other(msg)
        else:
            self.log(msg)
            if fid not in (P.ID_CMD, P.ID_CONTROL):
                self.stats.foreign += 1
