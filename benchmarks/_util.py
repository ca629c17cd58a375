"""Timing helpers: best of several repeats, all figures measured in the same process run."""
from __future__ import annotations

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
