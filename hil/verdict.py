"""A run's verdict: checks with limits, each a line of data (name, value, limit, unit,
passed), and the run passes when every check does.

Built in (decisions): on the real-time clock, the deadline-miss rate (samples whose
command the node did not hold in time) must not exceed ``--max-miss-rate`` (default 0.5 %:
a run missing more than 1 sample in 200 no longer says much about the controller); with
the MPC, solver failures (every OSQP solve that did not reach a solution, and every step
whose command was not finite) must not exceed 1 % of the steps, because the held command
that replaces a failed solve is not the controller being tested. A completed run that
fails a check keeps status ``completed`` (it ran to its end) and gets
``verdict.passed = false``; ``hil run`` exits with code 3 then.
"""
from __future__ import annotations

MAX_SOLVER_FAILURE_RATE = 0.01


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
    else:
        raise ValueError(f"op: expected <=, <, >=, >, ==, got {op!r}")
    return {"name": name, "value": value, "op": op, "limit": limit, "unit": unit, "passed": bool(ok)}


def verdict(m: dict, cfg) -> dict:
    checks = []
    ti = m.get("timing") or {}
    if cfg.clock == "realtime" and ti.get("steps"):
        checks.append(check("deadline miss rate", ti.get("miss_rate"), cfg.max_miss_rate, "<=", "fraction"))
    cs = m.get("controller_stats") or {}
    if cs.get("mpc_failures") is not None and ti.get("steps"):
        checks.append(check("MPC solver failure rate", cs["mpc_failures"] / ti["steps"], MAX_SOLVER_FAILURE_RATE,
                            "<=", "fraction"))
    failed = [c for c in checks if not c["passed"]]
    return {"passed": not failed and m.get("status") == "completed", "checks": checks,
            "failed": [c["name"] for c in failed]}
