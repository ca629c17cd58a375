"""Whole-process time of the commands users wait on, against the floor they are compared
with, measured in the same run, alternated (floor, command, floor, command, ...) so a
noisy phase of the shared machine hits both: the bare import of the bench's dependencies
(python -c "import numpy, scipy, can, rerun, numba").

    .venv/bin/python benchmarks/bench_startup.py [--repeats 5]

Target (issue 17): `hil run` of the paper scenario at most 1.8x the floor; `hil --help`
and `hil campaign check` far below it (they load none of numba, rerun, scipy)."""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import figures, quick, table  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
FLOOR = [PY, "-c", "import numpy, scipy, can, rerun, numba"]


def wall(cmd) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True,
                   env={**os.environ, "CI": "1"})
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=quick(5, 1))
    args = ap.parse_args()
    hil = [PY, "-m", "hil"]
    with tempfile.TemporaryDirectory() as d:
        commands = {"hil run (paper scenario)": hil + ["run", "--quiet", "--out", f"{d}/run"],
                    "hil --help": hil + ["--help"],
                    "hil campaign check campaigns/paper.toml": hil + ["campaign", "check", "campaigns/paper.toml"]}
        wall(FLOOR)
        wall(commands["hil run (paper scenario)"])          # warm the caches (numba, pages) first
        times = {k: [] for k in commands}
        floor = []
        for _ in range(args.repeats):
            for k, cmd in commands.items():
                floor.append(wall(FLOOR))
                times[k].append(wall(cmd))
    f = statistics.median(floor)
    rows = [("bare import of numpy, scipy, can, rerun, numba (the floor)", f"{f:.2f} s", "1.00")]
    for k, v in times.items():
        m = statistics.median(v)
        rows.append((k, f"{m:.2f} s", f"{m / f:.2f}"))
    print(table(rows, ["command (whole process)", "median", "x floor"]))
    print(f"\nmedians of {args.repeats} runs each, alternated with {len(floor)} runs of the floor in the same minutes")
    med = {k: statistics.median(v) for k, v in times.items()}
    figures("startup", [
        {"figure": "bare import of the dependencies (the floor)", "value": f, "unit": "s"},
        {"figure": "hil run of the paper scenario, whole process / floor", "value": med["hil run (paper scenario)"] / f,
         "unit": "x", "target": "<= 1.8"},
        {"figure": "hil --help / floor", "value": med["hil --help"] / f, "unit": "x"},
        {"figure": "hil campaign check / floor", "value": med["hil campaign check campaigns/paper.toml"] / f,
         "unit": "x"}])


if __name__ == "__main__":
    main()
