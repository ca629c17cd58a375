"""Identification: a model (dynamics, Prandtl-Ishlinskii hysteresis, psi(T)) from recorded
open-loop sweeps, bus logs as a board writes them or run.rrd files. ``sweep`` reads a log
into a sweep (``buslog``: the alignment of commands and readings by the DBC alone;
``rrd``: a recording) and refuses what cannot identify; ``pimodel`` is the model's
vectorised response; ``fit`` identifies; ``plot`` draws the fit.

May import hil.records (reading recordings) and controllers.model; never hil.run,
hil.campaign or hil.commands.
"""
from __future__ import annotations

#: hil identify --thresholds and a campaign's identify step: eq. (3)'s, Table I's, or refined
THRESHOLD_CHOICES = ("eq3", "table", "refined")

_EXPORTS = {"identify": "fit", "identify_logs": "fit", "backlash_outputs": "pimodel", "simulate_model": "pimodel",
            "IdentificationError": "sweep", "Sweep": "sweep", "load_sweep": "sweep"}
__all__ = ["THRESHOLD_CHOICES", *_EXPORTS]


def __getattr__(name: str):
    """The package's names, each loaded from its module when first used (the command line
    builds its parser from THRESHOLD_CHOICES without loading scipy)."""
    if name in _EXPORTS:
        from importlib import import_module
        return getattr(import_module(f"hil.identify.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'hil.identify' has no attribute {name!r}")
