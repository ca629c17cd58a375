"""Lock-step steps per second of the whole bench loop (node, codec, the default in-process
bus hil-local through python-can's Bus API, recording and bus log in the loop) next to the
same computation called directly (hil.run.offline.simulate: physics + controller, no bus),
measured in the same run.

A last row measures the transport floor: only the two frames of a period (BENCH_CMD
out, NODE_SENSOR back) through the same bus and into the BLF log, with no node firmware,
physics, controller or recording. No loop on this bus can beat it.

    .venv/bin/python benchmarks/bench_loop.py [--duration 2.0] [--repeats 5]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import figures, quick, table  # noqa: E402

import can  # noqa: E402

from firmware_model import protocol as P  # noqa: E402
from firmware_model.node import default_firmware  # noqa: E402
from hil.run import RunConfig, run  # noqa: E402
from hil.run.control import build_controller  # noqa: E402
from hil.records.buslog import BusLog  # noqa: E402
from hil.run.offline import simulate  # noqa: E402
from hil.run.references import reference  # noqa: E402
from controllers.model import ModelDescription  # noqa: E402

TS = 1 / 2500


def transport_floor(steps: int, repeats: int) -> float:
    """Periods per second of the bare frame exchange plus its BLF log."""
    cmd, sensor = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS), P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS)
    bench = can.Bus(interface="hil-local", channel="bench-floor")
    node = can.Bus(interface="hil-local", channel="bench-floor")
    best = 0.0
    try:
        with tempfile.TemporaryDirectory() as d:
            log = BusLog(Path(d) / "bus.blf")
            for _ in range(repeats):
                t0 = time.perf_counter()
                for k in range(steps):
                    m = P.fd_frame(P.ID_CMD, cmd.pack(k & 0xFF, 0x7E, *([30000] * 8)))
                    bench.send(m)
                    m.timestamp = time.time()
                    m.is_rx = False
                    log(m)
                    node.recv(0.0)
                    node.send(P.fd_frame(P.ID_SENSOR, sensor.pack(k & 0xFF, 2, 0, 0, 100000, k)))
                    log(bench.recv(0.0))
                    if not k & 0xFF:
                        log.flush()    # as the loop does: the log written every 256 periods
                log.flush()
                best = max(best, steps / (time.perf_counter() - t0))
            log.close()
    finally:
        bench.shutdown()
        node.shutdown()
    return best


def direct(ctrl: str, duration: float) -> float:
    """Steps per second of the same physics (and controller) without bus, codec,
    firmware or records; open-loop: the plant alone under the same 10 Hz drive."""
    if ctrl == "open-loop":
        from firmware_model.params import PlantParams
        from firmware_model.physics import DPSAPlant
        import numpy as np
        plant = DPSAPlant(PlantParams(), TS, np.random.default_rng(0))
        n = int(duration / TS)
        v = 50 - 40 * np.cos(2 * np.pi * 10 * np.arange(n) * TS)
        on = np.array([0, 1, 1, 1, 1, 1, 1, 0], bool)
        t0 = time.perf_counter()
        for k in range(n):
            plant.step(np.where(on, v[k], 0.0))
            plant.measure()
        return n / (time.perf_counter() - t0)
    c = build_controller(RunConfig(controller=ctrl), ModelDescription(), TS)
    ref = reference("paper", ts=TS, duration_s=duration, preview=12).values
    t0 = time.perf_counter()
    res = simulate(c, ref, faults=[(1.5, 2)])
    return len(res.t) / (time.perf_counter() - t0)


def without_physics(duration: float, repeats: int) -> float:
    """The open-loop bus loop with the plant's step replaced by a constant: what the
    node firmware, codec, bus, bench loop and records cost on their own (a measurement
    stand-in, restored afterwards; nothing ships like this)."""
    from firmware_model import physics
    original = physics.DPSAPlant.step
    physics.DPSAPlant.step = lambda self, volts: 1.0
    best = 0.0
    try:
        for _ in range(repeats):
            with tempfile.TemporaryDirectory() as d:
                m = run(RunConfig(controller="open-loop", drive="sine:10:10:90", duration_s=duration, out=d,
                                  progress=False))
            best = max(best, m["timing"]["steps"] / m["timing"]["loop_s"])
    finally:
        physics.DPSAPlant.step = original
    return best


def records_off(duration: float) -> float:
    """Steps/s of the MPC lock-step loop with the records' writing taken out (the recording
    chunks and the bus log's batches are dropped instead of written): what the records
    cost the loop."""
    from hil.records import writer
    saved = writer.RecordWriter.samples, BusLog.flush

    def no_samples(self, k):
        self.flushed = k

    def no_flush(self):
        self._batch.clear()
    writer.RecordWriter.samples, BusLog.flush = no_samples, no_flush
    try:
        with tempfile.TemporaryDirectory() as d:
            m = run(RunConfig(controller="mpc", duration_s=duration, out=d, progress=False))
    finally:
        writer.RecordWriter.samples, BusLog.flush = saved
    return m["timing"]["steps"] / m["timing"]["loop_s"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=quick(2.0, 0.2))
    ap.add_argument("--repeats", type=int, default=quick(5, 1))
    args = ap.parse_args()
    rows = []
    speeds = {}
    py_fw = []
    for ctrl in ("pid", "mpc", "fffb", "open-loop"):
        bus, dirs, off = [], [], []
        for _ in range(args.repeats):   # alternated, so a noisy phase of the machine hits both
            kw = {"drive": "sine:10:10:90"} if ctrl == "open-loop" else {}
            with tempfile.TemporaryDirectory() as d:
                m = run(RunConfig(controller=ctrl, duration_s=args.duration, out=d, progress=False, **kw))
            bus.append(m["timing"]["steps"] / m["timing"]["loop_s"])
            dirs.append(direct(ctrl, args.duration))
            if ctrl == "mpc":
                off.append(records_off(args.duration))
                if default_firmware() == "c":     # the same loop on the Python firmware, for the ratio
                    with tempfile.TemporaryDirectory() as d:
                        m = run(RunConfig(controller=ctrl, duration_s=args.duration, out=d, progress=False,
                                          firmware="python"))
                    py_fw.append(m["timing"]["steps"] / m["timing"]["loop_s"])
        best_bus, best_direct = max(bus), max(dirs)
        speeds[ctrl] = (bus, dirs, off)
        rows.append((ctrl, f"{best_bus:,.0f}", f"{best_bus * TS:.2f}x", f"{statistics.median(bus) * TS:.2f}x",
                     f"{best_direct:,.0f}", f"{best_direct * TS:.2f}x", f"{best_bus / best_direct:.2f}"))
    glue = without_physics(args.duration, args.repeats)
    rows.append(("(no physics, no controller)", f"{glue:,.0f}", f"{glue * TS:.2f}x", "", "", "", ""))
    floor = transport_floor(int(args.duration * 2500), args.repeats + 1)
    rows.append(("(transport floor)", f"{floor:,.0f}", f"{floor * TS:.2f}x", "", "", "", ""))
    bus, dirs, off = speeds["mpc"]
    rows.append(("mpc, records not written", f"{max(off):,.0f}", f"{max(off) * TS:.2f}x",
                 f"{statistics.median(off) * TS:.2f}x", "", "", ""))
    if py_fw:
        rows.append(("mpc, Python firmware", f"{max(py_fw):,.0f}", f"{max(py_fw) * TS:.2f}x",
                     f"{statistics.median(py_fw) * TS:.2f}x", "", "", f"{max(py_fw) / max(dirs):.2f}"))
    print(f"node firmware of the loop rows: {default_firmware()}")
    print(table(rows, ["controller", "bus loop steps/s", "vs real time", "median", "direct steps/s",
                       "vs real time", "bus/direct"]))
    print(f"\nbest of {args.repeats} runs of {args.duration:g} s (median: the middle run). bus loop = hil run "
          "lock-step on the in-process bus (hil-local) with the in-process node, rerun recording "
          "and BLF log (loop time, set-up excluded); direct = the same physics and controller without bus, "
          "codec, firmware or records; open-loop = the loop with no controller (a 10 Hz drive), so its bus "
          "loop figure bounds what any controller can reach; no physics, no controller = the same with the "
          "plant's step replaced by a constant (firmware, codec, bus, loop and records alone); transport "
          "floor = the period's two frames through the same bus and the BLF log, nothing else; records not written = "
          "the MPC loop with the recording chunks and bus-log batches dropped instead of written.")
    figures("loop", [
        {"figure": "MPC lock-step loop, median", "value": statistics.median(bus) * TS, "unit": "x real time",
         "target": ">= 20"},
        {"figure": "MPC lock-step loop, best", "value": max(bus) * TS, "unit": "x real time"},
        {"figure": "MPC loop over its no-bus floor (direct / bus, best)", "value": max(dirs) / max(bus), "unit": "x",
         "target": "<= 2.5"},
        {"figure": "MPC loop over its no-bus floor, Python firmware (best)",
         "value": max(dirs) / max(py_fw) if py_fw else None, "unit": "x"},
        {"figure": "MPC loop, records written / not written (best)", "value": max(off) / max(bus), "unit": "x",
         "target": "<= 1.2"},
        {"figure": "open loop (no controller), best", "value": max(speeds["open-loop"][0]) * TS,
         "unit": "x real time"}])


if __name__ == "__main__":
    main()
