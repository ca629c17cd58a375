"""The node's firmware: protocol, clamping, watchdog, bad frames, fault injection."""
import os

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_model import protocol as P
from firmware_model.node import VirtualNode

CMD = P.codec("BENCH_CMD")
CMD_T = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)
CONTROL = P.codec("NODE_CONTROL")
SENSOR = P.codec("NODE_SENSOR")


@pytest.fixture(autouse=True)
def _each_firmware(node_cls, monkeypatch):
    """Every test of this file runs on both firmwares: ``VirtualNode`` below is the node class
    of the ``firmware`` fixture (Python, or the C of firmware_model/firmware)."""
    monkeypatch.setitem(globals(), "VirtualNode", node_cls)


def frame(fid, data, fd=True):
    return can.Message(arbitration_id=fid, is_extended_id=False, is_fd=fd, bitrate_switch=fd, data=data)


def control(req, wd=25, setpoint=None, timeout=1.0):
    return frame(P.ID_CONTROL, CONTROL.encode({"Request": req, "WatchdogPeriods": wd,
                                               "ChamberSetpoint": setpoint or 0, "SetpointValid": int(setpoint is not None),
                                               "LockstepTimeout": timeout}))


def cmd(counter, codes, enable=0xFF):
    """A BENCH_CMD with raw DAC codes (CRC computed)."""
    return frame(P.ID_CMD, CMD_T.pack(counter & 0xFF, enable, *codes))


def running_node(**kw):
    node = VirtualNode(None, seed=1, **kw)
    node.boot()
    node.handle(control(P.REQ_START))
    assert node.state == P.STATE_RUNNING
    return node


# -- DBC and codec ---------------------------------------------------------------------

def test_dbc_has_every_message_as_can_fd_with_the_ids_the_code_uses():
    db = P.load_database()
    ids = {m.name: m.frame_id for m in db.messages}
    assert ids == {"NODE_CONTROL": P.ID_CONTROL, "BENCH_CMD": P.ID_CMD, "NODE_SENSOR": P.ID_SENSOR,
                   "NODE_STATUS": P.ID_STATUS, "NODE_TEMPS": P.ID_TEMPS}
    assert all(m.is_fd for m in db.messages)
    assert all(m.length in P.CAN_FD_DLCS for m in db.messages)


@pytest.mark.parametrize("name", [m.name for m in P.load_database().messages])
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_dbc_round_trip_of_every_message_fast_codec_equals_cantools(name, data):
    msg = P.load_database().get_message_by_name(name)
    values = {}
    for s in msg.signals:
        lo, hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
        raw = data.draw(st.integers(lo, hi), label=s.name)
        values[s.name] = raw * s.scale + s.offset
    c = P.codec(name)
    ref = msg.encode(values, scaling=True, strict=False)
    assert c.encode(values, seal=False) == ref            # a Crc given as any other signal
    back = c.decode(ref)
    cant = msg.decode(ref, decode_choices=False)
    for k in values:
        assert back[k] == pytest.approx(cant[k], abs=1e-9)
    # sealed: the Crc is computed, and cantools reads the same frame
    sealed = c.encode(values)
    assert c.crc_ok(sealed)
    cant = msg.decode(sealed, decode_choices=False)
    assert all(cant[k] == pytest.approx(values[k], abs=1e-9) for k in values if k != "Crc")
    # the tuple path (generated from the DBC) agrees on raw values, and computes the same Crc
    raws = tuple(int(round((values[s.name] - s.offset) / s.scale)) for s in msg.signals if s.name != "Crc")
    assert c.pack(*raws) == sealed
    assert c.unpack(sealed) == raws


def test_fast_codec_rejects_out_of_range_and_wrong_length():
    with pytest.raises(P.ProtocolError, match="Ch1"):
        CMD.encode({"Counter": 0, **P.enable_bits(0), **{f"Ch{i}": 150.0 if i == 1 else 0 for i in range(1, 9)}})
    with pytest.raises(P.ProtocolError, match=r"Ch2: expected a finite number"):
        CMD.encode({"Counter": 0, **P.enable_bits(0), **{f"Ch{i}": float("nan") if i == 2 else 0 for i in range(1, 9)}})
    with pytest.raises(P.ProtocolError, match="expected 20 data bytes"):
        CMD.decode(bytes(8))
    # the round trip above covers both layouts the DBC has (words of <= 64 bits, and one
    # integer when a signal crosses a word)
    layouts = {m.name: P.codec(m.name).layout for m in P.load_database().messages}
    assert layouts["NODE_SENSOR"] == "words" and layouts["BENCH_CMD"] == "words"
    assert "integer" in layouts.values()
    with pytest.raises(P.ProtocolError, match=r"NODE_SENSOR\.State: raw value 16 outside 0\.\.15"):
        SENSOR.pack(0, 16, 0, 0, 0, 0)
    with pytest.raises(P.ProtocolError, match=r"BENCH_CMD\.Ch3: raw value -1 outside 0\.\.65535"):
        CMD_T.pack(0, 3, 0, 0, -1, 0, 0, 0, 0, 0)
    with pytest.raises(P.ProtocolError, match=r"BENCH_CMD\.Enable\*: raw value 256 outside 0\.\.255"):
        CMD_T.pack(0, 256, 0, 0, 0, 0, 0, 0, 0, 0)
    with pytest.raises(P.ProtocolError, match=r"NODE_SENSOR\.Sensor: expected a raw integer"):
        SENSOR.pack(0, 1, 0, 0, 1.5, 0)
    with pytest.raises(P.ProtocolError, match="expected 6 values"):
        SENSOR.pack(0, 1)
    assert P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS) is P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS)
    with pytest.raises(P.ProtocolError, match="no signal 'AdcCode'"):
        P.tuple_codec("NODE_SENSOR", ("Counter", "AdcCode"))   # a renamed signal is refused by name
    with pytest.raises(P.ProtocolError, match="one-bit signals Counter1"):
        P.tuple_codec("BENCH_CMD", ("Counter*",))


def _codecs():
    """Every DBC message's codec, and the two tuple codecs of the period's frames."""
    return [P.codec(m.name) for m in P.load_database().messages] + [CMD_T, P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS)]


@pytest.mark.skipif(P._pzcodec is None and not os.environ.get("HIL_REQUIRE_C"),
                    reason="the codec's C extension is not built (the generated Python is tested alone)")
def test_the_compiled_codec_gives_the_generated_pythons_frames_values_and_errors():
    rng = np.random.default_rng(7)
    for c in _codecs():
        assert c._pack is not c.py_pack and c._unpack is not c.py_unpack, c.name   # the C path is in use
        for _ in range(3000):
            raws = tuple(int(rng.integers(lo, hi, endpoint=True)) for _st, _w, _sb, lo, hi in c._fields)
            data = c._pack(*raws)
            assert data == c.py_pack(*raws), (c.name, raws)
            assert c._unpack(data) == c.py_unpack(data) == raws
            bad = bytearray(data)                                  # one flipped bit, or any bytes at all
            bad[int(rng.integers(len(bad)))] ^= 1 << int(rng.integers(8))
            noise = rng.integers(0, 256, len(data), dtype=np.uint8).tobytes()
            for d in (bytes(bad), noise, bytearray(noise)):
                assert c._unpack(d) == c.py_unpack(d), (c.name, d)
        lo, hi = c._fields[0][3], c._fields[0][4]
        rest = [f[3] for f in c._fields[1:]]
        for v, err in ((hi + 1, ValueError), (lo - 1, ValueError), (1 << 80, ValueError), (1.0, TypeError),
                       ("1", TypeError)):
            for f in (c._pack, c.py_pack):
                with pytest.raises(err):
                    f(v, *rest)
        for f in (c._pack, c.py_pack):
            with pytest.raises(TypeError):
                f(*rest)                                         # one value short
    with pytest.raises(ValueError, match="expected 12 data bytes, got 11"):
        P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS).raw_unpack(bytes(11))


def test_without_the_compiled_codec_the_generated_python_codes_the_same_frames(tmp_path):
    """PIEZO_HIL_PURE_PYTHON=1 (or an install without a compiler) runs the generated Python."""
    import subprocess
    import sys
    code = ("from firmware_model import protocol as P\n"
            "c = P.tuple_codec('BENCH_CMD', P.CMD_FIELDS)\n"
            "assert P._pzcodec is None and c._pack is c.py_pack and c._unpack is c.py_unpack\n"
            "print(c.pack(3, 0x7E, *range(1000, 9000, 1000)).hex())\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PIEZO_HIL_PURE_PYTHON": "1"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == CMD_T.pack(3, 0x7E, *range(1000, 9000, 1000)).hex()


def test_crc_is_ccitt_false_over_the_payload_and_the_frame_id():
    assert P.crc16(b"123456789") == 0x29B1                  # the CRC-16/CCITT-FALSE check value
    data = CMD_T.pack(7, 0x7E, *range(1000, 1008))
    assert CMD_T.unpack(data) == (7, 0x7E, *range(1000, 1008))
    assert int.from_bytes(data[18:20], "little") == P.crc16(data[:18] + P.ID_CMD.to_bytes(2, "little"))
    for bit in range(8 * 18):                               # every single flipped payload bit is caught
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert CMD_T.unpack(bytes(bad)) is None
    # the data ID: a NODE_SENSOR payload is not a valid frame of another id
    s = SENSOR.pack(1, 2, 0, 0, 5, 6)
    assert SENSOR.crc_ok(s) and not P.codec("NODE_CONTROL").crc_ok(s[:8])
    # the node drops it: a random payload with a bad CRC never reaches the DAC
    node = running_node()
    bad = bytearray(data)
    bad[5] ^= 0x10
    node.handle(frame(P.ID_CMD, bytes(bad)))
    assert node.bad.crc == 1 and np.all(node.codes == 0)
    node.handle(frame(P.ID_CMD, data))
    assert list(node.codes) == list(range(1000, 1008))


def test_dbc_is_in_physical_units_with_cycle_times_and_value_tables():
    db = P.load_database()
    assert db.version == "piezo-hil 2"
    cmd_msg, sensor = db.get_message_by_name("BENCH_CMD"), db.get_message_by_name("NODE_SENSOR")
    assert cmd_msg.cycle_time == sensor.cycle_time == 0.4
    assert db.get_message_by_name("NODE_STATUS").cycle_time == 100
    assert cmd_msg.get_signal_by_name("Ch1").unit == "V" and cmd_msg.get_signal_by_name("Ch1").maximum == 100
    assert sensor.get_signal_by_name("Sensor").unit == "V"
    assert {s.name for s in cmd_msg.signals} >= {f"Enable{i}" for i in range(1, 9)}
    full = CMD_T.pack(1, 0x81, *([65535] * 8))
    d = db.decode_message("BENCH_CMD", full)
    assert d["Enable1"] == "on" and d["Enable2"] == "off" and d["Ch1"] == pytest.approx(100.0)
    assert db.decode_message("NODE_SENSOR", SENSOR.pack(0, 3, 0, 0, 262143, 0))["State"] == "safe"
    assert all(n.comment for n in db.nodes) and all(m.comment for m in db.messages)


def test_bus_load_of_one_period_fits_half_the_bus():
    # BENCH_CMD 20 B + NODE_SENSOR 12 B per 400 µs at 1 Mbit/s nominal, 5 Mbit/s data, worst-case
    # stuffing: 33 nominal + 240 data bits and 33 + 155 -> 144.6 µs, plus the 10 Hz frames.
    assert P.frame_bits(20) == (33, 240)
    assert P.frame_bits(12) == (33, 155)
    load = P.period_load()
    assert 0.35 < load < 0.5


def test_classic_frame_worst_case_is_the_textbook_135_bits():
    # 11-bit id, 8 data bytes: 111 bits + 24 worst-case stuff bits = 135 (incl. 3-bit intermission)
    assert P.frame_bits(8, fd=False) == (135, 0)
    with pytest.raises(P.ProtocolError, match="CAN FD frame"):
        P.frame_bits(13)


def test_bus_load_counts_messages():
    msgs = [frame(P.ID_CMD, bytes(20)) for _ in range(2500)]
    assert P.bus_load(msgs, 1.0) == pytest.approx(2500 * (33e-6 + 240 / 5e6))
    # the same frames as shape tuples, or as shape -> count (what the bench's bus log keeps)
    mixed = msgs + [frame(P.ID_SENSOR, bytes(12)) for _ in range(2500)]
    shapes = [P.frame_shape(m) for m in mixed]
    counts = {(20, True, True, False): 2500, (12, True, True, False): 2500}
    assert P.bus_load(shapes, 1.0) == pytest.approx(P.bus_load(mixed, 1.0), rel=1e-12)
    assert P.bus_load(counts, 1.0) == pytest.approx(P.bus_load(mixed, 1.0), rel=1e-12)
    assert P.bus_load(mixed, 1.0) > P.bus_load(msgs, 1.0)


# -- state machine, clamping, watchdog ---------------------------------------------------------

def test_boot_ready_running_and_lockstep_advances_one_sample_per_command():
    node = running_node()
    s0 = node.sample
    for k in range(1, 11):
        node.handle(cmd(k, [30000] * 8))
    assert node.sample == s0 + 10


def test_ready_state_drives_nothing():
    node = VirtualNode(None, seed=1)
    node.boot()
    node.handle(cmd(1, [65535] * 8))
    assert node.state == P.STATE_READY
    assert np.all(node.channel_volts() == 0.0)
    assert node.bad.wrong_state == 1


def test_channels_are_clamped_and_disabled_channels_are_zero():
    node = running_node()
    node.handle(cmd(1, [65535] * 8, enable=0b01111110))
    v = node.volts
    assert v[0] == 0.0 and v[7] == 0.0
    assert np.allclose(v[1:7], 100.0)
    node.codes[:] = 10 ** 6  # even a corrupt code register cannot exceed 100 V
    assert np.all(node.channel_volts() <= 100.0)


def test_watchdog_puts_every_channel_to_zero_and_reports_it(bus_pair):
    a, b = bus_pair
    node = VirtualNode(b, seed=1, clock="realtime")
    node.boot()
    node.handle(control(P.REQ_START, wd=5))
    node.handle(cmd(1, [40000] * 8))
    node.tick()
    assert node.state == P.STATE_RUNNING and node.volts.max() > 0
    for _ in range(6):  # no command for more than 5 periods
        node.tick()
    assert node.state == P.STATE_SAFE
    assert node.watchdog_trips == 1
    node.tick()
    assert np.all(node.volts == 0.0)
    statuses = [P.codec("NODE_STATUS").decode(bytes(m.data)) for m in iter(lambda: a.recv(0), None)
                if m.arbitration_id == P.ID_STATUS]
    assert statuses[-1]["State"] == P.STATE_SAFE and statuses[-1]["SafeReason"] == P.SAFE_WATCHDOG
    node.handle(control(P.REQ_RESET))
    assert node.state == P.STATE_READY


def test_lockstep_watchdog_counts_invalid_commands():
    node = running_node()
    node.handle(control(P.REQ_NONE, wd=3))
    node.handle(cmd(1, [40000] * 8))
    for _ in range(4):
        node.handle(frame(P.ID_CMD, bytes(8)))  # wrong length: not a valid command
    assert node.state == P.STATE_SAFE


def test_every_bad_frame_class_is_counted():
    node = running_node()
    node.handle(cmd(1, [100] * 8))
    node.handle(frame(0x555, bytes(8)))                     # unknown id
    node.handle(frame(P.ID_CMD, bytes(19)))                 # wrong length
    node.handle(can.Message(arbitration_id=P.ID_CMD, is_fd=False, is_extended_id=False, data=bytes(8)))  # not FD
    node.handle(cmd(1, [100] * 8))                          # stale repeat of counter 1
    node.handle(cmd(5, [100] * 8))                          # jump 1 -> 5 (applied, counted)
    node.handle(frame(P.ID_CONTROL, CONTROL.encode({"Request": 9, "WatchdogPeriods": 25, "ChamberSetpoint": 0,
                                                    "SetpointValid": 0, "LockstepTimeout": 1.0})))  # request out of range
    node.handle(control(P.REQ_NONE, setpoint=200.0))       # setpoint out of range
    b = node.bad
    assert (b.unknown_id, b.wrong_length, b.counter, b.out_of_range) == (1, 2, 2, 2)
    assert node.last_counter == 5


frames = st.builds(
    lambda fid, data, fd, ext, rtr: can.Message(arbitration_id=fid, data=data, is_fd=fd, is_extended_id=ext,
                                                 is_remote_frame=rtr and not fd, bitrate_switch=fd),
    fid=st.one_of(st.sampled_from([P.ID_CMD, P.ID_CONTROL, P.ID_SENSOR, P.ID_STATUS]), st.integers(0, 0x7FF)),
    data=st.one_of(st.binary(min_size=0, max_size=8), st.sampled_from([12, 16, 20, 24, 64]).flatmap(
        lambda n: st.binary(min_size=n, max_size=n))),
    fd=st.booleans(), ext=st.booleans(), rtr=st.booleans())


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(frames, min_size=1, max_size=40), st.sampled_from(["lockstep", "realtime"]))
def test_no_frame_crashes_the_node_or_drives_a_channel_outside_0_100_v(msgs, clock):
    node = VirtualNode(None, seed=2, clock=clock)
    node.boot()
    node.handle(control(P.REQ_START))
    for m in msgs:
        node.handle(m)
        if clock == "realtime":
            node.tick()
        assert np.all((node.volts >= 0.0) & (node.volts <= 100.0))
        assert node.state in (P.STATE_READY, P.STATE_RUNNING, P.STATE_SAFE)


# -- fault injection and ground truth --------------------------------------------------------

def test_fault_at_time_and_at_next_maximum():
    node = running_node()
    sim = node.sim()
    sim.break_layer(2, when="time", at_s=0.01)
    sim.break_layer(4, when="max", at_s=0.0)
    for k in range(1, 2501):  # 1 s of a 2 Hz sine, 0-100 V
        code = int(65535 * (1 - np.cos(2 * np.pi * 2 * k / 2500)) / 2)
        node.handle(cmd(k, [code] * 8, enable=0b01111110))
    truth = sim.truth()
    f = {x["layer"]: x["t_fault_s"] for x in truth["faults"]}
    assert f[2] == pytest.approx(0.01, abs=1 / 2500)
    # 2 Hz sine: first maximum at 0.25 s (+ the stack's lag); the detector fires within ~20 ms after
    assert 0.25 < f[4] < 0.28
    assert truth["alive"] == [1, 0, 1, 0, 1, 1, 1, 1]
    with pytest.raises(ValueError, match="layer"):
        sim.break_layer(9)


def test_a_real_time_node_counts_fault_times_from_the_run_not_from_its_boot():
    # a real-time node samples from boot; the bench starts its run seconds later. Counting
    # fault times from boot fired "3@0.01" before the run and put the paper run's two
    # breakdowns both at 1.05 s of the run, reported at 3.41 s (after its end)
    node = VirtualNode(None, seed=1, clock="realtime")
    node.boot()
    sim = node.sim()
    sim.break_layer(2, when="time", at_s=0.01)
    sim.break_layer(4, when="max", at_s=0.0)
    for _ in range(5000):            # 2 s in READY, as while the bench sets up
        node.tick()
    assert sim.truth()["faults"] == [] and all(sim.truth()["alive"])
    node.handle(control(P.REQ_START))
    first = node.sample + 1          # the Sample of the run's first reading: run time 0
    for k in range(1, 2501):         # 1 s of a 2 Hz sine, one command a tick
        code = int(65535 * (1 - np.cos(2 * np.pi * 2 * k / 2500)) / 2)
        node.handle(cmd(k, [code] * 8, enable=0b01111110))
        node.tick()
    f = {x["layer"]: x for x in sim.truth()["faults"]}
    assert f[2]["t_fault_s"] == pytest.approx(0.01, abs=1 / 2500)
    assert f[2]["t_fault_s"] == pytest.approx((f[2]["sample"] - first) / 2500)
    assert 0.25 < f[4]["t_fault_s"] < 0.28      # the sine's first maximum, as in lock-step


def test_set_temperature_and_fast_forward_soak():
    node = VirtualNode(None, seed=0)
    node.boot()
    sim = node.sim()
    sim.set_temperature(40.0)
    assert sim.truth()["psi"] == pytest.approx(1.071, abs=1e-3)
    node.chamber.set_setpoint(45.0)
    sim.fast_forward(3600.0)
    assert node.chamber.internal == pytest.approx(45.0, abs=0.1)
    node.handle(control(P.REQ_START))
    with pytest.raises(ValueError, match="running"):
        sim.fast_forward(1.0)


def test_sensor_frame_carries_the_adc_code_of_the_displacement(bus_pair):
    a, b = bus_pair
    node = VirtualNode(b, seed=0)
    node.sim().set_noise(noise_um=0.0, disturbance_um=0.0)
    node.service()
    a.send(control(P.REQ_START))
    node.service()
    for k in range(1, 2501):
        a.send(cmd(k, [32768] * 8, enable=0b01111110))
        node.service()
    last = [m for m in iter(lambda: a.recv(0), None) if m.arbitration_id == P.ID_SENSOR][-1]
    v = SENSOR.decode(bytes(last.data))
    el = node.el
    um = v["Sensor"] / el.sensor_v_per_um + el.sensor_zero_um     # the calibration the DBC comment gives
    assert um == pytest.approx(node.plant.displacement_um, abs=1e-4)
    assert v["Sample"] == 2500 and v["Counter"] == 2500 & 0xFF


def test_lockstep_pump_stops_after_a_command_and_leaves_later_frames_queued(bus_pair):
    a, b = bus_pair
    node = VirtualNode(b, seed=0)
    a.send(control(P.REQ_START))
    a.send(cmd(1, [1000] * 8))
    a.send(cmd(2, [1000] * 8))
    assert node.pump() == 2                 # START, then the first command: one sample
    assert node.sample == 1 and node.cmd_counter == 1
    assert node.pump() == 1 and node.sample == 2 and node.cmd_counter == 2
    a.send(control(P.REQ_STOP))
    a.send(control(P.REQ_NONE))
    assert node.pump() == 2                 # no command queued: it drains everything
    assert node.state == P.STATE_READY
    sensors = [SENSOR.decode(bytes(m.data)) for m in iter(lambda: a.recv(0), None)
               if m.arbitration_id == P.ID_SENSOR]
    assert [s["Sample"] for s in sensors] == [0, 1, 2]   # sample 0 on START, one per command


def test_fast_frame_paths_equal_their_reference_forms():
    ref = can.Message(arbitration_id=P.ID_CMD, is_extended_id=False, is_fd=True, bitrate_switch=True,
                      data=bytes(range(20)))
    fast = P.fd_frame(P.ID_CMD, bytes(range(20)))
    assert fast.equals(ref, timestamp_delta=None) and isinstance(fast, can.Message)
    import copy
    twin = copy.deepcopy(fast)
    assert twin.equals(fast, timestamp_delta=None) and twin.data is not fast.data
    twin.data[0] = 99
    assert fast.data[0] == 0                      # an independent copy


def test_sim_port_noise_and_disturbance_reach_the_physics():
    # set_noise(disturbance_um=0) must silence d(t) in the plant's own period, not only in
    # its Python helper: with 0 V on every channel the stack then stays at rest
    node = VirtualNode(None, seed=3)
    node.sim().set_noise(noise_um=0.0, disturbance_um=0.0)
    xs = [node.plant.step(np.zeros(8)) for _ in range(5000)]
    assert max(abs(x) for x in xs) == 0.0 and node.plant.measure() == 0.0
    node.sim().set_noise(disturbance_um=0.05)
    xs = [node.plant.step(np.zeros(8)) for _ in range(2500)]
    assert max(abs(x) for x in xs) > 1e-3
    with pytest.raises(ValueError, match="disturbance_um"):
        node.sim().set_noise(disturbance_um=-0.1)


# -- freshness and the lock-step wall-clock watchdog (issue 13) -------------------------------

def test_replayed_commands_are_refused_and_the_bench_can_resynchronise():
    node = running_node()
    node.handle(control(P.REQ_NONE, wd=255))       # 50 refused commands in a row would trip 25 periods
    sent = [cmd(k, [1000 + k] * 8) for k in range(1, 60)]
    for m in sent:
        node.handle(m)
    assert node.last_counter == 59
    before = node.bad.counter
    for age in range(2, 51):                       # replays of frames 2..50 periods old
        node.handle(sent[-age])
        assert node.last_counter == 59 and node.codes[0] == 1059, age   # never applied
    assert node.bad.counter - before == 49
    node.handle(sent[-1])                          # the immediate repeat: stale
    assert node.codes[0] == 1059
    node.handle(cmd(62, [2000] * 8))               # 59 -> 62: applied (two commands lost), counted
    assert node.last_counter == 62 and node.codes[0] == 2000
    # after a long outage the bench's counter lies outside the window: three in sequence resync
    node.handle(cmd(200, [3000] * 8))
    node.handle(cmd(201, [3000] * 8))
    assert node.codes[0] == 2000
    node.handle(cmd(202, [3000] * 8))
    assert node.last_counter == 202 and node.codes[0] == 3000


def test_a_silent_bench_in_lockstep_sends_the_node_to_safe_within_the_timeout():
    now = [100.0]
    node = VirtualNode(None, seed=1, wall=lambda: now[0])
    node.boot()
    node.handle(control(P.REQ_START, timeout=0.5))
    node.handle(cmd(1, [40000] * 8))
    assert node.state == P.STATE_RUNNING and node.volts.max() > 0
    now[0] += 0.4
    node.poll()
    assert node.state == P.STATE_RUNNING          # within the timeout
    node.handle(cmd(2, [40000] * 8))              # a valid command refreshes it
    now[0] += 0.45
    node.poll()
    assert node.state == P.STATE_RUNNING
    now[0] += 0.1                                  # 0.55 s without a valid command
    node.poll()
    assert node.state == P.STATE_SAFE and node.safe_reason == P.SAFE_WATCHDOG
    assert np.all(node.channel_volts() == 0.0)
    node.handle(control(P.REQ_NONE, timeout=0.0))  # 0 switches nothing off: refused
    assert node.lockstep_timeout_s == 0.5 and node.bad.out_of_range == 1


def _valid_payloads():
    """One valid payload of every DBC message, its signals mid-range (CRC sealed)."""
    db = P.load_database()
    out = {}
    for m in db.messages:
        c = P.codec(m.name)
        vals = {}
        for s in m.signals:
            lo = s.minimum if s.minimum is not None else 0
            hi = s.maximum if s.maximum is not None else lo
            vals[s.name] = s.scale * round(((lo + hi) / 2 - s.offset) / s.scale) + s.offset if s.scale != 1 else \
                int((lo + hi) // 2)
        out[m.name] = (m.frame_id, c, c.encode(vals))
    return out


def test_every_single_bit_flip_of_every_message_is_refused_by_its_crc():
    # issue 25: a fuzzer counted 2 frames with one flipped bit that still changed the channel
    # codes. CRC-16/CCITT detects every single-bit error, over the payload (before and after
    # the Crc field), the Crc itself and the data ID; so, exhaustively: every bit of every
    # message, and every bit of the id of the two messages the node takes.
    payloads = _valid_payloads()
    assert set(payloads) == {"NODE_CONTROL", "BENCH_CMD", "NODE_SENSOR", "NODE_STATUS", "NODE_TEMPS"}
    flips = 0
    for name, (fid, c, data) in payloads.items():
        assert c.crc_offset is not None and c.crc_ok(data), name     # every message carries a Crc
        for bit in range(8 * len(data)):
            bad = bytearray(data)
            bad[bit // 8] ^= 1 << (bit % 8)
            assert not c.crc_ok(bytes(bad)), (name, bit)
            flips += 1
    assert flips == 8 * (8 + 20 + 12 + 24 + 12)
    # into a running node: a command with other codes than the one it holds, each of its
    # bits flipped in turn (and each bit of its id): refused and counted, codes unchanged.
    # What the fuzzer's tally counted: on the lock-step clock a refused command costs its
    # sample (hil.run.period), so 26 of them in a row are 26 periods without a valid command
    # and the 25-period watchdog sends the node safe, codes to 0: the safe state, not a
    # flipped frame taken. A valid command every 10 flips keeps the watchdog from it.
    node = running_node()
    counter = [0]

    def keep():
        counter[0] = (counter[0] + 1) & 0xFF
        node.handle(cmd(counter[0], [20000] * 8))
        assert list(node.codes) == [20000] * 8
    keep()
    cases = [(P.ID_CMD, lambda: cmd(counter[0] + 1, [41000 + i for i in range(8)]).data, 20 * 8),
             (P.ID_CONTROL, lambda: payloads["NODE_CONTROL"][2], 8 * 8)]
    for fid, make, nbits in cases:
        for bit in range(nbits + 11):
            if bit % 10 == 0:
                keep()
            data = make()
            refused = sum(node.bad.as_dict().values())
            if bit < nbits:                      # a payload bit
                bad = bytearray(data)
                bad[bit // 8] ^= 1 << (bit % 8)
                before = node.bad.crc
                node.handle(frame(fid, bytes(bad)))
                assert node.bad.crc == before + 1, (fid, bit)
            else:                                # an id bit
                node.handle(frame(fid ^ (1 << (bit - nbits)), data))
            assert sum(node.bad.as_dict().values()) > refused, (fid, bit)
            assert list(node.codes) == [20000] * 8 and node.state == P.STATE_RUNNING, (fid, bit)
    keep()
    fresh = cmd(counter[0] + 1, [41000 + i for i in range(8)])
    node.handle(fresh)                           # the frame itself, unflipped, is taken
    assert list(node.codes) == [41000 + i for i in range(8)]
    bad = bytearray(fresh.data)
    bad[3] ^= 1
    for _ in range(26):                          # the tally's case: the watchdog's safe state
        node.handle(frame(P.ID_CMD, bytes(bad)))
    assert node.state == P.STATE_SAFE and node.watchdog_trips == 1 and not node.codes.any()


def test_thermocouple_readings_round_as_numpy_rounds_a_float64_to_two_decimals():
    """node._temp on plain floats gives what it gave on numpy scalars (rint(t * 100) / 100),
    so NODE_TEMPS frames stay the same; half-way values, zeros, limits and non-numbers
    included."""
    import math
    from firmware_model.node import _temp

    def numpy_way(t):
        t = np.float64(t)
        return min(max(round(t, 2), -50.0), 250.0) if math.isfinite(t) else 0.0
    rng = np.random.default_rng(3)
    xs = np.concatenate([rng.normal(22, 30, 20000), rng.uniform(-60, 260, 20000),
                         np.arange(-5000, 25001, 7) / 100 + 0.005, np.arange(-5000, 25001, 11) / 100 - 0.005,
                         [-0.004, -0.005, -0.0, 0.0, 0.005, 2.675, 1.005, 1e300, -1e300, np.inf, -np.inf, np.nan]])
    for x in xs:
        a, b = numpy_way(x), _temp(float(x))
        assert int(round(a / 0.01)) == int(round(b / 0.01)) and a == b, x
    # and a node's readings are plain floats, so no numpy scalar reaches the frame
    from firmware_model.node import VirtualNode
    assert all(type(v) is float for v in VirtualNode(None).chamber.readings())
