"""Identification: a model (dynamics, Prandtl-Ishlinskii hysteresis, psi(T)) from recorded
open-loop sweeps, bus logs as a board writes them or run.rrd files.

May import hil.records (reading recordings) and controllers.model; never hil.run,
hil.campaign or hil.commands.
"""
from __future__ import annotations

from hil.identify.core import *  # noqa: F401,F403
from hil.identify.core import IdentificationError, identify_logs, load_sweep  # noqa: F401
