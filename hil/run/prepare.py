"""Every check a run makes before it starts, and what they build (``prepare``): a file
that ``hil campaign check`` passes is a file whose cases run. Nothing heavy is loaded
(no numba, no rerun, no scipy)."""
from __future__ import annotations

from dataclasses import dataclass

from hil.errors import ConfigError
from hil.run.faults import parse_faults


#: Reference samples a closed loop looks ahead: the MPC's horizon (p = 10) and the current
#: sample; the reference is built that much longer than the run, and every controller is
#: handed that window (the others read fewer of it).
PREVIEW = 11


@dataclass
class Prepared:
    """What ``prepare`` checked and built: the model, the profile, the samples, the faults,
    the reference's look-ahead and the bus the run will open."""
    model: object
    profile: object
    n_steps: int
    faults: list
    preview: int
    bus: str


def prepare(cfg) -> Prepared:
    """Every check a run makes before it starts, and nothing heavy (no numba, no rerun):
    ``Run`` calls it and refuses nothing beyond it, and ``hil campaign check`` calls it for
    every case, so a file that checks runs. The settings (``RunConfig.validate``), the bus
    and what the clock refuses with it (hil.run.clocks), the model file (it loads, every
    value in range, the controller can be built from it: the feedforward can invert it, the
    scheduled observer has a psi table), the reference or drive, the run's length
    (``--max-duration``, the memory its record needs), the reference within the sensor's
    range, and the fault schedule inside the run."""
    from hil import validate as V
    from hil.calibration import Calibration
    from hil.interfaces.spec import parse_bus
    from hil.run.clocks import clock_of
    from hil.run.settings import about
    cfg.validate()
    clock = clock_of(cfg.clock)
    bus = cfg.bus or clock.default_bus
    with about("bus"):
        spec = parse_bus(bus)
    clock.check(cfg, spec)
    model = _model(cfg)
    cal = Calibration()
    closed = cfg.controller != "open-loop"
    with about("reference" if closed else "drive"):
        profile = _profile(cfg, cal, closed)
    n_steps = int(round(profile.duration_s / cal.ts))
    with about("duration_s"):
        V.memory_for(n_steps, "--duration")
    with about("faults"):
        faults = _faults(cfg, profile)
    return Prepared(model, profile, n_steps, faults, PREVIEW if closed else 0, bus)


def _model(cfg):
    from controllers.model import ModelDescription, ModelFileError
    try:
        model = ModelDescription.load(cfg.model) if cfg.model else ModelDescription()
    except ModelFileError as e:   # controllers know nothing of the CLI: name the option here
        raise ConfigError(f"--model: {e}", field="model") from None
    where = f"--model {cfg.model}" if cfg.model else "the built-in model (no --model)"
    if cfg.observer == "scheduled" and cfg.controller != "open-loop" and not model.psi:
        raise ConfigError(f"--observer scheduled: {where} has no psi(T) table to schedule on; expected a model "
                          "identified from sweeps at several temperatures (hil identify), e.g. --model "
                          "models/node-psi.toml", field="observer")
    if cfg.controller == "fffb":
        from controllers.inverse import npz_ignore_inverse
        try:
            npz_ignore_inverse(model.g_num, model.g_den)
        except ValueError as e:
            raise ConfigError(f"{where}: cannot build the fffb controller: {e}", field="model") from None
    return model


def _profile(cfg, cal, closed: bool):
    from hil.run.references import drive, reference
    if closed:
        profile = reference(cfg.reference, ts=cal.ts, duration_s=cfg.duration_s, preview=PREVIEW)
    else:
        profile = drive(cfg.drive, ts=cal.ts, duration_s=cfg.duration_s)
    if profile.duration_s > cfg.max_duration_s:
        raise ConfigError(f"--duration: the run would last {profile.duration_s:g} s, more than the "
                          f"{cfg.max_duration_s:g} s --max-duration allows", field="duration_s")
    if closed:
        lo_um, hi_um = cal.sensor_zero_um, cal.sensor_zero_um + cal.adc_full_scale_v / cal.sensor_v_per_um
        lo_v, hi_v = float(profile.values.min()), float(profile.values.max())
        if lo_v < lo_um or hi_v > hi_um:
            raise ConfigError(f"--reference {cfg.reference}: expected values the sensor can read, {lo_um:g} to "
                              f"{hi_um:.2f} µm, got {lo_v:.3g} to {hi_v:.3g} µm")
    return profile


def _faults(cfg, profile) -> list:
    specs, explicit = cfg.fault_specs(profile.duration_s)
    faults = parse_faults(specs)
    for f in faults if explicit else ():   # a breakdown the node would never see is a mistake
        if f.at_s >= profile.duration_s:
            what = f"at {f.at_s:g} s" if f.when == "time" else f"at the next {f.when} after {f.at_s:g} s"
            raise ConfigError(f"--fault {f.layer}@{'' if f.when == 'time' else f.when + '>'}{f.at_s:g}: {what}, "
                              f"not before the run ends ({profile.duration_s:g} s); expected a time inside "
                              "the run, or a longer --duration")
    return faults
