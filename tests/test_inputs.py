"""Bad input gets one clear line, and no record is lost or mixed (issue 15).

Every command-line option and campaign key is walked with bad values: each gets exactly
one line naming the option or key and what was expected, exit code 2, and no traceback."""
import json
import os
import subprocess
import sys

import pytest

from hil.cli import main

ROOT = os.path.join(os.path.dirname(__file__), "..")


def one_line_error(capsys, argv, code=2):
    rc = main(argv)
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == code, (argv, rc, err)
    assert "Traceback" not in err and len(lines) == 1, (argv, err)
    return lines[0]


RUN_BAD = [
    (["--duration", "nan"], "--duration"), (["--duration", "inf"], "--duration"), (["--duration", "1e9"], "--duration"),
    (["--duration", "-1"], "--duration"), (["--seed", "-1"], "--seed"), (["--noise", "nan"], "--noise"),
    (["--noise", "-1"], "--noise"), (["--noise", "5"], "--noise"), (["--warmup", "nan"], "--warmup"),
    (["--warmup", "1e9"], "--warmup"), (["--temperature", "nan"], "--temperature"),
    (["--temperature", "500"], "--temperature"), (["--setpoint", "nan"], "--setpoint"),
    (["--ki", "nan"], "--ki"), (["--ki", "-5"], "--ki"), (["--du-weight", "-1"], "--du-weight"),
    (["--du-weight", "inf"], "--du-weight"), (["--watchdog", "0"], "--watchdog"),
    (["--watchdog", "300"], "--watchdog"), (["--node-timeout", "0"], "--node-timeout"),
    (["--lockstep-timeout", "9"], "--lockstep-timeout"), (["--max-miss-rate", "nan"], "--max-miss-rate"),
    (["--max-duration", "1e9"], "--max-duration"),
    (["--reference", "sine:1:nan:5"], "expected a finite number"), (["--reference", "step:0.5:1:inf"], "finite"),
    (["--reference", "sine:1:0:50"], "sensor can read"), (["--reference", "wave:1"], "--reference"),
    (["--fault", "3@nan"], "--fault"), (["--fault", "3@inf"], "--fault"), (["--fault", "9@1"], "layer"),
    (["--fault", "3@-1"], "--fault"), (["--bus-fault", "spill:cmd@1"], "--bus-fault"),
    (["--bus", "nosuch:x"], "--bus"), (["--model", "/nonexistent/model.toml"], "--model"),
    (["--observer", "scheduled"], "psi"), (["--controller", "open-loop"], "--drive"),
    (["--controller", "open-loop", "--drive", "sine:1:0:200"], "0-100 V"),
    (["--node", "external"], None),          # a real board: runs nothing without a bus... covered elsewhere
]


@pytest.mark.parametrize("args, match", [a for a in RUN_BAD if a[1] is not None])
def test_every_bad_run_option_gets_one_line_and_exit_2(capsys, tmp_path, args, match):
    line = one_line_error(capsys, ["run", "--quiet", "--out", str(tmp_path / "r"), *args])
    assert line.startswith("hil run: error: ") and match in line, line
    assert not (tmp_path / "r" / "run.rrd").exists()            # refused before anything was recorded


@pytest.mark.parametrize("out, match", [("FILE/sub", "is a file"), ("/proc/hil-run", "cannot"),
                                        ("FILE", "a file of that name")])
def test_an_output_path_that_cannot_take_files_gets_one_line(capsys, tmp_path, out, match):
    f = tmp_path / "FILE"
    f.write_text("x")
    out = out.replace("FILE", str(f))
    line = one_line_error(capsys, ["run", "--quiet", "--out", out])
    assert "--out" in line and match in line


@pytest.mark.skipif(os.geteuid() != 0 or not sys.platform.startswith("linux"), reason="needs root to mount")
def test_a_read_only_or_full_disk_gets_one_line_and_keeps_what_was_recorded(capsys, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(ro)]).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        line = one_line_error(capsys, ["run", "--quiet", "--out", str(ro / "run")])
        assert "--out" in line and "Read-only" in line
    finally:
        subprocess.run(["umount", str(ro)])
    full = tmp_path / "full"
    full.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(full)]).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        # its own process, as a user runs it (rerun's logging is set up when rerun loads:
        # in this process another test has loaded it long before)
        env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"}
        r = subprocess.run([sys.executable, "-m", "hil", "run", "--quiet", "--out", str(full / "run")],
                           capture_output=True, text=True, env=env)
        err = r.stderr
        assert r.returncode == 1 and "Traceback" not in err
        # issue 25: rerun's own ERROR line came first; now the bench's one line alone, naming
        # what was kept and what was lost
        assert len([ln for ln in err.splitlines() if ln.strip()]) == 1, err
        assert "No space left" in err and "kept:" in err and "lost:" in err and "hil salvage" in err, err
        m = json.loads((full / "run" / "metrics.json").read_text())   # valid JSON, and not a lie
        assert m["status"] in ("running", "failed")
        assert not [p.name for p in (full / "run").iterdir() if p.name.endswith(".tmp")]   # nothing half-written left
    finally:
        subprocess.run(["umount", str(full)])


def test_metrics_are_always_valid_json(tmp_path):
    from hil.jsonio import json_safe
    bad = {"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": float("-inf")}}
    assert json.loads(json.dumps(json_safe(bad), allow_nan=False)) == {"a": None, "b": [1.0, None], "c": {"d": None}}
    from hil.run import RunConfig, run
    run(RunConfig(controller="open-loop", drive="sine:5:10:90", duration_s=0.2, out=str(tmp_path), progress=False))
    json.loads((tmp_path / "metrics.json").read_text(), parse_constant=lambda c: pytest.fail(f"bare {c}"))


def test_a_json_template_writes_what_encoding_the_whole_document_writes():
    import numpy as np
    from hil.jsonio import JsonTemplate, json_default
    doc = {"status": "running", "run_id": "x", "nested": {"a": [1, 2, {"b": None}], "s": "q\"uote\\n"},
           "n": np.int64(3), "empty": {}, "list": []}
    t = JsonTemplate(doc, "progress")
    for value in ({"samples": 2304, "run_time_s": 0.9216, "t": "2026-12-18T07:00:00.000+00:00"}, {}, [1, {"x": 2}],
                  None, "a\nb", 1.5):
        assert t.text(value) == json.dumps({**doc, "progress": value}, indent=2, default=json_default) + "\n"
    # a key already in the document goes last, with its new value
    t = JsonTemplate({"progress": 1, "a": 2}, "progress")
    assert json.loads(t.text(5)) == {"a": 2, "progress": 5} and list(json.loads(t.text(5))) == ["a", "progress"]


MODEL_BAD = [
    ("n_nominal = -3", "n_nominal"), ("n_nominal = 0", "n_nominal"), ("kd33_m = 1e300", "kd33_m"),
    ("pi_weights = [nan, 0, 0, 0, 0, 0, 0, 0, 0]", "pi_weights"), ("g_num = [nan, 1.0]", "g_num"),
    ("g_num = [0]", "g_num"), ("k_m = -1", "k_m"), ('k_m = "x"', "k_m"), ("[psi]\n'40' = nan", "psi"),
]


@pytest.mark.parametrize("line, key", MODEL_BAD)
def test_bad_model_files_get_one_line_naming_the_key(capsys, tmp_path, line, key):
    p = tmp_path / "m.toml"
    p.write_text(line + "\n")
    for ctrl in ("mpc", "fffb"):
        err = one_line_error(capsys, ["run", "--quiet", "--controller", ctrl, "--model", str(p),
                                      "--out", str(tmp_path / "r")])
        assert "--model" in err and key in err, err


CAMPAIGN_HEAD = '[campaign]\nname="x"\n'
RUN_STEP = '[[steps]]\nname="a"\nkind="run"\ntemperatures=[23]\ncontrollers=["pid"]\n'
CAMPAIGN_BAD = [
    (RUN_STEP + 'ki = "abc"\n', "ki"), (RUN_STEP + "du_weight = -0.5\n", "du_weight"),
    (RUN_STEP + "noise_um = -1.0\n", "noise_um"),
    (RUN_STEP + "noise_um = nan\n", "noise_um"), (RUN_STEP + "seeds = [-1]\n", "seeds"),
    (RUN_STEP + 'duration_s = "x"\n', "duration_s"), (RUN_STEP + 'model = "m.toml"\n', "model"),
    (RUN_STEP.replace("temperatures=[23]", "temperatures=[nan]"), "temperatures"), (RUN_STEP + "bus_faults = { a = [\"spill\"] }\n",
                                                            "bus_faults"),
    ('[[steps]]\nname="c"\nkind="characterize"\ntemperatures=[23]\ndrives=["sine:1:0:100"]\nplant = { nope = 1 }\n',
     "nope"),
    ('[[steps]]\nname="c"\nkind="characterize"\ntemperatures=[23]\ndrives=["sine:1:0:100"]\nplant = { k_m = -1 }\n',
     "k_m"),
    ('[[steps]]\nname="c"\nkind="characterize"\ntemperatures=[23]\ndrives=["sine:1:0:100"]\nplant = { n_nominal = 0 }\n',
     "n_nominal"),
    ('[[steps]]\nname="s"\nkind="soak"\ntemperatures=[40]\ntolerance_c = "x"\n', "tolerance_c"),
    ('[[steps]]\nname="s"\nkind="soak"\ntemperatures=[40]\nmax_hours = 1e9\n', "max_hours"),
    ('[[steps]]\nname="m"\nkind="montecarlo"\ncases=5\ntemperature_c = [nan, nan]\n', "temperature_c"),
    ('[[steps]]\nname="m"\nkind="montecarlo"\ncases=5\nfault_time_s = [4.0, 5.0]\n', "not before the run ends"),
    ('[[steps]]\nname="m"\nkind="montecarlo"\ncases=10000000\n', "cases"),
    ('[[steps]]\nname="m"\nkind="montecarlo"\ncases=3\nobservers=["scheduled"]\n', "psi"),
]


@pytest.mark.parametrize("body, match", CAMPAIGN_BAD)
def test_campaign_check_runs_the_runs_own_validation(capsys, tmp_path, body, match):
    p = tmp_path / "c.toml"
    (tmp_path / "m.toml").write_text("n_nominal = 0\n")
    p.write_text(CAMPAIGN_HEAD + body.replace('"m.toml"', f'"{tmp_path / "m.toml"}"'))
    for argv in (["campaign", "check", str(p)], ["campaign", "run", str(p), "--out", str(tmp_path / "o")]):
        line = one_line_error(capsys, argv)
        assert str(p) in line and match in line, line
    assert not (tmp_path / "o" / "results.jsonl").exists()


@pytest.mark.parametrize("make, match", [("binary", "not a text file"), ("folder", "is a folder")])
def test_campaign_files_that_are_not_text_get_one_line(capsys, tmp_path, make, match):
    p = tmp_path / "c.toml"
    if make == "binary":
        p.write_bytes(bytes(range(256)) * 4)
    else:
        p.mkdir()
    assert match in one_line_error(capsys, ["campaign", "check", str(p)])


def test_a_campaign_with_failed_cases_exits_non_zero_and_says_how_many(capsys, tmp_path):
    p = tmp_path / "c.toml"
    # a case the run refuses only when it starts (its model file goes away after the check)
    m = tmp_path / "m.toml"
    m.write_text("source = 'x'\n")
    p.write_text(CAMPAIGN_HEAD + RUN_STEP.replace('temperatures=[23]', 'temperatures=[23, 40]')
                 + f'model = "{m}"\nduration_s = 0.2\nreference = "sine:5:1:5"\n')
    from hil.campaign import cases as C
    orig = C.run_case

    def flaky(case, out_dir, model=None):
        if case["params"]["temperature_c"] == 40:
            # (and not shipped with the case: hil.campaign.cases.ship_inputs)
            case = {**case, "files": {}, "params": {**case["params"], "model": str(tmp_path / "gone.toml")}}
        return orig(case, out_dir, model)
    C.run_case = flaky
    try:
        rc = main(["campaign", "run", str(p), "--out", str(tmp_path / "o"), "--quiet"])
    finally:
        C.run_case = orig
    out, err = capsys.readouterr()
    assert rc == 1 and "1 of 2 case(s) failed" in err


def test_a_second_campaign_into_the_same_folder_is_refused_with_the_owner(capsys, tmp_path):
    from hil.campaign.lock import FolderLock
    lock = FolderLock(tmp_path, "first")
    try:
        p = tmp_path / "c.toml"
        p.write_text(CAMPAIGN_HEAD + RUN_STEP + "duration_s = 0.2\nreference = 'sine:5:1:5'\n")
        line = one_line_error(capsys, ["campaign", "run", str(p), "--out", str(tmp_path)])
        assert f"in use by campaign 'first' (pid {os.getpid()}, started " in line
    finally:
        lock.release()
    # once the first is gone (its lock is the kernel's: kill -9 releases it too), it runs
    assert main(["campaign", "run", str(p), "--out", str(tmp_path), "--quiet"]) == 0


def test_identify_checks_its_output_folder_before_the_fit(capsys, tmp_path):
    line = one_line_error(capsys, ["identify", str(tmp_path / "nolog.blf"), "--out",
                                   str(tmp_path / "no" / "such" / "model.toml")])
    assert "--out" in line and "does not exist" in line


def test_a_dask_address_that_is_no_scheduler_gets_one_line(capsys, tmp_path):
    import socket
    import threading
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def junk():
        try:
            c, _ = srv.accept()
            c.sendall(b"\xff" * 4096)
            c.close()
        except OSError:
            pass
    th = threading.Thread(target=junk, daemon=True)
    th.start()
    p = tmp_path / "c.toml"
    p.write_text(CAMPAIGN_HEAD + RUN_STEP + "duration_s = 0.2\nreference = 'sine:5:1:5'\n")
    port = srv.getsockname()[1]
    rc = main(["campaign", "run", str(p), "--out", str(tmp_path / "o"), "--executor", f"dask://127.0.0.1:{port}"])
    _out, err = capsys.readouterr()
    srv.close()
    assert rc == 1 and "Traceback" not in err and "Dask" in err


def test_a_run_killed_at_any_moment_never_leaves_another_runs_metrics_beside_its_recording(tmp_path):
    """The run folder is claimed (metrics.json: running, this run's id) before anything in
    it is replaced: after a kill -9 at any moment, either completed metrics sit beside
    their own run's recording (the old run's untouched, or the new run's if the kill came
    after it finished), or the metrics say a run was going on."""
    import hashlib
    import random
    import time
    out = tmp_path / "r"
    args = [sys.executable, "-m", "hil", "run", "--quiet", "--out", str(out), "--controller", "pid",
            "--reference", "sine:5:1:6", "--duration", "0.6"]
    env = {**os.environ, "CI": "1"}
    subprocess.run(args, check=True, env=env)
    digest = lambda: hashlib.sha256((out / "run.rrd").read_bytes()).hexdigest()  # noqa: E731
    done = {json.loads((out / "metrics.json").read_text())["run"]["run_id"]: digest()}
    rng = random.Random(7)
    seen = set()
    for i in range(8):
        p = subprocess.Popen(args, env=env)
        if i % 2:
            time.sleep(rng.uniform(0.05, 2.0))      # any moment, claimed or not
        else:
            # right after the claim, whatever the machine's speed: these kills land inside a run
            while p.poll() is None:
                try:
                    now = json.loads((out / "metrics.json").read_text())
                except (OSError, ValueError):
                    now = {}
                if now.get("status") == "running" and now["run"]["run_id"] not in done:
                    break
                time.sleep(0.002)
        p.kill()
        p.wait()
        m = json.loads((out / "metrics.json").read_text())
        rid = m["run"]["run_id"]
        if m["status"] == "completed":
            rrd = (out / "run.rrd").read_bytes()
            assert rid.encode() in rrd, "completed metrics beside another run's recording"
            if rid in done:
                assert digest() == done[rid], "a completed run's recording was replaced under its metrics"
            done[rid] = digest()
            seen.add("completed")
        else:
            assert m["status"] == "running" and rid not in done
            seen.add("claimed")
    assert "claimed" in seen           # the kills right after a claim found it
