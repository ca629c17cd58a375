"""Verdicts: limits on any metric (--limit, campaign limits), the exit codes, JUnit XML."""
import json
import xml.etree.ElementTree as ET

import pytest

from hil.cli import main as cli_main
from hil.scoring.verdict import check_limit, parse_limit

M = {"tracking": {"segments": [{"name": "1Hz", "rmse_um": 0.01}, {"name": "100Hz", "rmse_um": 0.3}]},
     "faults": [{"detection_delay_s": 0.012}, {"detection_delay_s": None}], "diagnosis": {"missed": 1},
     "saturation": {"fraction": 0.0}}


@pytest.mark.parametrize("expr, passed, value", [
    ("tracking.segments.100Hz.rmse_um < 0.2 µm", False, 0.3),
    ("tracking.segments.1Hz.rmse_um <= 0.01", True, 0.01),
    ("faults[0].detection_delay_s < 0.05 s", True, 0.012),
    ("faults[*].detection_delay_s < 0.05", False, [0.012, None]),     # a fault never detected fails
    ("diagnosis.missed == 0", False, 1.0),
    ("diagnosis.missed != 0", True, 1.0),
    ("saturation.fraction >= 0", True, 0.0),
    ("tracking.segmnts.100Hz.rmse_um < 1", False, None),              # a typo names nothing: fails
])
def test_a_limit_checks_the_metric_it_names(expr, passed, value):
    c = check_limit(M, parse_limit(expr))
    assert c["passed"] is passed and c["value"] == value
    if value is None:
        assert c["error"] == "metrics.json has no tracking.segmnts.100Hz.rmse_um"


def test_a_limit_over_no_items_passes_and_names_are_kept():
    assert check_limit({"faults": []}, parse_limit("faults[*].detection_delay_s < 0.05"))["passed"]
    lim = parse_limit("fast detection: faults[*].detection_delay_s < 0.05 s")
    assert (lim.name, lim.path, lim.op, lim.value, lim.unit) == ("fast detection", "faults[*].detection_delay_s",
                                                                 "<", 0.05, "s")


@pytest.mark.parametrize("bad", ["rmse", "a < b", "a < nan", "a.. < 1", "a ~ 1", ""])
def test_a_bad_limit_is_refused_with_what_was_expected(bad, capsys, tmp_path):
    with pytest.raises(ValueError, match="expected"):
        parse_limit(bad)
    assert cli_main(["run", "--quiet", "--out", str(tmp_path / "r"), "--limit", bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hil run: error: --limit: expected")
    assert not (tmp_path / "r").exists()


def test_hil_run_limits_set_the_exit_code_and_write_junit(tmp_path, capsys):
    args = ["run", "--quiet", "--controller", "mpc", "--reference", "sine:5:1:5", "--duration", "0.4", "--fault",
            "none"]
    rc = cli_main([*args, "--out", str(tmp_path / "ok"), "--limit", "tracking.rmse_um < 0.5 µm",
                   "--limit", "diagnosis.false_alarms == 0", "--junit", str(tmp_path / "ok.xml")])
    assert rc == 0
    m = json.loads((tmp_path / "ok" / "metrics.json").read_text())
    names = [c["name"] for c in m["verdict"]["checks"]]
    assert "tracking.rmse_um < 0.5" in names and m["verdict"]["passed"]
    suite = ET.parse(tmp_path / "ok.xml").getroot().find("testsuite")
    assert suite.get("failures") == "0" and suite.get("errors") == "0"
    assert [tc.get("name") for tc in suite.findall("testcase")][:1] == ["run completed"]
    capsys.readouterr()
    rc = cli_main([*args, "--out", str(tmp_path / "bad"), "--limit", "tight: tracking.rmse_um < 0.000001 µm",
                   "--junit", str(tmp_path / "bad.xml")])
    assert rc == 3
    cap = capsys.readouterr()
    assert "verdict: FAIL: tight:" in cap.out and "hil run: verdict FAIL: tight" in cap.err
    suite = ET.parse(tmp_path / "bad.xml").getroot().find("testsuite")
    assert suite.get("failures") == "1"
    fail = [tc for tc in suite.findall("testcase") if tc.find("failure") is not None]
    assert [tc.get("name") for tc in fail] == ["tight"]
    assert "limit < 1e-06 µm" in fail[0].find("failure").get("message")


CAMP = '''[campaign]
name = "lim"
[defaults]
reference = "sine:5:1:5"
duration_s = 0.4
limits = ["diagnosis.false_alarms == 0"]
[[steps]]
name = "runs"
kind = "run"
temperatures = [23]
controllers = ["pid", "mpc"]
faults = { none = [] }
limits = ["tracking.rmse_um < 0.05 µm"]
'''


def test_campaign_limits_reach_every_case_the_report_junit_and_exit_code(tmp_path, capsys):
    f = tmp_path / "c.toml"
    f.write_text(CAMP)
    rc = cli_main(["campaign", "run", str(f), "--out", str(tmp_path / "out"), "--quiet", "--junit",
                   str(tmp_path / "c.xml"), "--limit", "saturation.fraction <= 0.5"])
    cap = capsys.readouterr()
    # [defaults]', then the step's, then --limit: PID's 5 Hz error fails 0.05 µm, MPC's passes
    res = {json.loads(x)["id"]: json.loads(x) for x in (tmp_path / "out" / "results.jsonl").read_text().splitlines()}
    assert all(r["params"]["limits"] == ["diagnosis.false_alarms == 0", "tracking.rmse_um < 0.05 µm",
                                         "saturation.fraction <= 0.5"]
               for r in res.values())
    verdicts = {k.split("/")[1].split("-")[0]: r["metrics"]["verdict"]["passed"] for k, r in res.items()}
    assert verdicts == {"pid": False, "mpc": True}
    assert rc == 3 and "1 of 2 case(s) failed their verdict" in cap.err
    report = (tmp_path / "out" / "report.md").read_text()
    assert "## Verdicts" in report and "1 of 2 run cases passed" in report
    assert "runs/pid-fdesmo-23C-none-s0" in report and "tracking.rmse_um < 0.05" in report
    # every case linked: its folder and its recording
    for cid in res:
        assert f"[cases/{cid}](cases/{cid})" in report and f"[run.rrd](cases/{cid}/run.rrd)" in report
        assert (tmp_path / "out" / "cases" / cid / "run.rrd").is_file()
    suite = ET.parse(tmp_path / "c.xml").getroot().find("testsuite")
    assert suite.get("tests") == "2" and suite.get("failures") == "1" and suite.get("errors") == "0"
    # a bad limit in the file: one line naming the file, the step and the key
    f.write_text(CAMP.replace('limits = ["tracking.rmse_um < 0.05 µm"]', 'limits = ["rmse < x"]'))
    assert cli_main(["campaign", "check", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "c.toml" in err[0] and "runs" in err[0] and "limits: expected" in err[0]
    # a limit on a metric that does not exist, or in a unit of another dimension: refused by
    # the check, before any case runs (issue 24)
    for bad, said in (("tracking.rmse_uum < 1", "did you mean tracking.rmse_um?"),
                      ("tracking.rmse_um < 1 s", "is in µm (length), not s (time)")):
        f.write_text(CAMP.replace('limits = ["tracking.rmse_um < 0.05 µm"]', f'limits = ["{bad}"]'))
        assert cli_main(["campaign", "check", str(f)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "runs" in err[0] and said in err[0], err


@pytest.mark.parametrize("expr, message", [
    ("tracking.rmse_uum < 0.1", "no metric tracking.rmse_uum in metrics.json; did you mean tracking.rmse_um?"),
    ("tracking.segments.100Hz.rmse_um < 2 s", "is in µm (length), not s (time)"),
    ("faults[*].detection_delay_s < 5 µm", "is in s (time), not µm (length)"),
    ("timing.miss_rate < 1 furlong", "unknown unit 'furlong'"),
])
def test_a_limit_naming_no_metric_or_the_wrong_dimension_is_refused_before_the_run(expr, message, capsys,
                                                                                   tmp_path):
    # issue 24: the typo ran the whole run and then exited 3; a wrong unit passed silently
    assert cli_main(["run", "--quiet", "--out", str(tmp_path / "r"), "--limit", expr]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hil run: error: --limit: ") and message in err[0], err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("expr, limit, unit, name", [
    ("tracking.rmse_um < 0.2 mm", 200.0, "µm", "tracking.rmse_um < 0.2 mm"),   # converted: the dimension matches
    ("tracking.segments.100Hz.rmse_um < 50 nm", 0.05, "µm", "tracking.segments.100Hz.rmse_um < 50 nm"),
    ("faults[*].detection_delay_s < 20 ms", 0.02, "s", "faults[*].detection_delay_s < 20 ms"),
    ("timing.miss_rate <= 0.5 %", 0.005, "fraction", "timing.miss_rate <= 0.5 %"),
    ("timing.latency_us.p99 < 0.15 ms", 150.0, "µs", "timing.latency_us.p99 < 0.15 ms"),
    ("tracking.rmse_um < 0.5 µm", 0.5, "µm", "tracking.rmse_um < 0.5"),        # the metric's own unit
    ("diagnosis.missed == 0", 0.0, "count", "diagnosis.missed == 0"),          # no unit: the metric's own
])
def test_a_limit_in_another_unit_of_the_same_dimension_is_converted(expr, limit, unit, name):
    from hil.scoring.verdict import checked_limit
    lim = checked_limit(expr)
    assert lim.value == pytest.approx(limit) and lim.unit == unit and lim.name == name


def test_every_number_of_a_run_document_is_in_the_limit_schema(tmp_path):
    # the schema a limit is checked against names every number metrics.json holds (closed
    # loop with faults, open loop with drift), so no real metric is refused
    from hil.run import RunConfig, run
    from hil.scoring.schema import METRICS, shape
    docs = [run(RunConfig(out=str(tmp_path / "a"), progress=False, duration_s=1.6)),
            run(RunConfig(out=str(tmp_path / "b"), progress=False, controller="open-loop", drive="sine:1:0:100",
                          duration_s=0.5, setpoint_c=40.0))]

    def leaves(v, path=""):
        if isinstance(v, dict):
            for k, x in v.items():
                yield from leaves(x, f"{path}.{k}" if path else k)
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for x in v:
                yield from leaves(x, f"{path}[]")
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            yield path
    skip = ("run.", "verdict.", "node.timer.hygiene", "timing.hygiene", "truth.alive", "truth.bad_frames",
            "schema", "drift.window")
    found = {shape(p) for m in docs for p in leaves(m) if not p.startswith(skip)}
    assert found and not (found - set(METRICS)), sorted(found - set(METRICS))


def test_a_run_with_ground_truth_fails_its_verdict_when_it_misses_a_breakdown(tmp_path, capsys):
    # issue 24: at 60 °C the FDeSMO misses the 1 Hz breakdown (trap 8); the summary said so
    # and the verdict said PASS. The default verdict now checks the diagnosis, and the
    # summary lists every check it made
    rc = cli_main(["run", "--quiet", "--temperature", "60", "--duration", "2.0", "--out", str(tmp_path / "hot")])
    out = capsys.readouterr().out
    m = json.loads((tmp_path / "hot" / "metrics.json").read_text())
    assert m["diagnosis"]["missed"] == 1 and rc == 3 and not m["verdict"]["passed"]
    assert "no breakdown missed" in m["verdict"]["failed"]
    assert "verdict: FAIL: no breakdown missed: 1 not == 0 count" in out
    assert "    FAIL  no breakdown missed: 1 == 0 count" in out and "    pass  no false alarm: 0 == 0 count" in out
    rc = cli_main(["run", "--quiet", "--duration", "2.0", "--out", str(tmp_path / "ok")])
    out = capsys.readouterr().out
    assert rc == 0 and "verdict: PASS (3 check(s))" in out and "    pass  no breakdown missed: 0 == 0 count" in out


def test_the_parser_names_the_subcommand_and_the_closest_option(capsys):
    with pytest.raises(SystemExit) as e:
        cli_main(["run", "--controler", "pid"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "usage: hil run " in err
    assert "hil run: error: unrecognized arguments: --controler pid (--controler: did you mean --controller?)" in err
