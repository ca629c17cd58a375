"""tests/conftest.py's rerun of a test that failed with the node's watchdog trip (its
comment says why): once, from fresh fixtures, listed at the end; nothing else is rerun."""
import shutil
import subprocess
import sys
from pathlib import Path

DEMO = '''
import pytest
calls = []

@pytest.fixture(scope="module")
def once():
    calls.append("fixture")

def test_trips_once(once):
    calls.append("test")
    if calls.count("test") == 1:
        raise AssertionError("hil run: error: node went to SAFE state at t = 0.1476 s (watchdog or fault)")
    assert calls == ["fixture", "test", "fixture", "test"]

def test_trips_twice():
    raise AssertionError("node went to SAFE state at t = 0.2 s (watchdog or fault)")

def test_another_failure_is_not_rerun():
    calls.append("other")
    assert calls.count("other") == 2
'''


def test_a_watchdog_trip_is_rerun_once_from_fresh_fixtures_and_listed(tmp_path):
    shutil.copy(Path(__file__).with_name("conftest.py"), tmp_path / "conftest.py")
    (tmp_path / "test_demo.py").write_text(DEMO)
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
                        str(tmp_path / "test_demo.py")], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    out = r.stdout
    assert r.returncode == 1, out
    assert "2 failed, 1 passed" in out, out
    assert "FAILED test_demo.py::test_trips_twice" in out and "FAILED test_demo.py::test_another_failure" in out, out
    summary = out.split("tests run twice after a trip of the node's watchdog")[1].split("short test summary")[0]
    assert "test_demo.py::test_trips_once: first run:" in summary and "0.1476 s" in summary, summary
    assert "test_trips_twice" in summary and "test_another_failure" not in summary, summary
