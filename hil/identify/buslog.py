"""A bus log as a board writes it, read by the DBC alone, into a sweep (``from_bus_log``).

Alignment (decision): every NODE_SENSOR frame carries the node's Sample number s and the
alive counter of the BENCH_CMD the node held over the period that ended at s. The held
voltage is that command's, found as the last BENCH_CMD with that counter logged before
the reading (after the last START, if the log has one); outside the running state the
node drives 0 V, and so it does running after a START until its first command arrives (a
real-time node samples from the START on). So nothing depends on where the Sample
counter starts, on commands the node refused or never received, or on the order of the
bench's retries. Duplicated readings (the same Sample twice, same content) are dropped
and counted; two different readings for one Sample are refused. A lost reading leaves a
hole in the data (left out of the fit) and its period's command unknown: see
hil.identify.sweep.assemble.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from firmware_model import protocol as P

from hil.calibration import Calibration
from hil.identify.sweep import OPERATIONAL, IdentificationError, Sweep, assemble, temperature


class Alignment:
    """The state of one log read frame by frame: one method per message of the DBC the
    alignment reads (``command``, ``reading``, ``temps``, ``control``), then ``sweep()``."""

    def __init__(self, path: Path, cal: Calibration):
        self.path, self.cal = path, cal
        self.cmd = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)         # raw DAC codes, CRC checked
        self.sensor = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS)  # raw ADC code
        self.control_codec = P.codec("NODE_CONTROL")
        self.temps_codec = P.codec("NODE_TEMPS")
        self.held_by: dict[int, tuple] = {}  # unwrapped counter -> (per-layer volts or None if unequal, backups on)
        self.rows: dict[int, tuple] = {}     # unwrapped Sample -> (u held over the period ending there, ADC code)
        self.tcs: list[float] = []
        self.notes = {"duplicate_readings": 0, "bad_crc": 0, "commands_missing_by_counter": 0,
                      "repeated_commands": 0, "readings_after_stop": 0, "repeated_starts": 0}
        self.rest = False        # the log shows the node at rest before its first command
        self.started = False     # a START is logged and no BENCH_CMD after it yet
        self.ran = False         # running readings seen ...
        self.stopped = False     # ... then one outside running: the end
        self.state = None        # the node's state in its last reading
        self.holding = False     # a reading since the START has named a logged command
        self.last = None         # the last command's unwrapped counter
        self.prev_raw = None     # the last reading's Sample number, and its unwrapped value
        self.base = 0
        self.unequal = self.backups = 0

    def frame(self, fid: int, data: bytes) -> None:
        if fid == P.ID_CMD:
            self.command(data)
        elif fid == P.ID_SENSOR:
            self.reading(data)
        elif fid == P.ID_TEMPS:
            self.temps(data)
        elif fid == P.ID_CONTROL:
            self.control(data)

    def command(self, data: bytes) -> None:
        v = self.cmd.unpack(data)
        if v is None:
            self.notes["bad_crc"] += 1
            return
        c = v[0]
        d = 1 if self.last is None else (c - self.last) & 0xFF
        if d == 0:
            self.notes["repeated_commands"] += 1     # the node refuses a repeat: the first holds
            return
        if self.last is not None and d <= 15:
            self.notes["commands_missing_by_counter"] += d - 1
        self.last = c if self.last is None else self.last + d
        self.started = False
        op = [v[2 + ch] for ch in OPERATIONAL]
        volts = self.cal.code_to_volts(op[0]) if max(op) - min(op) <= 1 else None
        self.held_by[self.last] = (volts, bool(v[1] & 0x81))
        self.held_by.pop(self.last - 256, None)

    def reading(self, data: bytes) -> None:
        v = self.sensor.unpack(data)
        if v is None:
            self.notes["bad_crc"] += 1
            return
        raw = v[5]
        if self.prev_raw is not None:
            d = (raw - self.prev_raw) & 0xFFFFFFFF
            self.base += d - (1 << 32) if d >= 1 << 31 else d
        else:
            self.base = raw
        self.prev_raw = raw
        self.state = v[1]
        if self.stopped:
            self.notes["readings_after_stop"] += 1
            return
        if v[1] == P.STATE_RUNNING:
            self.ran = True
            u = self._held(v[0])
        elif self.ran:
            # stopped (STOP or SAFE): the node went to 0 V inside the period before this
            # reading, at a moment no frame tells; the sweep ends before it
            self.stopped = True
            self.notes["readings_after_stop"] += 1
            return
        else:
            u = 0.0
            if not self.held_by:
                self.rest = True
        row = (u, v[4])
        old = self.rows.get(self.base)
        if old is not None:
            if old[1] != row[1]:
                raise IdentificationError(
                    f"{self.path}: NODE_SENSOR Sample {raw} appears twice with different readings "
                    f"(ADC {old[1]} and {row[1]}); expected one reading per sample")
            self.notes["duplicate_readings"] += 1
            return
        self.rows[self.base] = row

    def _held(self, echo: int) -> float:
        """The voltage held over the period a running reading ends (NaN: unknown)."""
        # the echo names a command at most 127 behind the last logged one; one "ahead" of
        # it was not logged (yet): unknown
        back = None if self.last is None else (self.last - echo) & 0xFF
        held = self.held_by.get(self.last - back) if back is not None and back < 128 else None
        if held is not None:
            self.holding = True
        if held is None and (self.started or (self.rest and not self.holding and echo == 0)):
            # before the node holds its first command (its echo is still the initial 0,
            # though the bench's first one may be logged already)
            return 0.0          # running before the first command: the codes READY zeroed
        if held is None:
            return np.nan
        if held[1]:
            self.backups += 1
            return np.nan
        if held[0] is None:
            self.unequal += 1
            return np.nan
        return held[0]

    def temps(self, data: bytes) -> None:
        if self.temps_codec.crc_ok(data):
            self.tcs.append(self.temps_codec.decode(data)["InternalTc"])

    def control(self, data: bytes) -> None:
        c = self.control_codec
        if len(data) != c.length or not c.crc_ok(data) or c.decode(data)["Request"] != P.REQ_START:
            return
        if self.state == P.STATE_RUNNING:
            self.notes["repeated_starts"] += 1   # the node refuses START while running
            return
        self.held_by.clear()      # commands from before the START were never held in this run
        self.last = None
        self.holding = False
        self.rest = self.started = True   # a node STARTs from READY, at 0 V

    def sweep(self, temperature_c: float | None) -> Sweep:
        path, cal = self.path, self.cal
        if self.backups:
            raise IdentificationError(f"{path}: a backup channel is enabled in {self.backups} held command(s); "
                                      "expected open-loop sweeps on the six operational layers only")
        if self.unequal:
            raise IdentificationError(f"{path}: the operational channels are not driven equally in {self.unequal} "
                                      "held command(s); expected the same voltage on channels 2-7")
        if not self.rows:
            raise IdentificationError(f"{path}: no BENCH_CMD/NODE_SENSOR frames; expected a bench bus log")
        s = np.array(sorted(self.rows))
        u_s = np.array([self.rows[k][0] for k in s], dtype=float)
        codes = np.array([self.rows[k][1] for k in s], dtype=float)
        y_s = np.array([cal.adc_to_um(int(c)) for c in codes])
        adc_max = (1 << cal.adc_bits) - 1
        sat = float(np.mean((codes <= 0) | (codes >= adc_max)))
        temp = temperature(path, float(np.median(self.tcs)) if self.tcs else None, temperature_c,
                           "NODE_TEMPS frames")
        return assemble(path, s, u_s, y_s, rest=self.rest, sat=sat, temperature_c=temp, ts=cal.ts, notes=self.notes)


def from_bus_log(path: Path, cal: Calibration, temperature_c: float | None) -> Sweep:
    """The sweep of a .blf/.asc bus log (module doc)."""
    import can
    al = Alignment(path, cal)
    try:
        for msg in can.LogReader(str(path)):
            if msg.is_error_frame:
                continue
            try:
                al.frame(msg.arbitration_id, bytes(msg.data))
            except P.ProtocolError as e:
                raise IdentificationError(f"{path}: frame 0x{msg.arbitration_id:03x} does not match the DBC: "
                                          f"{e}") from None
    except IdentificationError:
        raise
    except Exception as e:
        raise IdentificationError(f"{path}: not a readable bus log: {type(e).__name__}: {e}") from None
    return al.sweep(temperature_c)
