"""The two clocks around the period (hil.run.period), as objects: each owns what differs
between them, so the run never asks which one it has.

===================== ============================== ==============================
                      ``Lockstep``                   ``Realtime``
===================== ============================== ==============================
the node              in this process, pumped after  ``hil node --clock realtime``,
                      each command (``hil-local``)   a child process (``hil-ipc``)
records writer        between periods, here          a process of its own, fed from
                      (hil.records.writer)           shared memory (records.process)
machine               shared                         claimed, one real-time run at a
                                                     time (hil.run.machine)
hygiene               none                           SCHED_FIFO, CPUs, timer slack, gc
node watchdog         25 periods (10 ms)             250 periods (100 ms)
time base             sample time                    bus time from the first reading
misses                none (the node waits)          deadline misses, in the verdict
===================== ============================== ==============================

Lock-step loop (``lockstep``): the node advances one sample per BENCH_CMD. After each
command the in-process node is pumped, and the bench takes every reading that came back.
It answers the newest reading whose echoed counter is its latest command (an older echo
means a reading the node produced for an extra frame -- a duplicated command -- and the
answer to the latest command is still to come: wait for it). When no reading comes
(pumped: none came back; a node in another process: none within ``answer_timeout_s``),
the command for the next sample is the fallback (hold or ramp) -- a lost command or a
lost reading costs one sample, not the run. The run ends when the node's sample ``n - 1``
is answered (or, if commands keep getting lost, after ``2 n`` commands); the node is gone
when no reading comes for ``node_timeout_s`` of wall time or of sample time (that many
seconds' worth of fallback commands), and then the run fails (BusTimeoutError), after STOP.

Real-time loop (``realtime``): the node samples on its own clock. The bench waits for a
reading until 1.5 periods after the last one: blocked until ``SPIN_S`` before the next
reading is due, then polling, because a blocked process's wake-up was most of the round
trip on the machines measured (docs/performance.md: what each choice gained). It takes
every reading that came, steps the controller through each in order and answers the
newest (older ones are skipped: their answer would come too late), taking at most
``MAX_BATCH`` frames before it answers, so that a bench that cannot keep up still feeds the
node's watchdog. Without a reading for 1.5 periods it sends the fallback command for the
sample the node is at by now, once a period, until readings come back or
``node_timeout_s`` passes; meanwhile it blocks between the fallbacks instead of polling: a
node that has gone silent has no reading due, and a bench polling at SCHED_FIFO held its
CPU for as long as the node was silent (all of a CPU, user + system, with its node
stopped for 2 s; 17 % blocking, 2026-12-25), which starved anything else pinned there --
beside a second real-time run, that run's bench answered 10 of 264 readings in 5.7 s and
its node's watchdog tripped (also hil.run.machine). The run ends with the reading of its
last sample (or a later one).

Both: the periodic work (stop request, records, progress) runs every ``PERIODIC`` periods
behind one comparison; on the real-time clock the records only publish how far the trace
is filled (a writer process does the writing), so the period does only control.
"""
from __future__ import annotations

import time

from firmware_model import protocol as P

from hil.errors import BusTimeoutError, ConfigError, NodeStateError
from hil.run.link import LockstepTime, RealtimeTime

PERIODIC = 256
SPIN_S = 300e-6
MAX_BATCH = 32    # real time: frames taken off the bus before the newest reading is answered


def _first_running(period, vs: list) -> list:
    """Drop readings from before the node started; the first running one is sample 0."""
    if period.sample0 is None:
        for i, v in enumerate(vs):
            if v[1] == P.STATE_RUNNING:
                period.sample0 = v[5]
                return vs[i:]
        return []
    return vs


def _through(period, vs: list):
    """Step the period through every reading in order; (sample index, reading, position in
    ``vs``) of the newest one that brought a new sample, or None. The others are skipped:
    not answered (counted)."""
    newest = None
    reading = period.reading
    for i, v in enumerate(vs):
        k = reading(v)
        if k is not None:
            if newest is not None:
                period.stats.skipped += 1
            newest = (k, v, i)
    return newest


def _check_state(period, v: tuple, k: int, ts: float) -> None:
    """Stop the run at a reading that says the node is SAFE. That reading was taken and
    stepped through (it is one of the readings) but is never answered: it counts as
    skipped, so answered + skipped = readings holds for a run the node stopped too (it
    was one short: 44 + 7 of 52 on hil-ipc with the node's watchdog tripped)."""
    if v[1] == P.STATE_SAFE:
        period.stats.skipped += 1
        raise NodeStateError(f"node went to SAFE state at t = {k * ts:.4f} s (watchdog or fault); the run stops, "
                             "records so far are kept")


def lockstep(period, link, *, n: int, node_timeout_s: float, answer_timeout_s: float, periodic,
             restart) -> None:
    ts = link.ts
    pumped = link.pump is not None
    take = link.take
    last_rx = time.monotonic()
    rx_period = 0
    gone_periods = int(node_timeout_s / ts)
    next_check = PERIODIC
    while True:
        vs = take(answer_timeout_s, period.sample0)
        if period.sample0 is None:
            vs = _first_running(period, vs)
        newest = _through(period, vs)
        if period.past_end:
            if newest is not None:
                period.stats.skipped += 1   # taken with a reading past the end: the run is over, not answered
            return
        if newest is not None:
            k, v, _ = newest
            last_rx = time.monotonic()
            rx_period = link.periods
            if v[0] != period.counter and k and not pumped:
                continue   # an extra reading (a duplicated command): the answer to our latest comes next
            _check_state(period, v, k, ts)
            link.time.now = k * ts
            link.send(period.command(k), k * ts)
            if k + 1 >= n or link.periods >= 2 * n:
                return
        else:
            if period.sample0 is not None:
                if time.monotonic() - last_rx > node_timeout_s or link.periods - rx_period > gone_periods:
                    raise link.silent_error(node_timeout_s, " (of wall or of sample time)")
                j = period.next_index()
                if j >= n or link.periods >= 2 * n:
                    return
                link.time.now = j * ts
                link.send(period.fallback(j), j * ts)
            elif time.monotonic() - last_rx > node_timeout_s:
                raise BusTimeoutError(f"no NODE_SENSOR frame (id 0x{P.ID_SENSOR:03x}) from the node within "
                                      f"{node_timeout_s:g} s on {link.bus.channel_info}; is the node running on this "
                                      "bus?")
            else:
                restart()   # the START request may have been lost: ask again
        if link.periods >= next_check:
            next_check = link.periods + PERIODIC
            if periodic(period.k):
                return


def realtime(period, link, *, n: int, node_timeout_s: float, periodic, latency, latency_frame=None,
             restart) -> None:
    ts = link.ts
    perf = time.perf_counter
    wall = time.time
    take = link.take
    after = link.after
    wait_first = max(node_timeout_s, 1.0)
    last_rx = None
    next_kick = None
    next_check = PERIODIC
    answered = 0
    t_start = last_start = perf()
    while True:
        now = perf()
        if last_rx is None:
            due = None
            timeout = 0.02 if period.sample0 is None else wait_first
            spin = 0.0
        else:
            due = next_kick if next_kick is not None else last_rx + 1.5 * ts
            timeout = max(due - now, 0.0)
            # poll from SPIN_S before the reading is due; overdue (kicking): block (module doc)
            spin = 0.0 if next_kick is not None else timeout - max(last_rx + ts - SPIN_S - now, 0.0)
        vs = take(timeout, period.sample0, spin, MAX_BATCH)
        t_rx = perf()
        if period.sample0 is None:
            vs = _first_running(period, vs)
            if not vs:
                after()
                if t_rx - t_start > wait_first:
                    raise BusTimeoutError(f"no NODE_SENSOR frame (id 0x{P.ID_SENSOR:03x}) of a running node "
                                          f"within {wait_first:g} s on {link.bus.channel_info}; is the node running?")
                if t_rx - last_start > 0.1:
                    restart()   # the START request may have been lost: ask again
                    last_start = t_rx
                continue
        newest = _through(period, vs)
        if period.past_end:
            if newest is not None:
                period.stats.skipped += 1   # taken with a reading past the end: the run is over, not answered
            after()
            return
        if newest is not None:
            k, v, i = newest
            _check_state(period, v, k, ts)
            link.send(period.command(k), 0.0)
            latency[k] = perf() - t_rx
            if latency_frame is not None:
                age = wall() - link.stamps[len(link.stamps) - len(vs) + i]
                if 0.0 <= age < 60.0:        # a bus clock that is not wall time (an adapter's own) says nothing
                    latency_frame[k] = age
            last_rx, next_kick = t_rx, None
            answered += 1
            after()
            if k + 1 >= n:
                return
        elif last_rx is not None:
            after()
            if t_rx < due:
                continue     # only frames that brought no new sample: the reading is not late yet
            if t_rx - last_rx > node_timeout_s:
                raise link.silent_error(node_timeout_s)
            j = min(period.k + int((t_rx - last_rx) / ts), n - 1)   # the sample the node is at by now
            link.send(period.fallback(j), 0.0)
            next_kick = t_rx + ts
        else:
            after()
        if answered >= next_check:
            next_check = answered + PERIODIC
            if periodic(period.k):
                return


# -- the clocks as objects ------------------------------------------------------------------

class Lockstep:
    """The lock-step clock (module doc)."""

    name = "lockstep"
    default_bus = "hil-local"
    watchdog_periods = 25
    misses_are_deadlines = False
    time_base_note = "sample time (sample index / 2.5 kHz from the run's start)"

    def time_base(self, ts: float) -> LockstepTime:
        return LockstepTime(ts)

    def check(self, cfg, spec) -> None:
        """Refusals of this clock (hil.run.prepare makes them, so a check refuses what a run does)."""

    def records(self, out, n: int, ts: float, kw: dict, cfg):
        from hil.records.trace import Trace
        from hil.records.writer import LocalRecords
        return LocalRecords(out, Trace(n, ts), **kw)

    def place_node(self, cfg, spec, warm_up):
        from hil.run.nodes import InProcessNode
        return InProcessNode(spec, seed=cfg.seed, temperature_c=cfg.temperature_c, plant=cfg.plant,
                             firmware=cfg.firmware)

    def hygiene(self, cfg):
        return None

    def claim_machine(self, who: dict, say, stopped):
        """A lock-step run claims nothing (no deadlines; hil.run.machine)."""
        return None

    def loop(self, period, link, *, cfg, n: int, trace, periodic, restart) -> None:
        lockstep(period, link, n=n, node_timeout_s=cfg.node_timeout_s, answer_timeout_s=cfg.answer_timeout_s,
                 periodic=periodic, restart=restart)


class Realtime:
    """The real-time clock (module doc)."""

    name = "realtime"
    default_bus = "hil-ipc"
    watchdog_periods = 250
    misses_are_deadlines = True
    time_base_note = "receive time, seconds from the first reading"

    def time_base(self, ts: float) -> RealtimeTime:
        return RealtimeTime(ts)

    def check(self, cfg, spec) -> None:
        if cfg.node == "inprocess" and spec.is_virtual:
            raise ConfigError(f"--bus {cfg.bus or self.default_bus} with --realtime: the real-time node runs in a "
                              "process of its own, which an in-process bus cannot reach; expected hil-ipc (the "
                              "default), socketcan:CHANNEL or another bus between processes", field="bus")
        if cfg.node == "inprocess" and cfg.plant:
            raise ConfigError("plant: overrides of the node's plant need the lock-step clock (the real-time node "
                              "runs in a process of its own with the default plant)", field="plant")
        if cfg.warmup_s > 0:
            raise ConfigError(f"--warmup: fast-forwarding needs the lock-step clock, got {cfg.warmup_s:g} s with "
                              "--realtime", field="warmup_s")

    def records(self, out, n: int, ts: float, kw: dict, cfg):
        from firmware_model.rt import machine_cpus
        from hil.records.process import RecordProcess
        cpus = machine_cpus()
        return RecordProcess(out, n, ts, kw,
                             cpu=cpus[-1] if cfg.pin_cpus and len(cpus) >= 2 else None)

    def place_node(self, cfg, spec, warm_up):
        """``hil node --clock realtime`` as a child process; ``warm_up()`` runs while it
        starts (the period's compiled kernels, loaded before the clock starts)."""
        from firmware_model.rt import machine_cpus
        from hil.run.nodes import NodeProcess
        cpus = machine_cpus()
        node = NodeProcess(spec, clock="realtime", temperature_c=cfg.temperature_c, firmware=cfg.firmware,
                           rt_priority=60 if cfg.sched == "fifo" else None,
                           cpu=cpus[-1] if cfg.pin_cpus and len(cpus) >= 2 else None)
        warm_up()
        try:
            node.wait_ready()
        except BaseException:
            node.close()
            raise
        node.sim.reset(seed=cfg.seed, clock="realtime", temperature_c=cfg.temperature_c)
        return node

    def claim_machine(self, who: dict, say, stopped):
        """The machine's real-time claim, waited for (hil.run.machine): held until the run's
        node has stopped."""
        from hil.run.machine import MachineClaim
        claim = MachineClaim(who, say=say, stopped=stopped)
        claim.acquire()
        return claim

    def hygiene(self, cfg):
        from firmware_model.rt import Hygiene, machine_cpus
        cpus = machine_cpus()
        return Hygiene(fifo=cfg.sched == "fifo", priority=50, cpus=[cpus[0]] if cfg.pin_cpus and len(cpus) >= 2
                       else None)

    def loop(self, period, link, *, cfg, n: int, trace, periodic, restart) -> None:
        realtime(period, link, n=n, node_timeout_s=cfg.node_timeout_s, periodic=periodic, latency=trace.latency,
                 latency_frame=trace.frame_latency, restart=restart)


CLOCKS = {"lockstep": Lockstep(), "realtime": Realtime()}


def clock_of(name: str):
    return CLOCKS[name]
