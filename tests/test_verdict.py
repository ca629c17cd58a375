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
