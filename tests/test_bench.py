"""The bench end to end over the in-process hil-local bus, and its records read back."""
import json
import os
import signal
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from firmware_model import protocol as P
from hil.interfaces.spec import open_bus, parse_bus
from hil.cli import main as cli_main
from hil.errors import BusOpenError, ConfigError
from hil.run import RunConfig, run
from hil.records.readback import bus_frames, rrd_events, rrd_series

SCHEMA_KEYS = {
    "run": {"controller", "observer", "temperature_c", "reference", "seed", "clock", "bus", "duration_s"},
    "tracking": {"rmse_um", "maxe_um", "segments"},
    "diagnosis": {"false_alarms", "missed"},
    "bus": {"frames", "load", "nominal_bitrate", "data_bitrate"},
    "timing": {"steps", "wall_s", "deadline_misses"},
}
FAULT_KEYS = {"layer", "t_fault_s", "t_detected_s", "t_backup_on_s", "backup_layer", "convergence_s"}
SEGMENT_KEYS = {"name", "t0_s", "t1_s", "rmse_um", "maxe_um"}


def check_schema(m):
    assert m["schema"] == 1
    for block, keys in SCHEMA_KEYS.items():
        assert keys <= set(m[block]), f"{block} lacks {keys - set(m[block])}"
    for s in m["tracking"]["segments"]:
        assert SEGMENT_KEYS <= set(s)
    for f in m["faults"]:
        assert FAULT_KEYS <= set(f)


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    m = run(RunConfig(out=str(out), progress=False, strict_rerun=True))   # defaults: MPC, FDeSMO, 23 °C
    return out, m


def test_paper_scenario_tracks_and_handles_both_faults(paper_run):
    out, m = paper_run
    assert m["status"] == "completed", m["error"]
    check_schema(m)
    seg = {s["name"]: s for s in m["tracking"]["segments"]}
    # bounds for MPC at 23 °C on the 10-90 % profile (measured 0.035 / 0.02 / 0.06-0.11 µm)
    assert seg["1Hz"]["rmse_um"] < 0.06
    assert seg["50Hz"]["rmse_um"] < 0.08
    assert seg["100Hz"]["rmse_um"] < 0.20
    faults = m["faults"]
    assert [f["layer"] for f in faults] == [3, 5]
    assert [f["backup_layer"] for f in faults] == [1, 8]          # first backup first, second second
    assert faults[0]["t_fault_s"] >= 1.5 and faults[0]["t_fault_s"] < 1.53   # at the 1 Hz maximum (1.5 s)
    assert faults[1]["t_fault_s"] >= 3.1 and faults[1]["t_fault_s"] < 3.11   # at a 100 Hz minimum
    for f in faults:
        assert 0 < f["t_detected_s"] - f["t_fault_s"] < 0.05
        assert f["t_backup_on_s"] >= f["t_detected_s"]
        assert f["convergence_s"] is not None and f["convergence_s"] < 0.05
    assert m["diagnosis"] == {"false_alarms": 0, "missed": 0, "unrecovered": 0}
    assert 0.3 < m["bus"]["load"] < 0.5
    assert m["timing"]["steps"] == 8025
    assert m["controller_stats"]["mpc_failures"] == 0


def test_rrd_reads_back_with_rerun_and_matches_the_metrics(paper_run):
    out, m = paper_run
    series = rrd_series(out / "run.rrd")
    for key in ("/tracking/sensor", "/tracking/reference", "/error/tracking", "/diagnosis/fault/f_hat",
                "/diagnosis/p_hat", "/backups/backup1", "/backups/backup2", "/temperature/internal_tc",
                *(f"/voltages/ch{i}" for i in range(1, 9))):
        assert key in series, key
    t, e = series["/error/tracking"]
    assert len(t) == 8025 and t[-1] == pytest.approx(3.2096)
    scored = (t >= 1.0)
    assert np.sqrt(np.mean(e[scored] ** 2)) == pytest.approx(m["tracking"]["rmse_um"], rel=1e-6)
    t1, b1 = series["/backups/backup1"]
    assert t1[np.argmax(b1 > 0.5)] == pytest.approx(m["faults"][0]["t_backup_on_s"])
    assert np.all(series["/voltages/ch2"][1] <= 100.0)
    assert series["/temperature/internal_tc"][1].mean() == pytest.approx(23.0, abs=0.2)
    assert "/tracking/fault_true" in series and len(series["/tracking/fault_true"][0]) == 2
    # the event log tells the run's story: what it is, each breakdown and backup, how it ended
    ev = rrd_events(out / "run.rrd")
    assert ev[0][0] == 0.0 and ev[0][2].startswith(f"run {m['run']['run_id'][:8]}: mpc+fdesmo, paper, 23 °C, seed 0")
    assert "3.21 s, faults 3@max>1.4, 5@min>3.1, lockstep on hil-local" in ev[0][2]
    for f in m["faults"]:
        assert (pytest.approx(f["t_fault_s"]), "ERROR", f"true breakdown of layer {f['layer']} (ground truth)") in ev
        on = [txt for t, lvl, txt in ev if t == pytest.approx(f["t_backup_on_s"]) and lvl == "WARN"]
        assert len(on) == 1 and on[0].startswith(f"backup {1 if f['backup_layer'] == 1 else 2} ON: f̂a = -")
        f_at = float(on[0].split("f̂a = ")[1].split(" <")[0])
        assert f_at < (-0.5 if f["backup_layer"] == 1 else -0.6)    # the value that crossed r1 / r2
    assert ev[-1][1:] == ("INFO", "run completed after 8025 samples")
    rerun = os.path.join(os.path.dirname(sys.executable), "rerun")
    r = subprocess.run([rerun, "rrd", "verify", str(out / "run.rrd")], capture_output=True, text=True,
                       env={**os.environ, "CI": "1"})
    assert r.returncode == 0, r.stderr


@pytest.mark.filterwarnings("ignore:RRD file has no footer")   # a cut file has none, as expected
@pytest.mark.parametrize("keep", [0.55, 0.9])
def test_a_recording_cut_inside_a_message_still_reads_up_to_the_cut(paper_run, tmp_path, keep):
    # kill -9 while rerun writes can leave half a message at the end of run.rrd; the
    # readers salvage the complete messages before it (and say so) instead of failing
    from hil.records.readback import TruncatedRecordingWarning
    out, _m = paper_run
    full = rrd_series(out / "run.rrd")["/tracking/sensor"]
    from rerun.chunk import RrdReader
    data = (out / "run.rrd").read_bytes()
    cut = tmp_path / "run.rrd"
    # the cut near ``keep`` where rerun's own reader refuses the file (inside a message);
    # the file's layout varies with rerun's time-based batching, and a cut at exactly
    # ``keep`` once read whole (on a boundary): no salvage to test
    for k in range(int(len(data) * keep), int(len(data) * keep) - 20_000, -997):
        cut.write_bytes(data[:k])
        try:
            RrdReader(str(cut)).stream().to_chunks()
        except RuntimeError:
            break
    else:
        pytest.fail(f"no cut inside a message within 20 kB before {keep:.0%} of the file")
    with pytest.warns(TruncatedRecordingWarning, match="ends inside a message"):
        t, y = rrd_series(cut)["/tracking/sensor"]
    assert 0 < len(t) <= len(full[0])
    assert np.array_equal(t, full[0][:len(t)]) and np.array_equal(y, full[1][:len(t)])   # a prefix
    full_events = rrd_events(out / "run.rrd")
    with pytest.warns(TruncatedRecordingWarning):
        events = rrd_events(cut)
    assert all(e in full_events for e in events)                 # whatever was written whole


def test_bus_log_reads_back_with_python_can_and_decodes_with_the_dbc(paper_run):
    out, m = paper_run
    frames = bus_frames(out / "bus.blf")
    cmds, sensors = frames["BENCH_CMD"], frames["NODE_SENSOR"]
    # a command per sample, and a reading of every sample up to the node's answer to the last one
    assert len(cmds) == 8025 and len(sensors) == 8026
    assert [c["Counter"] for c in cmds[:300]] == [(k + 1) & 0xFF for k in range(300)]
    assert all(P.enable_mask(c) & 0b01111110 == 0b01111110 for c in cmds)   # operational always on
    assert P.enable_mask(cmds[-1]) == 0xFF                                  # both backups at the end
    assert sensors[1]["Sample"] == 1 and sensors[-1]["Sample"] == 8025
    # one clock for every record: in lock-step the log's time is the sample time, as in run.rrd
    assert [s["_t"] for s in sensors[:5]] == pytest.approx([k / 2500 for k in range(5)])
    assert sensors[-1]["_t"] == pytest.approx(8025 / 2500)
    assert [c["_t"] for c in cmds[:3]] == pytest.approx([0.0, 0.0004, 0.0008])   # the sample each answers
    t_rec = rrd_series(out / "run.rrd")["/tracking/sensor"][0]
    assert np.allclose([s["_t"] for s in sensors[:8025]], t_rec)
    # direction: the bench's commands are its own (Tx), the node's frames received (Rx)
    assert not any(c["_rx"] for c in cmds) and all(s["_rx"] for s in sensors)
    logged = list(can.LogReader(str(out / "bus.blf")))
    assert len(logged) == m["bus"]["frames"]
    assert sum(not f.is_rx for f in logged) == m["bus"]["tx_frames"] == 8025 + 2    # + START, STOP
    assert sum(f.is_rx for f in logged) == m["bus"]["rx_frames"]
    # the load from the log's own frames equals the one the metrics counted while logging
    assert m["bus"]["load"] == pytest.approx(P.bus_load(logged, m["run"]["duration_s"]), rel=1e-12)


@pytest.mark.parametrize("controller", ["pid", "fffb"])
def test_other_controllers_complete_the_scenario(tmp_path, controller):
    m = run(RunConfig(controller=controller, out=str(tmp_path), progress=False))
    assert m["status"] == "completed"
    assert m["diagnosis"]["missed"] == 0 and m["diagnosis"]["false_alarms"] == 0
    seg = {s["name"]: s for s in m["tracking"]["segments"]}
    assert seg["1Hz"]["rmse_um"] < 0.06


def test_sixty_degrees_shows_the_sign_gate_limit(tmp_path):
    # trap 8: psi(60 °C) = 1.15 > 1.08 -> the FDeSMO misses the breakdown at the 1 Hz maximum;
    # the bench must report it, not hide it
    m = run(RunConfig(temperature_c=60.0, out=str(tmp_path), progress=False))
    assert m["status"] == "completed"
    first = m["faults"][0]
    assert first["layer"] == 3 and first["t_fault_s"] == pytest.approx(1.5184, abs=1e-3)
    assert first["t_backup_on_s"] is None and first["t_detected_s"] is None    # missed, and said so
    assert m["diagnosis"]["missed"] == 1 and m["diagnosis"]["false_alarms"] == 0


def test_open_loop_drive_records_without_scoring(tmp_path):
    m = run(RunConfig(controller="open-loop", drive="sine:10:0:100", duration_s=0.3, faults=[], out=str(tmp_path),
                      progress=False))
    assert m["status"] == "completed"
    assert m["tracking"]["rmse_um"] is None
    s = rrd_series(tmp_path / "run.rrd")
    y = s["/tracking/sensor"][1]
    assert 6.5 < y.max() < 7.3     # 0-100 V: the 7 µm stroke


def test_bad_arguments_get_clear_errors(tmp_path):
    with pytest.raises(ConfigError, match="--controller"):
        run(RunConfig(controller="lqr", out=str(tmp_path)))
    with pytest.raises(ConfigError, match="LAYER@TIME"):
        run(RunConfig(faults=["three@1"], out=str(tmp_path)))
    with pytest.raises(ConfigError, match="layer: expected 1-8"):
        run(RunConfig(faults=["9@1.0"], out=str(tmp_path)))
    with pytest.raises(ConfigError, match="freq_hz"):
        run(RunConfig(reference="sine:x:1:2", out=str(tmp_path)))
    with pytest.raises(ConfigError, match="0-100 V"):
        run(RunConfig(controller="open-loop", drive="sine:1:0:150", out=str(tmp_path)))
    with pytest.raises(ConfigError, match="unknown python-can interface 'nosuchbus'"):
        parse_bus("nosuchbus:can0")
    # a breakdown after the run's end would silently never happen
    with pytest.raises(ConfigError, match=r"--fault 3@5: at 5 s, not before the run ends \(1 s\)"):
        run(RunConfig(faults=["3@5"], duration_s=1.0, out=str(tmp_path)))
    with pytest.raises(ConfigError, match=r"--fault 5@min>3.1: at the next min after 3.1 s, not before the run ends"):
        run(RunConfig(faults=["paper"], duration_s=2.0, out=str(tmp_path)))   # asked for explicitly
    # model files: the error names the option and the file, and the CLI prints it (no traceback)
    with pytest.raises(ConfigError, match=r"--model: .*missing.toml: no such model file"):
        run(RunConfig(model=str(tmp_path / "missing.toml"), out=str(tmp_path)))
    (tmp_path / "neg.toml").write_text("k_m = -5\n")
    with pytest.raises(ConfigError, match=r"--model: .*neg.toml: k_m: expected a finite number > 0 .*, got -5"):
        run(RunConfig(model=str(tmp_path / "neg.toml"), out=str(tmp_path)))


def test_runs_are_deterministic_per_seed_and_noise_is_a_knob(tmp_path):
    def codes(name, **kw):
        run(RunConfig(controller="open-loop", drive="sine:5:10:90", duration_s=0.3, out=str(tmp_path / name),
                      progress=False, **kw))
        return np.array([f["Sensor"] for f in bus_frames(tmp_path / name / "bus.blf")["NODE_SENSOR"]])
    a, b, c = codes("a", seed=1), codes("b", seed=1), codes("c", seed=2)
    assert np.array_equal(a, b)                    # same seed: the same frames, bit for bit
    assert not np.array_equal(a, c)                # another seed: other noise and disturbance
    quiet = codes("q", seed=1, noise_um=0.0)
    # the sensor's noise shows as sample-to-sample jitter (second differences); 0 µm removes it
    jitter = lambda x: np.std(np.diff(x[125:].astype(float), 2))   # after the first 50 ms
    assert jitter(quiet) < 0.5 * jitter(a)


def test_csv_reference_and_drive_are_followed(tmp_path):
    # closed loop on a reference from a file (header and comment lines allowed)
    ref = tmp_path / "ref.csv"
    ref.write_text("t_s,reference_um\n# a ramp, then a hold\n0,1.0\n0.2,5.0\n0.4,5.0\n")
    m = run(RunConfig(controller="pid", reference=f"csv:{ref}", out=str(tmp_path / "r"), progress=False))
    assert m["status"] == "completed" and m["timing"]["steps"] == 1000     # 0.4 s: the file's length
    series = rrd_series(tmp_path / "r" / "run.rrd")
    t, r = series["/tracking/reference"]
    np.testing.assert_allclose(r, np.interp(t, [0, 0.2, 0.4], [1.0, 5.0, 5.0]), atol=1e-9)
    t, y = series["/tracking/sensor"]
    assert abs(y[t > 0.35].mean() - 5.0) < 0.01                              # the integral loop gets there
    # open loop: the file's volts reach the node's operational channels (DAC-rounded)
    drv = tmp_path / "drive.csv"
    drv.write_text("0,0\n0.1,80\n0.2,20\n")
    m = run(RunConfig(controller="open-loop", drive=f"csv:{drv}", out=str(tmp_path / "d"), progress=False))
    assert m["status"] == "completed" and m["timing"]["steps"] == 500
    t, v = rrd_series(tmp_path / "d" / "run.rrd")["/voltages/ch2"]
    np.testing.assert_allclose(v, np.interp(t, [0, 0.1, 0.2], [0, 80, 20]), atol=0.01)


@pytest.mark.parametrize("text, match", [
    ("t_s,um\n0,1\n0.1,abc\n", r"bad.csv:3: expected 't_s,reference_um' numbers, got \['0.1', 'abc'\]"),
    ("0,1\n0.1,nan\n", r"bad.csv:2: expected finite 't_s,reference_um' numbers"),
    ("0,1\n0.2,2\n0.1,3\n", r"bad.csv:3: expected t_s to increase, got 0.1 s after 0.2 s"),
    ("t_s,um\n0,1\n", r"bad.csv: expected at least two rows of 't_s,reference_um', got 1"),
])
def test_bad_csv_references_name_the_line_and_what_was_expected(tmp_path, text, match):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        run(RunConfig(reference=f"csv:{p}", out=str(tmp_path / "o")))
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError, match="not a text CSV file"):
        run(RunConfig(reference=f"csv:{p}", out=str(tmp_path / "o")))


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_hil_view_finds_recordings_and_says_what_to_run_without_a_display(paper_run, tmp_path, monkeypatch,
                                                                          capsys):
    out, _ = paper_run
    assert cli_main(["view", "--print-only", str(out)]) == 0
    assert capsys.readouterr().out.strip() == f"rerun {out / 'run.rrd'}"
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)
    assert cli_main(["view", str(out / "run.rrd")]) == 1
    err = capsys.readouterr().err
    assert "no display here" in err and f"Run this where a display is available:\n  rerun {out / 'run.rrd'}" in err
    # a display, but the viewer fails: its exit code and the same advice
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "rerun").write_text("#!/bin/sh\nexit 3\n")
    (fake / "rerun").chmod(0o755)
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setenv("PATH", f"{fake}{os.pathsep}{os.environ['PATH']}")
    assert cli_main(["view", str(out)]) == 3
    assert "the rerun viewer exited with code 3" in capsys.readouterr().err
    assert cli_main(["view", str(tmp_path / "nothing.txt")]) == 2
    assert "expected a .rrd file or a folder with recordings" in capsys.readouterr().err
    # a recording cut inside a message (kill -9): the viewer gets a salvaged copy, and the
    # advice says how to make one
    data = (out / "run.rrd").read_bytes()
    cut = tmp_path / "killed" / "run.rrd"
    cut.parent.mkdir()
    cut.write_bytes(data[:len(data) * 2 // 3])
    assert cli_main(["view", "--print-only", str(cut.parent)]) == 0
    assert capsys.readouterr().out.splitlines() == [
        f"rerun rrd merge --continue-on-error {cut} -o {cut.with_suffix('.salvaged.rrd')}",
        f"rerun {cut.with_suffix('.salvaged.rrd')}"]
    (fake / "rerun").write_text("#!/bin/sh\nfor f in \"$@\"; do python3 -c 'import sys; assert open(sys.argv[1], \"rb\")"
                                ".read(4) == b\"RRF2\"' \"$f\" || exit 4; echo \"$f\" >> \"$0.args\"; done\n")
    assert cli_main(["view", str(cut)]) == 0
    assert "ends inside a message" in capsys.readouterr().err
    opened = (fake / "rerun.args").read_text().split()
    assert len(opened) == 1 and opened[0].endswith("0-run.rrd") and opened[0] != str(cut)


def test_hil_node_refuses_a_bad_or_taken_simulation_port(capsys):
    import socket
    assert cli_main(["node", "--sim", "127.0.0.1:99999"]) == 2
    assert "--sim: expected HOST:PORT with a port 0-65535" in capsys.readouterr().err
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert cli_main(["node", "--sim", f"127.0.0.1:{port}"]) == 1
    err = capsys.readouterr().err
    assert f"--sim 127.0.0.1:{port}: cannot listen for the simulation channel" in err and "another 'hil node'" in err
    assert "virtual bus exists only inside this process" in err    # the default bus is no use to a node of its own


def test_cli_shortened_paper_run_keeps_the_default_faults_inside_it(tmp_path, capsys):
    assert cli_main(["run", "--duration", "1.2", "--out", str(tmp_path), "--quiet", "--controller", "pid"]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["run"]["faults_scheduled"] == [] and m["faults"] == []      # both paper faults come later
    assert cli_main(["run", "--fault", "3@1.5", "--duration", "1.2", "--out", str(tmp_path / "b"), "--quiet"]) == 2
    assert "not before the run ends" in capsys.readouterr().err
    # the library's default is the same schedule: a 2 s paper run keeps the first breakdown only
    m = run(RunConfig(controller="pid", duration_s=2.0, out=str(tmp_path / "c"), progress=False))
    assert [(f["layer"], f["when"]) for f in m["run"]["faults_scheduled"]] == [(3, "max")]
    assert [f["layer"] for f in m["faults"]] == [3] and m["faults"][0]["t_detected_s"] is not None


def test_cli_reports_a_bad_model_file_and_a_run_that_never_started(tmp_path, capsys):
    assert cli_main(["run", "--model", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "a"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "hil run: error: --model: " in err and "no such model file" in err and "Traceback" not in err
    # a bus that does not open: the run is recorded as failed, the summary does not pretend it ran
    assert cli_main(["run", "--bus", "socketcan:nosuchcan9", "--out", str(tmp_path / "b"), "--quiet"]) == 1
    cap = capsys.readouterr()
    assert "cannot open socketcan channel 'nosuchcan9'" in cap.err
    assert "failed" in cap.out and "no samples run" in cap.out and "real time" not in cap.out
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["status"] == "failed"


def test_cli_help_does_not_import_the_engine():
    # `hil --help` and `hil run --help` build every parser; they must not pay for the
    # controllers, scipy.signal, the node or rerun (about 1 s together).
    code = ("import sys; from hil.cli import build_parser; build_parser().parse_args(['run', '--controller', 'pid']);"
            "print(sorted(m for m in ('rerun', 'scipy.signal', 'osqp', 'controllers.tracking', "
            "'firmware_model.node') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
    # and the engine itself no longer pulls in scipy.signal
    r = subprocess.run([sys.executable, "-c", "import sys, hil.run.engine; print('scipy.signal' in sys.modules)"],
                       capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "False", r.stderr


def test_cli_asks_for_one_blas_thread_unless_the_user_set_a_count():
    code = "import os, sys, hil.cli; print(os.environ['OPENBLAS_NUM_THREADS'], 'numpy' in sys.modules)"
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert r.stdout.split() == ["1", "False"], r.stderr   # set before numpy (and its BLAS) loads
    r = subprocess.run([sys.executable, "-c", code], env={**env, "OPENBLAS_NUM_THREADS": "3"}, capture_output=True,
                       text=True, timeout=60)
    assert r.stdout.split() == ["3", "False"], r.stderr


def test_cli_run_into_a_closed_pipe_keeps_records_and_prints_no_traceback(tmp_path):
    read_end, write_end = os.pipe()
    os.close(read_end)  # `hil run | head` after head has gone: every write to stdout fails
    try:
        r = subprocess.run([sys.executable, "-m", "hil", "run", "--out", str(tmp_path), "--quiet", "--controller",
                            "pid", "--reference", "sine:5:1:6", "--duration", "0.05"],
                           stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write_end)
    assert "Traceback" not in r.stderr and "Exception ignored" not in r.stderr, r.stderr
    assert r.returncode == 141
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["status"] == "completed" and m["timing"]["steps"] == 125


def test_bus_open_error_names_interface_channel_and_fix():
    with pytest.raises(BusOpenError) as e:
        open_bus("socketcan:vcan7")
    msg = str(e.value)
    assert "socketcan" in msg and "vcan7" in msg
    assert ("ip link add" in msg) or ("no SocketCAN" in msg)


def test_cli_run_prints_a_summary_and_writes_records(tmp_path, capsys):
    # a stale bus log of the other format from an earlier run in the same folder
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "bus.blf").write_bytes(b"an earlier run's log")
    rc = cli_main(["run", "--out", str(tmp_path / "r"), "--controller", "pid", "--duration", "1.2", "--quiet",
                   "--fault", "none", "--log-format", "asc"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "RMSE µm" in text and "1Hz" in text and "load" in text
    assert f"{tmp_path / 'r'}/bus.asc" in text and not (tmp_path / "r" / "bus.blf").exists()
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    check_schema(m)
    assert m["faults"] == [] and m["records"]["bus_log"] == "bus.asc"
    frames = bus_frames(tmp_path / "r" / "bus.asc")
    assert len(frames["BENCH_CMD"]) == 3000
    assert not any(c["_rx"] for c in frames["BENCH_CMD"]) and all(s["_rx"] for s in frames["NODE_SENSOR"])
    rc = cli_main(["run", "--out", str(tmp_path / "x"), "--bus", "socketcan:vcan9", "--quiet"])
    assert rc == 1


def _spawn_run(out, *extra):
    env = {**os.environ, "CI": "1"}
    return subprocess.Popen([sys.executable, "-m", "hil", "run", "--out", str(out), "--quiet", *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _wait_for_records(out, proc, min_bytes=300_000, timeout=120):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        rrd = out / "run.rrd"
        if rrd.exists() and rrd.stat().st_size > min_bytes and (out / "metrics.json").exists():
            return
        try:  # wait a little for the subprocess; it must still be running
            proc.wait(timeout=0.05)
            raise AssertionError(f"run ended early: {proc.stderr.read().decode()}")
        except subprocess.TimeoutExpired:
            pass
    raise AssertionError("run produced no records in time")


def test_killed_run_leaves_readable_records(tmp_path):
    proc = _spawn_run(tmp_path, "--reference", "sine:1:1:6", "--duration", "60", "--fault", "none")
    _wait_for_records(tmp_path, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    proc.stdout.close()
    proc.stderr.close()
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["status"] == "running"                      # it never finished, and says so
    with pytest.warns(Warning, match="no footer"):     # never closed, so footerless: still readable
        s = rrd_series(tmp_path / "run.rrd")
    t, y = s["/tracking/sensor"]
    assert len(t) >= 250 and np.all(np.diff(t) > 0)
    assert np.all(np.isfinite(y))
    frames = bus_frames(tmp_path / "bus.blf")           # all containers written before the kill
    assert len(frames["BENCH_CMD"]) >= 250
    assert [c["Counter"] for c in frames["BENCH_CMD"][:100]] == [(k + 1) & 0xFF for k in range(100)]


def test_ctrl_c_closes_the_records_cleanly(tmp_path):
    proc = _spawn_run(tmp_path, "--reference", "sine:1:1:6", "--duration", "60", "--fault", "none")
    _wait_for_records(tmp_path, proc)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert proc.returncode == 130, (proc.returncode, out.decode()[-2000:], err.decode()[-2000:], m.get("status"),
                                    m.get("timing"))
    assert m["status"] == "interrupted"
    assert 0 < m["timing"]["steps"] < 150000
    assert m["tracking"]["rmse_um"] is not None
    frames = bus_frames(tmp_path / "bus.blf")
    assert len(frames["BENCH_CMD"]) == m["timing"]["steps"]  # the bus log is complete up to the stop
    last = rrd_events(tmp_path / "run.rrd")[-1]
    assert last[1] == "WARN" and last[2].startswith("run interrupted after ") and "Ctrl-C" in last[2]
    rerun = os.path.join(os.path.dirname(sys.executable), "rerun")
    r = subprocess.run([rerun, "rrd", "verify", str(tmp_path / "run.rrd")], capture_output=True, text=True,
                       env={**os.environ, "CI": "1"})
    assert r.returncode == 0, r.stderr


def test_heating_run_measures_the_papers_thermal_expansion(tmp_path):
    # Sec. II-C: heating at 1 °C/min expands the stack by about 0.04 µm/s. The setpoint goes over
    # the board protocol; the 15 min warm-up is fast-forwarded; then 10 s at 0 V while heating goes on.
    m = run(RunConfig(controller="open-loop", drive="step:0:0:0", setpoint_c=60.0, warmup_s=900.0, duration_s=10.0,
                      faults=[], out=str(tmp_path), progress=False, temperature_c=22.0))
    assert m["status"] == "completed"
    assert m["drift"]["um_per_s"] == pytest.approx(0.04, rel=0.1)
    # 100 readings with 0.05 °C noise over 10 s: slope sigma ~0.1 °C/min
    assert m["drift"]["internal_tc_rate_c_per_min"] == pytest.approx(1.0, abs=0.35)
    with pytest.raises(ConfigError, match="--warmup"):
        run(RunConfig(controller="open-loop", drive="step:0:0:0", warmup_s=10.0, clock="realtime", out=str(tmp_path)))


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts this process's threads in /proc")
def test_runs_in_one_process_leave_no_threads_behind(tmp_path):
    # hil.records.streams: rerun kept 4 threads a run (its streams' batchers and sinks, the
    # default blueprint's stream), which a campaign's host or a Dask worker piled up (300
    # cases: 1210 threads, 914 MB, 15 % of a CPU while idle). The count after one run
    # (rerun's own pool included) must hold over the next ones, and each file keeps its
    # blueprint
    from rerun.chunk import RrdReader
    counts = []
    for i in range(4):
        run(RunConfig(controller="pid", duration_s=0.05, out=str(tmp_path / f"r{i}"), progress=False))
        counts.append(len(os.listdir("/proc/self/task")))
    assert counts[-1] <= counts[0], counts
    assert RrdReader(str(tmp_path / "r3" / "run.rrd")).blueprints()
    from hil.records.compare import compare
    for i in range(2):
        compare([tmp_path / "r0", tmp_path / "r1"], out=tmp_path / f"c{i}.rrd")
    assert len(os.listdir("/proc/self/task")) <= counts[0]
    assert RrdReader(str(tmp_path / "c1.rrd")).blueprints()


def test_compiled_channel_codes_equal_the_calibrations_per_value_conversion():
    # the loop converts the eight channel volts to DAC codes in one compiled call; each code
    # must be Calibration.volts_to_code of its value, clamps at 0 and 100 V included
    from hil.calibration import Calibration
    from hil.run.dac import channel_codes
    cal = Calibration()
    per_v = cal.volts_to_code(100.0) / 100.0
    rng = np.random.default_rng(3)
    for _ in range(500):
        v = rng.uniform(-20, 120, 8)
        v[rng.integers(0, 8)] = rng.choice([0.0, 100.0, 1e-9, 99.9999])
        assert channel_codes(v, per_v) == tuple(cal.volts_to_code(x) for x in v)


def test_command_codes_record_row_times_u_and_convert_it():
    # the loop's per-period command: volts[k] = row * u (eq. 16), and their DAC codes
    from controllers.ftc import _CHANNEL_ROWS
    from hil.calibration import Calibration
    from hil.run.dac import channel_codes, command_codes
    cal = Calibration()
    per_v = cal.volts_to_code(100.0) / 100.0
    volts = np.full((4, 8), -7.0)
    for k, (row, u) in enumerate(zip(_CHANNEL_ROWS, (55.5, 0.0, 120.0, 12.25))):
        codes = command_codes(volts, k, row, u, per_v)
        assert np.array_equal(volts[k], row * u)
        assert codes == channel_codes(row * u, per_v) == tuple(cal.volts_to_code(x) for x in row * u)
    codes = command_codes(volts, 2, _CHANNEL_ROWS[2], 12.25, per_v)   # row 2: backup 2 on, backup 1 off
    assert codes[0] == 0 and codes[1:] == (cal.volts_to_code(12.25),) * 7
    assert command_codes(volts, 2, _CHANNEL_ROWS[3], 120.0, per_v) == (cal.volts_to_code(100.0),) * 8
    assert volts[2, 0] == 120.0   # the record keeps what was asked; the codes are clamped


@pytest.mark.skipif(P.tuple_codec("BENCH_CMD", P.CMD_FIELDS).pack_scaled is None and not os.environ.get("HIL_REQUIRE_C"),
                    reason="the codec's C extension is not built (the loop then uses command_codes and pack)")
def test_the_codecs_one_call_command_equals_the_conversion_and_the_pack():
    # Period._frame: the codec's pack_scaled (C) where it is built, numba's command_codes and
    # the pack elsewhere; the same payload and the same volts record for any row and u
    from controllers.ftc import _CHANNEL_ROWS
    from hil.run.dac import LIMIT_V, command_codes
    codec = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)
    per_v = 65535 / 100.0
    rng = np.random.default_rng(11)
    a, b = np.zeros((6, 8)), np.zeros((6, 8))
    rows = list(_CHANNEL_ROWS) + [rng.uniform(-1.5, 1.5, 8) for _ in range(4)]
    specials = [0.0, -0.0, 100.0, 100.0000001, 99.99999, 1e-12, -1e-12, 1e300, -1e300, np.inf, -np.inf, np.nan]
    for i in range(3000):
        row = rows[i % len(rows)]
        u = float(rng.choice(specials)) if i % 5 == 0 else float(rng.uniform(-30, 140))
        k = int(rng.integers(0, 6))
        counter, enable = int(rng.integers(0, 256)), int(rng.integers(0, 256))
        want = codec.raw_pack(counter, enable, *command_codes(a, k, row, u, per_v))
        got = codec.pack_scaled(counter, enable, u, row, per_v, LIMIT_V, b, k)
        assert got == want, (row, u)
        assert np.array_equal(a[k], b[k], equal_nan=True)
    for bad, match in ((np.zeros(7), "row of 8"), (np.zeros(8, dtype=np.float32), "float64"),
                       (np.zeros(16)[::2], "contiguous")):
        with pytest.raises((ValueError, TypeError, BufferError), match=match):
            codec.pack_scaled(1, 0, 1.0, bad, per_v, LIMIT_V, b, 0)
    with pytest.raises(ValueError, match="0 <= k < N"):
        codec.pack_scaled(1, 0, 1.0, rows[0], per_v, LIMIT_V, b, 6)
    with pytest.raises(ValueError, match="0 <= k < N"):
        codec.pack_scaled(1, 0, 1.0, rows[0], per_v, LIMIT_V, np.zeros((6, 7)), 0)
    with pytest.raises(ValueError, match="outside its signal range"):     # a code the field cannot hold
        codec.pack_scaled(1, 0, 1.0, rows[1], 1e6, LIMIT_V, b, 0)
    with pytest.raises(ValueError, match="outside its signal range"):
        codec.pack_scaled(300, 0, 1.0, rows[1], per_v, LIMIT_V, b, 0)
    with pytest.raises(TypeError, match="arguments"):
        codec.pack_scaled(1.0, rows[1], per_v)


@pytest.mark.parametrize("lo, hi", [(-0.76, 0.76), (-1.2e6, 1.2e6), (-3e6, 6e6), (20.0, 26.0), (0.0, 1.0),
                                    (-0.19, 0.44), (3.0, 3.0), (-1e-7, 4e-7), (97.0, 101.0)])
def test_plot_ranges_hold_the_data_and_two_to_eight_labelled_ticks(lo, hi):
    from hil.records.recording import MAX_TICKS, labelled_ticks, nice_range
    a, b = nice_range(lo, hi)
    assert a <= lo and b >= hi
    assert 2 <= labelled_ticks(a, b) <= MAX_TICKS
    assert b - a <= 25 * max(hi - lo, 1e-3 * max(abs(lo), abs(hi)), 1e-9)    # not blown up


def _blueprint_rows(rrd):
    from rerun.chunk import RrdReader
    reader = RrdReader(str(rrd))
    rows = {}
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        rb = chunk.to_record_batch()      # (timestamp columns need pandas to become Python objects)
        rows.setdefault(str(chunk.entity_path), {}).update(
            {n: rb.column(n).to_pylist() for n in rb.schema.names if ":" in n})
    return rows


def test_recording_opens_on_labelled_axes_a_zoom_of_the_fast_part_and_a_readable_event_list(paper_run):
    from hil.records.readback import _chunks, rrd_events
    from hil.records.recording import labelled_ticks
    out, m = paper_run
    rows = _blueprint_rows(out / "run.rrd")
    views = {path: r["ViewBlueprint:display_name"][0][0] for path, r in rows.items()
             if "ViewBlueprint:display_name" in r}
    axes = {path.rsplit("/", 1)[0]: r["ScalarAxis:range"][0][0] for path, r in rows.items()
            if "ScalarAxis:range" in r}
    assert axes and all(2 <= labelled_ticks(*rng) <= 8 for rng in axes.values()), axes
    error = next(p for p, n in views.items() if n == "Tracking error (µm)")
    assert labelled_ticks(*axes[error]) >= 3            # was one ("0") on ±0.76 µm
    # the 50 and 100 Hz segments (6 % of the run) also on their own, over exactly their span
    seg = {s["name"]: s for s in m["tracking"]["segments"]}
    zoomed = [p for p, n in views.items() if n.startswith("50Hz and 100Hz:")]
    assert len(zoomed) == 2
    for p in zoomed:
        (r,) = rows[p + "/VisibleTimeRanges"]["VisibleTimeRanges:ranges"][0]
        assert r["range"]["start"] == round(seg["50Hz"]["t0_s"] * 1e9)
        assert r["range"]["end"] == round(seg["100Hz"]["t1_s"] * 1e9)
    # every event, in time order, in the document the Events tab shows
    table = [c.to_record_batch().column("TextDocument:text").to_pylist()[-1][0] for c in _chunks(out / "run.rrd")
             if str(c.entity_path) == "/events_table"][-1]
    lines = [ln for ln in table.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    events = rrd_events(out / "run.rrd")
    assert [float(ln.split("|")[1]) for ln in lines] == pytest.approx([e[0] for e in events], abs=1e-4)
    assert [ln.split("|")[3].strip() for ln in lines] == [e[2].replace("|", "/") for e in events]


def test_the_recordings_scalar_columns_are_what_rerun_s_own_scalars_columns_send(tmp_path):
    """RerunRecorder builds each chunk's Scalars column from its parts (speed); rerun's own
    ``rr.Scalars.columns`` of the same values gives the same chunks back (schema, metadata,
    values, NaN included)."""
    import warnings
    import rerun as rr
    from rerun.chunk import RrdReader
    from hil.records.recording import RerunRecorder
    t = np.arange(2304) / 2500.0
    v = np.sin(t * 50.0)
    v[[3, 700]] = np.nan
    lean = RerunRecorder(tmp_path / "lean.rrd", run_id="same", closed_loop=True, observer=False)
    for i in range(3):      # chunks of two lengths: the kept offsets follow
        n = 2304 - i // 2
        lean.rec.send_columns("tracking/sensor", indexes=[rr.TimeColumn("time", duration=t[:n] + i)],
                              columns=lean._scalars(v[:n]))
    lean.close()
    ref = rr.RecordingStream("piezo-hil", recording_id="same")
    ref.save(str(tmp_path / "ref.rrd"))
    for i in range(3):
        n = 2304 - i // 2
        ref.send_columns("tracking/sensor", indexes=[rr.TimeColumn("time", duration=t[:n] + i)],
                         columns=rr.Scalars.columns(scalars=v[:n]))
    ref.disconnect()

    def batches(name):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            chunks = RrdReader(str(tmp_path / name)).stream().to_chunks()
        out = [c.to_record_batch() for c in chunks if str(c.entity_path) == "/tracking/sensor" and not c.is_static]
        return [b.drop_columns([n for n in b.schema.names if "RowId" in n or "row_id" in n]) for b in out]
    a, b = batches("lean.rrd"), batches("ref.rrd")
    assert len(a) == len(b) == 3
    def meta(m):
        return {k: v for k, v in (m or {}).items() if k != b"rerun:id"}     # the chunk's own random id aside
    for x, y in zip(a, b):
        assert x.schema.equals(y.schema) and meta(x.schema.metadata) == meta(y.schema.metadata)
        assert [meta(f.metadata) for f in x.schema] == [meta(f.metadata) for f in y.schema]
        assert x.column("time").equals(y.column("time"))
        sx, sy = x.column("Scalars:scalars"), y.column("Scalars:scalars")
        assert sx.offsets.equals(sy.offsets) and sx.null_count == sy.null_count == 0
        np.testing.assert_array_equal(sx.values.to_numpy(), sy.values.to_numpy())   # NaN where NaN
        assert np.isnan(sx.values.to_numpy()).sum() == 2


def test_reading_one_series_back_gives_what_reading_all_gives(paper_run):
    from hil.records.readback import rrd_series
    out, _ = paper_run
    every = rrd_series(out / "run.rrd")
    one = rrd_series(out / "run.rrd", {"/diagnosis/fault/f_hat"})
    assert list(one) == ["/diagnosis/fault/f_hat"]
    np.testing.assert_array_equal(one["/diagnosis/fault/f_hat"][0], every["/diagnosis/fault/f_hat"][0])
    np.testing.assert_array_equal(one["/diagnosis/fault/f_hat"][1], every["/diagnosis/fault/f_hat"][1])


def test_a_node_without_a_simulation_channel_is_run_as_a_real_board(tmp_path, capsys):
    # issue 24: a board has no simulation channel. The run accepts --fault none (and runs
    # without breakdowns by default), says what it cannot know instead of printing zeros,
    # and labels the temperature with what the node measured beside what was asked
    import uuid

    from hil.cli import main as cli_main
    from hil.run.nodes import NodeProcess
    bus = f"hil-ipc:board-{uuid.uuid4().hex[:8]}"
    node = NodeProcess(bus)          # its simulation channel is never used: a board's stand-in
    try:
        node.wait_ready(connect=False)
        args = ["run", "--quiet", "--bus", bus, "--node", "external", "--reference", "sine:5:1:5", "--duration", "0.6"]
        assert cli_main([*args, "--fault", "none", "--out", str(tmp_path / "none")]) == 0
        capsys.readouterr()
        rc = cli_main([*args, "--temperature", "40", "--out", str(tmp_path / "hot")])
        out, err = capsys.readouterr()
    finally:
        node.close()
    assert rc == 0
    m = json.loads((tmp_path / "hot" / "metrics.json").read_text())
    assert m["status"] == "completed" and m["run"]["faults_scheduled"] == []
    assert m["faults"] is None and m["diagnosis"]["missed"] is None and m["diagnosis"]["false_alarms"] is None
    assert m["diagnosis"]["truth"].startswith("unknown: no ground truth") and m["diagnosis"]["backups_on"] == []
    assert "unknown: no ground truth" in out and "false alarms 0" not in out
    assert m["truth"]["temperature_c"] is None
    assert [c["name"] for c in m["verdict"]["checks"]] == ["MPC solver failure rate"]   # nothing it cannot know
    assert m["run"]["temperature_c"] == 40.0 and abs(m["run"]["measured_temperature_c"] - 23.0) < 1.5
    assert any("chamber thermocouples read" in w for w in m["warnings"])
    assert "  warning: the node's chamber thermocouples read" in out          # in the summary, even with --quiet
    assert "(chamber 2" in out.splitlines()[0]


def test_the_smo_reads_a_fault_when_cold_partly_because_of_the_wider_cold_hysteresis(tmp_path):
    # README (Detection): without a fault the SMO's f̂a is about 6(ψ-1)u/(u-h), +0.17 at
    # 19 °C; the +0.22 it reads there is that and the cold hysteresis broadening, which a
    # plant without the broadening shows (its f̂a falls to the formula's)
    from hil.records.readback import rrd_series

    def before_fault(plant):
        m = run(RunConfig(observer="smo", temperature_c=19.0, duration_s=1.6, plant=plant,
                          out=str(tmp_path / str(plant)), progress=False))
        t, f = rrd_series(tmp_path / str(plant) / "run.rrd")["/diagnosis/fault/f_hat"]
        tf = m["faults"][0]["t_fault_s"]
        return float(np.mean(f[(t > tf - 0.02) & (t < tf)]))
    assert before_fault(None) == pytest.approx(0.22, abs=0.01)
    assert before_fault({"cold_hysteresis_per_c": 0.0}) == pytest.approx(0.176, abs=0.01)
