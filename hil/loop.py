"""One bench run: closed loop (or open-loop drive) against the node, over CAN only.

Per period (lock-step clock, the default)::

    NODE_SENSOR  ->  decode ADC -> µm  ->  observers + controller  ->  BENCH_CMD
    (node advances one sample per BENCH_CMD and answers with the next NODE_SENSOR)

With the in-process node the bench gives it CPU time after each command (``pump``);
nothing but frames passes between them. The ground truth (true faults, psi) comes
through the simulation channel, for scoring only, after the run.

Real time (``clock="realtime"``): the node samples on its own 2.5 kHz clock; the bench
answers each NODE_SENSOR as fast as it can. A sample whose command is not back before
the node's next sample is a deadline miss (the node flags the late frame, the bench
counts the samples it had to skip); the loop latency (sensor received -> command sent)
is reported as a distribution.
"""
from __future__ import annotations

import signal
import sys
import threading
import time
import uuid
from dataclasses import asdict
from pathlib import Path

import can
import numpy as np

from controllers.ftc import FaultTolerantController
from controllers.model import ModelDescription, ModelFileError
from controllers.tracking import FFFB, MPC, PID
from firmware_model import protocol as P

from . import metrics as M
from .bus import BusSpec, open_bus, parse_bus
from .calibration import Calibration, command_codes
from .config import (  # noqa: F401 (API)
    CONTROLLERS,
    OBSERVERS,
    PAPER_FAULTS,
    FaultSpec,
    RunConfig,
    parse_faults,
)
from .errors import BusTimeoutError, ConfigError, HilError, NodeStateError
from .recorder import BusLog, RerunRecorder, write_json_atomic
from .references import Profile, drive, reference
from .simlink import TcpSim

# Samples per recording chunk. rerun's send_columns costs ~200 µs a call whatever its
# length, and a chunk is 17 calls: 3.4 µs a sample at 1250 samples, 1.3 µs at 5000.
# Real time sends 0.5 s chunks (0.5 s of wall time); lock-step 2 s of samples, which
# at its speed is a fraction of a wall second, so the recording on disk is as current.
CHUNK = {"realtime": 1250, "lockstep": 5000}
# Periods between the loop's periodic work: the stop request (Ctrl-C), the records (a
# chunk once CHUNK samples are due; else the bus log alone), the progress line.
PERIODIC = 256


def build_controller(cfg: RunConfig, model: ModelDescription, ts: float):
    kw = {} if cfg.ki is None else {"ki": cfg.ki}
    if cfg.controller == "pid":
        tracking = PID(ts=ts, **kw)
    elif cfg.controller == "mpc":
        tracking = MPC(model, ts=ts, **kw)
    elif cfg.controller == "fffb":
        tracking = FFFB(model, ts=ts, **kw)
    else:
        return None
    obs = None if cfg.observer == "none" else cfg.observer
    return FaultTolerantController(tracking, model=model, ts=ts, observer=obs, p0=cfg.p0)


class Progress:
    def __init__(self, total: int, label: str, enabled: bool, every_s: float = 0.5):
        self.total, self.label, self.enabled = total, label, enabled
        self.t0 = time.perf_counter()
        self.next = self.t0 + 1.0
        self.every = every_s
        self.tty = sys.stderr.isatty()

    def update(self, k: int) -> None:
        now = time.perf_counter()
        if not self.enabled or now < self.next:
            return
        self.next = now + (self.every if self.tty else 5.0)
        frac = k / self.total
        rate = k / (now - self.t0)
        eta = (self.total - k) / rate if rate > 0 else 0
        bar = "#" * int(frac * 30)
        end = "\r" if self.tty else "\n"
        print(f"{self.label} [{bar:<30}] {100 * frac:5.1f}% {rate:,.0f} steps/s eta {eta:4.1f}s", end=end,
              file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.enabled and self.tty and time.perf_counter() > self.t0 + 1.0:
            print(" " * 79, end="\r", file=sys.stderr)


class InProcessNode:
    """A VirtualNode on its own bus object in this process."""

    def __init__(self, spec: BusSpec, *, seed: int, clock: str, temperature_c: float, plant: dict | None = None):
        from firmware_model.node import RealtimeClock, VirtualNode
        from firmware_model.params import NodeConfig, PlantParams
        config = None
        if plant:
            known = set(PlantParams.__dataclass_fields__)
            bad = sorted(set(plant) - known)
            if bad:
                raise ConfigError(f"plant: unknown parameter(s) {bad}; expected some of {sorted(known)}")
            config = NodeConfig(plant=PlantParams(**{k: tuple(v) if isinstance(v, list) else v
                                                     for k, v in plant.items()}))
        self.bus = open_bus(spec)
        self.node = VirtualNode(self.bus, config=config, seed=seed, clock=clock, temperature_c=temperature_c)
        self.sim = self.node.sim()
        self.rt = RealtimeClock(self.node).start() if clock == "realtime" else None
        if self.rt is None:
            self.node.boot()
        self.pump = self.node.pump if clock == "lockstep" else None      # once per command
        self.drain = self.node.service if clock == "lockstep" else None  # everything queued

    def close(self) -> None:
        if self.rt is not None:
            self.rt.stop()
        self.bus.shutdown()


class Run:
    """Everything of one run; ``execute()`` returns the metrics dict."""

    def __init__(self, cfg: RunConfig):
        cfg.validate()
        self.cfg = cfg
        self.cal = Calibration()
        self.ts = self.cal.ts
        try:
            self.model = ModelDescription.load(cfg.model) if cfg.model else ModelDescription()
            self.ctrl = build_controller(cfg, self.model, self.ts)
        except ModelFileError as e:   # controllers know nothing of the CLI: name the option here
            raise ConfigError(f"--model: {e}") from None
        except ValueError as e:       # a model that loads but cannot build the controller
            where = f"--model {cfg.model}" if cfg.model else "the built-in model"
            raise ConfigError(f"{where}: cannot build the {cfg.controller} controller: {e}") from None
        if cfg.controller == "open-loop":
            self.profile: Profile = drive(cfg.drive, ts=self.ts, duration_s=cfg.duration_s)
        else:
            self.profile = reference(cfg.reference, ts=self.ts, duration_s=cfg.duration_s,
                                     preview=getattr(self.ctrl.tracking, "p", 10) + 1)
        self.n_steps = int(round(self.profile.duration_s / self.ts))
        specs, explicit = cfg.fault_specs(self.profile.duration_s)
        self.faults = parse_faults(specs)
        for f in self.faults if explicit else ():   # a breakdown the node would never see is a mistake
            if f.at_s >= self.profile.duration_s:
                what = f"at {f.at_s:g} s" if f.when == "time" else f"at the next {f.when} after {f.at_s:g} s"
                raise ConfigError(f"--fault {f.layer}@{'' if f.when == 'time' else f.when + '>'}{f.at_s:g}: {what}, "
                                  f"not before the run ends ({self.profile.duration_s:g} s); expected a time inside "
                                  "the run, or a longer --duration")
        self.out = Path(cfg.out)
        self.run_id = uuid.uuid4().hex
        self.status = "created"
        self.error: str | None = None

    # -- frames ---------------------------------------------------------------------------
    def _control(self, req: int, setpoint_c: float | None = None) -> None:
        wd = self.cfg.watchdog_periods or (250 if self.cfg.clock == "realtime" else 25)
        data = P.codec("NODE_CONTROL").encode({"Request": req, "WatchdogPeriods": wd,
                                               "ChamberSetpoint": setpoint_c or 0.0,
                                               "SetpointValid": int(setpoint_c is not None)})
        self._send(P.fd_frame(P.ID_CONTROL, data))

    def _send(self, msg: can.Message) -> None:
        self.bus.send(msg)
        msg.timestamp = time.time()
        msg.is_rx = False   # logged as the bench's own (Tx) frame
        self.log(msg)

    def _other(self, msg: can.Message, t: float) -> None:
        """STATUS and TEMPS frames: recorded; a safe state ends the run."""
        if msg.arbitration_id == P.ID_TEMPS:
            v = self._temps_codec.decode(bytes(msg.data))
            self.rec.temperatures(t, v["ChamberTc1"], v["ChamberTc2"], v["InternalTc"])
            self.temps_seen.append((t, v["ChamberTc1"], v["ChamberTc2"], v["InternalTc"]))
        elif msg.arbitration_id == P.ID_STATUS:
            v = self._status_codec.decode(bytes(msg.data))
            self.last_status = v
            if v["State"] == P.STATE_SAFE and not self.safe_seen:
                self.safe_seen = True
                self.rec.event(t, f"node in SAFE state (reason {v['SafeReason']})", "ERROR")

    def _wait_sensor(self, timeout: float, t: float) -> can.Message:
        """The next NODE_SENSOR frame; frames before it are logged and handled."""
        recv = self.bus.recv
        deadline = None
        while True:
            msg = recv(0.0 if self.pump else timeout)
            if msg is None:
                if self.pump is not None:
                    self.pump()
                    msg = recv(0.0)
                if msg is None:
                    now = time.perf_counter()
                    if deadline is None:
                        deadline = now + timeout
                    elif now > deadline:
                        raise BusTimeoutError(f"no NODE_SENSOR frame (id 0x{P.ID_SENSOR:03x}) from the node within "
                                              f"{timeout:g} s on {self.spec}; is the node running on this bus?")
                    continue
            self.log(msg)
            if msg.arbitration_id == P.ID_SENSOR:
                return msg
            self._other(msg, t)

    def _newest_sensor(self, msg: can.Message, t: float) -> can.Message:
        """Real time: drain what is queued and act on the newest sample (older ones are
        deadline misses, counted by the caller from the sample numbers)."""
        while True:
            nxt = self.bus.recv(0.0)
            if nxt is None:
                return msg
            self.log(nxt)
            if nxt.arbitration_id == P.ID_SENSOR:
                msg = nxt
            else:
                self._other(nxt, t)

    # -- the run ----------------------------------------------------------------------------
    def execute(self) -> dict:
        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        self.spec = parse_bus(cfg.bus)
        closed = cfg.controller != "open-loop"
        has_obs = closed and cfg.observer != "none"
        peak = self.profile.peak if closed else 8.0
        t_c = cfg.temperature_c
        ranges = {"/tracking": (-0.3, 1.15 * peak + 0.2), "/error": (-0.12 * peak, 0.12 * peak),
                  "/diagnosis/fault": (-1.3, 0.6), "/temperature": (t_c - 3.0, t_c + 3.0),
                  "/diagnosis/p_hat": (-3e6, 6e6)}
        self.rec = RerunRecorder(self.out / "run.rrd", run_id=self.run_id, closed_loop=closed, observer=has_obs,
                                 strict=cfg.strict_rerun, ranges=ranges)
        # a run folder holds one run: the new run replaces run.rrd and metrics.json, so a bus
        # log of the other format left by an earlier run would pass for this run's
        for other in ("blf", "asc"):
            if other != cfg.log_format:
                (self.out / f"bus.{other}").unlink(missing_ok=True)
        self.buslog = BusLog(self.out / f"bus.{cfg.log_format}")
        self.log = self.buslog.append   # one list append per frame; written at each flush
        self.temps_seen: list = []
        self.safe_seen = False
        self.last_status = None
        self._temps_codec, self._status_codec = P.codec("NODE_TEMPS"), P.codec("NODE_STATUS")
        n = self.n_steps
        self.t = np.arange(n) * self.ts
        self.y = np.full(n, np.nan)
        self.u = np.zeros(n)
        self.volts = np.zeros((n, 8))
        self.f_hat = np.zeros(n)
        self.p_hat = np.zeros(n)
        self.backups = np.zeros((n, 2), bool)
        self.latency = np.zeros(n)
        self.k_done = 0
        self._flushed = 0
        self.closed, self.has_obs = closed, has_obs
        self.deadline_misses = 0
        self.late_frames = 0
        self.clamped = 0
        node = None
        self.bus = None
        wall0 = time.perf_counter()
        self._stop_requested = False
        prev_sigint = signal.getsignal(signal.SIGINT)
        if threading.current_thread() is threading.main_thread():
            # Ctrl-C asks the loop to stop at the next period boundary, so no writer is cut
            # in the middle of a frame; a second Ctrl-C aborts at once.
            def on_sigint(signum, frame):
                if self._stop_requested:
                    raise KeyboardInterrupt
                self._stop_requested = True
            signal.signal(signal.SIGINT, on_sigint)
        try:
            if cfg.node == "inprocess":
                node = InProcessNode(self.spec, seed=cfg.seed, clock=cfg.clock, temperature_c=cfg.temperature_c,
                                     plant=cfg.plant)
                self.sim, self.pump, self.drain = node.sim, node.pump, node.drain
            else:
                self.sim = TcpSim(cfg.sim)
                self.sim.reset(seed=cfg.seed, clock=cfg.clock, temperature_c=cfg.temperature_c)
                self.pump = self.drain = None
            self.bus = open_bus(self.spec)
            self.sim.set_temperature(cfg.temperature_c)
            if cfg.noise_um is not None:
                self.sim.set_noise(noise_um=cfg.noise_um)
            for f in self.faults:
                self.sim.break_layer(f.layer, at_s=f.at_s, when=f.when)
            if cfg.setpoint_c is not None:
                self._control(P.REQ_NONE, cfg.setpoint_c)   # the heater setpoint, over the bus
                if self.pump:
                    self.pump()
            if cfg.warmup_s:
                self.sim.fast_forward(cfg.warmup_s)
            self.status = "running"
            # a run killed outright (kill -9, power loss) still leaves a metrics.json saying so
            write_json_atomic(self.out / "metrics.json", {"schema": M.SCHEMA, "status": "running",
                                                          "run": {**asdict(cfg), "run_id": self.run_id}})
            self.rec.event(0.0, self._describe(closed))
            t_loop = time.perf_counter()
            self._loop(closed)
            self.loop_s = time.perf_counter() - t_loop
            if self._stop_requested:
                raise KeyboardInterrupt
            self.status = "completed"
        except KeyboardInterrupt:
            self.status = "interrupted"
            self.error = "interrupted by the user (Ctrl-C)"
        except HilError as e:
            self.status = "failed"
            self.error = str(e)
        except Exception as e:  # record what we have, then re-raise for the CLI
            self.status = "failed"
            self.error = f"{type(e).__name__}: {e}"
            self._finish(node, wall0)
            raise
        finally:
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, prev_sigint)
        return self._finish(node, wall0)

    def _loop(self, closed: bool) -> None:
        cal, ts = self.cal, self.ts
        cmd = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)
        sensor = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS)   # tuples: v[1] State ... v[5] Sample
        ctrl = self.ctrl
        ref = self.profile.values
        p_len = (getattr(ctrl.tracking, "p", 10) + 1) if ctrl else 0
        timeout = self.cfg.node_timeout_s
        rec = self.rec
        self._control(P.REQ_START)
        if self.pump:
            self.pump()
        unpack = sensor.unpack
        msg = self._wait_sensor(timeout, 0.0)
        v = unpack(msg.data)
        while v[1] != P.STATE_RUNNING:   # frames the node sent before it started
            if v[1] == P.STATE_SAFE:
                break
            v = unpack(self._wait_sensor(timeout, 0.0).data)
        sample0 = v[5]
        counter = 0
        n = self.n_steps
        prog = Progress(n, f"hil run {self.cfg.controller}", self.cfg.progress)
        code_per_v = cal.volts_to_code(100.0) / 100.0  # the calibration's DAC code per channel volt
        um_per_code, um_zero = cal.um_per_code, cal.sensor_zero_um   # y = cal.adc_to_um(code), inlined
        open_mask = sum(1 << c for c in (1, 2, 3, 4, 5, 6))
        open_row = np.array([float((open_mask >> c) & 1) for c in range(8)])   # open loop: u on ch2-7
        realtime = self.cfg.clock == "realtime"
        prev_states = (False, False)
        y_arr, u_arr, f_arr, p_arr = self.y, self.u, self.f_hat, self.p_hat
        volts, backups, latency = self.volts, self.backups, self.latency
        ctrl_step = ctrl.step_values if closed else None
        # raw pack: counter masked to 8 bits, enable a mask, codes clamped to the DAC range
        pack, send, pump, perf = cmd.raw_pack, self._send, self.pump, time.perf_counter
        to_codes = command_codes
        buslog_flush = self.buslog.flush
        fd_frame, id_cmd, state_safe = P.fd_frame, P.ID_CMD, P.STATE_SAFE
        next_check = min(PERIODIC, n)
        chunk = CHUNK[self.cfg.clock]
        k = 0
        late = clamped = 0   # the node's late/clamped flags, summed (kept in self after the loop)
        try:
            while k < n:
                t_rx = perf()
                if v[1] == state_safe:
                    raise NodeStateError(f"node went to SAFE state at t = {k * ts:.4f} s (watchdog or fault); "
                                         "the run stops, records so far are kept")
                y = v[4] * um_per_code + um_zero
                y_arr[k] = y
                late += v[3]
                clamped += v[2]
                if closed:
                    # StepOut's fields as a tuple; the channels are row * u (eq. 16)
                    u, row, enable, f_hat, p_hat, states = ctrl_step(y, ref[k:k + p_len])
                    u_arr[k], f_arr[k], p_arr[k] = u, f_hat, p_hat
                    if states != prev_states:
                        backups[k:] = states   # held until the next change (one write per change)
                        for i, (a, b) in enumerate(zip(prev_states, states)):
                            if b and not a:
                                # eq. (16) switches on the previous sample's f̂a (the one below r_i)
                                f_prev = f_arr[k - 1] if k else f_hat
                                rec.event(k * ts, f"backup {i + 1} ON: f̂a = {f_prev:.3f} < r{i + 1} = "
                                                  f"{ctrl.realloc.thresholds[i]:g}", "WARN")
                                rec.marker("tracking/fault_detected", k * ts, y)
                        prev_states = states
                else:
                    u = float(ref[k])
                    row = open_row
                    enable = open_mask
                    u_arr[k] = u
                counter = (counter + 1) & 0xFF
                # channel volts row * u -> volts[k] and DAC codes, clamped to 0-100 V (compiled)
                send(fd_frame(id_cmd, pack(counter, enable, *to_codes(volts, k, row, u, code_per_v))))
                latency[k] = perf() - t_rx
                k += 1
                if k >= next_check:   # every PERIODIC periods and at the end: stop, records, progress
                    if self._stop_requested or k >= n:
                        break
                    if k - self._flushed >= chunk:
                        self._flush_records(k)   # the recording and the bus log
                    else:
                        buslog_flush()           # the bus log on disk lags by at most PERIODIC periods
                    prog.update(k)
                    next_check = min(k + PERIODIC, n)
                if pump:
                    pump()
                msg = self._wait_sensor(timeout, k * ts)
                if realtime:
                    msg = self._newest_sensor(msg, k * ts)
                v = unpack(msg.data)
                if realtime:
                    # use the newest sample; samples we never answered are deadline misses
                    idx = v[5] - sample0
                    while idx < k:  # an older sample than the one due: wait for a newer one
                        msg = self._newest_sensor(self._wait_sensor(timeout, k * ts), k * ts)
                        v = unpack(msg.data)
                        idx = v[5] - sample0
                    if idx > k:
                        self.deadline_misses += min(idx, n) - k
                        skip = min(idx, n) - k
                        self.y[k:k + skip] = np.nan
                        k = min(idx, n)
                        if k >= n:
                            break
        finally:   # also when the loop ends by an error or Ctrl-C
            self.k_done = k   # skipped samples (real time) are part of the run: their y is NaN
            self.late_frames += late
            self.clamped += clamped
        prog.done()
        self._flush_records(self.k_done)
        self._control(P.REQ_STOP)
        if self.drain:
            self.drain()

    def _flush_records(self, k: int) -> None:
        """Send samples [flushed, k) to the recording and flush the bus log."""
        i0 = self._flushed
        if k <= i0:
            return
        sl = slice(i0, k)
        cols = {"tracking/sensor": self.y[sl]}
        if self.closed:
            r = self.profile.values[sl]
            cols.update({"tracking/reference": r, "error/tracking": r - self.y[sl]})
            if self.has_obs:
                cols.update({"diagnosis/fault/f_hat": self.f_hat[sl], "diagnosis/p_hat": self.p_hat[sl],
                             "backups/backup1": self.backups[sl, 0], "backups/backup2": self.backups[sl, 1]})
        for i in range(8):
            cols[f"voltages/ch{i + 1}"] = self.volts[sl, i]
        self.rec.columns(self.t[sl], cols)
        self.buslog.flush()
        self._flushed = k

    def _describe(self, closed: bool) -> str:
        """The first line of the recording's event log: what this run is (short: the
        viewer's event table shows one line per entry)."""
        cfg = self.cfg
        what = f"{cfg.controller}+{cfg.observer}, {cfg.reference}" if closed else f"open loop, {cfg.drive}"
        sched = ", ".join(f"{f.layer}@{'' if f.when == 'time' else f.when + '>'}{f.at_s:g}" for f in self.faults)
        return (f"run {self.run_id[:8]}: {what}, {cfg.temperature_c:g} °C, seed {cfg.seed}, "
                f"{self.profile.duration_s:g} s, faults {sched or 'none'}, {cfg.clock} on {cfg.bus}")

    def _finish(self, node, wall0: float) -> dict:
        wall = time.perf_counter() - wall0
        truth = {"faults": []}
        try:
            if getattr(self, "sim", None) is not None:
                truth = self.sim.truth()
        except Exception as e:  # scoring without truth is still worth the records
            self.error = (self.error or "") + f"; ground truth unavailable: {e}"
        try:   # the bus log's last frames (STOP, the drain) are counted in the metrics too
            self.buslog.flush()
        except Exception as e:  # a full disk must not cost the metrics
            self.error = (self.error or "") + f"; bus log not written completely: {e}"
        try:
            metrics = self._metrics(truth, wall)
        finally:
            level = {"completed": "INFO", "interrupted": "WARN"}.get(self.status, "ERROR")
            self.rec.event(self.k_done * self.ts, f"run {self.status} after {self.k_done} samples"
                           + (f": {self.error}" if self.error else ""), level)
            for f in truth.get("faults", []):
                self.rec.marker("tracking/fault_true", f["t_fault_s"], float(np.nanmax(self.y[:max(self.k_done, 1)]))
                                if self.k_done else 0.0)
                self.rec.marker("diagnosis/fault/true", f["t_fault_s"], -1.0)
                self.rec.event(f["t_fault_s"], f"true breakdown of layer {f['layer']} (ground truth)", "ERROR")
            try:
                self._flush_records(self.k_done)
            except Exception:  # never lose the metrics for a failed flush
                pass
            self.rec.close()
            self.buslog.close()
            if self.bus is not None:
                self.bus.shutdown()
            if node is not None:
                node.close()
            elif getattr(self, "sim", None) is not None and hasattr(self.sim, "close"):
                self.sim.close()
        write_json_atomic(self.out / "metrics.json", metrics)
        return metrics

    def _drift(self, k: int, valid: np.ndarray) -> dict:
        """Open loop: displacement drift (µm/s, least-squares slope) and the internal
        thermocouple's rise over the run (thermal expansion while heating)."""
        temps = np.array(self.temps_seen) if self.temps_seen else np.zeros((0, 4))
        return {"um_per_s": _drift_fit(self.t[:k][valid], self.y[:k][valid]),
                "internal_tc_rise_c": float(temps[-1, 3] - temps[0, 3]) if len(temps) > 1 else None,
                "internal_tc_rate_c_per_min": (60 * _drift_fit(temps[:, 0], temps[:, 3]) if len(temps) > 10
                                               else None)}

    def _metrics(self, truth: dict, wall: float) -> dict:
        cfg, k = self.cfg, self.k_done
        t = self.t[:k]
        closed = cfg.controller != "open-loop"
        valid = ~np.isnan(self.y[:k])
        e = (self.profile.values[:k] - self.y[:k]) if closed else np.zeros(0)
        tracking = {"rmse_um": None, "maxe_um": None, "segments": []}
        if closed and k:
            tracking = M.tracking_metrics(t[valid], e[valid], self.profile.segments, self.profile.peak)
        thresholds = self.ctrl.realloc.thresholds if self.ctrl else (-0.5, -0.6)
        if closed and cfg.observer != "none" and k:
            faults, diag = M.fault_metrics(t[valid], e[valid], self.f_hat[:k][valid], self.backups[:k][valid],
                                           truth.get("faults", []), thresholds, self.ts)
        else:
            faults = [{"layer": f["layer"], "t_fault_s": f["t_fault_s"], "t_detected_s": None, "t_backup_on_s": None,
                       "backup_layer": None, "convergence_s": None} for f in truth.get("faults", [])]
            diag = {"false_alarms": 0, "missed": len(faults) if closed and cfg.observer != "none" else None}
        shapes = self.buslog.shapes[False] + self.buslog.shapes[True]   # every frame, by shape
        n_tx, n_rx = self.buslog.tx_frames, self.buslog.rx_frames
        dur = max(k, 1) * self.ts
        lat = self.latency[:k] * 1e6
        u_done = self.u[:k][valid]  # samples the bench answered (real time skips some)
        sat = int(np.sum((u_done <= 0.0) | (u_done >= 100.0))) if closed else 0
        mpc = self.ctrl.tracking if self.ctrl is not None and isinstance(self.ctrl.tracking, MPC) else None
        return {
            "schema": M.SCHEMA,
            "status": self.status,
            "error": self.error,
            "run": {"controller": cfg.controller, "observer": cfg.observer if closed else None,
                    "temperature_c": cfg.temperature_c, "reference": cfg.reference if closed else None,
                    "drive": cfg.drive, "seed": cfg.seed, "clock": cfg.clock, "bus": cfg.bus,
                    "duration_s": k * self.ts, "planned_duration_s": self.profile.duration_s,
                    "faults_scheduled": [asdict(f) for f in self.faults], "run_id": self.run_id,
                    "model": self.model.source},
            "records": {"rrd": "run.rrd", "bus_log": f"bus.{cfg.log_format}", "metrics": "metrics.json"},
            "tracking": tracking,
            "faults": faults,
            "diagnosis": diag,
            "drift": self._drift(k, valid) if not closed else None,
            "saturation": {"samples_at_limit": sat, "fraction": sat / max(int(valid.sum()), 1),
                           "clamped_frames": self.clamped},
            "bus": {"frames": n_tx + n_rx, "tx_frames": n_tx, "rx_frames": n_rx,
                    "load": P.bus_load(shapes, dur) if shapes else 0.0, "nominal_bitrate": 1_000_000,
                    "data_bitrate": 5_000_000, "period_load": P.period_load()},
            "timing": {"steps": k, "wall_s": wall, "loop_s": getattr(self, "loop_s", None),
                       "steps_per_s": k / self.loop_s if getattr(self, "loop_s", 0) else None,
                       "realtime_factor": (k * self.ts) / self.loop_s if getattr(self, "loop_s", 0) else None,
                       "deadline_misses": self.deadline_misses if cfg.clock == "realtime" else 0,
                       "late_frames": self.late_frames,
                       "latency_us": ({"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                       "max": float(lat.max())} if k else None)},
            "controller_stats": {"mpc_failures": mpc.failures if mpc else None,
                                 "mpc_solves": mpc.solves if mpc else None,
                                 "mpc_exact": mpc.exact if mpc else None},
            "truth": {"temperature_c": truth.get("temperature_c"), "psi": truth.get("psi"),
                      "alive": truth.get("alive"), "bad_frames": truth.get("bad_frames")},
        }


def _drift_fit(t: np.ndarray, y: np.ndarray) -> float | None:
    return float(np.polyfit(t, y, 1)[0]) if len(t) > 10 else None


def run(cfg: RunConfig) -> dict:
    return Run(cfg).execute()
