"""``hil view PATH...``: open run recordings in the rerun viewer."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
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
    files = collect(args.paths)
    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    cmd = [rerun, *map(str, files)]
    printable = "rerun " + " ".join(map(str, files))
    if args.print_only:
        print(printable)
        return 0
    if sys.platform.startswith("linux") and not any(os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY",
                                                                                 "WAYLAND_SOCKET")):
        # no display to open a window on: say so plainly instead of the viewer's own log lines
        print(f"hil view: no display here (DISPLAY and WAYLAND_DISPLAY are unset), so the viewer cannot open.\n"
              f"Run this where a display is available:\n  {printable}", file=sys.stderr)
        return 1
    try:
        proc = subprocess.Popen(cmd)
        rc = proc.wait()
    except OSError as e:
        print(f"hil view: could not start the rerun viewer ({e}).\nRun this where a display is available:\n  "
              f"{printable}", file=sys.stderr)
        return 1
    if rc != 0:
        print(f"hil view: the rerun viewer exited with code {rc} (no display here?).\nRun this where a display "
              f"is available:\n  {printable}", file=sys.stderr)
    return rc
