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
    write_text_atomic(path, json.dumps(data, indent=2, default=json_default) + "\n", fsync)


def write_text_atomic(path: Path, text: str, fsync: bool = True) -> None:
    """``write_json_atomic`` for a document already encoded."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        with tmp.open("w") as fh:
            fh.write(text)
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class JsonTemplate:
    """A document rewritten often with one key changing (metrics.json's ``progress``
    while a run runs): the rest is encoded once. ``text(value)`` is exactly
    ``json.dumps({**doc, key: value}, indent=2)`` + newline (tested; a ``key`` already in
    ``doc`` goes last); encoding the whole document took about 1 ms of the lock-step loop at
    each recording chunk."""

    _MARK = "\x00piezo-hil-template\x00"

    def __init__(self, doc: dict, key: str):
        full = json.dumps({**{k: v for k, v in doc.items() if k != key}, key: self._MARK}, indent=2,
                          default=json_default)
        self._head, self._tail = full.split(json.dumps(self._MARK))

    def text(self, value) -> str:
        return self._head + json.dumps(value, indent=2, default=json_default).replace("\n", "\n  ") + self._tail + "\n"
