"""Real-time hygiene for one process: scheduling policy, CPU affinity, timer slack and
the garbage collector. Used by the node's runner and by the bench's real-time loop.

Each measure is taken where the machine allows it and reported either way, so a run's
metrics say under which conditions its timing was measured:

* ``SCHED_FIFO`` at ``priority`` (needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO); else
  the process stays on SCHED_OTHER and the report says why.
* CPU affinity to ``cpus`` (if given and present).
* Timer slack 1 ns (``prctl(PR_SET_TIMERSLACK)``, Linux, no privilege): the kernel's
  default 50 µs of slack on every sleep otherwise lands on top of each wait.
* The garbage collector: objects alive now are frozen (``gc.freeze``, so a collection
  never walks them) and collection is off for the loop; ``release()`` turns it back on.
"""
from __future__ import annotations

import ctypes
import gc
import os
import sys

PR_SET_TIMERSLACK = 29
PR_SET_PDEATHSIG = 1


def _libc():
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


class Hygiene:
    """``apply()`` takes every measure it can; ``report`` says what was taken and what
    not (one line each); ``release()`` restores the collector and the policy."""

    def __init__(self, *, fifo: bool = True, priority: int = 50, cpus: list[int] | None = None, gc_off: bool = True):
        self.fifo, self.priority, self.cpus, self.gc_off = fifo, priority, cpus, gc_off
        self.report: dict = {}
        self._old_policy = None
        self._old_affinity = None

    def apply(self) -> dict:
        rep = self.report
        libc = _libc()
        if self.fifo:
            if not hasattr(os, "sched_setscheduler"):
                rep["sched"] = "SCHED_OTHER (this platform has no sched_setscheduler)"
            else:
                try:
                    self._old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
                    rep["sched"] = f"SCHED_FIFO {self.priority}"
                except OSError as e:
                    self._old_policy = None
                    rep["sched"] = f"SCHED_OTHER (SCHED_FIFO not permitted: {e.strerror}; run as root or give " \
                                   "CAP_SYS_NICE / an rtprio limit)"
        else:
            rep["sched"] = "SCHED_OTHER (not asked for)"
        if self.cpus and hasattr(os, "sched_setaffinity"):
            # the machine's CPUs, not this process's inherited mask (a parent pinned to one CPU
            # would otherwise pin every child to it too)
            self._old_affinity = os.sched_getaffinity(0)
            try:
                os.sched_setaffinity(0, self.cpus)
                rep["affinity"] = sorted(os.sched_getaffinity(0))
            except OSError as e:
                self._old_affinity = None
                rep["affinity"] = f"not set (CPUs {self.cpus}: {e.strerror})"
        else:
            rep["affinity"] = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
        if libc is not None and sys.platform.startswith("linux") and libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
            rep["timer_slack"] = "1 ns"
        else:
            rep["timer_slack"] = "default (prctl not available)"
        if self.gc_off:
            gc.collect()
            gc.freeze()
            gc.disable()
            rep["gc"] = "frozen and off during the loop"
        else:
            rep["gc"] = "on"
        return rep

    def release(self) -> None:
        if self.gc_off:
            gc.enable()
            gc.unfreeze()
        if self._old_policy is not None:
            try:
                os.sched_setscheduler(0, self._old_policy[0], self._old_policy[1])
            except OSError:
                pass
            self._old_policy = None
        if self._old_affinity is not None:
            try:
                os.sched_setaffinity(0, self._old_affinity)
            except OSError:
                pass
            self._old_affinity = None


def machine_cpus() -> list[int]:
    """The CPUs this process may run on in its cgroup (not its current mask)."""
    try:
        text = open("/sys/fs/cgroup/cpuset.cpus.effective").read().strip()
        cpus = []
        for part in text.split(","):
            a, _, b = part.partition("-")
            cpus += list(range(int(a), int(b or a) + 1))
        if cpus:
            return cpus
    except (OSError, ValueError):
        pass
    return list(range(os.cpu_count() or 1))


PARENT_ENV = "HIL_PARENT_PID"


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` lives on this machine (one of another user counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stop_process(proc, grace_s: float = 5.0) -> None:
    """End a child ``subprocess.Popen``: SIGTERM, then SIGKILL if it has not exited
    after ``grace_s``; reaped either way."""
    import subprocess
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(grace_s)


def die_with_parent(parent: int | None = None) -> bool:
    """Linux: ask the kernel to send SIGTERM to this process when its parent dies, so a
    child the bench started never outlives it (also after kill -9 of the bench).

    The request covers only a death after it: a parent killed while this process was
    still starting (its imports take most of a second) left it running, orphaned (two
    campaign workers outlived a kill -9 at 0.7 s, seen by benchmarks/kill_campaign.py).
    So ``parent``, the pid that started this process (default: $HIL_PARENT_PID, which
    the bench sets for its children), is checked after the request, and a process whose
    parent is already gone sends itself the same SIGTERM."""
    libc = _libc()
    if libc is None or not sys.platform.startswith("linux"):
        return False
    import signal
    ok = libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) == 0
    if parent is None and os.environ.get(PARENT_ENV, "").isdigit():
        parent = int(os.environ[PARENT_ENV])
    if ok and parent is not None and os.getppid() != parent:
        os.kill(os.getpid(), signal.SIGTERM)
    return ok
