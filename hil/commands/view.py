"""``hil view PATH...``: open run recordings in the rerun viewer.

A campaign folder (one with results.jsonl) opens as one file, ``CAMPAIGN/cases.rrd``:
its cases' recordings merged with ``rerun rrd merge``, each still its own recording,
listed in the viewer by its case id. It is written on first view and
again whenever a case's recording is newer."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from hil.errors import ConfigError


def add_parser(sub) -> None:
    p = sub.add_parser("view", help="open run.rrd recordings (files or run folders) in the rerun viewer")
    p.add_argument("paths", nargs="+", help="run.rrd files, run folders or campaign folders")
    p.add_argument("--print-only", action="store_true", help="only print the viewer command")
    p.set_defaults(func=main)


MERGED = "cases.rrd"


def campaign_cases(folder: Path) -> list[Path]:
    """A campaign's case recordings in its results' order (cases without one skipped)."""
    import json
    files = []
    for line in (folder / "results.jsonl").read_text(encoding="utf-8").splitlines():
        try:
            case = json.loads(line)
        except json.JSONDecodeError:
            continue          # a torn last line (the campaign was killed): resume reruns it
        rrd = folder / "cases" / case.get("id", "") / "run.rrd"
        if case.get("id") and rrd.is_file() and rrd not in files:
            files.append(rrd)
    return files


def campaign_recording(folder: Path, rerun: str) -> Path:
    """``folder/cases.rrd``, (re)written from the cases' recordings when missing or older
    than one of them. Cases cut by a kill are merged up to their last complete message."""
    from hil.records.readback import recording_problem
    cases = campaign_cases(folder)
    if not cases:
        raise ConfigError(f"{folder}: a campaign folder without case recordings (results.jsonl lists none "
                          f"with a run.rrd)")
    merged = folder / MERGED
    if merged.is_file() and merged.stat().st_mtime >= max(c.stat().st_mtime for c in cases):
        return merged
    print(f"hil view: merging {len(cases)} case recordings of {folder} into {merged}", file=sys.stderr)
    tmp = merged.with_suffix(".rrd.part")
    cmd = [rerun, "rrd", "merge", *(["--continue-on-error"] if any(recording_problem(c) for c in cases) else []),
           *map(str, cases), "-o", str(tmp)]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "RERUN_LOG": "warn"})
    except OSError as e:
        raise ConfigError(f"{folder}: could not run 'rerun rrd merge' ({e})") from None
    if res.returncode != 0 or not tmp.is_file():
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"{folder}: 'rerun rrd merge' of the case recordings failed: "
                          f"{(res.stderr or res.stdout).strip().splitlines()[-1:] or res.returncode}")
    tmp.replace(merged)
    return merged


def _rerun() -> str:
    return shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def collect(paths) -> list[Path]:
    from hil.records.salvage import salvage_if_killed
    files = []
    for p in map(Path, paths):
        if p.is_dir() and (p / "results.jsonl").is_file():
            files.append(campaign_recording(p, _rerun()))
        elif p.is_dir():
            salvage_if_killed(p, say=lambda s: print(f"hil view: {s}", file=sys.stderr))
            found = sorted(f for f in p.rglob("*.rrd") if f.name != MERGED)
            if not found:
                raise ConfigError(f"{p}: no .rrd recordings in this folder")
            files += found
        elif p.is_file() and p.suffix == ".rrd":
            files.append(p)
        else:
            raise ConfigError(f"{p}: expected a .rrd file or a folder with recordings")
    return files


def main(args) -> int:
    from hil.records.readback import recording_problem, salvage_recording
    files = collect(args.paths)
    # a run killed while rerun was writing ends inside a message, and the viewer refuses
    # the whole file: open a copy of its complete messages instead (in a folder that
    # lives as long as the viewer), and say so
    cut = [f for f in files if recording_problem(f)]
    rerun = _rerun()
    advice = "\n  ".join([f"rerun rrd merge --continue-on-error {f} -o {f.with_suffix('.salvaged.rrd')}" for f in cut]
                         + ["rerun " + " ".join(str(f.with_suffix(".salvaged.rrd") if f in cut else f)
                                                for f in files)])
    if args.print_only:
        print(advice.replace("\n  ", "\n"))
        return 0
    if sys.platform.startswith("linux") and not any(os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY",
                                                                                 "WAYLAND_SOCKET")):
        # no display to open a window on: say so plainly instead of the viewer's own log lines
        print(f"hil view: no display here (DISPLAY and WAYLAND_DISPLAY are unset), so the viewer cannot open.\n"
              f"Run this where a display is available:\n  {advice}", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory(prefix="hil-view-") as tmp:
        opened = list(files)
        for i, f in enumerate(cut):
            opened[files.index(f)] = fixed = salvage_recording(f, Path(tmp) / f"{i}-{f.name}")
            print(f"hil view: {f} ends inside a message (the run was killed while it was being written); "
                  f"opening its complete messages ({fixed})", file=sys.stderr)
        try:
            rc = subprocess.Popen([rerun, *map(str, opened)]).wait()
        except OSError as e:
            print(f"hil view: could not start the rerun viewer ({e}).\nRun this where a display is available:\n  "
                  f"{advice}", file=sys.stderr)
            return 1
    if rc != 0:
        print(f"hil view: the rerun viewer exited with code {rc} (no display here?).\nRun this where a display "
              f"is available:\n  {advice}", file=sys.stderr)
    return rc
