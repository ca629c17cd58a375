"""``hil run --connect/--serve``: the recording streamed to a viewer while the run writes
it (hil.records.live), on both clocks, and a viewer that cannot keep up never holding
the run."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from browser import Browser, needs_browser, series_pixels, start_hil, wait_for
from hil.cli import main as cli_main
from hil.records.readback import rrd_series
from hil.records.web import rerun_executable
from hil.run import RunConfig, run
from test_web import free_ports


def receiver(tmp_path, port: int):
    """rerun itself, as a viewer stand-in: it takes the SDK's stream on ``port`` and
    writes what it received to a file."""
    got = tmp_path / "received.rrd"
    proc = subprocess.Popen([rerun_executable(), "--port", str(port), "--save", str(got)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=dict(os.environ, RERUN_ANALYTICS="0"))
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return proc, got
        time.sleep(0.1)        # rerun is opening its port: nothing else to wait on
    proc.kill()
    raise AssertionError("the receiver never listened")


def stop(proc, got=None, until=None) -> None:
    """Ctrl-C to the receiver; with ``got`` and ``until`` (entity, time s), once the file
    it writes holds that entity's sample at that time (for up to 20 s): the relay's last
    flush returns once rerun's server has the data, and the receiver writes it after, so
    a Ctrl-C right at the run's end cut the file's last chunk on a loaded machine (the
    run had said nothing of a lost stream: the relay had sent everything)."""
    if got is not None and until is not None:
        entity, t_last = until
        deadline = time.monotonic() + 20

        def holds():
            try:
                t = rrd_series(got, [entity]).get(entity, (np.array([]), None))[0]
            except Exception:        # the receiver is writing it: a message cut short
                return False
            return bool(t.size) and float(t[-1]) >= t_last
        while got.exists() and not holds() and time.monotonic() < deadline:
            time.sleep(0.2)          # the receiver's file, written by another process: no event
    proc.send_signal(signal.SIGINT)          # rerun --save finishes its file on Ctrl-C
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.mark.filterwarnings("ignore:RRD file has no footer")      # rerun --save's file has none
@pytest.mark.parametrize("clock, decimate", [("lockstep", None), ("realtime", 1), ("realtime", None)])
def test_the_viewer_gets_the_whole_recording(tmp_path, capfd, clock, decimate):
    """Every sample on lock-step (the default) and on real time with --live-decimate 1; on
    real time by default each series' lowest and highest of every 10 samples: samples
    run.rrd has, at their times, the series' extremes among them, and a miss within 10
    samples of every missed sample. The run says nothing of its live view (nothing lost,
    nothing dropped)."""
    port = free_ports(1)
    proc, got = receiver(tmp_path, port)
    last = None
    try:
        kw = dict(clock="realtime", reference="sine:10:1:6", max_miss_rate=1.0) if clock == "realtime" else {}
        m = run(RunConfig(duration_s=1.0, out=str(tmp_path / "run"), progress=False, live_decimate=decimate,
                          live=f"rerun+http://127.0.0.1:{port}/proxy", **kw))
        err = capfd.readouterr().err
        t = rrd_series(tmp_path / "run" / "run.rrd", ["/tracking/sensor"])["/tracking/sensor"][0]
        last = ("/tracking/sensor", float(t[-1]) if decimate == 1 or clock == "lockstep" else float(t[-10]))
    finally:
        stop(proc, got, last)
    assert m["status"] == "completed", (m.get("error"), err)
    assert "live view" not in err, err
    names = ["/tracking/sensor", "/voltages/ch2"] + (["/timing/missed", "/timing/latency_us"] if kw else [])
    mine, theirs = rrd_series(tmp_path / "run" / "run.rrd", names), rrd_series(got, names)
    for e in names:
        assert len(mine[e][0]) == 2500                       # 1 s at 2.5 kHz
        if decimate == 1 or clock == "lockstep":
            np.testing.assert_array_equal(theirs[e][0], mine[e][0])
            np.testing.assert_array_equal(theirs[e][1], mine[e][1])
            continue
        t, v = theirs[e]
        assert 250 <= len(t) <= 750, (e, len(t))             # 2500 samples in windows of 10: 1-3 points each
        at = np.searchsorted(mine[e][0], t)
        np.testing.assert_array_equal(mine[e][0][at], t)     # run.rrd's samples, at their own times
        np.testing.assert_array_equal(mine[e][1][at], v)
        assert np.nanmax(v) == np.nanmax(mine[e][1]) and np.nanmin(v) == np.nanmin(mine[e][1])
        if e == "/timing/missed":                            # a miss shows within the window it fell in
            shown = t[v == 1.0]
            for tm in mine[e][0][mine[e][1] == 1.0]:
                assert np.abs(shown - tm).min() < 10 / 2500, tm


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_events_go_to_the_viewer_with_the_next_chunk_in_one_call(tmp_path):
    """A run's events (one per deadline-miss event on a loaded real-time bench, 50-100 a
    second) are held and sent with the next chunk in one ``send_columns``, not as a
    ``set_time`` and a ``log`` each (issue 27: the live stream's work grew with the misses
    it caused); the viewer and run.rrd get every one, with its time and level."""
    from hil.records.readback import rrd_events
    from hil.records.recording import RerunRecorder
    port = free_ports(1)
    proc, got = receiver(tmp_path, port)
    try:
        rec = RerunRecorder(tmp_path / "run.rrd", run_id="events", closed_loop=True, observer=False,
                            live=f"rerun+http://127.0.0.1:{port}/proxy")
        live, tee = rec._live, rec.rec
        calls, put, close = [], live.put, live.close
        live.put = lambda call: (calls.append(call[0]), put(call))
        live.close = lambda: close(wait_s=60.0)     # a loaded machine: the thread may still be connecting
        for k in range(200):
            rec.event(k * 0.004, f"samples {k}-{k}: 1 command(s) not held in time", "WARN" if k % 2 else "INFO")
        assert calls == []                                  # held for the chunk
        t = np.arange(2304) / 2500
        rec.columns(t, {"tracking/sensor": np.sin(t)})
        chunk = list(calls)
        rec.close()
    finally:
        stop(proc, got, ("/tracking/sensor", 2303 / 2500))
    assert tee.summary["lost"] is None and tee.summary["dropped"] == 0, tee.summary
    assert chunk.count("send_columns") == 2 and "set_time" not in chunk and len(chunk) <= 4, chunk
    want = [(pytest.approx(k * 0.004, abs=1e-9), "WARN" if k % 2 else "INFO",
             f"samples {k}-{k}: 1 command(s) not held in time") for k in range(200)]
    assert rrd_events(tmp_path / "run.rrd") == want
    assert rrd_events(got) == want


def test_a_viewer_that_never_reads_does_not_hold_the_run(tmp_path, capsys):
    # a peer that accepts the connection and never reads nor answers (a stalled viewer):
    # the run completes, its records whole, and one line says the live view ended
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        m = run(RunConfig(duration_s=1.0, out=str(tmp_path / "run"), progress=False,
                          live=f"rerun+http://127.0.0.1:{port}/proxy"))
        peer = s.accept()[0]              # the sink did connect: then nothing was read
        peer.close()
    assert m["status"] == "completed"
    assert len(rrd_series(tmp_path / "run" / "run.rrd", ["/tracking/sensor"])["/tracking/sensor"][0]) == 2500
    err = capsys.readouterr().err
    assert f"live view: the stream to rerun+http://127.0.0.1:{port}/proxy ended" in err, err


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_a_viewer_that_stops_mid_run_neither_holds_the_run_nor_its_process(tmp_path):
    """A viewer that took the stream and then hangs (rerun --save stopped with SIGSTOP once
    it has received data): the run completes with its records whole, the Python process
    that ran it (a user's script, the pytest plugin, a Dask worker: not the ``hil``
    command, which leaves without the interpreter's teardown) exits, since rerun's gRPC
    client, which waits for such a viewer without a limit at the interpreter's exit,
    lives in the relay process, and the run says in one line that the live view ended,
    without rerun's own log lines."""
    port = free_ports(1)
    proc, got = receiver(tmp_path, port)
    run_dir = tmp_path / "run"
    script = ("from hil.run import RunConfig, run\n"
              f"m = run(RunConfig(duration_s=200.0, out={str(run_dir)!r}, progress=False, "
              f"live='rerun+http://127.0.0.1:{port}/proxy'))\n"
              "print(m['status'])\n")
    hil = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env=dict(os.environ, CI="1"))
    try:
        _poll(lambda: got.exists() and got.stat().st_size > 100_000 or hil.poll() is not None, 120,
              "the viewer received nothing")
        assert hil.poll() is None, "the run ended before the viewer was stopped"
        proc.send_signal(signal.SIGSTOP)
        out, err = hil.communicate(timeout=120)       # the old in-process client: the exit never came
    finally:
        if hil.poll() is None:
            hil.kill()
        proc.send_signal(signal.SIGCONT)
        stop(proc)
    assert hil.returncode == 0 and out.split() == ["completed"], err
    assert len(rrd_series(run_dir / "run.rrd", ["/tracking/sensor"])["/tracking/sensor"][0]) == 500_000
    ended = [ln for ln in err.splitlines() if f"live view: the stream to rerun+http://127.0.0.1:{port}/proxy ended" in ln]
    assert len(ended) == 1, err
    assert "took nothing for 10 s" in ended[0] or "still sending after 3 s at the end of the run" in ended[0], err
    assert "re_grpc_client" not in err and "re_sdk" not in err, err


def test_the_relay_finds_what_cannot_take_a_stream_before_sending_to_it(tmp_path):
    """relay.probe: HTTP/2 answered (a rerun viewer), a peer that accepts and never answers,
    a peer that answers something else, nothing listening: each named, in PROBE_S at most."""
    from hil.records.relay import probe
    port = free_ports(1)
    proc, _ = receiver(tmp_path, port)
    try:
        assert probe(f"rerun+http://127.0.0.1:{port}/proxy") is None
    finally:
        stop(proc)
    assert "nothing takes a connection at 127.0.0.1:%d" % port in probe(f"rerun+http://127.0.0.1:{port}/proxy")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        url = f"rerun+http://127.0.0.1:{s.getsockname()[1]}/proxy"
        t0 = time.monotonic()
        why = probe(url, timeout_s=0.5)
        assert "accepted the connection and did not answer in 0.5 s" in why and time.monotonic() - t0 < 5, why
        talker = socket.socket()
        talker.bind(("127.0.0.1", 0))
        talker.listen()
        other = f"rerun+http://127.0.0.1:{talker.getsockname()[1]}/proxy"
        import threading

        def answer():
            c, _ = talker.accept()
            c.sendall(b"HTTP/1.1 400 Bad Request\r\n\r\n")
            c.close()
        th = threading.Thread(target=answer)
        th.start()
        assert "does not speak HTTP/2" in probe(other, timeout_s=5.0)
        th.join()
        talker.close()
    assert probe("rerun+https://127.0.0.1:1/proxy") is None        # TLS: not probed


def test_connect_and_serve_are_checked_before_the_run(tmp_path, capsys):
    assert cli_main(["run", "--connect", "http://x:1", "--out", str(tmp_path / "a")]) == 2
    assert "--connect: 'http://x:1': expected a viewer's URL, rerun+http://HOST:PORT/proxy" in capsys.readouterr().err
    assert cli_main(["run", "--connect", "--serve", "--out", str(tmp_path / "b")]) == 2
    assert "--connect and --serve: pick one" in capsys.readouterr().err
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert cli_main(["run", "--serve", "--serve-port", str(port), "--out", str(tmp_path / "c")]) == 2
    assert f"--serve-port: port {port} on 127.0.0.1 is taken" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "c").exists()


@needs_browser
def test_hil_run_serve_shows_the_run_in_the_browser_while_it_runs(tmp_path):
    # issue 27: the page shows the run's plots before the run has ended. The run is long
    # (3600 s of lock-step run, 13 min here) so that the page loads during it whatever the
    # machine's load (600 s ended first once, on a loaded machine); once the page shows
    # the run, it is stopped with Ctrl-C. The run is niced: at full lock-step speed its stream
    # kept chromium's software renderer so busy that a screenshot timed out (30 s, 5 times)
    # in CI once.
    port = free_ports(2)
    proc, url, printed = start_hil(["run", "--serve", "--serve-port", str(port), "--duration", "3600", "--max-duration", "3600",
                                    "--fault", "none", "--quiet", "--out", str(tmp_path / "run")], nice=19)
    b = Browser()
    try:
        assert url == f"http://127.0.0.1:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{port + 1}%2Fproxy"
        page = b.page(url)
        png = wait_for(page, lambda p: series_pixels(p) > 1000 or proc.poll() is not None, timeout_s=300)
        running = proc.poll() is None
        (tmp_path / "live.png").write_bytes(png)
        assert series_pixels(png) > 1000, f"the page showed no plot (screenshot: {tmp_path / 'live.png'})"
        assert running, "the page showed the run only after it had ended"
    finally:
        b.close()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    text = "".join(printed)
    assert proc.returncode == 130, text                       # interrupted: the records up to the stop kept
    assert f"a native viewer: rerun rerun+http://127.0.0.1:{port + 1}/proxy" in text
    assert "the server stopped with the run" in text
    assert not _listening(port) and not _listening(port + 1)


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_a_campaign_streams_its_progress_tables_and_each_case(tmp_path):
    # issue 27: hil campaign run --connect --live-cases: a recording of the campaign (cases
    # done, the step's table filling in) and, beside it, each finished case's own recording
    from rerun.chunk import RrdReader

    from hil.campaign import run_campaign
    from hil.campaign.live import APP_ID
    from test_campaign import SMALL, write
    port = free_ports(1)
    proc, got = receiver(tmp_path, port)
    try:
        run_campaign(write(tmp_path, SMALL), tmp_path / "out", progress=False,
                     live=f"rerun+http://127.0.0.1:{port}/proxy", live_cases=True)
    finally:
        stop(proc)
    stores = RrdReader(str(got)).recordings()
    camp = [s for s in stores if s.application_id == APP_ID]
    cases = {s.recording_id for s in stores if s.application_id == "piezo-hil"}
    assert len(camp) == 1
    ids = {json.loads((d / "metrics.json").read_text())["run"]["run_id"]
           for d in (tmp_path / "out" / "cases" / "runs").iterdir()}
    assert cases == ids and len(ids) == 2                       # every case's recording, by its own id
    # each with the run's layout (its blueprint, rebuilt from the case's metrics), not
    # the viewer's own guess: a blueprint store of the runs' application
    assert [b for b in RrdReader(str(got)).blueprints() if b.application_id == "piezo-hil"]
    chunks = RrdReader(str(got)).stream(store=camp[0]).to_chunks()
    done = [c for c in chunks if str(c.entity_path) == "/progress/done" and not c.is_static]
    values = sorted(v for c in done for v in np.asarray(
        c.to_record_batch().column("Scalars:scalars").flatten().to_numpy(zero_copy_only=False)))
    assert values == [1.0, 2.0]
    texts = [c.to_record_batch() for c in chunks if str(c.entity_path) == "/tables/runs"]
    last = [t for rb in texts for t in rb.column("TextDocument:text").to_pylist()][-1]
    last = last[0] if isinstance(last, list) else last
    assert "**2 case(s) finished in step runs**" in last and "runs/pid-fdesmo-40C-one-s0 | completed" in last


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_on_the_real_time_clock_the_viewer_gets_the_run_while_it_runs(tmp_path):
    # issue 27: data arrives during the run at the records' cadence, not only at its end:
    # the receiver's file holds the run's first seconds while the run is still running,
    # its records not yet at 50 s of its 60 (stopped with Ctrl-C once they are there: a
    # loaded machine has time). Under the test suite this is a loaded machine: a relay
    # left at SCHED_IDLE gave its viewer nothing until the run's close.
    port = free_ports(1)
    proc, got = receiver(tmp_path, port)
    run_proc = subprocess.Popen([sys.executable, "-m", "hil", "run", "--realtime", "--reference", "sine:10:1:6",
                                 "--fault", "none", "--duration", "60", "--max-miss-rate", "1", "--quiet",
                                 "--connect", f"rerun+http://127.0.0.1:{port}/proxy", "--out", str(tmp_path / "run")],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=dict(os.environ, CI="1"))
    seen = 0.0
    try:
        deadline = time.monotonic() + 120
        while run_proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)           # the run is a process of its own: look at what the viewer got meanwhile
            if got.exists() and got.stat().st_size > 100_000:
                t, _ = rrd_series(got, ["/tracking/sensor"]).get("/tracking/sensor", (np.array([]), None))
                if t.size and run_proc.poll() is None:
                    seen = max(seen, float(t[-1]))
                    if seen >= 2.0:
                        recorded = _progress(tmp_path / "run")
                        break
    finally:
        run_proc.send_signal(signal.SIGINT)      # seen (or given up): the run need not go on
        try:
            err = run_proc.communicate(timeout=120)[1].decode()
        except subprocess.TimeoutExpired:
            run_proc.kill()
            err = run_proc.communicate()[1].decode()
        stop(proc)
    assert run_proc.returncode in (0, 3, 130), err
    assert seen >= 2.0, f"the viewer had {seen:.1f} s of the run before it ended"
    assert recorded < 50 * 2500, f"the viewer's first 2 s came once the run had recorded {recorded} samples"


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
@pytest.mark.parametrize("idle", [True, False])
def test_the_real_time_writer_s_relay_idles_until_the_recording_closes(tmp_path, idle):
    """A relay started idle (the real-time records writer's) has every thread at
    SCHED_IDLE while the recording is written and every thread at SCHED_OTHER, at its
    niceness, before the recording's close hands it the rest; the viewer gets it all. Not
    idle (the lock-step clock's): SCHED_OTHER throughout."""
    from hil.records import live as L
    from hil.records.process import can_leave_idle
    from hil.records.recording import RerunRecorder
    if idle and not can_leave_idle():
        pytest.skip("this process may not take a child back from SCHED_IDLE (no root, no RLIMIT_NICE)")
    port = free_ports(1)
    proc, got = receiver(tmp_path, port)
    seen = {}
    lift = L.Relay.lift

    def spy(relay, final=False):      # the first lift (close's, or an overdue call's before it)
        seen.setdefault("before", _threads(relay.proc.pid))
        lift(relay, final)
        seen.setdefault("after", _threads(relay.proc.pid))
    L.Relay.lift = spy
    try:
        rec = RerunRecorder(tmp_path / "run.rrd", run_id="idle", closed_loop=True, observer=False,
                            live=f"rerun+http://127.0.0.1:{port}/proxy", live_idle=idle)
        live = rec._live
        t = np.arange(2500) / 2500
        rec.columns(t, {"tracking/sensor": np.sin(t)})
        _poll(lambda: live._relay is not None and len(_threads(live._relay.proc.pid)) >= 3, 60,
              "the relay never started rerun's threads")
        during = _threads(live._relay.proc.pid)
        rec.close()
    finally:
        L.Relay.lift = lift
        stop(proc, got, ("/tracking/sensor", 2499 / 2500))
    want = os.SCHED_IDLE if idle else os.SCHED_OTHER
    assert set(during.values()) == {want}, during
    if idle:
        assert set(seen["before"].values()) == {os.SCHED_IDLE} and set(seen["after"].values()) == {os.SCHED_OTHER}, seen
    assert rec._live.lost is None and rec._live.dropped == 0, (rec._live.lost, rec._live.dropped)
    mine, theirs = (rrd_series(f, ["/tracking/sensor"])["/tracking/sensor"] for f in (tmp_path / "run.rrd", got))
    assert len(mine[0]) == 2500
    np.testing.assert_array_equal(theirs[0], mine[0])
    np.testing.assert_array_equal(theirs[1], mine[1])


@pytest.mark.parametrize("idle", [True, False])
def test_an_idle_relay_is_lifted_when_a_call_has_waited_and_rests_once_caught_up(monkeypatch, idle):
    """The real-time writer's relay (idle) leaves SCHED_IDLE once a call has waited more
    than OVERDUE_S for it, goes back once the queue is empty, and is lifted for good at the
    close; a relay not started idle is never rested. On an injected clock, with a relay
    whose ``send`` blocks until let go (a relay that gets no CPU time)."""
    import threading

    from hil.records import live as L
    clock = [100.0]
    monkeypatch.setattr(L, "_now", lambda: clock[0])
    monkeypatch.setattr("hil.records.process.can_leave_idle", lambda: True)
    events, sending, gate, rested = [], threading.Event(), threading.Event(), threading.Event()

    class Starved:
        def __init__(self, url, *, app_id, recording_id, blueprint, wait_s, idle):
            self.idle, self.final, self.got = idle, False, []

        def send_many(self, calls):
            sending.set()
            assert gate.wait(30)
            self.got += [c for c in calls if c[0] != "flush"]

        def lift(self, final=False):
            events.append(("lift", final))
            self.idle, self.final = False, self.final or final

        def rest(self):
            assert not self.final, "rested after the close"
            events.append(("rest",))
            self.idle = True
            rested.set()

        def end(self, wait_s):
            return f"done {len(self.got)} 0"
    monkeypatch.setattr(L, "Relay", Starved)
    live = L.LiveStream("rerun+http://127.0.0.1:1/proxy", run_id="r", blueprint=None, idle=idle)
    calls = [("log", (x,), {}) for x in "abcde"]
    flush = ("flush", (), {})
    live.put(calls[0])
    assert live._batch == [calls[0]] and live.q.empty()    # held until the recording's flush
    live.put(flush)                     # t = 100 s: taken and sent; the relay gets no CPU
    assert sending.wait(30)
    clock[0] = 100.0 + L.OVERDUE_S - 0.1
    live.put(calls[1])
    live.put(flush)
    assert events == []                 # waited less than OVERDUE_S: left idle
    clock[0] = 100.0 + L.OVERDUE_S + 0.1
    live.put(calls[2])
    assert events == []                 # not yet shipped: nothing waits for the relay
    live.put(flush)
    assert events == ([("lift", False)] if idle else [])
    gate.set()                          # the relay catches up: the queue empties
    if idle:
        assert rested.wait(30)
        assert events == [("lift", False), ("rest",)]
    live.put(calls[3])
    live.put(flush)
    live.put(calls[4])                  # after the last flush: sent by the close
    summary = live.close()
    assert summary["lost"] is None and live._relay.got == calls, summary
    assert events[-1] == ("lift", True) and ("rest",) not in events[events.index(("lift", True)):]
    assert ("rest",) in events if idle else ("rest",) not in events


def test_calls_go_in_batches_and_a_full_queue_drops_whole_batches_counted(monkeypatch):
    """The live stream sends what the recording put at each flush as one batch (one write
    to the relay); a relay that takes nothing leaves at most QUEUE calls held: each batch
    beyond is dropped whole, its calls counted (flushes not), and what was held goes at the
    close, in order. A batch also goes, without a flush, once BATCH calls are held."""
    import threading

    from hil.records import live as L
    gate, entered, writes = threading.Event(), threading.Event(), []

    class Stuck:
        def __init__(self, url, *, app_id, recording_id, blueprint, wait_s, idle):
            self.idle, self.final = idle, False

        def send_many(self, calls):
            entered.set()
            assert gate.wait(30)
            writes.append(list(calls))

        def lift(self, final=False):
            pass

        def end(self, wait_s):
            return f"done {sum(c[0] != 'flush' for w in writes for c in w)} 0"
    monkeypatch.setattr(L, "Relay", Stuck)
    live = L.LiveStream("rerun+http://127.0.0.1:1/proxy", run_id="r", blueprint=None)
    flush = ("flush", (), {})
    per = 100                                 # calls a chunk
    chunks = L.QUEUE // per + 3
    for k in range(chunks):
        for j in range(per):
            live.put(("log", (k, j), {}))
        live.put(flush)
        assert k or entered.wait(30)          # the first batch taken before the next is put
    kept = L.QUEUE // per                     # with the one the relay is sending (it blocks in it)
    assert live.dropped == (chunks - kept) * per, (live.dropped, chunks, kept)
    gate.set()
    summary = live.close()
    assert summary["lost"] is None and summary["dropped"] == live.dropped
    assert writes == [[("log", (k, j), {}) for j in range(per)] + [flush] for k in range(kept)], \
        [len(w) for w in writes]
    writes.clear()
    live = L.LiveStream("rerun+http://127.0.0.1:1/proxy", run_id="r", blueprint=None)
    for j in range(L.BATCH + 1):              # no flush: a batch goes once BATCH calls are held
        live.put(("log", ("nf", j), {}))
    assert len(live._batch) == 1
    assert live.close()["dropped"] == 0
    assert writes == [[("log", ("nf", j), {}) for j in range(L.BATCH)], [("log", ("nf", L.BATCH), {})]]


def _threads(pid: int) -> dict[int, int]:
    """Each thread of ``pid``: its scheduling policy."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(tid)] = os.sched_getscheduler(int(tid))
        except OSError:
            pass              # a thread that has just ended
    return out


def _progress(run_dir) -> int:
    """The samples a running run's metrics.json says it has recorded (0 before it says)."""
    try:
        return int((json.loads((run_dir / "metrics.json").read_text()).get("progress") or {}).get("samples") or 0)
    except (OSError, ValueError):
        return 0                     # not written yet, or being replaced


def _poll(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.1)          # another process's progress: a file to look at, no event


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
@pytest.mark.parametrize("memory, kept_from_start", [(None, True), ("2MiB", False)])
def test_a_viewer_that_connects_late_gets_what_the_server_kept(tmp_path, memory, kept_from_start):
    # issue 27: a viewer that connects to `hil run --serve` after the run has logged 40,000
    # samples gets them from the server's buffer: with the default (1 GiB) from the run's
    # first sample on; with --serve-memory 2MiB only the newest (the oldest went). The
    # late viewer is rerun itself (`rerun --save FILE --connect URL`, the native viewer's
    # way in, writing what it receives); the run is stopped with Ctrl-C once the viewer
    # has received some of it, which ends the stream and the viewer's file.
    port = free_ports(2)
    run_dir = tmp_path / "run"
    args = ["run", "--serve", "--serve-port", str(port), "--duration", "3600", "--max-duration", "3600",
            "--fault", "none", "--quiet", "--out", str(run_dir)] + (["--serve-memory", memory] if memory else [])
    proc, url, printed = start_hil(args)
    got = tmp_path / "late.rrd"
    viewer = None
    try:
        _poll(lambda: _progress(run_dir) >= 40_000 or proc.poll() is not None, 120, "the run never got to 40,000")
        at_connect = _progress(run_dir)
        viewer = subprocess.Popen([rerun_executable(), "--save", str(got), "--connect",
                                   f"rerun+http://127.0.0.1:{port + 1}/proxy"], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, env=dict(os.environ, RERUN_ANALYTICS="0"))
        _poll(lambda: got.exists() and got.stat().st_size > 1_000_000 or proc.poll() is not None, 120,
              "the late viewer received nothing")
        assert proc.poll() is None, "".join(printed)            # still running: the viewer was late, not last
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
        if viewer is not None:
            try:
                viewer.wait(30)                  # the stream ended with the run: it saves and leaves
            except subprocess.TimeoutExpired:
                stop(viewer)
    assert proc.returncode == 130, "".join(printed)
    t = rrd_series(got, ["/tracking/sensor"])["/tracking/sensor"][0]
    mine = rrd_series(run_dir / "run.rrd", ["/tracking/sensor"])["/tracking/sensor"][0]
    assert at_connect >= 40_000 and len(mine) > at_connect
    if kept_from_start:
        assert t[0] == 0.0 and len(t) == len(mine)          # everything, the part before it connected included
        np.testing.assert_array_equal(t, mine)
    else:
        # the oldest dropped: at least the run's first second (2500 samples, about 1 MB of
        # the stream). Not "since half the samples at connect": the server holds the newest
        # 2 MiB of what it received, and under a loaded test suite the relay and the server
        # trailed the lock-step run (the viewer got the run from 1.84 s, connecting at 16 s)
        assert t[0] >= 1.0 and len(t) < len(mine), (t[0], len(t), len(mine))
        np.testing.assert_array_equal(t, mine[-len(t):])   # the newest, as the run recorded them


def test_the_live_envelope_keeps_each_window_s_extremes_and_gaps():
    from hil.records.live import envelope
    v = np.array([0, 5, 1, 2, 3, 3, 3, 3, np.nan, 1, 9, 2, np.nan, np.nan, np.nan, np.nan, 7, 0])
    assert envelope(v, 4).tolist() == [0, 1, 4, 8, 9, 10, 12, 16, 17]
    assert envelope(v, 1).tolist() == list(range(len(v)))
    rng = np.random.default_rng(3)
    w = rng.standard_normal(2500)
    i = envelope(w, 10)
    assert 250 <= len(i) <= 500 and np.all(np.diff(i) > 0)
    assert w[i].max() == w.max() and w[i].min() == w.min()
    for a in range(0, 2500, 10):         # each window's own lowest and highest are among them
        assert {a + int(np.argmin(w[a:a + 10])), a + int(np.argmax(w[a:a + 10]))} <= set(i.tolist())


def test_live_decimate_is_checked_by_its_option(tmp_path, capsys):
    assert cli_main(["run", "--live-decimate", "0", "--out", str(tmp_path / "a")]) == 2
    assert "--live-decimate" in capsys.readouterr().err
    assert RunConfig(clock="realtime").live_every() == 10 and RunConfig().live_every() == 1
    assert RunConfig(clock="realtime", live_decimate=1).live_every() == 1


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
@pytest.mark.parametrize("idle", [False, True])
def test_the_run_s_set_up_waits_for_its_relay_to_be_ready(tmp_path, monkeypatch, idle):
    """The relay's start (rerun's import, the stream opened) is the set-up's, not the
    loop's: the recorder's ``live_ready`` returns once the relay has rerun's threads
    running, and a run waits for it before its first chunk of samples. An idle relay (the
    real-time writer's) is waited for at most ``IDLE_START_S`` and left at SCHED_IDLE
    throughout: ready in that time, or not ready and the wait at its bound."""
    from hil.records import live as L
    from hil.records.process import can_leave_idle
    from hil.records.recording import RerunRecorder
    if idle and not can_leave_idle():
        pytest.skip("this process may not take a child back from SCHED_IDLE (no root, no RLIMIT_NICE)")
    port = free_ports(1)
    proc, got = receiver(tmp_path, port)
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    try:
        rec = RerunRecorder(tmp_path / "rec.rrd", run_id="ready", closed_loop=True, observer=False, live=url,
                            live_idle=idle)
        t0 = time.monotonic()
        # the recorder's own wait for an idle relay; for the lock-step one the same wait with
        # more time than START_S (10 s): under -n 2 it was once not ready within 10 s (what it
        # had said was not kept; the assertion below shows it now), and how long a start
        # takes is the machine's
        ready = rec.live_ready() if idle else rec._live.wait_ready(60.0)
        if idle:
            waited = time.monotonic() - t0
            assert waited < L.IDLE_START_S + 1.0, waited
            assert ready is True or (ready is False and waited >= L.IDLE_START_S - 0.05), (ready, waited)
            _poll(lambda: rec._live._relay is not None, 60, "the relay never started")
            relay = rec._live._relay
            _poll(lambda: set(_threads(relay.proc.pid).values()) == {os.SCHED_IDLE}, 60,
                  "the idle relay's threads never were all at SCHED_IDLE")    # (set by the relay as it starts)
            assert relay.idle
            if ready:
                assert len(_threads(relay.proc.pid)) >= 3               # rerun's own threads, at SCHED_IDLE
        else:        # (what the relay said first, when not ready: its "lost ..." line)
            assert ready is True, (rec._live._relay and rec._live._relay._early, time.monotonic() - t0)
            threads = _threads(rec._live._relay.proc.pid)
            assert len(threads) >= 3, threads                  # rerun's own threads: imported, stream open
        rec.close()
        assert rec._live.lost is None
        if not idle:                                           # a run: the wait comes before any sample
            order = []
            wait, put = L.LiveStream.wait_ready, L.LiveStream.put
            monkeypatch.setattr(L.LiveStream, "wait_ready", lambda self, *a: (order.append("ready"), wait(self, *a))[1])
            monkeypatch.setattr(L.LiveStream, "put", lambda self, call: (
                order.append(call[1][0]) if call[0] == "send_columns" else None, put(self, call))[1])
            m = run(RunConfig(duration_s=0.2, out=str(tmp_path / "run"), progress=False, live=url))
            assert m["status"] == "completed"
            assert "ready" in order and "tracking/sensor" in order, order
            assert order.index("ready") < order.index("tracking/sensor"), order
    finally:
        stop(proc)


def test_a_relay_whose_viewer_never_answers_is_not_waited_for_beyond_its_probe(tmp_path):
    # a peer that accepts and never answers: the set-up's wait ends with the relay's probe
    # (PROBE_S), not START_S, and the stream's end names the reason. That the wait ended on
    # the relay's own "lost" line (not at its deadline) is what shows it: how long the
    # relay took to start is the machine's (8.2 s once under -n 2: Python and the probe)
    from hil.records.recording import RerunRecorder
    from hil.records.relay import PROBE_S
    said = []
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        rec = RerunRecorder(tmp_path / "rec.rrd", run_id="never", closed_loop=True, observer=False,
                            live=f"rerun+http://127.0.0.1:{s.getsockname()[1]}/proxy")
        rec._live._say = said.append
        t0 = time.monotonic()
        assert rec.live_ready() is False
        waited = time.monotonic() - t0
        first = rec._live._relay._early.split(b"\n", 1)[0].decode()     # what the relay said, before close
        rec.close()
    assert first.startswith("lost ") and f"did not answer in {PROBE_S:g} s" in first, (first, waited)
    assert "did not answer in 2 s" in (rec._live.lost or ""), rec._live.lost
    assert len(said) == 1 and "did not answer" in said[0], said


def test_the_relay_s_watchdog_waits_at_each_flush_frame_or_after_watch_s(monkeypatch):
    """The relay's watchdog waits for the viewer at each flush frame (the recording's, each
    chunk), not on a timer of its own beside them; with no flush frame for WATCH_S (a
    campaign between its cases) it waits anyway, so a viewer that stops is still found;
    a wait that times out ends the relay with the reason."""
    import threading

    from hil.records import relay as R
    monkeypatch.setattr(R, "WATCH_S", 0.3)
    flushed, lost = [], []
    ok = threading.Event()

    class Rec:
        def flush(self, timeout_sec):
            flushed.append((timeout_sec, time.monotonic()))
            R.WATCH_S = 600.0         # from now on only a flush frame brings the next wait
            ok.set()
            if len(flushed) == 3:
                raise TimeoutError("timed out")

    monkeypatch.setattr(R, "_lost", lambda e: lost.append(str(e)))     # the real one: os._exit
    done, kick = threading.Event(), threading.Event()
    t = threading.Thread(target=R._watch, args=(Rec(), done, kick), daemon=True)
    t0 = time.monotonic()
    t.start()
    assert ok.wait(30) and flushed[0][0] == R.STALL_S and flushed[0][1] - t0 >= 0.3   # no frame: after WATCH_S
    ok.clear()
    kick.set()                        # a flush frame: the next wait, long before WATCH_S
    assert ok.wait(30) and len(flushed) == 2
    ok.clear()
    kick.set()
    t.join(30)
    assert not t.is_alive() and len(flushed) == 3 and lost == ["timed out"], (flushed, lost)
