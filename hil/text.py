"""How the bench writes a value for people (summaries, reports, comparisons): a number to
its format, a missing value as a dash, never an exception for a value a failed run lacks."""
from __future__ import annotations


def fmt(v, spec: str | None = None, missing: str = "-") -> str:
    """``v`` by ``spec`` (a str.format pattern such as "{:.3f}"); without one a float to 4
    significant digits and anything else as str; None as ``missing``."""
    if v is None:
        return missing
    if spec is not None:
        return spec.format(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
