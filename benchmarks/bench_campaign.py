"""Wall time of campaigns/paper.toml with 1 and 2 local jobs, measured in the same run.

    .venv/bin/python benchmarks/bench_campaign.py
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import figures, quick  # noqa: E402

from hil.campaign import load, run_campaign  # noqa: E402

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


def main() -> None:
    tmp = tempfile.TemporaryDirectory()
    path = quick(ROOT / "campaigns" / "paper.toml", Path(tmp.name) / "quick.toml")
    if not path.exists():
        path.write_text(QUICK)
    n = len(load(path).cases)
    times = {}
    for jobs in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            run_campaign(path, d, jobs=jobs, progress=False)
            times[jobs] = time.perf_counter() - t0
        print(f"campaigns/paper.toml, {n} cases, jobs {jobs}: {times[jobs]:.1f} s")
    print(f"speed-up with 2 jobs: {times[1] / times[2]:.2f}x (2 cores, shared machine)")
    figures("campaign", [{"figure": f"{path.name} ({n} cases), 1 job", "value": times[1], "unit": "s"},
                         {"figure": f"{path.name} ({n} cases), 2 jobs", "value": times[2], "unit": "s"},
                         {"figure": "speed-up with 2 jobs", "value": times[1] / times[2], "unit": "x",
                          "target": ">= 1.7"}])
    tmp.cleanup()


if __name__ == "__main__":
    main()
