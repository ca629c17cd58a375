"""Campaigns: a TOML file of steps expanded into cases, run locally or on a Dask cluster,
resumable, with a results store and a report.

May import hil.run, hil.identify, hil.records and hil.scoring; never hil.commands.
"""
from __future__ import annotations

from hil.campaign.core import load, run_campaign

__all__ = ["load", "run_campaign"]
