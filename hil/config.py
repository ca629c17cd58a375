"""What a run is asked to do: the controller, observer and reference choices, the fault
schedule and the whole run configuration, checked with errors that name the option.

Kept apart from hil.loop (which imports the controllers, the node and rerun) so that the
command line can build its parser and check a configuration without those imports.
"""
from __future__ import annotations

from dataclasses import dataclass

from .errors import ConfigError

CONTROLLERS = ("pid", "mpc", "fffb", "open-loop")
OBSERVERS = ("fdesmo", "smo", "scheduled", "none")
PAPER_FAULTS = ("3@max>1.4", "5@min>3.1")


@dataclass
class FaultSpec:
    layer: int
    when: str          # now | time | max | min
    at_s: float = 0.0

    @classmethod
    def parse(cls, text: str) -> "FaultSpec":
        """``L@T`` (layer L at T s), ``L@max>T`` / ``L@min>T`` (next max/min after T)."""
        layer_s, sep, rest = text.partition("@")
        err = ConfigError(f"--fault {text!r}: expected LAYER@TIME, LAYER@max>TIME or LAYER@min>TIME "
                          f"(layer 1-8, time in s), e.g. 3@max>1.4")
        if not sep or not layer_s.isdigit():
            raise err
        layer = int(layer_s)
        if not 1 <= layer <= 8:
            raise ConfigError(f"--fault {text!r}: layer: expected 1-8, got {layer}")
        try:
            if rest.startswith(("max>", "min>")):
                return cls(layer, rest[:3], float(rest[4:]))
            return cls(layer, "time", float(rest))
        except ValueError:
            raise err from None


def parse_faults(items) -> list[FaultSpec]:
    out = []
    for it in items or []:
        if it == "paper":
            out += [FaultSpec.parse(s) for s in PAPER_FAULTS]
        elif it == "none":
            continue
        else:
            out.append(FaultSpec.parse(it))
    return out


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
    #: the run's end is an error (hil.loop).
    faults: list | None = None
    seed: int = 0
    duration_s: float | None = None
    #: None: hil-local on the lock-step clock, hil-ipc on the real-time clock (hil.bus.default_bus)
    bus: str | None = None
    clock: str = "lockstep"
    out: str = "runs/run"
    node: str = "inprocess"          # inprocess | external
    sim: str | None = None           # HOST:PORT of an external node's simulation channel
    model: str | None = None
    log_format: str = "blf"
    ki: float | None = None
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
    #: Bus faults to inject (hil.interfaces.faults: KIND:DIRECTION[:PARAM][@START[-END]|:RATE%]).
    bus_faults: list | None = None
    #: What the bench sends for a sample whose reading did not come in time: "hold" the last
    #: command, or "ramp" it towards 0 V at ramp_v_per_s (hil.period).
    on_missing: str = "hold"
    ramp_v_per_s: float = 250.0
    #: Lock-step with a node in another process: wait this long for a reading before the
    #: fallback command (a lost command or reading costs one sample, not the run).
    answer_timeout_s: float = 0.05
    #: Lock-step node's wall-clock watchdog (NODE_CONTROL LockstepTimeout), 0.01-2.55 s.
    lockstep_timeout_s: float = 1.0
    #: Real time: a run whose deadline misses exceed this fraction of its samples ends with
    #: a failed verdict (hil.verdict).
    max_miss_rate: float = 0.005
    #: Real time: the scheduling policy asked for (SCHED_FIFO where permitted, else normal)
    #: and whether the bench and the node are pinned to CPUs of their own.
    sched: str = "fifo"
    pin_cpus: bool = True

    def validate(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ConfigError(f"--controller: expected one of {', '.join(CONTROLLERS)}, got {self.controller!r}")
        if self.observer not in OBSERVERS:
            raise ConfigError(f"--observer: expected one of {', '.join(OBSERVERS)}, got {self.observer!r}")
        if self.clock not in ("lockstep", "realtime"):
            raise ConfigError(f"--clock: expected lockstep or realtime, got {self.clock!r}")
        if self.on_missing not in ("hold", "ramp"):
            raise ConfigError(f"--on-missing: expected hold or ramp, got {self.on_missing!r}")
        if self.sched not in ("fifo", "other"):
            raise ConfigError(f"--sched: expected fifo or other, got {self.sched!r}")
        if not 0.01 <= self.lockstep_timeout_s <= 2.55:
            raise ConfigError(f"--lockstep-timeout: expected 0.01-2.55 s, got {self.lockstep_timeout_s}")
        if not 0.0 <= self.max_miss_rate <= 1.0:
            raise ConfigError(f"--max-miss-rate: expected a fraction 0-1, got {self.max_miss_rate}")
        from .interfaces.faults import BusFaultSpecError, parse_bus_faults
        try:
            parse_bus_faults(self.bus_faults)
        except BusFaultSpecError as e:
            raise ConfigError(str(e)) from None
        if self.controller == "open-loop" and not self.drive:
            raise ConfigError("--controller open-loop needs --drive (sine:F:VLO:VHI, step:T:V0:V1, chirp:..., csv:PATH)")
        if self.drive and self.controller != "open-loop":
            raise ConfigError("--drive is for --controller open-loop; closed-loop runs take --reference")
        if self.log_format not in ("asc", "blf"):
            raise ConfigError(f"--log-format: expected asc or blf, got {self.log_format!r}")
        if self.node not in ("inprocess", "external"):
            raise ConfigError(f"--node: expected inprocess or external, got {self.node!r}")
        if self.node == "external" and not self.sim:
            # a real board: no simulation channel, so nothing can be injected into it
            if self.faults or self.noise_um is not None or self.warmup_s:
                raise ConfigError("--fault, --noise and --warmup act through the virtual node's simulation channel: "
                                  "with --node external they need --sim HOST:PORT (a real board has no such channel; "
                                  "run it with --fault none)")
        if self.setpoint_c is not None and not 0.0 <= self.setpoint_c <= 150.0:
            raise ConfigError(f"--setpoint: expected 0-150 °C, got {self.setpoint_c}")
        if self.warmup_s < 0 or (self.warmup_s > 0 and self.clock != "lockstep"):
            raise ConfigError(f"--warmup: expected >= 0 s on the lock-step clock, got {self.warmup_s}")
        if self.watchdog_periods is not None and not 1 <= self.watchdog_periods <= 255:
            raise ConfigError(f"--watchdog: expected 1-255 periods, got {self.watchdog_periods}")
        if self.duration_s is not None and self.duration_s <= 0:
            raise ConfigError(f"--duration: expected > 0 s, got {self.duration_s}")
        if not -40.0 <= self.temperature_c <= 150.0:
            raise ConfigError(f"--temperature: expected -40..150 °C, got {self.temperature_c}")
        parse_faults(self.faults)

    def fault_specs(self, duration_s: float) -> tuple[list[str], bool]:
        """(specs, explicit): the schedule asked for, or the default one (see ``faults``)."""
        if self.faults is not None:
            return list(self.faults), True
        if self.reference != "paper" or self.controller == "open-loop":
            return [], False
        return [f for f in PAPER_FAULTS if FaultSpec.parse(f).at_s < duration_s], False
