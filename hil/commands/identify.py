"""``hil identify LOG... --out model.toml``: a model from recorded open-loop sweeps."""
from __future__ import annotations

import json
import sys

from hil.identify import THRESHOLD_CHOICES


def add_parser(sub) -> None:
    p = sub.add_parser("identify", help="identify the DPSA model from open-loop sweeps (bus logs or run.rrd)")
    p.add_argument("logs", nargs="+", help="bus.blf / bus.asc / run.rrd of open-loop runs, or their run folders")
    p.add_argument("--out", required=True, help="model file to write (TOML)")
    p.add_argument("--thresholds", default="eq3", choices=THRESHOLD_CHOICES,
                   help="PI thresholds: eq. (3) (default), Table I's, or refined (eq. 3's, then fitted to the data)")
    p.add_argument("--temperature", type=float, default=None, metavar="C",
                   help="temperature (°C) of logs that carry none (no NODE_TEMPS frames); such logs are refused "
                        "without it")
    p.add_argument("--plot", default=None, metavar="PNG",
                   help="picture of the fit (default: next to --out, model.toml -> model.png)")
    p.add_argument("--no-plot", action="store_true", help="no picture of the fit")
    p.add_argument("--json", action="store_true", help="print the full report as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=main)


def main(args) -> int:
    from hil import validate as V
    V.writable_file("--out", args.out)          # before the fit, not after it
    if args.temperature is not None:
        V.number("--temperature", args.temperature, lo=-40.0, hi=200.0, unit="°C")
    if args.plot and not args.no_plot:
        V.writable_file("--plot", args.plot)
    from hil.identify import identify_logs
    progress = None if args.quiet else (lambda msg: print(f"hil identify: {msg}", file=sys.stderr, flush=True))
    rep = identify_logs(args.logs, out=args.out, thresholds=args.thresholds,
                        plot=False if args.no_plot else args.plot, progress=progress,
                        temperature_c=args.temperature)
    if args.json:
        print(json.dumps(rep, indent=1))
        return 0
    print(f"identified: k/m = {rep['k_m']:.4g} 1/s^2, b/m = {rep['b_m']:.4g} 1/s  "
          f"({rep['natural_frequency_hz']:.0f} Hz, damping {rep['damping']:.3f}), d33 = {rep['d33_um_per_v']:.5f} µm/V, "
          f"stroke {rep['stroke_um']:.3f} µm")
    rf = rep.get("threshold_refinement")
    if rf:
        print(f"thresholds (refined from eq. 3): {', '.join(f'{r:.2f}' for r in rep['pi_thresholds'])} V; "
              f"fit RMSE {rf['rmse_before_um']:.4f} -> {rf['rmse_after_um']:.4f} µm"
              + (f"; {rf['merged_pairs']} pair(s) closer than 0.5 V act as one operator" if rf["merged_pairs"] else ""))
    lo, hi = rep["psi_valid_c"]
    print("psi: " + ", ".join(f"{float(t):g} °C -> {v:.4f}" for t, v in rep["psi"].items())
          + f"  (trusted {lo:g}..{hi:g} °C; held at the nearest end outside, and a run there warns)")
    print(f"  {'log':<50} {'T °C':>6} {'RMSE µm':>9} {'MAXE µm':>9} {'% stroke':>9}")
    for f in rep["fits"]:
        print(f"  {f['log'][-50:]:<50} {f['temperature_c']:6.1f} {f['rmse_um']:9.4f} {f['maxe_um']:9.4f} "
              f"{f['rmse_pct_stroke']:9.2f}")
    print(f"model written to {args.out}" + (f"; fit plotted in {rep['plot']}" if rep.get("plot") else ""))
    return 0
