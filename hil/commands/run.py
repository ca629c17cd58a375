"""``hil run``: one run (closed loop or open-loop drive) with its records."""
from __future__ import annotations

import os
import sys

from hil.records.web import WEB_PORT
from hil.run.settings import RunConfig, settings
from hil.text import fmt


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="one bench run; writes metrics.json, run.rrd and the bus log to --out",
                       description="Run the loop against the virtual node (in process by default) or a node on a "
                                   "real bus, and record it.")
    for name, kind, default, st in settings():      # every option is a RunConfig field's (hil.run.settings)
        if st.flag is None:
            continue
        kw = {"dest": name, "help": st.help or None}
        if st.const is not None:
            kw.update(action="store_const", const=st.const, default=default)
        elif st.repeat:
            kw.update(action="append", default=None, metavar=st.metavar)
        else:
            kw.update(default=os.environ.get(st.env, default) if st.env else default, choices=st.choices,
                      type=int if st.integer else float if "float" in kind else str)
            if not st.choices:
                kw["metavar"] = st.metavar or st.flag.lstrip("-").upper().replace("-", "_")
        p.add_argument(st.flag, **kw)
    p.add_argument("--junit", default=None, metavar="FILE",
                   help="write the verdict as JUnit XML (one test case per check) for CI servers")
    add_live_options(p, "run")
    p.set_defaults(func=main)


DEFAULT_VIEWER = "rerun+http://127.0.0.1:9876/proxy"     # rerun's own viewer's default address


def add_live_options(p, what: str) -> None:
    """--connect/--url/--serve and --serve-*, as ``hil run`` and ``hil campaign run`` take them."""
    live = p.add_argument_group(f"live viewing (the {what} streamed to a viewer while it runs, as rerun's scripts do)")
    live.add_argument("--connect", nargs="?", const=DEFAULT_VIEWER, default=None, metavar="URL",
                      help=f"stream to a running rerun viewer (default {DEFAULT_VIEWER}, a viewer on this machine)")
    live.add_argument("--url", default=None, help="the viewer's URL for --connect (as rerun's scripts take it)")
    live.add_argument("--serve", action="store_true",
                      help="host the stream on this machine with rerun's web viewer beside it; prints the page's URL "
                           "and the line for a native viewer")
    live.add_argument("--serve-port", type=int, default=WEB_PORT, metavar="PORT",
                      help=f"--serve: the web page's port (default {WEB_PORT}); the stream's gRPC port is the next")
    live.add_argument("--serve-bind", default="127.0.0.1", metavar="ADDR",
                      help="--serve: the address to listen on (default 127.0.0.1; 0.0.0.0 serves anyone who can "
                           "reach this machine)")
    live.add_argument("--serve-memory", default="1GiB", metavar="SIZE",
                      help="--serve: how much the server keeps for a viewer that connects late (default 1GiB; "
                           "beyond it the oldest goes)")


def config(args) -> RunConfig:
    """The RunConfig of parsed ``hil run`` arguments: one field per option."""
    return RunConfig(**{name: getattr(args, name) for name, _k, _d, st in settings() if st.flag is not None})


def live_url(args) -> str | None:
    """The viewer's URL of --connect/--url (None: no live view)."""
    if args.url is not None and args.connect is None and not args.serve:
        args.connect = args.url
    if args.connect is not None and args.serve:
        from hil.errors import ConfigError
        raise ConfigError("--connect and --serve: pick one (--serve hosts the stream here, --connect sends it to a "
                          "viewer elsewhere)")
    return args.url or args.connect


def main(args) -> int:
    from dataclasses import replace
    cfg = replace(config(args), live=live_url(args))
    cfg.validate()
    served = None
    if args.serve:
        served = serve_live(args, idle=cfg.clock == "realtime")
        if served is None:
            return 2
        cfg = replace(cfg, live=served.local_stream_url)
    if cfg.live is not None and cfg.live_every() > 1:
        print(f"hil run: live view: of every {cfg.live_every()} samples of each series, the lowest and the highest "
              "(--live-decimate 1: every sample); run.rrd has every sample", file=sys.stderr)
    from hil.errors import RecordsError
    from hil.run import run  # the controllers, node and rerun: not needed for --help
    try:
        m = run(cfg)
    except RecordsError as e:       # metrics.json itself could not be written
        if e.metrics:
            print(summary(e.metrics, args.out))
        print(f"hil run: error: {e}", file=sys.stderr)
        return 1
    finally:
        if served is not None:
            served.stop()
            print(f"hil run: live view: the server stopped with the run; a viewer keeps what it got, and "
                  f"`hil view {args.out} --web` serves the whole run", file=sys.stderr)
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


def _f(v, spec="{:.3f}"):
    return fmt(v, spec)


def _value(c: dict) -> str:
    v = c.get("value")
    if isinstance(v, list):
        return "[" + ", ".join(_f(x, "{:.4g}") for x in v) + "]"
    return _f(v, "{:.4g}")


def summary(m: dict, out: str) -> str:
    """The run in a few lines; every value may be missing (a run that failed early), and
    then prints as '-' (never a crash in the summary of a failed run)."""
    r = m.get("run") or {}
    measured = r.get("measured_temperature_c")
    lines = [f"run {str(r.get('run_id', ''))[:8]}  {r.get('controller')}/{r.get('observer') or '-'}  "
             f"{_f(r.get('temperature_c'), '{:g}')} °C" + (f" (chamber {measured:.1f} °C)" if measured is not None
                                                           else "")
             + f"  {r.get('clock')} on {r.get('bus')}"
             + (f" (firmware {fw})" if (fw := (m.get("node") or {}).get("firmware")) else "")
             + f"  {m.get('status')}"]
    lines += [f"  warning: {w}" for w in m.get("warnings") or []]
    ti = m.get("timing") or {}
    if not ti.get("steps"):   # stopped before the first sample (bus, node): the error says why
        lines.append(f"  no samples run; records: {out}/metrics.json")
        return "\n".join(lines)
    lines += _tracking(m)
    dr = m.get("drift")
    if dr and dr.get("um_per_s") is not None:
        lines.append(f"  drift: {dr['um_per_s']:.4f} µm/s, internal thermocouple "
                     f"{_f(dr.get('internal_tc_rate_c_per_min'), '{:.2f}')} °C/min")
    d = m.get("diagnosis") or {}
    sat = m.get("saturation") or {}
    if d.get("truth"):                # no ground truth: what the bench decided, not whether it was right
        on = ", ".join(f"backup {b['backup_layer']} on at {b['t_s']:.4f} s" for b in d.get("backups_on") or [])
        lines.append(f"  diagnosis: {d['truth']}; the bench's own: {on or 'no backup switched on'}")
    elif d.get("missed") is not None:   # open loop and --observer none run no diagnosis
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
    lines += _link_and_timing(m, r, ti)
    lines += _verdict(m)
    lost = (m.get("records") or {}).get("bus_log_frames_lost")
    if lost:
        lines.append(f"  records: the bus log lost {lost} frames: the records writer fell a whole ring behind "
                     "(it runs on the CPU time the bench and the node leave; a machine with none to spare)")
    log = (m.get("records") or {}).get("bus_log", "bus.blf")
    lines.append(f"  records: {out}/metrics.json  {out}/run.rrd  {out}/{log}   view: hil view {out}")
    return "\n".join(lines)


def _tracking(m: dict) -> list[str]:
    """The tracking table per segment and the fault table."""
    lines = []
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
    return lines


def _link_and_timing(m: dict, r: dict, ti: dict) -> list[str]:
    """Link trouble, injected bus faults and, on the real-time clock, misses and latency."""
    lines = []
    link = m.get("link") or {}
    names = {"lost": "readings lost", "duplicates": "duplicate readings", "stale": "stale readings",
             "skipped": "readings skipped", "not_applied": "commands not held", "blind": "fallback commands",
             "bad_crc": "CRC errors", "send_errors": "send errors", "error_frames": "error frames",
             "foreign": "unknown frames"}
    trouble = {names[k]: link.get(k) for k in names if link.get(k)}
    if trouble:
        lines.append("  link: " + ", ".join(f"{k} {v}" for k, v in trouble.items()))
    for bf in m.get("bus_faults") or []:
        lines.append(f"  bus fault {bf['spec']}: {bf['count']} frame(s) in {bf.get('periods', bf['count'])} "
                     "period(s)")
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
    return lines


def _verdict(m: dict) -> list[str]:
    """The verdict, then every check it made, passed or not (a pass says what it checked)."""
    v = m.get("verdict") or {}
    if not v:
        return []
    checks = v.get("checks", [])

    def said(c):
        unit = f" {c['unit']}" if c.get("unit") else ""
        return f"{c['name']}: {_value(c)} {c['op']} {c['limit']:g}{unit}" + (f" ({c['error']})" if c.get("error")
                                                                              else "")
    if v.get("passed"):
        lines = [f"  verdict: PASS ({len(checks)} check(s))"]
    else:
        why = [f"{c['name']}: {_value(c)} not {c['op']} {c['limit']:g}{(' ' + c['unit']) if c.get('unit') else ''}"
               + (f" ({c['error']})" if c.get("error") else "") for c in checks if not c["passed"]]
        if m.get("status") != "completed":
            why.insert(0, f"the run did not complete ({m.get('status')})")
        lines = ["  verdict: FAIL: " + "; ".join(why)]
    return lines + [f"    {'pass' if c['passed'] else 'FAIL'}  {said(c)}" for c in checks]


def serve_live(args, idle: bool, who: str = "hil run"):
    """--serve: rerun's web server with an empty gRPC proxy the run streams into; the
    page and the native viewer's line printed before the run starts (None: refused)."""
    import tempfile
    from pathlib import Path

    from hil.records.web import ServeError, serve
    log = Path(tempfile.mkdtemp(prefix="hil-serve-")) / "rerun.log"
    try:
        served = serve([], live=True, bind=args.serve_bind, web_port=args.serve_port, memory_limit=args.serve_memory,
                       log=log, option="--serve-port", idle=idle)
    except ServeError as e:
        print(f"{who}: --serve: {e}", file=sys.stderr)
        return None
    print(f"{who}: live view: open in a browser:\n  {served.url}\n"
          f"  from another machine: {served.tunnel()}, then the same URL there\n"
          f"  a native viewer: rerun {served.stream_url}", file=sys.stderr, flush=True)
    return served
