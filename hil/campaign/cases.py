"""One case run in this process (``run_case``: a run, a chamber soak or an identification),
never raising: a failure is a result."""
from __future__ import annotations

import time
import traceback
from pathlib import Path

from hil.run.settings import RunConfig


#: Input files up to this size travel inside the case (``ship_inputs``); a larger one is
#: read from its path, which the worker must then see (shared storage).
SHIP_MAX_BYTES = 4 << 20


def ship_inputs(params: dict, model: str | None) -> dict:
    """The small files a case reads, for the case to carry: ``{role: [file name, text]}``
    for its model (the step's ``model`` or an identify step's) and a ``csv:`` reference or
    drive. The client reads them when it hands the case out, so a worker needs only the
    installed package, not the checkout or the client's files (decision, issue 26: outputs
    still go to the campaign folder, which every worker must see; inputs need not)."""
    files = {}
    wanted = {"model": model or params.get("model")}
    for key in ("reference", "drive"):
        v = params.get(key)
        if isinstance(v, str) and v.startswith("csv:"):
            wanted[key] = v[4:]
    for role, path in wanted.items():
        if not path:
            continue
        p = Path(path)
        try:
            if p.stat().st_size <= SHIP_MAX_BYTES:
                files[role] = [p.name, p.read_text(encoding="utf-8")]
        except (OSError, UnicodeDecodeError):
            pass     # the run names the missing or unreadable file itself, as without shipping
    return files


def _unpack_inputs(case: dict, out: Path, model: str | None) -> tuple[dict, str | None]:
    """Write the files the case carries into ``out/inputs`` and point its parameters at
    them; (params, model) as the run takes them."""
    params = dict(case["params"])
    files = case.get("files") or {}
    if not files:
        return params, model
    d = out / "inputs"
    d.mkdir(parents=True, exist_ok=True)
    for role, (name, text) in files.items():
        path = d / f"{role}-{Path(name).name}"
        path.write_text(text, encoding="utf-8")
        if role == "model":
            if model is not None:
                model = str(path)
            else:
                params["model"] = str(path)
        else:
            params[role] = "csv:" + str(path)
    return params, model


def run_config(params: dict, out: Path, model: str | None = None) -> RunConfig:
    """The RunConfig of a case's parameters (its names of fault cases dropped)."""
    p = {k: v for k, v in params.items() if k not in ("fault_case", "bus_fault_case")}
    if model is not None:
        p["model"] = model
    return RunConfig(out=str(out), progress=False, **p)


def failed_result(case: dict, out_dir: str, error: str | None = None) -> dict:
    """A case's result before it has run: failed, with ``error``, naming the machine and
    process that ran it (``worker``); run_case fills it in, a case host that died in the
    case returns it as it is (hil.campaign.host)."""
    import os
    import socket
    return {"id": case["id"], "step": case["step"], "kind": case["kind"], "params": case["params"],
            "dir": str(Path(out_dir)), "status": "failed", "error": error, "metrics": None,
            "worker": {"host": socket.gethostname(), "pid": os.getpid()}}


def warm_up() -> None:
    """Import what a run case needs (the loop, the node, the controllers, the recording's
    rerun): 1.3 s of a process's first case here, 0.2 s left after this (measured on
    2026-12-18: a first 0.01 s MPC case 1.38 s cold, 0.19 s after warm_up, 0.04 s
    the second). A case host calls it as it starts (hil.campaign.host)."""
    import rerun.blueprint  # noqa: F401
    import controllers.ftc  # noqa: F401
    import controllers.tracking  # noqa: F401
    import hil.records.recording  # noqa: F401
    import hil.run.engine  # noqa: F401
    import hil.scoring  # noqa: F401


def run_case(case: dict, out_dir: str, model: str | None = None) -> dict:
    """Run one case in this process; never raises (a failure is a result)."""
    t0 = time.time()
    out = Path(out_dir)
    res = failed_result(case, out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        if case["kind"] in ("run", "characterize", "montecarlo"):
            from hil.run import run
            params, model = _unpack_inputs(case, out, model)
            cfg = run_config(params, out, model)
            cfg.label = case["id"]
            m = run(cfg)
            res["metrics"] = m
            res["status"] = "completed" if m["status"] == "completed" else "failed"
            res["error"] = m.get("error")
            keep_records(res, out, case.get("records", "all"))
        elif case["kind"] == "soak":
            res["metrics"] = soak(**case["params"])
            res["status"] = "completed"
        elif case["kind"] == "identify":
            from hil.identify import identify_logs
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


def worth_keeping(res: dict, policy: str) -> bool:
    """Whether a run case's recording and bus log stay under the campaign's ``records``
    policy (hil.campaign.schema). Decisions: ``faults`` keeps failed cases too (nothing
    scored them: their records are all there is), and says "late" through the verdict: a
    case whose checks failed (a limit on detection delay is how a campaign says what
    late is) is kept."""
    m = res.get("metrics") or {}
    failed = res["status"] != "completed" or not (m.get("verdict") or {}).get("passed", True)
    if policy == "all":
        return True
    if policy == "none":
        return False
    if policy == "failed":
        return failed
    d = m.get("diagnosis") or {}
    return failed or any(d.get(k) for k in ("missed", "false_alarms", "unrecovered"))


def keep_records(res: dict, out: Path, policy: str) -> None:
    """Apply the ``records`` policy to a finished run case: the recording and the bus log
    removed where it says so, and metrics.json (kept always) saying which were removed
    and why, so that it names no file that is not there."""
    from hil.jsonio import json_safe, write_json_atomic
    m = res.get("metrics")
    if m is None or worth_keeping(res, policy):
        return
    rec = m.setdefault("records", {})
    removed = []
    for key in ("rrd", "bus_log"):
        name = rec.get(key)
        if name and (out / name).is_file():
            (out / name).unlink()
            removed.append(name)
        rec[key] = None
    rec["removed"] = {"files": removed, "why": f"campaign records = {policy!r}"}
    write_json_atomic(out / "metrics.json", json_safe(m))
    res["records_removed"] = removed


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
