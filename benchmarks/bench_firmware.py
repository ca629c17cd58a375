"""The C firmware's cost on this host, for docs/firmware.md: every entry call of
firmware_model/firmware/pz_node.c timed alone (tests/c/pz_replay.c, built -O2, on a stub
HAL that costs next to nothing) over the back-to-back streams of the tests (the fuzz
corpus, every bus-fault kind, replays, watchdog and safe-state sequences), on both clocks;
its memory (sizeof(pz_node), code size, stack per function); and the node step in Python
with either firmware (firmware + the simulator's HAL + physics), measured in one run.

    .venv/bin/python benchmarks/bench_firmware.py [--rounds 5]
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT / "tests"))
from _util import figures, quick, table  # noqa: E402
from firmware_streams import STREAMS, corpus_file, stream  # noqa: E402

FW = ROOT / "firmware_model" / "firmware"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=quick(5, 1))
    args = ap.parse_args()
    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None:
        print("no C compiler here: nothing to measure")
        return
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        exe = d / "pz_replay"
        subprocess.run([gcc, "-std=c99", "-O2", f"-I{FW}", str(FW / "pz_node.c"), str(ROOT / "tests/c/pz_replay.c"),
                        "-o", str(exe)], check=True)
        obj = d / "pz_node.o"
        subprocess.run([gcc, "-std=c99", "-O2", "-ffreestanding", "-fstack-usage", "-c", str(FW / "pz_node.c"),
                        "-o", str(obj)], check=True, cwd=d)
        text = int(subprocess.run(["size", str(obj)], capture_output=True, text=True).stdout.split("\n")[1].split()[0])
        stack = {}
        for line in (d / "pz_node.su").read_text().splitlines():
            where, n, _kind = line.split("\t")
            stack[where.rsplit(":", 3)[-1] if ":" in where else where] = int(n)
        per_event = {}   # clock -> rounds x events (ns), and the event kinds
        size = None
        for clock in ("lockstep", "realtime"):
            events = []
            for i, kind in enumerate(STREAMS):
                events += stream(kind, clock, seed=i)
            for seed in range(4):
                events += stream("fuzz", clock, seed=100 + seed)
            path = d / f"{clock}.bin"
            corpus_file(path, events)
            rounds = []
            for _ in range(args.rounds):
                out = subprocess.run([str(exe), "--time", clock, str(path)], capture_output=True, text=True,
                                     check=True).stdout.splitlines()
                size = int(next(x for x in out if x.startswith("sizeof_pz_node="))[15:])
                pairs = [x.split() for x in out if x[:1].isdigit()]
                kinds = np.array([int(k) for k, _ns in pairs])
                rounds.append([int(ns) for _k, ns in pairs])
            per_event[clock] = (kinds, np.array(rounds))
    # an interruption of the host (another process, a page fault) hits an event in one round,
    # not the same event in every round: each event's cost is its least over the rounds, and
    # the firmware's worst case is the largest of those
    names = {0: "pz_on_frame", 1: "pz_tick", 2: "pz_poll"}
    rows, worst_call = [], 0
    for clock, (kinds, rounds) in per_event.items():
        least = rounds.min(axis=0)
        for k in sorted(set(kinds.tolist())):
            v = least[kinds == k]
            rows.append((f"{clock}: {names[k]}", f"{len(v):,}", f"{np.median(v):.0f}", f"{np.percentile(v, 99):.0f}",
                         f"{v.max()}", f"{rounds[:, kinds == k].max()}"))
            if k in (0, 1):
                worst_call = max(worst_call, int(v.max()))
    print(table(rows, ["entry call", "calls", "p50 ns", "p99 ns", "worst ns", "worst ns, one round"]))
    print(f"\n{args.rounds} rounds of every back-to-back stream and 4 fuzz corpora per clock (-O2, a stub HAL). An "
          "entry call includes the sample it runs (pz_on_frame of a BENCH_CMD on the lock-step clock; pz_tick) "
          "and the frames it seals. Each event's cost is its least over the rounds (an interruption of the host "
          "hits one round, not all); 'worst' is the largest of those: the firmware's worst case here. The last "
          "column, the largest single measurement, is the host's.")
    deepest = stack.get("pz_on_frame", 0) + stack.get("pz_tick", 0) + max(stack.get("send_status", 0),
                                                                             stack.get("send_temps", 0)) + \
        stack.get("seal_and_send", 0) + stack.get("e2e_crc", 0) + stack.get("pz_crc16", 0)
    print(f"\nmemory: sizeof(pz_node) = {size} bytes (all of the firmware's state); code {text} bytes (x86-64, -O2); "
          f"stack: deepest chain pz_on_frame > pz_tick > send_status > seal_and_send > e2e_crc > pz_crc16 = "
          f"{deepest} bytes (gcc -fstack-usage), plus the HAL's own")
    figures("firmware", [
        {"figure": "C firmware, worst entry call over the corpus", "value": worst_call, "unit": "ns"},
        {"figure": "sizeof(pz_node)", "value": size, "unit": "bytes"},
        {"figure": "C firmware code size (x86-64, -O2)", "value": text, "unit": "bytes"},
        {"figure": "C firmware deepest stack chain", "value": deepest, "unit": "bytes"}])


if __name__ == "__main__":
    main()
