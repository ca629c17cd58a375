"""Wall time of campaigns/paper.toml with 1 and 2 local jobs, and on Dask LocalClusters of
1 and 2 worker processes (when distributed is installed: the test and dask extras; target:
Dask with 2 workers at least 0.9x as fast as --jobs 2, issue 26), measured in
the same run: each a whole ``hil campaign run`` process, as a user waits for it (timed in
this process, a 1-job campaign after the first would find its imports and kernels
loaded, while 2 jobs start fresh workers: the speed-up read 1.29x so, and 1.53x as whole
processes, in the same hour). The cluster is started before its timing starts: its start-up is not the
campaign's.

    .venv/bin/python benchmarks/bench_campaign.py
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import figures, quick, table  # noqa: E402

from hil.campaign import load  # noqa: E402

# the quick pass (run_all.py --quick): two short cases, so the benchmark is checked to run
QUICK = """
[campaign]
name = "quick"
description = "two short cases"

[[steps]]
name = "runs"
kind = "run"
temperatures = [23, 40]
controllers = ["pid"]
observers = ["fdesmo"]
faults = { one = ["3@0.1"] }
reference = "sine:5:1:6"
duration_s = 0.2
"""


def campaign_process(path: Path, out: str, *args: str) -> float:
    """Seconds of one whole ``hil campaign run`` process (exit 3, cases that failed their
    verdict, is an outcome of the campaign, not of the process: paper.toml's 60 °C cases
    miss a breakdown, trap 8)."""
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "hil", "campaign", "run", str(path), "--out", out, "--quiet", *args],
                       cwd=ROOT, stdout=subprocess.DEVNULL, env={**os.environ, "CI": "1"})
    if p.returncode not in (0, 3):
        raise subprocess.CalledProcessError(p.returncode, p.args)
    return time.perf_counter() - t0


def main() -> None:
    tmp = tempfile.TemporaryDirectory()
    path = quick(ROOT / "campaigns" / "paper.toml", Path(tmp.name) / "quick.toml")
    if not path.exists():
        path.write_text(QUICK)
    n = len(load(path).cases)
    rounds = quick(3, 1)
    runs = {1: [], 2: []}
    overhead = []     # a run case's wall time in the campaign beyond its loop, in % of the loop
    for _ in range(rounds):       # interleaved pairs: a noisy phase of the shared machine hits both
        for jobs in (1, 2):
            with tempfile.TemporaryDirectory() as d:
                runs[jobs].append(campaign_process(path, d, "--jobs", str(jobs)))
                if jobs == 1:
                    for line in (Path(d) / "results.jsonl").read_text().splitlines():
                        r = json.loads(line)
                        if r["kind"] == "run" and r["status"] == "completed":
                            loop = r["metrics"]["timing"]["loop_s"]
                            overhead.append(100.0 * (r["wall_s"] - loop) / loop)
    times = {jobs: statistics.median(v) for jobs, v in runs.items()}
    for jobs, v in runs.items():
        print(f"{path.name}, {n} cases, jobs {jobs}: median {times[jobs]:.1f} s ({', '.join(f'{x:.1f}' for x in v)})")
    print(f"speed-up with 2 jobs: {times[1] / times[2]:.2f}x (medians of {rounds} interleaved pairs; 2 cores, "
          "shared machine)")
    print(f"per-case overhead (1 job): median {statistics.median(overhead):.1f} % of the case's loop time (set-up, "
          "records, metrics and the campaign's own work)")
    rows = []
    try:
        import distributed
    except ImportError:
        print("(distributed not installed: pip install -e '.[dask]' for the Dask LocalCluster figure)")
    else:
        for workers in (1, 2):     # a cluster each, started before its timing (its start-up is not the campaign's)
            with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                          dashboard_address=None) as cluster, tempfile.TemporaryDirectory() as d:
                times[f"dask{workers}"] = campaign_process(path, d, "--executor", cluster.scheduler_address)
        print(table([[f"--jobs {j}", f"{times[j]:.1f}", f"{n / times[j]:.2f}"] for j in (1, 2)]
                    + [[f"Dask, {w} worker(s)", f"{times[f'dask{w}']:.1f}", f"{n / times[f'dask{w}']:.2f}"]
                       for w in (1, 2)], ["executor", "wall s", "cases/s"]))
        r1, r2 = times[1] / times["dask1"], times[2] / times["dask2"]
        print(f"Dask 1 worker / --jobs 1: {r1:.2f}x as fast; Dask 2 workers / --jobs 2: {r2:.2f}x as fast "
              f"(target >= 0.9; the Dask sides one run each, the local ones medians)")
        rows = [{"figure": "Dask 2 workers / --jobs 2, speed", "value": r2, "unit": "x", "target": ">= 0.9"},
                {"figure": "Dask 1 worker / --jobs 1, speed", "value": r1, "unit": "x"},
                {"figure": "Dask LocalCluster of 2 workers / 1 job, speed-up", "value": times[1] / times["dask2"],
                 "unit": "x"}]
    figures("campaign", [{"figure": f"{path.name} ({n} cases), 1 job", "value": times[1], "unit": "s"},
                         {"figure": f"{path.name} ({n} cases), 2 jobs", "value": times[2], "unit": "s"},
                         {"figure": "speed-up with 2 jobs", "value": times[1] / times[2], "unit": "x",
                          "target": ">= 1.7"},
                         {"figure": "per-case overhead beyond the loop (1 job, median)",
                          "value": statistics.median(overhead), "unit": "% of loop", "target": "<= 5"}] + rows)
    tmp.cleanup()


if __name__ == "__main__":
    main()
