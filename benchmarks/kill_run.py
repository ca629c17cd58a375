"""kill -9 a run at random moments (issue 25); check that its records trail it by about a
second at most, that ``hil salvage`` makes them whole, and that no process survives it.

    python benchmarks/kill_run.py [--kills 20] [--clock both|lockstep|realtime] [--seed 1]

Each trial starts ``hil run`` (a 5 Hz sine, no breakdown, long enough not to end first),
waits until its metrics.json reports progress (the loop is running and has written its
first chunk), waits a further random 0-1.5 s (seeded), snapshots the run's process tree
and kills the run with SIGKILL. Then: every process of the tree gone within 10 s;
``rerun rrd verify`` of the killed run.rrd (expected to fail: no footer); ``hil salvage``;
``rerun rrd verify`` again (must pass); and the run time each record reaches: the
recording's last sample, the bus log's last frame, metrics.json's progress. Their spread
must stay within ``ALLOWED_S`` (one second of run time, and the 0.1 s of a record's own
granularity). Prints one line per kill and a summary; exits 1 on any failure.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from kill_campaign import descendants  # noqa: E402

ALLOWED_S = 1.1
DURATION_S = {"lockstep": 60.0, "realtime": 20.0}


def _progress(out: Path):
    try:
        return (json.loads((out / "metrics.json").read_text()).get("progress") or {}).get("run_time_s")
    except (OSError, ValueError):
        return None


def trial(out: Path, *, clock: str = "lockstep", seed: int = 0, salvage: bool = True, timeout_s: float = 600.0) -> dict:
    """One kill; returns what was measured (see the module doc)."""
    from hil.records.salvage import _verify
    out = Path(out)
    rng = random.Random(seed)
    cmd = [sys.executable, "-m", "hil", "run", "--quiet", "--out", str(out), "--reference", "sine:5:1:6",
           "--fault", "none", "--duration", str(DURATION_S[clock])] + (["--realtime"] if clock == "realtime" else [])
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         env={**os.environ, "CI": "1"})
    t0 = time.monotonic()
    while _progress(out) is None and p.poll() is None and time.monotonic() - t0 < timeout_s:
        time.sleep(0.02)
    time.sleep(rng.uniform(0.0, 1.5))
    tree = descendants(p.pid)
    alive_at_kill = p.poll() is None
    p.send_signal(signal.SIGKILL)
    p.wait()
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and any(Path(f"/proc/{q}").exists() for q in tree):
        time.sleep(0.05)
    survivors = sum(Path(f"/proc/{q}").exists() for q in tree)
    r = {"clock": clock, "seed": seed, "killed_after_progress": alive_at_kill and _progress(out) is not None,
         "survivors": survivors, "verify_before": _verify(out / "run.rrd") if (out / "run.rrd").exists() else "none"}
    if not salvage:
        return r
    s = subprocess.run([sys.executable, "-m", "hil", "salvage", str(out)], cwd=ROOT, capture_output=True, text=True,
                       env={**os.environ, "CI": "1"})
    r["salvage_rc"] = s.returncode
    r["verify_after"] = _verify(out / "run.rrd")
    m = json.loads((out / "metrics.json").read_text())
    sv = m.get("salvaged") or {}
    reach = [sv.get("recording_run_time_s"), sv.get("bus_log_run_time_s"), (m.get("progress") or {}).get("run_time_s")]
    r.update(status=m.get("status"), recording_samples=sv.get("recording_samples", 0),
             bus_log_frames=sv.get("bus_log_frames", 0), reach_s=reach,
             spread_s=(max(reach) - min(reach)) if None not in reach else float("inf"))
    return r


def main(argv=None) -> int:
    import tempfile
    ap = argparse.ArgumentParser(description="kill -9 runs at random moments and salvage them")
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--clock", choices=("both", "lockstep", "realtime"), default="both")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    clocks = ["lockstep", "realtime"] if args.clock == "both" else [args.clock]
    bad = 0
    spreads = []
    with tempfile.TemporaryDirectory(prefix="kill-run-") as d:
        for i in range(args.kills):
            clock = clocks[i % len(clocks)]
            r = trial(Path(d) / f"run{i}", clock=clock, seed=args.seed * 1000 + i)
            ok = (r["killed_after_progress"] and r["survivors"] == 0 and r["verify_after"] is None
                  and r["status"] == "killed" and r["spread_s"] <= ALLOWED_S)
            bad += not ok
            spreads.append(r["spread_s"])
            reach = " / ".join("-" if v is None else f"{v:.2f}" for v in r["reach_s"])
            print(f"kill {i + 1:2d} {clock:8s}: recording / bus log / progress reach {reach} s (spread "
                  f"{r['spread_s']:.2f} s), {r['recording_samples']} samples, {r['bus_log_frames']} frames, "
                  f"survivors {r['survivors']}, verify after salvage {'ok' if r['verify_after'] is None else 'FAILED'}"
                  f"{'' if ok else '  <- FAIL'}", flush=True)
    print(f"{args.kills} kills: {args.kills - bad} whole after salvage, largest spread {max(spreads):.2f} s "
          f"(allowed {ALLOWED_S} s)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
