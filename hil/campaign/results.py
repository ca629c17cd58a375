"""results.jsonl, a campaign's store of finished cases (``Results``), and the line each
finished case prints (``CaseLog``).

Running: every case writes its own folder ``DIR/cases/<case id>/``; each finished case
(completed or failed, with its error) is appended to ``DIR/results.jsonl`` as one line
written with a single ``write`` on an O_APPEND file and fsync'ed. A campaign stopped at
any point resumes with the same command: cases already in results.jsonl are skipped,
a torn last line (power loss mid-write) is ignored and its case runs again.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from hil.errors import ConfigError
from hil.jsonio import json_default


SHORT = 40   # characters: the longest string interned (ids, units, statuses; not error texts)


def compact(o):
    """A result as the client keeps it in memory: equal, with every dict key and every
    short string interned, so that the thousands of results of a campaign share their
    keys ("tracking", "rmse_um", "completed", ...) instead of each holding its own copies.
    The 3000-case Monte Carlo soak's results.jsonl (issue 26), loaded by ``Results``: 21.4
    kB a result before, 11.1 kB so (tracemalloc): a 100,000-case sweep's client about 1 GB
    instead of 2."""
    if isinstance(o, dict):
        return {sys.intern(k) if type(k) is str else k: compact(v) for k, v in o.items()}
    if isinstance(o, list):
        return [compact(v) for v in o]
    if type(o) is str and len(o) <= SHORT:
        return sys.intern(o)
    return o


class Results:
    """results.jsonl: one JSON line per finished case, appended atomically; ``done`` holds
    each case's result (``compact``) by case id."""

    def __init__(self, path: Path):
        self.path = path
        self.done: dict[str, dict] = {}
        if path.exists():
            raw = path.read_bytes()
            lines = raw.split(b"\n")
            good = 0
            for i, line in enumerate(lines):
                if not line.strip():
                    continue
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:
                    if i == len(lines) - 1 or all(not x.strip() for x in lines[i + 1:]):
                        break  # torn last line: drop it, its case runs again
                    raise ConfigError(f"{path}:{i + 1}: corrupt line in the middle of the results") from None
                self.done[r["id"]] = compact(r)
                good = sum(len(x) + 1 for x in lines[:i + 1])
            if good < len(raw):
                with path.open("r+b") as fh:   # cut the torn tail so the next append starts clean
                    fh.truncate(good)

    def append(self, res: dict) -> None:
        line = (json.dumps(res, default=json_default) + "\n").encode()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)
        self.done[res["id"]] = compact(res)


class CaseLog:
    """One line on stderr per finished case: its result, the cases done of all, the time."""

    def __init__(self, total: int, skipped: int, enabled: bool):
        self.total, self.done, self.enabled = total, skipped, enabled
        self.t0 = time.time()
        self.failed = 0

    def case(self, res: dict) -> None:
        self.done += 1
        self.failed += res["status"] != "completed"
        if not self.enabled:
            return
        m = res.get("metrics") or {}
        tr = m.get("tracking") or {}
        extra = f"RMSE {tr['rmse_um']:.3f} µm" if tr.get("rmse_um") is not None else ""
        diag = m.get("diagnosis") or {}
        if diag.get("missed") is not None and res["kind"] in ("run", "montecarlo"):
            extra += f", missed {diag['missed']}, false alarms {diag.get('false_alarms')}"
        if res["status"] != "completed":
            extra = f"FAILED: {res['error']}"
        el = time.time() - self.t0
        print(f"[{self.done}/{self.total}] {res['id']}  {res['wall_s']:.1f}s  {extra}  (elapsed {el:.0f}s)",
              file=sys.stderr, flush=True)
