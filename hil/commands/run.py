"""``hil run``: one run (closed loop or open-loop drive) with its records."""
from __future__ import annotations

import os
import sys

from ..config import CONTROLLERS, OBSERVERS, RunConfig


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="one bench run; writes metrics.json, run.rrd and the bus log to --out",
                       description="Run the loop against the virtual node (in process by default) or a node on a "
                                   "real bus, and record it.")
    p.add_argument("--out", required=False, default="runs/run", help="output folder (default runs/run)")
    p.add_argument("--controller", default="mpc", choices=CONTROLLERS, help="tracking controller (default mpc)")
    p.add_argument("--observer", default="fdesmo", choices=OBSERVERS, help="fault observer (default fdesmo)")
    p.add_argument("--temperature", type=float, default=23.0, help="chamber temperature, °C (default 23)")
    p.add_argument("--reference", default="paper",
                   help="paper (default: 1/50/100 Hz profile in 10-90%% of stroke), paper-literal (1-10 µm), "
                        "sine:F:LO:HI, step:T:LO:HI, csv:PATH (t_s, µm)")
    p.add_argument("--drive", default=None,
                   help="open-loop drive (with --controller open-loop): sine:F:VLO:VHI, step:T:V0:V1, "
                        "chirp:F0:F1:VLO:VHI, csv:PATH (t_s, V)")
    p.add_argument("--fault", action="append", default=None, metavar="SPEC",
                   help="breakdown: LAYER@TIME, LAYER@max>TIME, LAYER@min>TIME, 'paper' (3@max>1.4 and 5@min>3.1, "
                        "the default for the paper reference) or 'none'; repeatable")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=None, help="seconds (default: the reference's length)")
    p.add_argument("--bus", default=os.environ.get("HIL_BUS", "virtual"),
                   help="virtual (default), socketcan:vcan0 or any python-can interface:channel (env HIL_BUS)")
    p.add_argument("--realtime", action="store_true", help="real-time clock instead of lock-step")
    p.add_argument("--node", default="inprocess", choices=("inprocess", "external"),
                   help="inprocess (default) or external (a 'hil node' process on --bus)")
    p.add_argument("--sim", default=None, help="HOST:PORT of an external node's simulation channel")
    p.add_argument("--model", default=None, help="model file (TOML from 'hil identify') for MPC/FFFB/observers")
    p.add_argument("--log-format", default="blf", choices=("blf", "asc"), help="bus log format (default blf)")
    p.add_argument("--ki", type=float, default=None, help="integral gain, V/(µm s) (default 7000 = paper's 1000 "
                                                          "on bench signals)")
    p.add_argument("--noise", type=float, default=None, help="sensor noise, µm RMS (node default 0.003)")
    p.add_argument("--setpoint", type=float, default=None, help="heater setpoint, °C, sent before the run")
    p.add_argument("--warmup", type=float, default=0.0, help="idle warm-up to fast-forward first, s (lock-step)")
    p.add_argument("--watchdog", type=int, default=None, metavar="PERIODS",
                   help="node watchdog in periods (default 25 lock-step, 250 real time)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=main)


def main(args) -> int:
    faults = args.fault   # None: the default schedule (RunConfig.faults)
    cfg = RunConfig(controller=args.controller, observer=args.observer, temperature_c=args.temperature,
                    reference=args.reference, drive=args.drive, faults=faults, seed=args.seed,
                    duration_s=args.duration, bus=args.bus, clock="realtime" if args.realtime else "lockstep",
                    out=args.out, node=args.node, sim=args.sim, model=args.model, log_format=args.log_format,
                    ki=args.ki, progress=not args.quiet, noise_um=args.noise,
                    watchdog_periods=args.watchdog, setpoint_c=args.setpoint, warmup_s=args.warmup)
    from ..loop import run  # the controllers, node and rerun: not needed for --help
    m = run(cfg)
    print(summary(m, args.out))
    if m["status"] == "failed":
        print(f"hil run: error: {m['error']} (records so far are in {args.out})", file=sys.stderr)
        return 1
    if m["status"] == "interrupted":
        print(f"hil run: interrupted; records up to the stop are in {args.out}", file=sys.stderr)
        return 130
    return 0


def _f(v, fmt="{:.3f}"):
    return "-" if v is None else fmt.format(v)


def summary(m: dict, out: str) -> str:
    r = m["run"]
    lines = [f"run {r['run_id'][:8]}  {r['controller']}/{r['observer'] or '-'}  {r['temperature_c']:g} °C  "
             f"{r['clock']} on {r['bus']}  {m['status']}"]
    ti = m["timing"]
    if not ti["steps"]:   # stopped before the first sample (bus, node): the error says why
        lines.append(f"  no samples run; records: {out}/metrics.json")
        return "\n".join(lines)
    tr = m["tracking"]
    if tr.get("segments"):
        lines.append(f"  {'segment':<10} {'RMSE µm':>9} {'MAXE µm':>9} {'RMSE %':>7}")
        for s in tr["segments"]:
            lines.append(f"  {s['name']:<10} {_f(s['rmse_um']):>9} {_f(s['maxe_um']):>9} {_f(s['rmse_pct'], '{:.2f}'):>7}")
        lines.append(f"  {'overall':<10} {_f(tr['rmse_um']):>9} {_f(tr['maxe_um']):>9} {_f(tr.get('rmse_pct'), '{:.2f}'):>7}")
    if m["faults"]:
        lines.append(f"  {'fault':<8} {'t_fault':>8} {'detected':>9} {'delay ms':>9} {'backup':>7} {'conv ms':>8}")
        for f in m["faults"]:
            d = f.get("detection_delay_s")
            c = f.get("convergence_s")
            lines.append(f"  layer {f['layer']:<2} {f['t_fault_s']:8.4f} {_f(f['t_detected_s'], '{:.4f}'):>9} "
                         f"{_f(None if d is None else 1e3 * d, '{:.1f}'):>9} {_f(f['backup_layer'], '{}'):>7} "
                         f"{_f(None if c is None else 1e3 * c, '{:.1f}'):>8}")
    dr = m.get("drift")
    if dr and dr.get("um_per_s") is not None:
        lines.append(f"  drift: {dr['um_per_s']:.4f} µm/s, internal thermocouple "
                     f"{_f(dr['internal_tc_rate_c_per_min'], '{:.2f}')} °C/min")
    d = m["diagnosis"]
    lines.append(f"  diagnosis: false alarms {d.get('false_alarms')}, missed {d.get('missed')}; saturation "
                 f"{100 * m['saturation']['fraction']:.1f}% of samples")
    lines.append(f"  bus: {m['bus']['frames']} frames, load {100 * m['bus']['load']:.1f}% (1/5 Mbit/s)  timing: "
                 f"{ti['steps']} steps, loop {ti['loop_s']:.2f} s ({_f(ti['realtime_factor'], '{:.1f}')}x real time) of "
                 f"{ti['wall_s']:.2f} s, "
                 f"deadline misses {ti['deadline_misses']}")
    lat = ti.get("latency_us") or {}
    if r["clock"] == "realtime" and lat:
        # the real-time clock's figures of merit: what the node saw late, and how long the
        # bench took from a sensor frame to its command (400 µs is the whole period)
        lines.append(f"  real time: {ti['deadline_misses']} of {ti['steps']} samples missed "
                     f"({100 * ti['deadline_misses'] / max(ti['steps'], 1):.1f}%), {ti.get('late_frames', 0)} late "
                     f"frames; loop latency p50 {lat['p50']:.0f} µs, p99 {lat['p99']:.0f} µs, max {lat['max']:.0f} µs")
    log = (m.get("records") or {}).get("bus_log", "bus.blf")
    lines.append(f"  records: {out}/metrics.json  {out}/run.rrd  {out}/{log}   view: hil view {out}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main(None))
