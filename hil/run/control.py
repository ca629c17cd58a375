"""The controller a run drives, built from its settings, and the period's compiled kernels
loaded before a real-time clock starts."""
from __future__ import annotations

from controllers.ftc import FaultTolerantController
from controllers.model import ModelDescription
from controllers.tracking import FFFB, MPC, PID
from firmware_model import protocol as P



def build_controller(cfg, model: ModelDescription, ts: float):
    """The FaultTolerantController of ``cfg`` (None for open loop). Refuses nothing:
    hil.run.prepare has checked everything the controllers' constructors check (the
    model's values, the feedforward's inverse, the scheduled observer's psi table, p0,
    the gains), so what a campaign's check passes, this builds (tests/test_architecture.py)."""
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
    return FaultTolerantController(tracking, model=model, ts=ts, observer=obs, p0=cfg.p0, bumpless=cfg.bumpless)


def warm_up(cfg, model, profile, cal, preview: int) -> None:
    """The period once on a throw-away controller and trace, so every compiled kernel of it
    is loaded before the real-time clock starts (a first call loads it from numba's cache,
    or compiles it on a fresh install: longer than the node's watchdog)."""
    from hil.records.trace import Trace
    from hil.run.period import Period
    n = 8
    closed = cfg.controller != "open-loop"
    ctrl = build_controller(cfg, model, cal.ts)
    ref = profile.values[:n + preview + 1] if closed else None
    drv = None if closed else profile.values[:n + 1]
    p = Period(trace=Trace(n, cal.ts), ctrl=ctrl, reference=ref, drive=drv, cal=cal, preview=preview, events=[])
    p.sample0 = 0
    codec = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS)
    for k in range(n - 1):
        v = codec.raw_unpack(codec.raw_pack(p.counter, P.STATE_RUNNING, 0, 0, 100000 + 1000 * k, k))
        p.reading(v)
        p.command(k)
    p.fallback(n - 1)
