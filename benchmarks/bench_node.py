"""Node cost per step (physics alone, and with frame decode/encode) and bus load per period.

    .venv/bin/python benchmarks/bench_node.py
"""
from __future__ import annotations

import sys
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import best_per_call, figures, quick, table  # noqa: E402

from firmware_model import protocol as P  # noqa: E402
from firmware_model.node import C_MISSING, node_class  # noqa: E402
from firmware_model.params import PlantParams  # noqa: E402
from firmware_model.physics import DPSAPlant  # noqa: E402


def main() -> None:
    ts = 1 / 2500
    plant = DPSAPlant(PlantParams(), ts, np.random.default_rng(0))
    volts = np.array([0, 50, 50, 50, 50, 50, 50, 0], float)
    calls = quick(20000, 1000)
    t_phys = best_per_call(lambda: plant.step_measure(volts), calls)   # what the node calls every sample

    class NullBus:  # takes the node's frames and drops them: firmware + encode, no transport
        def send(self, msg, timeout=None):
            pass

    ctrl = P.codec("NODE_CONTROL").encode({"Request": 1, "WatchdogPeriods": 25, "ChamberSetpoint": 0,
                                           "SetpointValid": 0, "LockstepTimeout": 2.0})
    cmd_t = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)          # the hot path: raw tuples, CRC sealed
    cmd = P.codec("BENCH_CMD")                                 # the dict path, as cantools
    sensor = P.tuple_codec("NODE_SENSOR", P.SENSOR_FIELDS)
    sensor_vals = {"Counter": 1, "State": 2, "Clamped": 0, "Late": 0, "Sensor": 100000 * 10 / 262143, "Sample": 12345,
                   "Crc": 0}
    sensor_raw = (1, 2, 0, 0, 100000, 12345)
    state = {"k": 0}

    def node_step_of(firmware):
        node = node_class(firmware)(NullBus(), seed=0)
        node.boot()
        node.handle(can.Message(arbitration_id=P.ID_CONTROL, is_fd=True, is_extended_id=False, data=ctrl))

        def node_step():
            state["k"] += 1
            data = cmd_t.pack(state["k"] & 0xFF, 0x7E, *([32768] * 8))
            node.handle(P.fd_frame(P.ID_CMD, data))
        return best_per_call(node_step, calls)

    t_node = node_step_of("python")
    t_node_c = node_step_of("c") if C_MISSING is None else None
    db = P.load_database()
    m = db.get_message_by_name("BENCH_CMD")
    vals = {"Counter": 1, **P.enable_bits(0x7E), **{f"Ch{i}": 50.0 for i in range(1, 9)}, "Crc": 0}
    t_cantools = best_per_call(lambda: m.decode(m.encode(vals)), calls)
    t_fast = best_per_call(lambda: cmd.decode(cmd.encode(vals)), calls)
    ms = db.get_message_by_name("NODE_SENSOR")
    t_s_cantools = best_per_call(lambda: ms.decode(ms.encode(sensor_vals)), calls)
    t_s_tuple = best_per_call(lambda: sensor.unpack(sensor.pack(*sensor_raw)), calls)
    period = ts
    rows = [("physics step + sensor sample", f"{t_phys * 1e6:.1f} µs", f"{t_phys / period:.1%}"),
            ("node step: decode CMD, firmware, physics, encode SENSOR", f"{t_node * 1e6:.1f} µs",
             f"{t_node / period:.1%}"),
            ("the same, C firmware (firmware_model/firmware)",
             "not built" if t_node_c is None else f"{t_node_c * 1e6:.1f} µs",
             "" if t_node_c is None else f"{t_node_c / period:.1%}"),
            ("BENCH_CMD encode+decode, cantools", f"{t_cantools * 1e6:.1f} µs", f"{t_cantools / period:.1%}"),
            ("BENCH_CMD encode+decode, FastCodec", f"{t_fast * 1e6:.1f} µs", f"{t_fast / period:.1%}"),
            ("NODE_SENSOR encode+decode, cantools", f"{t_s_cantools * 1e6:.1f} µs", f"{t_s_cantools / period:.1%}"),
            ("NODE_SENSOR pack+unpack, generated tuple path", f"{t_s_tuple * 1e6:.1f} µs",
             f"{t_s_tuple / period:.1%}")]
    print(table(rows, ["node cost per step", "time", "of a 400 µs period"]))
    print(f"\nFastCodec / cantools: BENCH_CMD dict path {t_fast / t_cantools:.2f}, NODE_SENSOR tuple path "
          f"{t_s_tuple / t_s_cantools:.2f} (same run)")
    if t_node_c is not None:
        print(f"node step, C firmware / Python firmware: {t_node_c / t_node:.2f} (same run)")
    figures("node", [{"figure": "node step (decode CMD, firmware, physics, encode SENSOR)", "value": t_node * 1e6,
                      "unit": "µs"},
                     *([{"figure": "node step, C firmware", "value": t_node_c * 1e6, "unit": "µs"},
                        {"figure": "node step, C firmware / Python firmware", "value": t_node_c / t_node, "unit": "x"}]
                       if t_node_c is not None else []),
                     {"figure": "physics step + sensor sample", "value": t_phys * 1e6, "unit": "µs"},
                     {"figure": "NODE_SENSOR tuple path / cantools", "value": t_s_tuple / t_s_cantools, "unit": "x"}])
    bits = {n: P.frame_bits(db.get_message_by_name(n).length) for n in ("BENCH_CMD", "NODE_SENSOR")}
    print(f"\nbus load per period at 2.5 kHz, 1 Mbit/s nominal / 5 Mbit/s data, worst-case stuffing: "
          f"{P.period_load():.1%}")
    for n, (nom, dat) in bits.items():
        print(f"  {n}: {nom} nominal + {dat} data bits = {nom / 1e6 * 1e6 + dat / 5e6 * 1e6:.1f} µs")


if __name__ == "__main__":
    main()
