"""``hil run``: one run (closed loop or open-loop drive) with its records."""
from __future__ import annotations

import os
import sys

from hil.run.settings import CONTROLLERS, OBSERVERS, RunConfig
from hil.scoring.verdict import LIMIT_HELP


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
    p.add_argument("--duration", type=float, default=None,
                   help="seconds (default: the reference's length; at most --max-duration)")
    p.add_argument("--max-duration", type=float, default=600.0, metavar="S",
                   help="the longest run accepted, s (default 600; up to 10800: the record is kept in memory, about "
                        "130 bytes a sample)")
    p.add_argument("--bus", default=os.environ.get("HIL_BUS"),
                   help="hil-local (default on the lock-step clock: in this process), hil-ipc (default with "
                        "--realtime: between processes of this machine), socketcan:vcan0, or any python-can "
                        "interface:channel (env HIL_BUS)")
    p.add_argument("--realtime", action="store_true",
                   help="real-time clock: the node samples at 2.5 kHz on its own, in a process this run starts")
    p.add_argument("--bus-fault", action="append", default=None, metavar="SPEC",
                   help="inject a bus fault, KIND:DIRECTION[:PARAM][@START[-END]|:RATE%%] (repeatable); KIND: drop, "
                        "dup, delay, reorder, corrupt, error-frame, silent, babble, bus-off; DIRECTION: cmd or sensor; "
                        "e.g. 'dup:cmd@1.0', 'drop:sensor:1%%', 'silent:sensor@1.0-1.2'")
    p.add_argument("--on-missing", default="hold", choices=("hold", "ramp"),
                   help="command for a sample whose reading did not come in time: hold the last one (default) or "
                        "ramp it towards 0 V")
    p.add_argument("--node-timeout", type=float, default=2.0, metavar="S",
                   help="seconds without any reading before the node counts as gone and the run fails (default 2)")
    p.add_argument("--lockstep-timeout", type=float, default=1.0, metavar="S",
                   help="lock-step: the node goes safe after this many wall seconds without a command (0.01-2.55, "
                        "default 1)")
    p.add_argument("--max-miss-rate", type=float, default=0.005, metavar="FRACTION",
                   help="real time: a run missing more than this fraction of its samples fails its verdict "
                        "(default 0.005)")
    p.add_argument("--sched", default="fifo", choices=("fifo", "other"),
                   help="real time: SCHED_FIFO for bench and node where permitted (default), or normal scheduling")
    p.add_argument("--node", default="inprocess", choices=("inprocess", "external"),
                   help="inprocess (default) or external (a 'hil node' process on --bus)")
    p.add_argument("--sim", default=None, help="HOST:PORT of an external node's simulation channel")
    p.add_argument("--model", default=None, help="model file (TOML from 'hil identify') for MPC/FFFB/observers")
    p.add_argument("--log-format", default="blf", choices=("blf", "asc"), help="bus log format (default blf)")
    p.add_argument("--ki", type=float, default=None, help="integral gain, V/(µm s) (default 7000 = paper's 1000 "
                                                          "on bench signals)")
    p.add_argument("--du-weight", type=float, default=None, metavar="W",
                   help="MPC: weight on command changes, 1/V² (default 2e-5; the paper's is 0.01)")
    p.add_argument("--noise", type=float, default=None, help="sensor noise, µm RMS (node default 0.003)")
    p.add_argument("--setpoint", type=float, default=None, help="heater setpoint, °C, sent before the run")
    p.add_argument("--warmup", type=float, default=0.0, help="idle warm-up to fast-forward first, s (lock-step)")
    p.add_argument("--watchdog", type=int, default=None, metavar="PERIODS",
                   help="node watchdog in periods (default 25 lock-step, 250 real time)")
    p.add_argument("--limit", action="append", default=None, metavar="EXPR",
                   help="a limit on any metric, checked into the verdict (repeatable): " + LIMIT_HELP
                        + "; for example 'tracking.segments.100Hz.rmse_um < 0.2 µm'. A failed limit: exit 3")
    p.add_argument("--junit", default=None, metavar="FILE",
                   help="write the verdict as JUnit XML (one test case per check) for CI servers")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=main)


def main(args) -> int:
    faults = args.fault   # None: the default schedule (RunConfig.faults)
    cfg = RunConfig(controller=args.controller, observer=args.observer, temperature_c=args.temperature,
                    reference=args.reference, drive=args.drive, faults=faults, seed=args.seed,
                    duration_s=args.duration, bus=args.bus, clock="realtime" if args.realtime else "lockstep",
                    out=args.out, node=args.node, sim=args.sim, model=args.model, log_format=args.log_format,
                    ki=args.ki, du_weight=args.du_weight, limits=args.limit, progress=not args.quiet,
                    noise_um=args.noise,
                    watchdog_periods=args.watchdog, setpoint_c=args.setpoint, warmup_s=args.warmup,
                    bus_faults=args.bus_fault, on_missing=args.on_missing, node_timeout_s=args.node_timeout,
                    lockstep_timeout_s=args.lockstep_timeout, max_miss_rate=args.max_miss_rate, sched=args.sched,
                    max_duration_s=args.max_duration)
    from hil.errors import RecordsError
    from hil.run import run  # the controllers, node and rerun: not needed for --help
    try:
        m = run(cfg)
    except RecordsError as e:       # metrics.json itself could not be written
        if e.metrics:
            print(summary(e.metrics, args.out))
        print(f"hil run: error: {e}", file=sys.stderr)
        return 1
    print(summary(m, args.out))
    if args.junit:
        from hil.scoring.junit import run_junit
        try:
            run_junit(args.junit, m)
        except OSError as e:
            print(f"hil run: error: --junit {args.junit}: {e.strerror or e}", file=sys.stderr)
            return 1
    if m["status"] == "failed":
        print(f"hil run: error: {m['error']} (records so far are in {args.out})", file=sys.stderr)
        return 1
    if m["status"] == "interrupted":
        print(f"hil run: interrupted; records up to the stop are in {args.out}", file=sys.stderr)
        return 130
    if not (m.get("verdict") or {}).get("passed", True):
        print(f"hil run: verdict FAIL: {', '.join(m['verdict']['failed'])} (see {args.out}/metrics.json)",
              file=sys.stderr)
        return 3
    return 0


def _f(v, fmt="{:.3f}"):
    return "-" if v is None else fmt.format(v)


def _value(c: dict) -> str:
    v = c.get("value")
    if isinstance(v, list):
        return "[" + ", ".join(_f(x, "{:.4g}") for x in v) + "]"
    return _f(v, "{:.4g}")


def summary(m: dict, out: str) -> str:
    """The run in a few lines; every value may be missing (a run that failed early), and
    then prints as '-' (never a crash in the summary of a failed run)."""
    r = m.get("run") or {}
    lines = [f"run {str(r.get('run_id', ''))[:8]}  {r.get('controller')}/{r.get('observer') or '-'}  "
             f"{_f(r.get('temperature_c'), '{:g}')} °C  {r.get('clock')} on {r.get('bus')}  {m.get('status')}"]
    ti = m.get("timing") or {}
    if not ti.get("steps"):   # stopped before the first sample (bus, node): the error says why
        lines.append(f"  no samples run; records: {out}/metrics.json")
        return "\n".join(lines)
    tr = m.get("tracking") or {}
    if tr.get("segments"):
        lines.append(f"  {'segment':<10} {'RMSE µm':>9} {'MAXE µm':>9} {'RMSE %':>7}")
        for s in tr["segments"]:
            lines.append(f"  {s['name']:<10} {_f(s['rmse_um']):>9} {_f(s['maxe_um']):>9} "
                         f"{_f(s.get('rmse_pct'), '{:.2f}'):>7}")
        lines.append(f"  {'overall':<10} {_f(tr.get('rmse_um')):>9} {_f(tr.get('maxe_um')):>9} "
                     f"{_f(tr.get('rmse_pct'), '{:.2f}'):>7}")
    if m.get("faults"):
        lines.append(f"  {'fault':<8} {'t_fault':>8} {'detected':>9} {'delay ms':>9} {'backup':>7} {'conv ms':>8}")
        for f in m["faults"]:
            d = f.get("detection_delay_s")
            c = f.get("convergence_s")
            lines.append(f"  layer {f['layer']:<2} {_f(f.get('t_fault_s'), '{:.4f}'):>8} "
                         f"{_f(f.get('t_detected_s'), '{:.4f}'):>9} {_f(None if d is None else 1e3 * d, '{:.1f}'):>9} "
                         f"{_f(f.get('backup_layer'), '{}'):>7} {_f(None if c is None else 1e3 * c, '{:.1f}'):>8}")
    dr = m.get("drift")
    if dr and dr.get("um_per_s") is not None:
        lines.append(f"  drift: {dr['um_per_s']:.4f} µm/s, internal thermocouple "
                     f"{_f(dr.get('internal_tc_rate_c_per_min'), '{:.2f}')} °C/min")
    d = m.get("diagnosis") or {}
    sat = m.get("saturation") or {}
    if d.get("missed") is not None:   # open loop and --observer none run no diagnosis
        lines.append(f"  diagnosis: false alarms {d.get('false_alarms')}, missed {d.get('missed')}; saturation "
                     f"{_f(100 * sat['fraction'] if sat.get('fraction') is not None else None, '{:.1f}')}% of samples")
    elif sat.get("fraction") is not None and r.get("controller") != "open-loop":
        lines.append(f"  saturation {100 * sat['fraction']:.1f}% of samples")
    bus = m.get("bus") or {}
    lines.append(f"  bus: {_f(bus.get('frames'), '{}')} frames, load "
                 f"{_f(100 * bus['load'] if bus.get('load') is not None else None, '{:.1f}')}% at 1/5 Mbit/s")
    rt = ti.get("realtime_factor")
    lines.append(f"  timing: {ti['steps']} samples ({ti['steps'] / 2500:.2f} s of run time) in "
                 f"{_f(ti.get('loop_s'), '{:.2f}')} s of loop"
                 + (f", {rt:.1f}x faster than real time" if rt and r.get("clock") == "lockstep" else "")
                 + f"; {_f(ti.get('wall_s'), '{:.2f}')} s with set-up and records")
    link = m.get("link") or {}
    names = {"lost": "readings lost", "duplicates": "duplicate readings", "stale": "stale readings",
             "skipped": "readings skipped", "not_applied": "commands not held", "blind": "fallback commands",
             "bad_crc": "CRC errors", "send_errors": "send errors", "error_frames": "error frames",
             "foreign": "unknown frames"}
    trouble = {names[k]: link.get(k) for k in names if link.get(k)}
    if trouble:
        lines.append("  link: " + ", ".join(f"{k} {v}" for k, v in trouble.items()))
    for bf in m.get("bus_faults") or []:
        lines.append(f"  bus fault {bf['spec']}: {bf['count']} injected")
    lat = ti.get("latency_us") or {}
    flat = ti.get("latency_from_frame_us") or {}
    if r.get("clock") == "realtime":
        node = m.get("node") or {}
        # the real-time clock's figures of merit: what the node saw late, and how long the
        # bench took from a sensor frame to its command (400 µs is the whole period)
        lines.append(f"  real time: {ti.get('deadline_misses')} of {ti['steps']} samples missed "
                     f"({100 * (ti.get('miss_rate') or 0):.2f}%), node: {node.get('late_commands')} late commands, "
                     f"{node.get('clock_slips')} clock slips; latency p50 {_f(lat.get('p50'), '{:.0f}')} µs, "
                     f"p99 {_f(lat.get('p99'), '{:.0f}')} µs, max {_f(lat.get('max'), '{:.0f}')} µs"
                     + (f" (from the reading's bus time: p99 {_f(flat.get('p99'), '{:.0f}')} µs, "
                        f"max {_f(flat.get('max'), '{:.0f}')} µs)" if flat else ""))
    v = m.get("verdict") or {}
    if v:
        bad = [c for c in v.get("checks", []) if not c["passed"]]
        if v.get("passed"):
            lines.append(f"  verdict: PASS ({len(v.get('checks', []))} check(s))")
        else:
            why = [f"{c['name']}: {_value(c)} not {c['op']} {c['limit']:g}{(' ' + c['unit']) if c.get('unit') else ''}"
                   + (f" ({c['error']})" if c.get("error") else "") for c in bad]
            if m.get("status") != "completed":
                why.insert(0, f"the run did not complete ({m.get('status')})")
            lines.append("  verdict: FAIL: " + "; ".join(why))
    lost = (m.get("records") or {}).get("bus_log_frames_lost")
    if lost:
        lines.append(f"  records: the bus log lost {lost} frames: the records writer fell a whole ring behind "
                     "(it runs on the CPU time the bench and the node leave; a machine with none to spare)")
    log = (m.get("records") or {}).get("bus_log", "bus.blf")
    lines.append(f"  records: {out}/metrics.json  {out}/run.rrd  {out}/{log}   view: hil view {out}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main(None))
