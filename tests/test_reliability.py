"""Faults on the bus and in the loop (issue 13): injected on purpose, survived, reported.

Lock-step runs on the in-process node: deterministic (the bus faults are seeded, their
clock is the bench's periods), so every count below is exact for the seed."""
import json
import math
import socket
import time

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_model import protocol as P
from firmware_model.node import VirtualNode
from firmware_model.simserver import SimServer
from hil.errors import ConfigError
from hil.interfaces.faults import BusFault, BusFaultSpecError
from hil.run import RunConfig, run
from hil.records.readback import bus_frames, rrd_events, rrd_series


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return run(RunConfig(out=str(tmp_path_factory.mktemp("clean")), progress=False))


def faulty(tmp_path, *specs, **kw):
    return run(RunConfig(out=str(tmp_path), progress=False, bus_faults=list(specs), **kw))


def both_detected(m):
    return m["diagnosis"]["missed"] == 0 and m["diagnosis"]["false_alarms"] == 0 and \
        all(f["t_detected_s"] is not None for f in m["faults"]) and len(m["faults"]) == 2


# -- the spec ------------------------------------------------------------------------------

@pytest.mark.parametrize("spec, kind, direction, param, start, end, rate", [
    ("dup:cmd@1.0", "dup", "cmd", None, 1.0, None, None),
    ("drop:sensor:1%", "drop", "sensor", None, None, None, 0.01),
    ("delay:cmd:5ms:2%", "delay", "cmd", 0.005, None, None, 0.02),
    ("silent:sensor@1.0-1.2", "silent", "sensor", None, 1.0, 1.2, None),
    ("bus-off:cmd@2.0", "bus-off", "cmd", 0.05, 2.0, None, None),
    ("corrupt:sensor:3:5%", "corrupt", "sensor", 3.0, None, None, 0.05),
    ("babble:cmd:4@0.5-0.6", "babble", "cmd", 4.0, 0.5, 0.6, None),
])
def test_bus_fault_specs_parse(spec, kind, direction, param, start, end, rate):
    f = BusFault.parse(spec)
    assert (f.kind, f.direction, f.param, f.start, f.end, f.rate) == (kind, direction, param, start, end, rate)


@pytest.mark.parametrize("spec, match", [
    ("dup", "expected KIND:DIRECTION"), ("spill:cmd@1", "kind: expected one of"),
    ("drop:both:1%", "direction: expected cmd"), ("drop:cmd:200%", "rate: expected 0 < R <= 100"),
    ("delay:cmd:1%", "delay needs its PARAM"), ("drop:cmd", "needs a time"),
    ("drop:cmd@1.0:2%", "START: expected a time"), ("silent:sensor@1.2-1.0", "END > START"),
    ("delay:cmd:fast:1%", "expected a time like 5ms"), ("dup:cmd:3@1", "takes no PARAM"),
])
def test_bad_bus_fault_specs_get_one_clear_line(spec, match, tmp_path):
    with pytest.raises(BusFaultSpecError, match=match):
        BusFault.parse(spec)
    with pytest.raises(ConfigError, match=match):
        RunConfig(bus_faults=[spec], out=str(tmp_path)).validate()


# -- the bench survives them (lock-step, MPC paper run) ---------------------------------------

def test_one_duplicated_command_costs_one_sample_not_the_run(clean, tmp_path):
    m = faulty(tmp_path, "dup:cmd@1.0")
    assert m["status"] == "completed" and m["timing"]["steps"] == 8025
    assert m["tracking"]["rmse_um"] == pytest.approx(clean["tracking"]["rmse_um"], rel=0.10)
    assert both_detected(m)
    assert m["bus_faults"] == [{"spec": "dup:cmd@1.0", "kind": "dup", "direction": "cmd", "count": 1, "periods": 1}]
    # the node advanced twice for that frame: one reading the bench took but did not answer,
    # and the node held that command again (recorded so)
    assert m["link"]["skipped"] == 1 and m["link"]["not_applied"] == 1
    ev = [e[2] for e in rrd_events(tmp_path / "run.rrd")]
    assert any(e.startswith("bus fault dup:cmd@1.0: frame 0x100 duplicated") for e in ev)


def test_one_percent_duplicates_and_lost_frames_complete_with_counts(clean, tmp_path):
    m = faulty(tmp_path / "dup", "dup:cmd:1%")
    assert m["status"] == "completed" and both_detected(m)
    assert m["tracking"]["rmse_um"] < 1.2 * clean["tracking"]["rmse_um"]
    n = m["bus_faults"][0]["count"]
    assert 50 < n < 120 and m["link"]["skipped"] == n
    m = faulty(tmp_path / "lost", "drop:sensor:1%")
    assert m["status"] == "completed" and both_detected(m) and m["timing"]["steps"] == 8025
    n = m["bus_faults"][0]["count"]
    assert m["link"]["lost"] == n and m["link"]["blind"] == n     # each lost reading: one fallback period
    y = rrd_series(tmp_path / "lost" / "run.rrd")["/tracking/sensor"][1]
    assert np.isnan(y).sum() == n                                   # lost readings are gaps, not values
    m = faulty(tmp_path / "cmd", "drop:cmd:1%")
    assert m["status"] == "completed" and both_detected(m) and m["timing"]["steps"] == 8025
    assert m["link"]["not_applied"] >= m["bus_faults"][0]["count"] - 1


@pytest.mark.parametrize("spec, counter", [
    ("reorder:sensor:1%", "stale"), ("delay:sensor:5ms:2%", "stale"), ("corrupt:sensor:1%", "bad_crc"),
    ("corrupt:cmd:1%", "not_applied"), ("reorder:cmd:1%", "not_applied"), ("delay:cmd:5ms:2%", "not_applied"),
    ("error-frame:sensor:1%", "error_frames"), ("babble:sensor@1.0-1.5", "foreign"),
])
def test_each_fault_kind_is_survived_and_counted(clean, tmp_path, spec, counter):
    m = faulty(tmp_path, spec)
    assert m["status"] == "completed" and m["timing"]["steps"] == 8025
    assert both_detected(m), m["diagnosis"]
    assert m["tracking"]["rmse_um"] < 1.3 * clean["tracking"]["rmse_um"]
    assert m["bus_faults"][0]["count"] > 0 and m["link"][counter] > 0


def test_commands_the_node_refuses_are_counted_by_the_node(tmp_path):
    # corrupt commands fail the node's CRC check; babble lands on unknown ids; the node's own
    # NODE_STATUS counters reach metrics.json
    m = faulty(tmp_path / "c", "corrupt:cmd:1%")
    assert m["truth"]["bad_frames"]["crc"] == m["bus_faults"][0]["count"] == m["node"]["bad_crc"]
    m = faulty(tmp_path / "b", "babble:cmd@1.0-1.2", "error-frame:cmd:1%")
    assert m["status"] == "completed" and both_detected(m)
    assert m["truth"]["bad_frames"]["unknown_id"] + m["truth"]["bad_frames"]["crc"] > 1000
    assert m["truth"]["bad_frames"]["error_frames"] == m["bus_faults"][1]["count"]


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_a_node_whose_sensor_frames_are_lost_is_told_from_a_silent_one(clock, tmp_path):
    # issue 25: every end without readings said "the node is gone", also where only the
    # NODE_SENSOR frames were lost and the node's heartbeat kept coming
    kw = dict(reference="sine:10:1:6", faults=[], duration_s=2.5, node_timeout_s=0.5, progress=False,
              clock=clock)
    m = run(RunConfig(bus_faults=["drop:sensor@1.0-2.5"], out=str(tmp_path / "drop"), **kw))
    assert m["status"] == "failed"
    assert "NODE_STATUS/NODE_TEMPS frames still arrive" in m["error"] and "the node is alive" in m["error"], m["error"]
    m = run(RunConfig(bus_faults=["silent:sensor@1.0"], out=str(tmp_path / "silent"), **kw))
    assert m["status"] == "failed" and "silent on this bus" in m["error"], m["error"]


def test_silence_and_bus_off_are_bridged_without_a_false_diagnosis(tmp_path):
    for spec in ("silent:sensor@1.0-1.2", "bus-off:sensor@2.0", "silent:cmd@1.0-1.2"):
        m = faulty(tmp_path / spec.replace(":", "_"), spec)
        assert m["status"] == "completed", (spec, m["error"])
        assert both_detected(m), (spec, m["diagnosis"])
    m = faulty(tmp_path / "off", "bus-off:cmd:0.3s@2.0")
    assert m["status"] == "completed" and both_detected(m)
    assert m["link"]["send_errors"] == m["link"]["blind"] == 750    # every send in 0.3 s refused, all retried


def test_a_node_that_is_gone_ends_the_run_with_stop_and_the_reason(tmp_path, capsys):
    from hil.cli import main
    rc = main(["run", "--quiet", "--bus-fault", "silent:sensor@1.0", "--out", str(tmp_path)])
    assert rc == 1
    out, err = capsys.readouterr()
    assert "nor any other frame from it" in err and "silent on this bus" in err and "failed" in out
    assert "verdict: FAIL: the run did not complete" in out
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["status"] == "failed" and m["timing"]["steps"] == 2500
    stops = [f for f in bus_frames(tmp_path / "bus.blf", names=("NODE_CONTROL",))["NODE_CONTROL"]
             if f["Request"] == P.REQ_STOP]
    assert len(stops) == 1                                          # STOP went out, after the failure
    ev = rrd_events(tmp_path / "run.rrd")
    assert ev[-1][2].startswith("run failed after 2500 samples: no NODE_SENSOR")
    assert sum(e[2].startswith("bus fault silent:sensor@1.0") for e in ev) == 1   # one event for the window, not 5000


def test_on_missing_ramp_takes_the_command_down_while_readings_are_missing(tmp_path):
    m = faulty(tmp_path, "silent:sensor@1.0-1.2", on_missing="ramp", ramp_v_per_s=250.0)
    assert m["status"] == "completed"
    # the record is a gap there (nothing was measured); the commands sent are in the bus log
    v = rrd_series(tmp_path / "run.rrd")["/voltages/ch2"][1]
    assert np.isnan(v[2502:2995]).all()
    cmds = bus_frames(tmp_path / "bus.blf")["BENCH_CMD"]
    ch2 = np.array([c["Ch2"] for c in cmds[2503:2995]])            # the fallback commands of the silence
    assert np.all(np.diff(ch2) <= 1e-9) and ch2[0] > 5.0 and ch2[-1] == 0.0   # down to 0 V, never up
    assert np.diff(ch2)[np.diff(ch2) < 0][:-1].mean() == pytest.approx(-0.1, abs=0.002)   # 250 V/s


def test_a_summary_of_a_failed_run_never_crashes(tmp_path):
    from hil.commands.run import summary
    for m in ({"status": "failed", "run": {}, "timing": {"steps": 10, "loop_s": None, "wall_s": None}},
              {"status": "failed"},
              {"status": "failed", "run": {"clock": "realtime"}, "timing": {"steps": 5}, "bus": {"load": None}}):
        text = summary(m, "DIR")
        assert "failed" in text


# -- the MPC's solver failures are visible -------------------------------------------------

def test_mpc_solver_failures_are_counted_and_fail_the_verdict(tmp_path, monkeypatch):
    from controllers import tracking
    orig = tracking.MPC.__init__

    def one_iteration(self, *a, **kw):
        orig(self, *a, **{**kw, "max_iter": 1, "exact_shortcut": False})
    monkeypatch.setattr(tracking.MPC, "__init__", one_iteration)
    m = run(RunConfig(out=str(tmp_path), progress=False, duration_s=1.5, faults=[]))
    cs = m["controller_stats"]
    assert cs["mpc_failures"] == cs["mpc_solves"] == m["timing"]["steps"]
    assert m["tracking"]["rmse_um"] < 0.5          # the documented fallback tracks; 0 V would be ~3 µm
    assert not m["verdict"]["passed"] and "MPC solver failure rate" in m["verdict"]["failed"]


def test_osqp_messages_stay_off_stdout_and_crossed_bounds_are_refused(capfd):
    from controllers.tracking import MPC
    mpc = MPC(ts=4e-4, exact_shortcut=False)
    with pytest.raises(ValueError, match="u_min < u_max"):
        MPC(ts=4e-4, u_min=50.0, u_max=10.0)
    capfd.readouterr()
    mpc.u_min, mpc.u_max = 50.0, 10.0           # forced past the constructor's check: OSQP refuses the data
    mpc.step(0.0, np.full(11, 3.0))
    out, _err = capfd.readouterr()
    assert "ERROR" not in out and mpc.failures == 1
    from controllers.tracking import UPDATE_FAILED
    assert mpc.last_status == UPDATE_FAILED


def test_non_finite_inputs_are_refused_at_the_boundary(tmp_path):
    from controllers.ftc import FaultTolerantController
    from controllers.tracking import PID
    ftc = FaultTolerantController(PID(ts=4e-4), ts=4e-4)
    with pytest.raises(ValueError, match="finite measurement"):
        ftc.step_values(float("nan"), np.full(11, 1.0))
    for spec in ("sine:1:nan:5", "step:0.5:1:inf", "sine:inf:1:5"):
        with pytest.raises(ConfigError, match="expected a finite number"):
            run(RunConfig(reference=spec, out=str(tmp_path), progress=False))


# -- the node protects itself --------------------------------------------------------------

def _line(srv, obj) -> dict:
    return srv.handle_line(json.dumps(obj).encode() if not isinstance(obj, bytes) else obj)


class _Holder:
    def __init__(self, cls=VirtualNode):
        self.cls = cls
        self.node = cls(None, seed=0)
        self.node.boot()

    def sim(self):
        return self.node.sim()

    def reset(self, **kw):
        self.node = self.cls(None, **kw)
        self.node.boot()


def test_the_simulation_channel_refuses_bad_requests_and_the_node_keeps_running():
    h = _Holder()
    srv = SimServer("127.0.0.1", 0, h)
    try:
        node = h.node
        node.handle(can.Message(arbitration_id=P.ID_CONTROL, is_fd=True, bitrate_switch=True, is_extended_id=False,
                                data=P.codec("NODE_CONTROL").encode({"Request": P.REQ_START, "WatchdogPeriods": 25,
                                                                     "ChamberSetpoint": 0, "SetpointValid": 0,
                                                                     "LockstepTimeout": 1.0})))
        for req, field in ((b'{"op": "set_noise", "noise_um": NaN}', "noise_um"),
                           ({"op": "set_temperature", "temp_c": float("nan")}, "temp_c"),
                           ({"op": "set_temperature", "temp_c": 1e9}, "temp_c"),
                           ({"op": "fast_forward", "seconds": 1e9}, "seconds"),
                           ({"op": "break_layer", "layer": 9}, "layer"),
                           ({"op": "break_layer", "layer": 2, "when": "time", "at_s": float("inf")}, "at_s"),
                           ({"op": "reset", "seed": -1}, "seed"), ({"op": "set_noise", "nois_um": 1}, "unknown key"),
                           ({"op": "shutdown"}, "op"), (b"[1, 2]", "JSON object"), (b"{not json", "Error"),
                           # issue 25: each of these was answered ok or with a raw TypeError
                           (b'{"op": "break_layer", "layer": 3, "at_s": NaN}', "at_s: expected a finite"),
                           ({"op": "break_layer", "layer": 3, "at_s": 1e308}, "at_s: expected 0..1e+06"),
                           ({"op": ["ping"]}, "op: expected one of"),
                           ({"op": "set_temperature"}, "temp_c: required"),
                           ({"op": "break_layer"}, "layer: required"),
                           ({"op": "fast_forward"}, "seconds: required")):
            ans = _line(srv, req)
            assert ans["ok"] is False and field in ans["error"], (req, ans)
        assert node.state == P.STATE_RUNNING and node.plant.noise_um == 0.003 and not node.pending_faults
        cmd = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)
        node.handle(can.Message(arbitration_id=P.ID_CMD, is_fd=True, bitrate_switch=True, is_extended_id=False,
                                data=cmd.pack(1, 0x7E, *([30000] * 8))))
        assert node.sample == 1 and node.state == P.STATE_RUNNING     # still sampling
        assert _line(srv, {"op": "ping"}) == {"ok": True, "result": "pong"}
    finally:
        srv.close()


def test_the_simulation_channel_is_loopback_only_unless_asked_and_bounds_a_line():
    from firmware_model.node import SimRequestError
    with pytest.raises(SimRequestError, match="loopback only"):
        SimServer("0.0.0.0", 0, _Holder())
    srv = SimServer("127.0.0.1", 0, _Holder())
    try:
        c = socket.create_connection(srv.server_address, timeout=5)
        c.sendall(b"x" * (SimServer and 1 << 20) + b"y" * 100)     # a line longer than 1 MiB, no newline
        deadline = time.monotonic() + 5
        got = b""
        while time.monotonic() < deadline and not got.endswith(b"\n"):
            srv.poll(0.05)
            try:
                c.settimeout(0.05)
                got += c.recv(4096)
            except (TimeoutError, socket.timeout):
                pass
        assert b"longer than" in got
        c.settimeout(1)
        srv.poll(0.05)
        assert c.recv(10) == b""                                 # and the connection is closed
        c.close()
    finally:
        srv.close()


def test_a_client_that_never_reads_is_disconnected_and_never_holds_up_the_others(capsys):
    # issue 25: one poll answered every line of a 64 KiB read (about 4,000 requests) before
    # sending any answer, each send waiting up to 0.5 s for a client that does not read.
    # Now each poll answers one request (or a 200 µs budget's worth) without waiting, and a
    # client whose unread answers outgrow the outbox is dropped: counted, said, and the
    # client that reads is served in between throughout.
    from firmware_model import simserver
    srv = SimServer("127.0.0.1", 0, _Holder())
    flood = socket.create_connection(srv.server_address, timeout=5)
    flood.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    reader = socket.create_connection(srv.server_address, timeout=5)
    flood.setblocking(False)
    line = b'{"op": "truth"}\n'
    try:
        polls, answered, pings, sent = 0, [], 0, 0
        while srv.dropped_clients == 0 and polls < 200_000:
            try:
                sent += flood.send(line * 256)
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                break
            if polls % 50 == 0:                      # the other client: one ping, answered in turn
                reader.sendall(b'{"op": "ping"}\n')
                pings += 1
            answered.append(srv.poll(0.0))
            polls += 1
        assert srv.dropped_clients == 1, (polls, sent)
        assert max(answered) < 1000     # a 200 µs budget per poll, not a 64 KiB read's 4,096 lines
        for _ in range(2000):
            srv.poll(0.0)
        reader.settimeout(2)
        got = b""
        while got.count(b"\n") < pings:
            got += reader.recv(65536)
        assert got.count(b'"pong"') == pings            # every ping answered, none lost to the flood
        assert "disconnected" in capsys.readouterr().err
        ans = srv.handle_line(b'{"op": "truth"}')
        assert ans["result"]["sim_channel"]["dropped_clients"] == 1
        assert len(srv._clients) == 1 and simserver.MAX_OUTBOX < 1 << 20
    finally:
        flood.close()
        reader.close()
        srv.close()


def test_four_clients_that_never_read_leave_the_realtime_node_its_frame_rate():
    # issue 25: four loopback clients writing truth requests without reading took a
    # real-time node from 7,415 NODE_SENSOR frames in 3 s to 27 in 6 s. Counted on the bus,
    # before and while they flood (a rate, compared within this run: no absolute speed).
    import threading
    from hil.interfaces.spec import open_bus, parse_bus
    from hil.run.nodes import NodeProcess
    spec = "hil-ipc:t-flood-" + str(time.monotonic_ns())
    node = NodeProcess(parse_bus(spec), clock="realtime", temperature_c=22.0)
    node.wait_ready()
    bus = open_bus(parse_bus(spec))
    stop = threading.Event()

    def sensor_frames(seconds):
        n, end = 0, time.monotonic() + seconds
        while time.monotonic() < end:
            m = bus.recv(0.05)
            n += m is not None and m.arbitration_id == P.ID_SENSOR
        return n

    def flood():
        host, port = node.sim_address.rsplit(":", 1)
        with socket.socket() as c:
            c.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)   # a small window: it fills in a second
            c.settimeout(0.2)
            c.connect((host, int(port)))
            while not stop.is_set():
                try:
                    c.sendall(b'{"op": "truth"}\n' * 512)
                except (TimeoutError, socket.timeout):
                    pass
                except OSError:             # disconnected by the node
                    return
    threads = [threading.Thread(target=flood, daemon=True) for _ in range(4)]
    try:
        sensor_frames(0.5)
        before = sensor_frames(1.5) / 1.5
        for t in threads:
            t.start()
        during = sensor_frames(3.0) / 3.0
        stop.set()
        for t in threads:
            t.join(5)
        truth = node.sim.truth()                   # the reading client is served after it all
    finally:
        stop.set()
        bus.shutdown()
        err = node.close()
    assert before > 500, before                    # the node samples on its own clock (2,500/s)
    assert during > 0.5 * before, (before, during)
    assert truth["sim_channel"]["dropped_clients"] == 4, truth["sim_channel"]
    assert err.count("disconnected") == 4, err


def test_hil_node_refuses_a_remote_simulation_channel_without_the_flag(capsys):
    from hil.cli import main
    assert main(["node", "--bus", "hil-ipc:t-remote", "--sim", "0.0.0.0:0"]) == 2
    assert "loopback only" in capsys.readouterr().err


def test_a_silent_bench_sends_a_lockstep_node_process_to_safe(tmp_path):
    # the node as its own process (lock-step), the bench stops sending: the wall-clock watchdog
    spec = "hil-ipc:t-silent-" + str(time.monotonic_ns())
    from hil.interfaces.spec import open_bus, parse_bus
    from hil.run.nodes import NodeProcess
    node = NodeProcess(parse_bus(spec), clock="lockstep", temperature_c=22.0)
    node.wait_ready()
    bus = open_bus(parse_bus(spec))
    try:
        ctrl = P.codec("NODE_CONTROL")
        bus.send(P.fd_frame(P.ID_CONTROL, ctrl.encode({"Request": P.REQ_START, "WatchdogPeriods": 25,
                                                       "ChamberSetpoint": 0, "SetpointValid": 0,
                                                       "LockstepTimeout": 0.2})))
        cmd = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)
        for c in range(1, 16):                             # a command every 20 ms keeps it running...
            bus.send(P.fd_frame(P.ID_CMD, cmd.pack(c, 0x7E, *([40000] * 8))))
            time.sleep(0.02)
        assert node.sim.truth()["state"] == "running"
        time.sleep(1.0)                                    # ...then nothing for 0.2 s and more
        t = node.sim.truth()
        assert t["state"] == "safe" and t["watchdog_trips"] == 1
    finally:
        bus.shutdown()
        node.close()


def test_a_lockstep_node_process_gives_the_in_process_run_exactly(tmp_path):
    # issue 22: a NODE_STATUS that reached the bench before the reading it follows ended the
    # bench's wait for that reading; the lock-step clock then sent a fallback command, which a
    # lock-step node takes as one more sample (64 fallbacks and 6 skipped readings in the paper
    # run over hil-ipc, the breakdowns at other times). A node process must give what the node
    # in this process gives, frame for frame. Issue 28: the process runs the Python firmware
    # (hil node --firmware python), this one the default (the C, where built): the same run.
    from firmware_model.node import default_firmware
    from hil.interfaces.spec import parse_bus
    from hil.run import RunConfig, run
    from hil.run.nodes import NodeProcess
    spec = "hil-ipc:t-ls-" + str(time.monotonic_ns())
    node = NodeProcess(parse_bus(spec), clock="lockstep", temperature_c=23.0, firmware="python")
    try:
        hello = node.wait_ready()
        sim = hello.split("simulation channel ", 1)[1].split(",", 1)[0].strip()
        kw = dict(reference="sine:5:1:6", duration_s=1.2, faults=["3@max>0.3"], progress=False)
        ext = run(RunConfig(bus=spec, node="external", sim=sim, out=str(tmp_path / "ext"), **kw))
    finally:
        node.close()
    own = run(RunConfig(out=str(tmp_path / "own"), **kw))
    assert ext["status"] == own["status"] == "completed", ext["error"]
    assert ext["node"]["firmware"] == "python" and own["node"]["firmware"] == default_firmware()
    assert ext["link"]["blind"] == ext["link"]["skipped"] == 0, ext["link"]
    assert ext["tracking"] == own["tracking"] and ext["faults"] == own["faults"]
    assert ext["bus"]["tx_frames"] == own["bus"]["tx_frames"] == 3000 + 2     # the commands, START and STOP


# -- property-based: nothing a frame or a request holds can break the node -----------------------

CMD_T = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)
CTRL = P.codec("NODE_CONTROL")
valid_frames = st.one_of(
    st.builds(lambda c, e, codes: can.Message(arbitration_id=P.ID_CMD, is_fd=True, bitrate_switch=True,
                                              is_extended_id=False, data=CMD_T.pack(c, e, *codes)),
              st.integers(0, 255), st.integers(0, 255), st.lists(st.integers(0, 65535), min_size=8, max_size=8)),
    st.builds(lambda r, w, sp, v, t: can.Message(arbitration_id=P.ID_CONTROL, is_fd=True, bitrate_switch=True,
                                                 is_extended_id=False,
                                                 data=CTRL.encode({"Request": r, "WatchdogPeriods": w,
                                                                   "ChamberSetpoint": sp, "SetpointValid": v,
                                                                   "LockstepTimeout": t / 100})),
              st.integers(0, 255), st.integers(0, 255), st.integers(-32768, 32767).map(lambda x: x / 100),
              st.integers(0, 1), st.integers(0, 255)))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(valid_frames, min_size=1, max_size=60), st.sampled_from(["lockstep", "realtime"]))
def test_frames_with_a_valid_crc_and_any_content_never_break_the_node(node_cls, msgs, clock):
    # on both firmwares (the node_cls fixture: Python, C)
    now = [0.0]
    node = node_cls(None, seed=2, clock=clock, wall=lambda: now[0])
    node.boot()
    for m in msgs:
        node.handle(m)
        if clock == "realtime":
            node.tick()
        now[0] += 0.001
        node.poll()
        assert np.all((node.volts >= 0.0) & (node.volts <= 100.0))
        assert node.state in (P.STATE_READY, P.STATE_RUNNING, P.STATE_SAFE)
        assert 1 <= node.watchdog_periods <= 255 and node.lockstep_timeout_s > 0   # never switched off


json_values = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20)),
                           lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=10), c, max_size=4),
                           max_leaves=10)
ops = st.sampled_from(["break_layer", "set_temperature", "fast_forward", "set_noise", "truth", "reset", "ping",
                       "nope", None])
requests = st.one_of(
    st.builds(lambda op, kw: json.dumps({"op": op, **kw}).encode(), ops,
              st.dictionaries(st.sampled_from(["layer", "at_s", "when", "temp_c", "seconds", "noise_um",
                                               "disturbance_um", "seed", "clock", "temperature_c", "x"]),
                              json_values, max_size=4)),
    st.binary(max_size=200))


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.lists(requests, min_size=1, max_size=20))
def test_any_simulation_channel_line_is_answered_and_never_breaks_the_node(node_cls, lines):
    h = _Holder(node_cls)
    srv = SimServer.__new__(SimServer)       # the request handling alone, without a socket
    srv.holder, srv.between = h, None
    for line in lines:
        ans = srv.handle_line(line)
        assert set(ans) in ({"ok", "result"}, {"ok", "error"})
        json.dumps(ans, allow_nan=False)     # an answer is always valid JSON
        node = h.node
        assert np.all((node.volts >= 0.0) & (node.volts <= 100.0))
        assert 1 <= node.watchdog_periods <= 255 and node.lockstep_timeout_s > 0
        assert math.isfinite(node.plant.noise_um) and 0 <= node.plant.noise_um <= 1.0
        assert math.isfinite(node.plant.temperature_c)
        node.tick()                           # and it still samples


def test_babble_is_counted_in_frames_and_by_the_node(tmp_path):
    # issue 24: "125 injected" counted periods, and the node's counts of the junk were not
    # in metrics.json
    m = run(RunConfig(reference="sine:5:1:5", duration_s=1.2, faults=[], bus_faults=["babble:cmd@1.0-1.05"],
                      out=str(tmp_path), progress=False))
    assert m["status"] == "completed"
    bf = m["bus_faults"][0]
    assert bf["periods"] == 125 and bf["count"] == 8 * bf["periods"]      # 8 junk frames a period (default)
    node = m["node"]
    # every junk frame is refused by the node and counted by class (an id it does not take;
    # one that happens to hit a command's id fails its length or its CRC)
    assert node["bad_unknown_id"] + node["bad_length"] + node["bad_crc"] == bf["count"]
    assert node["bad_unknown_id"] > 0.9 * bf["count"]
