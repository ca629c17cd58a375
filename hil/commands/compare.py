"""``hil compare RUN RUN...``: metrics side by side and a recording overlaying the runs."""
from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser("compare", help="runs side by side: their metrics, and a recording that overlays them",
                       description="Print the runs' metrics side by side (for two runs with the difference "
                                   "B - A) and write a recording that overlays their series, one view per "
                                   "quantity and one line per run, named after the run.")
    p.add_argument("runs", nargs="+", help="run folders of 'hil run' (two or more)")
    p.add_argument("--out", default="compare.rrd", help="the overlay recording (default compare.rrd)")
    p.add_argument("--no-recording", action="store_true", help="print the table only")
    p.set_defaults(func=main)


def main(args) -> int:
    import sys
    from hil.records.compare import compare
    from hil.records.salvage import salvage_if_killed
    for r in args.runs:
        salvage_if_killed(r, say=lambda s: print(f"hil compare: {s}", file=sys.stderr))
    text, rrd = compare(args.runs, None if args.no_recording else args.out)
    print(text)
    if rrd is not None:
        print(f"\noverlay: {rrd}   view: hil view {rrd}")
    return 0
