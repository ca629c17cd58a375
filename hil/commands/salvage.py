"""``hil salvage RUN...``: finish a killed run's records (hil.records.salvage)."""
from __future__ import annotations

import sys


def add_parser(sub) -> None:
    p = sub.add_parser("salvage", help="finish a killed run's records: run.rrd verifiable, the bus log closed, "
                                       "metrics.json status killed",
                       description="For the folder of a run that was killed (SIGKILL, OOM, power loss): make "
                                   "run.rrd a recording 'rerun rrd verify' and every viewer take (its complete "
                                   "messages), rewrite the bus log with its header right, and write metrics.json "
                                   "with status killed, how far the run got and what its recorded samples score. "
                                   "'hil view', 'hil compare' and 'hil export' do this themselves for a killed "
                                   "run's folder they open.")
    p.add_argument("runs", nargs="+", metavar="RUN", help="run folders of 'hil run'")
    p.set_defaults(func=main)


def main(args) -> int:
    from hil.errors import RecordsError
    from hil.records.salvage import salvage
    rc = 0
    for run in args.runs:
        try:
            m = salvage(run)
        except RecordsError as e:
            print(f"hil salvage: error: {e}", file=sys.stderr)
            rc = 1
            continue
        s, tr = m["salvaged"], m.get("tracking") or {}
        print(f"{run}: killed at {s['recording_run_time_s'] or 0:.2f} s of run time: {s['recording_samples']} samples "
              f"in run.rrd, {s['bus_log_frames']} frames in the bus log"
              + (f"; RMSE {tr['rmse_um']:.3f} µm over the recorded samples" if tr.get("rmse_um") is not None else "")
              + "; metrics.json status killed")
    return rc
