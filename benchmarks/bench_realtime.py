"""Real time that holds: the whole bench against the floor this machine allows, measured in
the same process layout and the same minutes.

Both sides run against the same real-time node (``hil node --clock realtime`` in a process
of its own, paced at 2.5 kHz, on hil-ipc), for ``--duration`` s each:

* bare: a pacing loop that answers every reading at once with a fixed command (no
  controller, no records): what the machine, the node and the transport allow;
* bench: ``hil run --realtime`` itself, MPC + FDeSMO with records on (run.rrd and the BLF
  log written by its writer process), two breakdowns;
* live: the same run streaming its recording to a viewer while it runs (``hil run
  --connect``; the viewer is rerun itself taking the stream and saving it, on loopback),
  unless ``--no-live``; as a run streams by default on this clock (each series' lowest and
  highest of every 10 samples, hil.records.live.envelope), or ``--live-decimate N`` (1:
  every sample). Target (issue 27): misses at most 1.2x the bench's without it, p99
  latency under 150 µs.

Each with normal scheduling (SCHED_OTHER) and with SCHED_FIFO (where permitted: root or
CAP_SYS_NICE), bench and node pinned to CPUs of their own when there are two. Rounds
alternate bare, bench, bare, bench... so a noisy phase of the shared machine hits both;
with the live side, bench and live take turns going first (bare, bench, live; bare, live,
bench; ...), and each round's live/bench is printed beside the ratio of the medians.
Figures: deadline misses per 10^4 samples (the node's own count of samples at which no new
command had arrived), bench latency (reading received -> command sent) p50/p99/max, and
the ratio of misses bench/bare. Targets (issue 12): misses at most 2x the bare loop's, p99
latency under 150 µs.

    .venv/bin/python benchmarks/bench_realtime.py [--duration 6] [--rounds 4] [--json FILE]

Soak (issue 22: real time for as long as a run lasts, not only for 10 s):

    .venv/bin/python benchmarks/bench_realtime.py --soak [SECONDS]     (default 600)

runs ``hil run --realtime --reference sine:10:1:6 --fault none`` (MPC + FDeSMO, records on,
SCHED_FIFO where permitted) for SECONDS, and the bare loop for SECONDS/2 before it and
SECONDS/2 after it (so both sides see the same stretch of the shared machine),
each as a process of its own so that this script can read the memory of every process of
the side (the bench or the bare loop, the node, the records writer) from outside, every
2 s. Figures per side: misses per 10^4 (the node's count), the miss events (a run of
consecutive samples at which the node held something other than the answer to the
sample before, found the same way for both sides: by the counter each NODE_SENSOR
echoes) and the share of them at the most frequent phase of the node's 100 ms heartbeat
(NODE_STATUS/NODE_TEMPS go out at Sample ≡ 0 mod 250; target: no phase over 5 %),
latency p50/p99/max from the reading taken and from the reading's bus time (on hil-ipc
the node's send time), the node's clock slips and watchdog trips (target 0), and the RSS
of each process at 1 min and at the end (target: growth under 10 %). ``run_all.py`` runs
it at 2 min.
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
from hil.interfaces.spec import open_bus, parse_bus  # noqa: E402
from hil.run.clocks import SPIN_S, Realtime  # noqa: E402
from hil.run.link import Link  # noqa: E402
from hil.run.period import LinkStats  # noqa: E402
from hil.run import RunConfig, run  # noqa: E402
from hil.run.machine import MachineClaim  # noqa: E402
from hil.run.nodes import NodeProcess  # noqa: E402

TS = 1 / 2500
HEARTBEAT = 250          # the node's NODE_STATUS/NODE_TEMPS period in samples (Sample ≡ 0 mod 250)
# the phases at which a heartbeat that cost the bench its answer shows: the miss is at the
# reading after the heartbeat's (Sample ≡ 1; before issue 22, 600 of 722 events were there)
HEARTBEAT_PHASES = (0, 1, 2)
SOAK_REFERENCE = "sine:10:1:6"


def miss_events(samples: np.ndarray) -> dict:
    """Strict misses (samples at which the node held something other than the answer to the
    sample before) as events (runs of consecutive samples), and how the events fall on the
    heartbeat's phase (the first sample of each event, mod HEARTBEAT)."""
    samples = np.asarray(samples, dtype=np.int64)
    if not samples.size:
        return {"misses": 0, "events": 0, "top_phase": None, "top_phase_share": 0.0, "heartbeat_share": 0.0,
                "samples": []}
    samples.sort()
    starts = samples[np.r_[True, np.diff(samples) > 1]]
    counts = np.bincount(starts % HEARTBEAT, minlength=HEARTBEAT)
    top = int(np.argmax(counts))
    return {"misses": int(samples.size), "events": int(starts.size), "top_phase": top,
            "top_phase_share": float(counts[top] / starts.size),
            "heartbeat_share": float(counts[list(HEARTBEAT_PHASES)].sum() / starts.size), "samples": samples.tolist()}


def built() -> str:
    """Which node firmware and frame codec these runs used: a checkout whose extensions
    were not built (a clone without ``pip install -e .``) runs the Python ones, which miss
    otherwise; two trees compared side by side must say the same here."""
    from firmware_model.node import C_MISSING, default_firmware
    return (f"node firmware: {default_firmware()}" + (f" ({C_MISSING})" if C_MISSING else "")
            + f"; frame codec: {'c' if P._pzcodec is not None else 'python'}")


def rate_ratio_interval(x: int, nx: int, y: int, ny: int, conf: float = 0.95) -> tuple[float, float, float]:
    """The ratio of two miss rates, x misses in nx samples against y in ny, and its
    exact interval if the misses were independent (Poisson): given x + y, x is binomial
    with p = r nx / (r nx + ny), whose Clopper-Pearson interval gives r's. It counts the
    misses' own scatter only, not the machine's drift from round to round (the rounds'
    own ratios show that): a wide interval says these counts cannot tell the ratio, a
    narrow one says they can if the machine held still."""
    from scipy.stats import beta
    n, a = x + y, (1.0 - conf) / 2.0
    if n == 0:
        return float("nan"), 0.0, float("inf")
    lo = beta.ppf(a, x, y + 1) if x > 0 else 0.0
    hi = beta.ppf(1.0 - a, x + 1, y) if y > 0 else 1.0
    odds = ny / nx

    def r(p):
        return float("inf") if p >= 1.0 else p / (1.0 - p) * odds
    return (x / nx) / (y / ny) if y else float("inf"), r(float(lo)), r(float(hi))


def log_misses(path) -> np.ndarray:
    """The Sample of every strict miss in a bench's bus log: a reading whose echoed counter is
    not that of the bench's answer to the reading before (the first BENCH_CMD logged after
    it). A fallback the node held instead of the answer, or no answer at all (the bench took
    two readings at once and answered the newer), is a miss: the bench's own count
    (hil.run.period) by the log alone."""
    import can
    unpack = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS).raw_unpack
    out, answer, started = [], None, False
    for m in can.LogReader(str(path)):
        if m.arbitration_id == P.ID_CMD and not m.is_rx:
            if answer == "due":
                answer = m.data[0]
        elif m.arbitration_id == P.ID_SENSOR and m.is_rx:
            v = unpack(bytes(m.data))
            if v is None or v[1] != P.STATE_RUNNING:
                continue
            if started and v[0] != answer:
                out.append(v[5])
            started, answer = True, "due"
    return np.array(out, dtype=np.int64)


def bare(duration_s: float, sched: str) -> dict:
    """The pacing loop doing no work, against the real-time node process; it claims the
    machine as a real-time run does (hil.run.machine), so that it never runs beside one."""
    claim = MachineClaim({"out": "benchmarks/bench_realtime.py bare loop"},
                         say=lambda text: print(f"bench_realtime: {text}", file=sys.stderr, flush=True))
    claim.acquire()
    try:
        return _bare(duration_s, sched)
    finally:
        claim.release()


def _bare(duration_s: float, sched: str) -> dict:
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
        flat = np.full(n, np.nan)
        missed = []
        answer = False         # the counter of the answer to the latest reading (False: no reading yet)
        hyg.apply()
        bus.send(P.fd_frame(P.ID_CONTROL, start))
        counter, k, sample0 = 0, 0, None
        perf = time.perf_counter
        t_end = perf() + duration_s + 5.0
        stats = LinkStats()
        link = Link(bus, pump=None, log=lambda m: None, on_other=lambda m: None, stats=stats,
                    time_base=Realtime().time_base(TS))
        last_rx = None
        while k < n and perf() < t_end:
            # the bench's own wait (hil.run.clocks): blocked until SPIN_S before the reading is due, then polling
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
            for w in vs:                    # the same strict count as log_misses
                if answer is not False and w[0] != answer:
                    missed.append(w[5])
                answer = None               # not answered (a newer reading came with it)...
            counter = (counter + 1) & 0xFF
            bus.send(P.fd_frame(P.ID_CMD, pack(counter, 0x7E, *([30000] * 8))))
            answer = counter                # ...but the newest is
            k = v[5] - sample0 + 1
            if k - 1 < n:
                lat[k - 1] = perf() - t_rx
                flat[k - 1] = time.time() - link.stamps[-1]
            link.after()
            last_rx = t_rx
        hyg.release()
        bus.send(P.fd_frame(P.ID_CONTROL, stop))
        truth = node.sim.truth()
    finally:
        bus.shutdown()
        node.close()
    us = lat[np.isfinite(lat)] * 1e6
    return {"samples": k, "misses": truth["late_commands"], "latency": _pct(us),
            "latency_from_frame": _pct(flat[np.isfinite(flat)] * 1e6), "node_timer": truth.get("timer"),
            "clock_slips": truth.get("clock_slips"), "watchdog_trips": truth.get("watchdog_trips"),
            "miss_events": miss_events(np.array(missed)), "hygiene": hyg.report}


def bench(duration_s: float, sched: str, live: str | None = None, live_decimate: int | None = None) -> dict:
    """hil run --realtime: MPC + FDeSMO, records on; with ``live``, streamed to that viewer too."""
    with tempfile.TemporaryDirectory() as d:
        m = run(RunConfig(clock="realtime", controller="mpc", observer="fdesmo", reference="sine:2:0.7:6.3",
                          duration_s=duration_s, faults=[f"3@{0.3 * duration_s:g}", f"5@{0.7 * duration_s:g}"],
                          out=d, progress=False, sched=sched, max_miss_rate=1.0, live=live,
                          live_decimate=live_decimate))
    lat = m["timing"]["latency_us"] or {}
    return {"samples": m["timing"]["steps"], "misses": m["node"]["late_commands"], "status": m["status"],
            "error": m["error"], "latency": lat, "bench_misses": m["timing"]["deadline_misses"],
            "node_timer": m["node"].get("timer"), "hygiene": (m["timing"].get("hygiene") or {}).get("bench")}


class Viewer:
    """A live viewer for the ``live`` side: rerun itself taking the stream on a port and
    writing what it receives to a scratch file (what a viewer on the laptop does, minus
    the drawing), for as long as the benchmark runs. At SCHED_IDLE: a user's viewer is
    on another machine, or (``hil run --serve``) rerun's server, which the bench starts
    at SCHED_IDLE too."""

    def __enter__(self):
        import socket
        import subprocess

        from hil.records.web import idle_priority, rerun_executable
        self.dir = tempfile.TemporaryDirectory()
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.proc = subprocess.Popen([rerun_executable(), "--port", str(port), "--save", f"{self.dir.name}/got.rrd"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     env=dict(os.environ, RERUN_ANALYTICS="0"), preexec_fn=idle_priority)
        self.url = f"rerun+http://127.0.0.1:{port}/proxy"
        for _ in range(200):
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    return self
            time.sleep(0.1)
        raise SystemExit("bench_realtime: the live viewer (rerun --save) never listened")

    def received_bytes(self) -> int:
        p = Path(self.dir.name) / "got.rrd"
        return p.stat().st_size if p.exists() else 0

    def __exit__(self, *exc):
        from firmware_model.rt import stop_process
        stop_process(self.proc)
        self.dir.cleanup()


def _pct(us: np.ndarray) -> dict:
    if not us.size:
        return {}
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}


# -- soak ------------------------------------------------------------------------------------
def _tree(root: int) -> dict:
    """pid -> label ("bench"/"bare", "node", "writer") of ``root`` and its descendants."""
    out, todo = {}, [root]
    while todo:
        pid = todo.pop()
        try:
            cmd = open(f"/proc/{pid}/cmdline", "rb").read().replace(b"\0", b" ").decode(errors="replace")
            kids = []
            for task in os.listdir(f"/proc/{pid}/task"):
                kids += open(f"/proc/{pid}/task/{task}/children").read().split()
        except OSError:
            continue
        label = "node" if " node " in cmd else "writer" if "hil.records.process" in cmd else None
        if pid == root:
            label = "root"
        if label:
            out[pid] = label
        todo += [int(k) for k in kids]
    return out


def _rss_kb(pid: int) -> tuple | None:
    """(resident, of it private) in kB: VmRSS and RssAnon (not shared memory nor files)."""
    got = {}
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith(("VmRSS:", "RssAnon:")):
                got[line.split(":")[0]] = int(line.split()[1])
    except OSError:
        return None
    return (got["VmRSS"], got.get("RssAnon")) if "VmRSS" in got else None


def soak_side(side: str, seconds: float, every_s: float = 2.0) -> dict:
    """One side of the soak in a process of its own; its processes' RSS read every
    ``every_s`` from here. Returns the side's figures."""
    import subprocess
    with tempfile.TemporaryDirectory() as d:
        if side == "bench":
            cmd = [sys.executable, "-m", "hil", "run", "--realtime", "--reference", SOAK_REFERENCE, "--fault", "none",
                   "--duration", f"{seconds:g}", "--max-duration", f"{max(seconds, 600):g}", "--out", d, "--quiet"]
        else:
            cmd = [sys.executable, __file__, "--soak-bare", f"{seconds:g}", "--json", f"{d}/bare.json"]
        env = {**os.environ, "CI": "1"}
        t_start = time.monotonic()
        proc = subprocess.Popen(cmd, cwd=Path(__file__).resolve().parents[1], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT)
        samples = []        # (t from the side's start, {label: rss kB})
        t0 = None
        while proc.poll() is None:
            time.sleep(every_s)
            tree = _tree(proc.pid)
            labels = set(tree.values())
            if t0 is None and {"node"} <= labels and (side == "bare" or "writer" in labels):
                t0 = time.monotonic()      # every process of the side is up: the run starts about now
            if t0 is not None:
                samples.append((time.monotonic() - t0, {lab: _rss_kb(pid) for pid, lab in tree.items()}))
        output = proc.stdout.read().decode(errors="replace")
        wall = time.monotonic() - t_start
        if side == "bench":
            try:
                m = json.loads((Path(d) / "metrics.json").read_text())
            except (OSError, ValueError):
                raise SystemExit(f"soak: the bench run left no metrics.json:\n{output[-2000:]}")
            events = miss_events(log_misses(Path(d) / "bus.blf")) if (Path(d) / "bus.blf").is_file() else {}
            node = m.get("node") or {}
            r = {"status": m["status"], "error": m.get("error"), "samples": m["timing"]["steps"],
                 "misses": node.get("late_commands"), "miss_events": events,
                 "latency": m["timing"].get("latency_us") or {},
                 "latency_from_frame": m["timing"].get("latency_from_frame_us") or {},
                 "clock_slips": node.get("clock_slips"), "watchdog_trips": node.get("watchdog_trips"),
                 "frames_lost": (m.get("records") or {}).get("bus_log_frames_lost"),
                 "sched": ((m["timing"].get("hygiene") or {}).get("bench") or {}).get("sched")}
        else:
            try:
                r = json.loads((Path(d) / "bare.json").read_text())
            except (OSError, ValueError):
                raise SystemExit(f"soak: the bare loop left no figures:\n{output[-2000:]}")
            r["status"] = "completed" if r["samples"] >= int(seconds / TS) else "short"
            r["sched"] = (r.get("hygiene") or {}).get("sched")
    first_t = 60.0 if seconds >= 120 else seconds / 3
    rss = {}
    for lab in ("root", "node", "writer"):
        series = [(t, v[lab]) for t, v in samples if v.get(lab)]
        if not series:
            continue
        at1 = next((x for t, x in series if t >= first_t), series[-1][1])
        end = ([x for t, x in series if t <= seconds - every_s] or [series[-1][1]])[-1]
        rss[side if lab == "root" else lab] = {"first_kb": at1[0], "end_kb": end[0], "growth": end[0] / at1[0] - 1,
                                                "private_first_kb": at1[1], "private_end_kb": end[1],
                                                "first_at_s": first_t}
    r.update({"rss": rss, "wall_s": wall, "seconds": seconds})
    return r


def _merge_bare(a: dict, b: dict, seconds: float) -> dict:
    """The bare loop's two halves as one side: counts added, latency percentiles of the
    halves' (their median for p50/p99, the larger max), RSS of the first half's start and
    the second half's end."""
    out = {"status": "completed" if a["status"] == b["status"] == "completed" else "short",
           "samples": a["samples"] + b["samples"], "misses": a["misses"] + b["misses"], "sched": a.get("sched"),
           "clock_slips": (a.get("clock_slips") or 0) + (b.get("clock_slips") or 0),
           "watchdog_trips": (a.get("watchdog_trips") or 0) + (b.get("watchdog_trips") or 0),
           "halves": [a, b], "seconds": seconds}
    for key in ("latency", "latency_from_frame"):
        la, lb = a.get(key) or {}, b.get(key) or {}
        out[key] = {q: (max if q == "max" else lambda x, y: (x + y) / 2)(la[q], lb[q]) for q in la if q in lb}
    ea, eb = a.get("miss_events") or {}, b.get("miss_events") or {}
    out["miss_events"] = miss_events(np.array(ea.get("samples", []) + eb.get("samples", [])))
    out["rss"] = {}
    for proc in a["rss"]:
        if proc in b["rss"]:
            f, e = a["rss"][proc], b["rss"][proc]
            out["rss"][proc] = {"first_kb": f["first_kb"], "end_kb": e["end_kb"], "growth": e["end_kb"] / f["first_kb"] - 1,
                                "private_first_kb": f["private_first_kb"], "private_end_kb": e["private_end_kb"],
                                "first_at_s": f["first_at_s"], "note": "first half's process, then the second's"}
    return out


def soak_report(seconds: float, sides: dict) -> None:
    rows = []
    for side in ("bare", "bench"):
        r = sides[side]
        ev = r.get("miss_events") or {}
        lat, fl = r.get("latency") or {}, r.get("latency_from_frame") or {}
        rows.append([side, r["status"], r.get("sched") or "-", r["samples"], f"{1e4 * r['misses'] / max(r['samples'], 1):.1f}",
                     ev.get("events", "-"), f"{100 * ev.get('top_phase_share', 0):.1f} % (phase {ev.get('top_phase')})",
                     f"{100 * ev.get('heartbeat_share', 0):.1f} %",
                     " / ".join(f"{lat.get(q, float('nan')):.0f}" for q in ("p50", "p99", "max")),
                     " / ".join(f"{fl.get(q, float('nan')):.0f}" for q in ("p50", "p99", "max")),
                     r.get("clock_slips"), r.get("watchdog_trips")])
    print(table(rows, ["side", "status", "scheduling", "samples", "misses/1e4", "miss events", "top heartbeat phase",
                       "at the heartbeat (phases 0-2)", "latency p50/p99/max µs", "from bus time p50/p99/max µs", "clock slips", "watchdog trips"]))
    print()
    rows = [[side, proc, f"{v['first_kb'] / 1024:.1f}", f"{v['end_kb'] / 1024:.1f}", f"{100 * v['growth']:+.1f} %",
             f"{(v['private_first_kb'] or 0) / 1024:.1f} -> {(v['private_end_kb'] or 0) / 1024:.1f}"]
            for side in ("bare", "bench") for proc, v in sides[side]["rss"].items()]
    first = sides["bench"]["rss"].get("bench", {}).get("first_at_s", 60)
    print(table(rows, ["side", "process", f"RSS at {first:g} s MB", "RSS at the end MB", "growth",
                       "of it private (RssAnon) MB"]))
    b, a = sides["bench"], sides["bare"]
    ratio = (b["misses"] / max(b["samples"], 1)) / max(a["misses"] / max(a["samples"], 1), 0.5 / max(a["samples"], 1))
    growth = max((v["growth"] for v in b["rss"].values()), default=float("nan"))
    print(f"\nsoak of {seconds:g} s: the bench, and the bare loop for half that before it and half after; the "
          f"bench is `hil run --realtime --reference "
          f"{SOAK_REFERENCE} --fault none` (MPC + FDeSMO, records on). Targets: run completed, bench/bare misses <= 2, "
          "no heartbeat phase over 5 % of the miss events, latency p99 < 150 µs, 0 watchdog trips, RSS growth "
          "under 10 %.")
    ev = b.get("miss_events") or {}
    figures("soak", [
        {"figure": f"{seconds:g} s real-time run completed (1 = yes)", "value": int(b["status"] == "completed"),
         "unit": "", "target": ">= 1"},
        {"figure": "soak: bench misses / bare loop's", "value": ratio, "unit": "x", "target": "<= 2"},
        {"figure": "soak: bench misses", "value": 1e4 * b["misses"] / max(b["samples"], 1), "unit": "per 1e4"},
        {"figure": "soak: bare loop misses", "value": 1e4 * a["misses"] / max(a["samples"], 1), "unit": "per 1e4"},
        {"figure": "soak: bench miss events at the top heartbeat phase", "value": 100 * ev.get("top_phase_share", 0),
         "unit": "%", "target": "<= 5"},
        {"figure": "soak: bare loop miss events at the top heartbeat phase",
         "value": 100 * (a.get("miss_events") or {}).get("top_phase_share", 0), "unit": "%"},
        {"figure": "soak: bench miss events at the heartbeat itself (phases 0-2 of 250)",
         "value": 100 * ev.get("heartbeat_share", 0), "unit": "%", "target": "<= 5"},
        {"figure": "soak: bench latency p99", "value": (b.get("latency") or {}).get("p99"), "unit": "µs",
         "target": "<= 150"},
        {"figure": "soak: bench latency from the reading's bus time, p99",
         "value": (b.get("latency_from_frame") or {}).get("p99"), "unit": "µs"},
        {"figure": "soak: node watchdog trips (bench side)", "value": b.get("watchdog_trips") or 0, "unit": "",
         "target": "<= 0"},
        {"figure": "soak: node clock slips (bench side)", "value": b.get("clock_slips") or 0, "unit": ""},
        {"figure": "soak: RSS growth from 1 min to the end, largest of bench, node, writer", "value": 100 * growth,
         "unit": "%", "target": "<= 10"},
    ])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=quick(6.0, 0.5), help="seconds per side and round (default 6)")
    ap.add_argument("--rounds", type=int, default=quick(4, 1),
                    help="alternated rounds per mode (default 4: this machine's misses move by 2x between rounds "
                         "minutes apart, so more, shorter rounds)")
    ap.add_argument("--modes", default=quick("other,fifo", "other"), help="scheduling modes (default other,fifo)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    ap.add_argument("--no-live", dest="live", action="store_false",
                    help="without the live side (hil run --realtime streaming to a viewer, issue 27)")
    ap.add_argument("--live-decimate", type=int, default=None, metavar="N",
                    help="the live side's --live-decimate (default the run's: 10 on this clock; 1: every sample)")
    ap.add_argument("--soak", type=float, nargs="?", const=600.0, default=None, metavar="SECONDS",
                    help="soak: the bare loop and then the bench for SECONDS each (default 600; see the module doc)")
    ap.add_argument("--soak-bare", type=float, default=None, help=argparse.SUPPRESS)   # one soak side's process
    a = ap.parse_args()
    if a.soak_bare is not None:
        r = bare(a.soak_bare, "fifo")
        Path(a.json).write_text(json.dumps(r))
        return
    if a.soak is not None:
        seconds = quick(a.soak, 4.0)
        # the bare loop's minutes bracket the bench's (half before, half after), so that both
        # sides see the same stretch of this shared machine
        first = soak_side("bare", seconds / 2)
        sides = {"bench": soak_side("bench", seconds)}
        sides["bare"] = _merge_bare(first, soak_side("bare", seconds / 2), seconds)
        soak_report(seconds, sides)
        if a.json:
            Path(a.json).write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "seconds": seconds, **sides},
                                               indent=1))
        return
    results = {}
    sides = ("bare", "bench", "live") if a.live else ("bare", "bench")
    from contextlib import nullcontext
    with Viewer() if a.live else nullcontext() as viewer:
        for mode in a.modes.split(","):
            rs = {side: [] for side in sides}
            for i in range(a.rounds):
                rs["bare"].append(bare(a.duration, mode))
                # bench and live take turns going first (bench, live; live, bench; ...): the
                # second side of a round always ran in the first one's wake (its writer's
                # close, its files' removal, the viewer's writing)
                for side in (("bench", "live") if i % 2 == 0 else ("live", "bench")) if a.live else ("bench",):
                    if side == "bench":
                        rs["bench"].append(bench(a.duration, mode))
                        continue
                    before = viewer.received_bytes()
                    rs["live"].append(bench(a.duration, mode, live=viewer.url, live_decimate=a.live_decimate))
                    time.sleep(1.0)        # rerun --save writes what it got within about a second
                    rs["live"][-1]["received_bytes"] = viewer.received_bytes() - before
            results[mode] = rs
    rows = []
    summary = {}
    for mode, rs in results.items():
        per = {}
        for side in sides:
            r = rs[side]
            m10k = [1e4 * x["misses"] / max(x["samples"], 1) for x in r]
            lat = [x["latency"] for x in r if x["latency"]]
            per[side] = {"misses_per_1e4": statistics.median(m10k), "all": m10k,
                         "p50": statistics.median(x["p50"] for x in lat) if lat else None,
                         "p99": statistics.median(x["p99"] for x in lat) if lat else None,
                         "max": max(x["max"] for x in lat) if lat else None,
                         "sched": (r[0].get("hygiene") or {}).get("sched")}
        ratio = per["bench"]["misses_per_1e4"] / max(per["bare"]["misses_per_1e4"], 0.5)
        live_ratio = (per["live"]["misses_per_1e4"] / max(per["bench"]["misses_per_1e4"], 0.5)) if a.live else None
        # each round's own live/bench (the two ran side by side): their spread says how far
        # the medians' ratio can be trusted on this machine
        pairs = ([lv / max(bn, 0.5) for lv, bn in zip(per["live"]["all"], per["bench"]["all"])] if a.live else [])
        for side in sides:
            p = per[side]
            vs = {"bench": f"{ratio:.2f} (bench/bare)", "live": f"{live_ratio:.2f} (live/bench)" if a.live else ""}
            rows.append([mode, side, p["sched"], f"{p['misses_per_1e4']:.1f}",
                         " ".join(f"{x:.0f}" for x in p["all"]),
                         f"{p['p50']:.0f}" if p["p50"] else "-", f"{p['p99']:.0f}" if p["p99"] else "-",
                         f"{p['max']:.0f}" if p["max"] else "-", vs.get(side, "")])
        summary[mode] = {**per, "ratio": ratio, "live_ratio": live_ratio, "live_round_ratios": pairs}
        if a.live:
            rows.append([mode, "live/bench by round", "", "", " ".join(f"{x:.2f}" for x in pairs), "", "", "", ""])
            # all rounds' misses pooled, and how far their counts alone could move the ratio
            counts = {side: (sum(x["misses"] for x in rs[side]), sum(x["samples"] for x in rs[side]))
                      for side in ("live", "bench")}
            pooled, lo, hi = rate_ratio_interval(*counts["live"], *counts["bench"])
            summary[mode]["live_pooled"] = {"counts": counts, "ratio": pooled, "interval_95": [lo, hi]}
            rows.append([mode, "live/bench pooled", "", f"{counts['live'][0]} vs {counts['bench'][0]} misses", "",
                         "", "", "", f"{pooled:.2f} (95 % if Poisson: {lo:.2f}-{hi:.2f})"])
        if a.live:
            got = [x.get("received_bytes", 0) for x in rs["live"]]
            summary[mode]["live_received_bytes"] = got
            if not all(got):
                print(f"bench_realtime: the live viewer received nothing in a round ({got}): the live side is void")
    print(table(rows, ["mode", "side", "scheduling", "misses/1e4 (median)", "per round", "p50 µs", "p99 µs", "max µs",
                       "ratio"]))
    print(f"\n{a.rounds} alternated rounds of {a.duration:g} s per side and mode; misses: the node's count of samples "
          "with no new command; latency: reading received -> command sent in the bench process; the ratio uses the "
          "medians (a median of 0 counts as 0.5). Targets: bench/bare <= 2, bench p99 < 150 µs"
          + ("; live (the same run streaming its recording to a viewer, rerun --save on loopback, --live-decimate "
             f"{a.live_decimate or 'default'}): live/bench <= 1.2, live p99 < 150 µs." if a.live else "."))
    print(built())
    rows = []
    for mode, s in summary.items():
        sched = s["bench"]["sched"] or mode
        rows += [{"figure": f"{sched}: bench misses / bare loop's", "value": s["ratio"], "unit": "x",
                  "target": "<= 2"},
                 {"figure": f"{sched}: bench misses", "value": s["bench"]["misses_per_1e4"], "unit": "per 1e4"},
                 {"figure": f"{sched}: bench latency p99", "value": s["bench"]["p99"], "unit": "µs", "target": "<= 150"}]
        if a.live:
            rows += [{"figure": f"{sched}: misses streaming live / without", "value": s["live_ratio"], "unit": "x",
                      "target": "<= 1.2"},
                     {"figure": f"{sched}: live latency p99", "value": s["live"]["p99"], "unit": "µs",
                      "target": "<= 150"}]
            lp = s["live_pooled"]
            if np.isfinite(lp["ratio"]) and np.isfinite(lp["interval_95"][1]):
                rows += [{"figure": f"{sched}: misses streaming live / without, rounds pooled",
                          "value": lp["ratio"], "unit": "x"},
                         {"figure": f"{sched}: misses, rounds pooled, live side", "value": lp["counts"]["live"][0],
                          "unit": "samples"},
                         {"figure": f"{sched}: misses, rounds pooled, bench side", "value": lp["counts"]["bench"][0],
                          "unit": "samples"},
                         {"figure": f"{sched}: the pooled ratio's 95 % interval if misses were Poisson, low",
                          "value": lp["interval_95"][0], "unit": "x"},
                         {"figure": f"{sched}: the pooled ratio's 95 % interval if misses were Poisson, high",
                          "value": lp["interval_95"][1], "unit": "x"}]
    figures("realtime", rows)
    if a.json:
        Path(a.json).write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "duration_s": a.duration,
                                            "built": built(), "live_decimate": a.live_decimate, "rounds": a.rounds, "results": results,
                                            "summary": summary}, indent=1))


if __name__ == "__main__":
    main()
