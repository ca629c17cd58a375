"""kill -9 of a campaign at random moments (issue 15): no process survives, and the
resumed campaign's results equal an uninterrupted run's. The full script with more kills
is benchmarks/kill_campaign.py."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import kill_campaign  # noqa: E402


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process tree from /proc")
def test_kill_9_of_a_campaign_leaves_no_process_and_resumes_to_the_same_results(tmp_path):
    r = kill_campaign.trial(tmp_path, kills=3, jobs=2, cases=12, seed=3, log=lambda s: None)
    assert r["survivors"] == 0
    assert r["cases"] == 12 and r["resumed_lines"] == 12 and r["duplicates"] == 0
    assert r["equal"], "resumed results differ from the uninterrupted run's"


CHILD = """
import os, sys, time
parent = int(sys.argv[1])
while os.getppid() == parent:      # still starting (importing) when its parent is killed
    time.sleep(0.01)
from firmware_model.rt import die_with_parent
die_with_parent()                  # too late for the kernel's request alone: the parent is gone
time.sleep(60)
print("outlived its parent")
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_child_whose_parent_died_while_it_started_ends_too(tmp_path):
    import os
    import subprocess
    import time
    pidfile = tmp_path / "child.pid"
    # the middle process starts the child with $HIL_PARENT_PID (as the bench does) and dies at once
    middle = ("import os, subprocess, sys; p = subprocess.Popen([sys.executable, '-c', sys.argv[1], str(os.getpid())], "
              "env={**os.environ, 'HIL_PARENT_PID': str(os.getpid())}); open(sys.argv[2], 'w').write(str(p.pid)); "
              "os._exit(0)")
    subprocess.run([sys.executable, "-c", middle, CHILD, str(pidfile)], check=True,
                   cwd=Path(__file__).resolve().parents[1])
    child = int(pidfile.read_text())
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and kill_campaign.alive(child):
        time.sleep(0.05)
    gone = not kill_campaign.alive(child)
    if not gone:
        os.kill(child, 9)
    assert gone, "the orphaned child kept running"
