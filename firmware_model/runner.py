"""The node as its own process: one thread for the frames, the sample clock and the
simulation channel (what ``hil node`` runs; ``hil run --realtime`` starts it itself).

Lock-step clock: frames are handled as they arrive (one sample per BENCH_CMD); between
frames the simulation channel is served and the wall-clock watchdog is checked
(``VirtualNode.poll``).

Real-time clock, paced like a board's timer: the node waits for the next sample instant
serving the simulation channel, until ``SPIN_S`` before the instant; then it spins on the
clock, and at the instant it takes every command that came since the last sample (the
newest is held, as a DAC register latched at the sample) and samples
(``VirtualNode.tick``). The bus is not watched while waiting: a command is needed at the
instant, not before, and a node that polls or sleeps on its socket makes every send of the
bench pay for its wake-up (sendto took 21-24 µs at the median against 7-12 µs to a
receiver that is not waiting on the socket). The sleep is
not trusted for the last ``SPIN_S`` because a wake-up here overshoots by about 40 µs at
the median and 220-280 µs at the 99th percentile (measured with 1 ns timer slack).
Measured against a bare echo (bench on the other CPU): a 150 µs spin left the ticks'
lateness at p99 185-213 µs and 54-140 misses per 10^4; 300 µs gave p99 15-107 µs and 36-55
misses, for 75 % of one CPU. The node is the board's clock: ``SPIN_S`` = 300 µs. A tick
that comes late is done at once and the next one keeps the original schedule, so the
sample number stays wall time / 0.4 ms; only if the node falls more than ``SLIP_S``
behind (the process was descheduled for that long) does it re-base, and the instants it
jumped over are counted as clock slips (NODE_STATUS ClockSlips). The simulation channel is
served while waiting and, however far behind the node runs, at least every 25 ticks.
A node that cannot keep up at all (an overloaded or emulated machine, where one tick takes
longer than a period) would never sleep, and under SCHED_FIFO it would starve the bench on
its CPU; so after ``BUSY_S`` without a sleep it sleeps ``YIELD_S`` (the instants it misses
then are clock slips, counted like any other). The lateness of every
tick is kept as a histogram (``timer_report``), reported through the simulation channel.
"""
from __future__ import annotations

import select
import time

import numpy as np

from .node import VirtualNode, node_class
from .params import NodeConfig

SPIN_S = 300e-6
SLIP_S = 0.050
BUSY_S = 0.020    # longest the node runs without sleeping (see _run_realtime)
YIELD_S = 0.001
_HIST_US = 20000   # lateness histogram: 1 µs bins up to 20 ms (later ticks go to the last bin)


def warm_up(config: NodeConfig | None = None) -> None:
    """Run a throw-away node for a few samples, so every compiled kernel of the sample path
    is loaded (from numba's cache; compiled on a fresh install) before the clock starts: a
    first call can take longer than the node's 100 ms watchdog."""
    from . import protocol as P
    node = VirtualNode(None, config=config, seed=0, clock="realtime")
    node.boot()
    node.state = P.STATE_RUNNING
    node.enable = 0x7E
    node.codes[:] = 1000
    for _ in range(3):
        node.cmd_fresh = True
        node.tick()


class NodeRunner:
    """Owns the bus and the current VirtualNode; ``reset`` builds a fresh one (the
    simulation channel's ``reset``), ``run()`` serves until ``stop()``."""

    def __init__(self, bus, *, seed: int = 0, clock: str = "lockstep", temperature_c: float = 22.0,
                 config: NodeConfig | None = None, hygiene: dict | None = None, spin_s: float = SPIN_S,
                 firmware: str | None = None):
        self.bus = bus
        self.node_class = node_class(firmware)
        self.spin_s = spin_s
        self.config = config
        self.server = None
        self.hygiene = hygiene or {}
        self._stop = False
        try:
            self._fd = bus.fileno()
        except (NotImplementedError, AttributeError, OSError):
            self._fd = None
        self.node: VirtualNode
        self.reset(seed=seed, clock=clock, temperature_c=temperature_c)

    def reset(self, *, seed: int = 0, clock: str = "lockstep", temperature_c: float = 22.0) -> None:
        if clock == "realtime":
            warm_up(self.config)
        self.node = self.node_class(self.bus, config=self.config, seed=seed, clock=clock, temperature_c=temperature_c)
        self.node.boot()
        self._hist = np.zeros(_HIST_US + 1, dtype=np.int64)
        self._ticks = 0
        self.node.timer_report = self.timer_report

    def sim(self):
        return self.node.sim()

    def stop(self) -> None:
        self._stop = True

    def timer_report(self) -> dict:
        """The real-time clock's own figures: ticks, their lateness (p50/p99/max µs) and
        clock slips; and the process's real-time hygiene."""
        n = int(self._hist.sum())
        out = {"ticks": n, "clock_slips": self.node.clock_slips, "hygiene": self.hygiene}
        if n:
            c = np.cumsum(self._hist)
            out["lateness_us"] = {"p50": int(np.searchsorted(c, 0.5 * n)), "p99": int(np.searchsorted(c, 0.99 * n)),
                                  "max": int(np.flatnonzero(self._hist)[-1])}
            out["late_over_100us"] = int(self._hist[100:].sum())
        return out

    # -- serving ----------------------------------------------------------------------
    def run(self) -> None:
        while not self._stop:
            if self.node.clock == "realtime":
                self._run_realtime()
            else:
                self._run_lockstep()

    def _drain(self) -> None:
        recv, handle = self.bus.recv, self.node.handle
        msg = recv(0.0)
        while msg is not None:
            handle(msg)
            msg = recv(0.0)

    def _wait(self, timeout: float) -> None:
        """Handle frames and simulation requests for up to ``timeout`` s."""
        server = self.server
        if self._fd is not None:
            fds = [self._fd] if server is None else [self._fd, server.fileno()]
            try:
                ready, _, _ = select.select(fds, [], [], max(timeout, 0.0))
            except InterruptedError:
                ready = []
            if self._fd in ready:
                self._drain()
            if server is not None and len(ready) and server.fileno() in ready:
                server.poll(0.0)
        else:   # a bus without a descriptor: poll it and the channel in short turns
            msg = self.bus.recv(min(max(timeout, 0.0), 0.002))
            if msg is not None:
                self.node.handle(msg)
                self._drain()
            if server is not None:
                server.poll(0.0)

    def _run_lockstep(self) -> None:
        node = self.node
        while not self._stop and self.node is node:
            self._wait(0.05)
            node.poll()

    def _sleep(self, timeout: float) -> None:
        """Real time, between samples: serve the simulation channel for up to ``timeout`` s.
        The bus is not watched here (see the module doc). ``select.select`` on the channel's
        descriptor, not its selector's own wait: epoll rounds a timeout up to whole
        milliseconds, which made every tick about a period late."""
        server = self.server
        if server is None:
            if timeout > 0:
                time.sleep(timeout)
            return
        try:
            ready, _, _ = select.select([server.fileno()], [], [], max(timeout, 0.0))
        except InterruptedError:
            ready = []
        if ready:
            server.poll(0.0)

    def _run_realtime(self) -> None:
        node = self.node
        ts = node.el.ts
        perf = time.perf_counter
        hist = self._hist
        nxt = perf() + ts
        slept = perf()
        while not self._stop and self.node is node:
            left = nxt - perf()
            spin = self.spin_s
            if left > spin:
                slept = perf()
            elif perf() - slept > BUSY_S:
                time.sleep(YIELD_S)   # behind for 20 ms: let the rest of the machine run
                slept = perf()
            while left > spin:
                self._sleep(left - spin)
                if self.node is not node or self._stop:
                    return
                left = nxt - perf()
            recv, handle = self.bus.recv, node.handle
            while perf() < nxt:       # the last SPIN_S: on the clock, taking what comes
                msg = recv(0.0)
                if msg is not None:
                    handle(msg)
            self._drain()             # every command that came since the last sample: the newest is held
            late_us = int((perf() - nxt) * 1e6)
            node.tick()
            hist[min(late_us, _HIST_US)] += 1
            if node.sample % 25 == 0 and self.server is not None:
                self.server.poll(0.0)   # served at least every 10 ms, however far behind the clock is
                if self.node is not node:
                    return
            nxt += ts
            behind = perf() - nxt
            if behind > SLIP_S:
                jumped = int(behind / ts)
                nxt += jumped * ts
                node.clock_slips += jumped
