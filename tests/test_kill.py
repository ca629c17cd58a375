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
