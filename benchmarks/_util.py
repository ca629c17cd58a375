"""Timing helpers: best of several repeats, all figures measured in the same process run."""
from __future__ import annotations

import json
import os
import time


def best_per_call(fn, calls: int, repeats: int = 5) -> float:
    """Seconds per call: the best of ``repeats`` batches of ``calls`` calls (noise on a
    shared machine only ever adds time)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best


def table(rows, headers) -> str:
    widths = [max(len(str(h)), *(len(str(r[i])) for r in rows)) for i, h in enumerate(headers)]
    line = "  ".join(str(h).ljust(w) for h, w in zip(headers, widths))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(out)


def quick(full, small):
    """``small`` when run_all.py asks for a quick pass (HIL_BENCH_QUICK=1: the test suite
    checks every benchmark still runs; its figures mean nothing), else ``full``."""
    return small if os.environ.get("HIL_BENCH_QUICK") == "1" else full


def figures(bench: str, rows: list[dict]) -> None:
    """Hand the benchmark's headline figures to run_all.py (the JSON file HIL_BENCH_JSON
    names; nothing when run on its own). Each row: figure, value, unit, and where there is
    one the target ("<= 1.8") and whether it is met."""
    path = os.environ.get("HIL_BENCH_JSON")
    if not path:
        return
    for r in rows:
        t = r.get("target")
        if t and r.get("value") is not None and "met" not in r:
            op, bound = t.split()
            r["met"] = bool(r["value"] <= float(bound)) if op == "<=" else bool(r["value"] >= float(bound))
    with open(path, "w", encoding="utf-8") as f:
        json.dump({"benchmark": bench, "quick": os.environ.get("HIL_BENCH_QUICK") == "1", "figures": rows}, f,
                  indent=1)
