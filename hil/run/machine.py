"""One real-time run on a machine at a time.

Every real-time run pins its bench to the machine's first CPU and its node to the last
(hil.run.clocks.Realtime; both SCHED_FIFO where permitted), and both poll their clocks for
the last few hundred microseconds of each period: a second real-time run on the same
machine lands on the same two CPUs and neither keeps its deadlines. Measured 2026-12-25
(tests/test_live.py beside the benchmarks' quick pass, two pytest workers): a 0.5 s run
beside another real-time run answered 10 of its 264 readings in 5.7 s, its node slipped
336 samples and its watchdog tripped, in 3 of 5 such pairs; a 40 s run beside eight short
ones missed 84 per 10^4 and slipped 222 samples (alone: 27 per 10^4, none).

So a real-time run claims the machine before its node starts and holds the claim until its
node has stopped: an exclusive ``flock`` on ``lock_path()`` (a file in the temp folder,
mode 0666 so that every user's runs share it; the kernel drops the lock with the process,
even a killed one, so no claim outlives its run). A run that finds the machine claimed
waits: it says once who holds it (the pid and run folder the holder wrote into the file)
and again every ``NOTE_S``, and the wait goes into its metrics (``timing.hygiene.machine``).
Decision: wait rather than refuse, because the other run ends (a campaign's real-time cases
on one machine run one after the other instead of spoiling each other), and Ctrl-C during
the wait stops the run before its node starts. A lock-step run claims nothing: it has no
deadlines. Where the lock cannot be taken at all (a temp folder that refuses the file, a
file system without flock) the run goes on unclaimed and its metrics say why.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import tempfile
import time
from pathlib import Path

NOTE_S = 30.0       # a waiting run says again who holds the machine this often
POLL_S = 0.1        # how often a waiting run tries the lock (and looks for its Ctrl-C)
ENV = "HIL_REALTIME_LOCK"   # another lock file (tests; several benches sharing one temp folder)


def lock_path() -> Path:
    return Path(os.environ.get(ENV) or Path(tempfile.gettempdir()) / "piezo-hil-realtime.lock")


class MachineClaim:
    """``acquire()`` waits for the machine (module doc); ``release()`` gives it back;
    ``report`` is what the metrics say of it."""

    def __init__(self, who: dict, *, say=None, stopped=lambda: False, path: Path | None = None):
        self.who, self.say, self.stopped = who, say, stopped
        self.path = path or lock_path()
        self.fd: int | None = None
        self.report: dict = {}

    def _holder(self) -> str:
        try:
            h = json.loads(self.path.read_text() or "{}")
        except (OSError, ValueError):
            return "another real-time run"
        since = time.strftime("%H:%M:%S", time.localtime(h["since"])) if "since" in h else "?"
        return f"the real-time run of pid {h.get('pid', '?')} ({h.get('out', '?')}, since {since})"

    def acquire(self) -> dict:
        t0 = time.monotonic()
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as e:
            self.report = {"claim": f"none (lock file {self.path}: {e.strerror})"}
            return self.report
        try:
            os.fchmod(fd, 0o666)      # the first run's umask must not lock other users out
        except OSError:
            pass
        next_note = 0.0
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except OSError as e:
                    if e.errno not in (errno.EAGAIN, errno.EACCES):
                        self.report = {"claim": f"none (flock on {self.path}: {e.strerror})"}
                        os.close(fd)
                        return self.report
                waited = time.monotonic() - t0
                if waited >= next_note:
                    if self.say is not None:
                        self.say(f"waiting for {self._holder()} to end: two real-time runs on one machine share "
                                 f"its CPUs and miss each other's deadlines (waited {waited:.0f} s)")
                    next_note = waited + NOTE_S
                if self.stopped():
                    raise KeyboardInterrupt
                time.sleep(POLL_S)
        except BaseException:       # Ctrl-C while waiting: nothing claimed
            os.close(fd)
            raise
        self.fd = fd
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({**self.who, "pid": os.getpid(), "since": time.time()}).encode(), 0)
        waited = time.monotonic() - t0
        self.report = {"claim": str(self.path), "waited_s": round(waited, 3)}
        return self.report

    def release(self) -> None:
        fd, self.fd = self.fd, None
        if fd is not None:
            try:
                os.ftruncate(fd, 0)
                fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)
