"""A live viewer that stalls, against no viewer: what it costs a run (issue 27: a stalled
receiver does not slow a lock-step run by more than 10 %, nor change a real-time run's
misses beyond noise).

Sides, alternated round by round (each round takes them in a different order):

* none: ``hil run`` (MPC + FDeSMO, records on) without a live view;
* never-reads: ``--connect`` to a peer that accepts the connection and never reads nor
  answers (a viewer hung before its first byte);
* stops-reading: ``--connect`` to rerun itself taking the stream (``rerun --port P
  --save``), stopped with SIGSTOP once it has received 100 kB of it: a viewer that took
  the stream and then hangs.

Lock-step: ``--duration`` s runs (default 20 s of run time, about 1.5 s of loop); the
figures are the loop's time and the whole run's wall time (set-up and the records' close
included: the live stream is given up to 3 s at the end to send what it holds), each
side's median over its rounds against none's. Target: the loop at most 1.10x; the figure
is the median over rounds of each round's side/none (runs seconds apart: this machine's
speed drifts by a third from minute to minute, none's own loop 0.90-1.50 s in one
morning), with the ratio of the medians beside it. Real time
(``--realtime-duration``, default 6 s; SCHED_FIFO where permitted): misses per 10^4,
against none's, with none's own spread between rounds beside it as the noise.

    .venv/bin/python benchmarks/bench_live.py [--rounds 4] [--lockstep-rounds 12] [--duration 20]
        [--realtime-duration 6] [--clock both|lockstep|realtime]

Lock-step rounds are cheap (a 20 s run is ~1 s of loop) and noisy (one run's loop reads
0.6x-1.7x the next one's), so they get three times the real-time rounds by default.
"""
from __future__ import annotations

import argparse
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import figures, quick, table  # noqa: E402
from bench_realtime import Viewer  # noqa: E402

from hil.run import RunConfig, run  # noqa: E402

SIDES = ("none", "never-reads", "stops-reading")


class NeverReads:
    """A peer that accepts and never reads nor answers."""

    def __enter__(self):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen()
        self.url = f"rerun+http://127.0.0.1:{self.sock.getsockname()[1]}/proxy"
        return self

    def __exit__(self, *exc):
        self.sock.close()


class StopsReading(Viewer):
    """bench_realtime's viewer (rerun --save at SCHED_IDLE), stopped (SIGSTOP) once its
    file has ``after_bytes``, continued and ended after the run."""

    def __init__(self, after_bytes: int = 100_000):
        self.after_bytes = after_bytes

    def __enter__(self):
        super().__enter__()
        got = Path(self.dir.name) / "got.rrd"
        # stopped from a process of its own: no thread in the bench's process beside its loop
        self._stopper = subprocess.Popen(["sh", "-c", f"while [ $(stat -c %s {got} 2>/dev/null || echo 0) -lt "
                                          f"{self.after_bytes} ]; do sleep 0.05; done; kill -STOP {self.proc.pid}"])
        return self

    def __exit__(self, *exc):
        self._stopper.kill()
        self._stopper.wait()
        self.proc.send_signal(signal.SIGCONT)
        super().__exit__(*exc)


def one(side: str, clock: str, duration_s: float) -> dict:
    from contextlib import nullcontext
    viewer = {"none": nullcontext(), "never-reads": NeverReads(), "stops-reading": StopsReading()}[side]
    kw = dict(clock="realtime", max_miss_rate=1.0) if clock == "realtime" else {}
    with viewer as v, tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        m = run(RunConfig(duration_s=duration_s, reference="sine:2:0.7:6.3", faults=[f"3@{0.3 * duration_s:g}", f"5@{0.7 * duration_s:g}"],
                          out=d, progress=False, live=getattr(v, "url", None), **kw))
        wall = time.perf_counter() - t0
    return {"status": m["status"], "error": m.get("error"), "loop_s": m["timing"]["loop_s"], "wall_s": wall,
            "misses_per_1e4": 1e4 * m["node"]["late_commands"] / max(m["timing"]["steps"], 1) if kw else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=quick(4, 1), help="real-time rounds per side (default 4)")
    ap.add_argument("--lockstep-rounds", type=int, default=quick(None, 1),
                    help="lock-step rounds per side (default 3x --rounds)")
    ap.add_argument("--duration", type=float, default=quick(20.0, 1.0), help="lock-step run time, s (default 20)")
    ap.add_argument("--realtime-duration", type=float, default=quick(6.0, 0.5), help="real-time run, s (default 6)")
    ap.add_argument("--clock", choices=("both", "lockstep", "realtime"), default="both", help="the sides' clocks")
    a = ap.parse_args()
    lockstep_rounds = a.lockstep_rounds or 3 * a.rounds
    one("none", "lockstep", min(a.duration, 2.0))     # warm: the kernels, rerun
    res = {clock: {s: [] for s in SIDES} for clock in ("lockstep", "realtime")}
    for clock, dur in (("lockstep", a.duration), ("realtime", a.realtime_duration)):
        if a.clock not in ("both", clock):
            del res[clock]
            continue
        for i in range(a.rounds if clock == "realtime" else lockstep_rounds):
            for side in SIDES[i % 3:] + SIDES[:i % 3]:
                r = one(side, clock, dur)
                if r["status"] != "completed":
                    raise SystemExit(f"bench_live: a {clock} run with {side} ended {r['status']}: {r['error']}")
                res[clock][side].append(r)
    rows, figs = [], []
    for clock, by in res.items():
        base = {k: statistics.median(x[k] for x in by["none"]) for k in ("loop_s", "wall_s")}
        if clock == "realtime":
            base["misses_per_1e4"] = statistics.median(x["misses_per_1e4"] for x in by["none"])
        for side in SIDES:
            rs = by[side]
            loop, wall = statistics.median(x["loop_s"] for x in rs), statistics.median(x["wall_s"] for x in rs)
            paired = [x["loop_s"] / n["loop_s"] for x, n in zip(rs, by["none"])]
            row = [clock, side, f"{loop:.3f}", f"{loop / base['loop_s']:.2f}",
                   "" if clock == "realtime" else              # (a real-time run's loop is its duration)
                   f"{statistics.median(paired):.2f} ({' '.join(f'{x:.2f}' for x in paired)})", f"{wall:.2f}",
                   f"{wall / base['wall_s']:.2f}"]
            if clock == "realtime":
                ms = [x["misses_per_1e4"] for x in rs]
                row += [f"{statistics.median(ms):.0f} ({' '.join(f'{x:.0f}' for x in ms)})",
                        f"{statistics.median(ms) / max(base['misses_per_1e4'], 0.5):.2f}"]
            else:
                row += ["", ""]
            rows.append(row)
            if side == "none":
                continue
            if clock == "lockstep":
                figs += [{"figure": f"lock-step loop, live viewer {side} / none (median of rounds)",
                          "value": statistics.median(paired), "unit": "x", "target": "<= 1.1"},
                         {"figure": f"lock-step loop, live viewer {side} / none (ratio of medians)",
                          "value": loop / base["loop_s"], "unit": "x"},
                         {"figure": f"lock-step run's wall time, live viewer {side} / none",
                          "value": wall / base["wall_s"], "unit": "x"}]
            else:
                figs.append({"figure": f"real-time misses, live viewer {side} / none",
                             "value": statistics.median(x["misses_per_1e4"] for x in rs)
                             / max(base["misses_per_1e4"], 0.5), "unit": "x"})
    print(table(rows, ["clock", "live viewer", "loop s (median)", "/ none", "/ none by round", "wall s (median)",
                       "/ none",
                       "misses/1e4 (rounds)", "/ none"]))
    none_rt = [x["misses_per_1e4"] for x in res["realtime"]["none"]] if "realtime" in res else [0.0]
    print(f"\n{lockstep_rounds} lock-step and {a.rounds} real-time rounds per side; lock-step "
          f"{a.duration:g} s runs, real time {a.realtime_duration:g} s "
          f"(SCHED_FIFO where permitted). The noise: none's own real-time rounds spread "
          f"{min(none_rt):.0f}-{max(none_rt):.0f} misses per 10^4. Target: the lock-step loop with a stalled viewer "
          "at most 1.10x none's.")
    figures("live", figs)


if __name__ == "__main__":
    main()
