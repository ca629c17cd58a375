"""A case host: a child process that runs one case after another for a Dask worker, so a
case on a cluster runs as it does in a local job, on the main thread of a process of its
own (issue 26).

Why a child rather than the worker's own task thread: a Dask worker process keeps its
event loop (heartbeats, the statistical profiler's 10 ms ticks, the memory monitor) and
further threads running beside the task, each taking the GIL from the case's lock-step
loop whenever it wakes; and rerun kept native memory per closed recording (see
``executors.WORKER_CASES``; hil.records.streams now ends those streams), which a worker
process would accumulate for its lifetime.
The host is replaced by a fresh one after ``limit`` cases, bounding that memory without
restarting the Dask worker (the scheduler keeps the worker and its queue).

The hosts of a worker process are a pool shared by its task threads: a task takes an idle
host (or starts one), runs its case there and hands the host back. A host is started by
one long-lived thread of the worker (the *starter*), because the kernel ends a child
with the thread that started it (Linux PR_SET_PDEATHSIG, which the host asks for: a
worker killed leaves no host behind), and a host of a task thread that ended would die
under the next task that took it. A host imports what a case needs as it starts, before
it reads its first call, so a host started ahead of its case (``warm``) has the case's
imports behind it when the case comes: a retired host's successor is started at once,
the campaign's client warms one host per worker thread as it connects, and
``dask worker --preload hil.campaign.host`` warms them as the worker starts
(``dask_setup``), so the first cases of a campaign do not wait for their imports
(about 1.3 s a process here: benchmarks/bench_campaign.py measures both).

The protocol is two pipes that are not the child's stdout (a case may print): the parent
writes ``len + pickle((fn, args))``, the child answers ``len + pickle((ok, value))``.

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


_lock = threading.Lock()
_idle: list = []           # hosts (or the starter's futures of hosts) no call holds
_busy = 0                  # hosts a call holds
_starter = None            # the thread that starts every host (see the module doc)
_starter_lock = threading.Lock()     # creating the starter (``_start`` is also called under _lock)


def _host_of(item) -> CaseHost:
    """An entry of ``_idle`` as a host (a future of one waits for its start)."""
    return item if isinstance(item, CaseHost) else item.result()


def _start():
    """A future of a new host, started by the starter thread."""
    global _starter
    with _starter_lock:
        if _starter is None:
            from concurrent.futures import ThreadPoolExecutor
            _starter = ThreadPoolExecutor(max_workers=1, thread_name_prefix="case-host-starter")
        return _starter.submit(CaseHost)


def _take() -> CaseHost:
    """An idle host that is still alive (the oldest first), else a new one."""
    global _busy
    while True:
        with _lock:
            item = _idle.pop(0) if _idle else None
            _busy += 1
        try:
            host = _host_of(item if item is not None else _start())
        except BaseException:
            with _lock:
                _busy -= 1
            raise
        if host.proc.poll() is None:
            return host
        with _lock:
            _busy -= 1
        host.close()          # it ended while idle (killed): the next one


def warm(n: int) -> int:
    """Start hosts until this process has ``n`` (idle or in a call), without waiting for
    them; returns how many were started. A host's imports then run while the worker waits
    for its cases."""
    with _lock:
        missing = max(0, n - len(_idle) - _busy)
        _idle.extend(_start() for _ in range(missing))
    return missing


def shutdown() -> None:
    """Close every idle host and stop the starter thread (tests; a worker's hosts otherwise
    end with it). Hosts in a call are their callers'; a later call starts afresh."""
    global _starter
    with _lock, _starter_lock:
        items = list(_idle)
        _idle.clear()
        starter, _starter = _starter, None
    for item in items:
        try:
            _host_of(item).close()
        except OSError:
            pass
    if starter is not None:
        starter.shutdown(wait=True)


def dask_setup(worker) -> None:
    """``dask worker --preload hil.campaign.host``: one warm host per worker thread as the
    worker starts (see the module doc)."""
    state = getattr(worker, "state", None)
    warm(int(getattr(state, "nthreads", None) or getattr(worker, "nthreads", 1) or 1))


def hosted(limit: int, fn, *args):
    """``fn(*args)`` in an idle case host of this process, which is replaced after
    ``limit`` calls (its successor started at once) and after one it died in. A host
    that dies in ``run_case`` makes that case a failed result (run_case never raises, and
    neither does this for it); for other functions ``HostDied`` is raised."""
    global _busy
    import time
    t0 = time.time()
    host = _take()
    keep = True
    try:
        return host.call(fn, *args)
    except HostDied as e:
        keep = False
        host.close()
        from hil.campaign.cases import failed_result, run_case
        if fn is run_case and len(args) > 1 and isinstance(args[0], dict):
            return {**failed_result(args[0], args[1], str(e)), "wall_s": time.time() - t0}
        raise
    finally:
        retire = keep and host.calls >= limit
        with _lock:
            _busy -= 1
            if retire:
                _idle.append(_start())      # its successor imports while the caller goes on
            elif keep:
                _idle.append(host)
        if retire:
            host.close()


def main(argv: list[str]) -> int:
    """The child: calls until its parent closes the pipe."""
    from firmware_model.rt import die_with_parent
    die_with_parent()
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # Ctrl-C is the campaign's to handle
    rd, wr = int(argv[0]), int(argv[1])
    from hil.campaign.cases import warm_up
    warm_up()          # a case's imports, before its first call is read (see the module doc)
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
