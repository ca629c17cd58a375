"""Issue 28: the board's firmware in C (firmware_model/firmware) against the Python one.

Back-to-back: the same frame streams into both give byte-identical output frames and the
same state after every event; the paper run's bus log is the same on both; the C builds
strict (C99, -pedantic, -Werror) and runs the fuzz corpus clean under AddressSanitizer
and UndefinedBehaviorSanitizer. Every test of tests/test_node.py also runs on both.
"""
from __future__ import annotations

import os
import shutil
import subprocess
from binascii import crc_hqx
from pathlib import Path

import numpy as np
import pytest

from firmware_model import protocol as P
from firmware_model.node import C_MISSING, CNode, VirtualNode
from firmware_streams import STREAMS, corpus_file, stream

FIRMWARE = Path(__file__).resolve().parent.parent / "firmware_model" / "firmware"
needs_c = pytest.mark.skipif(bool(C_MISSING) and not os.environ.get("HIL_REQUIRE_C"), reason=str(C_MISSING))
GCC = shutil.which("gcc") or shutil.which("cc")
needs_gcc = pytest.mark.skipif(GCC is None and not os.environ.get("HIL_REQUIRE_C"), reason="no C compiler here")


class Capture:
    """A bus that keeps what the node sends."""

    def __init__(self):
        self.out = []

    def send(self, m, timeout=None):
        self.out.append((m.arbitration_id, bytes(m.data), m.is_fd, m.bitrate_switch, m.is_extended_id))


def _snapshot(n) -> tuple:
    # (the volts the plant ran on show in its displacement and in every reading sent; the
    # buffer itself is not compared: the C zeroes it on a stop or trip at once, the Python
    # when it next samples, before the plant runs on it)
    return (n.state, n.safe_reason, n.sample, n.run_origin, tuple(sorted(n.bad.as_dict().items())),
            n.watchdog_trips, n.late_commands, n.cmd_counter, n.enable, tuple(int(c) for c in n.codes),
            bool(n.clamped),
            bool(n.late), n.watchdog_periods, round(n.lockstep_timeout_s, 6), n.last_counter, n.sent,
            n.plant.displacement_um, n.chamber.setpoint)


def play(cls, events, clock, seed=7):
    """Run ``events`` (tests/firmware_streams.py) into a node of class ``cls``; returns the
    frames it sent and its state after every event."""
    now = [100.0]
    bus = Capture()
    node = cls(bus, seed=seed, clock=clock, wall=lambda: now[0])
    node.boot()
    states = [_snapshot(node)]
    for ev in events:
        if ev[0] == "frame":
            node.handle(ev[1])
        elif ev[0] == "tick":
            node.tick()
        elif ev[0] == "wall":
            now[0] += ev[1]
        elif ev[0] == "poll":
            node.poll()
        states.append(_snapshot(node))
    return bus.out, states


@needs_c
def test_the_c_crc_is_ccitt_false():
    from firmware_model import _pzfw
    assert _pzfw.crc16(b"123456789") == 0x29B1
    rng = np.random.default_rng(0)
    for n in (0, 1, 7, 18, 22, 64):
        data = bytes(rng.integers(0, 256, n).astype(np.uint8))
        assert _pzfw.crc16(data) == crc_hqx(data, 0xFFFF)


@needs_c
@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
@pytest.mark.parametrize("kind", STREAMS)
def test_a_frame_stream_gives_the_same_frames_and_states_on_both_firmwares(kind, clock):
    events = stream(kind, clock, seed=STREAMS.index(kind))
    py_out, py_states = play(VirtualNode, events, clock)
    c_out, c_states = play(CNode, events, clock)
    assert len(py_out) > 60                       # the stream made the node talk
    for i, (a, b) in enumerate(zip(py_states, c_states)):
        assert a == b, f"{kind}/{clock}: after event {i} ({events[i - 1] if i else 'boot'}): python {a} != c {b}"
    assert len(c_out) == len(py_out)
    for i, (a, b) in enumerate(zip(py_out, c_out)):
        assert a == b, f"{kind}/{clock}: frame {i}: python {a} != c {b}"


@needs_c
def test_the_streams_reach_every_state_and_every_bad_frame_class():
    """The back-to-back streams are worth comparing: between them they take the node through
    every state and safe reason it has, and every bad-frame class is counted."""
    seen_states, bad = set(), {}
    for kind in STREAMS:
        for clock in ("lockstep", "realtime"):
            _out, states = play(CNode, stream(kind, clock, seed=STREAMS.index(kind)), clock)
            seen_states |= {s[0] for s in states}
            for k, v in states[-1][4]:
                bad[k] = bad.get(k, 0) + v
    assert seen_states == {P.STATE_READY, P.STATE_RUNNING, P.STATE_SAFE}
    assert all(v > 0 for v in bad.values()), bad


@needs_c
@pytest.mark.parametrize("bus_faults", [None, ["corrupt:cmd:2%", "dup:cmd:2%"]], ids=["paper", "corrupt-dup"])
def test_the_paper_run_bus_log_is_the_same_on_both_firmwares(tmp_path, bus_faults):
    from hil.records.readback import run_frames
    from hil.run import RunConfig, run
    frames, raw, doc = {}, {}, {}
    for fw in ("python", "c"):
        m = run(RunConfig(out=str(tmp_path / fw), firmware=fw, progress=False, bus_faults=bus_faults))
        doc[fw] = m
        frames[fw] = [(f.timestamp, f.arbitration_id, bytes(f.data), f.is_rx, f.is_fd)
                      for f in run_frames(tmp_path / fw / "bus.blf")]
        raw[fw] = (tmp_path / fw / "bus.blf").read_bytes()
    assert doc["c"]["node"]["firmware"] == "c" and doc["python"]["node"]["firmware"] == "python"
    assert len(frames["c"]) > 10_000 and frames["c"] == frames["python"]
    # the files differ only in the header's wall-clock start and end dates (bytes 48-79)
    a, b = raw["c"], raw["python"]
    assert len(a) == len(b)
    assert {i for i in range(len(a)) if a[i] != b[i]} <= set(range(48, 80))
    assert doc["c"]["tracking"] == doc["python"]["tracking"] and doc["c"]["node"] == {**doc["python"]["node"],
                                                                                        "firmware": "c"}
    if bus_faults:      # the faults reached the node: it refused the corrupt ones and the repeats
        assert doc["c"]["node"]["bad_crc"] > 50 and doc["c"]["node"]["bad_counter"] > 50, doc["c"]["node"]


@needs_gcc
def test_the_firmware_is_strict_freestanding_c99(tmp_path):
    r = subprocess.run([GCC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-ffreestanding", "-c",
                        str(FIRMWARE / "pz_node.c"), "-o", str(tmp_path / "pz_node.o")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    # nothing of libc but <string.h>: the object's undefined symbols are the HAL and mem*
    nm = subprocess.run(["nm", "-u", str(tmp_path / "pz_node.o")], capture_output=True, text=True).stdout.split()
    undefined = {s for s in nm if s != "U"}
    assert undefined <= {"pz_hal_can_send", "pz_hal_dac_write", "pz_hal_adc_read", "pz_hal_read_temps",
                         "pz_hal_heater_setpoint", "memset", "memcpy"}, undefined
    # and the simulator's glue, with this Python's headers, as strictly
    import sysconfig
    codec_dir = FIRMWARE.parent / "codec"
    r = subprocess.run([GCC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-fPIC", f"-I{FIRMWARE}",
                        f"-I{codec_dir}", f"-I{sysconfig.get_paths()['include']}", "-c", str(FIRMWARE / "_pzfw.c"),
                        "-o", str(tmp_path / "_pzfw.o")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    # the compiled paths of the DBC codec and of the bus log, as strictly
    for src in (codec_dir / "_pzcodec.c", FIRMWARE.parents[1] / "hil" / "records" / "_blfenc.c"):
        r = subprocess.run([GCC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-fPIC", f"-I{codec_dir}",
                            f"-I{sysconfig.get_paths()['include']}", "-c", str(src), "-o", str(tmp_path / "x.o")],
                           capture_output=True, text=True)
        assert r.returncode == 0, (src, r.stderr)


@needs_gcc
@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_the_fuzz_corpus_runs_clean_under_address_and_undefined_behaviour_sanitizers(tmp_path, clock):
    exe = tmp_path / "pz_replay"
    harness = Path(__file__).resolve().parent / "c" / "pz_replay.c"
    r = subprocess.run([GCC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-g", "-O1",
                        "-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer",
                        f"-I{FIRMWARE}", str(FIRMWARE / "pz_node.c"), str(harness), "-o", str(exe)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    events = []
    for seed in range(4):
        events += stream("fuzz", clock, seed=100 + seed)
    corpus = tmp_path / "corpus.bin"
    corpus_file(corpus, events)
    run = subprocess.run([str(exe), "realtime" if clock == "realtime" else "lockstep", str(corpus)],
                         capture_output=True, text=True, env={**os.environ, "ASAN_OPTIONS": "detect_leaks=1",
                                                              "UBSAN_OPTIONS": "print_stacktrace=1"})
    assert run.returncode == 0, run.stderr[-3000:]
    assert "runtime error" not in run.stderr and "AddressSanitizer" not in run.stderr
    # the harness's NODE_STATUS frames (no analog value in them) equal the C node's in Python
    lines = run.stdout.split()
    got = [bytes.fromhex(x.split(":")[1]) for x in lines if x.startswith("180:")]
    out, _states = play(CNode, events, clock) if not C_MISSING else (None, None)
    if out is not None:
        want = [d for fid, d, *_ in out if fid == P.ID_STATUS]
        assert got == want
    records = sum(1 for ev in events if ev[0] != "wall")     # (the wall clock's steps are in the times)
    assert len(got) > 100 and int(lines[-1].split("=")[1]) == records    # every event was taken


def test_without_the_c_build_the_node_falls_back_to_python_with_one_line(monkeypatch, capsys, tmp_path):
    import firmware_model
    from firmware_model import node as N
    from hil.errors import ConfigError
    from hil.run import RunConfig
    monkeypatch.setattr(N, "_pzfw", None)
    monkeypatch.setattr(N, "C_MISSING", "the C firmware is not built (test)")
    monkeypatch.setattr(N, "_SAID_FALLBACK", False)
    monkeypatch.setattr(firmware_model, "c_firmware_missing", lambda: "the C firmware is not built (test)")
    assert N.node_class(None) is VirtualNode and N.node_class(None) is VirtualNode
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["hil: note: the C firmware is not built (test); the node runs its Python firmware"]
    with pytest.raises(ValueError, match="--firmware c: the C firmware is not built"):
        N.node_class("c")
    with pytest.raises(ConfigError, match="--firmware c: the C firmware is not built.*--firmware python"):
        RunConfig(firmware="c", out=str(tmp_path)).validate()
    with pytest.raises(ValueError, match="--firmware: expected one of c, python, got 'rust'"):
        N.node_class("rust")


def test_the_package_imports_and_runs_with_the_extension_absent(tmp_path):
    """The fallback for real: a process in which no C extension (firmware_model._pzfw,
    firmware_model._pzcodec, hil.records._blfenc) can be imported, as after an install
    without a compiler, runs hil run on the Python firmware, the generated codec and the
    Python bus log, says so in one line, and records it."""
    import json
    import sys
    code = ("import sys\n"
            "class Absent:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name in ('firmware_model._pzfw', 'firmware_model._pzcodec', 'hil.records._blfenc'):\n"
            "            raise ModuleNotFoundError('not built here', name=name)\n"
            "sys.meta_path.insert(0, Absent())\n"
            "from hil.cli import main\n"
            f"sys.exit(main(['run', '--duration', '0.3', '--out', {str(tmp_path / 'run')!r}, '--quiet']))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    notes = [line for line in r.stderr.splitlines() if "firmware" in line]
    assert len(notes) == 1 and notes[0].startswith("hil: note: the C firmware is not built") and \
        notes[0].endswith("the node runs its Python firmware"), r.stderr
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["status"] == "completed" and m["node"]["firmware"] == "python"
    bad = subprocess.run([sys.executable, "-c", code.replace("'--quiet'", "'--quiet', '--firmware', 'c'")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "--firmware c: the C firmware is not built" in bad.stderr
