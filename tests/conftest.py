import os
import socket
import threading
import time

import pytest

import hil.cli  # noqa: F401  (asks for one BLAS thread, as the `hil` command does; nothing above loads numpy)

os.environ.setdefault("CI", "1")            # rerun: no analytics in tests
os.environ["RERUN_STRICT"] = "1"            # rerun API misuse raises in tests


def vcan_available(channel: str = "vcan0") -> bool:
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return False
    try:
        s.bind((channel,))
        return True
    except OSError:
        return False
    finally:
        s.close()


#: the files that take longest, run first (a stable sort: each file's own order and the
#: others' stay as collected). Under ``-n 2 --dist loadfile`` files go to the workers in
#: collection order, so test_web.py (~90 s of tests, alphabetically last) came last and
#: the suite ended on one worker; first, the suite took 5:01 instead of 5:31 (one run each,
#: 2026-12-25; the files' times: 130, 89, 94, 73 s, the next 31 s)
SLOW_FIRST = ("test_benchmarks.py", "test_web.py", "test_live.py", "test_campaign.py")


#: A real-time run's node trips its watchdog when its bench sends nothing for 100 ms. Two
#: real-time runs at once did that (hil.run.machine now keeps them apart); under the loaded
#: suite it still happened once in 11 pairs of test files and once in a .ci/run
#: (2026-12-25: 0.15-0.16 s into a run, each time another test, no second real-time run
#: beside it; cause not found). A test that fails with the node's watchdog trip therefore
#: runs once more, from fresh fixtures (a module's quick pass too); a second trip fails it.
#: Every such rerun is listed at the end of the session: never silent.
WATCHDOG_TRIP = "node went to SAFE state at t ="


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_protocol(item, nextitem):
    from _pytest.runner import runtestprotocol
    item.ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
    reports = runtestprotocol(item, nextitem=nextitem, log=False)
    tripped = next((str(r.longrepr) for r in reports if r.failed and WATCHDOG_TRIP in str(r.longrepr)), None)
    if tripped is not None:
        line = next(ln for ln in tripped.splitlines() if WATCHDOG_TRIP in ln).strip()[:200]
        item.session._setupstate.teardown_exact(None)     # every fixture: the rerun's are fresh
        reports = runtestprotocol(item, nextitem=nextitem, log=False)
        for r in reports:
            r.user_properties.append(("rerun after a watchdog trip", line))
    for r in reports:
        item.ihook.pytest_runtest_logreport(report=r)
    item.ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
    return True


def pytest_terminal_summary(terminalreporter):
    seen = {}
    for reports in terminalreporter.stats.values():
        for r in reports:
            for k, v in getattr(r, "user_properties", ()):
                if k == "rerun after a watchdog trip":
                    seen.setdefault(r.nodeid, v)
    if seen:
        terminalreporter.section("tests run twice after a trip of the node's watchdog")
        for nodeid, line in seen.items():
            terminalreporter.line(f"{nodeid}: first run: {line}")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FIRST)))
    if vcan_available():
        return
    skip = pytest.mark.skip(reason="no SocketCAN vcan0 here (this kernel has no AF_CAN/vcan); "
                                   "run these through ../shared/vcan-vm/vcan-vm.sh")
    for item in items:
        if "vcan" in item.keywords:
            item.add_marker(skip)


def _firmware_param(name: str):
    """'c' runs where the C firmware is built; HIL_REQUIRE_C=1 (.ci/run) makes its absence an
    error instead of a skip."""
    from firmware_model.node import C_MISSING
    if name == "c" and C_MISSING and not os.environ.get("HIL_REQUIRE_C"):
        return pytest.param(name, marks=pytest.mark.skip(reason=C_MISSING))
    return name


@pytest.fixture(params=[_firmware_param("python"), _firmware_param("c")])
def firmware(request) -> str:
    """Each firmware of the node in turn (the back-to-back tests of issue 28)."""
    return request.param


@pytest.fixture
def node_cls(firmware):
    """The node class of ``firmware``."""
    from firmware_model.node import node_class
    return node_class(firmware)


def open_buses() -> dict[str, int]:
    """Buses open in this process, per interface the bench uses (virtual, hil-local, hil-ipc)."""
    import can.interfaces.virtual as v

    from hil.interfaces import ipc, local
    counts = {"virtual": sum(len(q) for q in v.channels.values()),
              "hil-local": sum(local.open_channels().values()), "hil-ipc": sum(ipc.open_channels().values())}
    return {k: n for k, n in counts.items() if n}


def child_processes() -> set[int]:
    """This process's live children (not multiprocessing's helpers, which live for the session)."""
    pids = set()
    for task in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{task}/children") as f:
                pids |= {int(x) for x in f.read().split()}
        except OSError:
            pass
    keep = set()
    for pid in pids:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read()
            with open(f"/proc/{pid}/stat") as f:
                state = f.read().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z" and b"resource_tracker" not in cmd and b"forkserver" not in cmd:
            keep.add(pid)
    return keep


@pytest.fixture(autouse=True)
def no_leaked_threads_buses_or_processes():
    """Every test closes its buses (of every interface it opened), threads and processes
    (python-can test/conftest.py habit)."""
    before_threads = {t.ident for t in threading.enumerate()}
    before_buses = open_buses()
    before_children = child_processes()
    yield
    leaked = [t for t in threading.enumerate() if t.ident not in before_threads and t.is_alive()
              and not t.daemon]
    assert not leaked, f"test leaked threads: {leaked}"
    open_now = {k: n for k, n in open_buses().items() if n > before_buses.get(k, 0)}
    assert not open_now, f"test left buses open: {open_now}"
    deadline = time.monotonic() + 5.0      # a child told to stop may take a moment to go
    while (children := child_processes() - before_children) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not children, f"test left child processes running: {sorted(children)}"


@pytest.fixture
def bus_pair():
    import uuid

    import can
    ch = f"test-{uuid.uuid4().hex[:8]}"
    a = can.Bus(interface="virtual", channel=ch, fd=True, ignore_config=True)
    b = can.Bus(interface="virtual", channel=ch, fd=True, ignore_config=True)
    yield a, b
    a.shutdown()
    b.shutdown()
