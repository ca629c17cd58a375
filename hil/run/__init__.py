"""Running one bench run: its settings, the reference, the period, the bench's end of the
bus, the two clocks, where the node lives, and the run that ties them together.

Knows the bench's side of the DBC (frames, counters, the period's bookkeeping) and the
controllers it drives; reaches the node only through frames (and the simulation channel
for ground truth). May import hil.interfaces, hil.records, hil.scoring, controllers and
firmware_model; never hil.campaign, hil.identify or hil.commands.

``from hil.run import RunConfig, run``: ``run(RunConfig(...))`` returns metrics.json's
content. ``RunConfig`` and ``hil.run.prepare.prepare`` (every check a run makes) load nothing heavy; ``run`` and ``Run`` import the
controllers, numba and rerun when first used.
"""
from __future__ import annotations

from hil.run.settings import RunConfig

__all__ = ["RunConfig", "run", "Run"]


def __getattr__(name: str):
    if name in ("run", "Run"):
        from hil.run import engine
        return getattr(engine, name)
    raise AttributeError(f"module 'hil.run' has no attribute {name!r}")
