import os
import socket
import threading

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


def pytest_collection_modifyitems(config, items):
    if vcan_available():
        return
    skip = pytest.mark.skip(reason="no SocketCAN vcan0 here (this kernel has no AF_CAN/vcan); "
                                   "run these through ../shared/vcan-vm/vcan-vm.sh")
    for item in items:
        if "vcan" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def no_leaked_threads_or_buses():
    """Every test closes its buses and threads (python-can test/conftest.py habit)."""
    import can.interfaces.virtual as v
    before_threads = {t.ident for t in threading.enumerate()}
    before_channels = {k: len(q) for k, q in v.channels.items()}
    yield
    leaked = [t for t in threading.enumerate() if t.ident not in before_threads and t.is_alive()
              and not t.daemon]
    assert not leaked, f"test leaked threads: {leaked}"
    open_now = {k: len(q) for k, q in v.channels.items() if len(q) > before_channels.get(k, 0)}
    assert not open_now, f"test left virtual buses open: {open_now}"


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
