"""JSON of the bench's documents (metrics.json, results.jsonl, tables.json): numpy values
as Python numbers, no NaN or Infinity (JSON has neither: null), files replaced atomically."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np


def json_safe(obj):
    """``obj`` with every float that is not finite replaced by None (metrics.json stays
    valid JSON whatever a run produced), numpy scalars and arrays as Python values."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def json_default(o):
    """``json.dumps(default=...)`` for numpy values (scalars as numbers, arrays as lists)."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def write_json_atomic(path: Path, data: dict, fsync: bool = True) -> None:
    """Write ``data`` to ``path`` through a temporary file (fsync'ed unless told not to)
    renamed over it, so the file is the old or the new document, never half of one. A
    write that fails (a full disk) leaves no temporary file behind."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        with tmp.open("w") as fh:
            json.dump(data, fh, indent=2, default=json_default)
            fh.write("\n")
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
