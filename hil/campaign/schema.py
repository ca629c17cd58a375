"""The campaign file: its tables and keys, loaded into steps of cases (``load``); each
step kind is expanded into its cases by hil.campaign.expand.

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
  or the name of an ``identify`` step of this campaign), ki, du_weight (MPC), p0 (the FDeSMO's), bumpless
  (false: the hand-over without its integral reset), noise_um, bus_faults (named
  lists of ``--bus-fault`` specs; a case id then carries the bus-fault case's name).
* ``characterize``: open loop, temperatures x drives x seeds (drives as ``--drive``).
* ``limits`` (run, characterize, montecarlo steps, and [defaults], which every such step
  adds its own to): a list of limit expressions as ``hil run --limit`` takes them, checked into
  every case's verdict; ``hil campaign run --limit`` adds to them.
* ``soak``: a chamber soak to each temperature through the heater's setpoint, the
  idle soak fast-forwarded on the lock-step clock; records the settling time.
* ``identify``: ``from`` = a characterize step; identifies a model from its bus logs,
  writes ``DIR/<name>/model.toml``.
* ``records`` (in [campaign] for every step, or in a run, characterize or montecarlo
  step for its own cases): which cases keep their recording and bus log; metrics.json
  is always kept. ``all`` (default), ``failed`` (cases that failed or whose verdict
  failed), ``faults`` (cases whose breakdown was missed, left unrecovered or flagged by
  a failing check, e.g. a detection-delay limit, or that raised a false alarm; and
  failed cases), ``none``. A montecarlo step defaults to ``faults``. A characterize step
  an identify step reads keeps ``all`` (the identification reads its bus logs).
* ``montecarlo``: ``cases`` random breakdowns (time in ``fault_time_s`` = [lo, hi],
  layer from ``layers``, temperature in ``temperature_c`` = [lo, hi]), for each of the
  ``observers`` (``scheduled`` needs ``model``, a file with a psi table), drawn from the
  campaign seed: the same file gives the same cases.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from hil import validate as V
from hil.errors import ConfigError
from hil.run.settings import settings

KINDS = ("run", "characterize", "soak", "identify", "montecarlo")
RECORDS = ("all", "failed", "faults", "none")
COMMON = {"name", "kind", "description"}


def setting_keys(kind: str) -> list[str]:
    """The run settings a step of ``kind`` takes as keys of its own (hil.run.settings:
    ``steps``), in their declaration order."""
    return [st.key or name for name, _t, _d, st in settings() if kind in st.steps]


KEYS = {
    "run": COMMON | {"temperatures", "controllers", "observers", "faults", "seeds", "bus_faults", "limits",
            "records"}
    | set(setting_keys("run")),
    "characterize": COMMON | {"temperatures", "drives", "seeds", "limits", "records"} | set(setting_keys("characterize")),
    "soak": COMMON | {"temperatures", "start_c", "tolerance_c", "max_hours"},
    "identify": COMMON | {"from", "thresholds"},
    "montecarlo": COMMON | {"cases", "observers", "controller", "temperature_c", "fault_time_s", "layers", "when",
                            "after_fault_s", "limits", "records"} | set(setting_keys("montecarlo")),
}
CAMPAIGN_KEYS = {"name", "description", "seed", "records"}
#: [defaults]: the run step's own settings but its model (a model is a step's choice), seeds and limits
DEFAULT_KEYS = (set(setting_keys("run")) - {"model"}) | {"seeds", "limits"}
LIMITED = ("run", "characterize", "montecarlo")   # kinds whose cases are runs with a verdict


@dataclass
class Case:
    id: str
    step: str
    kind: str
    params: dict
    needs: str | None = None     # identify step whose model this case uses
    records: str = "all"         # which of its records the case keeps (see ``records`` above)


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


def slug(s) -> str:
    return re.sub(r"[^A-Za-z0-9_.+-]+", "_", str(s))


@dataclass
class Step:
    """One [[steps]] table being expanded: where it is (for errors), its keys, the
    campaign's [defaults], the kinds of the steps before it and the campaign seed."""
    path: Path
    where: str
    name: str
    table: dict
    defaults: dict
    names: dict
    seed: int

    def err(self, msg: str) -> ConfigError:
        return ConfigError(f"{self.path}: {self.where}: {msg}")

    def file(self, key: str, value) -> str | None:
        """A file the step names (a model, a csv: reference or drive), as an absolute path,
        or None where there is none. Decision (issue 26: a case ran on a Dask worker in
        another folder could not find models/node-psi.toml, which the client's check had
        found): a relative path is the campaign file's folder's, or else the folder the
        command runs in (where the shipped campaigns' paths were written for); the case
        carries it absolute, so any worker that sees the same files finds it."""
        if not isinstance(value, str) or not value:
            return None
        p = Path(value).expanduser()
        for cand in ([p] if p.is_absolute() else [self.path.parent / p, Path.cwd() / p]):
            if cand.is_file():
                return str(cand.resolve())
        return None

    def csv(self, key: str, spec):
        """``csv:PATH`` with PATH made absolute (``file``); any other spec as it is."""
        if not isinstance(spec, str) or not spec.startswith("csv:"):
            return spec
        path = self.file(key, spec[4:])
        if path is None:
            raise self.err(f"{key}: {spec}: no such file (relative paths are the campaign file's folder's "
                           f"{self.path.parent}, or the working folder's)")
        return "csv:" + path

    def list(self, key, kind=float, allowed=None, default=None) -> list:
        v = self.table.get(key, default)
        if v is None:
            raise self.err(f"missing key '{key}'")
        if not isinstance(v, list) or not v:
            raise self.err(f"{key}: expected a non-empty list, got {v!r}")
        out = []
        for x in v:
            if kind is float and (isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)):
                raise self.err(f"{key}: expected finite numbers, got {x!r}")
            if kind is int and (isinstance(x, bool) or not isinstance(x, int)):
                raise self.err(f"{key}: expected integers, got {x!r}")
            if kind is str and not isinstance(x, str):
                raise self.err(f"{key}: expected strings, got {x!r}")
            if allowed and x not in allowed:
                raise self.err(f"{key}: expected values in {list(allowed)}, got {x!r}")
            out.append(kind(x))
        return out

    def range(self, key, default) -> tuple[float, float]:
        v = self.table.get(key, default)
        if (not isinstance(v, list) or len(v) != 2
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
                or v[0] > v[1]):
            raise self.err(f"{key}: expected [low, high] of finite numbers, low <= high, got {v!r}")
        return float(v[0]), float(v[1])

    def number(self, key, default, **bounds) -> float:
        return V.number(key, self.table.get(key, default), where=f"{self.path}: {self.where}: ", **bounds)


def load(path: str | Path, limits: list[str] | None = None) -> Campaign:
    """The campaign file, every key checked and every run-like case checked as its run
    would check it (hil.run.prepare): a file that loads is a file whose cases run."""
    from controllers.model import read_toml
    from hil.campaign.expand import EXPANDERS, check_cases
    path = Path(path)
    data = read_toml(path, "campaign file", ConfigError)

    def err(where, msg):
        return ConfigError(f"{path}: {where}: {msg}")
    for k in data:
        if k not in ("campaign", "defaults", "steps"):
            raise err("top level", f"unknown table '{k}'; expected campaign, defaults, steps")
    head = data.get("campaign")
    if not isinstance(head, dict) or "name" not in head:
        raise err("[campaign]", "expected a [campaign] table with a name")
    for k in head:
        if k not in CAMPAIGN_KEYS:
            raise err("[campaign]", f"unknown key '{k}'; expected one of {sorted(CAMPAIGN_KEYS)}")
    defaults = data.get("defaults", {})
    for k in defaults:
        if k not in DEFAULT_KEYS:
            raise err("[defaults]", f"unknown key '{k}'; expected one of {sorted(DEFAULT_KEYS)}")
    steps = data.get("steps")
    if not isinstance(steps, list) or not steps:
        raise err("steps", "expected at least one [[steps]] table")
    seed = V.number("seed", head.get("seed", 0), lo=0, hi=V.SEED_MAX, integer=True, where=f"{path}: [campaign]: ")
    camp = Campaign(path, str(head["name"]), str(head.get("description", "")), seed)
    camp_records = _records(path, "[campaign]", head.get("records"))
    names: dict[str, str] = {}
    policies: dict[str, str] = {}
    for i, st in enumerate(steps):
        name = st.get("name")
        where = f"steps[{i}]" + (f" ('{name}')" if name else "")
        if not isinstance(name, str) or not name:
            raise err(where, "missing key 'name'")
        if name in names:
            raise err(where, f"name '{name}' is used twice")
        kind = st.get("kind")
        if kind not in KINDS:
            raise err(where, f"kind: expected one of {list(KINDS)}, got {kind!r}")
        for k in st:
            if k not in KEYS[kind]:
                raise err(where, f"unknown key '{k}' for kind '{kind}'; expected one of {sorted(KEYS[kind])}")
        step = Step(path, where, name, st, defaults, names, camp.seed)
        cases = EXPANDERS[kind](step)
        if kind in LIMITED:
            lims = (_limits(path, "[defaults]", defaults.get("limits")) + _limits(path, where, st.get("limits"))
                    + list(limits or []))
            if lims:
                for c in cases:
                    c.params["limits"] = lims
            check_cases(step, cases)
        policy = _records(path, where, st.get("records")) or camp_records or (
            "faults" if kind == "montecarlo" else "all")
        if kind in LIMITED:
            for c in cases:
                c.records = policy
        if kind == "identify" and policies.get(st.get("from")) != "all":
            src = st.get("from")
            raise err(where, f"from: step '{src}' keeps records = '{policies[src]}', but this step reads the bus logs "
                             f"of all its cases; expected records = \"all\" in step '{src}' (or in [campaign])")
        names[name] = kind
        policies[name] = policy
        camp.steps.append((name, kind, cases))
        if sum(len(c) for _n, _k, c in camp.steps) > V.MAX_CASES:
            raise err(where, f"the campaign would have more than {V.MAX_CASES} cases; expected a smaller "
                             "matrix (or split it into several campaigns)")
    return camp


def _records(path, where, value) -> str | None:
    if value is None:
        return None
    if value not in RECORDS:
        raise ConfigError(f"{path}: {where}: records: expected one of {', '.join(map(repr, RECORDS))}, got {value!r}")
    return value


def _limits(path, where, value) -> list[str]:
    """A step's (or [defaults]') ``limits``: a list of limit expressions (hil.scoring.verdict)."""
    if value is None:
        return []
    from hil.scoring.verdict import checked_limit
    if isinstance(value, str) or not isinstance(value, list) or not all(isinstance(x, str) for x in value):
        raise ConfigError(f"{path}: {where}: limits: expected a list of strings such as [\"diagnosis.missed == 0\"], "
                          f"got {value!r}")
    for x in value:
        try:
            checked_limit(x)
        except ValueError as e:
            raise ConfigError(f"{path}: {where}: limits: {e}") from None
    return list(value)
