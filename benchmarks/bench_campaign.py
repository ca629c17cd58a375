"""Wall time of campaigns/paper.toml with 1 and 2 local jobs, and on Dask LocalClusters of
1 and 2 worker processes (when distributed is installed: the test and dask extras; target:
Dask with 2 workers at least 0.9x as fast as --jobs 2, issue 26; the workers set up as
docs/clusters.md says, and once more with Dask's defaults), measured in the same run, in
rounds of all five in turn: each a whole ``hil campaign run`` process, as a user
waits for it (timed in this process, a 1-job campaign after the first would find its
imports and kernels loaded, while 2 jobs start fresh workers: the speed-up read 1.29x
so, and 1.53x as whole processes, in the same hour). A cluster is started before its
timing starts: its start-up is not the campaign's.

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


#: what docs/clusters.md tells a campaign's workers: Dask's statistical profiler off (it
#: samples the worker's threads every 10 ms and sees only the one waiting on its case host)
#: and the case hosts started with the worker (``--preload hil.campaign.host``)
CAMPAIGN_WORKERS = {"config": {"distributed.worker.profile.enabled": False}, "preload": ["hil.campaign.host"]}
#: seconds a fresh cluster is given before the campaign: a cluster's workers are up
#: before its users' campaigns come (a host's imports take about 1.5 s here); a quick pass
#: measures nothing and does not wait
SETTLE_S = quick(5.0, 0.0)


def _dask_process(path: Path, workers: int, setup: dict | None = None) -> float:
    """One campaign on a fresh Dask LocalCluster of ``workers`` worker processes, started
    before the timing (its start-up is not the campaign's: a cluster's workers are up
    before its users' campaigns come). ``setup``: CAMPAIGN_WORKERS, or None for Dask's
    defaults and no preload (the hosts start at the first case)."""
    import dask
    import distributed
    setup = setup or {}
    with dask.config.set(setup.get("config", {})), \
            distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                     dashboard_address=None, preload=setup.get("preload", [])) as cluster, \
            tempfile.TemporaryDirectory() as d:
        if setup:
            time.sleep(SETTLE_S)
        return campaign_process(path, d, "--executor", cluster.scheduler_address)


def main() -> None:
    tmp = tempfile.TemporaryDirectory()
    path = quick(ROOT / "campaigns" / "paper.toml", Path(tmp.name) / "quick.toml")
    if not path.exists():
        path.write_text(QUICK)
    n = len(load(path).cases)
    rounds = quick(3, 1)
    try:
        import distributed  # noqa: F401
        sides = ["jobs1", "dask1", "jobs2", "dask2", "dask2-default"]
    except ImportError:
        print("(distributed not installed: pip install -e '.[dask]' for the Dask LocalCluster figures)")
        sides = ["jobs1", "jobs2"]
    runs = {s: [] for s in sides}
    overhead = []     # a run case's wall time in the campaign beyond its loop, in % of the loop
    # rounds of every side in turn: the shared machine's speed drifts by 1.5x within
    # minutes (paper.toml with 1 job took 19.4-26.6 s in one quarter hour), so a side
    # measured once, or all its runs in a row, reads that drift as its own speed;
    # each ratio below is taken within a round and the rounds' median reported
    for _ in range(rounds):
        for side in sides:
            if side.startswith("dask"):
                runs[side].append(_dask_process(path, int(side[4]), None if side.endswith("default") else
                                                CAMPAIGN_WORKERS))
                continue
            with tempfile.TemporaryDirectory() as d:
                runs[side].append(campaign_process(path, d, "--jobs", side[-1]))
                if side == "jobs1":
                    for line in (Path(d) / "results.jsonl").read_text().splitlines():
                        r = json.loads(line)
                        if r["kind"] == "run" and r["status"] == "completed":
                            loop = r["metrics"]["timing"]["loop_s"]
                            overhead.append(100.0 * (r["wall_s"] - loop) / loop)
    times = {s: statistics.median(v) for s, v in runs.items()}

    def ratio(a: str, b: str) -> float:
        """How many times as fast ``b`` is as ``a``: the median of the rounds' own ratios."""
        return statistics.median(x / y for x, y in zip(runs[a], runs[b]))
    label = {"jobs1": "--jobs 1", "jobs2": "--jobs 2", "dask1": "Dask, 1 worker", "dask2": "Dask, 2 workers",
             "dask2-default": "Dask, 2 workers, Dask's defaults"}
    print(table([[label[s], f"{times[s]:.1f}", ", ".join(f"{x:.1f}" for x in runs[s]), f"{n / times[s]:.2f}"]
                 for s in sides], ["executor", "median s", "rounds s", "cases/s"]))
    print(f"{path.name}, {n} cases, {rounds} round(s) of every executor in turn (2 cores, shared machine)")
    print(f"speed-up with 2 jobs: {ratio('jobs1', 'jobs2'):.2f}x")
    print(f"per-case overhead (1 job): median {statistics.median(overhead):.1f} % of the case's loop time (set-up, "
          "records, metrics and the campaign's own work)")
    rows = []
    if "dask2" in runs:
        r1, r2, r2d = ratio("jobs1", "dask1"), ratio("jobs2", "dask2"), ratio("jobs2", "dask2-default")
        print(f"Dask 1 worker / --jobs 1: {r1:.2f}x as fast; Dask 2 workers / --jobs 2: {r2:.2f}x as fast "
              f"(target >= 0.9; medians of the rounds' ratios); with Dask's defaults (profiler on, hosts started "
              f"at the first case): {r2d:.2f}x")
        print("Dask workers as docs/clusters.md starts them: the profiler off, --preload hil.campaign.host, "
              f"{SETTLE_S:g} s between the cluster's start and the campaign")
        rows = [{"figure": "Dask 2 workers / --jobs 2, speed", "value": r2, "unit": "x", "target": ">= 0.9"},
                {"figure": "Dask 2 workers with Dask's defaults / --jobs 2, speed", "value": r2d, "unit": "x"},
                {"figure": "Dask 1 worker / --jobs 1, speed", "value": r1, "unit": "x"},
                {"figure": "Dask LocalCluster of 2 workers / 1 job, speed-up", "value": ratio("jobs1", "dask2"),
                 "unit": "x"}]
    figures("campaign", [{"figure": f"{path.name} ({n} cases), 1 job", "value": times["jobs1"], "unit": "s"},
                         {"figure": f"{path.name} ({n} cases), 2 jobs", "value": times["jobs2"], "unit": "s"},
                         {"figure": "speed-up with 2 jobs", "value": ratio("jobs1", "jobs2"), "unit": "x",
                          "target": ">= 1.7"},
                         {"figure": "per-case overhead beyond the loop (1 job, median)",
                          "value": statistics.median(overhead), "unit": "% of loop", "target": "<= 5"}] + rows)
    tmp.cleanup()


if __name__ == "__main__":
    main()
