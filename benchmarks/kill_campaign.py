"""kill -9 a campaign at random moments; check that no process survives it and that the
resumed campaign's results equal an uninterrupted run's.

    python benchmarks/kill_campaign.py [--kills 10] [--jobs 2] [--cases 24] [--seed 1]

Each kill takes a snapshot of the campaign's process tree (its workers, the resource
tracker) just before SIGKILL, then waits up to 10 s for every one of them to be gone. The
same command then resumes the campaign and is killed again, ``--kills`` times, and at last
runs to the end. Its results.jsonl must hold every case exactly once, with the metrics of
an uninterrupted run of the same file (wall times and run ids aside). Prints one line per
kill and a summary; exits 1 if any process survived or any result differs.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CAMPAIGN = """
[campaign]
name = "kill-test"
description = "short closed-loop cases for kill -9 and resume"

[[steps]]
name = "runs"
kind = "run"
temperatures = {temps}
controllers = ["pid", "mpc"]
observers = ["fdesmo"]
faults = {{ one = ["3@0.2"] }}
reference = "sine:5:1:6"
duration_s = 0.4
"""


def comparable(res: dict) -> tuple:
    """A case's result without what depends on the machine (wall times, run ids, paths)."""
    m = dict(res["metrics"] or {})
    m.pop("timing", None)
    m["run"] = {k: v for k, v in (m.get("run") or {}).items() if k not in ("run_id", "name", "started_at", "out")}
    return res["id"], res["status"], json.dumps(m, sort_keys=True)


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc)."""
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(d))
    out, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def command(camp: Path, out: Path, jobs: int) -> list[str]:
    return [sys.executable, "-m", "hil", "campaign", "run", str(camp), "--out", str(out), "--jobs", str(jobs),
            "--quiet"]


def _campaign(cmd: list, env: dict) -> None:
    """The campaign to its end; exit 3 (cases that failed their verdict: the 60 °C ones miss a
    breakdown, trap 8) is an outcome, not a failure of the process."""
    p = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL)
    if p.returncode not in (0, 3):
        raise subprocess.CalledProcessError(p.returncode, cmd)


def load(out: Path) -> list[tuple]:
    return sorted(comparable(json.loads(x)) for x in (out / "results.jsonl").read_text().splitlines())


def trial(work: Path, *, kills: int, jobs: int, cases: int, seed: int, log=print) -> dict:
    """Run the whole check in ``work``; returns the figures (and ``ok``)."""
    temps = [19 + (41 * i) // max(1, cases // 2 - 1) for i in range(max(1, cases // 2))]
    camp = work / "kill.toml"
    camp.write_text(CAMPAIGN.format(temps=json.dumps(temps)))
    env = {**os.environ, "CI": "1"}
    t0 = time.perf_counter()
    _campaign(command(camp, work / "whole", jobs), env)
    whole_s = time.perf_counter() - t0
    reference = load(work / "whole")
    rng = random.Random(seed)
    out = work / "killed"
    survivors, lines_seen = [], []
    for k in range(kills):
        proc = subprocess.Popen(command(camp, out, jobs), env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        delay = rng.uniform(0.5, max(0.6, 0.7 * whole_s))
        deadline = time.perf_counter() + delay
        tree: set[int] = set()
        while time.perf_counter() < deadline and proc.poll() is None:
            tree |= descendants(proc.pid)
            time.sleep(0.02)
        tree |= descendants(proc.pid)
        finished = proc.poll() is not None
        if not finished:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
        end = time.perf_counter() + 10.0
        while time.perf_counter() < end and any(alive(p) for p in tree):
            time.sleep(0.05)
        left = sorted(p for p in tree if alive(p))
        survivors += left
        res = out / "results.jsonl"
        n = res.read_text().count("\n") if res.exists() else 0
        lines_seen.append(n)
        log(f"kill {k + 1}/{kills} after {delay:.2f} s{' (it had finished)' if finished else ''}: "
            f"{len(tree)} child process(es), {len(left)} left alive{' ' + str(left) if left else ''}; "
            f"{n} result line(s) on disk")
        for p in left:
            try:
                os.kill(p, signal.SIGKILL)
            except OSError:
                pass
    _campaign(command(camp, out, jobs), env)
    resumed = load(out)
    ids = [r[0] for r in resumed]
    same = resumed == reference
    ok = not survivors and same and len(ids) == len(set(ids)) == len(reference)
    return {"ok": ok, "kills": kills, "survivors": len(survivors), "cases": len(reference),
            "resumed_lines": len(ids), "duplicates": len(ids) - len(set(ids)), "equal": same,
            "whole_s": whole_s, "lines_seen": lines_seen}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _util import figures, quick
    ap.add_argument("--kills", type=int, default=quick(10, 1))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--cases", type=int, default=quick(24, 4))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--work", help="folder to work in (default: a temporary one)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(a.work or tmp)
        work.mkdir(parents=True, exist_ok=True)
        r = trial(work, kills=a.kills, jobs=a.jobs, cases=a.cases, seed=a.seed)
    print(f"{r['kills']} kills of a {r['cases']}-case campaign with --jobs {a.jobs}: {r['survivors']} process(es) "
          f"survived; resumed: {r['resumed_lines']} results, {r['duplicates']} duplicated, "
          f"{'equal to' if r['equal'] else 'DIFFERENT from'} the uninterrupted run's")
    figures("kill_campaign", [{"figure": f"kill -9 of a {r['cases']}-case campaign, {r['kills']} times: processes left",
                                "value": r["survivors"], "unit": "", "target": "<= 0"},
                               {"figure": "duplicated results after resume", "value": r["duplicates"], "unit": "",
                                "target": "<= 0"},
                               {"figure": "resumed results equal to an uninterrupted run's", "value": int(r["equal"]),
                                "unit": "", "target": ">= 1"}])
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
