"""Scoring a run: tracking and fault metrics against the node's ground truth, the metrics
document (metrics.json, schema 1), the verdict and its JUnit form.

Works on plain values (the trace's arrays, counts, the ground truth as a dict); never
imports hil.run, hil.records, hil.campaign, hil.identify or hil.commands.
"""
