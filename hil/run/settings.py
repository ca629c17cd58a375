"""What a run is asked to do: the controller, observer and reference choices, the fault
schedule and the whole run configuration, checked with errors that name the option.

Kept apart from hil.run.engine (which imports the controllers, the node and rerun) so that the
command line can build its parser and check a configuration without those imports.
"""
from __future__ import annotations

from dataclasses import dataclass

from hil.errors import ConfigError
from hil.run.faults import PAPER_FAULTS, FaultSpec, parse_faults  # noqa: F401

CONTROLLERS = ("pid", "mpc", "fffb", "open-loop")
THRESHOLD_CHOICES = ("eq3", "table", "refined")   # hil identify --thresholds
OBSERVERS = ("fdesmo", "smo", "scheduled", "none")


@dataclass
class RunConfig:
    controller: str = "mpc"
    observer: str = "fdesmo"
    temperature_c: float = 23.0
    reference: str = "paper"
    drive: str | None = None
    #: Fault specs (FaultSpec.parse, 'paper', 'none'). None, the default: the paper's two
    #: breakdowns for a closed loop on the paper reference, those that fall inside the
    #: run (a shortened run keeps the first); nothing otherwise. An explicit spec after
    #: the run's end is an error (hil.run.engine).
    faults: list | None = None
    seed: int = 0
    duration_s: float | None = None
    #: None: hil-local on the lock-step clock, hil-ipc on the real-time clock (hil.interfaces.spec.default_bus)
    bus: str | None = None
    clock: str = "lockstep"
    out: str = "runs/run"
    node: str = "inprocess"          # inprocess | external
    sim: str | None = None           # HOST:PORT of an external node's simulation channel
    model: str | None = None
    log_format: str = "blf"
    ki: float | None = None
    #: MPC: the weight r_du on command changes (1/V^2; default 2e-5, the paper's 0.01).
    du_weight: float | None = None
    p0: float | None = None
    progress: bool = True
    strict_rerun: bool = False
    node_timeout_s: float = 2.0
    noise_um: float | None = None
    #: Node watchdog, in periods. Default 25 (10 ms) on the lock-step clock; 250 (100 ms)
    #: on the real-time clock, where an in-process node shares the interpreter with the
    #: bench and Python's scheduling jitter alone reaches several ms (p99 3.5 ms here).
    watchdog_periods: int | None = None
    #: Overrides of the in-process node's plant parameters (firmware_model.params.PlantParams
    #: field -> value), e.g. to generate sweeps of a non-default actuator for identification.
    plant: dict | None = None
    #: Heater setpoint sent over the board protocol (NODE_CONTROL) before the run, and an
    #: idle warm-up fast-forwarded on the lock-step clock first (thermal-expansion tests,
    #: Sec. II-C: heat at 1 °C/min, then measure the drift while heating goes on).
    setpoint_c: float | None = None
    warmup_s: float = 0.0
    #: The longest run accepted (hil.validate: a run keeps its record in memory).
    max_duration_s: float = 600.0
    #: Bus faults to inject (hil.interfaces.faults: KIND:DIRECTION[:PARAM][@START[-END]|:RATE%]).
    bus_faults: list | None = None
    #: What the bench sends for a sample whose reading did not come in time: "hold" the last
    #: command, or "ramp" it towards 0 V at ramp_v_per_s (hil.run.period).
    on_missing: str = "hold"
    ramp_v_per_s: float = 250.0
    #: Lock-step with a node in another process: wait this long for a reading before the
    #: fallback command (a lost command or reading costs one sample, not the run).
    answer_timeout_s: float = 0.05
    #: Lock-step node's wall-clock watchdog (NODE_CONTROL LockstepTimeout), 0.01-2.55 s.
    lockstep_timeout_s: float = 1.0
    #: Real time: a run whose deadline misses exceed this fraction of its samples ends with
    #: a failed verdict (hil.scoring.verdict).
    max_miss_rate: float = 0.005
    #: Limits on any metric (hil.scoring.verdict.Limit: "tracking.segments.100Hz.rmse_um < 0.2"), checked
    #: into the verdict with the built-in ones.
    limits: list | None = None
    #: Real time: the scheduling policy asked for (SCHED_FIFO where permitted, else normal)
    #: and whether the bench and the node are pinned to CPUs of their own.
    sched: str = "fifo"
    pin_cpus: bool = True
    #: A name put before the recording's own (controller, observer, temperature, seed):
    #: campaigns give each case its id (step/case), so a viewer holding all cases lists them by it.
    label: str | None = None

    def validate(self) -> None:
        """Every field: type, finiteness, range (hil.validate), and the combinations; one
        line naming the option. Used by ``hil run`` and, per case, by campaigns (``hil
        campaign check`` runs exactly this)."""
        from hil import validate as V
        from hil.interfaces.faults import BusFaultSpecError, parse_bus_faults
        V.text("--controller", self.controller, choices=CONTROLLERS)
        V.text("--observer", self.observer, choices=OBSERVERS)
        V.text("--clock", self.clock, choices=("lockstep", "realtime"))
        V.text("--on-missing", self.on_missing, choices=("hold", "ramp"))
        V.text("--sched", self.sched, choices=("fifo", "other"))
        V.text("--log-format", self.log_format, choices=("asc", "blf"))
        V.text("--node", self.node, choices=("inprocess", "external"))
        V.text("--reference", self.reference)
        V.text("--out", self.out)
        V.number("--temperature", self.temperature_c, lo=-40.0, hi=150.0, unit="°C")
        V.number("--seed", self.seed, lo=0, hi=V.SEED_MAX, integer=True)
        V.number("--max-duration", self.max_duration_s, lo=0, lo_open=True, hi=V.HARD_MAX_DURATION_S, unit="s")
        if self.duration_s is not None:
            V.number("--duration", self.duration_s, lo=0, lo_open=True, hi=self.max_duration_s, unit="s (raise "
                     "--max-duration for a longer run)" if self.max_duration_s < V.HARD_MAX_DURATION_S else "s")
        V.number("--lockstep-timeout", self.lockstep_timeout_s, lo=0.01, hi=2.55, unit="s")
        V.number("--max-miss-rate", self.max_miss_rate, lo=0.0, hi=1.0)
        V.number("--node-timeout", self.node_timeout_s, lo=0, lo_open=True, hi=3600.0, unit="s")
        V.number("answer_timeout_s", self.answer_timeout_s, lo=0, lo_open=True, hi=60.0, unit="s")
        V.number("ramp_v_per_s", self.ramp_v_per_s, lo=0, lo_open=True, hi=1e6, unit="V/s")
        V.number("--warmup", self.warmup_s, lo=0.0, hi=V.MAX_WARMUP_S, unit="s")
        if self.setpoint_c is not None:
            V.number("--setpoint", self.setpoint_c, lo=0.0, hi=150.0, unit="°C")
        if self.watchdog_periods is not None:
            V.number("--watchdog", self.watchdog_periods, lo=1, hi=255, integer=True, unit="periods")
        if self.ki is not None:
            V.number("--ki", self.ki, lo=0.0, hi=1e6, unit="V/(µm s)")
        if self.limits is not None:
            if isinstance(self.limits, str) or not isinstance(self.limits, (list, tuple)):
                raise ConfigError(f"--limit: expected a list of limits, got {self.limits!r}")
            from hil.scoring.verdict import parse_limit
            for text in self.limits:
                try:
                    parse_limit(text)
                except ValueError as e:
                    raise ConfigError(f"--limit: {e}") from None
        if self.du_weight is not None:
            V.number("--du-weight", self.du_weight, lo=0.0, hi=1e3, unit="1/V²")
        if self.p0 is not None:
            V.number("p0", self.p0, lo=0, lo_open=True, hi=1e12)
        if self.noise_um is not None:
            V.number("--noise", self.noise_um, lo=0.0, hi=1.0, unit="µm RMS")
        for name in ("sim", "model", "drive"):
            v = getattr(self, name)
            if v is not None:
                V.text(f"--{name}", v)
        if self.bus is not None:
            V.text("--bus", self.bus)
        if self.bus_faults is not None and not isinstance(self.bus_faults, (list, tuple)):
            raise ConfigError(f"--bus-fault: expected a list of specs, got {self.bus_faults!r}")
        try:
            parse_bus_faults(self.bus_faults)
        except BusFaultSpecError as e:
            raise ConfigError(str(e)) from None
        if self.faults is not None and not isinstance(self.faults, (list, tuple)):
            raise ConfigError(f"--fault: expected a list of fault specs, got {self.faults!r}")
        if self.controller == "open-loop" and not self.drive:
            raise ConfigError("--controller open-loop needs --drive (sine:F:VLO:VHI, step:T:V0:V1, chirp:..., csv:PATH)")
        if self.drive and self.controller != "open-loop":
            raise ConfigError("--drive is for --controller open-loop; closed-loop runs take --reference")
        if self.node == "external" and not self.sim:
            # a real board: no simulation channel, so nothing can be injected into it
            if self.faults or self.noise_um is not None or self.warmup_s:
                raise ConfigError("--fault, --noise and --warmup act through the virtual node's simulation channel: "
                                  "with --node external they need --sim HOST:PORT (a real board has no such channel; "
                                  "run it with --fault none)")
        if self.plant is not None:
            plant_params(self.plant)
        parse_faults(self.faults)

    def fault_specs(self, duration_s: float) -> tuple[list[str], bool]:
        """(specs, explicit): the schedule asked for, or the default one (see ``faults``)."""
        if self.faults is not None:
            return list(self.faults), True
        if self.reference != "paper" or self.controller == "open-loop":
            return [], False
        return [f for f in PAPER_FAULTS if FaultSpec.parse(f).at_s < duration_s], False


def plant_params(plant: dict, where: str = "plant"):
    """A node plant override table -> PlantParams, every key and value checked (unknown
    keys refused by name, numbers finite and in range, the PI table consistent)."""
    from firmware_model.params import PlantParams
    from hil import validate as V
    if not isinstance(plant, dict):
        raise ConfigError(f"{where}: expected a table of node plant parameters, got {plant!r}")
    known = set(PlantParams.__dataclass_fields__)
    bad = sorted(set(plant) - known)
    if bad:
        raise ConfigError(f"{where}: unknown parameter(s) {bad}; expected some of {sorted(known)}")
    bounds = {"k_m": (0, 1e12), "b_m": (0, 1e8), "kd33_m": (0, 1e6), "cold_hysteresis_per_c": (0, 1),
              "expansion_um_per_c": (0, 100), "disturbance_um": (0, 1), "noise_um": (0, 1)}
    kw = {}
    for k, v in plant.items():
        if k in bounds:
            lo, hi = bounds[k]
            kw[k] = V.number(k, v, lo=lo, hi=hi, lo_open=k in ("k_m", "b_m", "kd33_m"), where=f"{where}.")
        elif k == "n_nominal":
            kw[k] = V.number(k, v, lo=1, hi=8, integer=True, where=f"{where}.")
        elif k == "expansion_tau_s":
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0):
                raise ConfigError(f"{where}.{k}: expected a number > 0 (inf: no relaxation), got {v!r}")
            kw[k] = float(v)
        elif k in ("pi_weights", "pi_thresholds"):
            if not isinstance(v, (list, tuple)) or not v:
                raise ConfigError(f"{where}.{k}: expected a list of numbers, got {v!r}")
            kw[k] = tuple(V.number(f"{k}[{i}]", x, lo=-10 if k == "pi_weights" else 0, hi=10 if k == "pi_weights"
                                   else 100, where=f"{where}.") for i, x in enumerate(v))
        elif k == "psi_points":
            if not isinstance(v, (list, tuple)) or len(v) < 2 or not all(isinstance(p, (list, tuple)) and len(p) == 2
                                                                           for p in v):
                raise ConfigError(f"{where}.psi_points: expected [[temperature, psi], ...] with at least two points, "
                                  f"got {v!r}")
            kw[k] = tuple((V.number("psi_points temperature", a, lo=-100, hi=300, where=f"{where}."),
                           V.number("psi_points psi", b, lo=0.1, hi=10, where=f"{where}.")) for a, b in v)
        else:
            kw[k] = v
    try:
        p = PlantParams(**kw)
        p.validate()
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from None
    return p
