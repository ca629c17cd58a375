"""A case host: a child process that runs one case after another for a Dask worker, so a
case on a cluster runs as it does in a local job, on the main thread of a process of its
own (issue 26).

Why a child rather than the worker's own task thread: a Dask worker process keeps its
event loop (heartbeats, the statistical profiler's 10 ms ticks, the memory monitor) and
further threads running beside the task, each taking the GIL from the case's lock-step
loop whenever it wakes; and rerun keeps native memory per closed recording (see
``executors.WORKER_CASES``), which a worker process would accumulate for its lifetime.
The host is replaced by a fresh one after ``limit`` cases, bounding that memory without
restarting the Dask worker (the scheduler keeps the worker and its queue).

The protocol is two pipes that are not the child's stdout (a case may print): the parent
writes ``len + pickle((fn, args))``, the child answers ``len + pickle((ok, value))``.
The child dies with the thread that started it (Linux PR_SET_PDEATHSIG: a worker killed
leaves no host behind); one host per worker thread, started in that thread.

A host that dies in a case (killed, out of memory) raises ``HostDied``; the case is then
a failed result of the campaign's own (``hosted``), and the next case gets a fresh host."""
from __future__ import annotations

import os
import pickle
import struct
import subprocess
import sys
import threading

_LEN = struct.Struct("<Q")


class HostDied(RuntimeError):
    """The host process ended while it ran a call."""


def _read_exact(fd: int, n: int) -> bytes:
    chunks, got = [], 0
    while got < n:
        b = os.read(fd, min(n - got, 1 << 20))
        if not b:
            raise EOFError
        chunks.append(b)
        got += len(b)
    return b"".join(chunks)


def _send(fd: int, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    view = memoryview(_LEN.pack(len(data)) + data)
    while view:
        view = view[os.write(fd, view):]


def _receive(fd: int):
    (n,) = _LEN.unpack(_read_exact(fd, _LEN.size))
    return pickle.loads(_read_exact(fd, n))


class CaseHost:
    """One child process; ``call(fn, *args)`` runs ``fn(*args)`` there and returns its
    value (or raises what it raised; ``HostDied`` if the child ended)."""

    def __init__(self):
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        from firmware_model.rt import PARENT_ENV
        env = {**os.environ, PARENT_ENV: str(os.getpid())}     # the child checks its parent is still there
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.campaign.host", str(to_child_r), str(from_child_w)],
                                     pass_fds=(to_child_r, from_child_w), stdin=subprocess.DEVNULL, env=env)
        os.close(to_child_r)
        os.close(from_child_w)
        self.calls = 0

    def call(self, fn, *args):
        self.calls += 1
        try:
            _send(self._to_child, (fn, args))
            ok, value = _receive(self._from_child)
        except (EOFError, BrokenPipeError, OSError):
            code = self.proc.wait()
            why = f"signal {-code}" if code < 0 else f"exit code {code}"
            raise HostDied(f"the case's process (pid {self.proc.pid}) ended in the case ({why}"
                           f"{': killed, out of memory?' if code == -9 else ''})") from None
        if not ok:
            raise value
        return value

    def close(self) -> None:
        for fd in (self._to_child, self._from_child):
            try:
                os.close(fd)
            except OSError:
                pass
        try:
            self.proc.wait(timeout=30)      # its stdin closed: it leaves at once
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


_local = threading.local()


def hosted(limit: int, fn, *args):
    """``fn(*args)`` in this thread's case host, which is replaced after ``limit`` calls
    (and after one it died in). A host that dies in ``run_case`` makes that case a failed
    result (run_case never raises, and neither does this for it); for other functions
    ``HostDied`` is raised."""
    import time
    t0 = time.time()
    host = getattr(_local, "host", None)
    if host is None or host.proc.poll() is not None:
        host = _local.host = CaseHost()
    try:
        return host.call(fn, *args)
    except HostDied as e:
        _local.host = None
        host.close()
        from hil.campaign.cases import failed_result, run_case
        if fn is run_case and len(args) > 1 and isinstance(args[0], dict):
            return {**failed_result(args[0], args[1], str(e)), "wall_s": time.time() - t0}
        raise
    finally:
        if _local.host is host and host.calls >= limit:
            _local.host = None
            host.close()


def main(argv: list[str]) -> int:
    """The child: calls until its parent closes the pipe."""
    from firmware_model.rt import die_with_parent
    die_with_parent()
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # Ctrl-C is the campaign's to handle
    rd, wr = int(argv[0]), int(argv[1])
    import hil.campaign.cases  # noqa: F401  (warm: the first case's imports before it is asked)
    while True:
        try:
            fn, args = _receive(rd)
        except EOFError:
            break
        try:
            out = (True, fn(*args))
        except BaseException as e:      # the caller's to raise
            out = (False, e)
        try:
            _send(wr, out)
        except (pickle.PicklingError, TypeError, AttributeError) as e:
            _send(wr, (False, RuntimeError(f"{type(out[1]).__name__} could not be sent back: {e}")))
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except (OSError, ValueError):
            pass
    os._exit(0)       # no interpreter teardown of rerun and scipy (see executors._leave_at_once)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
