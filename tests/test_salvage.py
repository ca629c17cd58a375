"""A killed run's folder (issue 25): the records trail the run by about a second at most,
``hil salvage`` (and ``hil export``/``view``/``compare`` by themselves) finish them, and a
live run's folder is never touched. The script with more kills, on both clocks, is
benchmarks/kill_run.py."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import kill_run  # noqa: E402


@pytest.mark.parametrize("seed", [1, 2])
def test_a_lockstep_run_killed_at_a_random_moment_is_salvaged_to_within_a_second(tmp_path, seed):
    r = kill_run.trial(tmp_path / "run", clock="lockstep", seed=seed)
    assert r["killed_after_progress"], r          # the kill came during the run, not before or after it
    assert r["verify_before"] is not None          # rerun refused the killed file as it was
    assert r["verify_after"] is None, r            # and takes the salvaged one
    assert r["status"] == "killed" and r["survivors"] == 0, r
    # recording, bus log and progress each cover all but at most about a second of the others
    assert r["spread_s"] <= kill_run.ALLOWED_S, r
    assert r["recording_samples"] > 0 and r["bus_log_frames"] > 0
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["tracking"]["samples"] == r["recording_samples"] and m["verdict"]["passed"] is False
    assert not list((tmp_path / "run").glob("*.tmp"))


def test_a_command_that_opens_a_killed_runs_folder_salvages_it_in_one_line(tmp_path):
    kill_run.trial(tmp_path / "run", clock="lockstep", seed=3, salvage=False)
    from hil.records.salvage import killed
    assert killed(tmp_path / "run")
    r = subprocess.run([sys.executable, "-m", "hil", "export", str(tmp_path / "run"), "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, env={**os.environ, "CI": "1"})
    assert r.returncode == 0, r.stderr
    notes = [ln for ln in r.stderr.splitlines() if "killed run" in ln]
    assert len(notes) == 1 and notes[0].startswith("hil export: note:"), r.stderr
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["status"] == "killed"
    assert not killed(tmp_path / "run")
    r = subprocess.run([sys.executable, "-m", "hil", "salvage", str(tmp_path / "run")], capture_output=True, text=True)
    assert r.returncode == 1 and "not a killed one" in r.stderr     # once is enough, and said


def test_a_live_runs_folder_is_not_salvaged(tmp_path):
    from hil.errors import RecordsError
    from hil.records.salvage import RunLock, killed, salvage
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.json").write_text(json.dumps({"schema": 1, "status": "running", "run": {}}))
    lock = RunLock(out, owner=True)               # this process: alive
    try:
        assert not killed(out)
        with pytest.raises(RecordsError, match="still running"):
            salvage(out)
    finally:
        lock.release()
    assert killed(out)                            # let go (as a killed process's lock is): killed


def test_a_resumed_campaign_salvages_its_killed_cases_folder_before_running_it_again(tmp_path, capsys):
    # a case cut off by a kill: its folder says running, nobody holds it, and results.jsonl
    # has no line for it. The resume finishes the folder (one note), then runs the case.
    from hil.campaign import run_campaign
    camp = tmp_path / "c.toml"
    camp.write_text('[campaign]\nname = "k"\n[[steps]]\nname = "a"\nkind = "run"\ntemperatures = [23]\n'
                    'controllers = ["pid"]\nobservers = ["fdesmo"]\nfaults = { none = [] }\n'
                    'reference = "sine:5:1:6"\nduration_s = 0.3\n')
    out = tmp_path / "out"
    run_campaign(camp, out, progress=False)
    case = next((out / "cases").rglob("metrics.json")).parent
    (out / "results.jsonl").write_text("")                       # as if killed before its line
    doc = json.loads((case / "metrics.json").read_text())
    (case / "metrics.json").write_text(json.dumps({"schema": 1, "status": "running", "run": doc["run"],
                                                   "progress": {"samples": 500, "run_time_s": 0.2}}))
    summary = run_campaign(camp, out, progress=True)
    err = capsys.readouterr().err
    notes = [ln for ln in err.splitlines() if "killed run" in ln]
    assert len(notes) == 1 and "it runs again" in notes[0], err
    assert summary["failed_cases"] == [] and json.loads((case / "metrics.json").read_text())["status"] == "completed"


def _cut_run(tmp_path, rrd_bytes=None, blf_bytes=None):
    """The folder of a run killed while running: a whole 0.2 s run's files, each cut to its
    first ``*_bytes`` (None: whole; no bus log when blf_bytes is None), and its metrics.json
    still 'running'."""
    from hil.run import RunConfig, run
    whole = tmp_path / "whole"
    run(RunConfig(duration_s=0.2, out=str(whole), progress=False))
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.rrd").write_bytes((whole / "run.rrd").read_bytes()[:rrd_bytes])
    if blf_bytes is not None:
        (out / "bus.blf").write_bytes((whole / "bus.blf").read_bytes()[:blf_bytes])
    (out / "metrics.json").write_text(json.dumps({"schema": 1, "status": "running", "run": {}}))
    return out


@pytest.mark.parametrize("keep", [12, 300])
def test_a_run_killed_before_its_recording_held_anything_is_salvaged_as_empty(tmp_path, keep):
    # a campaign's resume crashed on such a folder ("ValueError: No recording store found
    # in RRD file", rerun's reader on a file cut before its first store's first message)
    from hil.records.salvage import killed, salvage
    out = _cut_run(tmp_path, rrd_bytes=keep)
    assert killed(out)
    salvage(out)
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "killed" and not m["tracking"]


@pytest.mark.parametrize("keep", [0, 30])
def test_a_bus_log_cut_inside_its_file_header_is_salvaged_as_an_empty_log(tmp_path, keep):
    # a resumed campaign crashed on such a case folder in CI ("struct.error: unpack requires
    # a buffer of 72 bytes", python-can's BLFReader on a file shorter than its header)
    import can
    from hil.records.salvage import salvage
    out = _cut_run(tmp_path, blf_bytes=keep)
    salvage(out)
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "killed" and m["salvaged"]["bus_log_frames"] == 0
    assert m["salvaged"]["recording_samples"] > 0
    reader = can.BLFReader(str(out / "bus.blf"))     # the log is a whole, empty BLF file now
    assert list(reader) == []
    reader.stop()


def test_a_kill_between_two_series_chunks_scores_only_the_samples_both_hold():
    # CI: a kill between the recording's chunks of /tracking/sensor and /error/tracking left
    # the error one chunk (2304 samples) shorter or longer; the tracking is scored over the
    # samples every series holds, the count salvage reports as recorded
    import numpy as np

    from hil.records.salvage import _tracking
    e = np.r_[np.full(2304, 0.1), np.full(2304, 5.0)]          # a chunk the sensor series lacks
    tr = _tracking({"/error/tracking": (np.arange(4608) / 2500, e)}, 2304)
    assert tr["samples"] == 2304 and abs(tr["rmse_um"] - 0.1) < 1e-12


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_a_runs_recording_has_its_styles_on_disk_before_its_first_sample(tmp_path, clock):
    """RecordWriter.ready: before the loop, rerun's first write puts the blueprint and the
    series' styles in the file, so a run killed before its first chunk leaves a recording
    a viewer opens with its colours and names (and the first chunk has less to do)."""
    import numpy as np
    from hil.records.readback import _chunks
    from hil.records.trace import Trace
    from hil.records.writer import RecordWriter
    w = RecordWriter(tmp_path, Trace(100, 1 / 2500), run_id="ready", name="ready", closed=True, observer=True,
                     reference=np.zeros(100), ranges={}, log_format="blf", strict=False, clock=clock,
                     running={"schema": 1, "status": "running"})
    try:
        w.ready()
        static = {str(c.entity_path) for c in _chunks(tmp_path / "run.rrd") if c.is_static}
        assert {"/tracking/reference", "/voltages/ch8", "/temperature/internal_tc"} <= static, static
        assert w._metrics is not None       # the progress's template: built here, not in the loop
    finally:
        w.close()
