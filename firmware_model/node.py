"""The virtual amplifier/sensor node: what the board's firmware does around the physics.

State machine::

    boot --(first service)--> ready --START--> running --STOP--> ready
                                                  |  watchdog / fault
                                                  v
                                                safe --RESET--> ready

* In ``ready`` and ``safe`` every channel is at 0 V whatever is commanded.
* In ``running`` each valid BENCH_CMD refreshes the watchdog and sets the channel
  codes; channels whose enable bit is clear are 0 V; every channel is clamped to
  0-100 V on its DAC code: a code above ``code_limit`` (the highest the amplifier turns
  into at most 100 V; 65535 with the default electronics) is limited to it and sets
  Clamped. (It was a clamp of the volts after the DAC/amplifier model, which gives the
  same volts for every 16-bit code with the default electronics; on codes is what the C
  firmware, firmware/pz_node.c, can do with integers, and both do the same.)
* Watchdog: ``watchdog_periods`` sample periods without a valid command put the node
  in ``safe`` (SafeReason watchdog). In real time the periods are the node's clock;
  in lock-step a period is one received command frame, so a run of invalid or stale
  commands trips it. Lock-step has a second, wall-clock watchdog: ``lockstep_timeout_s``
  (NODE_CONTROL LockstepTimeout) without a valid command while running also means
  safe, so a bench that stops sending altogether is caught although no sample passes
  (``poll()``; the node process calls it between frames).
* End-to-end protection (DBC version 2). A BENCH_CMD or NODE_CONTROL whose Crc does not
  match is dropped and counted (``bad.crc``): random payloads never reach the DAC.
  Freshness of BENCH_CMD by its alive counter: a counter 1..``MAX_COUNTER_DELTA`` ahead
  of the last applied one is applied (a jump over lost commands is counted as a counter
  fault); a repeat (delta 0) is stale and ignored; anything else (a replay of an older
  frame, delta 16..255) is refused and counted. Resynchronisation: after a long outage
  the bench's counter may lie outside the window for good, so ``RESYNC_FRAMES``
  consecutive refused commands whose counters follow each other by +1 are taken as the
  bench's new sequence and the last of them is applied. (An 8-bit counter cannot tell a
  replay of exactly 256k periods ago, nor a replayed run of three consecutive frames,
  from the real sequence: E2E protection is against faults, not attacks.)
* Bad frames are counted per class -- unknown id (and error frames), wrong length (or
  not CAN FD, or a remote frame), CRC, counter fault, out-of-range value, wrong state --
  and never raise: ``handle()`` catches nothing because nothing in it can raise on frame
  contents (property-tested).

Clocks: in lock-step the node advances exactly one sample per BENCH_CMD received while
running and answers with NODE_SENSOR; on the real-time clock ``firmware_model.runner``
calls ``tick()`` at every sample instant (2.5 kHz) and each tick samples and sends
NODE_SENSOR. The frames are the same. NODE_SENSOR's Counter is the counter of the
command the node *held* over the period that ended at that sample, so the bench knows
what was really applied (a late or lost command shows as the previous counter).

The node has no threads and no locks: in process the bench calls it; as its own
process ``firmware_model.runner`` runs it in one thread (frames, timer, simulation
channel).

Ground truth (true faults, temperature, psi) never goes into board frames; it is read
through ``SimPort`` (in process) or the simulation channel of ``simserver.py``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import can
import numpy as np
from numba import njit

from . import protocol as P
from .chamber import Chamber
from .params import N_CHANNELS, NodeConfig
from .physics import DPSAPlant

CHAMBER_EVERY = 25  # samples between chamber updates (10 ms)
EXTREMUM_HYSTERESIS_UM = 0.02  # "at the next max/min": peak detector hysteresis (µm)
EXTREMUM_FILTER_S = 0.001      # and its low-pass time constant
MAX_COUNTER_DELTA = 15   # freshness window of the alive counter (see module doc)
RESYNC_FRAMES = 3        # consecutive in-sequence refused commands that resynchronise
DEFAULT_LOCKSTEP_TIMEOUT_S = 1.0
#: Simulation-channel limits (SimPort): every request is checked against them.
MAX_FAST_FORWARD_S = 48 * 3600.0
FAST_FORWARD_SLICE_S = 600.0
MAX_NOISE_UM = 1.0
MAX_FAULT_TIME_S = 1e6
TEMPERATURE_RANGE_C = (-40.0, 150.0)
_ENABLE_BITS = np.array([[(m >> i) & 1 for i in range(N_CHANNELS)] for m in range(256)], dtype=float)


def _temp(t: float) -> float:
    """A thermocouple reading as NODE_TEMPS carries it: 0.01 °C, inside the DBC's -50..250 °C
    (a reading that is not a number goes as 0). Rounded as numpy rounds a float64 to two
    decimals, rint(t * 100) / 100, which is what the node did while the chamber's readings
    were numpy scalars (decision: kept, so every TEMPS frame stays the same; Python's
    ``round(t, 2)`` rounds the exact decimal value and can differ in the last digit; the
    readings are plain floats now, 5x cheaper; tested against numpy's rounding)."""
    return min(max(round(t * 100.0) / 100.0, -50.0), 250.0) if math.isfinite(t) else 0.0


def code_limit(el) -> int:
    """The highest DAC code whose channel output (code x V per code) is at most
    ``channel_max_v``: the 0-100 V clamp, on codes, as the C firmware does it (pz_node.c)."""
    scale = el.dac_full_scale_v * el.amplifier_gain / el.dac_max_code
    c = min(el.dac_max_code, int(el.channel_max_v / scale))
    while c > 0 and c * scale > el.channel_max_v:
        c -= 1
    while c < el.dac_max_code and (c + 1) * scale <= el.channel_max_v:
        c += 1
    return c


@njit("boolean(int64[::1], float64[::1], int64, float64[::1])", cache=True, nogil=True)
def _dac_to_channels(codes, row, limit, out):  # pragma: no cover - compiled
    """DAC code (at most ``limit``: see code_limit) x V per code (0 where the enable bit is
    clear) -> volts, never below 0 or above the clamp (even a corrupt code register cannot
    drive a channel outside it). Returns whether an enabled channel was asked for more."""
    clamped = False
    for c in range(codes.shape[0]):
        code = codes[c]
        if code > limit and row[c] > 0.0:
            code = limit
            clamped = True
        v = code * row[c]
        out[c] = v if v > 0.0 else 0.0
    return clamped


@dataclass
class BadFrameCounters:
    unknown_id: int = 0
    wrong_length: int = 0
    crc: int = 0
    counter: int = 0
    out_of_range: int = 0
    wrong_state: int = 0
    error_frames: int = 0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class PendingFault:
    channel: int
    mode: str          # "now", "time", "max", "min"
    t_s: float = 0.0   # arm time (mode time: the fault time)
    extremum: float | None = None


@dataclass
class GroundTruth:
    faults: list = field(default_factory=list)  # {"layer", "channel", "t_fault_s", "sample"}


class VirtualNode:
    """Firmware model on a python-can bus. ``bus`` may be None for pure unit tests.

    ``wall`` is the wall clock of the lock-step watchdog (injectable for tests). The
    firmware here is Python; ``CNode`` is the same node with the C firmware."""

    firmware = "python"

    def __init__(self, bus: can.BusABC | None, *, config: NodeConfig | None = None, seed: int = 0,
                 clock: str = "lockstep", temperature_c: float = 22.0, wall=time.monotonic):
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock: expected 'lockstep' or 'realtime', got {clock!r}")
        self.cfg = config or NodeConfig()
        self.bus = bus
        self.clock = clock
        self.wall = wall
        self.rng = np.random.default_rng(seed)
        el = self.cfg.electronics
        self.el = el
        self.plant = DPSAPlant(self.cfg.plant, el.ts, np.random.default_rng(self.rng.integers(2**63)))
        self.chamber = Chamber(self.cfg.chamber, np.random.default_rng(self.rng.integers(2**63)))
        self.chamber.soak_at(temperature_c)
        self.plant.temperature_c = temperature_c
        self.volts = np.zeros(N_CHANNELS)
        self.clock_slips = 0     # real time: sample instants the timer missed (set by the runner)
        self.timer_report = None  # the runner's timer figures (a callable), for ``SimPort.truth``
        self.pending_faults: list[PendingFault] = []
        self._arm_t = float("-inf")   # earliest time a pending fault can fire or must be watched
        self.truth = GroundTruth()
        self._x_filt = 0.0  # 1 ms low-pass of the true displacement (fault peak detector)
        self._filt_a = 1.0 - float(np.exp(-el.ts / EXTREMUM_FILTER_S))
        self._dac_scale = el.dac_full_scale_v * el.amplifier_gain / el.dac_max_code
        self._to_adc = el.adc_function()     # el.um_to_adc, bound once
        self._chamber_dt = CHAMBER_EVERY * el.ts
        self._code_limit = code_limit(el)
        self._status_every = self.cfg.status_every
        self._init_firmware()

    def _init_firmware(self) -> None:
        """The firmware's own state (the C node keeps it in pz_node instead)."""
        self.state = P.STATE_BOOT
        self.safe_reason = P.SAFE_NONE
        self.watchdog_periods = self.cfg.watchdog_periods
        self.lockstep_timeout_s = DEFAULT_LOCKSTEP_TIMEOUT_S
        self.watchdog_trips = 0
        self.bad = BadFrameCounters()
        self.sample = 0
        #: the Sample number of the run's first reading (run time 0): fault times, armed and
        #: reported, are run times, (sample - run_origin) / 2.5 kHz, as the bench counts them
        self.run_origin = 0
        self.codes = np.zeros(N_CHANNELS, dtype=np.int64)
        self.enable = 0
        self.last_counter: int | None = None
        self._resync: tuple[int, int] | None = None   # (last refused counter, run length)
        self.since_valid = 0
        self._valid_at = self.wall()
        self.cmd_counter = 0
        self.cmd_fresh = False
        self.late = False
        self.clamped = False
        self.late_commands = 0   # real time: samples with no new command (the previous one held)
        self._scale_by_mask = _ENABLE_BITS * self._dac_scale  # enable mask -> per-channel V/code
        self._sensor = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS)
        self._sensor_pack = self._sensor.raw_pack
        self._row_mask, self._row = 0, self._scale_by_mask[0]
        self._cmd = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)
        self._cmd_unpack = self._cmd.raw_unpack
        self._control = P.codec("NODE_CONTROL")
        self._status = P.codec("NODE_STATUS")
        self._temps = P.codec("NODE_TEMPS")
        self.sent = 0

    # -- frames in ------------------------------------------------------------------
    def handle(self, msg: can.Message) -> None:
        """Process one received frame. Never raises on frame contents."""
        if msg.is_error_frame:
            self.bad.error_frames += 1
            return
        if msg.is_extended_id:
            self.bad.unknown_id += 1
            return
        fid = msg.arbitration_id
        if fid == P.ID_CMD:
            self._on_cmd(msg)
        elif fid == P.ID_CONTROL:
            self._on_control(msg)
        else:
            self.bad.unknown_id += 1

    def _check_len(self, msg: can.Message, codec: P.FastCodec) -> bool:
        if msg.is_remote_frame or not msg.is_fd or len(msg.data) != codec.length:
            self.bad.wrong_length += 1
            return False
        return True

    def _on_control(self, msg: can.Message) -> None:
        if not self._check_len(msg, self._control):
            return
        if not self._control.crc_ok(msg.data):
            self.bad.crc += 1
            return
        v = self._control.decode(bytes(msg.data))
        req, wd, lt = v["Request"], v["WatchdogPeriods"], v["LockstepTimeout"]
        chamber = self.cfg.chamber
        if req > P.REQ_RESET or wd == 0 or lt <= 0 or (v["SetpointValid"] and not
                                                       chamber.setpoint_min_c <= v["ChamberSetpoint"] <= chamber.setpoint_max_c):
            self.bad.out_of_range += 1
            return
        self.watchdog_periods = wd
        self.lockstep_timeout_s = lt
        if v["SetpointValid"]:
            self.chamber.set_setpoint(v["ChamberSetpoint"])
        changed = False
        if req == P.REQ_START and self.state == P.STATE_READY:
            self.state, changed = P.STATE_RUNNING, True
            # the run's first reading: in lock-step the one sent now, in real time the next
            # tick's. A real-time node samples from boot, so counting fault times from its
            # boot put a run's breakdowns (and their ground truth) seconds early (issue 12)
            self.run_origin = self.sample + (1 if self.clock == "realtime" else 0)
            self.since_valid = 0
            self._valid_at = self.wall()
            self.last_counter = None
            self._resync = None
        elif req == P.REQ_STOP and self.state == P.STATE_RUNNING:
            self._to_zero()
            self.state, changed = P.STATE_READY, True
        elif req == P.REQ_RESET and self.state == P.STATE_SAFE:
            self.state, changed = P.STATE_READY, True
            self.safe_reason = P.SAFE_NONE
        elif req != P.REQ_NONE:
            self.bad.wrong_state += 1
        if changed:
            self.send_status()
            if self.state == P.STATE_RUNNING:
                self.send_temps()   # the bench has the temperatures from the run's first sample
            if self.state == P.STATE_RUNNING and self.clock == "lockstep":
                # lock-step: sample 0 of the run, the bench's first measurement. In real time
                # the next tick brings it (an extra frame here would repeat a sample number).
                self.send_sensor()

    def _fresh(self, c: int) -> bool:
        """The alive-counter freshness check of the module doc; counts what it refuses."""
        last = self.last_counter
        if last is None:
            return True
        d = (c - last) & 0xFF
        if d == 1:
            self._resync = None
            return True
        self.bad.counter += 1
        if d == 0:
            return False   # stale repeat
        if d <= MAX_COUNTER_DELTA:
            self._resync = None
            return True    # the freshest command, after lost ones
        rs = self._resync
        run = rs[1] + 1 if rs is not None and c == (rs[0] + 1) & 0xFF else 1
        if run >= RESYNC_FRAMES:
            self._resync = None
            return True    # the bench's new sequence
        self._resync = (c, run)
        return False

    def _on_cmd(self, msg: can.Message) -> None:
        """A BENCH_CMD; in lock-step it advances one sample."""
        v = self._cmd_unpack(msg.data) if self._check_len(msg, self._cmd) else False
        valid = False
        if v is None:
            self.bad.crc += 1
        elif v and self._fresh(v[0]):
            if self.state == P.STATE_RUNNING:
                valid = True
                self.last_counter = self.cmd_counter = v[0]
                self.enable = v[1]
                self.codes[:] = v[2:2 + N_CHANNELS]
                self.since_valid = 0
                self._valid_at = self.wall()
                self.cmd_fresh = True
            else:
                self.bad.wrong_state += 1
        if self.clock == "lockstep" and self.state in (P.STATE_RUNNING, P.STATE_SAFE):
            if not valid and not self.cmd_fresh:
                self.since_valid += 1
            self.tick()

    def poll(self) -> None:
        """Lock-step wall-clock watchdog: a running node that has had no valid command for
        ``lockstep_timeout_s`` of wall time goes to safe. Call between frames."""
        if (self.clock == "lockstep" and self.state == P.STATE_RUNNING
                and self.wall() - self._valid_at > self.lockstep_timeout_s):
            self._trip()

    def _trip(self) -> None:
        self.state = P.STATE_SAFE
        self.safe_reason = P.SAFE_WATCHDOG
        self.watchdog_trips += 1
        self._to_zero()
        self.send_status()

    # -- sampling -----------------------------------------------------------------
    def _to_zero(self) -> None:
        self.codes[:] = 0
        self.enable = 0

    def channel_volts(self) -> np.ndarray:
        """DAC -> amplifier -> clamp, per channel; disabled channels at 0 V."""
        if self.state != P.STATE_RUNNING:
            self.volts[:] = 0.0
            self.clamped = False
            return self.volts
        # DAC x amplifier x enable, then the clamp, always (compiled: _dac_to_channels)
        if self.enable != self._row_mask:   # the per-channel V/code row of this enable mask
            self._row_mask, self._row = self.enable, self._scale_by_mask[self.enable]
        self.clamped = _dac_to_channels(self.codes, self._row, self._code_limit, self.volts)
        return self.volts

    def tick(self) -> None:
        """One sample period: watchdog, hold the channel voltages, sample the sensor."""
        state = self.state
        if state == P.STATE_BOOT:
            return
        if state == P.STATE_RUNNING:
            if self.clock == "realtime":
                self.late = not self.cmd_fresh
                if self.late:
                    self.since_valid += 1
                    self.late_commands += 1
            if self.since_valid > self.watchdog_periods:
                self._trip()
        self.cmd_fresh = False
        volts = self.channel_volts()
        sample = self.sample
        if sample % CHAMBER_EVERY == 0:
            self.plant.temperature_c = self.chamber.step(self._chamber_dt)
        if self.pending_faults:
            self._fault_triggers()
        x, reading = self.plant.step_measure(volts)   # volts: the node's own 8-float64 buffer
        self._x_filt += (x - self._x_filt) * self._filt_a
        self.sample = sample = sample + 1
        self.send_sensor(reading)
        if sample % self._status_every == 0:
            self.send_status()
            self.send_temps()

    def add_fault(self, fault: "PendingFault") -> None:
        """Queue a fault for ``_fault_triggers`` (the simulation port's way in)."""
        self.pending_faults.append(fault)
        self._arm_t = float("-inf")   # look at it on the next sample

    def _fault_triggers(self) -> None:
        if not self.pending_faults:
            return
        t = (self.sample - self.run_origin) * self.el.ts    # run time (see run_origin)
        if t < self._arm_t:   # no pending fault is armed yet: nothing to watch
            return
        # timed and extremum faults count run time, so they wait for the run; "now" does not
        running = self.state == P.STATE_RUNNING
        xf = self._x_filt
        keep = []
        for f in self.pending_faults:
            fire = False
            if f.mode == "now":
                fire = True
            elif not running:
                pass
            elif f.mode == "time" and t >= f.t_s - 1e-12:
                fire = True
            elif f.mode in ("max", "min") and t >= f.t_s:
                # peak detector with hysteresis on the low-passed true displacement: fire
                # once it has come back EXTREMUM_HYSTERESIS_UM from its running extremum
                # since arming. Closed loops feed sensor noise into the stack (±0.01 µm
                # sample to sample), which would fire a plain sign-change detector early.
                sgn = 1.0 if f.mode == "max" else -1.0
                f.extremum = xf if f.extremum is None else max(f.extremum * sgn, xf * sgn) * sgn
                fire = sgn * (f.extremum - xf) >= EXTREMUM_HYSTERESIS_UM
            if fire and self.plant.alive[f.channel]:
                self.plant.break_layer(f.channel)
                self.truth.faults.append({"layer": f.channel + 1, "channel": f.channel, "t_fault_s": t,
                                          "sample": self.sample, "mode": f.mode})
            elif not fire:
                keep.append(f)
        self.pending_faults = keep
        self._arm_t = min((f.t_s for f in keep), default=float("inf")) - 1e-12

    # -- frames out -----------------------------------------------------------------
    def _send(self, codec: P.FastCodec, values: dict) -> None:
        if self.bus is None:
            return
        msg = P.fd_frame(codec.frame_id, codec.encode(values))
        try:
            self.bus.send(msg)
            self.sent += 1
        except can.CanError:
            pass  # a full queue (or a bus-off) must not crash the node; the bench sees the gap

    def send_sensor(self, reading_um: float | None = None) -> None:
        """NODE_SENSOR with the sensor's reading (``reading_um``: the one the plant's
        ``step_measure`` has just taken; else the sensor is read now)."""
        if self.bus is None:
            return
        if reading_um is None:
            reading_um = self.plant.measure()
        # raw pack: every value is in its signal's range by construction (um_to_adc clamps)
        data = self._sensor_pack(self.cmd_counter, self.state, int(self.clamped), int(self.late),
                                 self._to_adc(reading_um), self.sample & 0xFFFFFFFF)
        try:
            self.bus.send(P.fd_frame(P.ID_SENSOR, data))
            self.sent += 1
        except can.CanError:
            pass  # a full queue (or a bus-off) must not crash the node; the bench sees the gap

    def send_status(self) -> None:
        cap = 0xFFFF
        bad = self.bad
        self._send(self._status, {
            "State": self.state, "SafeReason": self.safe_reason,
            **P.enable_bits(self.enable if self.state == P.STATE_RUNNING else 0, "Applied"),
            "WatchdogTrips": min(self.watchdog_trips, 255),
            "BadUnknownId": min(bad.unknown_id + bad.error_frames, cap), "BadLength": min(bad.wrong_length, cap),
            "BadCounter": min(bad.counter, cap), "BadRange": min(bad.out_of_range, cap),
            "Uptime": self.sample & 0xFFFFFFFF, "BadCrc": min(bad.crc, cap),
            "LateCommands": min(self.late_commands, cap), "ClockSlips": min(self.clock_slips, cap)})

    def send_temps(self) -> None:
        t1, t2, ti = self.chamber.readings()
        self._send(self._temps, {"ChamberTc1": _temp(t1), "ChamberTc2": _temp(t2), "InternalTc": _temp(ti),
                                 "HeaterDuty": int(round(self.chamber.heater_duty * 100))})

    # -- running ----------------------------------------------------------------------
    def boot(self) -> None:
        if self.state == P.STATE_BOOT:
            self.state = P.STATE_READY
            self.send_status()
            self.send_temps()

    def service(self, timeout: float = 0.0, *, until_cmd: bool = False) -> int:
        """Handle the frames waiting on the bus (lock-step pump). Returns the count.

        ``until_cmd``: return right after a BENCH_CMD (the frame that advances the
        lock-step clock), leaving later frames queued for the next call. The bench
        pumps once per command, so nothing waits longer, and the empty poll that ends
        the drain is saved on every period."""
        if self.state == P.STATE_BOOT:
            self.boot()
        recv, handle = self.bus.recv, self.handle     # bound once: the lock-step pump runs this every period
        n = 0
        msg = recv(timeout)
        while msg is not None:
            handle(msg)
            n += 1
            if until_cmd and msg.arbitration_id == P.ID_CMD:
                break
            msg = recv(0.0)
        return n

    def pump(self) -> int:
        """The in-process lock-step pump: ``service(until_cmd=True)``."""
        return self.service(until_cmd=True)

    def sim(self) -> "SimPort":
        return SimPort(self)


try:
    from . import _pzfw
except ImportError as _e:   # not built (no compiler at install): the Python firmware only
    _pzfw = None
    C_MISSING = (f"the C firmware is not built "
                 f"({'no C compiler at install?' if isinstance(_e, ModuleNotFoundError) else _e}); "
                 "reinstall with a C compiler (pip install -e .)")
else:
    C_MISSING = None

FIRMWARES = ("c", "python")
_SAID_FALLBACK = False


def default_firmware() -> str:
    """'c' when the C firmware is built, else 'python'."""
    return "c" if _pzfw is not None else "python"


def node_class(firmware: str | None = None) -> type["VirtualNode"]:
    """The node class of a firmware ('c', 'python'; None: ``default_firmware()``)."""
    global _SAID_FALLBACK
    if firmware is None and _pzfw is None and not _SAID_FALLBACK:
        _SAID_FALLBACK = True     # once per process (a campaign's worker runs many cases)
        import sys
        print(f"hil: note: {C_MISSING}; the node runs its Python firmware", file=sys.stderr)
    firmware = default_firmware() if firmware is None else firmware
    if firmware == "python":
        return VirtualNode
    if firmware == "c":
        if _pzfw is None:
            raise ValueError(f"--firmware c: {C_MISSING}")
        return CNode
    raise ValueError(f"--firmware: expected one of {', '.join(FIRMWARES)}, got {firmware!r}")


class CNode(VirtualNode):
    """The node with the board's firmware in C (``firmware/pz_node.c``, through the
    extension ``_pzfw``): E2E checks, counters, watchdogs, state machine, DAC clamp and
    every frame it sends are the C's. What stays Python is the board's hardware, which
    the C reaches through its HAL (``firmware/pz_hal.h``): the amplifier (code x V per
    code), the plant and its ADC, the chamber and its thermocouples, and the simulator
    around them (fault triggers, ground truth, the simulation channel). Attributes of the
    firmware's state read the C struct (``bad`` is a snapshot)."""

    firmware = "c"

    def _init_firmware(self) -> None:
        temps = P.codec("NODE_TEMPS")
        self._t_scale = {s.name: s.scale for s in temps.signals}
        sp = next(sg for sg in P.codec("NODE_CONTROL").signals if sg.name == "ChamberSetpoint")
        self._sp_scale, self._sp_offset = sp.scale, sp.offset
        ch = self.cfg.chamber
        # the setpoint range as raw values: exactly the raws whose value lies inside it
        lo = next(r for r in range(int(ch.setpoint_min_c / sp.scale) - 2, 1 << 15) if r * sp.scale >= ch.setpoint_min_c)
        hi = next(r for r in range(int(ch.setpoint_max_c / sp.scale) + 2, -(1 << 15), -1)
                  if r * sp.scale <= ch.setpoint_max_c)
        self._fw = _pzfw.Firmware(
            clock=1 if self.clock == "realtime" else 0, watchdog_periods=self.cfg.watchdog_periods,
            lockstep_timeout_cs=int(round(DEFAULT_LOCKSTEP_TIMEOUT_S * 100)), status_every=self.cfg.status_every,
            code_limit=code_limit(self.el), setpoint_min_cc=lo, setpoint_max_cc=hi, v_per_code=self._dac_scale,
            volts=self.volts, send=None if self.bus is None else self._send_frame, step=self._step,
            measure=self._measure, temps=self._read_temps, heater=self._heater)
        fw = self._fw
        self._frame, self._message, self._tick = fw.frame, fw.message, fw.tick
        self._send_fd = getattr(self.bus, "send_fd", None)

    # -- the HAL's Python half ------------------------------------------------------------
    def _send_frame(self, frame_id: int, data: bytes) -> bool:
        try:
            send_fd = self._send_fd
            if send_fd is not None:
                send_fd(frame_id, data)     # hil-local: the receivers' frames built from the bytes
            else:
                self.bus.send(P.fd_frame(frame_id, data))
            return True
        except can.CanError:
            return False   # a full queue (or a bus-off) must not crash the node; the bench sees the gap

    def _step(self) -> int:
        """One sample period of the hardware on the volts the DAC holds: chamber, fault
        triggers, plant; the ADC code of the reading at its end (the C's pz_hal_adc_read)."""
        if self._fw.sample % CHAMBER_EVERY == 0:
            self.plant.temperature_c = self.chamber.step(self._chamber_dt)
        if self.pending_faults:
            self._fault_triggers()
        x, reading = self.plant.step_measure(self.volts)
        self._x_filt += (x - self._x_filt) * self._filt_a
        return self._to_adc(reading)

    def _measure(self) -> int:
        # as the Python node: without a bus no frame is sent, so the sensor is not read
        return self._to_adc(self.plant.measure()) if self.bus is not None else 0

    def _read_temps(self) -> tuple[int, int, int, int]:
        """The thermocouples as NODE_TEMPS raws, rounded as the Python node encodes them."""
        t1, t2, ti = self.chamber.readings()
        k = self._t_scale
        return (int(round(_temp(t1) / k["ChamberTc1"])), int(round(_temp(t2) / k["ChamberTc2"])),
                int(round(_temp(ti) / k["InternalTc"])), int(round(self.chamber.heater_duty * 100)))

    def _heater(self, raw: int) -> None:
        self.chamber.set_setpoint(raw * self._sp_scale + self._sp_offset)

    # -- the firmware's entry points ------------------------------------------------------
    def handle(self, msg: can.Message) -> None:
        """Process one received frame (pz_on_frame) at the wall clock's whole microsecond
        (``_now_us``; the C takes the flags and the time from the message and the float).
        Never raises on frame contents."""
        self._message(msg, self.wall())

    def poll(self) -> None:
        self._fw.poll(self._now_us())

    def _now_us(self) -> int:
        """The wall clock in whole microseconds (the C firmware's time; never negative)."""
        t = int(self.wall() * 1e6)
        return t if t > 0 else 0

    def tick(self) -> None:
        self._tick()

    def boot(self) -> None:
        self._fw.boot()

    def channel_volts(self) -> np.ndarray:
        """The volts the DAC holds (written at the last sample)."""
        return self.volts

    def send_sensor(self, reading_um=None) -> None:
        raise NotImplementedError("the C firmware sends its own frames")

    send_status = send_temps = send_sensor

    # -- the firmware's state, read from the C ---------------------------------------------
    state = property(lambda self: self._fw.state)
    safe_reason = property(lambda self: self._fw.safe_reason)
    watchdog_periods = property(lambda self: self._fw.watchdog_periods)
    lockstep_timeout_s = property(lambda self: self._fw.lockstep_timeout_cs * 0.01)
    watchdog_trips = property(lambda self: self._fw.watchdog_trips)
    bad = property(lambda self: BadFrameCounters(*self._fw.bad))
    run_origin = property(lambda self: self._fw.run_origin)
    codes = property(lambda self: np.array(self._fw.codes, dtype=np.int64))
    enable = property(lambda self: self._fw.enable)
    last_counter = property(lambda self: self._fw.last_counter)
    _resync = property(lambda self: self._fw.resync)
    since_valid = property(lambda self: self._fw.since_valid)
    cmd_counter = property(lambda self: self._fw.cmd_counter)
    cmd_fresh = property(lambda self: bool(self._fw.cmd_fresh))
    late = property(lambda self: bool(self._fw.late))
    clamped = property(lambda self: bool(self._fw.clamped))
    late_commands = property(lambda self: self._fw.late_commands)
    sent = property(lambda self: self._fw.sent)

    @property
    def sample(self) -> int:
        return self._fw.sample

    @sample.setter
    def sample(self, v: int) -> None:
        self._fw.sample = v

    @property
    def clock_slips(self) -> int:
        return self._fw.clock_slips if hasattr(self, "_fw") else 0

    @clock_slips.setter
    def clock_slips(self, v: int) -> None:
        if hasattr(self, "_fw"):
            self._fw.clock_slips = v


class SimRequestError(ValueError):
    """A simulation-channel request with a bad value (names the field and what was expected)."""


def _finite(name: str, v, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SimRequestError(f"{name}: expected a finite number, got {v!r}")
    if not lo <= v <= hi:
        raise SimRequestError(f"{name}: expected {lo:g}..{hi:g}, got {v!r}")
    return float(v)


class SimPort:
    """Fault-injection port and ground truth, separate from the board protocol (a fault
    insertion unit and the simulator's own knowledge). Every request is checked (finite
    numbers in range, known names) and refused with ``SimRequestError`` before it
    changes anything; none can stop the node's clock or switch off its watchdog."""

    def __init__(self, node: VirtualNode):
        self.node = node

    def break_layer(self, layer: int, *, at_s: float | None = None, when: str = "now") -> None:
        """Break layer ``layer`` (1..8): now, at time ``at_s``, or at the next maximum
        ('max') / minimum ('min') of displacement after ``at_s``."""
        if isinstance(layer, bool) or not isinstance(layer, int) or not 1 <= layer <= N_CHANNELS:
            raise SimRequestError(f"layer: expected an integer 1..{N_CHANNELS}, got {layer!r}")
        if when not in ("now", "time", "max", "min"):
            raise SimRequestError(f"when: expected 'now', 'time', 'max' or 'min', got {when!r}")
        if when == "time" and at_s is None:
            raise SimRequestError("at_s: expected a time in seconds for when='time'")
        # checked whenever given, also where it is not used (when='now'): a NaN is never 'ok'
        t = _finite("at_s", 0.0 if at_s is None else at_s, 0.0, MAX_FAULT_TIME_S)
        if when == "now":
            self.node.add_fault(PendingFault(layer - 1, "now"))
        else:
            self.node.add_fault(PendingFault(layer - 1, when, t))

    def set_temperature(self, temp_c: float) -> None:
        """The chamber has soaked at temp_c (instant; for a realistic soak use the
        setpoint and fast_forward)."""
        temp_c = _finite("temp_c", temp_c, *TEMPERATURE_RANGE_C)
        n = self.node
        n.chamber.soak_at(temp_c)
        n.plant.temperature_c = temp_c
        n.plant._prev_temp = temp_c
        n.plant.x_thermal = 0.0  # sensor zeroed after the soak

    def fast_forward(self, seconds: float, *, slice_s: float = FAST_FORWARD_SLICE_S, between=None) -> None:
        """Lock-step only: advance an idle soak (channels off) by ``seconds`` (at most
        MAX_FAST_FORWARD_S), in slices of ``slice_s``; ``between()`` is called after each
        slice (the node process services its frames there)."""
        seconds = _finite("seconds", seconds, 0.0, MAX_FAST_FORWARD_S)
        n = self.node
        if n.clock != "lockstep":
            raise SimRequestError("fast_forward: only available on the lock-step clock")
        if n.state == P.STATE_RUNNING:
            raise SimRequestError("fast_forward: the node is running; stop it first (channels must be idle)")
        left = seconds
        while left > 0:
            dt = min(left, slice_s)
            n.plant.advance_idle(dt, n.chamber.step)
            n.sample += int(round(dt / n.el.ts))
            left -= dt
            if between is not None:
                between()

    def set_noise(self, noise_um: float | None = None, disturbance_um: float | None = None) -> None:
        n = self.node
        noise = None if noise_um is None else _finite("noise_um", noise_um, 0.0, MAX_NOISE_UM)
        dist = None if disturbance_um is None else _finite("disturbance_um", disturbance_um, 0.0, MAX_NOISE_UM)
        if noise is not None:
            n.plant.noise_um = noise
        if dist is not None:
            n.plant.set_disturbance(dist)

    def truth(self) -> dict:
        n = self.node
        return {"faults": [dict(f) for f in n.truth.faults],
                "temperature_c": n.plant.temperature_c, "psi": n.plant.psi,
                "alive": [int(a) for a in n.plant.alive], "displacement_um": n.plant.displacement_um,
                "sample": n.sample, "bad_frames": n.bad.as_dict(), "watchdog_trips": n.watchdog_trips,
                "late_commands": n.late_commands, "clock_slips": n.clock_slips,
                "timer": n.timer_report() if n.timer_report else None, "state": P.STATE_NAMES[n.state],
                "firmware": n.firmware}
