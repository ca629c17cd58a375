"""hil export: the recording's series, events and the decoded bus log as CSV and Parquet."""
import csv

import numpy as np
import pytest

from hil.cli import main as cli_main
from hil.run import RunConfig, run
from hil.records.readback import bus_frames, rrd_series


@pytest.fixture(scope="module")
def a_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    m = run(RunConfig(controller="mpc", reference="sine:5:1:5", duration_s=0.4, faults=["3@0.2"], out=str(d),
                      progress=False))
    return d, m


def test_csv_and_parquet_hold_the_recording_and_the_decoded_log(a_run, tmp_path, capsys):
    d, m = a_run
    assert cli_main(["export", str(d), "--out", str(tmp_path / "csv")]) == 0
    printed = capsys.readouterr().out.split()
    assert str(tmp_path / "csv" / "samples.csv") in printed and str(tmp_path / "csv" / "events.csv") in printed
    with (tmp_path / "csv" / "samples.csv").open() as f:
        rows = list(csv.DictReader(f))
    s = rrd_series(d / "run.rrd")
    assert len(rows) == m["timing"]["steps"] == len(s["/tracking/sensor"][0])
    # every header carries its unit in brackets (issue 24: the tables are in physical units)
    assert list(rows[0])[0] == "time_s [s]"
    np.testing.assert_array_equal([float(r["tracking_sensor [µm]"]) for r in rows], s["/tracking/sensor"][1])
    np.testing.assert_array_equal([float(r["voltages_ch3 [V]"]) for r in rows], s["/voltages/ch3"][1])
    assert "diagnosis_fault_f_hat" in rows[0]         # dimensionless: no brackets
    with (tmp_path / "csv" / "bus_NODE_SENSOR.csv").open() as f:
        sensor = list(csv.DictReader(f))
    ref = bus_frames(d / "bus.blf")["NODE_SENSOR"]
    assert [int(r["Sample [samples]"]) for r in sensor] == [x["Sample"] for x in ref]          # integers stay integers
    assert [float(r["Sensor [V]"]) for r in sensor] == pytest.approx([x["Sensor"] for x in ref])   # volts, the DBC's
    with (tmp_path / "csv" / "events.csv").open() as f:
        ev = list(csv.DictReader(f))
    assert any("breakdown of layer 3" in e["text"] for e in ev)
    assert cli_main(["export", str(d), "--format", "parquet", "--out", str(tmp_path / "pq")]) == 0
    import pyarrow.parquet as pq
    t = pq.read_table(tmp_path / "pq" / "samples.parquet")
    np.testing.assert_array_equal(t.column("tracking_sensor").to_numpy(), s["/tracking/sensor"][1])
    assert t.schema.field("tracking_sensor").metadata == {b"unit": "µm".encode()}
    assert t.schema.field("time_s").metadata == {b"unit": b"s"}
    assert not t.schema.field("diagnosis_fault_f_hat").metadata
    assert pq.read_table(tmp_path / "pq" / "bus_BENCH_CMD.parquet").num_rows == m["timing"]["steps"]


def test_export_of_something_that_is_not_a_run_is_one_line(tmp_path, capsys):
    assert cli_main(["export", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such run folder" in err[0]
    assert cli_main(["export", str(tmp_path)]) == 2
    assert "no run.rrd" in capsys.readouterr().err


def test_mdf4_holds_the_tables_with_units(a_run, tmp_path, capsys):
    asammdf = pytest.importorskip("asammdf", reason="MDF4 export needs the mdf extra (pip install -e '.[mdf]'); .ci/run tests it")
    d, m = a_run
    assert cli_main(["export", str(d), "--format", "mdf", "--out", str(tmp_path)]) == 0
    assert capsys.readouterr().out.split() == [str(tmp_path / "run.mf4")]
    mdf = asammdf.MDF(str(tmp_path / "run.mf4"))
    groups = [g.channel_group.acq_name for g in mdf.groups]
    assert {"samples", "temperature", "events", "bus_NODE_SENSOR", "bus_BENCH_CMD"} <= set(groups)
    s = rrd_series(d / "run.rrd")
    y = mdf.get("tracking_sensor", group=groups.index("samples"))
    assert y.unit == "µm" and len(y.samples) == m["timing"]["steps"]
    np.testing.assert_array_equal(y.samples, s["/tracking/sensor"][1])
    np.testing.assert_array_equal(y.timestamps, s["/tracking/sensor"][0])
    assert mdf.get("voltages_ch3", group=groups.index("samples")).unit == "V"
    assert mdf.get("temperature_chamber_tc1", group=groups.index("temperature")).unit == "°C"
    sensor = mdf.get("Sensor", group=groups.index("bus_NODE_SENSOR"))
    ref = bus_frames(d / "bus.blf")["NODE_SENSOR"]
    assert sensor.unit == "V" and sensor.samples.tolist() == pytest.approx([x["Sensor"] for x in ref])
    text = mdf.get("text", group=groups.index("events")).samples
    assert any("breakdown of layer 3" in t.decode("utf-8") for t in text)
    mdf.close()


def test_mdf_without_asammdf_says_which_extra(a_run, tmp_path, capsys, monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, "asammdf", None)     # import fails as if not installed
    d, _ = a_run
    assert cli_main(["export", str(d), "--format", "mdf", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "asammdf" in err and ".[mdf]" in err and not list(tmp_path.iterdir())
