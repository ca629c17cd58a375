"""What one frame exchange costs on each transport the bench can use, measured in one run.

* In one process (the lock-step bench and its in-process node): a BENCH_CMD-sized
  frame one way and a NODE_SENSOR-sized frame back, on python-can's ``virtual`` and on
  this project's ``hil-local``. Figure: exchanges per second and µs per exchange.
* Between two processes (the real-time node in its own process): a round trip to an echo
  process that answers every frame at once, on ``hil-ipc`` and on python-can's
  ``udp_multicast``. Figures: round-trip time p50/p99/max and CPU per round trip.

    .venv/bin/python benchmarks/bench_transport.py [--exchanges 20000] [--round-trips 5000]
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import figures, quick, table  # noqa: E402

import can  # noqa: E402
import numpy as np  # noqa: E402

CMD = can.Message(arbitration_id=0x100, data=bytes(20), is_fd=True, bitrate_switch=True, is_extended_id=False)
SENSOR = can.Message(arbitration_id=0x101, data=bytes(12), is_fd=True, bitrate_switch=True, is_extended_id=False)


def in_process(interface: str, n: int) -> float:
    ch = f"bench-{uuid.uuid4().hex[:6]}"
    a = can.Bus(interface=interface, channel=ch, fd=True, ignore_config=True)
    b = can.Bus(interface=interface, channel=ch, fd=True, ignore_config=True)
    try:
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(n):
                a.send(CMD)
                b.recv(0.0)
                b.send(SENSOR)
                a.recv(0.0)
            best = min(best, (time.perf_counter() - t0) / n)
        return best
    finally:
        a.shutdown()
        b.shutdown()


def _echo(interface: str, channel: str, ready, n: int) -> None:
    bus = can.Bus(interface=interface, channel=channel, fd=True, ignore_config=True, **_extra(interface))
    ready.set()
    answered = 0
    try:
        while answered < n:
            m = bus.recv(2.0)
            if m is None:
                break
            if m.arbitration_id == 0x100:
                bus.send(SENSOR)
                answered += 1
    finally:
        bus.shutdown()


def _extra(interface: str) -> dict:
    return {"receive_own_messages": False} if interface == "udp_multicast" else {}


def round_trips(interface: str, channel: str, n: int) -> dict:
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    p = ctx.Process(target=_echo, args=(interface, channel, ready, n + 200), daemon=True)
    p.start()
    ready.wait(30)
    bus = can.Bus(interface=interface, channel=channel, fd=True, ignore_config=True, **_extra(interface))
    rtt = np.zeros(n)
    lost = 0
    try:
        time.sleep(0.2)
        for _ in range(200):   # warm-up
            bus.send(CMD)
            _await(bus)
        c0 = time.process_time()
        for i in range(n):
            t0 = time.perf_counter()
            bus.send(CMD)
            if not _await(bus):
                lost += 1
            rtt[i] = time.perf_counter() - t0
        cpu = (time.process_time() - c0) / n
    finally:
        bus.shutdown()
        p.join(5)
        if p.is_alive():
            p.terminate()
    us = np.sort(rtt) * 1e6
    return {"p50": us[n // 2], "p99": us[int(0.99 * n)], "max": us[-1], "cpu": cpu * 1e6, "lost": lost}


def _await(bus) -> bool:
    while True:
        m = bus.recv(1.0)
        if m is None:
            return False
        if m.arbitration_id == 0x101:
            return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exchanges", type=int, default=quick(20000, 2000))
    ap.add_argument("--round-trips", type=int, default=quick(5000, 300))
    a = ap.parse_args()
    rows = []
    local = {i: in_process(i, a.exchanges) for i in ("virtual", "hil-local")}
    for i, t in local.items():
        rows.append([f"{i} (in process)", f"{1 / t:,.0f} exchanges/s", f"{t * 1e6:.2f} µs", "", "",
                     f"{t / local['virtual']:.2f}"])
    cross = {}
    for i, ch in (("hil-ipc", f"bench-{uuid.uuid4().hex[:6]}"), ("udp_multicast", "239.74.163.2")):
        try:
            cross[i] = round_trips(i, ch, a.round_trips)
        except Exception as e:  # an interface this machine cannot open
            rows.append([f"{i} (2 processes)", f"not measured: {type(e).__name__}: {e}", "", "", "", ""])
    ref = cross.get("udp_multicast")
    for i, r in cross.items():
        rows.append([f"{i} (2 processes)", f"round trip p50 {r['p50']:.0f} µs", f"p99 {r['p99']:.0f} µs",
                     f"max {r['max']:.0f} µs", f"{r['cpu']:.1f} µs CPU/trip, {r['lost']} lost",
                     f"{r['p50'] / ref['p50']:.2f}" if ref else ""])
    print(table(rows, ["transport", "figure", "", "", "", "vs python-can's"]))
    print("\nin process: one 20-byte frame out and one 12-byte frame back, best of 3 runs; ratio against python-can's "
          "virtual bus. Two processes: round trip to an echo process (the bench's send to its receive of the "
          "answer), CPU of the sending process per trip; ratio of the p50 against python-can's udp_multicast.")
    rows = [{"figure": "hil-local exchange (in process)", "value": local["hil-local"] * 1e6, "unit": "µs"},
            {"figure": "hil-local / python-can virtual, per exchange", "value": local["hil-local"] / local["virtual"],
             "unit": "x"}]
    if "hil-ipc" in cross:
        rows += [{"figure": "hil-ipc round trip p50 (2 processes)", "value": cross["hil-ipc"]["p50"], "unit": "µs"},
                 {"figure": "hil-ipc round trip p99 (2 processes)", "value": cross["hil-ipc"]["p99"], "unit": "µs"}]
    figures("transport", rows)


if __name__ == "__main__":
    os.environ.setdefault("CI", "1")
    main()
