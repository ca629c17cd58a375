"""The two clocks around the period (hil.run.period): when readings are taken off the bus,
which one is answered, and what is sent when none comes.

Lock-step (``lockstep``): the node advances one sample per BENCH_CMD. After each command
the in-process node is pumped, and the bench takes every reading that came back. It
answers the newest reading whose echoed counter is its latest command (an older echo
means a reading the node produced for an extra frame -- a duplicated command -- and the
answer to the latest command is still to come: wait for it). When no reading comes
(pumped: none came back; a node in another process: none within ``answer_timeout_s``),
the command for the next sample is the fallback (hold or ramp) -- a lost command or a
lost reading costs one sample, not the run. The run ends when the node's sample
``n - 1`` is answered (or, if commands keep getting lost, after ``2 n`` commands); the
node is gone when no reading comes for ``node_timeout_s`` of wall time or of sample time
(that many seconds' worth of fallback commands), and then the run fails
(BusTimeoutError), after STOP.

Real time (``realtime``): the node samples on its own clock. The bench waits for a
reading until 1.5 periods after the last one: blocked until ``SPIN_S`` before the next
reading is due, then polling, because a blocked process's wake-up was most of the round
trip here (bare echo, hil-ipc: 69 µs at the median and 270 µs at p99 blocked, 17 and 76 µs
polling for the last 150 µs; the bare loop's misses fell from 170 to 87 per 10^4). The
poll starts 300 µs before the reading is due, as the node's does before its instant:
against 150 µs, in 8 alternated pairs of 4 s runs (MPC + FDeSMO, records on) the node
missed 28 instead of 137 samples per 10^4 under SCHED_FIFO (medians) and 131 instead of
201 under normal scheduling, and the latency's p99 was 118 instead of 193 µs and 122
instead of 144 µs, lower in 7 of the 8 pairs. A reading that comes early (the node's
ticks jitter) finds the bench polling instead of asleep; the price is 75 % of one CPU
instead of 38 %, which leaves the records writer the rest of both. It takes
every reading that came, steps the controller through each in order and answers the
newest (older ones are skipped: their answer would come too late), taking at most ``MAX_BATCH`` frames before it answers, so
that a bench that cannot keep up still feeds the node's watchdog. Without a reading for
1.5 periods it sends the fallback command for the sample the node is at by now, once a
period, until readings come back or ``node_timeout_s`` passes. The run ends with the
reading of its last sample (or a later one).

Both: the periodic work (stop request, records, progress) runs every ``PERIODIC`` periods
behind one comparison; on the real-time clock the records only publish how far the trace
is filled (a writer process does the writing), so the period does only control.
"""
from __future__ import annotations

import time

import can

from firmware_model import protocol as P

from hil.errors import BusTimeoutError, NodeStateError

PERIODIC = 256
SPIN_S = 300e-6
MAX_BATCH = 32    # real time: frames taken off the bus before the newest reading is answered


class Link:
    """The bench's end of the bus: sends and takes frames, logs each with the run's time
    (``t_of``: the sample time on the lock-step clock, the time since the first reading on
    the real-time clock), hands STATUS/TEMPS frames to ``on_other`` and decodes readings."""

    def __init__(self, bus, *, pump, log, on_other, stats, realtime: bool, ts: float):
        self.bus = bus
        self.pump = pump
        self.log = log
        self.on_other = on_other
        self.stats = stats
        self.realtime = realtime
        self.ts = ts
        self.unpack = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS).raw_unpack
        self.sensor_len = P.codec("NODE_SENSOR").length
        self.t_now = 0.0           # lock-step: the current sample time (logs other frames)
        self.origin = None         # real time: wall time (time.time) of the first reading
        self.periods = 0           # commands sent (the bus faults' clock on lock-step)
        self.defer_others = realtime   # STATUS/TEMPS handled after the command (see take)
        self.pending: list = []    # deferred frames
        self.stamps: list = []     # real time: the bus timestamp of each reading of the last take

    def clock(self) -> float:
        """The run's time for the bus-fault wrapper."""
        if self.realtime:
            return 0.0 if self.origin is None else time.time() - self.origin
        return self.periods * self.ts

    def send(self, frame, t: float) -> bool:
        try:
            self.bus.send(frame)
        except can.CanError:
            self.stats.send_errors += 1
            return False
        finally:
            self.periods += 1
        frame.timestamp = (time.time() - self.origin) if (self.realtime and self.origin is not None) else t
        frame.is_rx = False   # logged as the bench's own (Tx) frame
        self.log(frame)
        return True

    def send_control(self, frame) -> None:
        self.bus.send(frame)
        frame.timestamp = self._stamp(None)
        frame.is_rx = False
        self.log(frame)

    def _stamp(self, msg) -> float:
        if self.realtime:
            if self.origin is None:
                return 0.0
            return (msg.timestamp if msg is not None and msg.timestamp else time.time()) - self.origin
        return self.t_now

    def take(self, timeout: float, sample0, spin_s: float = 0.0, max_frames: int = 1 << 30) -> list:
        """Readings (NODE_SENSOR field tuples) that arrive within ``timeout`` s: the first
        reading waited for, then whatever is queued. Other frames on the way do not end the
        wait (a NODE_STATUS that came first used to return no reading, and the clock sent a
        fallback command for a sample whose reading was still to come: one strict miss per
        heartbeat, issue 22); with ``defer_others`` they are kept for ``after()``, else
        handled at once. ``spin_s``: block only until ``spin_s`` before the timeout, then poll
        (a blocked receiver's wake-up is most of the round trip: see hil.run.clocks.realtime).
        ``max_frames``: return after that many frames even if more are queued (a bench that
        cannot keep up must still answer something before the node's watchdog trips). The
        bus timestamp of each reading returned is in ``stamps`` (same order)."""
        bus = self.bus
        if self.pump is not None:
            self.pump()
            timeout = 0.0
        out = []
        self.stamps.clear()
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
        """Handle the frames ``take`` deferred (real time: after the period's command is
        sent, so a heartbeat never costs the sample it arrives with)."""
        pending = self.pending
        while pending:
            msg = pending.pop(0)
            self.log(msg)
            self.on_other(msg)

    def _one(self, msg, out: list, sample0) -> None:
        fid = msg.arbitration_id
        if fid == P.ID_SENSOR and not msg.is_error_frame and not msg.is_remote_frame and len(msg.data) == self.sensor_len:
            v = self.unpack(msg.data)
            if v is None:
                self.stats.bad_crc += 1
                msg.timestamp = self._stamp(msg)
            else:
                if self.realtime:
                    if self.origin is None and v[1] == P.STATE_RUNNING:
                        self.origin = msg.timestamp or time.time()
                    self.stamps.append(msg.timestamp)
                    msg.timestamp = self._stamp(msg)
                else:
                    msg.timestamp = ((v[5] - sample0) & 0xFFFFFFFF) * self.ts if sample0 is not None else 0.0
                out.append(v)
            self.log(msg)
            return
        msg.timestamp = self._stamp(msg)
        if msg.is_error_frame:
            self.log(msg)
            self.stats.error_frames += 1
        elif fid in (P.ID_STATUS, P.ID_TEMPS):
            if self.defer_others:
                self.pending.append(msg)
            else:
                self.log(msg)
                self.on_other(msg)
        else:
            self.log(msg)
            if fid not in (P.ID_CMD, P.ID_CONTROL):
                self.stats.foreign += 1


def _first_running(period, vs: list) -> list:
    """Drop readings from before the node started; the first running one is sample 0."""
    if period.sample0 is None:
        for i, v in enumerate(vs):
            if v[1] == P.STATE_RUNNING:
                period.sample0 = v[5]
                return vs[i:]
        return []
    return vs


def _through(period, vs: list):
    """Step the period through every reading in order; (sample index, reading, position in
    ``vs``) of the newest one that brought a new sample, or None. The others are skipped:
    not answered (counted)."""
    newest = None
    reading = period.reading
    for i, v in enumerate(vs):
        k = reading(v)
        if k is not None:
            if newest is not None:
                period.stats.skipped += 1
            newest = (k, v, i)
    return newest


def _check_state(v: tuple, k: int, ts: float) -> None:
    if v[1] == P.STATE_SAFE:
        raise NodeStateError(f"node went to SAFE state at t = {k * ts:.4f} s (watchdog or fault); the run stops, "
                             "records so far are kept")


def lockstep(period, link: Link, *, n: int, node_timeout_s: float, answer_timeout_s: float, periodic,
             restart) -> None:
    ts = link.ts
    pumped = link.pump is not None
    take = link.take
    last_rx = time.monotonic()
    rx_period = 0
    gone_periods = int(node_timeout_s / ts)
    next_check = PERIODIC
    while True:
        vs = take(answer_timeout_s, period.sample0)
        if period.sample0 is None:
            vs = _first_running(period, vs)
        newest = _through(period, vs)
        if period.past_end:
            if newest is not None:
                period.stats.skipped += 1   # taken with a reading past the end: the run is over, not answered
            return
        if newest is not None:
            k, v, _ = newest
            last_rx = time.monotonic()
            rx_period = link.periods
            if v[0] != period.counter and k and not pumped:
                continue   # an extra reading (a duplicated command): the answer to our latest comes next
            _check_state(v, k, ts)
            link.t_now = k * ts
            link.send(period.command(k), k * ts)
            if k + 1 >= n or link.periods >= 2 * n:
                return
        else:
            if period.sample0 is not None:
                if time.monotonic() - last_rx > node_timeout_s or link.periods - rx_period > gone_periods:
                    raise BusTimeoutError(f"no NODE_SENSOR frame (id 0x{P.ID_SENSOR:03x}) from the node for "
                                          f"{node_timeout_s:g} s (of wall or of sample time) on "
                                          f"{link.bus.channel_info}; the node is gone")
                j = period.next_index()
                if j >= n or link.periods >= 2 * n:
                    return
                link.t_now = j * ts
                link.send(period.fallback(j), j * ts)
            elif time.monotonic() - last_rx > node_timeout_s:
                raise BusTimeoutError(f"no NODE_SENSOR frame (id 0x{P.ID_SENSOR:03x}) from the node within "
                                      f"{node_timeout_s:g} s on {link.bus.channel_info}; is the node running on this "
                                      "bus?")
            else:
                restart()   # the START request may have been lost: ask again
        if link.periods >= next_check:
            next_check = link.periods + PERIODIC
            if periodic(period.k):
                return


def realtime(period, link: Link, *, n: int, node_timeout_s: float, periodic, latency, latency_frame=None,
             restart) -> None:
    ts = link.ts
    perf = time.perf_counter
    wall = time.time
    take = link.take
    after = link.after
    wait_first = max(node_timeout_s, 1.0)
    last_rx = None
    next_kick = None
    next_check = PERIODIC
    answered = 0
    t_start = last_start = perf()
    while True:
        now = perf()
        if last_rx is None:
            due = None
            timeout = 0.02 if period.sample0 is None else wait_first
            spin = 0.0
        else:
            due = next_kick if next_kick is not None else last_rx + 1.5 * ts
            timeout = max(due - now, 0.0)
            spin = timeout - max(last_rx + ts - SPIN_S - now, 0.0)   # poll from SPIN_S before the reading is due
        vs = take(timeout, period.sample0, spin, MAX_BATCH)
        t_rx = perf()
        if period.sample0 is None:
            vs = _first_running(period, vs)
            if not vs:
                after()
                if t_rx - t_start > wait_first:
                    raise BusTimeoutError(f"no NODE_SENSOR frame (id 0x{P.ID_SENSOR:03x}) of a running node "
                                          f"within {wait_first:g} s on {link.bus.channel_info}; is the node running?")
                if t_rx - last_start > 0.1:
                    restart()   # the START request may have been lost: ask again
                    last_start = t_rx
                continue
        newest = _through(period, vs)
        if period.past_end:
            if newest is not None:
                period.stats.skipped += 1   # taken with a reading past the end: the run is over, not answered
            after()
            return
        if newest is not None:
            k, v, i = newest
            _check_state(v, k, ts)
            link.send(period.command(k), 0.0)
            latency[k] = perf() - t_rx
            if latency_frame is not None:
                age = wall() - link.stamps[len(link.stamps) - len(vs) + i]
                if 0.0 <= age < 60.0:        # a bus clock that is not wall time (an adapter's own) says nothing
                    latency_frame[k] = age
            last_rx, next_kick = t_rx, None
            answered += 1
            after()
            if k + 1 >= n:
                return
        elif last_rx is not None:
            after()
            if t_rx < due:
                continue     # only frames that brought no new sample: the reading is not late yet
            if t_rx - last_rx > node_timeout_s:
                raise BusTimeoutError(f"no NODE_SENSOR frame (id 0x{P.ID_SENSOR:03x}) from the node for "
                                      f"{node_timeout_s:g} s on {link.bus.channel_info}; the node is gone")
            j = min(period.k + int((t_rx - last_rx) / ts), n - 1)   # the sample the node is at by now
            link.send(period.fallback(j), 0.0)
            next_kick = t_rx + ts
        else:
            after()
        if answered >= next_check:
            next_check = answered + PERIODIC
            if periodic(period.k):
                return
