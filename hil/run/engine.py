"""One bench run: closed loop (or open-loop drive) against the node, over CAN only.

    Run.execute():  set up (records, node, bus, faults)  ->  START  ->  the clock's loop
                    ->  STOP (on every exit)  ->  ground truth, metrics, verdict, records closed

The period itself (a reading in, a command out) is ``hil.run.period.Period``; the two clocks
around it are ``hil.run.clocks.lockstep`` and ``hil.run.clocks.realtime``; the records are written
by ``hil.records.process`` (between periods on the lock-step clock, by a process of its own on the
real-time clock). The node lives in this process (lock-step default), in a child process
this run starts and stops (real-time default) or elsewhere (``--node external``); in
every case only frames pass between bench and node, and the ground truth (true faults,
psi) comes through the simulation channel after the run, for scoring only.
"""
from __future__ import annotations

import math
import signal
import sys
import threading
import time
import uuid
from dataclasses import asdict
from pathlib import Path

import numpy as np

from controllers.ftc import FaultTolerantController
from controllers.model import PSI_MARGIN_C, ModelDescription
from controllers.tracking import FFFB, MPC, PID
from firmware_model import protocol as P

from hil.scoring import metrics as M
from hil import versions
from hil.scoring import verdict as V
from hil.interfaces.spec import default_bus, open_bus, parse_bus
from hil.calibration import Calibration
from hil.run.clocks import Link, lockstep, realtime
from hil.run.settings import (  # noqa: F401 (API)
    CONTROLLERS,
    OBSERVERS,
    PAPER_FAULTS,
    FaultSpec,
    RunConfig,
    parse_faults,
    prepare,
)
from hil.errors import ConfigError, HilError, RecordsError
from hil.run.nodes import InProcessNode, NodeProcess
from hil.run.period import Period, Trace
from hil.records.recording import nice_range, write_json_atomic
from hil.run.references import Profile
from hil.run.simlink import TcpSim
from hil.records.process import CHUNK, RecordProcess, RecordWriter

PROGRESS_EVERY = 1024   # periods between checks of the stop request, records and progress (lock-step)


def build_controller(cfg: RunConfig, model: ModelDescription, ts: float):
    kw = {} if cfg.ki is None else {"ki": cfg.ki}
    if cfg.controller == "pid":
        tracking = PID(ts=ts, **kw)
    elif cfg.controller == "mpc":
        tracking = MPC(model, ts=ts, **kw, **({} if cfg.du_weight is None else {"r_du": cfg.du_weight}))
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


class Run:
    """Everything of one run; ``execute()`` returns the metrics dict."""

    def __init__(self, cfg: RunConfig):
        prep = prepare(cfg)     # every check, the same as hil campaign check's (hil.run.settings)
        self.cfg = cfg
        self.cal = Calibration()
        self.ts = self.cal.ts
        self.model = prep.model
        try:
            self.ctrl = build_controller(cfg, self.model, self.ts)
        except ValueError as e:       # a model that loads but cannot build the controller
            where = f"--model {cfg.model}" if cfg.model else "the built-in model (no --model)"
            raise ConfigError(f"{where}: cannot build the {cfg.controller} controller: {e}") from None
        self.preview = (getattr(self.ctrl.tracking, "p", 10) + 1) if self.ctrl else 0
        self.profile: Profile = prep.profile
        self.n_steps = prep.n_steps
        self.faults = prep.faults
        self.bus_spec = cfg.bus or default_bus(cfg.clock)
        self.spec = parse_bus(self.bus_spec)
        if cfg.clock == "realtime" and cfg.node == "inprocess" and self.spec.is_virtual:
            raise ConfigError(f"--bus {self.bus_spec} with --realtime: the real-time node runs in a process of its "
                              "own, which an in-process bus cannot reach; expected hil-ipc (the default), "
                              "socketcan:CHANNEL or another bus between processes")
        self.out = Path(cfg.out)
        self.run_id = uuid.uuid4().hex
        self.status = "created"
        self.error: str | None = None
        self.closed = cfg.controller != "open-loop"
        self.has_obs = self.closed and cfg.observer != "none"
        self.events: list = []          # (t, text, level) not yet recorded
        self.warnings: list[str] = []   # said once each: metrics.json "warnings", stderr, a WARN event
        self.loop_s: float | None = None
        self._psi_warned = False
        self.hygiene: dict = {}
        self.node_status: dict | None = None
        self.temps_seen: list = []
        self.safe_seen = False
        self.started_at = None

    # -- set-up -----------------------------------------------------------------------------
    def name(self) -> str:
        """The recording's name in the viewer: what the run is, at a glance."""
        c = self.cfg
        what = f"{c.controller}+{c.observer}" if self.closed else f"open-loop {c.drive}"
        name = f"{what} {c.temperature_c:g}°C seed {c.seed} {c.clock} [{self.run_id[:8]}]"
        return f"{c.label}: {name}" if c.label else name

    def _zoom(self):
        """(t0, t1, title) of the reference's short segments at the end of the run (each
        under 10 % of it: the paper's 50 and 100 Hz), which the recording also shows on
        their own; None when there are none."""
        if not self.closed:
            return None
        segs = self.profile.segments
        dur = self.n_steps * self.ts
        short = []
        for name, t0, t1 in reversed(segs):
            if t1 - t0 >= 0.1 * dur or t0 >= dur:
                break
            short.insert(0, (name, t0, min(t1, dur)))
        if not short or short[-1][2] - short[0][1] > 0.25 * dur:
            return None
        return short[0][1], short[-1][2], " and ".join(n for n, _, _ in short)

    def _records(self):
        cfg = self.cfg
        peak = self.profile.peak if self.closed else 8.0
        t_c = cfg.temperature_c
        # set before the run from the reference, on ranges the viewer labels (recorder.nice_range);
        # p̂'s spikes at a breakdown (to -1.9e7 µm/s² in the paper run) leave its range: its band is read
        ranges = {"/tracking": (-0.3, 1.15 * peak + 0.2), "/error": nice_range(-0.12 * peak, 0.12 * peak, pad=0),
                  "/diagnosis/fault": (-1.3, 0.6), "/temperature": (t_c - 3.0, t_c + 3.0),
                  "/diagnosis/p_hat": nice_range(-1.2e6, 1.2e6, pad=0)}
        thresholds = self.ctrl.realloc.thresholds if self.ctrl else (-0.5, -0.6)
        kw = dict(run_id=self.run_id, name=self.name(), closed=self.closed, observer=self.has_obs,
                  reference=self.profile.values if self.closed else None, ranges=ranges, log_format=cfg.log_format,
                  strict=cfg.strict_rerun, clock=cfg.clock, thresholds=thresholds, zoom=self._zoom())
        if cfg.clock == "realtime":
            from firmware_model.rt import machine_cpus
            cpus = machine_cpus()
            return RecordProcess(self.out, self.n_steps, self.ts, {**kw, "blf": "python-can"},
                                 cpu=cpus[-1] if cfg.pin_cpus and len(cpus) >= 2 else None)
        trace = Trace(self.n_steps, self.ts)
        return RecordWriter(self.out, trace, **kw)

    def _claim_folder(self) -> None:
        """A run folder holds one run: before anything in it is replaced, metrics.json says
        that this run has it (status running), so a run killed at any moment never leaves
        another run's metrics beside its recording. A bus log of the other format left by
        an earlier run would pass for this run's: it goes."""
        from hil import validate as V
        V.writable_folder("--out", self.out)
        self.started_at = time.time()
        try:
            write_json_atomic(self.out / "metrics.json", {"schema": M.SCHEMA, "status": "running",
                                                          "run": {**asdict(self.cfg), "bus": self.bus_spec,
                                                                  "run_id": self.run_id}})
        except OSError as e:
            raise ConfigError(f"--out {self.out}: cannot write metrics.json there: {e.strerror}") from None
        for other in ("blf", "asc"):
            if other != self.cfg.log_format:
                (self.out / f"bus.{other}").unlink(missing_ok=True)

    def _control(self, req: int, setpoint_c: float | None = None) -> None:
        cfg = self.cfg
        wd = cfg.watchdog_periods or (250 if cfg.clock == "realtime" else 25)
        data = P.codec("NODE_CONTROL").encode({"Request": req, "WatchdogPeriods": wd,
                                               "ChamberSetpoint": setpoint_c or 0.0,
                                               "SetpointValid": int(setpoint_c is not None),
                                               "LockstepTimeout": cfg.lockstep_timeout_s})
        self.link.send_control(P.fd_frame(P.ID_CONTROL, data))

    def _warn(self, t: float, text: str) -> None:
        self.warnings.append(text)
        self.events.append((t, text, "WARN"))
        if self.cfg.progress:
            print(f"hil run: warning: {text}", file=sys.stderr, flush=True)

    def _on_bus_fault(self, t: float, spec: str, text: str) -> None:
        """An injected bus fault, as an event on the recording's time (the sample time on
        the lock-step clock: ``t`` there counts the bench's periods, which run ahead of it
        while commands are lost)."""
        if self.cfg.clock == "lockstep":
            t = self.link.t_now
        self.events.append((t, f"bus fault {spec}: {text}", "WARN"))

    def _other(self, msg) -> None:
        """STATUS and TEMPS frames: recorded; a safe state is an event."""
        t = msg.timestamp
        codec = self._temps_codec if msg.arbitration_id == P.ID_TEMPS else self._status_codec
        if len(msg.data) != codec.length or not codec.crc_ok(msg.data):
            self.period.stats.bad_crc += 1
            return
        v = codec.decode(bytes(msg.data))
        if msg.arbitration_id == P.ID_TEMPS:
            self.records.apply([("temps", t, v["ChamberTc1"], v["ChamberTc2"], v["InternalTc"])])
            self.temps_seen.append((t, v["ChamberTc1"], v["ChamberTc2"], v["InternalTc"]))
            if self.ctrl is not None and hasattr(self.ctrl, "set_temperature"):
                self.ctrl.set_temperature(v["InternalTc"])
                if self.has_obs and self.cfg.observer == "scheduled" and not self._psi_warned and \
                        self.model.psi_extrapolated(v["InternalTc"]):
                    self._psi_warned = True
                    lo, hi = self.model.psi_range()
                    at = f"{lo:g} °C" if lo == hi else f"{lo:g}..{hi:g} °C"
                    self._warn(t, f"the scheduled observer's psi at {v['InternalTc']:.1f} °C is outside the "
                                  f"model's identified {at} (±{PSI_MARGIN_C:g}): held at "
                                  f"{self.model.psi_at(v['InternalTc']):.4f}; identify at this temperature")
        else:
            self.node_status = v
            if v["State"] == P.STATE_SAFE and not self.safe_seen:
                self.safe_seen = True
                reason = {0: "none", 1: "watchdog", 2: "request", 3: "fault"}.get(v["SafeReason"], v["SafeReason"])
                self.events.append((t, f"node in SAFE state ({reason})", "ERROR"))

    def _sim_setup(self) -> None:
        cfg = self.cfg
        if self.sim is None:     # a real board: only what goes over the bus
            if cfg.setpoint_c is not None:
                self._control(P.REQ_NONE, cfg.setpoint_c)
            return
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

    def _open_bus(self):
        bus = open_bus(self.spec)
        if self.cfg.bus_faults:
            from hil.interfaces.faults import FaultyBus, parse_bus_faults
            self.faulty = FaultyBus(bus, parse_bus_faults(self.cfg.bus_faults), seed=self.cfg.seed,
                                    clock=lambda: self.link.clock(), on_event=self._on_bus_fault)
            return self.faulty
        return bus

    # -- the run ----------------------------------------------------------------------------
    def execute(self) -> dict:
        cfg = self.cfg
        self._claim_folder()
        self.records = self._records()
        self.trace = self.records.trace
        self._temps_codec, self._status_codec = P.codec("NODE_TEMPS"), P.codec("NODE_STATUS")
        self.period = Period(trace=self.trace, ctrl=self.ctrl, reference=self.profile.values if self.closed else None,
                             drive=None if self.closed else self.profile.values, cal=self.cal, preview=self.preview,
                             on_missing=cfg.on_missing, ramp_v_per_s=cfg.ramp_v_per_s, events=self.events)
        self.node = None
        self.bus = None
        self.faulty = None
        self.sim = None
        self.pump = None
        self._stop_requested = False
        wall0 = time.perf_counter()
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
            self._start_node()
            if isinstance(self.records, RecordProcess):
                self.records.wait_ready()
            self.bus = self._open_bus()
            log = self.records.log if isinstance(self.records, RecordProcess) else self.records.buslog.append
            self.link = Link(self.bus, pump=self.pump, log=log, on_other=self._other,
                             stats=self.period.stats, realtime=cfg.clock == "realtime", ts=self.ts)
            self._sim_setup()
            self.status = "running"
            self.records.apply([("event", 0.0, self._describe(), "INFO")])
            self._loop()
            if self._stop_requested:
                raise KeyboardInterrupt
            self.status = "completed"
        except KeyboardInterrupt:
            self.status = "interrupted"
            self.error = "interrupted by the user (Ctrl-C)"
        except HilError as e:
            self.status = "failed"
            self.error = str(e)
        except OSError as e:    # a record that cannot be written (disk full, read-only): not a bug
            self.status = "failed"
            self.error = f"records: {e.strerror or e}" + (f" ({e.filename})" if getattr(e, "filename", None) else "")
        except Exception as e:  # record what we have, then re-raise for the CLI
            self.status = "failed"
            self.error = f"{type(e).__name__}: {e}"
            self._finish(wall0)
            raise
        finally:
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, prev_sigint)
        return self._finish(wall0)

    def _start_node(self) -> None:
        cfg = self.cfg
        if cfg.node == "external":
            if cfg.sim:   # the virtual node in its own process; a real board has no simulation channel
                self.sim = TcpSim(cfg.sim)
                self.sim.reset(seed=cfg.seed, clock=cfg.clock, temperature_c=cfg.temperature_c)
        elif cfg.clock == "lockstep":
            self.node = InProcessNode(self.spec, seed=cfg.seed, temperature_c=cfg.temperature_c, plant=cfg.plant)
            self.sim, self.pump = self.node.sim, self.node.pump
        else:
            from firmware_model.rt import machine_cpus
            if cfg.plant:
                raise ConfigError("plant: overrides of the node's plant need the lock-step clock (the real-time "
                                  "node runs in a process of its own with the default plant)")
            cpus = machine_cpus()
            node_cpu = cpus[-1] if cfg.pin_cpus and len(cpus) >= 2 else None
            self.node = NodeProcess(self.spec, clock="realtime", temperature_c=cfg.temperature_c,
                                    rt_priority=60 if cfg.sched == "fifo" else None, cpu=node_cpu)
            self._warm_up()    # while the node and writer processes start
            try:
                self.node.wait_ready()
            except BaseException:
                self.node.close()
                raise
            self.sim = self.node.sim
            self.sim.reset(seed=cfg.seed, clock="realtime", temperature_c=cfg.temperature_c)

    def _warm_up(self) -> None:
        """The period once on a throw-away controller and trace, so every compiled kernel
        of it is loaded before the real-time clock starts (a first call loads it from numba's
        cache, or compiles it on a fresh install: longer than the node's watchdog)."""
        n = 8
        ctrl = build_controller(self.cfg, self.model, self.ts)
        ref = self.profile.values[:n + self.preview + 1] if self.closed else None
        drv = None if self.closed else self.profile.values[:n + 1]
        p = Period(trace=Trace(n, self.ts), ctrl=ctrl, reference=ref, drive=drv, cal=self.cal,
                   preview=self.preview, events=[])
        p.sample0 = 0
        unpack = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS).raw_unpack
        sensor = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS).raw_pack
        for k in range(n - 1):
            v = unpack(sensor(p.counter, P.STATE_RUNNING, 0, 0, 100000 + 1000 * k, k))
            p.reading(v)
            p.command(k)
        p.fallback(n - 1)

    def _periodic(self, k: int) -> bool:
        """Between periods: the stop request, the records, the progress line; True: stop."""
        if self._stop_requested:
            return True
        if self.events or self.period.backup_events:
            self._record_events()
        if not self._lockstep:
            self.records.samples(k)          # real time: only publishes k; the writer process writes
        elif k - self.records.flushed_k >= self._chunk:
            self.records.samples(k)
            self.records.flushed_k = k
        else:
            self.records.buslog.flush()    # the bus log on disk lags by at most a few hundred periods
        self.prog.update(k)
        return False

    def _record_events(self) -> None:
        items = []
        for k, i, f_prev in self.period.backup_events:
            t = k * self.ts
            items.append(("event", t, f"backup {i + 1} ON: f̂a = {f_prev:.4f} < r{i + 1} = "
                                      f"{self.ctrl.realloc.thresholds[i]:g}", "WARN"))
            y = self.trace.y[k]
            items.append(("marker", "tracking/fault_detected", t, float(y) if math.isfinite(y) else 0.0))
        self.period.backup_events.clear()
        items += [("event", t, text, level) for t, text, level in self.events]
        self.events.clear()
        self.records.apply(items)

    def _loop(self) -> None:
        cfg = self.cfg
        n = self.n_steps
        self._lockstep = cfg.clock == "lockstep"
        self._chunk = CHUNK[cfg.clock]
        self.records.flushed_k = 0
        self.prog = Progress(n, f"hil run {cfg.controller}", cfg.progress)
        last_start = [0.0]

        def restart():
            if time.monotonic() - last_start[0] > 0.01:
                last_start[0] = time.monotonic()
                self._control(P.REQ_START)

        hyg = None
        if not self._lockstep:   # before START: the collector's last sweep must not delay a sample
            from firmware_model.rt import Hygiene, machine_cpus
            cpus = machine_cpus()
            hyg = Hygiene(fifo=cfg.sched == "fifo", priority=50,
                          cpus=[cpus[0]] if cfg.pin_cpus and len(cpus) >= 2 else None)
            self.hygiene = {"bench": hyg.apply()}
        restart()
        t_loop = time.perf_counter()
        try:
            if self._lockstep:
                lockstep(self.period, self.link, n=n, node_timeout_s=cfg.node_timeout_s,
                         answer_timeout_s=cfg.answer_timeout_s, periodic=self._periodic, restart=restart)
            else:
                realtime(self.period, self.link, n=n, node_timeout_s=cfg.node_timeout_s,
                         periodic=self._periodic, latency=self.trace.latency,
                         latency_frame=self.trace.frame_latency, restart=restart)
        finally:
            if hyg is not None:
                hyg.release()
            self.loop_s = time.perf_counter() - t_loop
            self.period.finish()
            self.prog.done()
            self._stop_node_outputs()

    def _stop_node_outputs(self) -> None:
        """STOP on every exit of the loop (completed, failed, interrupted), so the node
        takes its outputs to 0 V; then the node's last frames (its answer) are taken."""
        try:
            self._control(P.REQ_STOP)
            if self.pump:
                self.pump()
            deadline = time.monotonic() + (0.0 if self.pump else 0.05)
            while True:
                msg = self.bus.recv(max(deadline - time.monotonic(), 0.0))
                if msg is None:
                    break
                self.link._one(msg, [], self.period.sample0)
        except Exception as e:  # a bus that is gone: the node's watchdog takes over
            self.error = (self.error or "") + f"; STOP could not be sent: {e}"

    def _describe(self) -> str:
        """The first line of the recording's event log: what this run is (short: the
        viewer's event table shows one line per entry)."""
        cfg = self.cfg
        what = f"{cfg.controller}+{cfg.observer}, {cfg.reference}" if self.closed else f"open loop, {cfg.drive}"
        sched = ", ".join(f"{f.layer}@{'' if f.when == 'time' else f.when + '>'}{f.at_s:g}" for f in self.faults)
        extra = f", bus faults {', '.join(cfg.bus_faults)}" if cfg.bus_faults else ""
        v = versions()
        return (f"run {self.run_id[:8]}: {what}, {cfg.temperature_c:g} °C, seed {cfg.seed}, "
                f"{self.profile.duration_s:g} s, faults {sched or 'none'}{extra}, {cfg.clock} on {self.bus_spec}; "
                f"hil {v['hil']}, DBC {v['dbc']}")

    # -- the end ------------------------------------------------------------------------------
    def _finish(self, wall0: float) -> dict:
        """Ground truth, the records closed, then the metrics (the real-time writer's frame
        counts are known once it has closed) and metrics.json."""
        wall = time.perf_counter() - wall0
        truth = {"faults": []}
        try:
            if self.sim is not None:
                truth = self.sim.truth()
        except Exception as e:  # scoring without truth is still worth the records
            self.error = (self.error or "") + f"; ground truth unavailable: {e}"
        self._close(truth, self.period.k)
        try:
            metrics = self._metrics(truth, wall)
        except Exception as e:  # never lose the records for a scoring error
            self.status = "failed"
            self.error = (self.error or "") + f"; scoring failed: {type(e).__name__}: {e}"
            metrics = M.json_safe({"schema": M.SCHEMA, "status": self.status, "error": self.error,
                                   "run": {**asdict(self.cfg), "run_id": self.run_id}})
        try:
            write_json_atomic(self.out / "metrics.json", metrics)
        except OSError as e:   # a full or read-only disk: the caller learns it in one line
            metrics["status"] = "failed"
            metrics["error"] = ((metrics.get("error") or "") + f"; metrics.json not written: {e.strerror}").lstrip("; ")
            raise RecordsError(f"{self.out}/metrics.json could not be written ({e.strerror}); the records before it "
                               f"are in {self.out}", metrics) from None
        return metrics

    def _writer_counts(self):
        c = getattr(self, "bus_counts", None) or {}
        return c.get("tx", 0), c.get("rx", 0), c.get("shapes") or {}

    def _close(self, truth: dict, k: int) -> None:
        level = {"completed": "INFO", "interrupted": "WARN"}.get(self.status, "ERROR")
        try:
            self._record_events()
            items = [("event", k * self.ts, f"run {self.status} after {k} samples"
                      + (f": {self.error}" if self.error else ""), level)]
            y = self.trace.y[:max(k, 1)]
            top = float(np.nanmax(y)) if k and np.isfinite(y).any() else 0.0
            for f in truth.get("faults", []):
                items += [("marker", "tracking/fault_true", f["t_fault_s"], top),
                          ("marker", "diagnosis/fault/true", f["t_fault_s"], -1.0),
                          ("event", f["t_fault_s"], f"true breakdown of layer {f['layer']} (ground truth)", "ERROR")]
            self.records.apply(items)
        except Exception as e:
            self.error = (self.error or "") + f"; events not recorded: {e}"
        try:
            if isinstance(self.records, RecordProcess):
                self.bus_counts = self.records.close(k)
            else:
                self.records.samples(k)
                self.records.close()
        except Exception as e:  # a full disk must not cost the metrics
            self.error = (self.error or "") + f"; records not written completely: {e}"
            if self.status == "completed":
                self.status = "failed"
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception:
                pass
        if self.node is not None:
            err = self.node.close()
            if err and self.status != "completed" and isinstance(self.node, NodeProcess):
                last = [ln for ln in err.splitlines() if ln.strip()]
                if last and "stopped" not in last[-1]:
                    self.error = (self.error or "") + f"; node process: {last[-1]}"
        elif self.sim is not None and hasattr(self.sim, "close"):
            self.sim.close()

    def _drift(self, k: int, valid: np.ndarray) -> dict:
        """Open loop: the displacement's drift (least-squares slope, µm/s) and the internal
        thermocouple's trend, each reported only where it means something (decision, issue
        14): the displacement's slope only under a constant drive (a hold: under a sine or a
        step the slope of the whole record is the drive's, not a drift), the thermocouple's
        rate only when it stands out of its noise (more than 3 standard errors of the
        fitted slope; at a constant temperature the fit is noise). ``note`` says why a
        value is null."""
        temps = np.array(self.temps_seen) if self.temps_seen else np.zeros((0, 4))
        t = self.trace.t
        drv = self.profile.values[:k]
        const = k > 10 and float(np.ptp(drv)) < 1e-9
        out = {"um_per_s": _drift_fit(t[:k][valid], self.trace.y[:k][valid]) if const else None,
               "internal_tc_rise_c": float(temps[-1, 3] - temps[0, 3]) if len(temps) > 1 else None,
               "internal_tc_rate_c_per_min": None, "note": []}
        if not const:
            out["note"].append("no displacement drift: the drive is not constant")
        if len(temps) > 10:
            slope, se = _slope_se(temps[:, 0], temps[:, 3])
            if abs(slope) > 3 * se:
                out["internal_tc_rate_c_per_min"] = 60 * slope
            else:
                out["note"].append("no thermocouple rate: its trend is within its noise (3 standard errors)")
        out["note"] = "; ".join(out["note"]) or None
        return out

    def _metrics(self, truth: dict, wall: float) -> dict:
        cfg, k = self.cfg, self.period.k
        tr = self.trace
        t = tr.t[:k]
        closed = self.closed
        y = tr.y[:k]
        valid = np.isfinite(y)
        e = (self.profile.values[:k] - y) if closed else np.zeros(0)
        tracking = {"rmse_um": None, "maxe_um": None, "segments": []}
        if closed and valid.any():
            tracking = M.tracking_metrics(t[valid], e[valid], self.profile.segments, self.profile.peak)
        thresholds = self.ctrl.realloc.thresholds if self.ctrl else (-0.5, -0.6)
        if self.has_obs and valid.any():
            faults, diag = M.fault_metrics(t[valid], e[valid], tr.f_hat[:k][valid], tr.backups[:k][valid] > 0.5,
                                           truth.get("faults", []), thresholds, self.ts, u=tr.u[:k][valid])
        else:
            faults = [{"layer": f["layer"], "t_fault_s": f["t_fault_s"], "t_detected_s": None, "t_backup_on_s": None,
                       "backup_layer": None, "convergence_s": None} for f in truth.get("faults", [])]
            diag = {"false_alarms": 0 if self.has_obs else None,
                    "missed": len(faults) if self.has_obs else None}
        buslog = self.records.buslog if hasattr(self.records, "buslog") else None
        shapes = (buslog.shapes[False] + buslog.shapes[True]) if buslog is not None else None
        dur = max(k, getattr(getattr(self, "link", None), "periods", 0), 1) * self.ts   # fallbacks take bus time too
        answered = np.isfinite(tr.latency[:k])
        lat = tr.latency[:k][answered] * 1e6
        flat = tr.frame_latency[:k][np.isfinite(tr.frame_latency[:k])] * 1e6
        u_done = tr.u[:k][np.isfinite(tr.u[:k])]
        sat = int(np.sum((u_done <= 0.0) | (u_done >= 100.0))) if closed else 0
        mpc = self.ctrl.tracking if self.ctrl is not None and isinstance(self.ctrl.tracking, MPC) else None
        st = self.period.stats
        realtime_clock = cfg.clock == "realtime"
        misses = st.not_applied if realtime_clock else 0
        node = self._node_counts(truth)
        if buslog is not None:
            n_tx, n_rx = buslog.tx_frames, buslog.rx_frames
        else:   # real time: the writer process counted them (known once it has closed: see _close)
            n_tx, n_rx, shapes = self._writer_counts()
        bus = {"frames": n_tx + n_rx, "tx_frames": n_tx, "rx_frames": n_rx,
               "load": P.bus_load(shapes, dur) if shapes else 0.0}
        bus.update({"nominal_bitrate": 1_000_000, "data_bitrate": 5_000_000, "period_load": P.period_load()})
        m = {
            "schema": M.SCHEMA,
            "status": self.status,
            "error": self.error,
            "run": {"controller": cfg.controller, "observer": cfg.observer if closed else None,
                    "temperature_c": cfg.temperature_c, "reference": cfg.reference if closed else None,
                    "drive": cfg.drive, "seed": cfg.seed, "clock": cfg.clock, "bus": self.bus_spec,
                    "duration_s": k * self.ts, "planned_duration_s": self.profile.duration_s,
                    "faults_scheduled": [asdict(f) for f in self.faults], "bus_faults": list(cfg.bus_faults or []),
                    "on_missing": cfg.on_missing, "ki": cfg.ki, "du_weight": cfg.du_weight, "run_id": self.run_id, "name": self.name(),
                    "started_at": _iso(self.started_at), "model": self.model.source,
                    "versions": versions()},
            "records": {"rrd": "run.rrd", "bus_log": f"bus.{cfg.log_format}", "metrics": "metrics.json",
                        # real time: frames the writer fell a whole ring (65536 frames) behind on
                        "bus_log_frames_lost": getattr(getattr(self.records, "ring", None), "lost", 0),
                        "time_base": "sample time (sample index / 2.5 kHz from the run's start)" if not realtime_clock
                        else "receive time, seconds from the first reading"},
            "tracking": tracking,
            "faults": faults,
            "diagnosis": diag,
            "drift": self._drift(k, valid) if not closed else None,
            "saturation": {"samples_at_limit": sat, "fraction": sat / max(int(valid.sum()), 1),
                           "clamped_frames": st.clamped_flags},
            "bus": bus,
            "link": st.as_dict(),
            "bus_faults": self.faulty.summary() if self.faulty is not None else [],
            "node": node,
            "timing": {"steps": k, "wall_s": wall, "loop_s": self.loop_s,
                       "steps_per_s": k / self.loop_s if self.loop_s else None,
                       "realtime_factor": (k * self.ts) / self.loop_s if self.loop_s else None,
                       "deadline_misses": misses, "miss_rate": misses / k if realtime_clock and k else None,
                       "late_frames": st.late_flags, "answered": st.answered,
                       "latency_us": _percentiles(lat),
                       "latency_from_frame_us": _percentiles(flat),
                       "hygiene": self.hygiene or None},
            "controller_stats": {"mpc_failures": mpc.failures if mpc else None,
                                 "mpc_inaccurate": mpc.inaccurate if mpc else None,
                                 "mpc_solves": mpc.solves if mpc else None,
                                 "mpc_exact": mpc.exact if mpc else None,
                                 "mpc_active_set": mpc.active_set if mpc else None},
            "warnings": list(self.warnings),
            "truth": {"temperature_c": truth.get("temperature_c"), "psi": truth.get("psi"),
                      "alive": truth.get("alive"), "bad_frames": truth.get("bad_frames")},
        }
        m["verdict"] = V.verdict(m, cfg)
        return M.json_safe(m)

    def _node_counts(self, truth: dict) -> dict:
        """The node's own counts: its last NODE_STATUS (what a real board reports) and, for
        the virtual node, its timer figures from the simulation channel."""
        s = self.node_status or {}
        out = {"late_commands": s.get("LateCommands"), "clock_slips": s.get("ClockSlips"),
               "bad_crc": s.get("BadCrc"), "bad_counter": s.get("BadCounter"),
               "watchdog_trips": s.get("WatchdogTrips"), "state": {0: "boot", 1: "ready", 2: "running",
                                                                   3: "safe"}.get(s.get("State"))}
        if truth.get("late_commands") is not None:   # the simulation channel has the exact counts
            out["late_commands"] = truth["late_commands"]
            out["clock_slips"] = truth.get("clock_slips")
            out["watchdog_trips"] = truth.get("watchdog_trips")
            out["state"] = truth.get("state")
        if truth.get("timer"):
            out["timer"] = truth["timer"]
        return out


def _percentiles(us: np.ndarray) -> dict | None:
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)),
            "max": float(us.max())} if us.size else None


def _iso(t: float | None) -> str | None:
    if t is None:
        return None
    import datetime
    return datetime.datetime.fromtimestamp(t, tz=datetime.timezone.utc).isoformat(timespec="milliseconds")


def _drift_fit(t: np.ndarray, y: np.ndarray) -> float | None:
    return float(np.polyfit(t, y, 1)[0]) if len(t) > 10 else None


def _slope_se(t: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of y(t) and its standard error."""
    tc = t - t.mean()
    sxx = float(np.sum(tc * tc))
    slope = float(np.sum(tc * (y - y.mean())) / sxx)
    resid = y - (y.mean() + slope * tc)
    se = float(np.sqrt(np.sum(resid * resid) / max(len(t) - 2, 1) / sxx))
    return slope, se


def run(cfg: RunConfig) -> dict:
    return Run(cfg).execute()
