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

from hil.campaign import load, run_campaign  # noqa: E402


def main() -> None:
    path = ROOT / "campaigns" / "paper.toml"
    n = len(load(path).cases)
    times = {}
    for jobs in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            run_campaign(path, d, jobs=jobs, progress=False)
            times[jobs] = time.perf_counter() - t0
        print(f"campaigns/paper.toml, {n} cases, jobs {jobs}: {times[jobs]:.1f} s")
    print(f"speed-up with 2 jobs: {times[1] / times[2]:.2f}x (2 cores, shared machine)")


if __name__ == "__main__":
    main()
