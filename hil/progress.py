"""One progress line on stderr for long work (a run's samples, a campaign's cases): a bar
redrawn in place on a terminal, a line every 5 s otherwise (logs, CI)."""
from __future__ import annotations

import sys
import time


class Progress:
    """``update(done)`` draws at most every ``every_s`` (5 s when stderr is not a
    terminal), starting after 1 s; ``done()`` clears the bar. ``label`` comes first,
    ``unit`` after the rate (steps/s, cases/s)."""

    def __init__(self, total: int, label: str, enabled: bool, *, unit: str = "steps", every_s: float = 0.5):
        self.total, self.label, self.enabled, self.unit = total, label, enabled, unit
        self.t0 = time.perf_counter()
        self.next = self.t0 + 1.0
        self.every = every_s
        self.tty = sys.stderr.isatty()

    def update(self, done: int) -> None:
        now = time.perf_counter()
        if not self.enabled or now < self.next:
            return
        self.next = now + (self.every if self.tty else 5.0)
        frac = done / self.total if self.total else 1.0
        rate = done / (now - self.t0)
        eta = (self.total - done) / rate if rate > 0 else 0
        bar = "#" * int(frac * 30)
        end = "\r" if self.tty else "\n"
        print(f"{self.label} [{bar:<30}] {100 * frac:5.1f}% {rate:,.0f} {self.unit}/s eta {eta:4.1f}s", end=end,
              file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.enabled and self.tty and time.perf_counter() > self.t0 + 1.0:
            print(" " * 79, end="\r", file=sys.stderr)
