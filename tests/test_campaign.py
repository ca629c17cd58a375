"""Campaigns: validation, resume after interruption, failures recorded, executors agree."""
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.campaign import load, run_campaign
from hil.campaign.results import Results, compact
from hil.errors import ConfigError

SMALL = """
[campaign]
name = "small"
description = "two short closed-loop cases and one that fails"

[[steps]]
name = "runs"
kind = "run"
temperatures = [23, 40]
controllers = ["pid"]
observers = ["fdesmo"]
faults = { one = ["3@0.3"] }
reference = "sine:5:1:6"
duration_s = 0.5
"""


def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def comparable(res):
    """A case's metrics without what depends on the machine (wall times, run ids, paths)."""
    m = dict(res["metrics"])
    m.pop("timing")
    m["run"] = {k: v for k, v in m["run"].items() if k not in ("run_id", "name", "started_at")}
    return res["id"], res["status"], json.dumps(m, sort_keys=True)


@pytest.mark.parametrize("bad, match", [
    ('[campaign]\nname="x"\n[[steps]]\nname="a"\nkind="run"\ntemperatures=[23]\ncontrollers=["pid"]\nspeed=3\n',
     r"steps\[0\] \('a'\): unknown key 'speed' for kind 'run'"),
    ('[campaign]\nname="x"\n[[steps]]\nname="a"\nkind="run"\ntemperatures=[23]\ncontrollers=["lqr"]\n',
     r"controllers: expected values in"),
    ('[campaign]\nname="x"\n[[steps]]\nname="a"\nkind="run"\ntemperatures=["hot"]\ncontrollers=["pid"]\n',
     r"temperatures: expected finite numbers, got 'hot'"),
    ('[campaign]\nname="x"\n[[steps]]\nname="a"\nkind="dance"\n', r"kind: expected one of"),
    ('[campaign]\nname="x"\n[[steps]]\nname="a"\nkind="identify"\nfrom="nothing"\n',
     r"from: expected the name of an earlier characterize step"),
    ('[campaign]\nname="x"\n[[steps]]\nname="a"\nkind="run"\ntemperatures=[23]\ncontrollers=["pid"]\n'
     'faults={ f = ["9@1"] }\n', r"faults.f: .*layer: expected 1-8"),
    ('[campaign]\nname="x"\n[[steps]]\nname="a"\nkind="run"\ntemperatures=[23]\ncontrollers=["pid"]\n'
     'reference="sine:0:1:2"\n', r"case a/pid-fdesmo-23C-none-s0: .*freq_hz: expected > 0"),
    ('[campaign]\nname="x"\ncolour="red"\n[[steps]]\nname="a"\nkind="soak"\ntemperatures=[23]\n',
     r"\[campaign\]: unknown key 'colour'"),
    ('[campaign\nname=', r"not valid TOML"),
    ('[campaign]\nname="x"\n[[steps]]\nname="c"\nkind="characterize"\ntemperatures=[22]\ndrives=["sine:1:0:100"]\n'
     '[[steps]]\nname="m"\nkind="identify"\nfrom="c"\nthresholds="best"\n',
     r"steps\[1\] \('m'\): thresholds: expected one of eq3, table, refined, got 'best'"),
])
def test_bad_campaign_files_name_the_file_step_and_key(tmp_path, bad, match):
    p = write(tmp_path, bad)
    with pytest.raises(ConfigError, match=match) as e:
        load(p)
    assert str(p) in str(e.value)


def test_shipped_campaigns_are_valid():
    root = os.path.join(os.path.dirname(__file__), "..", "campaigns")
    counts = {f: len(load(os.path.join(root, f)).cases) for f in sorted(os.listdir(root)) if f.endswith(".toml")}
    assert counts["paper.toml"] == 4 + 24 + 4 + 4 + 4     # soaks, tracking, SMO, paper Δu weight, scheduled
    assert counts["characterize.toml"] == 2 + 8 + 1 + 1
    assert counts["montecarlo.toml"] == 3000            # 1000 breakdowns x 3 observers
    assert counts["psi.toml"] == 7 * 2 + 1
    assert set(counts) >= {"paper.toml", "characterize.toml", "identify.toml", "montecarlo.toml", "psi.toml"}
    mc = load(os.path.join(root, "montecarlo.toml")).cases
    # each case ends 0.4 s after its breakdown, within the paper reference's 3.21 s
    for c in mc[:30]:
        t = float(c.params["faults"][0].split("@")[1])
        assert c.params["duration_s"] == pytest.approx(min(3.21, t + 0.4))


def test_montecarlo_cases_are_drawn_from_the_campaign_seed(tmp_path):
    text = ('[campaign]\nname="mc"\nseed=5\n[[steps]]\nname="mc"\nkind="montecarlo"\ncases=6\n'
            'observers=["fdesmo"]\n')
    a = [c.params for c in load(write(tmp_path, text, "a.toml")).cases]
    b = [c.params for c in load(write(tmp_path, text, "b.toml")).cases]
    c = [c.params for c in load(write(tmp_path, text.replace("seed=5", "seed=6"), "c.toml")).cases]
    assert a == b and a != c
    assert all(19 <= p["temperature_c"] <= 60 and 2 <= int(p["faults"][0].split("@")[0]) <= 7 for p in a)


def test_campaign_runs_records_and_resumes_without_rerunning(tmp_path):
    camp = write(tmp_path, SMALL)
    out = tmp_path / "out"
    run_campaign(camp, out, progress=False)
    lines = (out / "results.jsonl").read_text().splitlines()
    assert len(lines) == 2
    first = [json.loads(x) for x in lines]
    assert all(r["status"] == "completed" for r in first)
    assert (out / "report.md").exists() and (out / "tables.json").exists()
    assert all((out / "cases" / r["id"] / "metrics.json").exists() for r in first)
    run_campaign(camp, out, progress=False)   # resume: nothing left to do
    assert (out / "results.jsonl").read_text().splitlines() == lines


def _recording_names(path):
    from rerun.chunk import RrdReader
    reader = RrdReader(str(path))
    names = []
    for store in reader.recordings():
        for chunk in reader.stream(store=store).to_chunks():
            rb = chunk.to_record_batch() if "propert" in str(chunk.entity_path) else None
            if rb is not None and "RecordingInfo:name" in rb.schema.names:
                names += [n[0] for n in rb.column("RecordingInfo:name").to_pylist()]
    return names


def test_hil_view_of_a_campaign_serves_its_cases_as_one_catalog_dataset(tmp_path, capsys):
    # issue 25: the merged cases.rrd did not open in rerun 0.41's viewer ("Data source
    # finished without loading a recording"). A campaign is now a dataset of rerun's
    # catalog server, one segment per case recording, each named by its case id (seen in
    # the web viewer: the dataset's table lists every case). The folder it serves holds the
    # case recordings themselves (hard links: rerun's server follows no symlink).
    from hil.cli import main as cli_main
    out = tmp_path / "out"
    run_campaign(write(tmp_path, SMALL), out, progress=False)
    assert cli_main(["view", "--print-only", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith(f"rerun server --host 127.0.0.1 -p 51234 -d out={out / 'view'}")
    assert lines[1] == "rerun rerun+http://127.0.0.1:51234"
    served = sorted((out / "view").iterdir())
    cases = sorted((out / "cases" / "runs").glob("*/run.rrd"))
    assert len(served) == len(cases) == 2 and not any(f.is_symlink() for f in served)
    assert {f.stat().st_ino for f in served} == {c.stat().st_ino for c in cases}     # the same files, no copies
    names = sorted(n for f in served for n in _recording_names(f))
    assert [n.split(":")[0] for n in names] == ["runs/pid-fdesmo-23C-one-s0", "runs/pid-fdesmo-40C-one-s0"]
    assert "pid+fdesmo 40°C seed 0" in names[1]
    import rerun as rr
    server = rr.server.Server(host="127.0.0.1", datasets={"out": str(out / "view")})    # what hil view starts
    try:
        assert server.is_running() and server.url().startswith("rerun+http://127.0.0.1:")
    finally:
        server.shutdown()


def test_identify_then_control_in_one_campaign_file(tmp_path):
    # sweeps -> refined model -> an MPC run built on that model, as campaigns/identify.toml does
    text = """
[campaign]
name = "idc"
[[steps]]
name = "sweeps"
kind = "characterize"
temperatures = [22]
drives = ["sine:1:0:100", "chirp:1:100:0:100"]
duration_s = 1.0
[[steps]]
name = "model"
kind = "identify"
from = "sweeps"
thresholds = "refined"
[[steps]]
name = "on-model"
kind = "run"
model = "model"
temperatures = [23]
controllers = ["mpc"]
faults = { none = [] }
reference = "sine:20:1:6"
duration_s = 0.4
"""
    out = tmp_path / "out"
    run_campaign(write(tmp_path, text), out, progress=False)
    res = {r["id"]: r for r in map(json.loads, (out / "results.jsonl").read_text().splitlines())}
    assert [r["status"] for r in res.values()] == ["completed"] * 4, [r.get("error") for r in res.values()]
    ident = res["model/model"]["metrics"]
    assert ident["thresholds"] == "refined" and ident["threshold_refinement"]["rmse_after_um"] < 0.0045
    run_m = res["on-model/mpc-fdesmo-23C-none-s0"]["metrics"]
    assert run_m["run"]["model"].endswith("thresholds refined") and run_m["tracking"]["rmse_um"] < 0.05
    report = (out / "report.md").read_text()
    # longer sweeps: the sweeps run again, and so do the model built on them and the run on that model
    write(tmp_path, text.replace("duration_s = 1.0", "duration_s = 1.2"))
    run_campaign(tmp_path / "c.toml", out, progress=False)
    again = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert len(again) == 8 and [r["id"] for r in again[4:]] == [r["id"] for r in again[:4]]
    assert Results(out / "results.jsonl").done["model/model"]["metrics"]["fits"][0]["samples"] == 3000   # every command answered, the last one too
    assert "## Identified model" in report and "PI thresholds (refined): 0.00, " in report
    assert "](cases/model/model/model.png)" in report
    assert (out / "cases/model/model/model.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_resume_after_an_edit_reruns_changed_cases_and_refuses_another_campaign(tmp_path, capsys):
    camp = write(tmp_path, SMALL)
    out = tmp_path / "out"
    run_campaign(camp, out, progress=False)
    before = {r["id"]: r for r in map(json.loads, (out / "results.jsonl").read_text().splitlines())}
    # the engineer lengthens the runs and resumes with the same command: stale results must not stand
    write(tmp_path, SMALL.replace("duration_s = 0.5", "duration_s = 0.6"))
    run_campaign(camp, out, progress=True)
    assert "2 finished case(s) changed in the file since they ran" in capsys.readouterr().err
    lines = (out / "results.jsonl").read_text().splitlines()
    assert len(lines) == 4
    after = Results(out / "results.jsonl").done
    assert set(after) == set(before)
    assert all(after[i]["metrics"]["timing"]["steps"] == 1500 for i in after)      # 0.6 s, not 0.5 s
    run_campaign(camp, out, progress=False)                                        # now nothing is stale
    assert len((out / "results.jsonl").read_text().splitlines()) == 4
    # another campaign into the same folder would mix two campaigns' results
    other = write(tmp_path, SMALL.replace('name = "small"', 'name = "other"'), "other.toml")
    with pytest.raises(ConfigError, match=r"holds the results of campaign 'small', not 'other'"):
        run_campaign(other, out, progress=False)


def test_torn_last_line_is_dropped_and_its_case_reruns(tmp_path):
    camp = write(tmp_path, SMALL)
    out = tmp_path / "out"
    run_campaign(camp, out, progress=False)
    path = out / "results.jsonl"
    lines = path.read_text().splitlines()
    path.write_text(lines[0] + "\n" + lines[1][: len(lines[1]) // 2])   # power loss mid-write
    r = Results(path)
    assert len(r.done) == 1
    run_campaign(camp, out, progress=False)
    again = [json.loads(x) for x in path.read_text().splitlines()]
    assert len(again) == 2 and {x["id"] for x in again} == {json.loads(lines[1])["id"], json.loads(lines[0])["id"]}


def test_a_failing_case_is_recorded_and_the_campaign_goes_on(tmp_path, monkeypatch):
    text = SMALL.replace('temperatures = [23, 40]', 'temperatures = [23]') + """
[[steps]]
name = "broken"
kind = "run"
temperatures = [23]
controllers = ["mpc"]
model = "MODEL"
duration_s = 0.3
reference = "sine:5:1:6"
"""
    bad_model = tmp_path / "bad.toml"
    bad_model.write_text("k_m = 1e7\n")
    camp = write(tmp_path, text.replace("MODEL", str(bad_model)))
    out = tmp_path / "out"
    # a model broken before the campaign starts: refused whole, with the case named, nothing run
    bad_model.write_text("k_m = -5\n")
    with pytest.raises(ConfigError, match=r"case broken/mpc-fdesmo-23C-none-s0: model: .*k_m: expected a finite"):
        run_campaign(camp, out, progress=False)
    assert not (out / "results.jsonl").exists()
    # broken after the check (the model the case carries, as a worker gets it): that case
    # fails, the rest runs
    bad_model.write_text("k_m = 1e7\n")
    from hil.campaign import cases as C
    orig = C.run_case

    def breaking(case, out_dir, model=None):
        if case["step"] == "broken":
            assert case["files"]["model"] == ["bad.toml", "k_m = 1e7\n"]     # shipped as the client read it
            case = dict(case, files={**case["files"], "model": ["bad.toml", "k_m = -5\n"]})
        return orig(case, out_dir, model)
    monkeypatch.setattr(C, "run_case", breaking)
    summary = run_campaign(camp, out, progress=False)
    assert summary["failed_cases"] == ["broken/mpc-fdesmo-23C-none-s0"] and summary["cases"] == 2
    res = {json.loads(x)["id"]: json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()}
    assert res["runs/pid-fdesmo-23C-one-s0"]["status"] == "completed"
    broken = res["broken/mpc-fdesmo-23C-none-s0"]
    assert broken["status"] == "failed" and "k_m: expected a finite number > 0" in broken["error"]
    assert "broken/mpc-fdesmo-23C-none-s0" in (out / "report.md").read_text()


def test_results_do_not_depend_on_the_executor(tmp_path, monkeypatch):
    from hil.campaign import executors as C
    camp = write(tmp_path, SMALL)
    run_campaign(camp, tmp_path / "serial", progress=False)
    run_campaign(camp, tmp_path / "jobs2", jobs=2, progress=False)
    # more cases than a worker runs (rerun's per-recording memory): --jobs 1 goes to a worker
    # process too, replaced after every WORKER_CASES cases
    monkeypatch.setattr(C, "WORKER_CASES", 1)
    assert C.make_executor(1, None, n_cases=1)[0] is None
    pools = []
    orig = C.LocalPool.close

    def counting_close(self):
        if self.pool is not None:
            pools.append(self.pool._processes and set(self.pool._processes))
        orig(self)
    monkeypatch.setattr(C.LocalPool, "close", counting_close)
    run_campaign(camp, tmp_path / "recycled", jobs=1, progress=False)
    n = len(load(camp).cases)
    assert len(pools) == n and n >= 2                      # a fresh worker for every case
    assert len(set().union(*pools)) == n                   # each its own process
    load_ = lambda d: sorted(comparable(json.loads(x)) for x in (tmp_path / d / "results.jsonl").read_text()  # noqa
                             .splitlines())
    assert load_("serial") == load_("jobs2") == load_("recycled")


def test_dask_executor_on_a_local_cluster_gives_the_same_results(tmp_path):
    distributed = pytest.importorskip("distributed", reason="pip install -e '.[dask]' for the Dask executor")
    camp = write(tmp_path, SMALL)
    run_campaign(camp, tmp_path / "serial", progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        addr = cluster.scheduler_address.replace("tcp://", "dask://")
        run_campaign(camp, tmp_path / "dask", executor=addr, progress=False)
    load_ = lambda d: sorted(comparable(json.loads(x)) for x in (tmp_path / d / "results.jsonl").read_text()  # noqa
                             .splitlines())
    assert load_("serial") == load_("dask")


def test_dask_cases_run_in_hosts_replaced_after_their_cases_and_lose_or_repeat_none(tmp_path, monkeypatch):
    # issue 26: a Dask worker grew 418 -> 514 MB over 20 cases (rerun's native memory per
    # closed recording, see WORKER_CASES), and a case in the worker's own thread shared
    # the GIL with its event loop. A case now runs in a case host, a child process of
    # the worker replaced after WORKER_CASES cases (the client's, sent with each case),
    # as a local worker is replaced. Here after 3: every host replaced during the
    # campaign, no worker restarted, each case in the results once, with the metrics of
    # a serial campaign.
    distributed = pytest.importorskip("distributed", reason="pip install -e '.[dask]' for the Dask executor")
    from hil.campaign import executors
    camp = write(tmp_path, SMALL.replace("temperatures = [23, 40]", "temperatures = [19, 23, 31, 40]")
                 .replace('controllers = ["pid"]', 'controllers = ["pid", "mpc"]'))
    run_campaign(camp, tmp_path / "serial", progress=False)
    monkeypatch.setattr(executors, "WORKER_CASES", 3)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=50) as cluster:
        with distributed.Client(cluster) as client:
            worker_pids = set(client.run(os.getpid).values())
            run_campaign(camp, tmp_path / "dask", executor=cluster.scheduler_address, progress=False)
            assert set(client.run(os.getpid).values()) == worker_pids      # no worker restarted
    rows = [json.loads(x) for x in (tmp_path / "dask" / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 8 and len({r["id"] for r in rows}) == 8
    pids = [r["worker"]["pid"] for r in rows]
    assert len(set(pids)) >= 3, pids                            # a host replaced at least once
    assert max(pids.count(p) for p in set(pids)) <= 3, pids    # none ran more than 3 cases
    assert len(worker_pids) == 2 and not set(pids) & worker_pids      # in hosts, not in the workers
    load_ = lambda d: sorted(comparable(json.loads(x)) for x in (tmp_path / d / "results.jsonl").read_text()  # noqa
                             .splitlines())
    assert load_("serial") == load_("dask")


def _result(i: int) -> dict:
    """A finished case's result shaped like a run's (nested sections of named figures),
    built fresh each time, as each arrives from a worker or a line of results.jsonl."""
    # the mix of a run's metrics.json: small counts, units and states, a float in four, nulls
    def value(s, f):
        return ((i + f) % 7, "µm" if f % 2 else "completed", (i * 7 + s * 13 + f) / 17, None, f % 3 == 0)[f % 5]
    metrics = {f"section_{s}": {f"figure_{f}_of_the_run": value(s, f) for f in range(8)} for s in range(20)}
    metrics["verdict"] = {"passed": i % 3 != 0, "checks": [{"name": "missed breakdowns", "status": "completed"}]}
    return json.loads(json.dumps({"id": f"mc/{i:03d}", "step": "mc", "kind": "montecarlo", "status": "completed",
                                  "error": None, "metrics": metrics, "params": {"layer": i % 8}}))


def test_results_kept_in_memory_share_their_keys_and_lose_nothing(tmp_path):
    # issue 26's soak: the client held 21 kB a finished case (3000 cases, 95 -> 152 MB), each
    # result with its own copies of the same keys; interned, about half (a 100,000-case sweep)
    import tracemalloc
    path = tmp_path / "results.jsonl"
    store = Results(path)
    for i in range(3):
        store.append(_result(i))
    a, b = store.done["mc/000"], store.done["mc/001"]
    assert a == _result(0) and b == _result(1)
    ka = next(k for k in a["metrics"]["section_3"])
    kb = next(k for k in b["metrics"]["section_3"])
    assert ka == kb and ka is kb                       # one key object for every result
    assert a["status"] is b["status"]
    again = Results(path)                               # resumed: read back the same
    assert again.done == {r["id"]: r for r in (_result(0), _result(1), _result(2))}
    fresh = [_result(i) for i in range(200)]
    tracemalloc.start()
    plain = [json.loads(json.dumps(r)) for r in fresh]
    plain_bytes = tracemalloc.get_traced_memory()[0]
    del plain
    tracemalloc.stop()
    tracemalloc.start()
    kept = [compact(json.loads(json.dumps(r))) for r in fresh]
    kept_bytes = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    assert kept == fresh
    assert kept_bytes < 0.7 * plain_bytes, (kept_bytes, plain_bytes)


def test_killed_campaign_resumes_with_the_same_command_and_loses_nothing(tmp_path):
    camp = write(tmp_path, SMALL.replace("temperatures = [23, 40]", "temperatures = [19, 23, 40, 60]"))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "hil", "campaign", "run", str(camp), "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ, "CI": "1"})
    res = out / "results.jsonl"
    while proc.poll() is None and not (res.exists() and res.read_text().count("\n") >= 1):
        try:
            proc.wait(timeout=0.05)
        except subprocess.TimeoutExpired:
            pass
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    proc.stderr.close()
    done_before = {json.loads(x)["id"] for x in res.read_text().splitlines() if x.strip()}
    assert len(done_before) in (1, 2, 3)
    r = subprocess.run(cmd, capture_output=True, env={**os.environ, "CI": "1"}, timeout=300)
    # every case ran to its end; at 60 °C the FDeSMO misses the breakdown (trap 8), which
    # the verdict says (exit 3), as an uninterrupted campaign would
    assert r.returncode == 3, r.stderr.decode()
    assert "1 of 4 case(s) failed their verdict (e.g. runs/pid-fdesmo-60C-one-s0)" in r.stderr.decode()
    rows = [json.loads(x) for x in res.read_text().splitlines()]
    assert len(rows) == 4 and len({x["id"] for x in rows}) == 4      # every case once, none lost
    assert done_before <= {x["id"] for x in rows}


def test_report_builds_the_paper_tables_and_plots(tmp_path, monkeypatch):
    from hil.campaign import report
    preloads = []
    orig = report.preload_plotting
    monkeypatch.setattr(report, "preload_plotting", lambda: preloads.append(1) or orig())
    text = """
[campaign]
name = "mini-paper"
[[steps]]
name = "tracking"
kind = "run"
temperatures = [23]
controllers = ["pid", "mpc"]
observers = ["fdesmo", "smo"]
faults = { none = [], paper = ["3@max>1.4", "5@min>3.1"] }
"""
    out = tmp_path / "out"
    tab = run_campaign(write(tmp_path, text), out, jobs=2, progress=False)
    t3 = {(r["controller"]): r for r in tab["table3_tracking"]}
    assert set(t3) == {"pid", "mpc"}
    assert t3["mpc"]["rmse_100hz_um"] < t3["pid"]["rmse_100hz_um"]         # MPC's preview pays at 100 Hz
    t2 = {r["observer"]: r for r in tab["table2_fault_estimation"]}
    assert set(t2) == {"smo", "fdesmo"} and t2["fdesmo"]["missed"] == 0
    assert t2["fdesmo"]["delay_fault1_ms"] is not None
    assert {r["controller"] for r in tab["table4_convergence"]} == {"pid", "mpc"}
    text_md = (out / "report.md").read_text()
    assert "Table III" in text_md and "Table II" in text_md and "Table IV" in text_md
    assert (out / "tracking_rmse.png").stat().st_size > 10_000
    assert (out / "fault_estimate.png").stat().st_size > 10_000
    assert json.loads((out / "tables.json").read_text()) == json.loads(json.dumps(tab))
    assert preloads == [1]      # matplotlib loaded once, when a worker had no case left


def test_report_reads_recordings_on_the_workers_and_falls_back_to_reading_here(tmp_path):
    from concurrent.futures import Future, ThreadPoolExecutor

    from hil.campaign import report
    text = """
[campaign]
name = "fault-plot"
[[steps]]
name = "tracking"
kind = "run"
temperatures = [23]
controllers = ["mpc"]
observers = ["fdesmo", "smo"]
faults = { paper = ["3@max>1.4", "5@min>3.1"] }
"""
    path = write(tmp_path, text)
    out = tmp_path / "out"
    run_campaign(path, out, jobs=1, progress=False)
    camp, done = load(path), Results(out / "results.jsonl").done
    png = out / "fault_estimate.png"

    def plot(submit):
        png.unlink()
        report.write_report(out, camp, done, submit=submit)
        return png.read_bytes()
    here = plot(None)
    calls = []
    with ThreadPoolExecutor(2) as ex:
        def on_workers(fn, *args):
            calls.append((fn, args))
            return ex.submit(fn, *args)
        assert plot(on_workers) == here                       # the same plot from the workers' reads
    assert [fn for fn, _ in calls] == [report.fault_windows] * 2     # one read per plotted case
    assert all(a[0].endswith("run.rrd") and len(a[1]) == 2 for _, a in calls)

    def broken_pool(fn, *args):
        raise RuntimeError("pool is gone")

    def failing_future(fn, *args):
        f = Future()
        f.set_exception(OSError("worker died"))
        return f
    assert plot(broken_pool) == here and plot(failing_future) == here   # read here instead
    (ms, fh), _ = report.fault_windows(*calls[0][1])
    assert ms[0] == pytest.approx(-20.0, abs=0.4) and ms[-1] == pytest.approx(1e3 * report.FAULT_WINDOW_S, abs=0.4)
    assert len(ms) == len(fh) and np.isfinite(fh).all()
    assert report.fault_windows(str(tmp_path / "missing.rrd"), [1.0]) is None


def test_a_worker_leaves_without_the_interpreters_teardown_after_its_exit_handlers(tmp_path):
    # campaign workers skip the teardown (0.59 s of the pool's shutdown): exit handlers
    # registered after the worker's set-up (rerun's flush is one) still run, module
    # teardown does not, and the exit code is 0
    ran, torn = tmp_path / "handler_ran", tmp_path / "teardown_ran"
    code = f"""
import atexit, os
from hil.campaign.executors import _worker_init
_worker_init(os.getppid())
atexit.register(lambda: open({str(ran)!r}, "w").write("ran"))
fd = os.open({str(torn)!r}, os.O_WRONLY | os.O_CREAT)
class Torn:
    def __del__(self, write=os.write, fd=fd):
        write(fd, b"teardown")
keep = Torn()
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert ran.read_text() == "ran"
    assert torn.read_text() == ""
    # the same without the worker's set-up: the teardown runs (the test can tell)
    r = subprocess.run([sys.executable, "-c", code.replace("_worker_init(os.getppid())", "")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and torn.read_text() == "teardown"


def test_independent_steps_run_as_one_batch_and_dependent_ones_after_what_they_need():
    from hil.campaign.scheduler import _waves
    camp = load(Path(__file__).resolve().parents[1] / "campaigns" / "identify.toml")
    assert [[name for name, _k, _c in w] for w in _waves(camp.steps)] == [["sweeps"], ["model"],
                                                                         ["identified", "nominal"]]
    camp = load(Path(__file__).resolve().parents[1] / "campaigns" / "paper.toml")
    waves = _waves(camp.steps)
    assert len(waves) == 1 and [n for n, _k, _c in waves[0]] == [n for n, _k, _c in camp.steps]


def test_every_shipped_campaign_checks_and_the_p0_sweep_reaches_the_observer(monkeypatch):
    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(root)                       # their model paths are the checkout's
    files = sorted((root / "campaigns").glob("*.toml"))
    assert len(files) >= 5
    for f in files:
        assert load(f).cases, f
    camp = load(root / "campaigns" / "p0-sweep.toml")
    p0s = {c.step: c.params["p0"] for c in camp.cases}
    assert p0s == {"p0-5e4": 5e4, "p0-8.5e4": 8.5e4, "p0-1e5": 1e5, "p0-1.7e5": 1.7e5, "p0-2.8e5": 2.8e5,
                   "p0-4e5": 4e5}
    from hil.campaign.cases import run_config
    assert run_config(camp.cases[0].params, Path("/tmp/x")).p0 == 5e4
    camp = load(root / "campaigns" / "bumpless.toml")
    assert {c.step: run_config(c.params, Path("/tmp/x")).bumpless for c in camp.cases} == {"bumpless": True,
                                                                                         "no-reset": False}


def test_a_campaigns_files_are_found_from_any_folder_and_carried_absolute(tmp_path, monkeypatch):
    # issue 26: paper.toml's model path was the working folder's, so Dask workers in
    # another folder failed 4 of its 40 cases after the client's check had passed
    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(tmp_path)                    # neither the checkout nor the campaign's folder
    camp = load(root / "campaigns" / "paper.toml")
    models = {c.params["model"] for c in camp.cases if "model" in c.params}
    assert models == {str((root / "models" / "node-psi.toml").resolve())}
    (tmp_path / "ref.csv").write_text("0,1\n1,2\n")
    f = tmp_path / "sub" / "c.toml"
    f.parent.mkdir()
    f.write_text('[campaign]\nname = "x"\n[[steps]]\nname = "a"\nkind = "run"\ntemperatures = [23]\n'
                 'controllers = ["pid"]\nreference = "csv:../ref.csv"\nfaults = { none = [] }\n')
    (case,) = load(f).cases
    assert case.params["reference"] == "csv:" + str((tmp_path / "ref.csv").resolve())
    f.write_text(f.read_text().replace("../ref.csv", "nowhere.csv"))
    with pytest.raises(ConfigError, match="reference: csv:nowhere.csv: no such file"):
        load(f)


def test_an_unknown_executor_is_refused_before_the_folder_is_touched(tmp_path):
    # issue 26: '--executor foo' was refused after campaign.toml and .campaign.lock were written
    camp = write(tmp_path, SMALL)
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match="--executor: expected a Dask cluster"):
        run_campaign(camp, out, executor="foo", progress=False)
    assert not out.exists()
    with pytest.raises(ConfigError, match="no scheduler file"):
        run_campaign(camp, out, executor=str(tmp_path / "nowhere.json"), progress=False)
    assert not out.exists()


def dask_cli() -> tuple[Path, dict]:
    """The dask CLI next to this Python and the environment its processes get (skips the
    test where there is none)."""
    pytest.importorskip("distributed", reason="pip install -e '.[dask]' for the Dask executor")
    dask = Path(sys.executable).with_name("dask")
    if not dask.exists():
        pytest.skip("no dask CLI next to this Python")
    return dask, {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False", "CI": "1"}


def free_tcp_address() -> tuple[int, str]:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return port, f"tcp://127.0.0.1:{port}"


def test_a_cluster_started_with_dasks_own_cli_runs_a_campaign_from_its_scheduler_file(tmp_path, capsys,
                                                                                      monkeypatch):
    # issue 26: Dask's tcp:// addresses and scheduler files (dask-jobqueue, SLURM) were
    # refused, and a scheduler without workers hung in silence. A real cluster from the
    # dask CLI: the scheduler first, the campaign waiting (and saying so), then a worker
    # started in another folder; the results equal a serial run's.
    import subprocess
    import time
    dask, env = dask_cli()
    camp = write(tmp_path, SMALL)
    run_campaign(camp, tmp_path / "serial", progress=False)
    sched_file = tmp_path / "scheduler.json"
    sched = subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                              "--scheduler-file", str(sched_file)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, env=env)
    workers = []
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    import distributed
    real_wait = distributed.Client.wait_for_workers

    def wait_then_start_a_worker(client, *a, **kw):
        # called once the campaign has found no worker and said so: the worker starts now
        if not workers:
            workers.append(subprocess.Popen([str(dask), "worker", "--scheduler-file", str(sched_file), "--nworkers",
                                             "1", "--nthreads", "1", "--no-dashboard"], cwd=elsewhere,
                                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
        return real_wait(client, *a, **kw)
    monkeypatch.setattr(distributed.Client, "wait_for_workers", wait_then_start_a_worker)
    try:
        for _ in range(300):
            if sched_file.exists() and sched_file.stat().st_size:
                break
            time.sleep(0.1)            # the scheduler (another process) writes its file once it listens
        run_campaign(camp, tmp_path / "dask", executor=f"scheduler-file:{sched_file}", progress=True)
    finally:
        for p in workers + [sched]:
            p.terminate()
        for p in workers + [sched]:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    err = capsys.readouterr().err
    assert "has no worker yet" in err and "dask worker" in err, err
    load_ = lambda d: sorted(comparable(json.loads(x)) for x in (tmp_path / d / "results.jsonl").read_text()  # noqa
                             .splitlines())
    assert load_("serial") == load_("dask")


def test_a_worker_that_cannot_see_the_campaign_folder_is_refused_before_any_case(tmp_path):
    # issue 26: the case folders went to each worker's own disk, unsaid. A worker in a
    # mount namespace of its own, where a tmpfs hides the folder the campaign writes to
    # (as on a machine without the shared storage): refused in one line, no case run.
    import shutil
    import subprocess
    import time
    from hil.errors import HilError
    dask, env = dask_cli()
    if not shutil.which("unshare") or os.geteuid() != 0:
        pytest.skip("needs unshare and root (a mount namespace for the worker)")
    hidden = tmp_path / "shared"
    hidden.mkdir()
    sched_file = tmp_path / "scheduler.json"
    sched = subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                              "--scheduler-file", str(sched_file)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, env=env)
    worker = None
    try:
        for _ in range(300):
            if sched_file.exists() and sched_file.stat().st_size:
                break
            time.sleep(0.1)            # the scheduler writes its file once it listens
        address = json.loads(sched_file.read_text())["address"]
        worker = subprocess.Popen(["unshare", "-m", "--propagation", "private", "sh", "-c",
                                   f"mount -t tmpfs none {hidden} && exec {dask} worker {address} --nworkers 1 "
                                   f"--nthreads 1 --no-dashboard"], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, env=env)
        out = hidden / "camp"
        with pytest.raises(HilError) as e:
            run_campaign(write(tmp_path, SMALL), out, executor=address, progress=False)
    finally:
        for p in [worker, sched]:
            if p is not None:
                p.terminate()
        for p in [worker, sched]:
            if p is not None:
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    msg = str(e.value)
    assert msg.startswith(f"--out {out}: 1 of 1 Dask worker(s) cannot use it (e.g. tcp://"), msg
    assert f"cannot read {out / '.hil-probe'}" in msg and "storage every worker sees" in msg
    assert not (out / "cases").exists() and not (out / ".hil-probe").exists()


def test_a_scheduler_killed_mid_campaign_ends_it_in_one_line_and_the_same_command_resumes(tmp_path):
    # issue 26: a lost scheduler printed distributed's ERROR traceback and a Python one
    # ending in CancelledError. A real `dask scheduler` killed once a case has finished:
    # one line saying the same command resumes; a new scheduler at the same address and
    # the same command finish the campaign with every case once.
    import subprocess
    import time
    dask, env = dask_cli()
    port, address = free_tcp_address()

    def cluster():
        sched = subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                  "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        worker = subprocess.Popen([str(dask), "worker", address, "--nworkers", "1", "--nthreads", "1",
                                   "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        return [sched, worker]

    def end(procs):
        for p in procs:
            p.kill()
        for p in procs:
            p.wait(20)
    camp = write(tmp_path, SMALL.replace("temperatures = [23, 40]", "temperatures = [19, 23, 27, 31, 35, 40]"))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "hil", "campaign", "run", str(camp), "--out", str(out), "--executor", address,
           "--quiet"]
    procs = cluster()
    try:
        run = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        res = out / "results.jsonl"
        deadline = time.monotonic() + 180
        while run.poll() is None and time.monotonic() < deadline and not (res.exists() and res.read_text().strip()):
            time.sleep(0.1)          # the first case's result: the campaign is under way
        procs[0].kill()              # the scheduler goes
        _, err = run.communicate(timeout=120)
    finally:
        end(procs)
    assert run.returncode == 1, err
    lines = [ln for ln in err.splitlines() if ln.strip() and "has no worker yet" not in ln]  # the worker's start
    assert len(lines) == 1 and "went away" in lines[0] and "the same command resumes the campaign" in lines[0], err
    done = len(res.read_text().splitlines())
    assert 1 <= done < 6
    procs = cluster()
    try:
        again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    finally:
        end(procs)
    assert again.returncode in (0, 3), again.stderr
    rows = [json.loads(x) for x in res.read_text().splitlines()]
    assert len(rows) == 6 and len({r["id"] for r in rows}) == 6


def test_a_campaign_on_a_tls_cluster_with_daskss_own_security_config(tmp_path):
    # issue 26: tls:// as a secured cluster's users start it: the scheduler and workers
    # with certificates, the client with the certificates of Dask's configuration
    # (distributed.comm.tls.*); without them the client is refused in one line
    distributed = pytest.importorskip("distributed", reason="pip install -e '.[dask]' for the Dask executor")
    import shutil
    import subprocess

    import dask
    from distributed.security import Security

    from hil.errors import HilError
    if not shutil.which("openssl"):
        pytest.skip("no openssl to make a certificate")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "1", "-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost"],
                   check=True, capture_output=True)
    sec = Security(tls_ca_file=str(cert), tls_scheduler_cert=str(cert), tls_scheduler_key=str(key),
                   tls_worker_cert=str(cert), tls_worker_key=str(key), tls_client_cert=str(cert),
                   tls_client_key=str(key), require_encryption=True)
    camp = write(tmp_path, SMALL)
    run_campaign(camp, tmp_path / "serial", progress=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  protocol="tls://", security=sec, dashboard_address=None,
                                  silence_logs=50) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tls://")
        with pytest.raises(HilError, match=f"{address}"):
            run_campaign(camp, tmp_path / "refused", executor=address, progress=False)
        with dask.config.set({"distributed.comm.tls.ca-file": str(cert), "distributed.comm.tls.client.cert": str(cert),
                              "distributed.comm.tls.client.key": str(key)}):
            run_campaign(camp, tmp_path / "tls", executor=address, progress=False)
    load_ = lambda d: sorted(comparable(json.loads(x)) for x in (tmp_path / d / "results.jsonl").read_text()  # noqa
                             .splitlines())
    assert load_("serial") == load_("tls")


def test_a_scheduler_without_workers_is_refused_after_the_worker_timeout(tmp_path, capsys):
    distributed = pytest.importorskip("distributed", reason="pip install -e '.[dask]' for the Dask executor")
    from hil.cli import main as cli_main
    camp = write(tmp_path, SMALL)
    with distributed.LocalCluster(n_workers=0, processes=True, host="127.0.0.1", dashboard_address=None,
                                  silence_logs=50) as cluster:
        rc = cli_main(["campaign", "run", str(camp), "--out", str(tmp_path / "out"), "--executor",
                       cluster.scheduler_address, "--worker-timeout", "1.5"])
    err = capsys.readouterr().err
    assert rc == 1, err
    assert f"has no worker yet (0 s of at most 1.5); start one: dask worker {cluster.scheduler_address}" in err
    assert f"error: no Dask worker joined the scheduler at {cluster.scheduler_address} within 1.5 s" in err
    assert not (tmp_path / "out" / "cases").exists()
    assert cli_main(["campaign", "run", str(camp), "--out", str(tmp_path / "o2"), "--worker-timeout", "0"]) == 2
    assert "--worker-timeout: expected seconds > 0, got 0" in capsys.readouterr().err


def _hosts_under(root: int) -> list[int]:
    """The case hosts (python -m hil.campaign.host) among the descendants of ``root``."""
    parent, cmd = {}, {}
    for pid in os.listdir("/proc"):
        try:
            with open(f"/proc/{pid}/stat") as f:
                parent[int(pid)] = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd[int(pid)] = f.read()
        except (OSError, ValueError, IndexError):
            continue
    found = []
    for pid, c in cmd.items():
        p, seen = parent.get(pid), 0
        while p and p != root and seen < 64:
            p, seen = parent.get(p), seen + 1
        if p == root and b"hil.campaign.host" in c:
            found.append(pid)
    return found


def test_the_paper_campaign_on_a_two_worker_cli_cluster_with_a_worker_killed(tmp_path):
    # issue 26's "done": a real `dask scheduler` and two `dask worker` processes started in
    # another folder, campaigns/paper.toml from the checkout with a relative --out, one
    # worker killed mid-campaign: every case once, completed, its folder and recording
    # where the client said (the client's --out, made absolute)
    import signal as sig
    import time
    dask, env = dask_cli()
    port, address = free_tcp_address()
    elsewhere, client = tmp_path / "elsewhere", tmp_path / "client"
    elsewhere.mkdir()
    client.mkdir()
    procs = [subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True)]
    # the first worker as docs/clusters.md starts a campaign's workers (its case host
    # started with it, Dask's profiler off), the second with Dask's defaults (killed)
    procs += [subprocess.Popen([str(dask), "worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                                *extra], cwd=elsewhere, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               env={**env, **more}, start_new_session=True)
              for extra, more in ((["--preload", "hil.campaign.host"], {"DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED":
                                                                         "False"}), ([], {}))]
    paper = Path(__file__).resolve().parents[1] / "campaigns" / "paper.toml"
    try:
        deadline = time.monotonic() + 120
        while not _hosts_under(procs[1].pid) and time.monotonic() < deadline:
            time.sleep(0.2)           # the worker's start: nothing to wait on but /proc
        assert _hosts_under(procs[1].pid), "the preloaded worker started no case host before any case"
        assert not _hosts_under(procs[2].pid)     # the other starts one at its first case
        run = subprocess.Popen([sys.executable, "-m", "hil", "campaign", "run", str(paper), "--out", "rel",
                                "--executor", address, "--quiet"], cwd=client, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=env)
        res = client / "rel" / "results.jsonl"
        deadline = time.monotonic() + 300
        while run.poll() is None and time.monotonic() < deadline and not (
                res.exists() and len(res.read_text().splitlines()) >= 8):
            time.sleep(0.2)           # mid-campaign: 8 of its 40 cases done
        os.killpg(procs[2].pid, sig.SIGKILL)      # one worker, nanny and all, goes
        out, err = run.communicate(timeout=600)
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, sig.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(20)
    assert run.returncode == 3, err               # the four 60 °C verdicts of paper.toml, as without a kill
    rows = [json.loads(x) for x in res.read_text().splitlines()]
    assert len(rows) == 40 and len({r["id"] for r in rows}) == 40
    assert {r["status"] for r in rows} == {"completed"}
    for r in rows:
        assert Path(r["dir"]) == client / "rel" / "cases" / r["id"]
        if r["kind"] == "run":                    # (a soak's result is all it has)
            assert (Path(r["dir"]) / "metrics.json").is_file() and (Path(r["dir"]) / "run.rrd").is_file()
    assert not (elsewhere / "rel").exists()       # nothing in a worker's own folder
    assert "[run.rrd](cases/" in (client / "rel" / "report.md").read_text()


RECORDS = """
[campaign]
name = "records"
records = "faults"

[[steps]]
name = "quiet"
kind = "run"
temperatures = [23]
controllers = ["pid"]
faults = { one = ["3@0.3"] }
reference = "sine:5:1:6"
duration_s = 0.5

[[steps]]
name = "late"
kind = "run"
temperatures = [23]
controllers = ["pid"]
faults = { one = ["3@0.3"] }
reference = "sine:5:1:6"
duration_s = 0.5
limits = ["faults[*].detection_delay_s < 0.000001"]

[[steps]]
name = "everything"
kind = "run"
records = "all"
temperatures = [23]
controllers = ["pid"]
faults = { none = [] }
reference = "sine:5:1:6"
duration_s = 0.5
"""


def test_a_records_policy_keeps_the_recordings_of_the_cases_worth_a_look(tmp_path):
    # issue 26: 3,000 Monte Carlo cases of 2.7 MB each; records = "faults" keeps a case's
    # recording and bus log only where a breakdown was missed or late (a failing check,
    # here a detection-delay limit no run can meet) or a false alarm was raised
    out = tmp_path / "out"
    run_campaign(write(tmp_path, RECORDS), out, progress=False)
    res = {r["id"]: r for r in Results(out / "results.jsonl").done.values()}
    quiet, late, every = (out / "cases" / res[i]["id"] for i in
                          ("quiet/pid-fdesmo-23C-one-s0", "late/pid-fdesmo-23C-one-s0",
                           "everything/pid-fdesmo-23C-none-s0"))
    assert res["quiet/pid-fdesmo-23C-one-s0"]["metrics"]["diagnosis"]["missed"] == 0
    assert not (quiet / "run.rrd").exists() and not (quiet / "bus.blf").exists()
    m = json.loads((quiet / "metrics.json").read_text())                  # metrics always kept
    assert m["status"] == "completed" and m["records"]["rrd"] is None and m["records"]["bus_log"] is None
    assert m["records"]["removed"] == {"files": ["run.rrd", "bus.blf"], "why": "campaign records = 'faults'"}
    assert not res["late/pid-fdesmo-23C-one-s0"]["metrics"]["verdict"]["passed"]
    assert (late / "run.rrd").is_file() and (late / "bus.blf").is_file()
    assert (every / "run.rrd").is_file() and (every / "bus.blf").is_file()
    report = (out / "report.md").read_text()
    assert "not kept (campaign records = 'faults')" in report
    assert "[run.rrd](cases/late/pid-fdesmo-23C-one-s0/run.rrd)" in report
    from hil.commands.view import campaign_cases
    assert sorted(p.parent.name for p in campaign_cases(out)) == ["pid-fdesmo-23C-none-s0", "pid-fdesmo-23C-one-s0"]


def test_records_policies_are_checked_with_the_key_named(tmp_path):
    bad = RECORDS.replace('records = "all"', 'records = "some"')
    with pytest.raises(ConfigError, match=r"steps\[2\] \('everything'\): records: expected one of 'all', 'failed', "
                                          r"'faults', 'none', got 'some'"):
        load(write(tmp_path, bad))
    ident = """
[campaign]
name = "i"
[[steps]]
name = "sweeps"
kind = "characterize"
temperatures = [22]
drives = ["sine:1:0:100"]
records = "none"
[[steps]]
name = "model"
kind = "identify"
from = "sweeps"
"""
    with pytest.raises(ConfigError, match="from: step 'sweeps' keeps records = 'none', but this step reads the bus logs"):
        load(write(tmp_path, ident, "i.toml"))
    mc = load(Path(__file__).resolve().parents[1] / "campaigns" / "montecarlo.toml")
    assert {c.records for c in mc.cases} == {"faults"}                     # the Monte Carlo default
    assert {c.records for c in load(write(tmp_path, SMALL, "s.toml")).cases} == {"all"}


def test_a_case_carries_its_model_and_csv_so_a_worker_needs_none_of_the_clients_files(tmp_path):
    # issue 26: paths were resolved on the workers ("--model: models/node-psi.toml: no such
    # model file" on workers outside the checkout). The client now ships the small files a
    # case reads; the worker writes them into the case's folder (inputs/) and runs on those.
    from hil.campaign import cases as C
    src = tmp_path / "client"
    src.mkdir()
    model = src / "node-psi.toml"
    model.write_text((Path(__file__).resolve().parents[1] / "models" / "node-psi.toml").read_text())
    ref = src / "ref.csv"
    ref.write_text("t_s,reference_um\n0,1.0\n0.2,3.0\n0.3,3.0\n")
    params = {"controller": "mpc", "observer": "fdesmo", "temperature_c": 23.0, "reference": f"csv:{ref}",
              "model": str(model), "faults": [], "seed": 0}
    case = {"id": "s/0", "step": "s", "kind": "run", "params": params, "records": "all",
            "files": C.ship_inputs(params, None)}
    assert set(case["files"]) == {"model", "reference"}
    bare = dict(case, files={})
    model.rename(src / "gone.toml")                  # the worker's machine has none of the client's files
    ref.rename(src / "gone.csv")
    res = C.run_case(case, str(tmp_path / "cases" / "s-0"))
    assert res["status"] == "completed", res["error"]
    m = res["metrics"]
    assert m["run"]["model"].startswith("psi(T) identified")                # the shipped model ran, not the default
    assert sorted(p.name for p in (tmp_path / "cases" / "s-0" / "inputs").iterdir()) == \
        ["model-node-psi.toml", "reference-ref.csv"]
    assert m["timing"]["steps"] == 750                                     # the csv's 0.3 s
    assert res["params"] == params                                         # the result keeps the client's names
    without = C.run_case(bare, str(tmp_path / "cases" / "s-1"))            # what a worker got before
    assert without["status"] == "failed" and "no such model file" in without["error"]
