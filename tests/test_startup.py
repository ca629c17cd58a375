"""What a command loads: help and validation must not pay for numba's kernels or rerun
(issue 17: they were most of a short command's time)."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numba", "rerun", "osqp", "matplotlib", "scipy")


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["campaign", "check", "campaigns/paper.toml"],
                                  ["--version"]])
def test_help_and_checks_do_not_load_the_heavy_packages(argv):
    code = ("import sys\nfrom hil.cli import main\ntry:\n    main(%r)\nexcept SystemExit:\n    pass\n"
            "print('LOADED', sorted({m.split('.')[0] for m in sys.modules} & set(%r)))" % (argv, HEAVY))
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "LOADED []", r.stdout[-300:]
