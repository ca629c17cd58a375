"""One validation layer for every value that enters the bench: command-line options,
campaign keys, model files (and, on the node's side, simulation requests:
firmware_model.node.SimPort). Each check names where the value came from, the value and
what was expected, in one line (``ConfigError``, exit code 2 at the command line).

Limits that keep the work finite (decisions; each can be raised where a user really needs
more, as noted):

* ``MAX_DURATION_S`` = 600 s of run time per run (``--max-duration`` up to
  ``HARD_MAX_DURATION_S`` = 3 h): a run keeps its whole record in memory, about 130 bytes
  a sample, 190 MB for 600 s; the memory a run needs is checked against what the machine
  has before anything starts.
* ``MAX_WARMUP_S`` = 48 h of fast-forwarded idle soak (the node's own limit per request).
* ``MAX_SOAK_HOURS`` = 48 h for a campaign's soak step.
* ``MAX_CASES`` = 100 000 cases in one campaign file (``cases`` of a Monte Carlo step, or
  the product of a run step's lists).
"""
from __future__ import annotations

import math
import os

from hil.errors import ConfigError

MAX_DURATION_S = 600.0
HARD_MAX_DURATION_S = 3 * 3600.0
MAX_WARMUP_S = 48 * 3600.0
MAX_SOAK_HOURS = 48.0
MAX_CASES = 100_000
BYTES_PER_SAMPLE = 130
SEED_MAX = 2 ** 63 - 1


def number(name: str, v, *, lo: float | None = None, hi: float | None = None, integer: bool = False,
           lo_open: bool = False, unit: str = "", where: str = "") -> float | int:
    """``v`` as a finite number (an int if ``integer``) within [lo, hi] (lo excluded if
    ``lo_open``), else ConfigError naming ``where name``."""
    label = f"{where}{name}"
    kind = "an integer" if integer else "a number"
    rng = ""
    if lo is not None or hi is not None:
        lo_s = "" if lo is None else (f"> {lo:g}" if lo_open else f">= {lo:g}")
        hi_s = "" if hi is None else f"<= {hi:g}"
        rng = " " + " and ".join(x for x in (lo_s, hi_s) if x)
    want = f"expected {kind}{rng}{(' ' + unit) if unit else ''}"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{label}: {want}, got {v!r}")
    if integer and not (isinstance(v, int) or float(v).is_integer()):
        raise ConfigError(f"{label}: {want}, got {v!r}")
    if not math.isfinite(v):
        raise ConfigError(f"{label}: {want}, got {v!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ConfigError(f"{label}: {want}, got {v!r}")
    if hi is not None and v > hi:
        raise ConfigError(f"{label}: {want}, got {v!r}")
    return int(v) if integer else float(v)


def text(name: str, v, *, choices=None, where: str = "") -> str:
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{where}{name}: expected a non-empty string, got {v!r}")
    if choices is not None and v not in choices:
        raise ConfigError(f"{where}{name}: expected one of {', '.join(choices)}, got {v!r}")
    return v


def memory_for(samples: int, what: str) -> None:
    """Refuse a run whose record cannot fit in this machine's memory (with the figure)."""
    need = samples * BYTES_PER_SAMPLE
    try:
        avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return
    if need > 0.5 * avail:
        raise ConfigError(f"{what}: {samples} samples need about {need / 2**20:.0f} MiB of record, more than half "
                          f"of the {avail / 2**20:.0f} MiB this machine has free; expected a shorter run")


def writable_folder(option: str, path) -> None:
    """The folder (made if missing) can take files: else one line naming the option and why."""
    from pathlib import Path
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ConfigError(f"{option} {p}: expected a folder, but a file of that name is in the way") from None
    except NotADirectoryError:
        raise ConfigError(f"{option} {p}: a part of that path is a file, not a folder") from None
    except OSError as e:
        raise ConfigError(f"{option} {p}: cannot create the folder: {e.strerror}") from None
    if not p.is_dir():
        raise ConfigError(f"{option} {p}: expected a folder")
    probe = p / f".hil-write-test-{os.getpid()}"
    try:
        with open(probe, "wb") as f:
            f.write(b"x")
        probe.unlink()
    except OSError as e:
        raise ConfigError(f"{option} {p}: cannot write there: {e.strerror}") from None


def writable_file(option: str, path) -> None:
    """The file's folder exists and takes files (checked before long work that ends in it)."""
    from pathlib import Path
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.exists():
        raise ConfigError(f"{option} {p}: the folder {parent} does not exist; expected an existing folder")
    if p.is_dir():
        raise ConfigError(f"{option} {p}: is a folder; expected a file name")
    writable_folder(option, parent)
