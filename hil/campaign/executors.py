"""Where a campaign's cases run: this process, local worker processes replaced as they age
(``LocalPool``), or a Dask cluster (``make_executor``)."""
from __future__ import annotations

import os
import sys
from concurrent.futures import CancelledError, ProcessPoolExecutor, as_completed
from multiprocessing import get_context

from hil.errors import ConfigError, HilError


#: Cases a local worker process runs before it is replaced by a fresh one. rerun-sdk 0.41
#: kept about 1.6 MB of native memory per recording after the stream was closed (measured:
#: 49.5 MB over 30 closed recordings, untouched by gc and malloc_trim), which over 3000
#: Monte Carlo cases grew a worker to 2.5 GB; hil.records.streams now ends those streams
#: (600 cases in one process: 13 MB, benchmarks/soak_host.py), and the replacement stays
#: as a safeguard. A fresh worker costs about 1 s, 1-2 % of 200 cases. So a campaign with
#: more cases than this also runs in a worker with --jobs 1.
#: The pool is replaced as a whole after every jobs x WORKER_CASES cases (Python 3.11's
#: own max_tasks_per_child hung here once its first workers had exited: 400 of 3000 cases
#: done, no worker left).
WORKER_CASES = 200


EXECUTOR_HELP = ("a Dask cluster: dask://HOST:PORT or Dask's own tcp://HOST:PORT or tls://HOST:PORT (TLS as "
                 "the Dask configuration sets it), or the scheduler file a cluster wrote (dask scheduler "
                 "--scheduler-file, dask-jobqueue): scheduler-file:PATH or PATH.json")


def dask_address(executor: str) -> dict:
    """``--executor`` as the arguments of ``distributed.Client``: refused (ConfigError,
    before the campaign touches its folder) unless it is one of EXECUTOR_HELP's forms."""
    from pathlib import Path
    if executor.startswith("dask://"):
        return {"address": "tcp://" + executor[len("dask://"):]}
    if executor.startswith(("tcp://", "tls://")):
        return {"address": executor}
    path = executor[len("scheduler-file:"):] if executor.startswith("scheduler-file:") else (
        executor if executor.endswith(".json") else None)
    if path is not None:
        if not Path(path).is_file():
            raise ConfigError(f"--executor {executor}: no scheduler file at {path}")
        return {"scheduler_file": path}
    raise ConfigError(f"--executor: expected {EXECUTOR_HELP}; got {executor!r}")


#: seconds between the notes while a scheduler has no worker
WAIT_NOTE_S = 15.0
#: seconds between two asks of a Dask cluster's thread count (workers come and go)
THREADS_EVERY_S = 1.0


def make_executor(jobs: int, executor: str | None, n_cases: int = 0, worker_timeout_s: float = 600.0):
    """A concurrent.futures-like executor: local processes, or a Dask cluster (None: run
    the cases in this process)."""
    if executor:
        kw = dask_address(executor)
        try:
            from distributed import Client
        except ImportError:
            raise HilError("--executor dask://: needs the 'distributed' package (pip install -e '.[dask]')") from None
        where = kw.get("address") or kw["scheduler_file"]
        try:
            client = Client(**kw, timeout=10)
        except OSError as e:
            raise HilError(f"cannot reach the Dask scheduler at {where}: {e}") from None
        except Exception as e:   # something answered, but not a Dask scheduler
            raise HilError(f"--executor {executor}: {where} did not answer as a Dask scheduler "
                           f"({type(e).__name__}: {str(e)[:120]})") from None
        # distributed's own client log prints a traceback when the scheduler goes (issue
        # 26); the campaign says that itself in one line (DaskPool.results): keep the
        # client's log to what it cannot say, for as long as the campaign's client lives
        import logging
        names = ["distributed", "distributed.client"] + [n for n in logging.root.manager.loggerDict
                                                         if n.startswith("distributed.")]
        levels = {n: logging.getLogger(n).level for n in names}     # distributed sets some of its own
        for n in names:
            logging.getLogger(n).setLevel(logging.CRITICAL)

        def close():
            try:
                client.close()
            finally:
                for n, lv in levels.items():
                    logging.getLogger(n).setLevel(lv)
        pool = DaskPool(client, where)
        try:
            pool.wait_for_workers(worker_timeout_s)
        except BaseException:
            close()
            raise
        pool.warm()
        return pool, close
    if jobs <= 1 and n_cases <= WORKER_CASES:
        return None, lambda: None
    return LocalPool(max(jobs, 1)), None


class DaskPool:
    """The cases on a Dask cluster: each a task named by its case id (the dashboard lists
    them so), a scheduler without workers said every WAIT_NOTE_S instead of a silent wait,
    and a scheduler that goes away one HilError with how to resume."""

    def __init__(self, client, where: str):
        self.client, self.where = client, where
        self._threads, self._threads_at = 1, float("-inf")     # the cluster's threads, and when asked

    def dashboard(self) -> str | None:
        try:
            return self.client.dashboard_link
        except Exception:
            return None

    def wait_for_workers(self, timeout_s: float = 600.0) -> None:
        """Until a worker has joined, saying so every WAIT_NOTE_S; refused (HilError)
        after ``timeout_s`` without one (the campaign's folder keeps what it had: the
        same command resumes)."""
        import time
        t0 = time.monotonic()
        while not self.client.scheduler_info().get("workers"):
            waited = time.monotonic() - t0
            if waited >= timeout_s:
                raise HilError(f"no Dask worker joined the scheduler at {self.where} within {timeout_s:g} s; start "
                               f"one (dask worker {self.client.scheduler.address}) and run the same command, or "
                               f"wait longer with --worker-timeout")
            print(f"campaign: the Dask scheduler at {self.where} has no worker yet ({waited:.0f} s of at most "
                  f"{timeout_s:g}); start one: dask worker {self.client.scheduler.address}", file=sys.stderr,
                  flush=True)
            try:
                self.client.wait_for_workers(1, timeout=min(WAIT_NOTE_S, max(0.1, timeout_s - waited)))
            except (TimeoutError, OSError):
                continue
            except Exception as e:
                if type(e).__name__ != "TimeoutError":
                    raise HilError(f"the Dask scheduler at {self.where}: {type(e).__name__}: {e}") from None

    def warm(self) -> None:
        """Ask every worker to start one case host per thread now, not at its first case
        (hil.campaign.host.warm): their imports run while the client checks the storage
        and hands the cases out. Not waited for; a worker started with
        ``--preload hil.campaign.host`` has its hosts already, and one that cannot is
        served when its first case comes, as without this."""
        try:
            self.client.run(_warm_hosts, wait=False)
        except Exception:
            pass

    def submit(self, fn, *args, key: str | None = None):
        import uuid
        return self.client.submit(fn, *args, pure=False,
                                  key=f"{key or getattr(fn, '__name__', 'task')}-{uuid.uuid4().hex[:8]}")

    def check_storage(self, out) -> None:
        """Every worker sees the campaign's folder ``out`` as the client does: it reads
        the probe file the client wrote there and writes one of its own (issue 26: a
        relative --out put the case folders in each worker's own working folder). A
        worker that cannot is refused in one line before any case runs."""
        import uuid
        from pathlib import Path
        token = uuid.uuid4().hex
        probe = Path(out) / PROBE
        probe.write_text(token)
        try:
            answers = self.client.run(_probe, str(out), token)
        finally:
            probe.unlink(missing_ok=True)
        bad = {w: why for w, why in answers.items() if why}
        if bad:
            w, why = next(iter(bad.items()))
            raise HilError(f"--out {out}: {len(bad)} of {len(answers)} Dask worker(s) cannot use it (e.g. {w}: {why}); "
                           f"a campaign on a cluster needs --out on storage every worker sees at the same path "
                           f"(see docs/clusters.md)")

    def threads(self) -> int:
        """The cluster's worker threads, asked at most once every THREADS_EVERY_S: the
        scheduler's ``ncores`` (a number per worker), not ``scheduler_info()``, whose
        every call has the scheduler build each worker's identity with its metrics (one
        call per finished case: the scheduler's and client's CPU on the cores the cases
        run on, and per case on a cluster of hundreds of workers)."""
        import time
        now = time.monotonic()
        if now - self._threads_at >= THREADS_EVERY_S:
            try:
                self._threads = max(1, sum(self.client.nthreads().values()))
            except Exception:
                pass           # the last count stands
            self._threads_at = now
        return self._threads

    def results(self, fn, payloads):
        """The cases' results as they finish. Each case runs in a case host of its worker
        (hil.campaign.host: a child process, replaced after WORKER_CASES cases, which
        bounds the memory rerun leaves per recording as local workers are bounded; a
        Dask worker grew from 418 to 514 MB over 20 cases in its own thread). One case
        more in flight than the cluster has threads (asked again as workers come and go):
        the next case is already submitted when one finishes."""
        from distributed import as_completed as dask_completed
        todo = list(payloads)[::-1]
        ac = dask_completed()
        inflight = 0
        try:
            while todo or inflight:
                while todo and inflight < self.threads() + 1:
                    p = todo.pop()
                    ac.add(self.submit(_hosted, WORKER_CASES, fn, *p, key=_case_key(p)))
                    inflight += 1
                f = next(ac)
                inflight -= 1
                yield f.result()
        except (OSError, CancelledError) as e:
            raise HilError(f"the Dask scheduler at {self.where} went away ({type(e).__name__}); the cases that "
                           "finished are kept: the same command resumes the campaign") from None
        except Exception as e:
            if type(e).__module__.startswith("distributed") or "Cancelled" in type(e).__name__:
                raise HilError(f"the Dask cluster at {self.where} failed ({type(e).__name__}: {str(e)[:120]}); the "
                               "cases that finished are kept: the same command resumes the campaign") from None
            raise


PROBE = ".hil-probe"


def _probe(folder: str, token: str) -> str | None:
    """On a worker: None if ``folder`` holds the client's probe (``token``) and takes a
    file of this worker's, else what is wrong."""
    import os
    from pathlib import Path
    p = Path(folder)
    try:
        if (p / PROBE).read_text() != token:
            return f"{p / PROBE} is not the client's (another folder at the same path)"
    except OSError as e:
        return f"cannot read {p / PROBE} ({e.strerror or e})"
    mine = p / f"{PROBE}-{os.getpid()}"
    try:
        mine.write_text(token)
        ok = mine.read_text() == token
        mine.unlink()
    except OSError as e:
        return f"cannot write in {p} ({e.strerror or e})"
    return None if ok else f"what it wrote in {p} read back differently"


async def _warm_hosts(dask_worker=None) -> None:
    """On a Dask worker (``client.run``, in its event loop: ``wait=False`` takes only a
    coroutine, and starting hosts does not block): one warm case host per worker thread."""
    from hil.campaign.host import dask_setup
    dask_setup(dask_worker)


def _hosted(limit: int, fn, *args):
    """``fn(*args)`` on a Dask worker, in one of its case hosts (hil.campaign.host),
    replaced after ``limit`` cases: the client's WORKER_CASES, sent with every case."""
    from hil.campaign.host import hosted
    return hosted(limit, fn, *args)


def _case_key(payload) -> str:
    """A Dask key from a case's id ("tracking/mpc-fdesmo-40C-paper-s0" -> "tracking.mpc-...")."""
    case = payload[0] if payload and isinstance(payload[0], dict) else {}
    return str(case.get("id", "case")).replace("/", ".")


class LocalPool:
    """Local worker processes, replaced by fresh ones after every ``jobs`` x WORKER_CASES
    cases (see WORKER_CASES): ``map_unordered(fn, payloads)`` yields results as they come."""

    def __init__(self, jobs: int):
        self.jobs = jobs
        self.pool = None
        self.pools = 0          # how many pools were started (tests)

    def _new(self):
        self.close()
        self.pool = ProcessPoolExecutor(max_workers=self.jobs, mp_context=get_context("spawn"),
                                        initializer=_worker_init, initargs=(os.getpid(),))
        self.pools += 1

    def map_unordered(self, fn, payloads):
        per = self.jobs * WORKER_CASES
        for i in range(0, len(payloads), per):
            if self.pool is None or i:
                self._new()
            futs = [self.pool.submit(fn, *p) for p in payloads[i:i + per]]
            for f in as_completed(futs):
                yield f.result()

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None

    def __call__(self):        # as the close() of make_executor
        self.close()


def _worker_init(parent: int) -> None:
    """A campaign's worker process: it dies with the campaign (Linux: the kernel sends it
    SIGTERM when its parent dies, so kill -9 of the campaign leaves no worker, and then no
    resource tracker, which lives as long as a worker holds its pipe), and leaves Ctrl-C to
    the campaign, which stops them."""
    import atexit
    import signal
    from firmware_model.rt import die_with_parent
    die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    atexit.register(_leave_at_once)


def _leave_at_once() -> None:
    """A worker's last exit handler (registered first, so it runs after every other one,
    rerun's flush included, and after multiprocessing's own finalizers, which run before
    the exit handlers): leave without the interpreter's teardown of numba, rerun and
    scipy, which took the campaign's pool 0.59 s to shut down, after the last case and
    in series with everything (the CLI skips it the same way, hil.cli.entry)."""
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except (OSError, ValueError, AttributeError):
            pass
    os._exit(0)


def live_submit(pool):
    """``submit(fn, *args) -> future`` on workers that are already running, or None (no
    pool, or a local pool never started: a resumed campaign with nothing left to run,
    where starting workers would cost more than the reads they would do)."""
    if pool is None:
        return None
    if isinstance(pool, LocalPool):
        return pool.pool.submit if pool.pool is not None else None
    if isinstance(pool, DaskPool):     # in the case hosts, which have rerun loaded (the workers need not)
        return lambda fn, *args: pool.submit(_hosted, WORKER_CASES, fn, *args, key=getattr(fn, "__name__", None))
    return pool.submit


def results_of(pool, fn, payloads):
    """The results of ``fn(*payload)`` for every payload on ``pool``, as they finish."""
    if isinstance(pool, LocalPool):
        return pool.map_unordered(fn, payloads)
    if isinstance(pool, DaskPool):
        return pool.results(fn, payloads)
    return (f.result() for f in as_completed([pool.submit(fn, *p) for p in payloads]))
