"""A campaign step into its cases: one expander per kind (``EXPANDERS``), and the check of
every run-like case exactly as its run makes it (``check_cases``: hil.run.prepare, errors
named by campaign key)."""
from __future__ import annotations

from itertools import product
from pathlib import Path

import numpy as np

from hil.campaign.schema import Case, Step, setting_keys, slug
from hil.errors import ConfigError
from hil.run.faults import PAPER_FAULTS, parse_faults
from hil.run.settings import CONTROLLERS, OBSERVERS, in_campaign


def _named_lists(step: Step, key: str, default: dict, example: str, check) -> dict:
    """A table of named lists of specs (``faults``, ``bus_faults``), each list checked."""
    table = step.table.get(key, default)
    if not isinstance(table, dict) or not table:
        raise step.err(f"{key}: expected a table of named {key.replace('_', '-')[:-1]} cases, e.g. {example}")
    for name, specs in table.items():
        if not isinstance(specs, list) or not all(isinstance(x, str) for x in specs):
            raise step.err(f"{key}.{name}: expected a list of {key.replace('_', '-')[:-1]} specs")
        try:
            check(specs)
        except ConfigError as e:
            raise step.err(f"{key}.{name}: {e}") from None
    return table


def _model(step: Step):
    """(model, needs): a model file, or the name of an earlier identify step (needs)."""
    model = step.table.get("model")
    if model is None:
        return None, None
    if model in step.names:
        if step.names[model] != "identify":
            raise step.err(f"model: step '{model}' is a {step.names[model]} step, expected identify")
        return None, model
    path = step.file("model", model)
    if path is None:
        raise step.err(f"model: expected a model file or the name of an earlier identify step, got {model!r} "
                       f"(a relative path is the campaign file's folder's, {step.path.parent}, or the working "
                       "folder's)")
    return path, None


def expand_run(step: Step) -> list[Case]:
    """Closed loop: temperatures x controllers x observers x fault cases x bus-fault cases x seeds."""
    from hil.interfaces.faults import parse_bus_faults
    st, defaults = step.table, step.defaults
    temps = step.list("temperatures")
    ctrls = step.list("controllers", str, [c for c in CONTROLLERS if c != "open-loop"])
    obss = step.list("observers", str, OBSERVERS, default=["fdesmo"])
    seeds = step.list("seeds", int, default=defaults.get("seeds", [0]))
    faults = _named_lists(step, "faults", {"none": []}, f"{{ none = [], paper = {list(PAPER_FAULTS)} }}",
                          parse_faults)
    bus_faults = _named_lists(step, "bus_faults", {"clean": []}, "{ clean = [], dup = [\"dup:cmd@1.0\"] }",
                              parse_bus_faults)
    model, needs = _model(step)
    base = {k: st.get(k, defaults.get(k)) for k in setting_keys("run") if k != "model"}
    base["reference"] = step.csv("reference", base["reference"] or "paper")
    named_bus = "bus_faults" in st
    cases = []
    for t, c, o, (fname, specs), (bname, bspecs), s in product(temps, ctrls, obss, faults.items(),
                                                                bus_faults.items(), seeds):
        params = {"controller": c, "observer": o, "temperature_c": t, "faults": list(specs), "seed": s,
                  **{k: v for k, v in base.items() if v is not None}}
        if bspecs:
            params["bus_faults"] = list(bspecs)
        if model is not None:
            params["model"] = model
        cid = f"{step.name}/{c}-{o}-{t:g}C-{slug(fname)}" + (f"-{slug(bname)}" if named_bus else "") + f"-s{s}"
        cases.append(Case(cid, step.name, "run", {**params, "fault_case": fname,
                                                  **({"bus_fault_case": bname} if named_bus else {})}, needs))
    return cases


def expand_characterize(step: Step) -> list[Case]:
    """Open loop: temperatures x drives x seeds, with the step's own run settings."""
    temps = step.list("temperatures")
    drives = step.list("drives", str)
    seeds = step.list("seeds", int, default=[0])
    own = {k: step.table[k] for k in setting_keys("characterize") if k in step.table}
    if "plant" in own and not isinstance(own["plant"], dict):
        raise step.err("plant: expected a table of node plant parameters")
    cases = []
    for t, d, s in product(temps, drives, seeds):
        params = {"controller": "open-loop", "drive": step.csv("drives", d), "temperature_c": t, "faults": [],
                  "seed": s}
        for k, v in own.items():
            params[k] = dict(v) if k == "plant" else float(v) if isinstance(v, int) and not isinstance(v, bool) else v
        cases.append(Case(f"{step.name}/{slug(d)}-{t:g}C-s{s}", step.name, "characterize", params))
    return cases


def expand_soak(step: Step) -> list[Case]:
    """A chamber soak to each temperature (hil.campaign.cases.soak)."""
    from hil import validate as V
    temps = step.list("temperatures")
    start = step.number("start_c", 22.0, lo=-40.0, hi=150.0, unit="°C")
    tol = step.number("tolerance_c", 0.2, lo=0, lo_open=True, hi=10.0, unit="°C")
    hours = step.number("max_hours", 6.0, lo=0, lo_open=True, hi=V.MAX_SOAK_HOURS, unit="h")
    cases = []
    for t in temps:
        V.number("temperatures", t, lo=0.0, hi=150.0, unit="°C (the heater's setpoint range)",
                 where=f"{step.path}: {step.where}: ")
        cases.append(Case(f"{step.name}/{t:g}C", step.name, "soak", {"temperature_c": t, "start_c": start,
                                                                       "tolerance_c": tol, "max_hours": hours}))
    return cases


def expand_identify(step: Step) -> list[Case]:
    """One model from the bus logs of an earlier characterize step (``from``)."""
    from hil.identify import THRESHOLD_CHOICES
    src = step.table.get("from")
    if src not in step.names or step.names[src] != "characterize":
        raise step.err(f"from: expected the name of an earlier characterize step, got {src!r}")
    thr = step.table.get("thresholds", "eq3")
    if thr not in THRESHOLD_CHOICES:
        raise step.err(f"thresholds: expected one of {', '.join(THRESHOLD_CHOICES)}, got {thr!r}")
    return [Case(f"{step.name}/model", step.name, "identify", {"from": src, "thresholds": thr})]


def expand_montecarlo(step: Step) -> list[Case]:
    """``cases`` random breakdowns drawn from the campaign seed, each for every observer."""
    from hil import validate as V
    from hil.run.references import reference
    st, defaults = step.table, step.defaults
    n = st.get("cases")
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= V.MAX_CASES:
        raise step.err(f"cases: expected an integer 1-{V.MAX_CASES}, got {n!r}")
    obss = step.list("observers", str, [o for o in OBSERVERS if o != "none"], default=["fdesmo", "smo"])
    mc_model = st.get("model")
    if mc_model is not None:
        mc_model = step.file("model", mc_model)
        if mc_model is None:
            raise step.err(f"model: expected a model file, got {st.get('model')!r} (a relative path is the "
                           f"campaign file's folder's, {step.path.parent}, or the working folder's)")
    ctrl = st.get("controller", "mpc")
    if ctrl not in CONTROLLERS or ctrl == "open-loop":
        raise step.err(f"controller: expected pid, mpc or fffb, got {ctrl!r}")
    t_lo, t_hi = step.range("temperature_c", [19.0, 60.0])
    f_lo, f_hi = step.range("fault_time_s", [1.2, 3.0])
    layers = step.list("layers", int, range(2, 8), default=[2, 3, 4, 5, 6, 7])
    when = st.get("when", "time")
    if when not in ("time", "max", "min"):
        raise step.err(f"when: expected time, max or min, got {when!r}")
    rng = np.random.default_rng([step.seed, 7919])
    ref = step.csv("reference", st.get("reference", defaults.get("reference", "paper")))
    dur = st.get("duration_s", defaults.get("duration_s"))
    after = st.get("after_fault_s")
    if after is not None and (isinstance(after, bool) or not isinstance(after, (int, float)) or not after > 0):
        raise step.err(f"after_fault_s: expected a number of seconds > 0, got {after!r}")
    full = reference(ref, ts=4e-4, duration_s=dur).duration_s if after is not None else None
    cases = []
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
            cases.append(Case(f"{step.name}/{i:03d}-{o}-{temp:g}C-L{layer}-t{tf:g}", step.name, "montecarlo", params))
    return cases


EXPANDERS = {"run": expand_run, "characterize": expand_characterize, "soak": expand_soak,
             "identify": expand_identify, "montecarlo": expand_montecarlo}


def check_cases(step: Step, cases: list[Case]) -> None:
    """Every run-like case checked now, exactly as its run will check it (hil.run.prepare),
    so that a file that checks runs, and a bad value fails before hours of work. The model
    of an identify step is made later: the built-in model stands in for it."""
    from hil.campaign.cases import run_config
    from hil.run.prepare import prepare
    for c in cases:
        p = dict(c.params)
        if c.needs:
            p.pop("model", None)
        try:
            prepare(run_config(p, Path("/nonexistent")))
        except ConfigError as e:
            raise step.err(f"case {c.id}: {in_campaign(e)}") from None
        except TypeError as e:
            raise step.err(f"case {c.id}: {e}") from None
