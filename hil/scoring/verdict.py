"""A run's verdict: checks with limits, each a line of data (name, value, limit, unit,
passed), and the run passes when every check does.

Built in (decisions): with ground truth (the virtual node) and an observer, no
breakdown missed and no false alarm (``diagnosis.missed == 0``,
``diagnosis.false_alarms == 0``: a run that misses a fault does not pass, whatever its
tracking); on the real-time clock, the deadline-miss rate (samples whose
command the node did not hold in time) must not exceed ``--max-miss-rate`` (default 0.5 %:
a run missing more than 1 sample in 200 no longer says much about the controller); with
the MPC, solver failures (every OSQP solve that did not reach a solution, and every step
whose command was not finite) must not exceed 1 % of the steps, because the held command
that replaces a failed solve is not the controller being tested. A completed run that
fails a check keeps status ``completed`` (it ran to its end) and gets
``verdict.passed = false``; ``hil run`` exits with code 3 then.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

MAX_SOLVER_FAILURE_RATE = 0.01

OPS = ("<=", ">=", "==", "!=", "<", ">")
_LIMIT = re.compile(r"^\s*(?:(?P<name>[^:]+?)\s*:\s*)?(?P<path>[A-Za-z_][\w.\[\]*-]*)\s*"
                    r"(?P<op><=|>=|==|!=|<|>)\s*(?P<value>[-+0-9.eEinfa]+)\s*(?P<unit>\S+)?\s*$")
LIMIT_HELP = ("[NAME:] METRIC OP NUMBER [UNIT], METRIC a dotted path into metrics.json: list items by "
              "their name (tracking.segments.100Hz.rmse_um), by index (faults[0]) or all of them "
              "(faults[*].detection_delay_s); OP one of < <= > >= == !=")


@dataclass(frozen=True)
class Limit:
    """A user's limit on any metric (``--limit``, campaign ``limits``): see LIMIT_HELP.

    Decisions: a metric that is null (a fault never detected has no delay) fails its
    limit, and so does a path that names nothing in metrics.json (a typo must not pass);
    ``[*]`` over an empty list (no faults) passes: there is nothing that breaks it."""
    name: str
    path: str
    op: str
    value: float
    unit: str = ""

    @property
    def text(self) -> str:
        return f"{self.path} {self.op} {self.value:g}" + (f" {self.unit}" if self.unit else "")


def checked_limit(expr: str) -> Limit:
    """A limit from its text, its metric checked against the schema (hil.scoring.schema)
    and its value converted to the metric's unit (``< 0.2 mm`` on a µm metric: 200 µm);
    ValueError (one line) for a metric that does not exist or a unit of another dimension."""
    from hil.scoring import schema
    lim = parse_limit(expr)
    value = schema.convert(lim.value, lim.unit, lim.path)
    unit = schema.unit_of(lim.path)
    name = lim.name
    if lim.unit and lim.unit != unit and name == f"{lim.path} {lim.op} {lim.value:g}":
        name += f" {lim.unit}"        # the default name says the number as it was given
    return Limit(name=name, path=lim.path, op=lim.op, value=value, unit=unit)


def parse_limit(expr: str) -> Limit:
    """A limit from its text; ValueError (one line: what was expected) if it is not one."""
    m = _LIMIT.match(str(expr))
    if not m:
        raise ValueError(f"expected {LIMIT_HELP}; got {expr!r}")
    try:
        value = float(m["value"])
    except ValueError:
        raise ValueError(f"expected a number after {m['op']}, got {m['value']!r} in {expr!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"expected a finite number after {m['op']}, got {m['value']!r} in {expr!r}")
    path = m["path"]
    for part in _parts(path):
        if part == "":
            raise ValueError(f"expected a dotted metric path, got {path!r} in {expr!r}")
    return Limit(name=(m["name"] or "").strip() or f"{path} {m['op']} {value:g}", path=path, op=m["op"],
                 value=value, unit=m["unit"] or "")


def _parts(path: str) -> list[str]:
    """'faults[*].detection_delay_s' -> ['faults', '[*]', 'detection_delay_s']."""
    out = []
    for seg in path.split("."):
        while "[" in seg:
            head, rest = seg.split("[", 1)
            if head:
                out.append(head)
            idx, seg = rest.split("]", 1) if "]" in rest else (rest, "")
            out.append(f"[{idx}]")
        if seg:
            out.append(seg)
        elif not out or not out[-1].startswith("["):
            out.append("")
    return out


def resolve(m: dict, path: str) -> list | None:
    """The values a path names in a metrics document ([*] gives several), None if it
    names nothing."""
    vals = [m]
    for part in _parts(path):
        nxt = []
        for v in vals:
            if part.startswith("["):
                if not isinstance(v, list):
                    return None
                idx = part[1:-1]
                if idx == "*":
                    nxt.extend(v)
                elif idx.lstrip("-").isdigit() and -len(v) <= int(idx) < len(v):
                    nxt.append(v[int(idx)])
                else:
                    return None
            elif isinstance(v, dict) and part in v:
                nxt.append(v[part])
            elif isinstance(v, list):      # an item by its name (segments)
                hit = [x for x in v if isinstance(x, dict) and str(x.get("name")) == part]
                if not hit:
                    return None
                nxt.append(hit[0])
            else:
                return None
        vals = nxt
    return vals


def check_limit(m: dict, lim: Limit) -> dict:
    vals = resolve(m, lim.path)
    if vals is None:
        c = check(lim.name, None, lim.value, lim.op, lim.unit)
        c["error"] = f"metrics.json has no {lim.path}"
        return c
    nums = [float(v) if isinstance(v, (bool, int, float)) else None for v in vals]
    passed = all(check(lim.name, v, lim.value, lim.op)["passed"] for v in nums)
    return {"name": lim.name, "value": nums if "[*]" in lim.path else nums[0], "op": lim.op, "limit": lim.value,
            "unit": lim.unit, "passed": passed, "metric": lim.path}


def check(name: str, value, limit: float, op: str, unit: str = "") -> dict:
    if value is None:
        ok = False
    elif op == "<=":
        ok = value <= limit
    elif op == "<":
        ok = value < limit
    elif op == ">=":
        ok = value >= limit
    elif op == ">":
        ok = value > limit
    elif op == "==":
        ok = value == limit
    elif op == "!=":
        ok = value != limit
    else:
        raise ValueError(f"op: expected one of {', '.join(OPS)}, got {op!r}")
    return {"name": name, "value": value, "op": op, "limit": limit, "unit": unit, "passed": bool(ok)}


def verdict(m: dict, *, miss_rate_limit: float | None = None, limits=()) -> dict:
    """The checks of a metrics document: the deadline-miss rate against
    ``miss_rate_limit`` (the real-time clock's; None: no such check), the MPC's solver
    failures, and every user limit (``limits``: their texts)."""
    checks = []
    ti = m.get("timing") or {}
    diag = m.get("diagnosis") or {}
    if (m.get("truth") or {}).get("temperature_c") is not None and diag.get("missed") is not None:
        checks.append(check("no breakdown missed", diag["missed"], 0, "==", "count"))
        checks.append(check("no false alarm", diag.get("false_alarms"), 0, "==", "count"))
    if miss_rate_limit is not None and ti.get("steps"):
        checks.append(check("deadline miss rate", ti.get("miss_rate"), miss_rate_limit, "<=", "fraction"))
    cs = m.get("controller_stats") or {}
    if cs.get("mpc_failures") is not None and ti.get("steps"):
        checks.append(check("MPC solver failure rate", cs["mpc_failures"] / ti["steps"], MAX_SOLVER_FAILURE_RATE,
                            "<=", "fraction"))
    for text in limits or []:
        checks.append(check_limit(m, checked_limit(text)))
    failed = [c for c in checks if not c["passed"]]
    return {"passed": not failed and m.get("status") == "completed", "checks": checks,
            "failed": [c["name"] for c in failed]}
