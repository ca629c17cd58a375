"""Run every benchmark, one after another, and write one table of their headline figures.

    .venv/bin/python benchmarks/run_all.py [--out runs/benchmarks] [--only loop,startup] [--quick]

Each benchmark runs in a process of its own (as you would run it by hand), prints its own
full table into ``OUT/<name>.txt``, and hands its headline figures, each with its target
where the issues set one, to this script (``_util.figures``). The result is
``OUT/results.json`` and ``OUT/results.md``, the table the README's Performance section
shows. Every ratio in it is measured within one benchmark's run, against the floor it
names, so it holds on a noisy shared machine where absolute times move by ±30 %.

``--quick`` runs every benchmark on tiny sizes: the test suite does that to check that
each still runs and reports (its figures mean nothing), ``--jobs 2`` two at a time (for a
quick pass only: a measuring pass runs alone). A full pass takes about 16 minutes
on 2 cores; keep the machine otherwise idle for it.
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

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

# name -> script; in this order (the real-time and campaign ones want the machine to themselves)
BENCHMARKS = {
    "startup": "bench_startup.py",
    "loop": "bench_loop.py",
    "transport": "bench_transport.py",
    "node": "bench_node.py",
    "firmware": "bench_firmware.py",
    "controllers": "bench_controllers.py",
    "identify": "bench_identify.py",
    "campaign": "bench_campaign.py",
    "realtime": "bench_realtime.py",
    "live": "bench_live.py",        # a live viewer that stalls, against none (issue 27)
    "soak": ["bench_realtime.py", "--soak", "120"],     # issue 22: 2 min here (the benchmark's own default: 10)
    "soak_host": "soak_host.py",    # one process running case after case, as a campaign's host does
    "kill_campaign": "kill_campaign.py",
}


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v)
    a = abs(v)
    return f"{v:.0f}" if a >= 100 or v == int(v) else f"{v:.2f}" if a >= 1 else f"{v:.3f}"


def markdown(results: list[dict], date: str, quick: bool) -> str:
    lines = [f"Benchmarks of {date}{' (quick pass: sizes too small to mean anything)' if quick else ''}:", "",
             "| benchmark | figure | value | target | met |", "|---|---|---:|---|---|"]
    for r in results:
        if r["status"] != "ok":
            lines.append(f"| {r['benchmark']} | {r['status']}: see {r['log']} | | | |")
            continue
        for f in r["figures"]:
            met = "" if f.get("met") is None else ("yes" if f["met"] else "**no**")
            unit = f" {f['unit']}" if f.get("unit") else ""
            lines.append(f"| {r['benchmark']} | {f['figure']} | {_fmt(f.get('value'))}{unit} | {f.get('target') or ''}"
                         f" | {met} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "runs" / "benchmarks"), help="folder for the tables and logs")
    ap.add_argument("--only", default=None, help=f"comma-separated names (of {', '.join(BENCHMARKS)})")
    ap.add_argument("--quick", action="store_true", help="tiny sizes: check that every benchmark runs")
    ap.add_argument("--jobs", type=int, default=1, help="benchmarks run at a time (more than 1 with --quick only)")
    a = ap.parse_args(argv)
    if a.jobs < 1 or (a.jobs > 1 and not a.quick):
        print(f"run_all: --jobs {a.jobs}: expected 1, or more with --quick (a measuring pass runs one benchmark at "
              "a time, on an otherwise idle machine)", file=sys.stderr)
        return 2
    names = list(BENCHMARKS) if not a.only else [n.strip() for n in a.only.split(",")]
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        print(f"run_all: --only: unknown benchmark(s) {', '.join(unknown)}; expected some of {', '.join(BENCHMARKS)}",
              file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()

    def one(name: str) -> dict:
        log = out / f"{name}.txt"
        with tempfile.TemporaryDirectory() as d:
            fig = Path(d) / "figures.json"
            env = {**os.environ, "CI": "1", "HIL_BENCH_JSON": str(fig), "HIL_BENCH_QUICK": "1" if a.quick else "0"}
            t0 = time.perf_counter()
            with log.open("w", encoding="utf-8") as f:
                script, *args = [BENCHMARKS[name]] if isinstance(BENCHMARKS[name], str) else BENCHMARKS[name]
                rc = subprocess.run([sys.executable, str(HERE / script), *args], cwd=ROOT, env=env, stdout=f,
                                    stderr=subprocess.STDOUT).returncode
            wall = time.perf_counter() - t0
            got = json.loads(fig.read_text()) if fig.is_file() else None
        status = "ok" if rc == 0 and got else (f"exit code {rc}" if rc else "no figures")
        return {"benchmark": name, "status": status, "wall_s": wall, "log": str(log),
                "figures": (got or {}).get("figures", [])}

    if a.jobs == 1:
        results = []
        for i, name in enumerate(names, 1):
            print(f"[{i}/{len(names)}] {name} ...", end="", flush=True)
            results.append(one(name))
            print(f" {results[-1]['status']}, {results[-1]['wall_s']:.0f} s")
    else:
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(a.jobs) as pool:
            results = []
            for i, r in enumerate(pool.map(one, names), 1):   # in the table's order
                print(f"[{i}/{len(names)}] {r['benchmark']}: {r['status']}, {r['wall_s']:.0f} s", flush=True)
                results.append(r)
    date = time.strftime("%Y-%m-%d")
    (out / "results.json").write_text(json.dumps({"date": date, "quick": a.quick, "machine_cpus": os.cpu_count(),
                                                  "results": results}, indent=1))
    md = markdown(results, date, a.quick)
    (out / "results.md").write_text(md)
    print("\n" + md)
    print(f"{len(results)} benchmarks in {time.perf_counter() - t_all:.0f} s; tables: {out / 'results.md'}, "
          f"{out / 'results.json'}; each benchmark's own output: {out}/<name>.txt")
    return 0 if all(r["status"] == "ok" for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
