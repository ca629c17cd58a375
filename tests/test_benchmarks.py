"""Every benchmark still runs and reports its figures (a quick pass on tiny sizes).

No speed is asserted here: speed lives in the benchmarks' own figures. This catches the
rot that broke bench_node and bench_loop's floor once (an API change the benchmarks
were not run against)."""
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from run_all import BENCHMARKS  # noqa: E402


@pytest.fixture(scope="module")
def quick_pass(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    # two at a time: a quick pass measures nothing, and takes half as long so
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "run_all.py"), "--quick", "--jobs", "2", "--out",
                        str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=900)
    return out, r


def test_every_benchmark_runs_and_hands_over_its_figures(quick_pass):
    out, r = quick_pass
    results = json.loads((out / "results.json").read_text())["results"]
    failed = {x["benchmark"]: (out / f"{x['benchmark']}.txt").read_text()[-2000:] for x in results
              if x["status"] != "ok"}
    assert not failed, failed
    assert r.returncode == 0, r.stdout[-2000:]
    assert [x["benchmark"] for x in results] == list(BENCHMARKS)
    for x in results:
        assert x["figures"], x["benchmark"]
        for f in x["figures"]:
            assert f["figure"] and isinstance(f["value"], (int, float)) and math.isfinite(f["value"]), (x, f)
            if f.get("target"):
                assert f["target"].split()[0] in ("<=", ">=") and isinstance(f["met"], bool), f


def test_the_table_lists_every_figure_with_its_target(quick_pass):
    out, _ = quick_pass
    results = json.loads((out / "results.json").read_text())["results"]
    md = (out / "results.md").read_text()
    assert "quick pass" in md
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| benchmark")]
    assert len(rows) == sum(len(x["figures"]) for x in results)
    loop = next(x for x in results if x["benchmark"] == "loop")
    target = next(f for f in loop["figures"] if f.get("target") == ">= 20")
    assert any(target["figure"] in ln and ">= 20" in ln for ln in rows)


def test_an_unknown_benchmark_name_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "run_all.py"), "--only", "loop,warp",
                        "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "unknown benchmark(s) warp" in r.stderr and not list(tmp_path.iterdir())


def test_the_profile_of_each_target_runs_and_its_parts_add_up():
    # benchmarks/profile_targets.py (docs/performance.md's tables) on tiny sizes: every
    # section prints its table, and each table's parts sum to its total row
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "profile_targets.py"), "--quick"], cwd=ROOT,
                       capture_output=True, text=True, timeout=600, env={**__import__("os").environ, "CI": "1"})
    assert r.returncode == 0, r.stderr[-2000:]
    sections = r.stdout.split("\n## ")[1:]
    assert [s.splitlines()[0] for s in sections] == [
        "Start-up of `hil run`", "The lock-step period", "A campaign case around its loop", "A campaign's timeline",
        "The real-time period"]
    for s in sections[:3]:          # the tables with a share column: parts, then the total
        rows = [ln.split(" | ") for ln in s.splitlines() if ln.startswith("| ") and "---" not in ln][1:]
        parts, total = rows[:-1], rows[-1]
        value = lambda c: float(c.strip("* "))  # noqa: E731
        assert sum(value(p[1]) for p in parts) == pytest.approx(value(total[1]), rel=0.02, abs=0.002), s
        # each table's last part is what is left of its total: nothing is counted twice (a
        # part timed inside another and added again would leave it below zero)
        assert all(value(p[1]) >= -0.05 * value(total[1]) for p in parts), s
        assert value(total[1]) > 0


def test_the_real_time_live_ratio_interval_covers_the_true_ratio_and_says_when_counts_cannot_tell():
    from bench_realtime import rate_ratio_interval
    import numpy as np
    r, lo, hi = rate_ratio_interval(100, 15000, 100, 15000)
    assert r == 1.0 and 0.70 < lo < 0.80 and 1.25 < hi < 1.40, (lo, hi)
    assert rate_ratio_interval(6, 15000, 2, 15000)[1] < 1.0     # 3x on 6 vs 2 misses: could be no effect at all
    assert rate_ratio_interval(1200, 60000, 1000, 60000)[1] > 1.0   # 1.2x on thousands: an effect
    rng = np.random.default_rng(7)            # the interval holds the true ratio about 95 % of the time
    true, n = 1.5, 15000
    hits = 0
    for _ in range(400):
        x, y = rng.poisson(true * 20e-4 * n), rng.poisson(20e-4 * n)
        _, lo, hi = rate_ratio_interval(int(x), n, int(y), n)
        hits += lo <= true <= hi
    assert 0.92 <= hits / 400 <= 0.995, hits
