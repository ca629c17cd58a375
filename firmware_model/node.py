"""The virtual amplifier/sensor node: what the board's firmware does around the physics.

State machine::

    boot --(first service)--> ready --START--> running --STOP--> ready
                                                  |  watchdog / fault
                                                  v
                                                safe --RESET--> ready

* In ``ready`` and ``safe`` every channel is at 0 V whatever is commanded.
* In ``running`` each valid BENCH_CMD refreshes the watchdog and sets the channel
  codes; channels whose enable bit is clear are 0 V; every channel is clamped to
  0-100 V after the DAC/amplifier model.
* Watchdog: ``watchdog_periods`` sample periods without a valid command put the node
  in ``safe`` (SafeReason watchdog). In real time the periods are the node's clock;
  in lock-step a period is one received command frame, so a run of invalid or stale
  commands trips it.
* Alive counter: a command whose counter repeats the last one is stale and ignored
  (counted as a counter fault); one that skips values is applied (it is the freshest
  command) and counted.
* Bad frames are counted per class -- unknown id, wrong length (or not CAN FD, or a
  remote frame), counter fault, out-of-range value -- and never raise: ``handle()``
  catches nothing because nothing in it can raise on frame contents (property-tested).

Clocks: in lock-step the node advances exactly one sample per BENCH_CMD received while
running and answers with NODE_SENSOR; in real time ``RealtimeClock`` calls ``tick()``
every 1/2500 s and each tick samples and sends NODE_SENSOR. The frames are the same.

Ground truth (true faults, temperature, psi) never goes into board frames; it is read
through ``SimPort`` (in process) or the TCP simulation channel of ``simport.py``.
"""
from __future__ import annotations

import threading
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
_ENABLE_BITS = np.array([[(m >> i) & 1 for i in range(N_CHANNELS)] for m in range(256)], dtype=float)


@njit("boolean(int64[::1], float64[::1], float64, float64[::1])", cache=True, nogil=True)
def _dac_to_channels(codes, row, v_max, out):  # pragma: no cover - compiled
    """DAC code x (V per code, 0 where the enable bit is clear) -> volts, clamped to
    0..v_max always (even a corrupt code register cannot drive a channel outside it).
    Returns whether an enabled channel was asked for more than v_max."""
    clamped = False
    for c in range(codes.shape[0]):
        v = codes[c] * row[c]
        if v > v_max:
            v = v_max
            clamped = True
        elif not v > 0.0:
            v = 0.0
        out[c] = v
    return clamped


@dataclass
class BadFrameCounters:
    unknown_id: int = 0
    wrong_length: int = 0
    counter: int = 0
    out_of_range: int = 0
    wrong_state: int = 0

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
    """Firmware model on a python-can bus. ``bus`` may be None for pure unit tests."""

    def __init__(self, bus: can.BusABC | None, *, config: NodeConfig | None = None, seed: int = 0,
                 clock: str = "lockstep", temperature_c: float = 22.0):
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock: expected 'lockstep' or 'realtime', got {clock!r}")
        self.cfg = config or NodeConfig()
        self.bus = bus
        self.clock = clock
        self.rng = np.random.default_rng(seed)
        el = self.cfg.electronics
        self.el = el
        self.plant = DPSAPlant(self.cfg.plant, el.ts, np.random.default_rng(self.rng.integers(2**63)))
        self.chamber = Chamber(self.cfg.chamber, np.random.default_rng(self.rng.integers(2**63)))
        self.chamber.soak_at(temperature_c)
        self.plant.temperature_c = temperature_c
        self.state = P.STATE_BOOT
        self.safe_reason = P.SAFE_NONE
        self.watchdog_periods = self.cfg.watchdog_periods
        self.watchdog_trips = 0
        self.bad = BadFrameCounters()
        self.sample = 0
        self.codes = np.zeros(N_CHANNELS, dtype=np.int64)
        self.enable = 0
        self.volts = np.zeros(N_CHANNELS)
        self.last_counter: int | None = None
        self.since_valid = 0
        self.cmd_counter = 0
        self.cmd_fresh = False
        self.late = False
        self.clamped = False
        self.pending_faults: list[PendingFault] = []
        self._arm_t = float("-inf")   # earliest time a pending fault can fire or must be watched
        self.truth = GroundTruth()
        self._x_filt = 0.0  # 1 ms low-pass of the true displacement (fault peak detector)
        self._filt_a = 1.0 - float(np.exp(-el.ts / EXTREMUM_FILTER_S))
        self._dac_scale = el.dac_full_scale_v * el.amplifier_gain / el.dac_max_code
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
        # the per-sample path's constants, looked up once (tick runs 2500 times a second)
        self._v_max = float(el.channel_max_v)
        self._status_every = self.cfg.status_every
        self._lock = threading.RLock()

    # -- frames in ------------------------------------------------------------------
    def handle(self, msg: can.Message) -> None:
        """Process one received frame. Never raises on frame contents."""
        with self._lock:
            if msg.is_error_frame or msg.is_extended_id:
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
        v = self._control.decode(bytes(msg.data))
        req, wd = v["Request"], v["WatchdogPeriods"]
        if req > P.REQ_RESET or wd == 0 or (v["SetpointValid"] and not
                                              self.cfg.chamber.setpoint_min_c <= v["ChamberSetpoint"] <= self.cfg.chamber.setpoint_max_c):
            self.bad.out_of_range += 1
            return
        self.watchdog_periods = wd
        if v["SetpointValid"]:
            self.chamber.set_setpoint(v["ChamberSetpoint"])
        changed = False
        if req == P.REQ_START and self.state == P.STATE_READY:
            self.state, changed = P.STATE_RUNNING, True
            self.since_valid = 0
            self.last_counter = None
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
            if self.state == P.STATE_RUNNING and self.clock == "lockstep":
                # lock-step: sample 0 of the run, the bench's first measurement. In real time
                # the next tick brings it (an extra frame here would repeat a sample number).
                self.send_sensor()

    def _on_cmd(self, msg: can.Message) -> None:
        """A BENCH_CMD (lock held by ``handle``); in lock-step it advances one sample."""
        valid = self._check_len(msg, self._cmd)
        if valid:
            v = self._cmd_unpack(msg.data)   # (Counter, Enable, Dac1..Dac8), DBC order; length checked
            c = v[0]
            if self.last_counter is not None and c != (self.last_counter + 1) & 0xFF:
                self.bad.counter += 1
                if c == self.last_counter:
                    valid = False  # stale repeat
            if valid and self.state == P.STATE_RUNNING:
                self.last_counter = c
                self.cmd_counter = c
                self.enable = v[1]
                codes = v[2:2 + N_CHANNELS]
                self.codes[:] = codes
                self.since_valid = 0
                self.cmd_fresh = True
            elif valid:
                self.bad.wrong_state += 1
        if self.clock == "lockstep" and self.state in (P.STATE_RUNNING, P.STATE_SAFE):
            if not valid or not self.cmd_fresh:
                self.since_valid += 1
            self._tick()   # the lock is already held: handle() took it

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
        self.clamped = _dac_to_channels(self.codes, self._row, self._v_max, self.volts)
        return self.volts

    def tick(self) -> None:
        """One sample period: watchdog, hold the channel voltages, sample the sensor."""
        with self._lock:
            self._tick()

    def _tick(self) -> None:
        """``tick`` with the lock held (lock-step: from ``_on_cmd``, under ``handle``'s lock)."""
        state = self.state
        if state == P.STATE_BOOT:
            return
        if state == P.STATE_RUNNING:
            if self.clock == "realtime":
                if not self.cmd_fresh:
                    self.since_valid += 1
                    self.late = True
                else:
                    self.late = False
            if self.since_valid > self.watchdog_periods:
                self.state = P.STATE_SAFE
                self.safe_reason = P.SAFE_WATCHDOG
                self.watchdog_trips += 1
                self._to_zero()
                self.send_status()
        self.cmd_fresh = False
        volts = self.channel_volts()
        sample = self.sample
        if sample % CHAMBER_EVERY == 0:
            self.plant.temperature_c = self.chamber.step(CHAMBER_EVERY * self.el.ts)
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
        with self._lock:
            self.pending_faults.append(fault)
            self._arm_t = float("-inf")   # look at it on the next sample

    def _fault_triggers(self) -> None:
        if not self.pending_faults:
            return
        t = self.sample * self.el.ts
        if t < self._arm_t:   # no pending fault is armed yet: nothing to watch
            return
        xf = self._x_filt
        keep = []
        for f in self.pending_faults:
            fire = False
            if f.mode == "now" or (f.mode == "time" and t >= f.t_s - 1e-12):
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
            pass  # a full queue must not crash the node; the bench sees the missing sample

    def send_sensor(self, reading_um: float | None = None) -> None:
        """NODE_SENSOR with the sensor's reading (``reading_um``: the one the plant's
        ``step_measure`` has just taken; else the sensor is read now)."""
        if self.bus is None:
            return
        if reading_um is None:
            reading_um = self.plant.measure()
        # raw pack: every value is in its signal's range by construction (um_to_adc clamps)
        data = self._sensor_pack(self.cmd_counter, self.state, int(self.clamped), int(self.late),
                                 self.el.um_to_adc(reading_um),
                                 self.sample & 0xFFFFFFFF)
        try:
            self.bus.send(P.fd_frame(P.ID_SENSOR, data))
            self.sent += 1
        except can.CanError:
            pass  # a full queue must not crash the node; the bench sees the missing sample

    def send_status(self) -> None:
        cap = 0xFFFF
        self._send(self._status, {
            "State": self.state, "SafeReason": self.safe_reason,
            "EnableApplied": self.enable if self.state == P.STATE_RUNNING else 0,
            "WatchdogTrips": min(self.watchdog_trips, 255),
            "BadUnknownId": min(self.bad.unknown_id, cap), "BadLength": min(self.bad.wrong_length, cap),
            "BadCounter": min(self.bad.counter, cap), "BadRange": min(self.bad.out_of_range, cap),
            "Uptime": self.sample & 0xFFFFFFFF})

    def send_temps(self) -> None:
        t1, t2, ti = self.chamber.readings()
        clip = lambda t: min(max(round(t, 2), -50.0), 250.0)  # noqa: E731
        self._send(self._temps, {"ChamberTc1": clip(t1), "ChamberTc2": clip(t2), "InternalTc": clip(ti),
                                 "HeaterDuty": int(round(self.chamber.heater_duty * 100))})

    # -- running ----------------------------------------------------------------------
    def boot(self) -> None:
        with self._lock:
            if self.state == P.STATE_BOOT:
                self.state = P.STATE_READY
                self.send_status()
                self.send_temps()

    def service(self, timeout: float = 0.0, *, until_cmd: bool = False) -> int:
        """Handle the frames waiting on the bus (lock-step pump). Returns the count.

        ``until_cmd``: return right after a BENCH_CMD (the frame that advances the
        lock-step clock), leaving later frames queued for the next call. The bench
        pumps once per command, so nothing waits longer, and the empty poll that ends
        the drain (1.5 µs on the virtual bus) is saved on every period."""
        if self.state == P.STATE_BOOT:
            self.boot()
        n = 0
        msg = self.bus.recv(timeout)
        while msg is not None:
            self.handle(msg)
            n += 1
            if until_cmd and msg.arbitration_id == P.ID_CMD:
                break
            msg = self.bus.recv(0.0)
        return n

    def pump(self) -> int:
        """The in-process lock-step pump: ``service(until_cmd=True)``."""
        return self.service(until_cmd=True)

    def sim(self) -> "SimPort":
        return SimPort(self)


class SimPort:
    """Fault-injection port and ground truth, separate from the board protocol
    (a fault insertion unit and the simulator's own knowledge)."""

    def __init__(self, node: VirtualNode):
        self.node = node

    def break_layer(self, layer: int, *, at_s: float | None = None, when: str = "now") -> None:
        """Break layer ``layer`` (1..8): now, at time ``at_s``, or at the next maximum
        ('max') / minimum ('min') of displacement after ``at_s``."""
        if not 1 <= layer <= N_CHANNELS:
            raise ValueError(f"layer: expected 1..{N_CHANNELS}, got {layer}")
        if when not in ("now", "time", "max", "min"):
            raise ValueError(f"when: expected 'now', 'time', 'max' or 'min', got {when!r}")
        if when == "time" and at_s is None:
            raise ValueError("at_s: expected a time in seconds for when='time'")
        if when == "now":
            self.node.add_fault(PendingFault(layer - 1, "now"))
        else:
            self.node.add_fault(PendingFault(layer - 1, when, float(at_s or 0.0)))

    def set_temperature(self, temp_c: float) -> None:
        """The chamber has soaked at temp_c (instant; for a realistic soak use the
        setpoint and fast_forward)."""
        with self.node._lock:
            self.node.chamber.soak_at(temp_c)
            self.node.plant.temperature_c = temp_c
            self.node.plant._prev_temp = temp_c
            self.node.plant.x_thermal = 0.0  # sensor zeroed after the soak

    def fast_forward(self, seconds: float) -> None:
        """Lock-step only: advance an idle soak (channels off) by ``seconds``."""
        n = self.node
        if n.clock != "lockstep":
            raise ValueError("fast_forward: only available on the lock-step clock")
        if n.state == P.STATE_RUNNING:
            raise ValueError("fast_forward: the node is running; stop it first (channels must be idle)")
        with n._lock:
            n.plant.advance_idle(seconds, n.chamber.step)
            n.sample += int(round(seconds / n.el.ts))

    def set_noise(self, noise_um: float | None = None, disturbance_um: float | None = None) -> None:
        with self.node._lock:
            if noise_um is not None:
                if noise_um < 0:
                    raise ValueError(f"noise_um: expected >= 0, got {noise_um}")
                self.node.plant.noise_um = noise_um
            if disturbance_um is not None:
                self.node.plant.set_disturbance(disturbance_um)

    def truth(self) -> dict:
        n = self.node
        with n._lock:
            return {"faults": [dict(f) for f in n.truth.faults],
                    "temperature_c": n.plant.temperature_c, "psi": n.plant.psi,
                    "alive": [int(a) for a in n.plant.alive], "displacement_um": n.plant.displacement_um,
                    "sample": n.sample, "bad_frames": n.bad.as_dict(), "watchdog_trips": n.watchdog_trips,
                    "state": P.STATE_NAMES[n.state]}


class RealtimeClock:
    """Samples the node on its own clock (2.5 kHz) in a thread, like the board's timer.

    Frames are received in a second thread and handled as they come. Python cannot
    hold 400 µs perfectly; overruns are counted in ``overruns``.
    """

    def __init__(self, node: VirtualNode):
        if node.clock != "realtime":
            raise ValueError("RealtimeClock: the node must be built with clock='realtime'")
        self.node = node
        self.overruns = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._rx, daemon=True, name="node-rx"),
                         threading.Thread(target=self._timer, daemon=True, name="node-timer")]

    def start(self) -> "RealtimeClock":
        self.node.boot()
        for t in self._threads:
            t.start()
        return self

    def _rx(self) -> None:
        while not self._stop.is_set():
            msg = self.node.bus.recv(0.05)
            if msg is not None:
                self.node.handle(msg)

    def _timer(self) -> None:
        ts = self.node.el.ts
        nxt = time.perf_counter()
        while not self._stop.is_set():
            nxt += ts
            self.node.tick()
            delay = nxt - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -ts:
                self.overruns += 1
                nxt = time.perf_counter()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t.is_alive():
                t.join(timeout=2.0)
