"""A run's records: the per-sample trace, the rerun recording, the bus log, the writer
that writes them (between periods, or from a process of its own on the real-time clock),
and what reads them back (readback, export, compare).

Knows frames (firmware_model.protocol), the trace's arrays and rerun; never imports
hil.run, hil.scoring, hil.campaign, hil.identify or hil.commands.
"""
