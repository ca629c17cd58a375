"""Frame streams for the back-to-back tests of the two firmwares (tests/test_firmware_c.py).

A stream is a list of events: ("frame", Message), ("tick",) (a real-time sample instant),
("wall", seconds) (the wall clock moves on) and ("poll",) (the node process's lock-step
watchdog check between frames). Every stream is built from a fixed seed.
"""
from __future__ import annotations

import struct

import can
import numpy as np

from firmware_model import protocol as P

CMD_T = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)
CONTROL = P.codec("NODE_CONTROL")


def msg(fid, data, *, fd=True, ext=False, rtr=False, err=False) -> can.Message:
    if isinstance(data, np.ndarray):
        data = data.astype(np.uint8)      # one byte per value
    return can.Message(arbitration_id=fid, is_extended_id=ext, is_fd=fd, bitrate_switch=fd, is_remote_frame=rtr,
                       is_error_frame=err, data=bytes(data))


def cmd(counter, codes, enable=0xFF) -> can.Message:
    return msg(P.ID_CMD, CMD_T.pack(counter & 0xFF, enable, *[int(c) for c in codes]))


def control(req, wd=25, setpoint=None, timeout=1.0, raw_setpoint=None) -> can.Message:
    data = bytearray(CONTROL.encode({"Request": req, "WatchdogPeriods": wd, "ChamberSetpoint": setpoint or 0,
                                     "SetpointValid": int(setpoint is not None or raw_setpoint is not None),
                                     "LockstepTimeout": timeout}))
    if raw_setpoint is not None:          # a setpoint outside the DBC's range, sealed anyway
        data[2:4] = struct.pack("<h", raw_setpoint)
        data[6:8] = CONTROL.crc(bytes(data)).to_bytes(2, "little")
    return msg(P.ID_CONTROL, data)


def _after(events, clock):
    """A frame event, then the sample instant on the real-time clock."""
    return events + ([("tick",)] if clock == "realtime" else [])


def commands(rng, clock, counter, n, *, enable=0x7E):
    out = []
    for _ in range(n):
        counter = (counter + 1) & 0xFF
        out += _after([("frame", cmd(counter, rng.integers(0, 65536, 8), enable))], clock)
    return out, counter


def start(clock, wd=25, timeout=1.0):
    return [("frame", control(P.REQ_START, wd=wd, timeout=timeout))]


def stream(kind: str, clock: str, seed: int = 0) -> list:
    """One named stream (see STREAMS)."""
    rng = np.random.default_rng(seed)
    ev = start(clock)
    c = 0
    if kind == "fuzz":
        # anything: valid and invalid ids, lengths, flags, CRCs, counters, control requests
        for _ in range(1500):
            r = rng.random()
            if r < 0.35:
                c = (c + int(rng.choice([1, 1, 1, 0, 2, 16, 200, 255]))) & 0xFF
                ev += _after([("frame", cmd(c, rng.integers(0, 65536, 8), int(rng.integers(0, 256))))], clock)
            elif r < 0.45:
                d = bytearray(cmd(c + 1, rng.integers(0, 65536, 8)).data)
                d[int(rng.integers(0, 20))] ^= 1 << int(rng.integers(0, 8))        # one flipped bit
                ev += _after([("frame", msg(P.ID_CMD, d))], clock)
            elif r < 0.55:
                fid = int(rng.choice([P.ID_CMD, P.ID_CONTROL, P.ID_SENSOR, 0x555, 0x7FF, 0]))
                n = int(rng.choice([0, 1, 8, 12, 19, 20, 21, 24, 48, 64]))
                ev += [("frame", msg(fid, rng.integers(0, 256, n), fd=bool(rng.random() < 0.8),
                                     ext=bool(rng.random() < 0.1), rtr=bool(rng.random() < 0.05) and n <= 8))]
            elif r < 0.6:
                ev += [("frame", msg(0, b"", fd=False, err=True))]
            elif r < 0.7:
                req = int(rng.choice([P.REQ_NONE, P.REQ_START, P.REQ_STOP, P.REQ_RESET]))
                wd = int(rng.choice([1, 3, 25, 255]))
                sp = None if rng.random() < 0.5 else float(rng.choice([0.0, 25.5, 150.0]))
                raw_sp = int(rng.choice([-1, 15001, 32767])) if rng.random() < 0.1 else None
                ev += [("frame", control(req, wd=wd, setpoint=sp, raw_setpoint=raw_sp,
                                         timeout=float(rng.choice([0.01, 0.5, 2.55]))))]
            elif r < 0.75:
                d = bytearray(rng.integers(0, 256, 8).astype(np.uint8))          # control, any content, sealed
                d[6:8] = CONTROL.crc(bytes(d)).to_bytes(2, "little")
                ev += [("frame", msg(P.ID_CONTROL, d))]
            elif r < 0.85:
                ev += [("tick",)] * int(rng.integers(1, 40)) if clock == "realtime" else \
                    [("wall", float(rng.choice([0.001, 0.3, 0.6, 3.0]))), ("poll",)]
            else:
                more, c = commands(rng, clock, c, int(rng.integers(1, 30)))
                ev += more
        return ev
    more, c = commands(rng, clock, c, 40)
    ev += more
    if kind == "drop":            # every 7th command lost, and one outage of 12
        for i in range(300):
            c = (c + 1) & 0xFF
            if i % 7 and not 100 <= i < 112:
                ev += _after([("frame", cmd(c, rng.integers(0, 65536, 8)))], clock)
            elif clock == "realtime":
                ev += [("tick",)]
    elif kind == "dup":
        for i in range(300):
            c = (c + 1) & 0xFF
            f = cmd(c, rng.integers(0, 65536, 8))
            ev += _after([("frame", f)] + ([("frame", f)] if i % 5 == 0 else []), clock)
    elif kind in ("reorder", "delay"):
        held = None
        for i in range(300):
            c = (c + 1) & 0xFF
            f = cmd(c, rng.integers(0, 65536, 8))
            if i % 9 == 0 and held is None:
                held = f                                # swapped with the next one / arrives a period late
                if clock == "realtime":
                    ev += [("tick",)]
                continue
            ev += _after([("frame", f)] + ([("frame", held)] if held is not None else []), clock)
            held = None
    elif kind == "corrupt":
        for i in range(300):
            c = (c + 1) & 0xFF
            d = bytearray(cmd(c, rng.integers(0, 65536, 8)).data)
            if i % 4 == 0:
                d[int(rng.integers(0, 20))] ^= int(rng.integers(1, 256))
            ev += _after([("frame", msg(P.ID_CMD, d))], clock)
    elif kind == "error-frame":
        for i in range(200):
            c = (c + 1) & 0xFF
            ev += _after(([("frame", msg(0, b"", fd=False, err=True))] if i % 3 == 0 else [])
                         + [("frame", cmd(c, rng.integers(0, 65536, 8)))], clock)
    elif kind in ("silent", "bus-off"):
        # the bench goes quiet: the real-time node's watchdog, the lock-step one's wall clock
        ev += [("tick",)] * 60 if clock == "realtime" else [("wall", 0.4), ("poll",), ("wall", 0.7), ("poll",)]
        if kind == "bus-off":     # the bench's controller recovers and sends on, its counter far ahead
            more, c = commands(rng, clock, c + 90, 10)
            ev += more
        ev += [("frame", control(P.REQ_RESET)), ("frame", control(P.REQ_START))]
        more, c = commands(rng, clock, c, 30)
        ev += more
    elif kind == "babble":
        for i in range(200):
            c = (c + 1) & 0xFF
            ev += [("frame", msg(int(rng.integers(0, 0x800)), rng.integers(0, 256, 8)))] * 3
            ev += _after([("frame", cmd(c, rng.integers(0, 65536, 8)))], clock)
    elif kind == "replay":
        old = [cmd(k, [1000] * 8) for k in range(1, 41)]
        ev += [("frame", f) for f in old]                             # 40 old commands replayed
        more, c = commands(rng, clock, c, 10)
        ev += more
        for k in range(3):                                            # the bench's new sequence: resync
            ev += _after([("frame", cmd(c + 100 + k, [2000] * 8))], clock)
        more, c = commands(rng, clock, c + 102, 10)
        ev += more
    elif kind == "watchdog":
        # commands stop; safe; commands refused in safe; reset; start again; stop; start
        ev += [("tick",)] * 30 if clock == "realtime" else [("frame", msg(P.ID_CMD, bytes(8)))] * 30
        more, c = commands(rng, clock, c, 5)
        ev += more + [("frame", control(P.REQ_START)), ("frame", control(P.REQ_RESET)),
                      ("frame", control(P.REQ_RESET)), ("frame", control(P.REQ_START, wd=3))]
        more, c = commands(rng, clock, c, 20)
        ev += more
        ev += [("tick",)] * 5 if clock == "realtime" else [("frame", msg(P.ID_CMD, bytes(20)))] * 5
        ev += [("frame", control(P.REQ_RESET)), ("frame", control(P.REQ_START)), ("frame", control(P.REQ_STOP))]
        more, c = commands(rng, clock, c, 5)
        ev += more + [("frame", control(P.REQ_START))]
        more, c = commands(rng, clock, c, 5)
        ev += more
    elif kind == "clamp":
        # 65535 everywhere, every enable mask, a setpoint change on the way
        for mask in range(256):
            c = (c + 1) & 0xFF
            ev += _after([("frame", cmd(c, [65535] * 8, mask))], clock)
        ev += [("frame", control(P.REQ_NONE, setpoint=80.0))]
        more, c = commands(rng, clock, c, 300)
        ev += more
    else:
        raise ValueError(kind)
    return ev


STREAMS = ("fuzz", "drop", "dup", "delay", "reorder", "corrupt", "error-frame", "silent", "bus-off", "babble",
           "replay", "watchdog", "clamp")


def corpus_file(path, events) -> None:
    """Write ``events`` as the replay harness's input (tests/c/pz_replay.c): one record per
    event but the wall clock's steps, which go into the records' times."""
    now_us = 100_000_000
    with open(path, "wb") as fh:
        for ev in events:
            if ev[0] == "frame":
                m = ev[1]
                flags = (1 if m.is_extended_id else 0) | (2 if m.is_remote_frame else 0) | \
                        (4 if m.is_fd else 0) | (8 if m.is_error_frame else 0)
                data = bytes(m.data)
                fh.write(struct.pack("<BIBBQ", 0, m.arbitration_id, flags, len(data), now_us) + data)
            elif ev[0] == "tick":
                fh.write(struct.pack("<BIBBQ", 1, 0, 0, 0, now_us))
            elif ev[0] == "wall":
                now_us += int(round(ev[1] * 1e6))
            elif ev[0] == "poll":
                fh.write(struct.pack("<BIBBQ", 2, 0, 0, 0, now_us))
