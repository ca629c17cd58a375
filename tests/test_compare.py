"""hil compare: metrics side by side, and a recording that overlays the runs."""
import pytest

from hil.cli import main as cli_main
from hil.run import RunConfig, run
from hil.records.readback import rrd_series


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    out = []
    for obs in ("fdesmo", "smo"):
        d = root / obs
        m = run(RunConfig(controller="mpc", observer=obs, temperature_c=40, reference="sine:5:1:5", duration_s=0.5,
                          faults=["3@0.3"], out=str(d), progress=False))
        out.append((d, m))
    return out


def test_compare_prints_both_runs_and_the_difference(two_runs, tmp_path, capsys):
    (a, ma), (b, mb) = two_runs
    rc = cli_main(["compare", str(a), str(b), "--out", str(tmp_path / "c.rrd")])
    assert rc == 0
    out = capsys.readouterr().out
    assert f"A: {a}  ({ma['run']['name']})" in out and f"B: {b}  ({mb['run']['name']})" in out
    row = next(line for line in out.splitlines() if line.startswith("RMSE µm"))
    cells = row.split()
    assert float(cells[2]) == pytest.approx(ma["tracking"]["rmse_um"], rel=1e-3)
    assert float(cells[3]) == pytest.approx(mb["tracking"]["rmse_um"], rel=1e-3)
    assert float(cells[4]) == pytest.approx(mb["tracking"]["rmse_um"] - ma["tracking"]["rmse_um"], rel=1e-3,
                                            abs=1e-6)
    det = next(line for line in out.splitlines() if line.startswith("fault 1 detection ms")).split()
    assert float(det[4]) == pytest.approx(1e3 * ma["faults"][0]["detection_delay_s"], rel=1e-3)
    # the overlay: each quantity once per run, on the runs' own times
    s = rrd_series(tmp_path / "c.rrd")
    for ent in ("tracking/sensor", "diagnosis/fault/f_hat", "voltages/ch2"):
        for k, d in (("a", a), ("b", b)):
            t, v = s[f"/{ent}/{k}"]
            t0, v0 = rrd_series(d / "run.rrd")[f"/{ent}"]
            assert (t == t0).all() and ((v == v0) | (v != v)).all()


def test_compare_needs_two_runs_that_exist(two_runs, tmp_path, capsys):
    (a, _), _ = two_runs
    assert cli_main(["compare", str(a), "--no-recording"]) == 2
    assert "at least two runs" in capsys.readouterr().err
    assert cli_main(["compare", str(a), str(tmp_path / "gone"), "--no-recording"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such run folder" in err[0]
