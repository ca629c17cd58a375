"""What a run is asked to do: the controller, observer and reference choices, the fault
schedule and the whole run configuration, checked with errors that name the option.

Kept apart from hil.run.engine (which imports the controllers, the node and rerun) so that the
command line can build its parser and check a configuration without those imports.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field, fields

from hil import validate as V
from hil.errors import ConfigError
from hil.run.faults import PAPER_FAULTS, FaultSpec, parse_faults
from hil.scoring.verdict import LIMIT_HELP

CONTROLLERS = ("pid", "mpc", "fffb", "open-loop")
LIVE_DECIMATE_REALTIME = 10    # the live view's default on the real-time clock (RunConfig.live_decimate)
OBSERVERS = ("fdesmo", "smo", "scheduled", "none")


@dataclass(frozen=True)
class Setting:
    """How one field of ``RunConfig`` is asked for, defaulted and checked: the ``hil run``
    option (``flag``; None: not on the command line), its help, and the bounds every
    value is held to (hil.validate), the same for the command line, campaign cases and
    the Python API. ``key`` is the campaign's name for it where that differs from the
    field's (the axes of a step's matrix are plural: ``temperatures``); ``steps`` are the
    campaign step kinds that take it as a key of their own."""
    flag: str | None = None
    help: str = ""
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    integer: bool = False
    choices: tuple | None = None
    key: str | None = None
    steps: tuple = ()
    metavar: str | None = None
    repeat: bool = False       # a list: the option is given once per item
    const: object = None       # an option without a value sets the field to this (--realtime, --quiet)
    env: str | None = None     # on the command line, the default comes from this environment variable


def _s(default, **meta):
    kw = {"default_factory": default} if callable(default) else {"default": default}
    return field(metadata={"setting": Setting(**meta)}, **kw)


def setting_of(name: str) -> Setting:
    return RunConfig.__dataclass_fields__[name].metadata["setting"]


def label(name: str, campaign: bool = False) -> str:
    """How an error names the field: its option at the command line, its key in a campaign."""
    st = setting_of(name)
    if campaign:
        return st.key or name
    return name if st.flag is None or st.const is not None else st.flag   # --realtime, --quiet: no value to name


def settings():
    """(field name, type text, default, Setting) for every field, in declaration order."""
    for f in fields(RunConfig):
        yield f.name, f.type, f.default, f.metadata["setting"]


@dataclass
class RunConfig:
    controller: str = _s("mpc", flag="--controller", choices=CONTROLLERS, key="controllers",
                         help="tracking controller (default mpc)")
    observer: str = _s("fdesmo", flag="--observer", choices=OBSERVERS, key="observers",
                       help="fault observer (default fdesmo)")
    temperature_c: float = _s(23.0, flag="--temperature", unit="°C", lo=-40.0, hi=150.0, key="temperatures",
                              help="chamber temperature, °C (default 23)")
    reference: str = _s("paper", flag="--reference", steps=("run", "montecarlo"),
                        help="paper (default: 1/50/100 Hz profile in 10-90%% of stroke), paper-literal (1-10 µm), "
                             "sine:F:LO:HI, step:T:LO:HI, csv:PATH (t_s, µm)")
    drive: str | None = _s(None, flag="--drive", key="drives",
                           help="open-loop drive (with --controller open-loop): sine:F:VLO:VHI, step:T:V0:V1, "
                                "chirp:F0:F1:VLO:VHI, csv:PATH (t_s, V)")
    #: Fault specs (FaultSpec.parse, 'paper', 'none'). None, the default: the paper's two
    #: breakdowns for a closed loop on the paper reference, those that fall inside the
    #: run (a shortened run keeps the first); nothing otherwise. An explicit spec after
    #: the run's end is an error (hil.run.prepare).
    faults: list | None = _s(None, flag="--fault", repeat=True, metavar="SPEC",
                             help="breakdown: LAYER@TIME, 'LAYER@max>TIME', 'LAYER@min>TIME' (quoted: > is the "
                                  "shell's), 'paper' ('3@max>1.4' and '5@min>3.1', the default for the paper "
                                  "reference) or 'none'; repeatable")
    seed: int = _s(0, flag="--seed", lo=0, hi=V.SEED_MAX, integer=True, key="seeds")
    duration_s: float | None = _s(None, flag="--duration", unit="s", steps=("run", "characterize", "montecarlo"),
                                  help="seconds (default: the reference's length; at most --max-duration)")
    #: None: hil-local on the lock-step clock, hil-ipc on the real-time clock (hil.run.clocks)
    bus: str | None = _s(None, flag="--bus", env="HIL_BUS",
                         help="hil-local (default on the lock-step clock: in this process), hil-ipc (default with "
                              "--realtime: between processes of this machine), socketcan:vcan0, or any python-can "
                              "interface:channel (env HIL_BUS)")
    clock: str = _s("lockstep", flag="--realtime", const="realtime", choices=("lockstep", "realtime"),
                    help="real-time clock: the node samples at 2.5 kHz on its own, in a process this run starts")
    out: str = _s("runs/run", flag="--out", help="output folder (default runs/run)")
    node: str = _s("inprocess", flag="--node", choices=("inprocess", "external"),
                   help="inprocess (default) or external (a 'hil node' process on --bus)")
    #: HOST:PORT of an external node's simulation channel
    sim: str | None = _s(None, flag="--sim", help="HOST:PORT of an external node's simulation channel")
    #: The virtual node's firmware: the C one (firmware_model/firmware, the default where it is
    #: built) or the Python one (firmware_model/node.py); None: the default.
    firmware: str | None = _s(None, flag="--firmware", choices=("c", "python"),
                              help="the virtual node's firmware: c (default where it is built) or python")
    model: str | None = _s(None, flag="--model", steps=("run", "montecarlo"),
                           help="model file (TOML from 'hil identify') for MPC/FFFB/observers")
    log_format: str = _s("blf", flag="--log-format", choices=("blf", "asc"), help="bus log format (default blf)")
    ki: float | None = _s(None, flag="--ki", unit="V/(µm s)", lo=0.0, hi=1e6, steps=("run",),
                          help="integral gain, V/(µm s) (default 7000 = paper's 1000 on bench signals)")
    #: MPC: the weight r_du on command changes (1/V^2; default 2e-5, the paper's 0.01).
    du_weight: float | None = _s(None, flag="--du-weight", unit="1/V²", lo=0.0, hi=1e3, metavar="W", steps=("run",),
                                 help="MPC: weight on command changes, 1/V² (default 2e-5; the paper's is 0.01)")
    #: The FDeSMO's P0 (trap 5; None: controllers.observers' default 1.7e5).
    p0: float | None = _s(None, lo=0.0, lo_open=True, hi=1e12, steps=("run",))
    #: The bumpless hand-over (controllers.ftc): when a backup comes on, the integral goes back
    #: to its value at the fault's onset. Off only to measure what it changes (README, Recovery).
    bumpless: bool = _s(True, flag="--no-bumpless", const=False, steps=("run",),
                        help="hand a fault over without resetting the integral to its value at the fault's onset "
                             "(the bumpless hand-over is on by default)")
    progress: bool = _s(True, flag="--quiet", const=False, help="no progress line")
    strict_rerun: bool = _s(False)
    node_timeout_s: float = _s(2.0, flag="--node-timeout", unit="s", lo=0.0, lo_open=True, hi=3600.0, metavar="S",
                               help="seconds without any reading before the node counts as gone and the run fails "
                                    "(default 2)")
    noise_um: float | None = _s(None, flag="--noise", unit="µm RMS", lo=0.0, hi=1.0, steps=("run",),
                                help="sensor noise, µm RMS (node default 0.003)")
    #: Node watchdog, in periods. Default 25 (10 ms) on the lock-step clock; 250 (100 ms)
    #: on the real-time clock, where an in-process node shares the interpreter with the
    #: bench and Python's scheduling jitter alone reaches several ms (p99 3.5 ms here).
    watchdog_periods: int | None = _s(None, flag="--watchdog", unit="periods", lo=1, hi=255, integer=True,
                                      metavar="PERIODS",
                                      help="node watchdog in periods (default 25 lock-step, 250 real time)")
    #: Overrides of the in-process node's plant parameters (firmware_model.params.PlantParams
    #: field -> value), e.g. to generate sweeps of a non-default actuator for identification.
    plant: dict | None = _s(None, steps=("characterize",))
    #: Heater setpoint sent over the board protocol (NODE_CONTROL) before the run, and an
    #: idle warm-up fast-forwarded on the lock-step clock first (thermal-expansion tests,
    #: Sec. II-C: heat at 1 °C/min, then measure the drift while heating goes on).
    setpoint_c: float | None = _s(None, flag="--setpoint", unit="°C", lo=0.0, hi=150.0, steps=("characterize",),
                                  help="heater setpoint, °C, sent before the run")
    warmup_s: float = _s(0.0, flag="--warmup", unit="s", lo=0.0, hi=V.MAX_WARMUP_S, steps=("characterize",),
                         help="idle warm-up to fast-forward first, s (lock-step)")
    #: The longest run accepted (a run keeps its record in memory, about 130 bytes a sample).
    max_duration_s: float = _s(V.MAX_DURATION_S, flag="--max-duration", unit="s", lo=0.0, lo_open=True,
                               hi=V.HARD_MAX_DURATION_S, metavar="S",
                               help=f"the longest run accepted, s (default {V.MAX_DURATION_S:g}; up to "
                                    f"{V.HARD_MAX_DURATION_S:g}: the record is kept in memory, about "
                                    f"{V.BYTES_PER_SAMPLE} bytes a sample)")
    #: Bus faults to inject (hil.interfaces.faults: KIND:DIRECTION[:PARAM][@START[-END]|:RATE%]).
    bus_faults: list | None = _s(None, flag="--bus-fault", repeat=True, metavar="SPEC",
                                 help="inject a bus fault, KIND:DIRECTION[:PARAM][@START[-END]|:RATE%%] (repeatable); "
                                      "KIND: drop, dup, delay, reorder, corrupt, error-frame, silent, babble, bus-off; "
                                      "DIRECTION: cmd or sensor; e.g. 'dup:cmd@1.0', 'drop:sensor:1%%', "
                                      "'silent:sensor@1.0-1.2'")
    #: What the bench sends for a sample whose reading did not come in time: "hold" the last
    #: command, or "ramp" it towards 0 V at ramp_v_per_s (hil.run.period).
    on_missing: str = _s("hold", flag="--on-missing", choices=("hold", "ramp"),
                         help="command for a sample whose reading did not come in time: hold the last one (default) "
                              "or ramp it towards 0 V")
    ramp_v_per_s: float = _s(250.0, unit="V/s", lo=0.0, lo_open=True, hi=1e6)
    #: Lock-step with a node in another process: wait this long for a reading before the
    #: fallback command (a lost command or reading costs one sample, not the run).
    answer_timeout_s: float = _s(0.05, unit="s", lo=0.0, lo_open=True, hi=60.0)
    #: Lock-step node's wall-clock watchdog (NODE_CONTROL LockstepTimeout), 0.01-2.55 s.
    lockstep_timeout_s: float = _s(1.0, flag="--lockstep-timeout", unit="s", lo=0.01, hi=2.55, metavar="S",
                                   help="lock-step: the node goes safe after this many wall seconds without a command "
                                        "(0.01-2.55, default 1)")
    #: Real time: a run whose deadline misses exceed this fraction of its samples ends with
    #: a failed verdict (hil.scoring.verdict).
    max_miss_rate: float = _s(0.005, flag="--max-miss-rate", lo=0.0, hi=1.0, metavar="FRACTION",
                              help="real time: a run missing more than this fraction of its samples fails its "
                                   "verdict (default 0.005)")
    #: Limits on any metric (hil.scoring.verdict.Limit: "tracking.segments.100Hz.rmse_um < 0.2"), checked
    #: into the verdict with the built-in ones.
    limits: list | None = _s(None, flag="--limit", repeat=True, metavar="EXPR",
                             help="a limit on any metric, checked into the verdict (repeatable): " + LIMIT_HELP
                                  + "; for example 'tracking.segments.100Hz.rmse_um < 0.2 µm'. A failed limit: exit 3")
    #: Real time: the scheduling policy asked for (SCHED_FIFO where permitted, else normal)
    #: and whether the bench and the node are pinned to CPUs of their own.
    sched: str = _s("fifo", flag="--sched", choices=("fifo", "other"),
                    help="real time: SCHED_FIFO for bench and node where permitted (default), or normal scheduling")
    pin_cpus: bool = _s(True)
    #: A name put before the recording's own (controller, observer, temperature, seed):
    #: campaigns give each case its id (step/case), so a viewer holding all cases lists them by it.
    label: str | None = _s(None)
    #: A rerun+http(s) URL that gets the recording while the run writes it (``hil run
    #: --connect``/``--serve`` set it; hil.records.live): a viewer, or rerun's proxy.
    live: str | None = _s(None)
    #: The live view's share of each sample series (hil.records.live.envelope): of every N
    #: samples, the lowest and the highest, at their own times; 1: every sample. None: 10 on
    #: the real-time clock (the stream's work is done beside the loop), 1 on lock-step.
    live_decimate: int | None = _s(None, flag="--live-decimate", lo=1, hi=1000, integer=True, metavar="N",
                                   help="live view: of every N samples of each series, send the lowest and the "
                                        "highest (1: every sample; default 10 on the real-time clock, 1 on "
                                        "lock-step); run.rrd keeps every sample")

    def live_every(self) -> int:
        """``live_decimate`` with its default for the clock."""
        if self.live_decimate is not None:
            return int(self.live_decimate)
        return LIVE_DECIMATE_REALTIME if self.clock == "realtime" else 1

    def validate(self) -> None:
        """Every field held to its ``Setting`` (type, finiteness, bounds, choices), then the
        fields that depend on others and the combinations; a ``ConfigError`` whose
        ``field`` is the one at fault and whose message names its option (a campaign
        renders it by key: ``hil.campaign``). Used by ``hil run`` and, per case, by
        campaigns (``hil campaign check`` runs exactly this, through hil.run.prepare)."""
        for name, kind, default, st in settings():
            v = getattr(self, name)
            if v is None and default is None:
                continue
            with about(name):
                _check(st, kind, v, label(name))
        with about("live"):
            from hil.records.live import url_problem
            if self.live is not None and url_problem(self.live):
                raise ConfigError(url_problem(self.live))
        with about("duration_s"):
            if self.duration_s is not None:
                V.number("--duration", self.duration_s, lo=0, lo_open=True, hi=self.max_duration_s,
                         unit="s (raise --max-duration for a longer run)"
                         if self.max_duration_s < V.HARD_MAX_DURATION_S else "s")
        with about("limits"):
            if self.limits is not None:
                from hil.scoring.verdict import checked_limit
                for text in self.limits:
                    try:
                        checked_limit(text)
                    except ValueError as e:
                        raise ConfigError(f"--limit: {e}") from None
        with about("firmware"):
            from firmware_model import c_firmware_missing
            problem = None
            if self.firmware is not None and self.node == "external":
                problem = ("--firmware: the firmware of an external node is its own (start it with hil node "
                           "--firmware); leave --firmware out with --node external")
            elif self.firmware == "c" and c_firmware_missing():
                problem = f"--firmware c: {c_firmware_missing()}; or run --firmware python"
            if problem:
                raise ConfigError(problem)
        with about("sim"):
            if self.sim is not None:
                sim_address(self.sim)
        with about("bus_faults"):
            from hil.interfaces.faults import parse_bus_faults
            parse_bus_faults(self.bus_faults)
        with about("controller"):
            if self.controller == "open-loop" and not self.drive:
                raise ConfigError("--controller open-loop needs --drive (sine:F:VLO:VHI, step:T:V0:V1, chirp:..., "
                                  "csv:PATH)")
        with about("drive"):
            if self.drive and self.controller != "open-loop":
                raise ConfigError("--drive is for --controller open-loop; closed-loop runs take --reference")
        with about("node"):
            if self.node == "external" and not self.sim:
                # a real board: no simulation channel, so nothing can be injected into it
                asked = [name for name, on in (("--fault", bool(parse_faults(self.faults or []))),
                                               ("--noise", self.noise_um is not None),
                                               ("--warmup", bool(self.warmup_s))) if on]
                if asked:
                    raise ConfigError(f"{', '.join(asked)}: act through the virtual node's simulation channel: with "
                                      "--node external they need --sim HOST:PORT (a real board has no such "
                                      "channel: leave them out; its faults are its own)")
        with about("plant"):
            if self.plant is not None:
                plant_params(self.plant)
        with about("faults"):
            parse_faults(self.faults)

    def fault_specs(self, duration_s: float) -> tuple[list[str], bool]:
        """(specs, explicit): the schedule asked for, or the default one (see ``faults``)."""
        if self.faults is not None:
            return list(self.faults), True
        if self.reference != "paper" or self.controller == "open-loop" or (self.node == "external" and not self.sim):
            # (a node without a simulation channel cannot be broken on purpose)
            return [], False
        return [f for f in PAPER_FAULTS if FaultSpec.parse(f).at_s < duration_s], False


def _check(st: Setting, kind: str, v, name: str) -> None:
    """One value against its Setting (the type from the field's annotation)."""
    if st.lo is not None or st.hi is not None or st.integer:
        V.number(name, v, lo=st.lo, hi=st.hi, lo_open=st.lo_open, integer=st.integer, unit=st.unit)
    elif kind.startswith("str"):
        V.text(name, v, choices=st.choices)
    elif kind.startswith("list") and (isinstance(v, str) or not isinstance(v, (list, tuple))):
        raise ConfigError(f"{name}: expected a list, got {v!r}")
    elif kind.startswith("bool") and not isinstance(v, bool):
        raise ConfigError(f"{name}: expected true or false, got {v!r}")


@contextmanager
def about(name: str):
    """A ConfigError raised inside concerns the field ``name`` (unless it says otherwise):
    it is given a ``field``, by which a campaign names its key instead of the option."""
    try:
        yield
    except ConfigError as e:
        if getattr(e, "field", None) is None:
            e.field = name
        raise


def in_campaign(e: ConfigError) -> str:
    """The message of a run's ConfigError with its field named by campaign key, not option."""
    msg = str(e)
    name = getattr(e, "field", None)
    if name is None:
        return msg
    opt, key = label(name), label(name, campaign=True)
    if opt != key and (msg.startswith(opt + ":") or msg.startswith(opt + " ")):
        return key + msg[len(opt):]
    return msg


def sim_address(address: str) -> tuple[str, int]:
    """HOST:PORT of a node's simulation channel, checked."""
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--sim: expected HOST:PORT of the node's simulation channel, got {address!r}")
    return host, int(port)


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
