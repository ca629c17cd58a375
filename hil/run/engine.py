"""One bench run: closed loop (or open-loop drive) against the node, over CAN only.

    Run(cfg)        every check (hil.run.prepare), the controller built
    Run.execute()   claim the folder -> records -> (real time: the machine) -> node -> bus
                    -> START -> the clock's loop
                    -> STOP (on every exit) -> ground truth -> records closed -> metrics.json

The run asks its clock (hil.run.clocks: lock-step or real time) for everything that
differs between them: where the node lives, which records writer runs, the real-time
hygiene, the watchdog's default, the time base and the loop. The period itself (a
reading in, a command out) is hil.run.period; the bench's end of the bus hil.run.link;
what the node reports of itself hil.run.reports; the metrics document hil.scoring. In
every case only frames pass between bench and node, and the ground truth (true faults,
psi) comes through the simulation channel after the run, for scoring only.
"""
from __future__ import annotations

import json
import signal
import sys
import threading
import time
import uuid
from dataclasses import asdict
from pathlib import Path

import numpy as np

from firmware_model import protocol as P

from hil import versions
from hil.calibration import Calibration
from hil.errors import ConfigError, HilError, RecordsError
from hil.interfaces.spec import open_bus, parse_bus
from hil.jsonio import json_safe, write_json_atomic
from hil.progress import Progress
from hil.run import describe
from hil.run.clocks import clock_of
from hil.run.control import build_controller, warm_up
from hil.run.link import Link
from hil.run.nodes import ExternalNode
from hil.run.period import Period
from hil.run.prepare import prepare
from hil.run.reports import NodeReports
from hil.run.settings import RunConfig
from hil.scoring import metrics as M
from hil.scoring.document import RunFacts, document


class Run:
    """Everything of one run; ``execute()`` returns the metrics dict."""

    def __init__(self, cfg: RunConfig):
        prep = prepare(cfg)     # every check a run makes: hil campaign check makes the same ones
        self.cfg = cfg
        self.clock = clock_of(cfg.clock)
        self.cal = Calibration()
        self.ts = self.cal.ts
        self.model = prep.model
        self.ctrl = build_controller(cfg, self.model, self.ts)
        self.preview = prep.preview
        self.profile = prep.profile
        self.n_steps = prep.n_steps
        self.faults = prep.faults
        self.bus_spec = prep.bus
        self.spec = parse_bus(self.bus_spec)
        self.out = Path(cfg.out)
        self.run_id = uuid.uuid4().hex
        self.status, self.error = "created", None     # error: why the run failed, or what went wrong at its end
        self.closed = cfg.controller != "open-loop"
        self.has_obs = self.closed and cfg.observer != "none"
        self.events: list = []          # (t, text, level) not yet recorded
        self.warnings: list[str] = []   # said once each: metrics.json "warnings", stderr, a WARN event
        self.loop_s: float | None = None
        self.hygiene: dict = {}
        self.started_at = None
        self.bus_counts: dict = {}
        self.node = self.bus = self.faulty = self.link = self.reports = self.measured_c = None
        self._stop_requested = False

    # -- set-up -----------------------------------------------------------------------------
    def _claim_folder(self) -> None:
        """hil.run.engine.claim_folder: the folder this run's, its lock held."""
        self._lock, self.started_at, self._running = claim_folder(self.out, self.cfg, self.bus_spec, self.run_id)

    def _records(self):
        cfg = self.cfg
        thresholds = self.ctrl.realloc.thresholds if self.ctrl else (-0.5, -0.6)
        kw = dict(run_id=self.run_id, name=describe.recording_name(cfg, self.run_id, self.closed),
                  closed=self.closed, observer=self.has_obs, reference=self.profile.values if self.closed else None,
                  ranges=describe.view_ranges(self.profile.peak if self.closed else 8.0, cfg.temperature_c),
                  log_format=cfg.log_format, strict=cfg.strict_rerun, clock=cfg.clock, thresholds=thresholds,
                  started=self.started_at, running=json_safe(self._running), live=cfg.live,
                  live_decimate=cfg.live_every(),
                  zoom=describe.zoom(self.profile.segments, self.n_steps * self.ts) if self.closed else None)
        return self.clock.records(self.out, self.n_steps, self.ts, kw, cfg)

    def _place_node(self):
        cfg = self.cfg
        if cfg.node == "external":
            return ExternalNode(cfg.sim, seed=cfg.seed, clock=cfg.clock, temperature_c=cfg.temperature_c)
        return self.clock.place_node(cfg, self.spec,
                                     lambda: warm_up(cfg, self.model, self.profile, self.cal, self.preview))

    def _open_bus(self):
        bus = open_bus(self.spec)
        if self.cfg.bus_faults:
            from hil.interfaces.faults import FaultyBus, parse_bus_faults
            self.faulty = FaultyBus(bus, parse_bus_faults(self.cfg.bus_faults), seed=self.cfg.seed,
                                    clock=lambda: self.link.clock(), on_event=self._on_bus_fault)
            return self.faulty
        return bus

    def _control(self, req: int, setpoint_c: float | None = None) -> None:
        cfg = self.cfg
        data = P.codec("NODE_CONTROL").encode({"Request": req,
                                               "WatchdogPeriods": cfg.watchdog_periods or self.clock.watchdog_periods,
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
        """An injected bus fault, as an event on the recording's time (hil.run.link)."""
        self.events.append((self.link.time.event(t), f"bus fault {spec}: {text}", "WARN"))

    def _sim_setup(self, sim) -> None:
        """What the simulation channel sets before the run (temperature, noise, the fault
        schedule, a warm-up); the heater setpoint goes over the bus, as to a real board."""
        cfg = self.cfg
        if sim is not None:
            sim.set_temperature(cfg.temperature_c)
            if cfg.noise_um is not None:
                sim.set_noise(noise_um=cfg.noise_um)
            for f in self.faults:
                sim.break_layer(f.layer, at_s=f.at_s, when=f.when)
        if cfg.setpoint_c is not None:
            self._control(P.REQ_NONE, cfg.setpoint_c)
            if self.node.pump:
                self.node.pump()
        if sim is not None and cfg.warmup_s:
            sim.fast_forward(cfg.warmup_s)

    # -- the run ----------------------------------------------------------------------------
    def execute(self) -> dict:
        try:
            return self._execute()
        finally:
            if self._machine is not None:     # after _finish: the node has stopped
                self._machine.release()
            if self._lock is not None:
                self._lock.release()

    _lock = _machine = None

    def _execute(self) -> dict:
        cfg = self.cfg
        self._claim_folder()
        self.records = self._records()
        self.trace = self.records.trace
        self.period = Period(trace=self.trace, ctrl=self.ctrl, reference=self.profile.values if self.closed else None,
                             drive=None if self.closed else self.profile.values, cal=self.cal, preview=self.preview,
                             on_missing=cfg.on_missing, ramp_v_per_s=cfg.ramp_v_per_s, events=self.events)
        self.reports = NodeReports(records=self.records, ctrl=self.ctrl, model=self.model, stats=self.period.stats,
                                   events=self.events, warn=self._warn,
                                   scheduled=self.has_obs and cfg.observer == "scheduled")
        wall0 = time.perf_counter()
        with _StopOnCtrlC(self):
            try:
                self._machine = self.clock.claim_machine(
                    {"out": str(self.out)}, lambda text: cfg.progress and print(f"hil run: {text}", file=sys.stderr),
                    lambda: self._stop_requested)
                if self._machine is not None:
                    self.hygiene["machine"] = self._machine.report
                self.node = self._place_node()
                self.records.start()
                self.bus = self._open_bus()
                self.link = Link(self.bus, pump=self.node.pump, log=self.records.log, on_other=self.reports.on_frame,
                                 stats=self.period.stats, time_base=self.clock.time_base(self.ts))
                self._sim_setup(self.node.sim)
                self.status = "running"
                self.records.apply([("event", 0.0, describe.description(
                    cfg, run_id=self.run_id, closed=self.closed, faults=self.faults,
                    duration_s=self.profile.duration_s, bus=self.bus_spec), "INFO")])
                self._loop()
                if self._stop_requested:
                    raise KeyboardInterrupt
                self.status = "completed"
            except KeyboardInterrupt:
                self.status, self.error = "interrupted", "interrupted by the user (Ctrl-C)"
            except HilError as e:
                self.status, self.error = "failed", str(e)
            except OSError as e:    # a record that cannot be written (disk full, read-only): not a bug
                self.status = "failed"
                self.error = f"records: {e.strerror or e}" + (f" ({e.filename})" if getattr(e, "filename", None)
                                                              else "")
            except Exception as e:  # record what we have, then re-raise for the CLI
                self.status, self.error = "failed", f"{type(e).__name__}: {e}"
                self._finish(wall0)
                raise
        return self._finish(wall0)

    def _periodic(self, k: int) -> bool:
        """Between periods: the stop request, the records, the progress line; True: stop."""
        if self._stop_requested:
            return True
        if self.events or self.period.backup_events:
            self._record_events()
        self.records.between(k)
        self.prog.update(k)
        return False

    def _record_events(self) -> None:
        self.records.apply(self.period.take_events())

    def _loop(self) -> None:
        cfg = self.cfg
        self.prog = Progress(self.n_steps, f"hil run {cfg.controller}", cfg.progress)
        last_start = [0.0]

        def restart():
            if time.monotonic() - last_start[0] > 0.01:
                last_start[0] = time.monotonic()
                self._control(P.REQ_START)

        hyg = self.clock.hygiene(cfg)
        if hyg is not None:      # before START: the collector's last sweep must not delay a sample
            self.hygiene["bench"] = hyg.apply()
        restart()
        t_loop = time.perf_counter()
        try:
            self.clock.loop(self.period, self.link, cfg=cfg, n=self.n_steps, trace=self.trace,
                            periodic=self._periodic, restart=restart)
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
            pump = self.node.pump
            if pump:
                pump()
            self.link.drain(0.0 if pump else 0.05, self.period.sample0)
        except Exception as e:  # a bus that is gone: the node's watchdog takes over
            self.error = (self.error or "") + f"; STOP could not be sent: {e}"

    # -- the end ------------------------------------------------------------------------------
    def _finish(self, wall0: float) -> dict:
        """Ground truth, the records closed, then the metrics (the real-time writer's frame
        counts are known once it has closed) and metrics.json."""
        wall = time.perf_counter() - wall0
        truth = {}          # no simulation channel (a real board): nothing is known beyond the frames
        if self.reports is not None:
            self.measured_c = self.reports.chamber_temperature(self.cfg.temperature_c)
        try:
            sim = self.node.sim if self.node is not None else None
            if sim is not None:
                truth = sim.truth()
        except Exception as e:  # scoring without truth is still worth the records
            self.error = (self.error or "") + f"; ground truth unavailable: {e}"
        self._close(truth, self.period.k)
        try:
            metrics = document(self._facts(truth, wall))
        except Exception as e:  # never lose the records for a scoring error
            self.status = "failed"
            self.error = (self.error or "") + f"; scoring failed: {type(e).__name__}: {e}"
            metrics = json_safe({"schema": M.SCHEMA, "status": self.status, "error": self.error,
                                 "run": {**asdict(self.cfg), "run_id": self.run_id}})
        try:
            write_json_atomic(self.out / "metrics.json", metrics)
        except OSError as e:   # a full or read-only disk: the caller learns it in one line
            metrics["status"] = "failed"
            metrics["error"] = ((metrics.get("error") or "") + f"; metrics.json not written: {e.strerror}").lstrip("; ")
            k = self.period.k if getattr(self, "period", None) is not None else 0
            raise RecordsError(_unwritten(self.out, e.strerror, k * self.ts, self.n_steps * self.ts), metrics) from None
        return metrics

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
            self.bus_counts = self.records.close(k)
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
            last = [ln for ln in (err or "").splitlines() if ln.strip()]
            if last and self.status != "completed" and "stopped" not in last[-1]:
                self.error = (self.error or "") + f"; node process: {last[-1]}"

    def _facts(self, truth: dict, wall: float) -> RunFacts:
        cfg, k = self.cfg, self.period.k
        return RunFacts(
            status=self.status, error=self.error, run=self._run_block(k), k=k, ts=self.ts, trace=self.trace,
            records={"rrd": "run.rrd", "bus_log": f"bus.{cfg.log_format}", "metrics": "metrics.json",
                     # real time: frames the writer fell a whole ring behind on
                     "bus_log_frames_lost": self.records.frames_lost, "time_base": self.clock.time_base_note},
            reference=self.profile.values if self.closed else None, drive=None if self.closed else self.profile.values,
            segments=self.profile.segments, peak=self.profile.peak, observer=self.has_obs,
            thresholds=self.ctrl.realloc.thresholds if self.ctrl else (-0.5, -0.6), truth=truth,
            link=self.period.stats.as_dict(), link_periods=self.link.periods if self.link is not None else 0,
            misses_are_deadlines=self.clock.misses_are_deadlines, bus_counts=self.bus_counts,
            bus_faults=self.faulty.summary() if self.faulty is not None else [],
            node_status=self.reports.status, temps=self.reports.temps, wall_s=wall, loop_s=self.loop_s,
            hygiene=self.hygiene, controller_stats=self.ctrl.stats() if self.ctrl is not None else {},
            warnings=self.warnings, limits=cfg.limits or [],
            miss_rate_limit=cfg.max_miss_rate if self.clock.misses_are_deadlines else None)

    def _run_block(self, k: int) -> dict:
        """metrics.json "run": what the run was asked to do, and where it ran."""
        cfg = self.cfg
        return {**_asked(cfg, self.closed), "measured_temperature_c": self.measured_c, "bus": self.bus_spec,
                "duration_s": k * self.ts, "planned_duration_s": self.profile.duration_s,
                "faults_scheduled": [asdict(f) for f in self.faults], "run_id": self.run_id,
                "name": describe.recording_name(cfg, self.run_id, self.closed), "started_at": _iso(self.started_at),
                "model": self.model.source, "versions": versions()}


def claim_folder(out: Path, cfg, bus_spec: str, run_id: str):
    """A run folder holds one run: before anything in it is replaced, metrics.json says
    that this run has it (status running), so a run killed at any moment never leaves
    another run's metrics beside its recording; and the run holds the folder's lock
    (hil.records.salvage.RunLock) while it lives, so a folder saying running with nobody
    holding it is a killed run's. A bus log of the other format left by an earlier run
    would pass for this run's: it goes. Returns (the lock, the wall-clock start, the
    running document)."""
    from hil import validate as V
    from hil.records.salvage import RunLock
    V.writable_folder("--out", out)
    try:
        lock = RunLock(out, owner=True)
    except OSError as e:
        raise ConfigError(f"--out {out}: cannot write there: {e.strerror}") from None
    started_at = time.time()
    running = {"schema": M.SCHEMA, "status": "running",
               "run": {**asdict(cfg), "bus": bus_spec, "run_id": run_id, "started_at": _iso(started_at)}}
    try:
        write_json_atomic(out / "metrics.json", running)
    except OSError as e:
        lock.release()
        raise ConfigError(f"--out {out}: cannot write metrics.json there: {e.strerror}") from None
    for other in ("blf", "asc"):
        if other != cfg.log_format:
            (out / f"bus.{other}").unlink(missing_ok=True)
    return lock, started_at, running


def _unwritten(out: Path, why: str, at_s: float, planned_s: float) -> str:
    """The one line for records the disk did not take: what was kept, what was lost."""
    try:
        p = (json.loads((out / "metrics.json").read_text()).get("progress") or {}).get("run_time_s")
    except (OSError, ValueError):
        p = None
    kept = (f"metrics.json as last written (status running, progress {p:.2f} s)" if p is not None
            else "metrics.json as the run started it (status running)")
    return (f"{out}: the records could not be finished ({why}): the run stopped at {at_s:.2f} s of {planned_s:.2f} s; "
            f"kept: run.rrd and the bus log as far as they reached the disk, {kept}; lost: the rest, and the final "
            f"metrics (make room, then 'hil salvage {out}' finishes the records)")


def _asked(cfg, closed: bool) -> dict:
    """metrics.json "run": the settings the run was asked for (None where they do not apply)."""
    return {"controller": cfg.controller, "observer": cfg.observer if closed else None,
            "temperature_c": cfg.temperature_c, "reference": cfg.reference if closed else None,
            "drive": cfg.drive, "seed": cfg.seed, "clock": cfg.clock, "bus_faults": list(cfg.bus_faults or []),
            "on_missing": cfg.on_missing, "ki": cfg.ki, "du_weight": cfg.du_weight, "p0": cfg.p0,
            "bumpless": cfg.bumpless if closed else None}


class _StopOnCtrlC:
    """Ctrl-C asks the loop to stop at the next period boundary, so no writer is cut in
    the middle of a frame; a second Ctrl-C aborts at once (main thread only)."""

    def __init__(self, run: Run):
        self.run = run
        self.prev = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.prev = signal.getsignal(signal.SIGINT)

            def on_sigint(signum, frame):
                if self.run._stop_requested:
                    raise KeyboardInterrupt
                self.run._stop_requested = True
            signal.signal(signal.SIGINT, on_sigint)
        return self

    def __exit__(self, *exc):
        if self.prev is not None:
            signal.signal(signal.SIGINT, self.prev)
        return False


def _iso(t: float | None) -> str | None:
    if t is None:
        return None
    import datetime
    return datetime.datetime.fromtimestamp(t, tz=datetime.timezone.utc).isoformat(timespec="milliseconds")


def run(cfg: RunConfig) -> dict:
    return Run(cfg).execute()
