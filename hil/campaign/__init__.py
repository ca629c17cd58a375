"""Campaigns: a TOML file of steps (``schema``) expanded into cases, one expander per step
kind (``expand``), each case run by ``cases`` on this process, local workers or a Dask
cluster (``executors``), in waves of steps (``scheduler``), resumable from its store
(``results``, one folder per campaign: ``lock``), and the report (``report``).

May import hil.run, hil.identify, hil.records and hil.scoring; never hil.commands.
"""
from __future__ import annotations

from hil.campaign.scheduler import run_campaign
from hil.campaign.schema import load

__all__ = ["load", "run_campaign"]
