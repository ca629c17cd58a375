"""``hil view PATH...``: open run recordings in the rerun viewer."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from ..errors import ConfigError


def add_parser(sub) -> None:
    p = sub.add_parser("view", help="open run.rrd recordings (files or run folders) in the rerun viewer")
    p.add_argument("paths", nargs="+", help="run.rrd files, run folders or campaign folders")
    p.add_argument("--print-only", action="store_true", help="only print the viewer command")
    p.set_defaults(func=main)


def collect(paths) -> list[Path]:
    files = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.rglob("*.rrd"))
            if not found:
                raise ConfigError(f"{p}: no .rrd recordings in this folder")
            files += found
        elif p.is_file() and p.suffix == ".rrd":
            files.append(p)
        else:
            raise ConfigError(f"{p}: expected a .rrd file or a folder with recordings")
    return files


def main(args) -> int:
    from ..readback import recording_problem, salvage_recording
    files = collect(args.paths)
    # a run killed while rerun was writing ends inside a message, and the viewer refuses
    # the whole file: open a copy of its complete messages instead (in a folder that
    # lives as long as the viewer), and say so
    cut = [f for f in files if recording_problem(f)]
    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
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
