"""Where the time goes, for each speed target of issue 17 (and the real-time latency of
issue 12): phase by phase, measured in this run, printed as markdown tables. The
benchmarks say how far a figure is from its target; this says what it is made of.

    .venv/bin/python benchmarks/profile_targets.py [--only startup,loop,case,campaign,realtime] [--quick]

* startup: ``hil run`` of the paper scenario as phases of one process (interpreter, the
  floor's imports, the first module with compiled kernels, the rest of hil's imports,
  set-up, loop, records closed, exit), next to the whole process timed from outside.
* loop: one lock-step period of the MPC paper run split into the in-process node, the
  bench's receive, its accounting, the controller, the command's encoding, the send and
  the records, in µs (each part timed by a wrapper whose own cost, measured in the same
  run, is taken off), next to the same computation without bus (hil.run.offline.simulate).
* case: what a campaign case costs around its loop (records opened and closed, the
  node, metrics), in ms and in % of the loop.
* campaign: ``hil campaign run campaigns/paper.toml`` with 1 and 2 jobs as timelines
  (start, first and last case, report, exit) from its progress lines.
* realtime: the real-time period's parts (p50/p99 µs) in a ``hil run --realtime``.

Wrappers add a little to what they time: the shares are the figures to read.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from _util import quick  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
TS = 1 / 2500


def md(headers, rows) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    return "\n".join(out + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


class Timer:
    """Wraps methods so that each call's time adds to a named bucket; ``own`` is the
    wrapper's own cost per call (measured on an empty function), taken off."""

    def __init__(self):
        self.total: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.samples: dict[str, list] = {}
        self._undo = []
        self.keep_samples = False
        self.own = 0.0

        class Probe:
            def nothing(self):
                return None
        bare = Probe().nothing
        self.wrap(Probe, "nothing", "_own")
        wrapped = Probe().nothing
        n = 50000
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(n):
                bare()
            t1 = time.perf_counter()
            for _ in range(n):
                wrapped()
            t2 = time.perf_counter()
            best = min(best, ((t2 - t1) - (t1 - t0)) / n)
        self.own = max(best, 0.0)
        self.restore()
        for d in (self.total, self.calls, self.samples):
            d.pop("_own", None)

    def wrap(self, cls, name, key):
        orig = getattr(cls, name)
        perf = time.perf_counter
        total, calls = self.total, self.calls
        total.setdefault(key, 0.0)
        calls.setdefault(key, 0)
        samples = self.samples.setdefault(key, [])
        timer = self

        def wrapped(*a, **k):
            t0 = perf()
            try:
                return orig(*a, **k)
            finally:
                dt = perf() - t0
                total[key] += dt
                calls[key] += 1
                if timer.keep_samples:
                    samples.append(dt)
        setattr(cls, name, wrapped)
        self._undo.append((cls, name, orig))

    def restore(self):
        for cls, name, orig in reversed(self._undo):
            setattr(cls, name, orig)
        self._undo.clear()

    def net(self, key) -> float:
        """Seconds in ``key``, less the wrapper's own cost of its calls."""
        return self.total[key] - self.calls[key] * self.own


# -- startup ---------------------------------------------------------------------------------
STARTUP_SCRIPT = r"""
import json, os, sys, time, tempfile
t = {"start": time.perf_counter()}
import numpy, scipy, can, rerun, numba
t["floor"] = time.perf_counter()
import firmware_model.physics
t["first_kernels"] = time.perf_counter()
import hil.run.engine, hil.cli
t["hil"] = time.perf_counter()
from hil.run import RunConfig, run
d = tempfile.mkdtemp()
t0 = time.perf_counter()
m = run(RunConfig(out=d, progress=False))
t["run"] = time.perf_counter()
m["timing"]["run_call_s"] = t["run"] - t0
print(json.dumps({"t": t, "timing": m["timing"], "now": time.perf_counter()}), flush=True)
os._exit(0)
"""


def startup(repeats: int) -> str:
    rows = []
    runs = []
    for i in range(repeats + 1):
        t0 = time.perf_counter()
        r = subprocess.run([PY, "-c", "pass"], capture_output=True)
        t_py = time.perf_counter() - t0
        t0 = time.perf_counter()
        r = subprocess.run([PY, "-c", STARTUP_SCRIPT], capture_output=True, text=True, cwd=ROOT,
                           env={**os.environ, "CI": "1"})
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            raise RuntimeError(r.stderr[-2000:])
        if i:      # the first one warms the caches (numba's, the page cache)
            runs.append((t_py, wall, json.loads(r.stdout.strip().splitlines()[-1])))
    parts = {k: [] for k in ("python", "floor", "first", "hil", "setup", "loop", "exit", "wall")}
    for t_py, wall, x in runs:
        t, tim = x["t"], x["timing"]
        parts["python"].append(t_py)
        parts["floor"].append(t["floor"] - t["start"])
        parts["first"].append(t["first_kernels"] - t["floor"])
        parts["hil"].append(t["hil"] - t["first_kernels"])
        parts["loop"].append(tim["loop_s"])
        parts["setup"].append(tim["run_call_s"] - tim["loop_s"])
        parts["wall"].append(wall)
        parts["exit"].append(wall - t_py - (x["now"] - t["start"]))
    med = {k: statistics.median(v) for k, v in parts.items()}
    names = [("python", "interpreter start and exit (`python -c pass`)"),
             ("floor", "imports of the floor: numpy, scipy, can, rerun, numba"),
             ("first", "the first module with compiled kernels (numba's CPU target set-up, the physics kernels)"),
             ("hil", "the rest of hil's imports (their kernels from numba's cache, the DBC, cantools)"),
             ("setup", "run(): set-up, records opened and closed, metrics (all but the loop)"),
             ("loop", "the loop: 8025 samples"),
             ("exit", "what is left: os._exit, pipes")]
    for k, label in names:
        rows.append((label, f"{med[k]:.3f}", f"{100 * med[k] / med['wall']:.0f} %"))
    rows.append(("**whole process, timed from outside**", f"**{med['wall']:.3f}**", "100 %"))
    floor = med["python"] + med["floor"]
    return (f"Medians of {repeats} processes (after one that warms the caches). Here the interpreter and the "
            f"floor's imports take {floor:.3f} s of the process.\n\n" + md(["phase", "s", "share"], rows))


# -- loop ------------------------------------------------------------------------------------
def loop(duration: float) -> str:
    from controllers.ftc import FaultTolerantController
    from controllers.model import ModelDescription
    from firmware_model.node import VirtualNode, default_firmware
    from hil.run import engine as L
    from hil.run.control import build_controller
    from hil.run.link import Link
    from hil.run.offline import simulate
    from hil.run.period import Period
    from hil.run.references import reference
    with tempfile.TemporaryDirectory() as d:
        L.run(L.RunConfig(out=f"{d}/warm", progress=False, duration_s=duration))      # warm
        tm = Timer()
        tm.wrap(VirtualNode, "service", "node")
        tm.wrap(Link, "take", "take")
        tm.wrap(Period, "reading", "reading")
        tm.wrap(FaultTolerantController, "step_values", "ctrl")
        tm.wrap(Period, "command", "command")
        tm.wrap(Link, "send", "send")
        tm.wrap(L.Run, "_periodic", "periodic")
        try:
            m = L.run(L.RunConfig(out=f"{d}/run", progress=False, duration_s=duration))
        finally:
            tm.restore()
    n = m["timing"]["steps"]
    loop_s = m["timing"]["loop_s"]
    # the wrappers' own cost inside the loop (7 wrapped calls a period, about) is part of loop_s
    wrap_cost = sum(tm.calls.values()) * tm.own
    loop_net = loop_s - wrap_cost
    us = lambda s: 1e6 * s / n  # noqa: E731
    node = tm.net("node")
    take = tm.net("take") - node - tm.calls["node"] * tm.own
    ctrl = tm.net("ctrl")
    reading = tm.net("reading") - ctrl - tm.calls["ctrl"] * tm.own
    command, send, periodic = tm.net("command"), tm.net("send"), tm.net("periodic")
    rest = loop_net - (node + take + reading + ctrl + command + send + periodic)
    rows = [(f"the in-process node (decode BENCH_CMD, firmware, physics, encode NODE_SENSOR; {default_firmware()} "
             "firmware)", node),
            ("the bench's receive (hil-local recv, NODE_SENSOR decode, bus log append)", take),
            ("the bench's accounting of the reading (sample number, echo, trace)", reading),
            ("the controller: MPC + FDeSMO + reallocation (FaultTolerantController.step_values)", ctrl),
            ("the command: channel volts, DAC codes, BENCH_CMD encode", command),
            ("the send (hil-local send, bus log append)", send),
            ("records between periods (rerun chunks, BLF batches, progress)", periodic),
            ("the clock's own loop (hil.run.clocks.lockstep)", rest)]
    ref = reference("paper", ts=TS, duration_s=duration, preview=12).values
    ctrl_direct = build_controller(L.RunConfig(), ModelDescription(), TS)
    t0 = time.perf_counter()
    simulate(ctrl_direct, ref, faults=[(1.5, 2)])
    direct = (time.perf_counter() - t0) / len(ref)
    table_rows = [(label, f"{us(v):.2f}", f"{100 * v / loop_net:.0f} %") for label, v in rows]
    table_rows.append(("**one period**", f"**{us(loop_net):.2f}**", "100 %"))
    return (f"{n} periods of the MPC paper run (warm process); wrapper cost {1e6 * tm.own:.2f} µs a call, "
            f"taken off. {us(loop_net):.1f} µs a period is {TS / (loop_net / n):.1f}x real time; the same "
            f"physics and controller without bus, codec, firmware or records (hil.run.offline.simulate) take "
            f"{1e6 * direct:.1f} µs a step ({TS / direct:.1f}x real time): the loop is "
            f"{(loop_net / n) / direct:.2f}x it.\n\n" + md(["part of the period", "µs", "share"], table_rows))


# -- case ------------------------------------------------------------------------------------
def case(repeats: int) -> str:
    import rerun as rr

    from hil.run import engine as L
    from hil.records import recording as R
    from hil.records import writer as W
    keys = []
    with tempfile.TemporaryDirectory() as d:
        L.run(L.RunConfig(out=f"{d}/warm", progress=False, temperature_c=40.0))
        tm = Timer()
        for cls, name, key in ((L.Run, "__init__", "init"), (L.Run, "_claim_folder", "claim"),
                               (R, "blueprint", "blueprint"), (rr.RecordingStream, "save", "save"),
                               (R.RerunRecorder, "_styles", "styles"), (L.Run, "_records", "records"),
                               (L.Run, "_place_node", "node"), (L.Run, "_sim_setup", "sim"),
                               (L.Run, "_loop", "loop"), (W.RecordWriter, "samples", "samples"),
                               (W.RecordWriter, "close", "wclose"), (L.Run, "_close", "close"),
                               (L, "document", "metrics"), (L.Run, "_finish", "finish"), (L, "run", "run")):
            tm.wrap(cls, name, key)
            keys.append(key)
        # metrics.json is written twice: "running" when the folder is claimed, the result at the
        # finish; only the second is the finish's
        orig_json, orig_finish = L.write_json_atomic, L.Run._finish
        state = {"finish": False}
        tm.total["json"], keys = 0.0, keys + ["json"]

        def json_timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return orig_json(*a, **k)
            finally:
                if state["finish"]:
                    tm.total["json"] += time.perf_counter() - t0

        def finish_flagged(*a, **k):
            state["finish"] = True
            try:
                return orig_finish(*a, **k)
            finally:
                state["finish"] = False
        L.write_json_atomic, L.Run._finish = json_timed, finish_flagged
        tm._undo.insert(0, (L, "write_json_atomic", orig_json))
        tm._undo.insert(0, (L.Run, "_finish", orig_finish))
        try:
            # the final chunk of samples goes out in _close: "samples" there is the last call
            per = []
            for i in range(repeats):
                before = dict(tm.total)
                L.run(L.RunConfig(out=f"{d}/c{i}", progress=False, temperature_c=40.0))
                per.append({k: tm.total[k] - before[k] for k in keys})
        finally:
            tm.restore()
    med = {k: statistics.median(p[k] for p in per) for k in keys}
    loop_s = med["loop"]
    around = med["run"] - loop_s
    ms = lambda s: f"{1e3 * s:.1f}"  # noqa: E731
    pct = lambda s: f"{100 * s / loop_s:.1f} %"  # noqa: E731
    other_records = med["records"] - med["blueprint"] - med["save"] - med["styles"]
    other_finish = med["finish"] - med["close"] - med["metrics"] - med["json"]
    other_close = med["close"] - med["wclose"]
    rest = around - (med["init"] + med["claim"] + med["records"] + med["node"] + med["sim"] + med["finish"])
    rows = [("configuration checked, reference, controller built (Run.__init__)", med["init"]),
            ("the case folder claimed (and metrics.json written with status running)", med["claim"]),
            ("records opened: the blueprint built", med["blueprint"]),
            ("records opened: rerun's save (the blueprint sent, the file opened)", med["save"]),
            ("records opened: series styles (25 static logs)", med["styles"]),
            ("records opened: the rest (BLF writer, trace arrays)", other_records),
            ("the in-process node started", med["node"]),
            ("the simulation channel set up (temperature, faults)", med["sim"]),
            ("records closed: the last chunk of samples, the events", other_close),
            ("records closed: rerun flushed, BLF closed (RecordWriter.close)", med["wclose"]),
            ("metrics computed", med["metrics"]),
            ("the result's metrics.json written (fsync)", med["json"]),
            ("the rest of the finish (ground truth, verdict)", other_finish),
            ("the rest of run()", rest)]
    table_rows = [(label, ms(v), pct(v)) for label, v in rows]
    table_rows.append(("**around the loop**", f"**{ms(around)}**", f"**{pct(around)}**"))
    return (f"Median of {repeats} cases (the paper scenario at 40 °C, after one that warms the process), "
            f"loop {ms(loop_s)} ms a case.\n\n" + md(["part of a case", "ms", "of the loop"], table_rows))


# -- campaign --------------------------------------------------------------------------------


def _timeline(camp: str, jobs: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        p = subprocess.Popen([PY, "-m", "hil", "campaign", "run", camp, "--out", f"{d}/out", "--jobs", str(jobs)],
                             stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=ROOT,
                             env={**os.environ, "CI": "1"})
        first = last = report = None
        for line in p.stderr:
            t = time.perf_counter() - t0
            if line.startswith("[") and "/" in line.split()[0]:
                first = first if first is not None else t
                last = t
            elif "report:" in line:
                report = t
        p.wait()
        end = time.perf_counter() - t0
    if p.returncode not in (0, 3) or None in (first, last, report):   # 3: verdicts failed, an outcome
        raise RuntimeError(f"campaign {camp} --jobs {jobs} failed (exit {p.returncode})")
    return {"first": first, "last": last, "report": report, "end": end}


def campaign(pairs: int) -> str:
    if quick(False, True):
        from bench_campaign import QUICK      # the campaign benchmark's own quick pass
        path = Path(tempfile.mkdtemp()) / "quick.toml"
        path.write_text(QUICK)
        camp = str(path)
    else:
        camp = "campaigns/paper.toml"
    res = {1: [], 2: []}
    for _ in range(pairs):
        for jobs in (1, 2):
            res[jobs].append(_timeline(camp, jobs))
    rows = []
    for jobs in (1, 2):
        med = {k: statistics.median(r[k] for r in res[jobs]) for k in ("first", "last", "report", "end")}
        rows.append((jobs, f"{med['first']:.2f}", f"{med['last'] - med['first']:.2f}",
                     f"{med['report'] - med['last']:.2f}", f"{med['end'] - med['report']:.2f}", f"{med['end']:.2f}"))
    return (f"`hil campaign run {camp}`, whole processes, medians of {pairs} interleaved pairs. The first "
            "column holds the start: imports and, with jobs, the workers' start (the first case's own time "
            "included); then from the first finished case to the last; then the report (tables, plots); "
            "then the exit.\n\n" + md(["jobs", "start to first case s", "first to last case s", "report s",
                                       "exit s", "whole s"], rows))


# -- realtime --------------------------------------------------------------------------------
def realtime(duration: float, sched: str) -> str:
    import numpy as np

    from controllers.ftc import FaultTolerantController
    from controllers.tracking import MPC
    from hil.run import engine as L
    from hil.run.link import Link
    from hil.run.period import Period
    tm = Timer()
    tm.keep_samples = True
    tm.wrap(Period, "reading", "reading")
    tm.wrap(FaultTolerantController, "step_values", "ctrl")
    tm.wrap(Period, "command", "command")
    tm.wrap(Link, "send", "send")
    tm.wrap(MPC, "_qp_step", "osqp")
    try:
        with tempfile.TemporaryDirectory() as d:
            m = L.run(L.RunConfig(clock="realtime", sched=sched, out=d, progress=False, max_miss_rate=1.0,
                                  reference="sine:2:0.7:6.3", duration_s=duration,
                                  faults=[f"3@{0.3 * duration:g}", f"5@{0.7 * duration:g}"]))
    finally:
        tm.restore()
    rows = []
    for key, label in (("reading", "the reading's accounting and the controller (Period.reading)"),
                       ("ctrl", "of which the controller (step_values)"),
                       ("command", "the command (DAC codes, encode)"),
                       ("send", "the send (hil-ipc sendto, the ring for the writer)")):
        v = np.array(tm.samples[key]) * 1e6 - 1e6 * tm.own
        rows.append((label, len(v), f"{np.percentile(v, 50):.1f}", f"{np.percentile(v, 99):.1f}"))
    lat = m["timing"]["latency_us"] or {}
    cs = m["controller_stats"]
    return (f"`hil run --realtime --sched {sched}`, {duration:g} s (MPC + FDeSMO, records on). Latency "
            f"(reading received -> command sent) p50 {lat.get('p50', float('nan')):.0f} µs, p99 "
            f"{lat.get('p99', float('nan')):.0f} µs; misses {m['node']['late_commands']} of "
            f"{m['timing']['steps']}; QP steps: {cs['mpc_active_set']} by the compiled box QP, "
            f"{cs['mpc_solves']} by OSQP.\n\n" + md(["part of the period", "calls", "p50 µs", "p99 µs"], rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="startup,loop,case,campaign,realtime")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (the test suite's check that it runs)")
    a = ap.parse_args()
    if a.quick:
        os.environ["HIL_BENCH_QUICK"] = "1"
    sections = {"startup": ("Start-up of `hil run`", lambda: startup(quick(3, 1))),
                "loop": ("The lock-step period", lambda: loop(quick(3.21, 0.2))),
                "case": ("A campaign case around its loop", lambda: case(quick(5, 1))),
                "campaign": ("A campaign's timeline", lambda: campaign(quick(2, 1))),
                "realtime": ("The real-time period", lambda: realtime(quick(5.0, 0.5), "fifo"))}
    print(f"# Where the time goes ({time.strftime('%Y-%m-%d %H:%M')})\n")
    for key in a.only.split(","):
        title, fn = sections[key]
        print(f"## {title}\n\n{fn()}\n", flush=True)


if __name__ == "__main__":
    main()
