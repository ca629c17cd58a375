"""What the node reports of itself, every 100 ms: NODE_STATUS (state, safe reason, its
counts) and NODE_TEMPS (the thermocouples, heater duty). Decoded after the period's
command on the real-time clock (hil.run.link), recorded, and handed to the controller
(the scheduled observer's psi at the measured temperature)."""
from __future__ import annotations

from controllers.model import PSI_MARGIN_C
from firmware_model import protocol as P


#: °C between the temperature asked for and the one the node's chamber thermocouples read
#: beyond which the run warns
TEMPERATURE_TOLERANCE_C = 2.0


class NodeReports:
    """``on_frame(msg)`` for the link's ``on_other``. Keeps the node's last status
    (``status``), every temperature reading (``temps``: (t, tc1, tc2, internal)), and says
    once when the node went safe (an ERROR event) and once when the scheduled observer's
    psi is extrapolated (``warn``)."""

    def __init__(self, *, records, ctrl, model, stats, events: list, warn, scheduled: bool):
        self.records, self.ctrl, self.model, self.stats = records, ctrl, model, stats
        self.events, self.warn, self.scheduled = events, warn, scheduled
        self.status: dict | None = None
        self.temps: list = []
        self._codecs = {P.ID_TEMPS: P.codec("NODE_TEMPS"), P.ID_STATUS: P.codec("NODE_STATUS")}
        self._safe_seen = False
        self._psi_warned = False

    def chamber_temperature(self, asked_c: float) -> float | None:
        """The chamber temperature the node measured (its two chamber thermocouples, median
        over the run), and a warning when it differs from the one asked for by more than
        TEMPERATURE_TOLERANCE_C. Decision: the run keeps the temperature asked for as its
        label (``run.temperature_c``) and says what was measured beside it
        (``run.measured_temperature_c``): a campaign's cases stay grouped by what they
        asked for, and a board whose chamber is elsewhere is said to be."""
        if not self.temps:
            return None
        measured = sorted((t[1] + t[2]) / 2 for t in self.temps)[len(self.temps) // 2]
        if abs(measured - asked_c) > TEMPERATURE_TOLERANCE_C:
            self.warn(self.temps[-1][0], f"the node's chamber thermocouples read {measured:.1f} °C, not the "
                                         f"{asked_c:g} °C asked for (--temperature): the run is labelled with what "
                                         "was asked")
        return float(measured)

    def on_frame(self, msg) -> None:
        codec = self._codecs[msg.arbitration_id]
        if len(msg.data) != codec.length or not codec.crc_ok(msg.data):
            self.stats.bad_crc += 1
            return
        v = codec.decode(bytes(msg.data))
        if msg.arbitration_id == P.ID_TEMPS:
            self._temps(msg.timestamp, v)
        else:
            self._status(msg.timestamp, v)

    def _temps(self, t: float, v: dict) -> None:
        self.records.apply([("temps", t, v["ChamberTc1"], v["ChamberTc2"], v["InternalTc"])])
        self.temps.append((t, v["ChamberTc1"], v["ChamberTc2"], v["InternalTc"]))
        if self.ctrl is None:
            return
        self.ctrl.set_temperature(v["InternalTc"])
        if self.scheduled and not self._psi_warned and self.model.psi_extrapolated(v["InternalTc"]):
            self._psi_warned = True
            lo, hi = self.model.psi_range()
            at = f"{lo:g} °C" if lo == hi else f"{lo:g}..{hi:g} °C"
            self.warn(t, f"the scheduled observer's psi at {v['InternalTc']:.1f} °C is outside the model's "
                         f"identified {at} (±{PSI_MARGIN_C:g}): held at {self.model.psi_at(v['InternalTc']):.4f}; "
                         "identify at this temperature")

    def _status(self, t: float, v: dict) -> None:
        self.status = v
        if v["State"] == P.STATE_SAFE and not self._safe_seen:
            self._safe_seen = True
            reason = P.SAFE_REASONS.get(v["SafeReason"], v["SafeReason"])
            self.events.append((t, f"node in SAFE state ({reason})", "ERROR"))
