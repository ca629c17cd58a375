"""The case host of a Dask worker (hil.campaign.host): a child that runs case after case,
replaced after its limit, and a host that dies in a case making that case a failed
result while the next case gets a fresh host."""
import os
import signal
import threading
import time

import pytest

from hil.campaign import host as H


@pytest.fixture(autouse=True)
def _no_hosts_left():
    """Every test starts and ends with no idle host and no starter thread in this process."""
    H.shutdown()
    yield
    H.shutdown()


def _in_thread(fn, *args):
    """``fn(*args)`` in a thread of its own (as a Dask worker's task thread calls it)."""
    out = {}

    def target():
        try:
            out["value"] = fn(*args)
        except BaseException as e:
            out["error"] = e
    t = threading.Thread(target=target)
    t.start()
    return t, out


def test_calls_run_in_a_child_replaced_after_its_limit_and_errors_come_back():
    def calls():
        pids = [H.hosted(2, os.getpid) for _ in range(5)]
        with pytest.raises(ZeroDivisionError):
            H.hosted(10, divmod, 1, 0)                 # what the call raised, raised here
        return pids
    t, out = _in_thread(calls)
    t.join(120)
    pids = out["value"]
    assert os.getpid() not in pids
    assert pids[0] == pids[1] != pids[2] == pids[3] != pids[4], pids      # a fresh host every 2 calls


#: asked in a host (the call must pickle by reference: a builtin)
LOADED = "'hil.run.engine' in __import__('sys').modules"


def test_a_warm_host_has_a_cases_imports_before_its_first_call_and_serves_any_thread():
    class Worker:                      # what dask_setup reads of a Dask worker
        class state:
            nthreads = 2
    H.dask_setup(Worker())
    assert H.warm(2) == 0                                  # two already: none more
    assert len(_host_children_eventually(2)) == 2
    t, out = _in_thread(lambda: H.hosted(10, eval, LOADED))
    t.join(120)
    assert out["value"] is True, out           # imported by the host's start, not by the call
    first = out
    t, out = _in_thread(lambda: H.hosted(10, os.getpid))
    t.join(60)
    pid = out["value"]
    assert pid in _host_children()
    # the thread that used it has ended: the host is not ended with it, and serves this one
    assert H.hosted(10, os.getpid) in (pid, *_host_children())
    assert first["value"] is True and len(_host_children()) == 2


def _host_children_eventually(n: int) -> list[int]:
    deadline = time.monotonic() + 30
    while len(kids := _host_children()) < n and time.monotonic() < deadline:
        time.sleep(0.05)           # other processes' start: nothing to wait on but /proc
    return kids


def _ended(pid: int) -> bool:
    """The process has finished exiting: a zombie (what ``Popen.poll`` then reaps) or gone.
    Its cmdline empties earlier, while it is still exiting, when ``poll`` still sees it
    running (a call handed to it then fails: the race this test once lost)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return True


def _host_children() -> list[int]:
    found = []
    for pid in os.listdir("/proc"):
        try:
            with open(f"/proc/{pid}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == os.getpid() and b"hil.campaign.host" in cmd:
            found.append(int(pid))
    return found


def test_a_host_killed_in_a_case_makes_it_a_failed_case_and_the_next_runs_on_a_fresh_one(tmp_path):
    from hil.campaign.cases import run_case
    case = {"id": "runs/pid-23C", "step": "runs", "kind": "run", "records": "all",
            "params": {"controller": "pid", "observer": "fdesmo", "temperature_c": 23.0, "duration_s": 30.0,
                       "reference": "sine:5:1:6"}}
    t, out = _in_thread(lambda: (H.hosted(10, run_case, case, str(tmp_path / "a")),
                                 H.hosted(10, run_case, dict(case, params={**case["params"], "duration_s": 0.1}),
                                          str(tmp_path / "b"))))
    deadline = time.monotonic() + 60
    while not (tmp_path / "a").exists() and time.monotonic() < deadline:
        time.sleep(0.05)           # another process's case: nothing to wait on but its folder
    kids = _host_children()
    assert (tmp_path / "a").exists() and len(kids) == 1, kids
    os.kill(kids[0], signal.SIGKILL)          # in its 30 s case (a host killed while idle is replaced)
    t.join(180)
    first, second = out["value"]
    assert first["status"] == "failed" and first["id"] == "runs/pid-23C"
    assert "ended in the case (signal 9: killed, out of memory?)" in first["error"]
    assert first["wall_s"] >= 0
    assert second["status"] == "completed", second.get("error")
    assert second["worker"]["pid"] != kids[0]


def test_an_idle_host_that_ended_is_replaced_without_failing_the_next_call():
    H.warm(1)
    (idle,) = _host_children_eventually(1)
    os.kill(idle, signal.SIGKILL)
    deadline = time.monotonic() + 30
    while not _ended(idle) and time.monotonic() < deadline:
        time.sleep(0.05)           # its end, seen in /proc
    pid = H.hosted(10, os.getpid)
    assert pid != idle and pid in _host_children()
