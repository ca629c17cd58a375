"""``hil export RUN --format csv|parquet|mdf``: a run's series, events and decoded frames as tables."""
from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser("export", help="a run's series, events and decoded bus frames as CSV, Parquet or MDF4",
                       description="Write a run's records as tables: samples (every series on the sample "
                                   "clock), slower series (temperatures), events, and one table per bus "
                                   "message decoded with the DBC in physical units.")
    p.add_argument("run", help="a run folder of 'hil run' (or its run.rrd)")
    p.add_argument("--format", default="csv", choices=("csv", "parquet", "mdf"),
                   help="csv or parquet (a file per table) or mdf (one MDF4 run.mf4, needs asammdf; default csv)")
    p.add_argument("--out", default=None, help="folder for the tables (default RUN/export)")
    p.set_defaults(func=main)


def main(args) -> int:
    import sys
    from hil.records.export import export
    from hil.records.salvage import salvage_if_killed
    salvage_if_killed(args.run, say=lambda s: print(f"hil export: {s}", file=sys.stderr))
    files = export(args.run, args.format, args.out)
    for f in files:
        print(f)
    return 0
