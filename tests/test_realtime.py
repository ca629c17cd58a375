"""The real-time clock: the node in a process of its own on hil-ipc, the records written by a
writer process. No assertion here depends on how fast the machine is: only on what the
records and counts must say whatever the timing was (issue 12)."""
import json
import os
import signal
import threading
import time

import can
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hil.run import period as period_mod
from hil.run.link import LockstepTime
from hil.run import Run, RunConfig
from hil.records.readback import bus_frames, rrd_events, rrd_series


def rt(tmp_path, **kw):
    base = dict(clock="realtime", controller="pid", reference="sine:5:2:6", duration_s=0.4, faults=[],
                out=str(tmp_path), progress=False, max_miss_rate=1.0)
    base.update(kw)
    r = Run(RunConfig(**base))
    return r, r.execute()


def _gone(proc, timeout=5.0) -> bool:
    t = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < t:
        time.sleep(0.05)
    return proc.poll() is not None


def test_every_sample_is_answered_skipped_or_lost_and_the_records_agree(tmp_path):
    r, m = rt(tmp_path)
    assert m["status"] == "completed", m["error"]
    n = m["timing"]["steps"]
    link = m["link"]
    assert n == 1000
    assert link["readings"] + link["lost"] == n, link            # every sample: a reading, or bridged
    assert m["timing"]["answered"] + link["skipped"] == link["readings"]
    frames = bus_frames(tmp_path / "bus.blf")
    assert len(frames["BENCH_CMD"]) == m["timing"]["answered"] + link["blind"] - link["send_errors"]
    # the node's own counts reach metrics.json (the ground truth and its NODE_STATUS)
    node = m["node"]
    assert node["late_commands"] is not None and node["clock_slips"] is not None
    assert node["timer"]["ticks"] >= n and set(node["timer"]["lateness_us"]) == {"p50", "p99", "max"}
    assert m["timing"]["deadline_misses"] == link["not_applied"]
    assert m["timing"]["hygiene"]["bench"]["gc"] == "frozen and off during the loop"
    # the recording has a timing track: latency where answered, NaN where not; misses as 0/1
    s = rrd_series(tmp_path / "run.rrd")
    t_lat, lat = s["/timing/latency_us"]
    assert len(t_lat) == n and np.isfinite(lat).sum() == m["timing"]["answered"]
    assert s["/timing/missed"][1].sum() == m["timing"]["deadline_misses"]
    # the bus log is on the run's clock: the receive time from the first reading
    t_s = [f["_t"] for f in frames["NODE_SENSOR"] if f["State"] == 2]
    assert t_s[0] == 0.0 and np.all(np.diff(t_s) >= 0)        # the first reading is the origin
    # ... and dated with the run's wall-clock start, as the lock-step log (issue 24: the
    # real-time records process wrote it with python-can's writer, which dated it 1970)
    import datetime
    started = datetime.datetime.fromisoformat(m["run"]["started_at"].replace("Z", "+00:00")).timestamp()
    assert abs(can.BLFReader(str(tmp_path / "bus.blf")).start_timestamp - started) < 30.0


def test_a_real_time_breakdown_happens_and_is_scored_at_its_run_time(tmp_path):
    # the node process samples for a second or more before the run starts; fault times
    # were counted from its boot, so "3@0.2" broke the layer at once and was scored later
    r, m = rt(tmp_path, faults=["3@0.2"])
    assert m["status"] == "completed", m["error"]
    (f,) = m["faults"]
    assert f["layer"] == 3 and f["t_fault_s"] == pytest.approx(0.2, abs=1.5 / 2500)
    assert any(e[0] == pytest.approx(f["t_fault_s"]) and "breakdown of layer 3" in e[2]
               for e in rrd_events(tmp_path / "run.rrd"))


def test_skipped_samples_are_recorded_as_what_the_node_held_never_as_zero_volts(tmp_path, monkeypatch):
    # stall the bench on a few samples so that the node holds its previous command there
    orig = period_mod.Period.reading
    stalls = {300, 301, 302, 600}

    def slow(self, v):
        k = orig(self, v)
        if k in stalls:
            time.sleep(0.003)     # 7 periods
        return k
    monkeypatch.setattr(period_mod.Period, "reading", slow)
    r, m = rt(tmp_path, reference="sine:2:3:5")       # every operational channel well above 0 V
    assert m["status"] == "completed", m["error"]
    tr = r.trace
    n = m["timing"]["steps"]
    ch = tr.volts[250:n - 1, 1:7]                         # after the integrator's first 0.1 s
    assert m["link"]["skipped"] + m["timing"]["deadline_misses"] > 0     # the stall did cost samples
    known = np.isfinite(ch)
    assert np.all(ch[known] > 10.0)                      # never 0 V: what the node held, or a gap (NaN)
    # the record is what the node reports it held: each reading's echoed counter names the
    # BENCH_CMD (in the bus log) that was held over the period before it; its Ch2 is the record's
    import can
    from firmware_model import protocol as P
    cmd_t, sen_t = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS), P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS)
    last_by_counter, checked, sample0 = {}, 0, None
    for f in can.LogReader(str(tmp_path / "bus.blf")):
        if f.arbitration_id == P.ID_CMD:
            c = cmd_t.unpack(bytes(f.data))
            last_by_counter[c[0]] = r.cal.code_to_volts(c[3])          # Ch2's DAC code -> volts
        elif f.arbitration_id == P.ID_SENSOR:
            v = sen_t.unpack(bytes(f.data))
            if v[1] != P.STATE_RUNNING:
                continue
            sample0 = v[5] if sample0 is None else sample0
            k = v[5] - sample0
            if 1 <= k < n and v[0] in last_by_counter:
                assert tr.volts[k - 1, 1] == pytest.approx(last_by_counter[v[0]], abs=2e-3), k
                checked += 1
    assert checked > 0.9 * n
    s = rrd_series(tmp_path / "run.rrd")["/voltages/ch2"][1][250:]
    assert np.all((s > 10.0) | np.isnan(s))
    ev = [e[2] for e in rrd_events(tmp_path / "run.rrd")]
    if m["timing"]["deadline_misses"]:
        assert any("not held in time" in e for e in ev)   # each burst of misses is an event


def test_the_verdict_fails_a_run_with_an_injected_stall(tmp_path, monkeypatch):
    orig = period_mod.Period.reading

    def stall(self, v):
        k = orig(self, v)
        if k == 400:
            time.sleep(0.06)      # 150 periods: the node holds the command and counts them late
        return k
    monkeypatch.setattr(period_mod.Period, "reading", stall)
    r, m = rt(tmp_path, max_miss_rate=0.01, watchdog_periods=255)
    assert m["status"] == "completed", m["error"]
    v = m["verdict"]
    assert not v["passed"] and v["failed"] == ["deadline miss rate"]
    chk = next(c for c in v["checks"] if c["name"] == "deadline miss rate")
    assert chk["value"] > 0.01 and chk["limit"] == 0.01
    from hil.commands.run import summary
    text = summary(m, str(tmp_path))
    assert "verdict: FAIL" in text and "deadline miss rate" in text


def test_the_node_and_writer_processes_end_with_the_run_also_on_failure_and_ctrl_c(tmp_path, monkeypatch):
    r, m = rt(tmp_path / "ok", duration_s=0.1)
    assert m["status"] == "completed"
    assert _gone(r.node.proc) and _gone(r.records.proc)
    # a failure inside the bench: the run records it, STOP is sent, both processes end
    orig = period_mod.Period.reading

    def boom(self, v):
        k = orig(self, v)
        if k == 50:
            raise RuntimeError("bench bug")
        return k
    monkeypatch.setattr(period_mod.Period, "reading", boom)
    r2 = Run(RunConfig(clock="realtime", controller="pid", reference="sine:5:2:6", duration_s=0.4, faults=[],
                       out=str(tmp_path / "fail"), progress=False))
    with pytest.raises(RuntimeError, match="bench bug"):
        r2.execute()
    assert _gone(r2.node.proc) and _gone(r2.records.proc)
    import json
    saved = json.loads((tmp_path / "fail" / "metrics.json").read_text())
    assert saved["status"] == "failed" and "bench bug" in saved["error"]
    monkeypatch.setattr(period_mod.Period, "reading", orig)
    # Ctrl-C in the middle: interrupted, records closed, processes gone
    r3 = Run(RunConfig(clock="realtime", controller="pid", reference="sine:5:2:6", duration_s=2.0, faults=[],
                       out=str(tmp_path / "int"), progress=False))
    timer = threading.Timer(1.5, lambda: os.kill(os.getpid(), signal.SIGINT))
    timer.start()
    try:
        m3 = r3.execute()
    finally:
        timer.cancel()
    assert m3["status"] == "interrupted"
    assert _gone(r3.node.proc) and _gone(r3.records.proc)
    assert rrd_events(tmp_path / "int" / "run.rrd")[-1][2].startswith("run interrupted")


def test_an_in_process_bus_cannot_carry_a_realtime_run(tmp_path):
    from hil.errors import ConfigError
    with pytest.raises(ConfigError, match="a process of its own"):
        Run(RunConfig(clock="realtime", bus="virtual", out=str(tmp_path)))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(origin=st.integers(0, 0xFFFFFFFF),
       steps=st.lists(st.integers(-300, 300), min_size=1, max_size=60),
       echoes=st.lists(st.integers(0, 255), min_size=60, max_size=60))
def test_every_sample_up_to_the_last_is_a_reading_or_counted_lost(origin, steps, echoes):
    # Issue 22's open lead (the VM once showed 8 readings + 252 lost of 261 steps): whatever
    # sample numbers arrive (gaps, duplicates, reordered or stale ones, 32-bit wraps, past the
    # end) and whatever command each echoes, every index below the period's k is either a
    # reading or counted lost, after every reading -- so a stopped run's k is accounted for too.
    from firmware_model import protocol as P
    from hil.calibration import Calibration
    from hil.run.period import Period, Trace
    codec = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS)
    n = 400
    p = Period(trace=Trace(n, 4e-4), ctrl=None, reference=None, drive=np.full(n, 10.0), cal=Calibration(),
               preview=0)
    p.sample0 = origin
    sample = origin
    for step, echo in zip(steps, echoes):
        sample = (sample + step) & 0xFFFFFFFF
        p.reading(codec.raw_unpack(codec.raw_pack(echo, P.STATE_RUNNING, 0, 0, 1000, sample)))
        assert p.stats.readings + p.stats.lost == p.k <= n, p.stats.as_dict()
        if p.past_end:
            break


def test_a_reading_past_the_end_closes_the_run_in_any_batch():
    # readings n-2, n-1 and n in one batch (a slow bench); or the last ones lost
    from firmware_model import protocol as P
    from hil.calibration import Calibration
    from hil.run.period import Period, Trace
    pack = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS).raw_pack
    unpack = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS).raw_unpack
    for ks in ([0, 1, 2, 3, 4], [0, 1, 2, 5], [0, 1, 2, 4]):
        p = Period(trace=Trace(4, 4e-4), ctrl=None, reference=None, drive=np.full(8, 10.0), cal=Calibration(),
                   preview=0)
        p.sample0 = 100
        got = [p.reading(unpack(pack(0, P.STATE_RUNNING, 0, 0, 1000, 100 + k))) for k in ks]
        assert p.past_end and p.k == 4, ks
        assert [g for g in got if g is not None] == [k for k in ks if k < 4]
        assert p.stats.readings + p.stats.lost == 4


class FakeLink:
    """A link whose ``take`` hands out the given batches of NODE_SENSOR readings, each a
    sample number (a running node's) or (sample, state); each reading echoes the last
    command sent (counters run 1, 2, ...)."""
    ts = 4e-4
    pump = None
    periods = 0
    bus = type("B", (), {"channel_info": "fake"})()

    def __init__(self, batches):
        from firmware_model import protocol as P
        self.codec, self.running = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS), P.STATE_RUNNING
        self.batches = list(batches)
        self.sent = 0
        self.time = LockstepTime(self.ts)

    def take(self, *a):
        c = self.codec
        return [c.raw_unpack(c.raw_pack(self.sent & 0xFF, *((r[1], 0, 0, 1000, r[0]) if isinstance(r, tuple)
                                                            else (self.running, 0, 0, 1000, r))))
                for r in self.batches.pop(0)] if self.batches else []

    def send(self, frame, t):
        self.sent += 1
        self.periods += 1

    def after(self):
        pass


def test_every_reading_is_answered_or_skipped_when_the_last_batch_runs_past_the_end():
    # the VM's slow bench took the last readings and one past the end in one batch: the
    # reading it could not answer any more counts as skipped (answered + skipped = readings)
    from hil.calibration import Calibration
    from hil.run.clocks import lockstep, realtime
    from hil.run.period import Period, Trace
    for clock in (realtime, lockstep):
        p = Period(trace=Trace(6, 4e-4), ctrl=None, reference=None, drive=np.full(8, 10.0), cal=Calibration(),
                   preview=0)
        link = FakeLink([[0], [1], [2, 3], [4, 5, 6]])
        kw = dict(n=6, node_timeout_s=1.0, periodic=lambda k: False, restart=lambda: None)
        if clock is realtime:
            clock(p, link, latency=np.zeros(6), **kw)
        else:
            clock(p, link, answer_timeout_s=0.01, **kw)
        st = p.stats
        assert st.readings == 6 and st.answered == link.sent == 3
        assert st.answered + st.skipped == st.readings, clock.__name__


def test_a_run_the_node_stops_accounts_for_every_sample_on_both_clocks():
    # issue 22: a run that the node stopped (SAFE: its watchdog tripped) counted the SAFE
    # reading as a reading but neither answered nor skipped (hil-ipc, real time: 44 answered
    # + 7 skipped of 52 readings). It is taken and stepped, never answered: skipped. With a
    # gap before it (the VM's slow bench: 252 readings lost), every sample is a reading or
    # lost, and every reading answered or skipped.
    from firmware_model import protocol as P
    from hil.calibration import Calibration
    from hil.errors import NodeStateError
    from hil.run.clocks import lockstep, realtime
    from hil.run.period import Period, Trace
    S = P.STATE_SAFE
    for batches, k_stop in (([[0], [1], [(2, S)]], 3), ([[0], [1], [2, 3], [(260, S)]], 261)):
        for clock in (realtime, lockstep):
            p = Period(trace=Trace(500, 4e-4), ctrl=None, reference=None, drive=np.full(502, 10.0),
                       cal=Calibration(), preview=0)
            link = FakeLink(batches)
            kw = dict(n=500, node_timeout_s=1.0, periodic=lambda k: False, restart=lambda: None)
            with pytest.raises(NodeStateError, match="SAFE"):
                if clock is realtime:
                    clock(p, link, latency=np.zeros(500), **kw)
                else:
                    clock(p, link, answer_timeout_s=0.01, **kw)
            st = p.stats
            assert p.k == k_stop and st.readings + st.lost == p.k, (clock.__name__, st.as_dict())
            assert st.answered + st.skipped == st.readings == link.sent + st.skipped, (clock.__name__, st.as_dict())


class TimedLink(FakeLink):
    """FakeLink on a simulated clock: readings arrive at given times; ``take`` waits as
    the real one does (blocked until ``spin`` before its timeout, then polling) and adds up
    the time it would have polled."""

    def __init__(self, arrivals, clock):
        super().__init__([])
        self.arrivals, self.clock, self.polled_at = list(arrivals), clock, []   # (take's start, s polled)

    def take(self, timeout, sample0=None, spin=0.0, max_frames=1 << 30):
        now = self.clock[0]
        end = now + timeout
        if self.arrivals and self.arrivals[0][0] <= end:
            t, sample = self.arrivals.pop(0)
            t = max(t, now)
            self.polled_at.append((now, max(0.0, t - max(end - spin, now))))
            self.clock[0] = t
            self.batches = [[sample]]
            return super().take()
        self.polled_at.append((now, min(spin, timeout)))
        self.clock[0] = end
        return []

    def silent_error(self, node_timeout_s, what=""):
        from hil.errors import BusTimeoutError
        return BusTimeoutError(f"silent for {node_timeout_s} s")


def test_a_bench_whose_node_went_silent_blocks_between_fallbacks_instead_of_polling(monkeypatch):
    # 2026-12-25: a real-time bench polled at SCHED_FIFO from the moment a reading was due
    # until readings came back -- for a silent node, its CPU for node_timeout_s. Beside a
    # second real-time run its polling starved that run's bench (10 of 264 readings
    # answered in 5.7 s, its node's watchdog tripped). On a simulated clock: ten readings
    # on time, then the node silent; the bench polls only around the readings that were
    # due (at most SPIN_S + half a period each), sends a fallback once a period, and
    # ends at node_timeout_s.
    from hil.calibration import Calibration
    from hil.errors import BusTimeoutError
    from hil.run import clocks
    from hil.run.period import Period, Trace
    clock = [0.0]
    monkeypatch.setattr(clocks.time, "perf_counter", lambda: clock[0])
    ts = 4e-4
    link = TimedLink([(k * ts + 5e-5, k) for k in range(10)], clock)
    p = Period(trace=Trace(5000, ts), ctrl=None, reference=None, drive=np.full(5002, 10.0), cal=Calibration(),
               preview=0)
    with pytest.raises(BusTimeoutError, match="silent"):
        clocks.realtime(p, link, n=5000, node_timeout_s=0.2, periodic=lambda k: False, latency=np.zeros(5000),
                        restart=lambda: None)
    last = 9 * ts + 5e-5
    silent = [x for at, x in link.polled_at if at > last]
    polled = sum(x for _, x in link.polled_at)
    assert clock[0] == pytest.approx(last + 0.2, abs=2 * ts)
    assert sum(silent) <= clocks.SPIN_S + 0.5 * ts + 1e-9, (sum(silent), polled)   # the one reading due
    assert polled <= 11 * (clocks.SPIN_S + 0.5 * ts)
    assert link.sent - 10 == pytest.approx(0.2 / ts, abs=3)          # answers, then a fallback a period


def test_a_realtime_sweep_with_skipped_samples_identifies_from_its_recording_and_its_log(tmp_path, monkeypatch):
    # issue 15: a real-time run.rrd with missed samples (NaN) crashed inside least_squares.
    # Stall the bench so that samples are skipped; both records must identify the node.
    from hil.identify import identify_logs
    from hil.run import run
    orig = period_mod.Period.reading

    def slow(self, v):
        k = orig(self, v)
        if k in (700, 1500, 1501):
            time.sleep(0.003)
        return k
    run(RunConfig(controller="open-loop", drive="chirp:1:100:0:100", duration_s=1.0, faults=[],
                  out=str(tmp_path / "ls"), progress=False))
    ref = identify_logs([tmp_path / "ls" / "bus.blf"])          # the same sweep on the lock-step clock
    monkeypatch.setattr(period_mod.Period, "reading", slow)
    # ... and lose 1 % of the readings, which the recording keeps as NaN
    r, m = rt(tmp_path / "rt", controller="open-loop", drive="chirp:1:100:0:100", duration_s=1.0,
              bus_faults=["drop:sensor:0.5%"])
    assert m["status"] == "completed", m["error"]
    assert m["link"]["skipped"] + m["timing"]["deadline_misses"] > 0 and m["link"]["lost"] > 3
    s = rrd_series(tmp_path / "rt" / "run.rrd")
    assert np.isnan(s["/tracking/sensor"][1]).sum() >= m["link"]["lost"]
    # 0.5 % of the readings lost leaves about half of the 1 % of unknown commands a log may
    # have bridged (hil.identify.sweep.MAX_BRIDGED; at 1 % lost, which of the two records
    # identified depended on the machine's load): both records identify, every lost
    # reading left out. (Accuracy: 0.96-1.02 of the lock-step k/m here; the recording once
    # read 0.84 when it showed an answer where the node held a fallback:
    # test_a_fallback_the_node_held_is_recorded_... covers that.)
    for path in (tmp_path / "rt" / "run.rrd", tmp_path / "rt" / "bus.blf"):
        rep = identify_logs([path])
        assert rep["fits"][0]["missing_readings"] >= m["link"]["lost"], path
        assert rep["fits"][0]["bridged_commands"] <= 25, path
        assert 0.5 * ref["k_m"] < rep["k_m"] < 2.0 * ref["k_m"], path


def test_a_fallback_the_node_held_is_recorded_even_when_the_answer_carried_the_same_sample():
    # real time: the reading of sample 2 came late, so the bench sent a fallback for 2 and then
    # its answer to 2; the node held the fallback over [2, 3). Both carry sample 2: the record
    # must show the fallback (it showed the answer: one real-time run.rrd in eight was off)
    from firmware_model import protocol as P
    from hil.calibration import Calibration
    from hil.run.period import Period, Trace
    pack = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS).raw_pack
    unpack = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS).raw_unpack
    p = Period(trace=Trace(6, 4e-4), ctrl=None, reference=None, drive=np.array([10.0, 20, 30, 40, 50, 60]),
               cal=Calibration(), preview=0)
    p.sample0 = 0
    reading = lambda k, echo: p.reading(unpack(pack(echo, P.STATE_RUNNING, 0, 0, 1000, k)))  # noqa: E731
    reading(0, 0)
    p.command(0)                      # counter 1: 10 V
    reading(1, 1)
    p.command(1)                      # counter 2: 20 V
    p.fallback(2)                     # counter 3: holds 20 V, for sample 2
    reading(2, 2)
    p.command(2)                      # counter 4: 30 V, for sample 2 too
    reading(3, 3)                     # the node held counter 3, the fallback
    assert p.trace.u[2] == 20.0 and p.stats.not_applied == 1
    assert p.trace.volts[2, 1] == pytest.approx(20.0, abs=2e-3)
    p.command(3)                      # counter 5
    reading(4, 5)                     # on time again
    assert p.trace.u[3] == 40.0 and p.stats.not_applied == 1


def test_the_writer_runs_idle_until_its_frame_ring_fills_and_then_catches_up(monkeypatch):
    import os

    from hil.records import process as W
    calls = []
    # every thread of the writer, rerun's own included (pid 0 is the calling thread only)
    threads = []
    monkeypatch.setattr(os, "sched_setscheduler",
                        lambda pid, policy, param: calls.append(policy) if pid == 0 else threads.append((pid, policy)))
    monkeypatch.setattr(W, "can_leave_idle", lambda: True)

    class Ring:
        capacity = 1024
        head = np.zeros(2, dtype=np.int64)
    ring = Ring()
    b = W._Backlog(ring)
    assert b.ok and b.idle and calls == [os.SCHED_IDLE]
    for put, taken, idle in ((400, 0, True), (600, 0, False), (600, 300, False), (600, 500, True), (700, 500, True)):
        ring.head[:] = (put, taken)
        b.update()
        assert b.idle is idle, (put, taken)
    assert calls == [os.SCHED_IDLE, os.SCHED_OTHER, os.SCHED_IDLE]
    tids = {int(t) for t in os.listdir("/proc/self/task")}
    assert {pid for pid, _ in threads} == tids and [p for pid, p in threads if pid == min(tids)] == calls
    b.release()                                           # the run is over: back to normal to finish
    assert not b.idle and calls[-1] == os.SCHED_OTHER
    monkeypatch.setattr(W, "can_leave_idle", lambda: False)
    calls.clear()
    assert not W._Backlog(ring).ok and calls == []        # never idle if it could not come back


# -- issue 22: real time for as long as a run lasts ----------------------------------------

class _ScheduledBus:
    """A bus on an injected clock (``now``): a node that samples every ``ts`` from ``t0``,
    each reading echoing the newest command sent before it (the node holds the newest), a
    NODE_STATUS and a NODE_TEMPS right behind every ``heartbeat``-th reading, and extra
    frames at given times. ``recv(timeout)`` moves the clock to the next frame's arrival or
    by the timeout; ``log`` records what happened, in order, on that clock."""

    def __init__(self, *, n, ts=4e-4, t0=1.0, heartbeat=10, early_status=()):
        from firmware_model import protocol as P
        self.P, self.n, self.ts, self.t0, self.heartbeat = P, n, ts, t0, heartbeat
        self.now = 0.0
        self.channel_info = "scheduled test bus"
        self.k = 0                       # next reading to deliver
        self.queue = []                  # (arrival, frame) of frames behind a reading
        self.early = sorted(early_status)
        self.counter = 0                 # newest command sent
        self.log = []
        self.pack = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS).raw_pack
        st = P.codec("NODE_STATUS")
        self.status = st.encode({"State": 2, "SafeReason": 0, **P.enable_bits(0x7E, "Applied"), "WatchdogTrips": 0,
                                 "BadUnknownId": 0, "BadLength": 0, "BadCounter": 0, "BadRange": 0, "Uptime": 0,
                                 "BadCrc": 0, "LateCommands": 0, "ClockSlips": 0})
        self.temps = P.codec("NODE_TEMPS").encode({"ChamberTc1": 22.0, "ChamberTc2": 22.0, "InternalTc": 22.5,
                                                  "HeaterDuty": 0})

    def _frame(self, fid, data, t):
        f = self.P.fd_frame(fid, data)
        f.timestamp = t
        f.is_rx = True
        return f

    def _next(self):
        """(arrival, frame) of the next frame, without taking it."""
        cands = []
        if self.queue:
            cands.append(self.queue[0])
        if self.early:
            cands.append((self.early[0], None))
        if self.k < self.n:
            cands.append((self.t0 + self.k * self.ts, "reading"))
        return min(cands, key=lambda c: c[0]) if cands else (float("inf"), None)

    def recv(self, timeout=None):
        t, what = self._next()
        if t > self.now + (timeout or 0.0):
            self.now += timeout or 1e-6      # a poll takes a microsecond
            return None
        self.now = max(self.now, t)
        if what == "reading":
            k = self.k
            self.k += 1
            self.log.append(("reading", k, self.now))
            f = self._frame(self.P.ID_SENSOR, self.pack(self.counter, self.P.STATE_RUNNING, 0, 0, 100000, 1000 + k), t)
            if k % self.heartbeat == 0:
                self.queue += [(t, self._frame(self.P.ID_STATUS, self.status, t)),
                               (t, self._frame(self.P.ID_TEMPS, self.temps, t))]
            return f
        if what is None:
            self.early.pop(0)
            self.log.append(("early status", None, self.now))
            return self._frame(self.P.ID_STATUS, self.status, t)
        self.queue.pop(0)
        return what

    def send(self, msg, timeout=None):
        if msg.arbitration_id == self.P.ID_CMD:
            self.counter = msg.data[0]
            self.log.append(("command", msg.data[0], self.now))


def test_a_heartbeat_is_handled_after_the_command_of_its_sample_and_never_costs_a_fallback(monkeypatch):
    # issue 22: at every 100 ms heartbeat the bench missed a sample. A NODE_STATUS taken off
    # the bus without a reading ended the wait, and the clock sent a fallback for a sample
    # whose reading was still to come (the node then held it: a strict miss). And the
    # heartbeat's frames were decoded, recorded and applied before the command went out.
    from firmware_model import protocol as P
    from hil.run import clocks as C
    from hil.calibration import Calibration
    from hil.run.period import Period, Trace
    n = 60
    bus = _ScheduledBus(n=n + 2, early_status=[1.0 + 4e-4 * k + 2e-4 for k in (5, 23, 41)])
    monkeypatch.setattr(C.time, "perf_counter", lambda: bus.now)
    monkeypatch.setattr(C.time, "time", lambda: bus.now)
    p = Period(trace=Trace(n, 4e-4), ctrl=None, reference=None, drive=np.full(n, 10.0), cal=Calibration(), preview=0)
    seen = []

    def on_other(msg):
        seen.append(msg.arbitration_id)
        bus.log.append(("handled", msg.arbitration_id, bus.now))
    from hil.run.link import Link
    link = Link(bus, pump=None, log=lambda m: None, on_other=on_other, stats=p.stats,
                time_base=C.Realtime().time_base(4e-4))
    frame_latency = np.full(n, np.nan)
    C.realtime(p, link, n=n, node_timeout_s=1.0, periodic=lambda k: False, latency=np.zeros(n),
               latency_frame=frame_latency, restart=lambda: None)
    assert p.stats.blind == 0 and p.stats.not_applied == 0, p.stats.as_dict()    # no fallback, no miss
    assert p.stats.answered == n
    assert seen.count(P.ID_STATUS) == n // 10 + 3 and seen.count(P.ID_TEMPS) == n // 10   # every one handled
    # on the period's path: reading k, the command answering it, then its heartbeat's frames
    order = [(what, x) for what, x, _ in bus.log if what in ("reading", "command", "handled")]
    for k in range(0, n, 10):
        i = order.index(("reading", k))
        assert order[i + 1][0] == "command", order[i:i + 4]
        assert order[i + 2:i + 4] == [("handled", P.ID_STATUS), ("handled", P.ID_TEMPS)], order[i:i + 4]
    # the latency from the reading's bus time is kept: here the polls' microseconds
    assert np.all((frame_latency >= 0.0) & (frame_latency < 1e-5)), frame_latency


def test_the_records_path_never_waits_for_a_writer_that_does_not_read(tmp_path):
    # issue 22: every real-time run longer than about 25 s died on a loaded machine. The
    # events went to the writer over a socket; a writer starved of CPU did not read, the
    # socket filled and the bench blocked in send for 0.2-10 s (py-spy: Connection._send),
    # the node's watchdog tripped. Here the writer process is stopped outright while the
    # bench publishes 3 minutes' worth of frames and 5,000 events: nothing may block, and
    # once the writer goes on, every event and every frame the ring could hold is recorded.
    import threading

    from firmware_model import protocol as P
    from hil.records.process import RING_FRAMES, RecordProcess
    n = 2000
    kw = dict(run_id="a" * 32, name="stalled writer", closed=False, observer=False, reference=None, ranges={},
              log_format="blf", strict=False, clock="realtime", blf="python-can")
    rp = RecordProcess(tmp_path, n, 4e-4, kw)
    rp.wait_ready()
    os.kill(rp.proc.pid, signal.SIGSTOP)
    frames = 3 * 60 * 5000 // 10
    events = 5000
    done = threading.Event()

    def publish():
        for i in range(events):
            rp.apply([("event", i * 1e-3, f"event {i}", "INFO")])
            for j in range(frames // events):
                m = P.fd_frame(P.ID_SENSOR, bytes(12))
                m.timestamp, m.is_rx = (i * (frames // events) + j) * 1e-4, True
                rp.log(m)
            rp.samples(min(i, n))
        done.set()
    t = threading.Thread(target=publish, daemon=True)
    try:
        t.start()
        t.join(60.0)          # a publisher that blocks never finishes (the old socket did, at once)
        assert done.is_set(), "the bench blocked on a writer that does not read"
    finally:
        os.kill(rp.proc.pid, signal.SIGCONT)
    counts = rp.close(n)
    assert rp.ring.lost == frames - RING_FRAMES                    # a full ring loses frames, counted
    assert counts["rx"] == RING_FRAMES                             # every frame it held is in the log
    texts = [text for _, _, text in rrd_events(tmp_path / "run.rrd")]
    assert texts == [f"event {i}" for i in range(events)]          # every event, in order


def test_the_item_ring_wraps_many_times_under_a_bursty_consumer_and_loses_nothing():
    import pickle
    import random

    from hil.records.process import ItemRing, Shared, pickled_batches
    shm = Shared(ItemRing.size(4096))
    try:
        ring = ItemRing(shm, 4096)
        ring.head[:] = 0
        rnd = random.Random(7)
        sent, got, pending = [], [], []
        for i in range(20000):
            item = ("event", float(i), "x" * rnd.randrange(0, 300), "INFO")
            sent.append(item)
            pending += pickled_batches([item], 1024)
            while pending and ring.put(pending[0]):
                pending.pop(0)
            if rnd.random() < 0.05:            # the consumer wakes now and then and takes all
                got += [it for b in ring.take() for it in pickle.loads(b)]
        while pending:
            got += [it for b in ring.take() for it in pickle.loads(b)]
            while pending and ring.put(pending[0]):
                pending.pop(0)
        got += [it for b in ring.take() for it in pickle.loads(b)]
        assert got == sent
        assert int(ring.head[0]) > 50 * 4096         # wrapped many times
    finally:
        ring.head = ring.buf = None
        shm.close()
        shm.unlink()


def test_a_bus_log_that_lost_frames_says_so_in_the_summary():
    from hil.commands.run import summary
    m = {"status": "completed", "run": {"clock": "realtime"}, "timing": {"steps": 10},
         "records": {"bus_log": "bus.blf", "bus_log_frames_lost": 188543}}
    assert "the bus log lost 188543 frames" in summary(m, "runs/x")
    m["records"]["bus_log_frames_lost"] = 0
    assert "lost" not in summary(m, "runs/x")


@pytest.mark.parametrize("user", [None, "25"])
def test_the_writer_process_gives_freed_memory_back_at_once_unless_the_user_says(tmp_path, monkeypatch, user):
    # issue 22: the writer grew 12.9 % from 1 min to the end of a 10-minute soak (target
    # under 10 %), mostly pages rerun's allocator (mimalloc) had freed but not yet given
    # back: its purge delay is 0 in the writer's environment, and a value the user set wins
    from hil.records.process import RecordProcess
    if user is None:
        monkeypatch.delenv("MIMALLOC_PURGE_DELAY", raising=False)
    else:
        monkeypatch.setenv("MIMALLOC_PURGE_DELAY", user)
    kw = dict(run_id="b" * 32, name="env", closed=False, observer=False, reference=None, ranges={},
              log_format="blf", strict=False, clock="realtime")
    rp = RecordProcess(tmp_path, 100, 4e-4, kw)
    try:
        rp.wait_ready()
        env = dict(kv.split("=", 1) for kv in
                   open(f"/proc/{rp.proc.pid}/environ", "rb").read().decode().split("\0") if "=" in kv)
    finally:
        rp.close(0)
    assert env["MIMALLOC_PURGE_DELAY"] == ("0" if user is None else user)
    assert env["HIL_PARENT_PID"] == str(os.getpid())            # and the bench's pid, as before


def test_a_real_time_run_waits_for_the_machine_while_another_holds_it(tmp_path, monkeypatch, capfd):
    # hil.run.machine: two real-time runs on one machine spoil each other's deadlines (a
    # 0.5 s run beside another answered 10 of 264 readings and tripped its node's
    # watchdog), so the second waits, says who holds the machine, and records its wait.
    # the machine's own lock, not one of the test's: this run must not run beside another
    # worker's real-time run either (the holder waits for that one like any run)
    from hil.run.machine import MachineClaim, lock_path
    holder = MachineClaim({"out": "/elsewhere/run"})
    holder.acquire()
    said, waiting = [], threading.Event()
    holder_of = MachineClaim._holder

    def look_up(self):          # the waiter looks up who holds the machine just before it says so
        said.append(holder_of(self))
        waiting.set()
        return said[-1]
    monkeypatch.setattr(MachineClaim, "_holder", look_up)
    releaser = threading.Thread(target=lambda: waiting.wait(60) and holder.release(), daemon=True)
    releaser.start()
    try:
        r, m = rt(tmp_path / "run", duration_s=0.2, progress=True)
    finally:
        releaser.join()
    err = capfd.readouterr().err
    assert m["status"] == "completed", m.get("error")
    # (a second line only if another worker's run took the machine between the two)
    assert said[0].startswith(f"the real-time run of pid {os.getpid()} (/elsewhere/run, since"), said
    assert f"hil run: waiting for {said[0]} to end: two real-time runs on one machine share its CPUs" in err, err
    machine = m["timing"]["hygiene"]["machine"]
    assert machine["claim"] == str(lock_path()) and machine["waited_s"] > 0
    assert m["timing"]["hygiene"]["bench"]["sched"]          # the bench's own hygiene still there
    assert r._machine.fd is None                             # the run gave the machine back


def test_ctrl_c_while_waiting_for_the_machine_stops_the_run_before_its_node(tmp_path, monkeypatch):
    from hil.run import engine
    from hil.run.machine import MachineClaim
    monkeypatch.setenv("HIL_REALTIME_LOCK", str(tmp_path / "rt.lock"))
    holder = MachineClaim({"out": "/elsewhere/run"})
    holder.acquire()
    holder_of = MachineClaim._holder

    def look_up(self):          # the user presses Ctrl-C once the run says it is waiting
        os.kill(os.getpid(), signal.SIGINT)
        return holder_of(self)
    monkeypatch.setattr(MachineClaim, "_holder", look_up)
    placed = []
    monkeypatch.setattr(engine.Run, "_place_node", lambda self: placed.append(1))
    try:
        r, m = rt(tmp_path / "run", duration_s=0.2)
        assert m["status"] == "interrupted" and not placed, m.get("error")
        assert "machine" not in (m["timing"].get("hygiene") or {})     # never claimed
        assert json.loads((tmp_path / "rt.lock").read_text())["out"] == "/elsewhere/run"   # still the holder's
    finally:
        holder.release()


def test_a_lock_step_run_claims_no_machine(tmp_path, monkeypatch):
    from hil.run.machine import MachineClaim
    monkeypatch.setenv("HIL_REALTIME_LOCK", str(tmp_path / "rt.lock"))
    holder = MachineClaim({"out": "/elsewhere/run"})
    holder.acquire()
    try:
        m = Run(RunConfig(controller="pid", reference="sine:5:2:6", duration_s=0.2, faults=[], out=str(tmp_path / "run"),
                          progress=False)).execute()
        assert m["status"] == "completed" and "machine" not in (m["timing"].get("hygiene") or {})
    finally:
        holder.release()
