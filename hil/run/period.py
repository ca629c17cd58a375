"""The control period, shared by both clocks: one NODE_SENSOR in, one BENCH_CMD out.

    reading -> check (sample number, echoed counter, CRC) -> control -> command

``Period.reading(v)`` is the whole period for one decoded reading ``v``; the clocks
(hil.run.clocks) only decide when readings are taken off the bus and which one is answered.
What the period does with what the bus brings (decisions, each tested in
tests/test_reliability.py):

* Every reading is placed by its Sample number, never by its order of arrival: index
  k = Sample - Sample of the first reading. A reading with an index already seen (a
  duplicate, a reordered or delayed frame) is counted and dropped; a gap (lost readings)
  is counted, and the controller is stepped through each lost sample with the mean of the
  readings on either side, so its integral and the observers keep their time base. The
  recording shows a lost reading as a gap (NaN), never as a value.
* Every reading says which command the node held over the period that ended at it (its
  Counter echoes that command's counter). The record of the channel voltages is that
  command, so a sample the bench did not answer in time shows what the node really held,
  not 0 V and not what was asked; the controller is told (``applied``) and corrects its
  model. Reading k whose echo is not a command sent for sample k-1 (the answer came late,
  never went out because the bench skipped k-1, or was lost) marks a miss of sample k-1
  (``missed[k]``, ``stats.not_applied``; on the real-time clock a deadline miss).
* The command for a sample is the controller's answer when its reading arrived; when no
  reading comes in time (lost, or the node is slow) the bench sends the fallback command
  instead, so the node's watchdog stays fed: ``hold`` (the last command again) or ``ramp``
  (the last command ramped towards 0 V at ``ramp_v_per_s``). metrics.json counts these
  "blind" periods.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_model import protocol as P

from hil.records.trace import Trace  # noqa: F401 (the period writes it)

from hil.run.dac import LIMIT_V, command_codes


class LinkStats:
    """What the bus did to the readings and commands (metrics.json ``link``)."""

    def __init__(self):
        self.readings = 0           # readings used
        self.answered = 0           # readings answered with the controller's command
        self.bad_crc = 0            # NODE_SENSOR frames dropped for a CRC mismatch
        self.duplicates = 0         # a reading of a sample already seen, arriving again at once
        self.stale = 0              # a reading of an older sample (reordered, delayed)
        self.lost = 0               # samples whose reading never arrived (bridged)
        self.not_applied = 0        # readings showing that the bench's last command was not held
        self.skipped = 0            # readings the bench took but did not answer (a newer one was there)
        self.blind = 0              # periods answered with the fallback command (no reading in time)
        self.late_flags = 0         # readings with the node's Late flag
        self.clamped_flags = 0      # readings with the node's Clamped flag
        self.send_errors = 0        # BENCH_CMD sends that raised (bus-off, full queue)
        self.error_frames = 0       # error frames received
        self.foreign = 0            # frames of ids the bench does not know (babble)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class Period:
    """One period for the readings of a run (see the module doc)."""

    def __init__(self, *, trace: Trace, ctrl, reference: np.ndarray | None, drive: np.ndarray | None, cal,
                 preview: int, on_missing: str = "hold", ramp_v_per_s: float = 250.0, events=None):
        self.trace = trace
        self.ctrl = ctrl
        self.ref = reference
        self.drive = drive
        self.preview = preview
        self.on_missing = on_missing
        self.ramp = ramp_v_per_s * trace.ts
        self.events = events if events is not None else []
        self.stats = LinkStats()
        self.um_per_code, self.um_zero = cal.um_per_code, cal.sensor_zero_um
        self.code_per_v = cal.volts_to_code(100.0) / 100.0   # the calibration's DAC code per channel volt
        cmd = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)
        self._pack, self._pack_scaled = cmd.raw_pack, cmd.pack_scaled
        self.open_mask = sum(1 << c for c in (1, 2, 3, 4, 5, 6))
        self.open_row = np.array([float((self.open_mask >> c) & 1) for c in range(8)])   # open loop: u on ch2-7
        self.sample0: int | None = None
        self.past_end = False        # a reading beyond the run's last sample came: the run is over
        self.k = 0                   # the next sample index expected
        self.counter = 0             # counter of the last command sent
        self._answered_k = -1        # the sample the last command answered
        self._cmd_u = [0.0] * 256    # per counter: the command's per-layer volts and channel row
        self._cmd_row: list = [self.open_row] * 256
        self._cmd_mask = [0] * 256
        self._cmd_k = [-1] * 256     # per counter: the sample the command was sent for
        self._k_cmd = [-1] * 256     # per sample (mod 256): the counter of the last command sent for it
        self._last = (0.0, self.open_row, 0)   # (u, row, enable) of the last command sent
        self._y_prev = math.nan
        self._prev_states = (False, False)
        self._miss_start: int | None = None
        self.backup_events: list = []

    # -- the period ------------------------------------------------------------------
    def reading(self, v: tuple) -> int | None:
        """Account for reading ``v`` (NODE_SENSOR fields: Counter, State, Clamped, Late,
        Sensor, Sample) and step the controller through it. Returns its sample index, or
        None if it brings nothing new (a duplicate or stale reading)."""
        k_exp = self.k
        k = (v[5] - self.sample0) & 0xFFFFFFFF
        if k != k_exp:
            if k > 0x7FFFFFFF:
                k -= 0x100000000           # an index before the first reading (32-bit wrap)
            if k < k_exp:
                st = self.stats
                if k == k_exp - 1:
                    st.duplicates += 1     # the reading just taken, again
                else:
                    st.stale += 1          # an older one: reordered or delayed
                return None
        if k >= self.trace.n:              # past the run's end (its last readings may have been lost)
            n = self.trace.n
            if k_exp < n:
                y = v[4] * self.um_per_code + self.um_zero
                self._bridge(k_exp, n, y)
                self.k = n
            self.past_end = True
            return None
        tr = self.trace
        y = v[4] * self.um_per_code + self.um_zero
        st = self.stats
        st.readings += 1
        st.late_flags += v[3]
        st.clamped_flags += v[2]
        if k > k_exp:
            self._bridge(k_exp, k, y)
        # the command the node held over [k-1, k): its echoed counter (see the module doc). On
        # time means it is the bench's answer to sample k-1; anything else (the answer came
        # late, never went out because the bench skipped k-1, or was lost) is a miss of k-1.
        echo = v[0]
        if k:
            # on time: the node held the last command sent for k-1. A real-time fallback sent
            # for k-1 before the answer to k-1 also carries k-1, but if that is what the node
            # held, the record (which shows the answer) must say so
            if self._cmd_k[echo] == k - 1 and self._k_cmd[(k - 1) & 0xFF] == echo:
                if self._miss_start is not None:
                    self._close_miss(k)
            else:
                self._not_applied(k, echo)
        tr.y[k] = y
        self._y_prev = y
        self._step(k, y, self._cmd_u[echo] if k else None)
        self.k = k + 1
        return k

    def _step(self, k: int, y: float, applied, measured: bool = True) -> None:
        """The controller for sample k; its command goes to ``self._next`` (u, row, enable)."""
        tr = self.trace
        ctrl = self.ctrl
        if ctrl is not None:
            u, row, enable, f_hat, p_hat, states = ctrl.step_values(y, self.ref[k:k + self.preview], applied,
                                                                    measured)
            tr.f_hat[k], tr.p_hat[k] = f_hat, p_hat
            if states != self._prev_states:
                tr.backups[k:] = states   # held until the next change (one write per change)
                for i, (a, b) in enumerate(zip(self._prev_states, states)):
                    if b and not a:
                        f_prev = tr.f_hat[k - 1] if k else f_hat
                        self.backup_events.append((k, i, f_prev))
                self._prev_states = states
        else:
            u, row, enable = float(self.drive[k]), self.open_row, self.open_mask
        self._next = (u, row, enable)

    def command(self, k: int) -> P.Frame:
        """The BENCH_CMD answering sample k with the controller's command."""
        self.stats.answered += 1
        u, row, enable = self._next
        return self._frame(k, u, row, enable)

    def fallback(self, k: int) -> P.Frame:
        """The BENCH_CMD for sample k when its reading did not come in time (see doc)."""
        u, row, enable = self._last
        if self.on_missing == "ramp":
            u = max(u - self.ramp, 0.0)
        self.stats.blind += 1
        return self._frame(k, u, row, enable)

    def _frame(self, k: int, u: float, row, enable: int) -> P.Frame:
        c = (self.counter + 1) & 0xFF
        self.counter = c
        self._cmd_u[c], self._cmd_row[c], self._cmd_mask[c], self._cmd_k[c] = u, row, enable, k
        self._k_cmd[k & 0xFF] = c
        self._last = (u, row, enable)
        self._answered_k = k
        tr = self.trace
        tr.u[k] = u
        # channel volts row * u -> volts[k] and DAC codes, clamped to 0-100 V (compiled): in
        # the codec's one call where it is built, else numba's conversion and the pack
        if self._pack_scaled is not None:
            return P.fd_frame(P.ID_CMD, self._pack_scaled(c, enable, u, row, self.code_per_v, LIMIT_V, tr.volts, k))
        return P.fd_frame(P.ID_CMD, self._pack(c, enable, *command_codes(tr.volts, k, row, u, self.code_per_v)))

    # -- what the node held, and lost readings -----------------------------------------
    def _not_applied(self, k: int, echo: int) -> None:
        """Reading k shows the node held command ``echo``, not the bench's latest: record
        what it held over [k-1, k) (the bench's own record said the latest)."""
        st = self.stats
        st.not_applied += 1
        tr = self.trace
        tr.missed[k] = 1.0
        if self._miss_start is None:
            self._miss_start = k
        u, row = self._cmd_u[echo], self._cmd_row[echo]
        tr.u[k - 1] = u
        command_codes(tr.volts, k - 1, row, u, self.code_per_v)   # the held command's volts, 0-100 V

    def _close_miss(self, k: int) -> None:
        a = self._miss_start
        self._miss_start = None
        n = k - a
        self.events.append((a * self.trace.ts, f"samples {a}-{k - 1}: {n} command(s) not held in time "
                                               "(the node held the previous one)", "WARN"))

    def _bridge(self, k0: int, k1: int, y1: float) -> None:
        """Samples k0..k1-1 never brought a reading: step the controller through them with
        the readings interpolated linearly between the ones around the gap (its integral
        and its observers keep their time base; backup switching waits for a measurement:
        ``measured=False``). Their readings stay NaN in the record, and so does the command
        held just before each (the node's report of it was that lost reading): a gap, not
        the bench's guess."""
        self.stats.lost += k1 - k0
        y0 = self._y_prev if k0 and math.isfinite(self._y_prev) else y1
        tr = self.trace
        span = k1 - (k0 - 1)
        for j in range(k0, k1):
            self._step(j, y0 + (y1 - y0) * (j - k0 + 1) / span, None, measured=False)
            if j >= 1:
                tr.volts[j - 1] = np.nan
                tr.u[j - 1] = np.nan
        self.events.append((k0 * tr.ts, f"samples {k0}-{k1 - 1}: {k1 - k0} reading(s) lost "
                                        "(bridged for the controller, a gap in the record)", "WARN"))

    def take_events(self) -> list:
        """The records' items for what happened since the last call: each backup switched
        on (an event and a marker at the reading) and the run's events; both lists emptied."""
        items = []
        for k, i, f_prev in self.backup_events:
            t = k * self.trace.ts
            items.append(("event", t, f"backup {i + 1} ON: f̂a = {f_prev:.4f} < r{i + 1} = "
                                      f"{self.ctrl.realloc.thresholds[i]:g}", "WARN"))
            y = self.trace.y[k]
            items.append(("marker", "tracking/fault_detected", t, float(y) if math.isfinite(y) else 0.0))
        self.backup_events.clear()
        items += [("event", t, text, level) for t, text, level in self.events]
        self.events.clear()
        return items

    def next_index(self) -> int:
        """The sample the next command is for on the lock-step clock (one per command)."""
        return self._answered_k + 1

    def finish(self) -> None:
        if self._miss_start is not None:
            self._close_miss(self.k)
