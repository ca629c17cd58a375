"""Real time that holds: the whole bench against the floor this machine allows, measured in
the same process layout and the same minutes.

Both sides run against the same real-time node (``hil node --clock realtime`` in a process
of its own, paced at 2.5 kHz, on hil-ipc), for ``--duration`` s each:

* bare: a pacing loop that answers every reading at once with a fixed command (no
  controller, no records): what the machine, the node and the transport allow;
* bench: ``hil run --realtime`` itself, MPC + FDeSMO with records on (run.rrd and the BLF
  log written by its writer process), two breakdowns.

Each with normal scheduling (SCHED_OTHER) and with SCHED_FIFO (where permitted: root or
CAP_SYS_NICE), bench and node pinned to CPUs of their own when there are two. Rounds
alternate bare, bench, bare, bench... so a noisy phase of the shared machine hits both.
Figures: deadline misses per 10^4 samples (the node's own count of samples at which no new
command had arrived), bench latency (reading received -> command sent) p50/p99/max, and
the ratio of misses bench/bare. Targets (issue 12): misses at most 2x the bare loop's, p99
latency under 150 µs.

    .venv/bin/python benchmarks/bench_realtime.py [--duration 10] [--rounds 2] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from _util import figures, quick, table  # noqa: E402

import numpy as np  # noqa: E402

from firmware_model import protocol as P  # noqa: E402
from firmware_model.rt import Hygiene, machine_cpus  # noqa: E402
from hil.bus import open_bus, parse_bus  # noqa: E402
from hil.clocks import SPIN_S, Link  # noqa: E402
from hil.period import LinkStats  # noqa: E402
from hil.loop import RunConfig, run  # noqa: E402
from hil.nodes import NodeProcess  # noqa: E402

TS = 1 / 2500


def bare(duration_s: float, sched: str) -> dict:
    """The pacing loop doing no work, against the real-time node process."""
    spec = parse_bus("hil-ipc")
    cpus = machine_cpus()
    node = NodeProcess(spec, clock="realtime", temperature_c=23.0, rt_priority=60 if sched == "fifo" else None,
                       cpu=cpus[-1] if len(cpus) >= 2 else None)
    node.wait_ready()
    bus = open_bus(spec)
    hyg = Hygiene(fifo=sched == "fifo", priority=50, cpus=[cpus[0]] if len(cpus) >= 2 else None)
    try:
        node.sim.reset(seed=0, clock="realtime", temperature_c=23.0)
        ctrl = P.codec("NODE_CONTROL")
        start = ctrl.encode({"Request": P.REQ_START, "WatchdogPeriods": 250, "ChamberSetpoint": 0, "SetpointValid": 0,
                             "LockstepTimeout": 1.0})
        stop = ctrl.encode({"Request": P.REQ_STOP, "WatchdogPeriods": 250, "ChamberSetpoint": 0, "SetpointValid": 0,
                            "LockstepTimeout": 1.0})
        pack = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS).raw_pack
        n = int(round(duration_s / TS))
        lat = np.full(n, np.nan)
        hyg.apply()
        bus.send(P.fd_frame(P.ID_CONTROL, start))
        counter, k, sample0 = 0, 0, None
        perf = time.perf_counter
        t_end = perf() + duration_s + 5.0
        stats = LinkStats()
        link = Link(bus, pump=None, log=lambda m: None, on_other=lambda m: None, stats=stats, realtime=True, ts=TS)
        last_rx = None
        while k < n and perf() < t_end:
            # the bench's own wait (hil.clocks): blocked until SPIN_S before the reading is due, then polling
            now = perf()
            timeout = 0.1 if last_rx is None else max(last_rx + 1.5 * TS - now, 0.0)
            spin = 0.0 if last_rx is None else timeout - max(last_rx + TS - SPIN_S - now, 0.0)
            vs = link.take(timeout, sample0, spin)
            t_rx = perf()
            vs = [v for v in vs if v[1] == P.STATE_RUNNING]
            if not vs:
                continue
            v = vs[-1]                      # answer the newest, as the bench does
            if sample0 is None:
                sample0 = v[5]
            counter = (counter + 1) & 0xFF
            bus.send(P.fd_frame(P.ID_CMD, pack(counter, 0x7E, *([30000] * 8))))
            k = v[5] - sample0 + 1
            if k - 1 < n:
                lat[k - 1] = perf() - t_rx
            last_rx = t_rx
        hyg.release()
        bus.send(P.fd_frame(P.ID_CONTROL, stop))
        truth = node.sim.truth()
    finally:
        bus.shutdown()
        node.close()
    us = lat[np.isfinite(lat)] * 1e6
    return {"samples": k, "misses": truth["late_commands"], "latency": _pct(us), "node_timer": truth.get("timer"),
            "hygiene": hyg.report}


def bench(duration_s: float, sched: str) -> dict:
    """hil run --realtime: MPC + FDeSMO, records on."""
    with tempfile.TemporaryDirectory() as d:
        m = run(RunConfig(clock="realtime", controller="mpc", observer="fdesmo", reference="sine:2:0.7:6.3",
                          duration_s=duration_s, faults=[f"3@{0.3 * duration_s:g}", f"5@{0.7 * duration_s:g}"],
                          out=d, progress=False, sched=sched, max_miss_rate=1.0))
    lat = m["timing"]["latency_us"] or {}
    return {"samples": m["timing"]["steps"], "misses": m["node"]["late_commands"], "status": m["status"],
            "error": m["error"], "latency": lat, "bench_misses": m["timing"]["deadline_misses"],
            "node_timer": m["node"].get("timer"), "hygiene": (m["timing"].get("hygiene") or {}).get("bench")}


def _pct(us: np.ndarray) -> dict:
    if not us.size:
        return {}
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=quick(10.0, 0.5), help="seconds per side and round (default 10)")
    ap.add_argument("--rounds", type=int, default=quick(2, 1), help="alternated rounds per mode (default 2)")
    ap.add_argument("--modes", default=quick("other,fifo", "other"), help="scheduling modes (default other,fifo)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    a = ap.parse_args()
    results = {}
    for mode in a.modes.split(","):
        rs = {"bare": [], "bench": []}
        for _ in range(a.rounds):
            rs["bare"].append(bare(a.duration, mode))
            rs["bench"].append(bench(a.duration, mode))
        results[mode] = rs
    rows = []
    summary = {}
    for mode, rs in results.items():
        per = {}
        for side in ("bare", "bench"):
            r = rs[side]
            m10k = [1e4 * x["misses"] / max(x["samples"], 1) for x in r]
            lat = [x["latency"] for x in r if x["latency"]]
            per[side] = {"misses_per_1e4": statistics.median(m10k), "all": m10k,
                         "p50": statistics.median(x["p50"] for x in lat) if lat else None,
                         "p99": statistics.median(x["p99"] for x in lat) if lat else None,
                         "max": max(x["max"] for x in lat) if lat else None,
                         "sched": (r[0].get("hygiene") or {}).get("sched")}
        ratio = per["bench"]["misses_per_1e4"] / max(per["bare"]["misses_per_1e4"], 0.5)
        for side in ("bare", "bench"):
            p = per[side]
            rows.append([mode, side, p["sched"], f"{p['misses_per_1e4']:.1f}",
                         " ".join(f"{x:.0f}" for x in p["all"]),
                         f"{p['p50']:.0f}" if p["p50"] else "-", f"{p['p99']:.0f}" if p["p99"] else "-",
                         f"{p['max']:.0f}" if p["max"] else "-", f"{ratio:.2f}" if side == "bench" else ""])
        summary[mode] = {**per, "ratio": ratio}
    print(table(rows, ["mode", "side", "scheduling", "misses/1e4 (median)", "per round", "p50 µs", "p99 µs", "max µs",
                       "bench/bare"]))
    print(f"\n{a.rounds} alternated rounds of {a.duration:g} s per side and mode; misses: the node's count of samples "
          "with no new command; latency: reading received -> command sent in the bench process; the ratio uses the "
          "medians (a bare median of 0 counts as 0.5). Targets: bench/bare <= 2, bench p99 < 150 µs.")
    rows = []
    for mode, s in summary.items():
        sched = s["bench"]["sched"] or mode
        rows += [{"figure": f"{sched}: bench misses / bare loop's", "value": s["ratio"], "unit": "x",
                  "target": "<= 2"},
                 {"figure": f"{sched}: bench misses", "value": s["bench"]["misses_per_1e4"], "unit": "per 1e4"},
                 {"figure": f"{sched}: bench latency p99", "value": s["bench"]["p99"], "unit": "µs", "target": "<= 150"}]
    figures("realtime", rows)
    if a.json:
        Path(a.json).write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "duration_s": a.duration,
                                            "rounds": a.rounds, "results": results, "summary": summary}, indent=1))


if __name__ == "__main__":
    main()
