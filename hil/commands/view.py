"""``hil view PATH...``: open run recordings in the rerun viewer.

A campaign folder (one with results.jsonl) opens as a dataset of rerun's catalog, one
segment per case, each its own recording named by its case id and selectable (decision,
issue 25: the cases merged into one file, ``rerun rrd merge``, which rerun 0.41's viewer
refused with "Data source finished without loading a recording", natively and in the
web viewer; so did the case files passed to it together). ``CAMPAIGN/view/`` holds a
hard link to every case's recording (rerun's server follows no symlink; a copy where
links cannot be made, a salvaged copy for a recording a kill cut); ``hil view`` serves
it with rerun's catalog server on loopback (``rr.server.Server``) for as long as the
viewer it starts is open, and ``--print-only`` prints the two commands that do the same
(``rerun server -d NAME=CAMPAIGN/view``, then ``rerun rerun+http://...``)."""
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


VIEW = "view"
CATALOG_PORT = 51234     # rerun server's own default, for the printed commands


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


def campaign_view(folder: Path) -> Path:
    """``folder/view``, (re)made: a link per case recording named by its case id, or a
    salvaged copy of a recording a kill cut inside a message."""
    from hil.campaign.schema import slug
    from hil.records.readback import recording_problem, salvage_recording
    cases = campaign_cases(folder)
    if not cases:
        raise ConfigError(f"{folder}: a campaign folder without case recordings (results.jsonl lists none "
                          f"with a run.rrd)")
    view = folder / VIEW
    if view.exists():
        shutil.rmtree(view)
    view.mkdir()
    for i, rrd in enumerate(cases):
        name = view / f"{i:05d}-{slug(rrd.parent.relative_to(folder / 'cases'))}.rrd"
        if recording_problem(rrd):
            salvage_recording(rrd, name)
        else:
            try:
                os.link(rrd, name)       # a hard link (rerun's server does not follow symlinks): no copy
            except OSError:
                shutil.copy2(rrd, name)
    return view


def _rerun() -> str:
    return shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def collect(paths) -> list[Path]:
    from hil.records.salvage import salvage_if_killed
    files = []
    for p in map(Path, paths):
        if p.is_dir() and (p / "results.jsonl").is_file():
            files.append(campaign_view(p))
        elif p.is_dir():
            salvage_if_killed(p, say=lambda s: print(f"hil view: {s}", file=sys.stderr))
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
    from hil.records.readback import recording_problem, salvage_recording
    paths = collect(args.paths)
    datasets = {f.parent.name: f for f in paths if f.is_dir()}     # campaign views: NAME -> folder
    files = [f for f in paths if not f.is_dir()]
    # a run killed while rerun was writing ends inside a message, and the viewer refuses
    # the whole file: open a copy of its complete messages instead (in a folder that
    # lives as long as the viewer), and say so
    cut = [f for f in files if recording_problem(f)]
    rerun = _rerun()
    url = f"rerun+http://127.0.0.1:{CATALOG_PORT}"
    advice = "\n  ".join(
        [f"rerun rrd merge --continue-on-error {f} -o {f.with_suffix('.salvaged.rrd')}" for f in cut]
        + ([f"rerun server --host 127.0.0.1 -p {CATALOG_PORT} " + " ".join(f"-d {n}={d}" for n, d in datasets.items())
            + "   # the campaign's catalog: leave it running"] if datasets else [])
        + ["rerun " + " ".join([url] * bool(datasets) + [str(f.with_suffix(".salvaged.rrd") if f in cut else f)
                                                        for f in files])])
    if args.print_only:
        print(advice.replace("\n  ", "\n"))
        return 0
    if sys.platform.startswith("linux") and not any(os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY",
                                                                                 "WAYLAND_SOCKET")):
        # no display to open a window on: say so plainly instead of the viewer's own log lines
        print(f"hil view: no display here (DISPLAY and WAYLAND_DISPLAY are unset), so the viewer cannot open.\n"
              f"Run this where a display is available:\n  {advice}", file=sys.stderr)
        return 1
    server = None
    with tempfile.TemporaryDirectory(prefix="hil-view-") as tmp:
        opened = list(map(str, files))
        for i, f in enumerate(cut):
            opened[files.index(f)] = str(fixed := salvage_recording(f, Path(tmp) / f"{i}-{f.name}"))
            print(f"hil view: {f} ends inside a message (the run was killed while it was being written); "
                  f"opening its complete messages ({fixed})", file=sys.stderr)
        try:
            if datasets:
                import rerun as rr
                server = rr.server.Server(host="127.0.0.1", datasets={n: str(d) for n, d in datasets.items()})
                opened.insert(0, server.url())
                print(f"hil view: the campaign's cases as a catalog dataset at {server.url()}: pick a case in its "
                      f"table", file=sys.stderr)
            rc = subprocess.Popen([rerun, *opened]).wait()
        except OSError as e:
            print(f"hil view: could not start the rerun viewer ({e}).\nRun this where a display is available:\n  "
                  f"{advice}", file=sys.stderr)
            return 1
        finally:
            if server is not None:
                server.shutdown()
    if rc != 0:
        print(f"hil view: the rerun viewer exited with code {rc} (no display here?).\nRun this where a display "
              f"is available:\n  {advice}", file=sys.stderr)
    return rc
