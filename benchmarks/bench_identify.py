"""Wall time of `hil identify` (eq. 3 and refined thresholds) with one BLAS thread and
with one per core, measured in the same run on the same sweeps.

The `hil` command asks for one BLAS thread (hil/cli.py); this shows why. Each
identification runs in its own process, since BLAS reads its thread count at start.

    .venv/bin/python benchmarks/bench_identify.py
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import figures, quick, table  # noqa: E402

from hil.run import RunConfig, run  # noqa: E402

CODE = ("import sys, time; from hil.identify import identify, load_sweep; "
        "sw = [load_sweep(p) for p in sys.argv[2:]]; t = time.perf_counter(); "
        "identify(sw, thresholds=sys.argv[1]); print(time.perf_counter() - t)")


def timed(threads: str, mode: str, logs: list[str]) -> float:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": threads, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}
    r = subprocess.run([sys.executable, "-c", CODE, mode, *logs], env=env, capture_output=True, text=True,
                       check=True, cwd=ROOT)
    return float(r.stdout.strip().splitlines()[-1])


def main() -> None:
    cores = str(os.cpu_count() or 2)
    with tempfile.TemporaryDirectory() as d:
        logs = []
        for drv, dur in (("sine:1:0:100", quick(2.0, 1.0)), ("chirp:1:100:0:100", quick(1.5, 0.5))):
            out = Path(d) / drv.split(":")[0]
            run(RunConfig(controller="open-loop", drive=drv, duration_s=dur, faults=[], out=str(out), progress=False))
            logs.append(str(out / "bus.blf"))
        rows, got = [], {}
        for mode in quick(("eq3", "refined"), ("eq3",)):
            best = {t: min(timed(t, mode, logs) for _ in range(quick(2, 1))) for t in ("1", cores)}
            got[mode] = best
            rows.append((mode, f"{best['1']:.2f}", f"{best[cores]:.2f}", f"{best[cores] / best['1']:.2f}"))
    print(table(rows, ["thresholds", "1 BLAS thread (s)", f"{cores} BLAS threads (s)", "ratio"]))
    print("\nidentification of a 2 s sine and a 1.5 s chirp (8,750 samples), best of 2 runs each; "
          "ratio > 1: the extra threads cost time.")
    figures("identify", [{"figure": f"hil identify, {mode} thresholds, 1 BLAS thread", "value": b["1"], "unit": "s"}
                         for mode, b in got.items()]
            + [{"figure": f"{mode}: {cores} BLAS threads / 1", "value": got[mode][cores] / got[mode]["1"],
                "unit": "x"}])


if __name__ == "__main__":
    main()
