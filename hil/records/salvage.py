"""A killed run's folder made whole again (``hil salvage RUN``; issue 25).

A run that is killed (SIGKILL, OOM, power loss) leaves its records as a flight recorder
does: the bus log's containers and the recording's chunks are on disk up to about the
last second (hil.records.blf, hil.records.writer), and metrics.json says ``running`` with
the ``progress`` it had reached. What it cannot do is finish them: rerun's file has no
footer (``rerun rrd verify`` fails, outside tools refuse it), the BLF header counts no
object, an ASC log has no end, and metrics.json says ``running`` forever.

Who is running: a run holds ``RUN/.run.lock`` shared (flock) for as long as it lives,
and so does its records process on the real-time clock (which, orphaned, still closes
its files). A folder whose metrics.json says ``running`` while nobody holds the lock is a
killed run's. The kernel drops the lock of a killed process, so no stale lock can make a
live run look killed or a killed one live.

``salvage(RUN)``, under the lock held exclusively:

* the recording: every complete message copied with rerun's own ``rerun rrd merge
  --continue-on-error`` into a file with a footer, which replaces run.rrd;
* the bus log: BLF rewritten from every frame python-can's reader gets out of it (the
  header's counts and stop date right), ASC given its ``End TriggerBlock``;
* metrics.json: status ``killed``, the progress it had, what was recorded (samples in
  the recording, frames in the log) and what can be scored from that alone: the tracking
  error of the recorded samples. Nothing that was not recorded: no fault scores, no
  verdict but a failed one.

Decision: the salvaged recording replaces the original (it holds every complete message;
what it drops is the half message the kill cut), as a salvaged BLF replaces its file.
"""
from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

LOCK = ".run.lock"


class RunLock:
    """The run's claim on its folder: ``RUN/.run.lock`` held shared while it lives; the
    run's own process (``owner``) writes its pid in it."""

    def __init__(self, out: Path, owner: bool = False):
        self.fd = os.open(Path(out) / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        fcntl.flock(self.fd, fcntl.LOCK_SH)
        if owner:
            os.ftruncate(self.fd, 0)
            os.pwrite(self.fd, str(os.getpid()).encode(), 0)

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _held(out: Path) -> bool:
    """Whether a live run holds the folder's lock: someone holds it and the run's own
    process lives (a records process left behind by a killed run is finishing its files
    and lets go within seconds: ``salvage`` waits for it)."""
    path = Path(out) / LOCK
    if not path.exists():
        return False
    fd = os.open(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return _alive(os.pread(fd, 32, 0))
    finally:
        os.close(fd)


def _alive(pid_text: bytes) -> bool:
    from firmware_model.rt import pid_alive
    try:
        pid = int(pid_text.decode().strip())
    except ValueError:
        return True             # no owner written yet: a run starting
    return pid_alive(pid)


def killed(out: str | Path) -> bool:
    """A run folder whose metrics.json says ``running`` and whose run is gone."""
    out = Path(out)
    try:
        status = json.loads((out / "metrics.json").read_text()).get("status")
    except (OSError, ValueError, AttributeError):
        return False
    return status == "running" and not _held(out)


def salvage_if_killed(out: str | Path, say=None) -> dict | None:
    """``salvage(out)`` when the folder is a killed run's, saying so in one line
    (``say``, default stderr); None otherwise. What ``hil view``, ``hil compare`` and
    ``hil export`` do with each folder they open, and a campaign's resume with its
    killed cases'."""
    if not killed(out):
        return None
    m = salvage(out)
    p = m.get("progress") or {}
    line = (f"note: {out} is a killed run's folder (it got to {p.get('samples', '?')} samples); salvaged: "
            f"{m['salvaged']['recording_samples']} samples in run.rrd, {m['salvaged']['bus_log_frames']} frames "
            f"in the bus log, metrics.json status killed")
    (say or (lambda s: print(s, file=sys.stderr)))(line)
    return m


def salvage(out: str | Path) -> dict:
    """Finish a killed run's records (module doc); returns the new metrics.json.
    Raises RecordsError for a folder that is not a killed run's."""
    from hil.errors import RecordsError
    from hil.jsonio import write_json_atomic
    out = Path(out)
    try:
        doc = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError) as e:
        raise RecordsError(f"{out}: no readable metrics.json ({e}); expected the folder of a 'hil run'") from None
    if doc.get("status") != "running":
        raise RecordsError(f"{out}: its run is not a killed one (status {doc.get('status')!r}); nothing to salvage")
    fd = os.open(out / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = time.monotonic() + 15.0
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if _alive(os.pread(fd, 32, 0)):
                    raise RecordsError(f"{out}: its run is still running (it holds {out / LOCK}); salvage a run "
                                       "once it is gone") from None
                if time.monotonic() > deadline:
                    raise RecordsError(f"{out}: the run is gone but a process of it still holds {out / LOCK} "
                                       "after 15 s; try again once it has ended") from None
                time.sleep(0.1)    # its records process, finishing its files
        rrd = out / "run.rrd"
        rec = _recording(rrd) if rrd.exists() else {"samples": 0, "run_time_s": None, "series": {}}
        logs = [p for p in (out / "bus.blf", out / "bus.asc") if p.exists()]
        frames, log_t = _bus_log(logs[0]) if logs else (0, None)
        salvaged = {"at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                    "recording_samples": rec["samples"], "recording_run_time_s": rec["run_time_s"],
                    "bus_log_frames": frames, "bus_log_run_time_s": log_t}
        p = doc.get("progress") or {}
        doc.update(status="killed", salvaged=salvaged, tracking=_tracking(rec["series"], rec["samples"]),
                   error=f"the run ended without finishing its records (killed, or its disk full) after "
                         f"{p.get('samples', 'an unknown number of')} samples, "
                         f"{_secs(p.get('run_time_s'))} of run time); salvaged by hil salvage",
                   verdict={"passed": False, "checks": [], "failed": ["the run did not complete (killed)"]})
        doc.setdefault("run", {})["duration_s"] = (rec["run_time_s"] if rec["run_time_s"] is not None
                                                   else p.get("run_time_s"))
        write_json_atomic(out / "metrics.json", doc)
        return doc
    finally:
        os.close(fd)


def _secs(v) -> str:
    return "?" if v is None else f"{v:.2f} s"


def _recording(rrd: Path) -> dict:
    """Finish run.rrd (rerun's merge into a file with a footer, replacing it) and read back
    what it holds: the samples of the tracking series and their last time."""
    from hil.records.readback import recording_problem, rrd_series
    if _verify(rrd) is not None:
        with tempfile.TemporaryDirectory(dir=rrd.parent) as d:
            fixed = Path(d) / "run.rrd"
            r = subprocess.run([sys.executable, "-m", "rerun_cli", "rrd", "merge", "--continue-on-error", str(rrd),
                                "-o", str(fixed)], capture_output=True, text=True)
            if r.returncode != 0 or not fixed.exists():
                from hil.errors import RecordsError
                raise RecordsError(f"{rrd}: rerun could not salvage the recording: {r.stderr.strip()[-300:]}")
            os.replace(fixed, rrd)
    if recording_problem(rrd) is not None:
        return {"samples": 0, "run_time_s": None, "series": {}}
    series = rrd_series(rrd)
    t, _v = series.get("/tracking/sensor", (np.zeros(0), np.zeros(0)))
    # a kill between two series' chunks leaves one a chunk shorter: the samples recorded are
    # those every tracking series holds (the shortest), and only those are scored
    te = series.get("/error/tracking", (None, None))[0]
    n = int(len(t)) if te is None else int(min(len(t), len(te)))
    return {"samples": n, "run_time_s": float(t[n - 1]) if n else None, "series": series}


def _verify(rrd: Path) -> str | None:
    """None if ``rerun rrd verify`` passes, else its last line."""
    r = subprocess.run([sys.executable, "-m", "rerun_cli", "rrd", "verify", str(rrd)], capture_output=True,
                       text=True, env={**os.environ, "RERUN_ANALYTICS": "0"})
    failed = r.returncode != 0 or "Verification failed" in r.stderr   # python -m rerun_cli exits 0 either way
    return (r.stderr.strip().splitlines() or ["verification failed"])[-1] if failed else None


def _bus_log(path: Path) -> tuple[int, float | None]:
    """Finish the bus log; returns (frames, the last frame's run time)."""
    import can
    if path.suffix == ".asc":
        text = path.read_text(errors="replace")
        if "End TriggerBlock" not in text:
            with path.open("a") as fh:
                fh.write(("" if text.endswith("\n") else "\n") + "End TriggerBlock\n")
        frames = []
        try:
            frames = list(can.ASCReader(str(path)))
        except Exception:
            pass
        return len(frames), (frames[-1].timestamp - frames[0].timestamp if frames else None)
    from hil.records.blf import UNIX_TIME_FROM, FastBLFWriter
    frames = []
    try:
        reader = can.BLFReader(str(path))
    except Exception:        # cut inside its 72-byte file header (killed as it opened): no frame survived
        start = 0.0
    else:
        start = float(reader.start_timestamp or 0.0)
        try:
            for m in reader:
                frames.append(m)
        except Exception:    # a container cut by the kill: what came before it is whole
            pass
        finally:
            reader.stop()
    shift = start if start >= UNIX_TIME_FROM else 0.0
    for m in frames:
        m.timestamp -= shift
    with tempfile.TemporaryDirectory(dir=path.parent) as d:
        tmp = Path(d) / path.name
        w = FastBLFWriter(tmp, started=shift or None)
        w.write(frames)
        w.stop()
        os.replace(tmp, path)
    return len(frames), (frames[-1].timestamp if frames else None)


def _tracking(series: dict, samples: int) -> dict | None:
    """What the recorded samples alone score: the tracking error (reference - sensor) of
    every sample with a reading among the first ``samples`` (those every series holds)."""
    t, e = series.get("/error/tracking", (None, None))
    if e is None or not len(e):
        return None
    e = np.asarray(e, float)[:samples]
    e = e[np.isfinite(e)]
    if not len(e):
        return None
    return {"rmse_um": float(np.sqrt(np.mean(e ** 2))), "maxe_um": float(np.max(np.abs(e))), "samples": int(len(e)),
            "scored_from": "the recording (a killed run: its samples up to the kill)"}
