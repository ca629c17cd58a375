"""One process running case after case, as a campaign's host or a Dask worker does for as
long as a campaign lasts: does it stay as it started?

``--cases`` short lock-step cases (``hil.campaign.cases.run_case``, 20 ms of PID each,
records kept) run in this one process; after the first of them and after the last, the
process's threads and resident memory are read, and after the last the CPU it uses while
idle (3 s of sleep). Then the same reference case (2 s of MPC) is timed here and in a
fresh process, alternated, best of 3 each (so that both see the same stretch of the
shared machine). Targets: no thread more after the cases than after the first, resident
memory at most 10 % more, idle CPU under 1 %, the reference loop here at most 1.2x the
fresh process's. Before hil.records.streams, 300 cases left 1210 threads, 914 MB, 15 % of
a CPU spent idle and the reference loop at 1.15x.

    .venv/bin/python benchmarks/soak_host.py [--cases 600]
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import figures, quick, table  # noqa: E402

from hil.campaign.cases import run_case  # noqa: E402


def threads() -> int:
    return len(os.listdir("/proc/self/task"))


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def idle_cpu(seconds: float) -> float:
    """The share of one CPU this process uses while its main thread sleeps."""
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    time.sleep(seconds)
    r1, t1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    return (r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime) / (t1 - t0)


def case(out: Path, i: int, controller: str, duration_s: float) -> dict:
    res = run_case({"id": f"c{i}", "step": "soak-host", "kind": "run",
                    "params": {"controller": controller, "duration_s": duration_s}}, str(out / f"c{i}"))
    if res["status"] != "completed":
        raise SystemExit(f"soak_host: case {i} {res['status']}: {res.get('error')}")
    return res


def reference_loop_ms(out: Path, tag: str) -> float:
    return case(out, tag, "mpc", quick(2.0, 0.2))["metrics"]["timing"]["loop_s"] * 1e3


def fresh_loop_ms(out: Path, tag: str) -> float:
    """The reference case in a new process (after one warm-up case there, as here)."""
    import subprocess
    code = ("import sys; sys.path.insert(0, %r)\n"
            "from pathlib import Path\nfrom soak_host import case, reference_loop_ms\n"
            "case(Path(%r), 'warm', 'pid', 0.02)\nprint(reference_loop_ms(Path(%r), %r))\n"
            % (str(Path(__file__).resolve().parent), str(out), str(out), tag))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise SystemExit(f"soak_host: the fresh process failed: {r.stderr[-1500:]}")
    return float(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=quick(600, 20))
    a = ap.parse_args()
    idle_s = quick(3.0, 0.5)
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        case(out, "first", "pid", 0.02)
        first = {"threads": threads(), "rss": rss_mb()}
        t0 = time.perf_counter()
        for i in range(a.cases):
            case(out, i, "pid", 0.02)
        wall = time.perf_counter() - t0
        time.sleep(0.5)          # rerun's writers finish what the last case handed them
        after = {"threads": threads(), "rss": rss_mb(), "idle": idle_cpu(idle_s)}
        here, fresh = [], []
        for j in range(3):
            here.append(reference_loop_ms(out, f"ref-here{j}"))
            fresh.append(fresh_loop_ms(out, f"ref-fresh{j}"))
        after_ms, before_ms = min(here), min(fresh)
    rows = [("threads", first["threads"], after["threads"]),
            ("resident MB", f"{first['rss']:.0f}", f"{after['rss']:.0f}"),
            ("idle CPU (share of one)", "", f"{after['idle']:.3f}"),
            ("reference MPC case, loop ms (best of 3; first column: a fresh process)", f"{before_ms:.1f}",
             f"{after_ms:.1f}")]
    print(table(rows, ["", "after the first case", f"after {a.cases} more"]))
    print(f"\n{a.cases} cases of 20 ms (PID, lock-step, records kept) in {wall:.1f} s in one process "
          "(hil.campaign.cases.run_case, as a campaign's host runs them); the reference case "
          "after the last, alternated with the same case in a fresh process.")
    figures("soak_host", [
        {"figure": f"threads after {a.cases} cases - after the first", "value": after["threads"] - first["threads"],
         "unit": "threads", "target": "<= 0"},
        {"figure": f"resident memory after {a.cases} cases / after the first", "value": after["rss"] / first["rss"],
         "unit": "x", "target": "<= 1.1"},
        {"figure": "idle CPU after the cases", "value": after["idle"], "unit": "of one CPU", "target": "<= 0.01"},
        {"figure": "reference MPC loop after the cases / in a fresh process", "value": after_ms / before_ms,
         "unit": "x",
         "target": "<= 1.2"}])


if __name__ == "__main__":
    main()
