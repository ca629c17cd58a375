"""Campaigns: steps and condition matrices from a TOML file, run case by case.

File format (every key is checked; unknown keys are rejected with file, step and key)::

    [campaign]
    name = "paper"                 # required
    description = "..."
    seed = 0                       # base seed (Monte Carlo draws)

    [defaults]                     # optional: defaults for every case of kind run
    reference = "paper"

    [[steps]]
    name = "tracking"              # required, unique; case ids start with it
    kind = "run"                   # run | characterize | soak | identify | montecarlo
    temperatures = [19, 23, 40, 60]
    controllers = ["pid", "mpc", "fffb"]
    observers = ["fdesmo", "smo"]
    faults = { none = [], paper = ["3@max>1.4", "5@min>3.1"] }
    bus_faults = { clean = [], dup = ["dup:cmd@1.0"] }   # optional: swept like faults
    seeds = [0]

Kinds:

* ``run``: closed loop, the product temperatures x controllers x observers x fault
  cases x bus-fault cases x seeds; optional reference, duration_s, model (a model file,
  or the name of an ``identify`` step of this campaign), ki, du_weight (MPC), noise_um, bus_faults (named
  lists of ``--bus-fault`` specs; a case id then carries the bus-fault case's name).
* ``characterize``: open loop, temperatures x drives x seeds (drives as ``--drive``).
* ``limits`` (run, characterize, montecarlo steps, and [defaults], which every such step
  adds its own to): a list of limit expressions as ``hil run --limit`` takes them, checked into
  every case's verdict; ``hil campaign run --limit`` adds to them.
* ``soak``: a chamber soak to each temperature through the heater's setpoint, the
  idle soak fast-forwarded on the lock-step clock; records the settling time.
* ``identify``: ``from`` = a characterize step; identifies a model from its bus logs,
  writes ``DIR/<name>/model.toml``.
* ``montecarlo``: ``cases`` random breakdowns (time in ``fault_time_s`` = [lo, hi],
  layer from ``layers``, temperature in ``temperature_c`` = [lo, hi]), for each of the
  ``observers`` (``scheduled`` needs ``model``, a file with a psi table), drawn from the
  campaign seed: the same file gives the same cases.

Running: every case writes its own folder ``DIR/cases/<case id>/``; each finished case
(completed or failed, with its error) is appended to ``DIR/results.jsonl`` as one line
written with a single ``write`` on an O_APPEND file and fsync'ed. A campaign stopped at
any point resumes with the same command: cases already in results.jsonl are skipped,
a torn last line (power loss mid-write) is ignored and its case runs again. Steps run
in file order; the cases of a step run in parallel (``jobs``) on local processes or on a
Dask cluster. Results do not depend on the executor: every case is seeded.
"""
from __future__ import annotations

import json
import math
import os
import re
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from itertools import product
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from hil.run.faults import PAPER_FAULTS, parse_faults
from hil.run.prepare import prepare
from hil.run.settings import CONTROLLERS, OBSERVERS, RunConfig
from hil.run.references import reference
from hil.errors import ConfigError, HilError

KINDS = ("run", "characterize", "soak", "identify", "montecarlo")
COMMON = {"name", "kind", "description"}
KEYS = {
    "run": COMMON | {"temperatures", "controllers", "observers", "faults", "seeds", "reference", "duration_s",
                     "model", "ki", "du_weight", "noise_um", "bus_faults", "limits"},
    "characterize": COMMON | {"temperatures", "drives", "seeds", "duration_s", "plant", "setpoint_c", "warmup_s",
                              "limits"},
    "soak": COMMON | {"temperatures", "start_c", "tolerance_c", "max_hours"},
    "identify": COMMON | {"from", "thresholds"},
    "montecarlo": COMMON | {"cases", "observers", "controller", "temperature_c", "fault_time_s", "layers",
                            "reference", "duration_s", "when", "model", "after_fault_s", "limits"},
}
CAMPAIGN_KEYS = {"name", "description", "seed"}
DEFAULT_KEYS = {"reference", "duration_s", "ki", "du_weight", "noise_um", "seeds", "limits"}
LIMITED = ("run", "characterize", "montecarlo")   # kinds whose cases are runs with a verdict


@dataclass
class Case:
    id: str
    step: str
    kind: str
    params: dict
    needs: str | None = None     # identify step whose model this case uses


@dataclass
class Campaign:
    path: Path
    name: str
    description: str
    seed: int
    steps: list = field(default_factory=list)     # (name, kind, [Case])

    @property
    def cases(self) -> list[Case]:
        return [c for _, _, cases in self.steps for c in cases]


def _slug(s) -> str:
    return re.sub(r"[^A-Za-z0-9_.+-]+", "_", str(s))


def _err(path, where, msg) -> ConfigError:
    return ConfigError(f"{path}: {where}: {msg}")


def _list(path, where, step, key, kind=float, allowed=None, default=None):
    v = step.get(key, default)
    if v is None:
        raise _err(path, where, f"missing key '{key}'")
    if not isinstance(v, list) or not v:
        raise _err(path, where, f"{key}: expected a non-empty list, got {v!r}")
    out = []
    for x in v:
        if kind is float and (isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)):
            raise _err(path, where, f"{key}: expected finite numbers, got {x!r}")
        if kind is int and (isinstance(x, bool) or not isinstance(x, int)):
            raise _err(path, where, f"{key}: expected integers, got {x!r}")
        if kind is str and not isinstance(x, str):
            raise _err(path, where, f"{key}: expected strings, got {x!r}")
        if allowed and x not in allowed:
            raise _err(path, where, f"{key}: expected values in {list(allowed)}, got {x!r}")
        out.append(kind(x))
    return out


def _range(path, where, step, key, default):
    v = step.get(key, default)
    if (not isinstance(v, list) or len(v) != 2
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
            or v[0] > v[1]):
        raise _err(path, where, f"{key}: expected [low, high] of finite numbers, low <= high, got {v!r}")
    return float(v[0]), float(v[1])


def load(path: str | Path, limits: list[str] | None = None) -> Campaign:
    from controllers.model import read_toml
    path = Path(path)
    data = read_toml(path, "campaign file", ConfigError)
    for k in data:
        if k not in ("campaign", "defaults", "steps"):
            raise _err(path, "top level", f"unknown table '{k}'; expected campaign, defaults, steps")
    head = data.get("campaign")
    if not isinstance(head, dict) or "name" not in head:
        raise _err(path, "[campaign]", "expected a [campaign] table with a name")
    for k in head:
        if k not in CAMPAIGN_KEYS:
            raise _err(path, "[campaign]", f"unknown key '{k}'; expected one of {sorted(CAMPAIGN_KEYS)}")
    defaults = data.get("defaults", {})
    for k in defaults:
        if k not in DEFAULT_KEYS:
            raise _err(path, "[defaults]", f"unknown key '{k}'; expected one of {sorted(DEFAULT_KEYS)}")
    steps = data.get("steps")
    if not isinstance(steps, list) or not steps:
        raise _err(path, "steps", "expected at least one [[steps]] table")
    from hil import validate as V
    seed = V.number("seed", head.get("seed", 0), lo=0, hi=V.SEED_MAX, integer=True, where=f"{path}: [campaign]: ")
    camp = Campaign(path, str(head["name"]), str(head.get("description", "")), seed)
    names: dict[str, str] = {}
    for i, st in enumerate(steps):
        name = st.get("name")
        where = f"steps[{i}]" + (f" ('{name}')" if name else "")
        if not isinstance(name, str) or not name:
            raise _err(path, where, "missing key 'name'")
        if name in names:
            raise _err(path, where, f"name '{name}' is used twice")
        kind = st.get("kind")
        if kind not in KINDS:
            raise _err(path, where, f"kind: expected one of {list(KINDS)}, got {kind!r}")
        for k in st:
            if k not in KEYS[kind]:
                raise _err(path, where, f"unknown key '{k}' for kind '{kind}'; expected one of {sorted(KEYS[kind])}")
        cases = _expand(path, where, name, kind, st, defaults, names, camp.seed)
        if kind in LIMITED:
            lims = (_limits(path, "[defaults]", defaults.get("limits")) + _limits(path, where, st.get("limits"))
                    + list(limits or []))
            if lims:
                for c in cases:
                    c.params["limits"] = lims
        names[name] = kind
        camp.steps.append((name, kind, cases))
        if sum(len(c) for _n, _k, c in camp.steps) > V.MAX_CASES:
            raise _err(path, where, f"the campaign would have more than {V.MAX_CASES} cases; expected a smaller "
                                    "matrix (or split it into several campaigns)")
    return camp


def _limits(path, where, value) -> list[str]:
    """A step's (or [defaults]') ``limits``: a list of limit expressions (hil.scoring.verdict)."""
    if value is None:
        return []
    from hil.scoring.verdict import parse_limit
    if isinstance(value, str) or not isinstance(value, list) or not all(isinstance(x, str) for x in value):
        raise _err(path, where, f"limits: expected a list of strings such as [\"diagnosis.missed == 0\"], "
                                f"got {value!r}")
    for x in value:
        try:
            parse_limit(x)
        except ValueError as e:
            raise _err(path, where, f"limits: {e}") from None
    return list(value)


def _expand(path, where, name, kind, st, defaults, names, seed0) -> list[Case]:
    cases = []
    if kind == "run":
        temps = _list(path, where, st, "temperatures")
        ctrls = _list(path, where, st, "controllers", str, [c for c in CONTROLLERS if c != "open-loop"])
        obss = _list(path, where, st, "observers", str, OBSERVERS, default=["fdesmo"])
        seeds = _list(path, where, st, "seeds", int, default=defaults.get("seeds", [0]))
        faults = st.get("faults", {"none": []})
        if not isinstance(faults, dict) or not faults:
            raise _err(path, where, "faults: expected a table of named fault cases, e.g. { none = [], paper = "
                                    f"{list(PAPER_FAULTS)} }}")
        for fname, specs in faults.items():
            if not isinstance(specs, list):
                raise _err(path, where, f"faults.{fname}: expected a list of fault specs")
            try:
                parse_faults(specs)
            except ConfigError as e:
                raise _err(path, where, f"faults.{fname}: {e}") from None
        bus_faults = st.get("bus_faults", {"clean": []})
        if not isinstance(bus_faults, dict) or not bus_faults:
            raise _err(path, where, "bus_faults: expected a table of named bus-fault cases, e.g. "
                                    "{ clean = [], dup = [\"dup:cmd@1.0\"] }")
        from hil.interfaces.faults import BusFaultSpecError, parse_bus_faults
        for bname, specs in bus_faults.items():
            if not isinstance(specs, list) or not all(isinstance(x, str) for x in specs):
                raise _err(path, where, f"bus_faults.{bname}: expected a list of bus-fault specs")
            try:
                parse_bus_faults(specs)
            except BusFaultSpecError as e:
                raise _err(path, where, f"bus_faults.{bname}: {e}") from None
        model = st.get("model")
        needs = None
        if model is not None:
            if model in names:
                if names[model] != "identify":
                    raise _err(path, where, f"model: step '{model}' is a {names[model]} step, expected identify")
                needs = model
            elif not Path(model).is_file():
                raise _err(path, where, f"model: expected a model file or the name of an earlier identify step, "
                                        f"got {model!r}")
        base = {k: st.get(k, defaults.get(k))
                for k in ("reference", "duration_s", "ki", "du_weight", "noise_um")}
        base["reference"] = base["reference"] or "paper"
        for t, c, o, (fname, specs), (bname, bspecs), s in product(temps, ctrls, obss, faults.items(),
                                                                    bus_faults.items(), seeds):
            params = {"controller": c, "observer": o, "temperature_c": t, "faults": list(specs), "seed": s,
                      **{k: v for k, v in base.items() if v is not None}}
            if bspecs:
                params["bus_faults"] = list(bspecs)
            if model is not None and needs is None:
                params["model"] = str(model)
            cid = f"{name}/{c}-{o}-{t:g}C-{_slug(fname)}" + (f"-{_slug(bname)}" if "bus_faults" in st else "") + f"-s{s}"
            cases.append(Case(cid, name, kind, {**params, "fault_case": fname,
                                                **({"bus_fault_case": bname} if "bus_faults" in st else {})}, needs))
    elif kind == "characterize":
        temps = _list(path, where, st, "temperatures")
        drives = _list(path, where, st, "drives", str)
        seeds = _list(path, where, st, "seeds", int, default=[0])
        for t, d, s in product(temps, drives, seeds):
            params = {"controller": "open-loop", "drive": d, "temperature_c": t, "faults": [], "seed": s}
            if "duration_s" in st:
                params["duration_s"] = float(st["duration_s"])
            for key in ("setpoint_c", "warmup_s"):
                if key in st:
                    if isinstance(st[key], bool) or not isinstance(st[key], (int, float)):
                        raise _err(path, where, f"{key}: expected a number, got {st[key]!r}")
                    params[key] = float(st[key])
            if "plant" in st:
                if not isinstance(st["plant"], dict):
                    raise _err(path, where, "plant: expected a table of node plant parameters")
                params["plant"] = dict(st["plant"])
            cases.append(Case(f"{name}/{_slug(d)}-{t:g}C-s{s}", name, kind, params))
    elif kind == "soak":
        from hil import validate as V
        temps = _list(path, where, st, "temperatures")
        w = f"{path}: {where}: "
        start = V.number("start_c", st.get("start_c", 22.0), lo=-40.0, hi=150.0, unit="°C", where=w)
        tol = V.number("tolerance_c", st.get("tolerance_c", 0.2), lo=0, lo_open=True, hi=10.0, unit="°C", where=w)
        hours = V.number("max_hours", st.get("max_hours", 6.0), lo=0, lo_open=True, hi=V.MAX_SOAK_HOURS, unit="h",
                         where=w)
        for t in temps:
            V.number("temperatures", t, lo=0.0, hi=150.0, unit="°C (the heater's setpoint range)", where=w)
            cases.append(Case(f"{name}/{t:g}C", name, kind, {"temperature_c": t, "start_c": start,
                                                            "tolerance_c": tol, "max_hours": hours}))
    elif kind == "identify":
        src = st.get("from")
        if src not in names or names[src] != "characterize":
            raise _err(path, where, f"from: expected the name of an earlier characterize step, got {src!r}")
        from hil.run.settings import THRESHOLD_CHOICES
        thr = st.get("thresholds", "eq3")
        if thr not in THRESHOLD_CHOICES:
            raise _err(path, where, f"thresholds: expected one of {', '.join(THRESHOLD_CHOICES)}, got {thr!r}")
        cases.append(Case(f"{name}/model", name, kind, {"from": src, "thresholds": thr}))
    elif kind == "montecarlo":
        n = st.get("cases")
        from hil import validate as V
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= V.MAX_CASES:
            raise _err(path, where, f"cases: expected an integer 1-{V.MAX_CASES}, got {n!r}")
        obss = _list(path, where, st, "observers", str, [o for o in OBSERVERS if o != "none"],
                     default=["fdesmo", "smo"])
        mc_model = st.get("model")
        if mc_model is not None and (not isinstance(mc_model, str) or not Path(mc_model).is_file()):
            raise _err(path, where, f"model: expected a model file, got {mc_model!r}")
        ctrl = st.get("controller", "mpc")
        if ctrl not in CONTROLLERS or ctrl == "open-loop":
            raise _err(path, where, f"controller: expected pid, mpc or fffb, got {ctrl!r}")
        t_lo, t_hi = _range(path, where, st, "temperature_c", [19.0, 60.0])
        f_lo, f_hi = _range(path, where, st, "fault_time_s", [1.2, 3.0])
        layers = _list(path, where, st, "layers", int, range(2, 8), default=[2, 3, 4, 5, 6, 7])
        when = st.get("when", "time")
        if when not in ("time", "max", "min"):
            raise _err(path, where, f"when: expected time, max or min, got {when!r}")
        rng = np.random.default_rng([seed0, 7919])
        ref = st.get("reference", defaults.get("reference", "paper"))
        dur = st.get("duration_s", defaults.get("duration_s"))
        after = st.get("after_fault_s")
        if after is not None and (isinstance(after, bool) or not isinstance(after, (int, float)) or not after > 0):
            raise _err(path, where, f"after_fault_s: expected a number of seconds > 0, got {after!r}")
        full = reference(ref, ts=4e-4, duration_s=dur).duration_s if after is not None else None
        for i in range(n):
            temp = round(float(rng.uniform(t_lo, t_hi)), 1)
            tf = round(float(rng.uniform(f_lo, f_hi)), 4)
            layer = int(rng.choice(layers))
            seed = int(rng.integers(0, 2 ** 31))
            spec = f"{layer}@{tf}" if when == "time" else f"{layer}@{when}>{tf}"
            for o in obss:
                params = {"controller": ctrl, "observer": o, "temperature_c": temp, "faults": [spec], "seed": seed,
                          "reference": ref, "fault_case": f"mc{i:03d}"}
                if mc_model is not None:
                    params["model"] = mc_model
                if after is not None:   # the case ends after_fault_s after its breakdown (the next
                    # extremum for when = max/min can come up to a period later: 1 s more)
                    end = tf + float(after) + (0.0 if when == "time" else 1.0)
                    params["duration_s"] = round(min(full, end), 4)
                elif dur is not None:
                    params["duration_s"] = float(dur)
                cases.append(Case(f"{name}/{i:03d}-{o}-{temp:g}C-L{layer}-t{tf:g}", name, kind, params))
    # validate every run-like case now, exactly as the run will (hil.run.settings.prepare), so a
    # file that checks runs, and a bad value fails before hours of work
    for c in cases:
        if kind in ("run", "characterize", "montecarlo"):
            try:
                p = dict(c.params)
                if c.needs:            # the model of an identify step is made later: the paper's stands in
                    p.pop("model", None)
                prepare(_run_config(p, Path("/nonexistent")))
            except ConfigError as e:
                raise _err(path, where, f"case {c.id}: {_campaign_names(str(e))}") from None
            except TypeError as e:
                raise _err(path, where, f"case {c.id}: {e}") from None
    return cases


_KEY_OF_OPTION = {"--ki": "ki", "--du-weight": "du_weight", "--noise": "noise_um", "--seed": "seeds",
                  "--duration": "duration_s",
                  "--temperature": "temperatures", "--fault": "faults", "--reference": "reference", "--model": "model",
                  "--bus-fault": "bus_faults", "--drive": "drives", "--setpoint": "setpoint_c", "--warmup": "warmup_s",
                  "--observer": "observers", "--controller": "controllers"}


def _campaign_names(msg: str) -> str:
    """A run's message names its command-line option; in a campaign the key is named."""
    for opt, key in _KEY_OF_OPTION.items():
        if msg.startswith(opt + ":") or msg.startswith(opt + " "):
            return key + msg[len(opt):]
    return msg


def _run_config(params: dict, out: Path, model: str | None = None) -> RunConfig:
    p = {k: v for k, v in params.items() if k not in ("fault_case", "bus_fault_case")}
    if model is not None:
        p["model"] = model
    return RunConfig(out=str(out), progress=False, **p)


# -- executing cases ------------------------------------------------------------------------

def run_case(case: dict, out_dir: str, model: str | None = None) -> dict:
    """Run one case in this process; never raises (a failure is a result)."""
    t0 = time.time()
    out = Path(out_dir)
    res = {"id": case["id"], "step": case["step"], "kind": case["kind"], "params": case["params"],
           "dir": str(out), "status": "failed", "error": None, "metrics": None}
    try:
        out.mkdir(parents=True, exist_ok=True)
        if case["kind"] in ("run", "characterize", "montecarlo"):
            from hil.run import run
            cfg = _run_config(case["params"], out, model)
            cfg.label = case["id"]
            m = run(cfg)
            res["metrics"] = m
            res["status"] = "completed" if m["status"] == "completed" else "failed"
            res["error"] = m.get("error")
        elif case["kind"] == "soak":
            res["metrics"] = soak(**case["params"])
            res["status"] = "completed"
        elif case["kind"] == "identify":
            from hil.identify.core import identify_logs
            logs = case["params"]["logs"]
            model_path = out / "model.toml"
            report = identify_logs(logs, out=model_path, thresholds=case["params"].get("thresholds", "eq3"))
            res["metrics"] = report
            res["model"] = str(model_path)
            res["status"] = "completed"
    except Exception as e:  # a failing case is a result, the campaign goes on
        res["error"] = f"{type(e).__name__}: {e}"
        res["traceback"] = traceback.format_exc(limit=6)
    res["wall_s"] = time.time() - t0
    return res


def soak(temperature_c: float, start_c: float, tolerance_c: float, max_hours: float) -> dict:
    """Heater setpoint to ``temperature_c`` from a chamber at ``start_c``; the lock-step
    node fast-forwards the idle soak in 10 s steps until the internal thermocouple is
    within ``tolerance_c`` (through the simulation port: the chamber is not on the bus)."""
    from firmware_model.node import VirtualNode
    node = VirtualNode(None, seed=0, temperature_c=start_c)
    node.boot()
    node.chamber.set_setpoint(temperature_c)
    sim = node.sim()
    t, trace = 0.0, []
    while t < max_hours * 3600:
        sim.fast_forward(10.0)
        t += 10.0
        trace.append((t, node.chamber.air, node.chamber.internal))
        if abs(node.chamber.internal - temperature_c) <= tolerance_c:
            break
    settled = abs(node.chamber.internal - temperature_c) <= tolerance_c
    return {"temperature_c": temperature_c, "start_c": start_c, "settled": settled, "soak_s": t,
            "internal_c": node.chamber.internal, "trace": trace[:: max(1, len(trace) // 200)]}


class Results:
    """results.jsonl: one JSON line per finished case, appended atomically."""

    def __init__(self, path: Path):
        self.path = path
        self.done: dict[str, dict] = {}
        if path.exists():
            raw = path.read_bytes()
            lines = raw.split(b"\n")
            good = 0
            for i, line in enumerate(lines):
                if not line.strip():
                    continue
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:
                    if i == len(lines) - 1 or all(not x.strip() for x in lines[i + 1:]):
                        break  # torn last line: drop it, its case runs again
                    raise ConfigError(f"{path}:{i + 1}: corrupt line in the middle of the results") from None
                self.done[r["id"]] = r
                good = sum(len(x) + 1 for x in lines[:i + 1])
            if good < len(raw):
                with path.open("r+b") as fh:   # cut the torn tail so the next append starts clean
                    fh.truncate(good)

    def append(self, res: dict) -> None:
        line = (json.dumps(res, default=_json_default) + "\n").encode()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)
        self.done[res["id"]] = res


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


class _Progress:
    def __init__(self, total: int, skipped: int, enabled: bool):
        self.total, self.done, self.enabled = total, skipped, enabled
        self.t0 = time.time()
        self.failed = 0

    def case(self, res: dict) -> None:
        self.done += 1
        self.failed += res["status"] != "completed"
        if not self.enabled:
            return
        m = res.get("metrics") or {}
        tr = m.get("tracking") or {}
        extra = f"RMSE {tr['rmse_um']:.3f} µm" if tr.get("rmse_um") is not None else ""
        diag = m.get("diagnosis") or {}
        if diag.get("missed") is not None and res["kind"] in ("run", "montecarlo"):
            extra += f", missed {diag['missed']}, false alarms {diag.get('false_alarms')}"
        if res["status"] != "completed":
            extra = f"FAILED: {res['error']}"
        el = time.time() - self.t0
        print(f"[{self.done}/{self.total}] {res['id']}  {res['wall_s']:.1f}s  {extra}  (elapsed {el:.0f}s)",
              file=sys.stderr, flush=True)


#: Cases a local worker process runs before it is replaced by a fresh one. rerun-sdk 0.41
#: keeps about 1.6 MB of native memory per recording after the stream is closed (measured:
#: 49.5 MB over 30 closed recordings, untouched by gc and malloc_trim), which over 3000
#: Monte Carlo cases grew a worker to 2.5 GB. A fresh worker costs about 1 s, 1-2 % of 200
#: cases. So a campaign with more cases than this also runs in a worker with --jobs 1.
#: The pool is replaced as a whole after every jobs x WORKER_CASES cases (Python 3.11's
#: own max_tasks_per_child hung here once its first workers had exited: 400 of 3000 cases
#: done, no worker left).
WORKER_CASES = 200


def make_executor(jobs: int, executor: str | None, n_cases: int = 0):
    """A concurrent.futures-like executor: local processes, or a Dask cluster (None: run
    the cases in this process)."""
    if executor:
        if not executor.startswith("dask://"):
            raise ConfigError(f"--executor: expected dask://HOST:PORT, got {executor!r}")
        try:
            from distributed import Client
        except ImportError:
            raise HilError("--executor dask://: needs the 'distributed' package (pip install -e '.[dask]')") from None
        addr = "tcp://" + executor[len("dask://"):]
        try:
            client = Client(addr, timeout=10)
        except OSError as e:
            raise HilError(f"cannot reach the Dask scheduler at {addr}: {e}") from None
        except Exception as e:   # something answered, but not a Dask scheduler
            raise HilError(f"--executor {executor}: {addr} did not answer as a Dask scheduler "
                           f"({type(e).__name__}: {str(e)[:120]})") from None
        return client.get_executor(pure=False), client.close
    if jobs <= 1 and n_cases <= WORKER_CASES:
        return None, lambda: None
    return LocalPool(max(jobs, 1)), None


class LocalPool:
    """Local worker processes, replaced by fresh ones after every ``jobs`` x WORKER_CASES
    cases (see WORKER_CASES): ``map_unordered(fn, payloads)`` yields results as they come."""

    def __init__(self, jobs: int):
        self.jobs = jobs
        self.pool = None
        self.pools = 0          # how many pools were started (tests)

    def _new(self):
        self.close()
        self.pool = ProcessPoolExecutor(max_workers=self.jobs, mp_context=get_context("spawn"),
                                        initializer=_worker_init, initargs=(os.getpid(),))
        self.pools += 1

    def map_unordered(self, fn, payloads):
        per = self.jobs * WORKER_CASES
        for i in range(0, len(payloads), per):
            if self.pool is None or i:
                self._new()
            futs = [self.pool.submit(fn, *p) for p in payloads[i:i + per]]
            for f in as_completed(futs):
                yield f.result()

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None

    def __call__(self):        # as the close() of make_executor
        self.close()


def _worker_init(parent: int) -> None:
    """A campaign's worker process: it dies with the campaign (Linux: the kernel sends it
    SIGTERM when its parent dies, so kill -9 of the campaign leaves no worker, and then no
    resource tracker, which lives as long as a worker holds its pipe), and leaves Ctrl-C to
    the campaign, which stops them."""
    import atexit
    import signal
    from firmware_model.rt import die_with_parent
    die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    atexit.register(_leave_at_once)


def _leave_at_once() -> None:
    """A worker's last exit handler (registered first, so it runs after every other one,
    rerun's flush included, and after multiprocessing's own finalizers, which run before
    the exit handlers): leave without the interpreter's teardown of numba, rerun and
    scipy, which took the campaign's pool 0.59 s to shut down, after the last case and
    in series with everything (the CLI skips it the same way, hil.cli.entry)."""
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except (OSError, ValueError, AttributeError):
            pass
    os._exit(0)


class FolderLock:
    """One campaign per folder at a time: an exclusive lock on DIR/.campaign.lock for as
    long as the campaign runs, and in the file who holds it (pid, start time, campaign), so
    a second one is refused with the owner named. The lock is the kernel's (flock), so a
    campaign killed with kill -9 releases it."""

    def __init__(self, folder: Path, name: str):
        import fcntl
        self.path = folder / ".campaign.lock"
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                owner = json.loads(os.pread(self.fd, 4096, 0) or b"{}")
            except (OSError, ValueError):
                owner = {}
            os.close(self.fd)
            raise ConfigError(f"{folder}: in use by campaign '{owner.get('campaign', '?')}' (pid {owner.get('pid', '?')}, "
                              f"started {owner.get('started', '?')}); expected a folder no other campaign is "
                              "running in") from None
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, json.dumps({"campaign": name, "pid": os.getpid(),
                                       "started": time.strftime("%Y-%m-%d %H:%M:%S")}).encode(), 0)

    def release(self) -> None:
        try:
            os.close(self.fd)
        except OSError:
            pass


def run_campaign(path: str | Path, out: str | Path, *, jobs: int = 1, executor: str | None = None,
                 progress: bool = True, retry_failed: bool = False, limits: list[str] | None = None) -> dict:
    camp = load(path, limits)
    out = Path(out)
    from hil import validate as V
    V.writable_folder("--out", out)
    lock = FolderLock(out, camp.name)
    try:
        return _run_campaign(camp, path, out, jobs=jobs, executor=executor, progress=progress,
                             retry_failed=retry_failed)
    finally:
        lock.release()


def _run_campaign(camp, path, out: Path, *, jobs: int, executor: str | None, progress: bool,
                  retry_failed: bool) -> dict:
    stored = out / "campaign.toml"
    if stored.exists() and (out / "results.jsonl").exists():
        try:
            before = load(stored).name
        except ConfigError:
            before = None
        if before is not None and before != camp.name:
            raise ConfigError(f"{out}: holds the results of campaign '{before}', not '{camp.name}' ({path}); "
                              "expected a fresh --out folder for another campaign")
    stored.write_text(Path(path).read_text())
    results = Results(out / "results.jsonl")
    # resuming after an edit of the file: a finished case whose parameters changed is stale
    stale = [c for c in camp.cases if c.id in results.done and not _same_params(c, results.done[c.id])]
    todo_all = [c for c in camp.cases if c.id not in results.done or c in stale
                or (retry_failed and results.done[c.id]["status"] != "completed")]
    # what depends on a case that runs again runs again too: an identify step on its sweeps,
    # a run on its identified model (steps come in order, so one pass suffices)
    rerun_steps = {c.step for c in todo_all}
    for c in camp.cases:
        if c in todo_all:
            continue
        src = c.params.get("from") if c.kind == "identify" else c.needs
        if src in rerun_steps:
            todo_all.append(c)
            rerun_steps.add(c.step)
    todo_all.sort(key=camp.cases.index)
    prog = _Progress(len(camp.cases), len(camp.cases) - len(todo_all), progress)
    if progress:
        print(f"campaign {camp.name}: {len(camp.cases)} cases, {len(camp.cases) - len(todo_all)} already done"
              f"{', jobs ' + str(jobs) if not executor else ', ' + executor}", file=sys.stderr, flush=True)
        if stale:
            print(f"campaign {camp.name}: {len(stale)} finished case(s) changed in the file since they ran "
                  f"(e.g. {stale[0].id}); running them again", file=sys.stderr, flush=True)
    pool, close = make_executor(jobs, executor, len(todo_all))
    close = close or pool
    waves = _waves(camp.steps)
    try:
        for i_wave, wave in enumerate(waves):
            payloads = []
            for name, kind, cases in wave:
                for c in (c for c in cases if c in todo_all):
                    d = {"id": c.id, "step": c.step, "kind": c.kind, "params": dict(c.params)}
                    model = None
                    if c.needs:
                        model = _identified_model(results, camp, c.needs)
                        if model is None:
                            res = {"id": c.id, "step": c.step, "kind": c.kind, "params": c.params,
                                   "status": "failed", "error": f"model step '{c.needs}' has no model (it failed)",
                                   "metrics": None, "wall_s": 0.0, "dir": str(out / "cases" / c.id)}
                            results.append(res)
                            prog.case(res)
                            continue
                    if kind == "identify":
                        d["params"]["logs"] = _logs_of(results, camp, c.params["from"])
                    payloads.append((d, str(out / "cases" / c.id), model))
            if not payloads:
                continue
            if pool is None:
                for p in payloads:
                    res = run_case(*p)
                    results.append(res)
                    prog.case(res)
            else:
                done_iter = pool.map_unordered(run_case, payloads) if isinstance(pool, LocalPool) else \
                    (f.result() for f in as_completed([pool.submit(run_case, *p) for p in payloads]))
                # the report's matplotlib is loaded once a local worker has no case left to run:
                # on the core it leaves idle, while the others finish theirs
                preload_at = len(payloads) - pool.jobs + 1 if isinstance(pool, LocalPool) and \
                    i_wave == len(waves) - 1 else None
                for n_done, res in enumerate(done_iter, 1):
                    results.append(res)
                    prog.case(res)
                    if n_done == preload_at:
                        from hil.campaign.report import preload_plotting
                        preload_plotting()
        # the report, while the workers are still there: they read the recordings its plots
        # need (they have rerun loaded) while this process draws the others
        from hil.campaign.report import write_report
        summary = write_report(out, camp, results.done, submit=_live_submit(pool))
    finally:
        close()
    failed = summary["failed_cases"]
    if progress:
        print(f"campaign {camp.name}: {len(camp.cases) - len(failed)} completed, {len(failed)} failed; "
              f"report: {out / 'report.md'}", file=sys.stderr, flush=True)
    return summary


def _waves(steps):
    """The steps in groups that run as one batch: a step joins the group before it unless
    it needs one of that group's steps (an identify step the logs of its ``from`` step, a
    run the model of its identify step). One batch per step left a worker idle at every
    step's end, waiting for the other's last case (paper.toml: 5 steps, 4 such ends)."""
    waves, current, names = [], [], set()
    for name, kind, cases in steps:
        deps = {c.params.get("from") for c in cases if c.kind == "identify"} | {c.needs for c in cases if c.needs}
        if current and deps & names:
            waves.append(current)
            current, names = [], set()
        current.append((name, kind, cases))
        names.add(name)
    if current:
        waves.append(current)
    return waves


def _live_submit(pool):
    """``submit(fn, *args) -> future`` on workers that are already running, or None (no
    pool, or a local pool never started: a resumed campaign with nothing left to run,
    where starting workers would cost more than the reads they would do)."""
    if pool is None:
        return None
    if isinstance(pool, LocalPool):
        return pool.pool.submit if pool.pool is not None else None
    return pool.submit


def _same_params(case: Case, result: dict) -> bool:
    """Whether a finished result was run with the case's current parameters (as JSON;
    the identify step's log list is added at run time and not compared)."""
    now = json.loads(json.dumps(case.params, default=_json_default))
    then = {k: v for k, v in (result.get("params") or {}).items() if k != "logs"}
    return now == then


def _identified_model(results: Results, camp: Campaign, step: str) -> str | None:
    for c in camp.cases:
        if c.step == step:
            r = results.done.get(c.id)
            if r and r["status"] == "completed":
                return r.get("model")
    return None


def _logs_of(results: Results, camp: Campaign, step: str) -> list[str]:
    logs = []
    for c in camp.cases:
        if c.step == step:
            r = results.done.get(c.id)
            if r and r["status"] == "completed":
                logs.append(str(Path(r["dir"]) / "bus.blf"))
    return logs
