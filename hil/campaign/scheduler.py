"""A campaign run: its cases in waves of steps (a step joins the wave before it unless it
needs one of that wave's results), skipping what results.jsonl already holds, then the
report.

Steps run
in file order; the cases of a step run in parallel (``jobs``) on local processes or on a
Dask cluster. Results do not depend on the executor: every case is seeded.
"""
from __future__ import annotations

import json
import time
import sys
from pathlib import Path

from hil.campaign import cases as C
from hil.campaign.executors import LocalPool, live_submit, make_executor, results_of
from hil.campaign.lock import FolderLock
from hil.campaign.results import CaseLog, Results
from hil.campaign.schema import Campaign, Case, load
from hil.errors import ConfigError
from hil.jsonio import json_default


def run_campaign(path: str | Path, out: str | Path, *, jobs: int = 1, executor: str | None = None,
                 progress: bool = True, retry_failed: bool = False, limits: list[str] | None = None,
                 live: str | None = None, live_cases: bool = False, worker_timeout_s: float = 600.0) -> dict:
    """``live``: a viewer's rerun+http URL that is shown the campaign as it runs
    (hil.campaign.live), with ``live_cases`` each finished case's recording too."""
    camp = load(path, limits)
    out = Path(out).absolute()     # the cases' folders go to workers as absolute paths (a Dask worker's cwd is its own)
    from hil import validate as V
    if executor:
        from hil.campaign.executors import dask_address
        dask_address(executor)          # refused before the folder is touched
    V.writable_folder("--out", out)
    lock = FolderLock(out, camp.name)
    try:
        return _run_campaign(camp, path, out, jobs=jobs, executor=executor, progress=progress,
                             retry_failed=retry_failed, live=live, live_cases=live_cases,
                             worker_timeout_s=worker_timeout_s)
    finally:
        lock.release()


def _run_campaign(camp, path, out: Path, *, jobs: int, executor: str | None, progress: bool,
                  retry_failed: bool, live: str | None = None, live_cases: bool = False,
                  worker_timeout_s: float = 600.0) -> dict:
    _claim(camp, path, out)
    results = Results(out / "results.jsonl")
    todo, stale = _todo(camp, results, retry_failed)
    log = CaseLog(len(camp.cases), len(camp.cases) - len(todo), progress)
    if progress:
        print(f"campaign {camp.name}: {len(camp.cases)} cases, {len(camp.cases) - len(todo)} already done"
              f"{', jobs ' + str(jobs) if not executor else ', ' + executor}", file=sys.stderr, flush=True)
        if stale:
            print(f"campaign {camp.name}: {len(stale)} finished case(s) changed in the file since they ran "
                  f"(e.g. {stale[0].id}); running them again", file=sys.stderr, flush=True)
    _salvage_killed(out, todo, progress)
    watch = None
    if live:
        from hil.campaign.live import CampaignLive
        watch = CampaignLive(live, camp, len(camp.cases), cases=live_cases)

    def finished(res):
        results.append(res)
        log.case(res)
        if watch is not None:
            watch.case(res)
    pool, close = make_executor(jobs, executor, len(todo), worker_timeout_s)
    close = close or pool
    from hil.campaign.executors import DaskPool
    if isinstance(pool, DaskPool):
        try:
            pool.check_storage(out)
        except BaseException:
            close()
            raise
    dash = getattr(pool, "dashboard", lambda: None)()
    if progress and dash:
        print(f"campaign {camp.name}: the Dask dashboard: {dash} (each case's task is named by its id)",
              file=sys.stderr, flush=True)
    waves = _waves(camp.steps)
    try:
        for i_wave, wave in enumerate(waves):
            payloads = _payloads(camp, wave, todo, results, finished, out)
            if not payloads:
                continue
            if pool is None:
                for p in payloads:
                    finished(C.run_case(*p))
                continue
            # the report's matplotlib is loaded once a local worker has no case left to run:
            # on the core it leaves idle, while the others finish theirs
            preload_at = len(payloads) - pool.jobs + 1 if isinstance(pool, LocalPool) and \
                i_wave == len(waves) - 1 else None
            for n_done, res in enumerate(results_of(pool, C.run_case, payloads), 1):
                finished(res)
                if n_done == preload_at:
                    from hil.campaign.report import preload_plotting
                    preload_plotting()
        # the report, while the workers are still there: they read the recordings its plots
        # need (they have rerun loaded) while this process draws the others
        from hil.campaign.report import write_report
        summary = write_report(out, camp, results.done, submit=live_submit(pool))
    finally:
        close()
        if watch is not None:
            watch.close()
    failed = summary["failed_cases"]
    if progress:
        print(f"campaign {camp.name}: {len(camp.cases) - len(failed)} completed, {len(failed)} failed in "
              f"{_minutes(time.time() - log.t0)}; report: {out / 'report.md'}", file=sys.stderr, flush=True)
    return summary


def _salvage_killed(out: Path, todo, progress: bool) -> None:
    """A resumed campaign's cases that a kill cut off mid-run: their folders finished as
    ``hil salvage`` does (hil.records.salvage) before the cases run again, so a folder is
    never left half-written between the kill and the case's rerun, and the note says which."""
    from hil.errors import RecordsError
    from hil.records.salvage import salvage_if_killed
    for c in todo:
        folder = out / "cases" / c.id
        if (folder / "metrics.json").is_file():
            try:
                salvage_if_killed(folder, say=(lambda s: print(f"campaign: {s}; it runs again", file=sys.stderr,
                                                               flush=True)) if progress else (lambda s: None))
            except RecordsError as e:
                print(f"campaign: {folder}: {e}", file=sys.stderr, flush=True)


def _minutes(s: float) -> str:
    """The campaign's wall time as README states it: "8 min 42 s", "26.1 s"."""
    return f"{s:.1f} s" if s < 60 else f"{int(s // 60)} min {int(s % 60)} s"


def _claim(camp: Campaign, path, out: Path) -> None:
    """The folder's campaign.toml becomes this file; a folder with another campaign's
    results is refused."""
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


def _todo(camp: Campaign, results: Results, retry_failed: bool) -> tuple[list[Case], list[Case]]:
    """(cases to run, in file order; finished cases whose parameters changed since)."""
    # resuming after an edit of the file: a finished case whose parameters changed is stale
    stale = [c for c in camp.cases if c.id in results.done and not _same_params(c, results.done[c.id])]
    todo = [c for c in camp.cases if c.id not in results.done or c in stale
            or (retry_failed and results.done[c.id]["status"] != "completed")]
    # what depends on a case that runs again runs again too: an identify step on its sweeps,
    # a run on its identified model (steps come in order, so one pass suffices)
    rerun_steps = {c.step for c in todo}
    for c in camp.cases:
        if c in todo:
            continue
        src = c.params.get("from") if c.kind == "identify" else c.needs
        if src in rerun_steps:
            todo.append(c)
            rerun_steps.add(c.step)
    todo.sort(key=camp.cases.index)
    return todo, stale


def _payloads(camp: Campaign, wave, todo, results: Results, finished, out: Path) -> list[tuple]:
    """(case, folder, model) of every case of the wave left to run; a case whose identify
    step made no model is a failed result at once."""
    payloads = []
    for _name, kind, cases in wave:
        for c in (c for c in cases if c in todo):
            d = {"id": c.id, "step": c.step, "kind": c.kind, "params": dict(c.params), "records": c.records}
            model = None
            if c.needs:
                model = _identified_model(results, camp, c.needs)
                if model is None:
                    res = {"id": c.id, "step": c.step, "kind": c.kind, "params": c.params,
                           "status": "failed", "error": f"model step '{c.needs}' has no model (it failed)",
                           "metrics": None, "wall_s": 0.0, "dir": str(out / "cases" / c.id)}
                    finished(res)
                    continue
            if kind == "identify":
                d["params"]["logs"] = _logs_of(results, camp, c.params["from"])
            else:
                d["files"] = C.ship_inputs(d["params"], model)    # a worker needs none of the client's files
            payloads.append((d, str(out / "cases" / c.id), model))
    return payloads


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


def _same_params(case: Case, result: dict) -> bool:
    """Whether a finished result was run with the case's current parameters (as JSON;
    the identify step's log list is added at run time and not compared)."""
    now = json.loads(json.dumps(case.params, default=json_default))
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
