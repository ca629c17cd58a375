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
from hil.records.web import WEB_PORT


def add_parser(sub) -> None:
    p = sub.add_parser("view", help="open run.rrd recordings (files or run folders) in the rerun viewer")
    p.add_argument("paths", nargs="+", help="run.rrd files, run folders or campaign folders")
    p.add_argument("--print-only", action="store_true", help="only print the viewer command")
    p.add_argument("--web", action="store_true",
                   help="serve the recordings with rerun's web viewer and print the page's URL, for a browser "
                        "on another machine (a headless bench), until Ctrl-C")
    p.add_argument("--port", type=int, default=WEB_PORT,
                   help=f"--web: the page's HTTP port (default {WEB_PORT}, rerun's); the recordings' gRPC port is "
                        f"the next one, a campaign's catalog the one after")
    p.add_argument("--bind", default="127.0.0.1",
                   help="--web: the address to listen on (default 127.0.0.1: reach it with the printed ssh -L line; "
                        "0.0.0.0 serves the recordings to anyone who can reach this machine)")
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
    if args.web:
        return serve_web(files, cut, datasets, args)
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
                _shutdown(server)
    if rc != 0:
        print(f"hil view: the rerun viewer exited with code {rc} (no display here?).\nRun this where a display "
              f"is available:\n  {advice}", file=sys.stderr)
    return rc


def serve_web(files: list[Path], cut: list[Path], datasets: dict[str, Path], args) -> int:
    """``hil view --web``: rerun's web viewer serving ``files`` (killed ones salvaged
    first) and the campaigns' catalog, until Ctrl-C or SIGTERM (exit 0: that is how
    serving ends). The page, the ssh tunnel and the native viewer's line are printed."""
    import signal

    from hil.records.readback import salvage_recording
    from hil.records.web import ServeError, check_port, serve

    def stop(signum, frame):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, stop)
    catalog = None
    with tempfile.TemporaryDirectory(prefix="hil-view-") as tmp:
        opened = list(files)
        for i, f in enumerate(cut):
            opened[files.index(f)] = salvage_recording(f, Path(tmp) / f"{i}-{f.name}")
            print(f"hil view: {f} ends inside a message (the run was killed while it was being written); "
                  f"serving its complete messages", file=sys.stderr)
        served = None
        try:
            urls, ports = [], []
            if datasets:
                import rerun as rr
                port = args.port + 2
                check_port(args.bind, port, "--port (a campaign's catalog is on the port after next)")
                catalog = rr.server.Server(host=args.bind, port=port, datasets={n: str(d) for n, d in datasets.items()})
                from hil.records.web import server_url
                urls.append(server_url(args.bind, port))
                ports.append(port)
            served = serve(opened, urls=urls, other_ports=ports, bind=args.bind, web_port=args.port,
                           log=Path(tmp) / "rerun.log")
            what = " and ".join(filter(None, [f"{len(opened)} recording(s)" if opened else "",
                                              f"{len(datasets)} campaign(s) as a catalog dataset (pick a case in "
                                              f"its table)" if datasets else ""]))
            print(f"hil view: serving {what} with rerun's web viewer; open in a browser:\n  {served.url}\n"
                  f"from another machine (bound to {args.bind}): {served.tunnel()}, then the same URL there"
                  + (f"\na native viewer instead: rerun rerun+http://127.0.0.1:{served.grpc_port}/proxy"
                     if served.grpc_port else "")
                  + "\nCtrl-C stops serving.", flush=True)
            served.proc.wait()
            print(f"hil view: rerun's web server exited with code {served.proc.returncode}", file=sys.stderr)
            return 1
        except ServeError as e:
            print(f"hil view: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            return 0
        finally:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            if served is not None:
                served.stop()
            if catalog is not None:
                _shutdown(catalog)


def _shutdown(catalog, wait_s: float = 3.0) -> None:
    """Stop the catalog server without waiting on its clients: rerun's shutdown waits for
    every open connection to end, and a browser left on the page never ends its own
    (hil view hung on SIGTERM with a page open). Past ``wait_s`` the process's exit ends it."""
    import threading
    t = threading.Thread(target=catalog.shutdown, daemon=True)
    t.start()
    t.join(wait_s)
