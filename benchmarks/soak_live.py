"""Soak of a live view: one real-time run streamed to a viewer for as long as users run
one (issue 27), with what the viewer had as it went and what it had at the end.

    .venv/bin/python benchmarks/soak_live.py [--seconds 300] [--every 30] [--json FILE]

The viewer is bench_realtime's: rerun itself taking the stream on a loopback port and
writing what it receives (``rerun --port P --save got.rrd``, at SCHED_IDLE). Every
``--every`` seconds it prints how far the viewer's copy of ``/tracking/sensor`` has come
against the samples the run says it has recorded (its metrics.json's progress: the
viewer's lag behind the records, in seconds of run), and the relay's resident memory and
CPU time. At the end it checks the viewer's copy against run.rrd: each point
one of run.rrd's own samples at its own time, no gap longer than two of the live view's
windows (a dropped chunk is a second: 2500 samples), and the run's last window there.
Exit status 1 if any of that fails.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

import numpy as np  # noqa: E402

from hil.records.readback import rrd_series  # noqa: E402
from bench_realtime import Viewer  # noqa: E402

SERIES = "/tracking/sensor"
DECIMATE = 10          # the real-time clock's default --live-decimate


def _relays() -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if b"hil.records.relay" in (p / "cmdline").read_bytes():
                    out.append(int(p.name))
            except OSError:
                pass
    return out


def _relay_state(pid: int) -> tuple[float, float] | None:
    """(resident MB, CPU s) of a relay process."""
    try:
        rss = next(int(x.split()[1]) for x in open(f"/proc/{pid}/status") if x.startswith("VmRSS:"))
        f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return rss / 1024, (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, StopIteration, ValueError, IndexError):
        return None


def _viewer_last(got: Path) -> float | None:
    try:
        t = rrd_series(got, [SERIES]).get(SERIES, (np.array([]), None))[0]
    except Exception:           # the receiver is writing it: a message cut short
        return None
    return float(t[-1]) if len(t) else None


def _recorded_s(run_dir: Path) -> float | None:
    """Seconds of run the running run's metrics.json says it has recorded."""
    try:
        n = (json.loads((run_dir / "metrics.json").read_text()).get("progress") or {}).get("samples")
    except (OSError, ValueError):
        return None                  # not written yet, or being replaced
    return n / 2500 if n else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=300.0, help="the run's length (default 300)")
    ap.add_argument("--every", type=float, default=30.0, help="seconds between looks (default 30)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d, Viewer() as viewer:
        d = Path(d)
        got = Path(viewer.dir.name) / "got.rrd"
        t0 = time.monotonic()
        run = subprocess.Popen([sys.executable, "-m", "hil", "run", "--realtime", "--fault", "none",
                                "--duration", f"{a.seconds:g}", "--max-duration", f"{max(a.seconds, 600):g}",
                                "--max-miss-rate", "1", "--quiet", "--connect", viewer.url,
                                "--out", str(d / "run")],
                               cwd=ROOT, env=dict(os.environ, CI="1"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        rows = []
        print(f"{'wall s':>8} {'recorded s':>11} {'viewer at s':>12} {'lag s':>6} {'relay MB':>9} {'relay CPU s':>12}")
        nan = float("nan")
        while run.poll() is None:
            time.sleep(a.every)
            last = _viewer_last(got)
            rec = _recorded_s(d / "run")
            states = [s for s in map(_relay_state, _relays()) if s]
            row = {"wall_s": time.monotonic() - t0, "recorded_s": rec, "viewer_s": last,
                   "relay_mb": states[0][0] if states else None, "relay_cpu_s": states[0][1] if states else None}
            row["lag_s"] = rec - last if rec is not None and last is not None and run.poll() is None else None
            rows.append(row)
            f = {k: nan if v is None else v for k, v in row.items()}
            print(f"{f['wall_s']:8.1f} {f['recorded_s']:11.1f} {f['viewer_s']:12.1f} {f['lag_s']:6.1f} "
                  f"{f['relay_mb']:9.1f} {f['relay_cpu_s']:12.1f}", flush=True)
        err = run.stderr.read().decode(errors="replace")
        # rerun --save writes what it got within about a second: wait until it holds the end
        deadline = time.monotonic() + 30
        while (_viewer_last(got) or 0.0) < a.seconds - 2 * DECIMATE / 2500 and time.monotonic() < deadline:
            time.sleep(0.5)          # the receiver's file, written by another process: no event
        t_run, v_run = (np.asarray(x) for x in rrd_series(d / "run" / "run.rrd", [SERIES])[SERIES])
        t_got, v_got = (np.asarray(x) for x in rrd_series(got, [SERIES])[SERIES])
        m = json.loads((d / "run" / "metrics.json").read_text())
    at = np.clip(np.searchsorted(t_run, t_got), 0, len(t_run) - 1)
    own = bool(len(t_got)) and np.array_equal(t_run[at], t_got) and np.array_equal(v_run[at], v_got)
    gap = int(np.diff(np.r_[0, at, len(t_run) - 1]).max()) if len(t_got) else len(t_run)
    checks = {"run completed": m["status"] == "completed",
              "no call dropped, the stream not ended": "not sent to" not in err and "ended (" not in err,
              "every viewer point is run.rrd's own sample": own,
              f"no gap over {2 * DECIMATE} samples": gap <= 2 * DECIMATE,
              "the viewer has the run's last window": bool(len(t_got)) and t_got[-1] >= t_run[-DECIMATE]}
    checks = {k: bool(v) for k, v in checks.items()}
    lags = [r["lag_s"] for r in rows if r["lag_s"] is not None]
    mbs = [r["relay_mb"] for r in rows if r["relay_mb"]]
    print(f"\nrun: {m['status']}, {len(t_run)} samples; viewer: {len(t_got)} points, longest gap {gap} samples; "
          f"the viewer behind the records by {min(lags, default=float('nan')):.1f}-{max(lags, default=float('nan')):.1f} s; "
          f"relay {min(mbs, default=float('nan')):.1f}-{max(mbs, default=float('nan')):.1f} MB")
    for k, v in checks.items():
        print(f"  {'ok  ' if v else 'FAIL'} {k}")
    if err.strip():
        print("the run said:\n" + err.strip()[-2000:])
    if a.json:
        Path(a.json).write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M"), "seconds": a.seconds,
                                            "rows": rows, "points": int(len(t_got)), "samples": int(len(t_run)),
                                            "gap": gap, "checks": checks}, indent=1))
    sys.exit(0 if all(checks.values()) else 1)


if __name__ == "__main__":
    main()
