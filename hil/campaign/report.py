"""Campaign report: DIR/report.md, the same tables in DIR/tables.json, and PNG plots.

Tables built from the cases' metrics, analogues of the paper's:

* Table II (fault estimation, SMO vs FDeSMO): per temperature and observer, the
  detection delay of each breakdown (ms), missed faults, false alarms.
* Table III (tracking without breakdown): per temperature and controller, RMSE and
  MAXE (µm) in the 1 Hz and 100 Hz segments (fault case ``none``).
* Table IV (convergence after reallocation): per temperature and controller, the
  convergence time (ms) after the backup switched on, for the 1 Hz and the 100 Hz fault.
* Monte Carlo: per observer, detection rate, false alarms, and the detection-delay
  distribution (p50, p90, max).

Plots (matplotlib, headless Agg backend): tracking RMSE per controller and temperature;
f-hat around each breakdown for SMO vs FDeSMO; the detection-delay distribution.
"""
from __future__ import annotations

import json
import os
from itertools import product
from pathlib import Path

import numpy as np

from hil.jsonio import json_safe
from hil.text import fmt


def _f(v, spec="{:.3f}"):
    return fmt(v, spec, missing="—")


def _seg(m, name, key):
    for s in (m.get("tracking") or {}).get("segments", []):
        if s["name"] == name:
            return s.get(key)
    return None


FAULT_WINDOW_S = 0.25   # the fault-estimate plot: 20 ms before to this long after each breakdown


def _md(headers, rows) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def tables(cases: list[dict]) -> dict:
    runs = [c for c in cases if c["status"] == "completed" and c["kind"] == "run" and c.get("metrics")]
    t3, t4, t2 = [], [], []
    temps = sorted({c["params"]["temperature_c"] for c in runs})
    ctrls = [x for x in ("pid", "mpc", "fffb") if any(c["params"]["controller"] == x for c in runs)]
    steps = list(dict.fromkeys(c["step"] for c in runs))
    for step, t, ctrl in product(steps, temps, ctrls):
        mine = [c for c in runs if c["step"] == step]
        if mine:
            base = [c for c in mine if c["params"]["temperature_c"] == t and c["params"]["controller"] == ctrl
                    and c["params"].get("fault_case") == "none" and c["params"]["observer"] == "fdesmo"]
            if base:
                m = base[0]["metrics"]
                t3.append({"step": step, "temperature_c": t, "controller": ctrl,
                           "rmse_1hz_um": _seg(m, "1Hz", "rmse_um"), "maxe_1hz_um": _seg(m, "1Hz", "maxe_um"),
                           "rmse_100hz_um": _seg(m, "100Hz", "rmse_um"), "maxe_100hz_um": _seg(m, "100Hz", "maxe_um")})
            fl = [c for c in mine if c["params"]["temperature_c"] == t and c["params"]["controller"] == ctrl
                  and c["params"].get("fault_case") != "none" and c["params"]["observer"] == "fdesmo"]
            if fl:
                f = fl[0]["metrics"]["faults"]
                conv = [x.get("convergence_s") for x in f] + [None, None]
                t4.append({"step": step, "temperature_c": t, "controller": ctrl, "fault_case": fl[0]["params"]["fault_case"],
                           "convergence_1hz_s": conv[0], "convergence_100hz_s": conv[1]})
    for t in temps:
        for obs in ("smo", "fdesmo", "scheduled"):
            fl = [c for c in runs if c["params"]["temperature_c"] == t and c["params"]["observer"] == obs
                  and c["params"].get("fault_case") != "none"]
            if not fl:
                continue
            delays = [[x.get("detection_delay_s") for x in c["metrics"]["faults"]] for c in fl]
            d1 = [d[0] for d in delays if len(d) > 0 and d[0] is not None]
            d2 = [d[1] for d in delays if len(d) > 1 and d[1] is not None]
            t2.append({"temperature_c": t, "observer": obs, "cases": len(fl),
                       "delay_fault1_ms": 1e3 * float(np.median(d1)) if d1 else None,
                       "delay_fault2_ms": 1e3 * float(np.median(d2)) if d2 else None,
                       "missed": sum(c["metrics"]["diagnosis"]["missed"] for c in fl),
                       "false_alarms": sum(c["metrics"]["diagnosis"]["false_alarms"] for c in fl)})
    mc = []
    mcs = [c for c in cases if c["status"] == "completed" and c["kind"] == "montecarlo" and c.get("metrics")]
    for obs in ("fdesmo", "smo", "scheduled"):
        sel = [c for c in mcs if c["params"]["observer"] == obs]
        if not sel:
            continue
        faults = [f for c in sel for f in c["metrics"]["faults"]]
        raw = np.array([f["detection_delay_s"] for f in faults if f.get("detection_delay_s") is not None])
        # delays from observability (metrics.py: the command at >= 25 V), else from the breakdown
        delays = np.array([f["observable_delay_s"] if f.get("observable_delay_s") is not None
                           else f["detection_delay_s"] for f in faults if f.get("detection_delay_s") is not None])
        mc.append({"observer": obs, "cases": len(sel), "faults": len(faults),
                   "detected": int(len(delays)), "detection_rate": len(delays) / max(len(faults), 1),
                   "false_alarms": sum(c["metrics"]["diagnosis"]["false_alarms"] for c in sel),
                   "delay_p50_ms": 1e3 * float(np.percentile(delays, 50)) if len(delays) else None,
                   "delay_p90_ms": 1e3 * float(np.percentile(delays, 90)) if len(delays) else None,
                   "delay_max_ms": 1e3 * float(delays.max()) if len(delays) else None,
                   "delay_from_breakdown_p50_ms": 1e3 * float(np.percentile(raw, 50)) if len(raw) else None,
                   "delay_from_breakdown_p90_ms": 1e3 * float(np.percentile(raw, 90)) if len(raw) else None,
                   "delays_ms": (1e3 * delays).round(2).tolist()})
    expansion = [{"case": c["id"], "temperature_c": c["params"]["temperature_c"],
                  "setpoint_c": c["params"].get("setpoint_c"), **(c["metrics"].get("drift") or {})}
                 for c in cases if c["status"] == "completed" and c["kind"] == "characterize"
                 and c["params"].get("setpoint_c") is not None and c.get("metrics")]
    ident = [c for c in cases if c["status"] == "completed" and c["kind"] == "identify"]
    soaks = [c["metrics"] for c in cases if c["status"] == "completed" and c["kind"] == "soak"]
    return {"table2_fault_estimation": t2, "table3_tracking": t3, "table4_convergence": t4, "montecarlo": mc,
            "identification": [{k: v for k, v in c["metrics"].items()} for c in ident],
            "soak": [{k: v for k, v in s.items() if k != "trace"} for s in soaks], "expansion": expansion}


def _case_row(out: Path, c: dict) -> tuple:
    v = (c.get("metrics") or {}).get("verdict") if c.get("status") == "completed" else None
    rel = f"cases/{c['id']}"
    removed = ((c.get("metrics") or {}).get("records") or {}).get("removed")
    rrd = (f"[run.rrd]({rel}/run.rrd)" if (out / rel / "run.rrd").is_file()
           else f"not kept ({removed['why']})" if removed else "-")
    return (c["id"], c["status"], "-" if not v else ("PASS" if v.get("passed") else "FAIL"), f"[{rel}]({rel})", rrd)


def _verdicts(cases: list[dict]) -> list[dict]:
    """Per completed run case: its verdict (passed, and the failed checks with value and limit)."""
    out = []
    for c in cases:
        v = (c.get("metrics") or {}).get("verdict")
        if c["status"] != "completed" or not v:
            continue
        failed = []
        for ch in v.get("checks", []):
            if not ch["passed"]:
                val = ch.get("value")
                val = "null" if val is None else (f"{val:.4g}" if isinstance(val, (int, float)) else str(val))
                failed.append(f"{ch['name']}: {val} not {ch['op']} {ch['limit']:g}")
        out.append({"case": c["id"], "passed": bool(v.get("passed")), "checks": len(v.get("checks", [])),
                    "failed": failed})
    return out


def write_report(out: Path, camp, done: dict, submit=None) -> dict:
    """report.md, tables.json and the plots. ``submit(fn, *args) -> future``: where the
    recordings the fault-estimate plot needs are read (the campaign's workers), while this
    process draws; None: here."""
    cases = [done[c.id] for c in camp.cases if c.id in done]
    tab = tables(cases)
    tab["cases"] = len(camp.cases)
    tab["failed_cases"] = [c.id for c in camp.cases if done.get(c.id, {}).get("status") != "completed"]
    tab["verdicts"] = _verdicts(cases)
    tab["verdict_failed"] = [r["case"] for r in tab["verdicts"] if not r["passed"]]
    (out / "tables.json").write_text(json.dumps(json_safe(tab), indent=1, allow_nan=False))
    plots = _plots(out, cases, tab, submit)
    failed = [c for c in cases if c["status"] != "completed"]
    lines = [f"# Campaign report: {camp.name}", "", camp.description, "",
             f"{len(cases)} of {len(camp.cases)} cases finished, {len(failed)} failed. Machine-readable: "
             "`tables.json`, every case: `results.jsonl`, `cases/<id>/`.", ""]
    lines += _paper_tables(tab)
    for ident in tab["identification"]:
        lines += ["## Identified model", "",
                  f"k/m = {ident['k_m']:.4g} 1/s², b/m = {ident['b_m']:.4g} 1/s "
                  f"({ident['natural_frequency_hz']:.0f} Hz, damping {ident['damping']:.3f}), "
                  f"d33 = {ident['d33_um_per_v']:.5f} µm/V, stroke {ident['stroke_um']:.3f} µm; psi: "
                  + ", ".join(f"{float(t):g} °C → {v:.4f}" for t, v in ident["psi"].items()), "",
                  f"PI thresholds ({ident.get('thresholds', 'eq3')}): "
                  + ", ".join(f"{r:.2f}" for r in ident["pi_thresholds"]) + " V; weights: "
                  + ", ".join(f"{w:.3f}" for w in ident["pi_weights"]), "",
                  _md(["log", "T (°C)", "RMSE (µm)", "MAXE (µm)", "RMSE (% stroke)"],
                      [(Path(f["log"]).parent.name, f"{f['temperature_c']:.1f}", _f(f["rmse_um"], "{:.4f}"),
                        _f(f["maxe_um"], "{:.4f}"), _f(f["rmse_pct_stroke"], "{:.2f}")) for f in ident["fits"]]),
                  ""]
        if ident.get("plot") and Path(ident["plot"]).exists():
            lines += [f"![The identified model against the sweeps]({os.path.relpath(ident['plot'], out)})", ""]
    if tab["expansion"]:
        lines += ["## Thermal expansion while heating (Sec. II-C, Fig. 3f)", "",
                  _md(["case", "setpoint (°C)", "drift (µm/s)", "internal TC (°C/min)"],
                      [(r["case"], r["setpoint_c"], _f(r.get("um_per_s"), "{:.4f}"),
                        _f(r.get("internal_tc_rate_c_per_min"), "{:.2f}")) for r in tab["expansion"]]),
                  "", "The paper measures about 0.04 µm/s while heating at 1 °C/min.", ""]
    if tab["verdicts"]:
        v = tab["verdicts"]
        bad = [r for r in v if not r["passed"]]
        lines += ["## Verdicts", "", f"{len(v) - len(bad)} of {len(v)} run cases passed their verdict "
                  "(the built-in checks and the limits: `limits` in the file, `--limit`).", ""]
        if bad:
            lines += [_md(["case", "failed checks", "folder"],
                          [(r["case"], "; ".join(r["failed"]), f"[cases/{r['case']}](cases/{r['case']})")
                           for r in bad]), ""]
    if tab["soak"]:
        lines += ["## Soaks", "", _md(["to (°C)", "from (°C)", "settled", "soak time (min)"],
                                      [(s["temperature_c"], s["start_c"], s["settled"], f"{s['soak_s'] / 60:.1f}")
                                       for s in tab["soak"]]), ""]
    for title, name in plots:
        lines += [f"## {title}", "", f"![{title}]({name})", ""]
    if failed:
        lines += ["## Failed cases", "", _md(["case", "error"], [(c["id"], c["error"]) for c in failed]), ""]
    lines += ["## Cases", "", "Every case's folder and recording (`hil view` opens a recording; "
              "`hil compare` two folders).", "", _md(["case", "status", "verdict", "folder", "recording"],
                                                      [_case_row(out, c) for c in cases]), ""]
    (out / "report.md").write_text("\n".join(lines))
    return tab


def _paper_tables(tab: dict) -> list[str]:
    """The analogues of the paper's Tables II-IV and the Monte Carlo table, those the campaign has."""
    lines = []
    if tab["table3_tracking"]:
        lines += ["## Tracking without breakdown (analogue of Table III)", "",
                  _md(["step", "T (°C)", "controller", "RMSE 1 Hz (µm)", "MAXE 1 Hz (µm)", "RMSE 100 Hz (µm)",
                       "MAXE 100 Hz (µm)"],
                      [(r["step"], r["temperature_c"], r["controller"], _f(r["rmse_1hz_um"]), _f(r["maxe_1hz_um"]),
                        _f(r["rmse_100hz_um"]), _f(r["maxe_100hz_um"])) for r in tab["table3_tracking"]]), ""]
    if tab["table4_convergence"]:
        lines += ["## Convergence after reallocation (analogue of Table IV)", "",
                  _md(["step", "T (°C)", "controller", "1 Hz fault (ms)", "100 Hz fault (ms)"],
                      [(r["step"], r["temperature_c"], r["controller"], _f(_ms(r["convergence_1hz_s"]), "{:.1f}"),
                        _f(_ms(r["convergence_100hz_s"]), "{:.1f}")) for r in tab["table4_convergence"]]),
                  "", "— : no backup switched on for that fault (missed), so no convergence time.", ""]
    if tab["table2_fault_estimation"]:
        lines += ["## Fault detection, SMO vs FDeSMO (analogue of Table II)", "",
                  _md(["T (°C)", "observer", "cases", "delay fault 1 (ms)", "delay fault 2 (ms)", "missed",
                       "false alarms"],
                      [(r["temperature_c"], r["observer"], r["cases"], _f(r["delay_fault1_ms"], "{:.1f}"),
                        _f(r["delay_fault2_ms"], "{:.1f}"), r["missed"], r["false_alarms"])
                       for r in tab["table2_fault_estimation"]]), ""]
    if tab["montecarlo"]:
        lines += ["## Monte Carlo breakdowns", "",
                  _md(["observer", "faults", "detected", "rate", "false alarms", "delay p50 (ms)", "p90 (ms)",
                       "max (ms)", "from the breakdown: p50 (ms)", "p90 (ms)"],
                      [(r["observer"], r["faults"], r["detected"], f"{100 * r['detection_rate']:.1f} %",
                        r["false_alarms"], _f(r["delay_p50_ms"], "{:.1f}"), _f(r["delay_p90_ms"], "{:.1f}"),
                        _f(r["delay_max_ms"], "{:.1f}"), _f(r.get("delay_from_breakdown_p50_ms"), "{:.1f}"),
                        _f(r.get("delay_from_breakdown_p90_ms"), "{:.1f}")) for r in tab["montecarlo"]]),
                  "", "Delays are counted from when the breakdown is observable: the first sample at or after it "
                      "with the command at 25 V or more (below that a lost layer moves the output by less than "
                      "0.28 µm and the fault signal of eq. 5 is a quarter of its mid-stroke value); the last two "
                      "columns count from the breakdown itself.", ""]
    return lines


def _ms(v):
    return None if v is None else 1e3 * v


def load_plotting():
    """matplotlib's pyplot on the headless Agg backend, or None when matplotlib is missing."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def preload_plotting() -> None:
    """Import matplotlib on a thread of its own (0.4 s), for a campaign whose last cases
    leave a core idle: the report then finds it loaded. The report's own import waits for
    this one if it is still going (Python's import lock)."""
    import threading
    threading.Thread(target=load_plotting, name="hil-report-preload", daemon=True).start()


def fault_windows(rrd: str, t_faults: list[float]) -> list | None:
    """f̂a from 20 ms before to FAULT_WINDOW_S after each breakdown time: a list of
    (ms after the breakdown, f̂a) per time, or None if the recording cannot be read.
    Module level, so that a campaign's workers can run it."""
    from hil.records.readback import rrd_series
    try:
        tt, fh = rrd_series(rrd, {"/diagnosis/fault/f_hat"})["/diagnosis/fault/f_hat"]
    except Exception:
        return None
    out = []
    for tf in t_faults:
        m = (tt >= tf - 0.02) & (tt <= tf + FAULT_WINDOW_S)
        out.append((1e3 * (tt[m] - tf), fh[m]))
    return out


def _fault_plot_cases(cases: list[dict]):
    """(controller, temperatures, {(temperature, observer): case}) of the fault-estimate
    plot, or None when there is nothing to compare (no SMO case with faults)."""
    pairs = [c for c in cases if c["status"] == "completed" and c["kind"] == "run"
             and c["params"].get("fault_case") != "none" and c.get("metrics") and c["metrics"]["faults"]]
    if not (pairs and any(c["params"]["observer"] == "smo" for c in pairs)):
        return None
    ctrl = "mpc" if any(c["params"]["controller"] == "mpc" for c in pairs) else pairs[0]["params"]["controller"]
    temps = sorted({c["params"]["temperature_c"] for c in pairs})
    chosen = {}
    for t in temps:
        for obs in ("smo", "fdesmo", "scheduled"):
            sel = [c for c in pairs if c["params"]["temperature_c"] == t and c["params"]["observer"] == obs
                   and c["params"]["controller"] == ctrl]
            if sel:
                chosen[(t, obs)] = sel[0]
    return ctrl, temps, chosen


def _margins(fig, *, left: float, bottom: float, top: float, right: float = 0.2, hspace: float = 0.2,
             wspace: float = 0.2) -> None:
    """Fixed margins in inches (the plots' labels are known): ``tight_layout`` measured
    every label's text first and took 0.25 s of the report's 0.6 s of drawing."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h, hspace=hspace,
                        wspace=wspace)


def _fault_estimate_plot(plt, out: Path, fault_plot, windows) -> tuple[str, str]:
    """fault_estimate.png: f̂a around each breakdown per temperature and observer, read
    from the recordings (the workers' futures where they read them)."""
    ctrl, temps, chosen = fault_plot
    fig, axes = plt.subplots(len(temps), 2, figsize=(10, 2.2 * len(temps)), squeeze=False, sharey=True)
    for i, t in enumerate(temps):
        for obs, style in (("smo", "tab:orange"), ("fdesmo", "tab:green"), ("scheduled", "tab:blue")):
            if (t, obs) not in chosen:
                continue
            c, (fut, args) = chosen[(t, obs)], windows[(t, obs)]
            try:
                w = fut.result() if fut is not None else fault_windows(*args)
            except Exception:                  # the worker failed: read here
                w = fault_windows(*args)
            if w is None:
                continue
            for j, (f, (ms, fh)) in enumerate(zip(c["metrics"]["faults"][:2], w)):
                axes[i, j].plot(ms, fh, color=style, label=obs)
                axes[i, j].set_title(f"{t:g} °C, fault {j + 1} (layer {f['layer']})", fontsize=9)
        for j in range(2):
            axes[i, j].axhline(-0.5, color="grey", lw=0.7, ls="--")
            axes[i, j].axhline(-0.6, color="grey", lw=0.7, ls=":")
            axes[i, j].axvline(0, color="red", lw=0.7)
    axes[0, 0].legend(fontsize=8)
    for i in range(len(temps)):
        axes[i, 0].set_ylabel("f̂a")
    axes[-1, 0].set_xlabel("ms after the breakdown")
    axes[-1, 1].set_xlabel("ms after the breakdown")
    fig.suptitle(f"fault estimate around each breakdown ({ctrl}); dashed r1, dotted r2", fontsize=10)
    _margins(fig, left=0.7, bottom=0.55, top=0.65, hspace=0.5, wspace=0.06)
    fig.savefig(out / "fault_estimate.png", dpi=110)
    plt.close(fig)
    return ("Fault estimate around each breakdown, SMO vs FDeSMO (and the scheduled observer)",
            "fault_estimate.png")


def _plots(out: Path, cases: list[dict], tab: dict, submit=None) -> list[tuple[str, str]]:
    # the recordings of the fault-estimate plot are read first, on the workers if there
    # are any, so that they read while matplotlib loads and the first plot is drawn here
    fault_plot = _fault_plot_cases(cases)
    windows = {}      # (temperature, observer) -> (the workers' future or None, fault_windows' arguments)
    if fault_plot is not None:
        for key, c in fault_plot[2].items():
            args = (str(Path(c["dir"]) / "run.rrd"), [f["t_fault_s"] for f in c["metrics"]["faults"][:2]])
            try:
                fut = submit(fault_windows, *args) if submit is not None else None
            except Exception:    # the pool is broken or gone: read here
                fut = None
            windows[key] = (fut, args)
    plt = load_plotting()
    if plt is None:
        return []
    made = []
    t3 = tab["table3_tracking"]
    # the 1 Hz / 100 Hz segments exist only for the paper's reference (None otherwise):
    # plot the first closed-loop step that has them, and no empty figure
    with_segments = [r for r in t3 if r.get("rmse_1hz_um") is not None or r.get("rmse_100hz_um") is not None]
    if with_segments:
        t3 = [r for r in with_segments if r["step"] == with_segments[0]["step"]]
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        temps = sorted({r["temperature_c"] for r in t3})
        ctrls = sorted({r["controller"] for r in t3})
        for ax, key, title in ((axes[0], "rmse_1hz_um", "1 Hz"), (axes[1], "rmse_100hz_um", "100 Hz")):
            w = 0.8 / len(ctrls)
            for i, c in enumerate(ctrls):
                vals = [next((r[key] for r in t3 if r["controller"] == c and r["temperature_c"] == t), None)
                        for t in temps]
                vals = [np.nan if v is None else v for v in vals]
                ax.bar(np.arange(len(temps)) + i * w, vals, w, label=c)
            ax.set_xticks(np.arange(len(temps)) + 0.4 - w / 2, [f"{t:g} °C" for t in temps])
            ax.set_title(f"tracking RMSE, {title}")
            ax.set_ylabel("µm")
        axes[0].legend()
        _margins(fig, left=0.7, bottom=0.45, top=0.4, wspace=0.25)
        fig.savefig(out / "tracking_rmse.png", dpi=110)
        plt.close(fig)
        made.append(("Tracking error per controller and temperature", "tracking_rmse.png"))
    if fault_plot is not None:
        made.append(_fault_estimate_plot(plt, out, fault_plot, windows))
    if tab["montecarlo"]:
        fig, ax = plt.subplots(figsize=(6, 3.4))
        for r in tab["montecarlo"]:
            if r["delays_ms"]:
                ax.hist(r["delays_ms"], bins=20, alpha=0.6,
                        label=f"{r['observer']} ({r['detected']}/{r['faults']} detected)")
        ax.set_xlabel("detection delay (ms)")
        ax.set_ylabel("faults")
        ax.legend()
        _margins(fig, left=0.7, bottom=0.55, top=0.15)
        fig.savefig(out / "detection_delay.png", dpi=110)
        plt.close(fig)
        made.append(("Detection delay distribution (Monte Carlo)", "detection_delay.png"))
    return made
