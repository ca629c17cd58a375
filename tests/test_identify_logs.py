"""Identification from logs as a real board writes them: the Sample counter wherever it
starts, lost and repeated frames, no temperature, closed-loop and mid-drive logs, the
real-time node's first samples; and psi outside its identified temperatures.

The logs are the bench's own open-loop runs, rewritten frame by frame through the DBC
(as a board's logger would write them, CRC and all) with python-can's BLFWriter."""
import json

import can
import numpy as np
import pytest

from controllers.model import ModelDescription
from firmware_model import protocol as P
from hil.cli import main as cli_main
from hil.identify import IdentificationError, identify_logs
from hil.run import RunConfig, run

PLANT = {"k_m": 1.4e7, "b_m": 7000.0}
SENSOR = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS)    # Counter, State, Clamped, Late, Sensor, Sample
CMD = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)


@pytest.fixture(scope="module")
def chirp(tmp_path_factory):
    d = tmp_path_factory.mktemp("chirp")
    m = run(RunConfig(controller="open-loop", drive="chirp:1:100:0:100", duration_s=1.0, temperature_c=22,
                      faults=[], out=str(d), progress=False, plant=PLANT))
    assert m["status"] == "completed"
    log = d / "bus.blf"
    return log, identify_logs([log])


def frames(log):
    return list(can.LogReader(str(log)))


def write(path, msgs):
    with can.BLFWriter(str(path)) as w:
        for m in msgs:
            w.on_message_received(m)
    return path


def resealed(msg, codec, **changes):
    """The frame with some raw fields changed, its CRC recomputed."""
    v = list(codec.unpack(bytes(msg.data)))
    for name, value in changes.items():
        v[codec.fields.index(name)] = value
    return can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, is_fd=True, bitrate_switch=True,
                       is_extended_id=False, is_rx=msg.is_rx, data=codec.pack(*v))


def sample_of(msg):
    return SENSOR.unpack(bytes(msg.data))[5]


def is_sensor(m):
    return m.arbitration_id == P.ID_SENSOR


def is_cmd(m):
    return m.arbitration_id == P.ID_CMD


def test_the_sample_counter_may_start_anywhere_and_wrap(chirp, tmp_path):
    log, ref = chirp
    for offset in (123_456, (1 << 32) - 700):          # the second wraps to 0 in the middle of the log
        msgs = [resealed(m, SENSOR, Sample=(sample_of(m) + offset) & 0xFFFFFFFF) if is_sensor(m) else m
                for m in frames(log)]
        rep = identify_logs([write(tmp_path / f"off{offset}.blf", msgs)])
        assert rep["k_m"] == pytest.approx(ref["k_m"], rel=1e-9)
        assert rep["b_m"] == pytest.approx(ref["b_m"], rel=1e-9)
        assert rep["fits"][0]["first_sample"] == offset     # counted on past the wrap
        assert rep["fits"][0]["samples"] == ref["fits"][0]["samples"] == 2500


def test_a_lost_command_frame_is_bridged_and_a_long_loss_refused(chirp, tmp_path):
    log, ref = chirp
    msgs = frames(log)
    cmds = [i for i, m in enumerate(msgs) if is_cmd(m)]
    one = [m for i, m in enumerate(msgs) if i != cmds[1000]]
    rep = identify_logs([write(tmp_path / "one.blf", one)])
    f = rep["fits"][0]
    assert f["commands_missing_by_counter"] == 1 and f["bridged_commands"] == 1
    assert rep["k_m"] == pytest.approx(ref["k_m"], rel=0.005)        # was 77 % off, silently
    assert f["rmse_um"] < 1.5 * ref["fits"][0]["rmse_um"]
    gone = set(cmds[1000:1020])
    many = [m for i, m in enumerate(msgs) if i not in gone]
    with pytest.raises(IdentificationError, match=r"20 of 2500 periods have an unknown command \(1 gap\(s\), "
                                                  r"the longest 20 samples\)"):
        identify_logs([write(tmp_path / "many.blf", many)])


def test_repeated_readings_are_dropped_lost_ones_left_out(chirp, tmp_path):
    log, ref = chirp
    msgs = frames(log)
    sensors = [i for i, m in enumerate(msgs) if is_sensor(m)]
    dup_at = set(sensors[100:2000:190])                 # 10 readings logged twice
    dup = []
    for i, m in enumerate(msgs):
        dup.append(m)
        if i in dup_at:
            dup.append(m)
    rep = identify_logs([write(tmp_path / "dup.blf", dup)])
    assert rep["fits"][0]["duplicate_readings"] == 10
    assert rep["k_m"] == pytest.approx(ref["k_m"], rel=1e-12)
    # the same Sample with another reading is not a repeat: refused
    clash = list(msgs)
    j = sensors[500]
    clash.insert(j + 1, resealed(msgs[j], SENSOR, Sensor=SENSOR.unpack(bytes(msgs[j].data))[4] + 50))
    with pytest.raises(IdentificationError, match=r"NODE_SENSOR Sample 500 appears twice with different readings "
                                                  r"\(ADC \d+ and \d+\)"):
        identify_logs([write(tmp_path / "clash.blf", clash)])
    # five isolated readings lost: their samples are left out, their periods' commands bridged
    lost = set(sensors[300:2300:400])
    rep = identify_logs([write(tmp_path / "lost.blf", [m for i, m in enumerate(msgs) if i not in lost])])
    f = rep["fits"][0]
    assert f["missing_readings"] == 5 and f["bridged_commands"] == 5 and f["bridged_gaps"] == 5
    assert rep["k_m"] == pytest.approx(ref["k_m"], rel=0.005)
    # four in a row is more than is bridged (MAX_BRIDGE = 3)
    row = set(sensors[800:804])
    with pytest.raises(IdentificationError, match=r"4 of 2500 periods .* the longest 4 samples"):
        identify_logs([write(tmp_path / "row.blf", [m for i, m in enumerate(msgs) if i not in row])])


def test_a_realtime_nodes_readings_before_the_first_command_are_at_rest(chirp, tmp_path):
    # a node on its own clock samples from the START on: readings before the first command
    # arrives echo no command of this run (counter 0), flagged Late. They are periods at 0 V.
    log, ref = chirp
    msgs = frames(log)
    k = next(i for i, m in enumerate(msgs) if is_sensor(m))
    first = msgs[k]
    early = [resealed(first, SENSOR, Late=1, Sample=j) for j in range(1, 31)]
    later = [resealed(m, SENSOR, Sample=sample_of(m) + 30) if is_sensor(m) else m for m in msgs[k + 1:]]
    rep = identify_logs([write(tmp_path / "rt.blf", msgs[:k + 1] + early + later)])
    f = rep["fits"][0]
    assert f["samples"] == 2530 and f["bridged_commands"] == 0 and f["first_sample"] == 0
    assert rep["k_m"] == pytest.approx(ref["k_m"], rel=0.005)
    # the bench's first command logged before readings that still echo 0 (it was sent
    # late, after those readings came in): those periods are at rest too
    c1 = next(i for i, m in enumerate(later) if is_cmd(m))
    early_cmd = msgs[:k + 1] + [later[c1]] + early + later[:c1] + later[c1 + 1:]
    rep2 = identify_logs([write(tmp_path / "rt-late.blf", early_cmd)])
    assert rep2["fits"][0]["bridged_commands"] == 0 and rep2["fits"][0]["samples"] == 2530
    assert rep2["k_m"] == pytest.approx(rep["k_m"], rel=1e-12)
    # without the START frame nothing says the node was at rest: the first periods are unknown
    no_start = [m for m in msgs[:k + 1] + early + later if m.arbitration_id != P.ID_CONTROL]
    rep = identify_logs([write(tmp_path / "rt2.blf", no_start)])
    f = rep["fits"][0]
    assert f["first_sample"] == 30 and f["samples"] == 2500   # from the first command (at 0 V)


def test_a_log_that_starts_in_the_middle_of_a_drive_is_refused(chirp, tmp_path):
    log, _ = chirp
    msgs = frames(log)
    cut = next(i for i, m in enumerate(msgs) if is_sensor(m) and sample_of(m) == 400)
    volts = CMD.unpack(bytes(next(m for m in msgs[cut:] if is_cmd(m)).data))[2:8]
    assert min(volts[1:7]) > 1000                      # well above 1 V there
    with pytest.raises(IdentificationError, match=r"begins in the middle of a drive \(\d+\.\d V at Sample 400\)"):
        identify_logs([write(tmp_path / "cut.blf", msgs[cut:])])


def test_a_log_without_temperatures_needs_one(chirp, tmp_path, capsys):
    log, ref = chirp
    bare = write(tmp_path / "bare.blf", [m for m in frames(log) if m.arbitration_id != P.ID_TEMPS])
    with pytest.raises(IdentificationError, match=r"no NODE_TEMPS frames, so the log's temperature is unknown; "
                                                  r"pass --temperature T"):
        identify_logs([bare])
    rep = identify_logs([bare], temperature_c=22.0)
    assert rep["fits"][0]["temperature_c"] == 22.0 and rep["k_m"] == pytest.approx(ref["k_m"], rel=1e-12)
    assert cli_main(["identify", str(bare), "--no-plot", "--out", str(tmp_path / "m.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[-1].startswith("hil identify: ") and "--temperature" in err[-1]
    assert not (tmp_path / "m.toml").exists()
    assert cli_main(["identify", str(bare), "--temperature", "22", "--no-plot", "--out",
                     str(tmp_path / "m.toml")]) == 0
    assert ModelDescription.load(tmp_path / "m.toml").psi == {22.0: 1.0}
    assert cli_main(["identify", str(bare), "--temperature", "nan", "--no-plot", "--out", str(tmp_path / "n.toml")]) == 2
    assert "--temperature" in capsys.readouterr().err


@pytest.mark.parametrize("ctrl", ["pid", "mpc"])
def test_closed_loop_logs_are_refused_and_said_so(ctrl, tmp_path):
    m = run(RunConfig(controller=ctrl, reference="sine:5:1:6", duration_s=1.0, faults=[], out=str(tmp_path),
                      progress=False))
    assert m["status"] == "completed"
    with pytest.raises(IdentificationError, match=r"a closed-loop log: the command follows the sensor's noise "
                                                  r".*expected open-loop drives: hil run --controller open-loop"):
        identify_logs([tmp_path / "bus.blf"])
    with pytest.raises(IdentificationError, match=r"closed-loop"):
        identify_logs([tmp_path / "run.rrd"])


def test_lost_readings_in_a_recording_and_its_bus_log_agree(chirp, tmp_path):
    m = run(RunConfig(controller="open-loop", drive="chirp:1:100:0:100", duration_s=1.0, temperature_c=22,
                      faults=[], out=str(tmp_path), progress=False, plant=PLANT, bus_faults=["drop:sensor:1%"]))
    lost = m["link"]["lost"]
    assert lost > 10
    by_log, by_rrd = identify_logs([tmp_path / "bus.blf"]), identify_logs([tmp_path / "run.rrd"])
    assert by_log["fits"][0]["missing_readings"] == lost
    assert by_rrd["fits"][0]["missing_readings"] >= lost
    for rep in (by_log, by_rrd):      # against the same run without the losses
        assert rep["k_m"] == pytest.approx(chirp[1]["k_m"], rel=0.02)
    assert by_rrd["k_m"] == pytest.approx(by_log["k_m"], rel=0.005)


def test_psi_outside_the_identified_temperatures_is_flagged_and_warned(tmp_path, capsys):
    model = ModelDescription(psi={22.0: 1.0, 40.0: 1.071}, source="test: psi at 22 and 40 °C")
    path = tmp_path / "m.toml"
    model.save(path)
    text = path.read_text()
    assert "# psi identified at 22, 40 °C" in text and "outside 20..42 °C" in text
    loaded = ModelDescription.load(path)
    assert loaded.psi_range() == (22.0, 40.0)
    assert [loaded.psi_extrapolated(t) for t in (19.0, 21.0, 30.0, 42.0, 43.0)] == [True, False, False, False, True]
    assert loaded.psi_at(60.0) == pytest.approx(1.071)          # held at the nearest end
    for temp, warned in ((30, False), (60, True)):
        out = tmp_path / f"r{temp}"
        m = run(RunConfig(controller="mpc", observer="scheduled", model=str(path), temperature_c=temp,
                          reference="sine:5:1:5", duration_s=0.3, faults=[], out=str(out), progress=True))
        err = capsys.readouterr().err
        assert m["status"] == "completed"
        saved = json.loads((out / "metrics.json").read_text())
        if warned:
            assert len(saved["warnings"]) == 1
            assert "outside the model's identified 22..40 °C (±2): held at 1.0710" in saved["warnings"][0]
            assert err.count("hil run: warning: the scheduled observer's psi") == 1
        else:
            assert saved["warnings"] == [] and "warning" not in err
    # an unscheduled observer does not use psi: nothing to warn about
    m = run(RunConfig(controller="mpc", observer="fdesmo", model=str(path), temperature_c=60, reference="sine:5:1:5",
                      duration_s=0.3, faults=[], out=str(tmp_path / "f"), progress=False))
    assert m["warnings"] == []


def test_identify_reports_where_psi_is_trusted(chirp, tmp_path, capsys):
    log, ref = chirp
    assert ref["psi_valid_c"] == [20.0, 24.0]
    assert cli_main(["identify", str(log), "--no-plot", "--json", "--out", str(tmp_path / "m.toml")]) == 0
    out = capsys.readouterr().out
    assert json.loads(out[out.index("{"):])["psi_valid_c"] == [20.0, 24.0]


def test_the_measured_frequency_response_agrees_with_the_identified_model(chirp):
    # issue 16: the plot draws H1 from the chirp (with its coherence) against G(s)
    from hil.identify import identify, load_sweep
    from hil.identify.plot import _first_loops, measured_frf
    log, _ = chirp
    sw = load_sweep(log)
    f, h, coh = measured_frf(sw)
    band = (f >= 5) & (f <= 90)                 # inside the chirp's 1-100 Hz
    assert np.all(coh[band] > 0.9)
    assert np.median(coh[f > 300]) < 0.5         # nothing driven there
    model, _rep = identify([sw])
    s = 2j * np.pi * f[band]
    g = np.polyval(model.g_num, s) / np.polyval(model.g_den, s)
    assert np.max(np.abs(np.abs(h[band]) / np.abs(g) - 1)) < 0.1
    # the hysteresis panel draws a chirp's first two loops only, a slow sine whole
    end, loops = _first_loops(sw.u, 2)
    assert loops == 2 and end < len(sw.u) // 4
    t = np.arange(5000) * 4e-4
    assert _first_loops(50 - 50 * np.cos(2 * np.pi * t), 2) == (5000, 0)


def test_a_start_repeated_while_the_node_runs_changes_nothing(chirp, tmp_path):
    # a bench that asks again for START (it does while it waits for the first reading) logs
    # START frames the running node refuses: the commands before them stay known
    log, ref = chirp
    msgs = frames(log)
    start = next(m for m in msgs if m.arbitration_id == P.ID_CONTROL)
    at = [i for i, m in enumerate(msgs) if is_cmd(m)][300]
    again = msgs[:at] + [start] + msgs[at:]
    rep = identify_logs([write(tmp_path / "again.blf", again)])
    f = rep["fits"][0]
    assert f["repeated_starts"] == 1 and f["bridged_commands"] == 0
    assert rep["k_m"] == pytest.approx(ref["k_m"], rel=1e-12)
