"""The bench's own BLF writer (hil.records.blf) against python-can: the same frames written by
``can.BLFWriter`` and by ``FastBLFWriter`` read back identical with ``can.LogReader``."""
import can
import numpy as np
import pytest

import os
from collections import Counter

from firmware_model import protocol as P
from hil.records import blf as B
from hil.records.blf import FastBLFWriter
from hil.records.buslog import BusLog


def _frames(n, seed=0):
    rng = np.random.default_rng(seed)
    t0 = 1_765_000_000.123456
    out = []
    for k in range(n):
        kind = k % 7
        length = int(rng.choice([0, 1, 5, 8, 12, 20, 24, 48, 64]))
        data = bytes(rng.integers(0, 256, length, dtype=np.uint8))
        ts = t0 + k * 4e-4 + float(rng.uniform(0, 1e-4))
        if kind == 5:       # classic CAN, extended id, tx
            m = can.Message(timestamp=ts, arbitration_id=int(rng.integers(0, 2**29)), is_extended_id=True,
                            data=data[:8], is_rx=False)
        elif kind == 6 and k % 2:   # classic remote frame
            m = can.Message(timestamp=ts, arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=4)
        else:
            m = P.fd_frame(int(rng.integers(0, 0x7FF)), data)
            m.timestamp = ts
            m.bitrate_switch = bool(k % 3)
            m.error_state_indicator = kind == 4
            m.is_rx = kind != 2
        out.append(m)
    return out


def _read(path):
    return list(can.LogReader(str(path)))


@pytest.mark.parametrize("pure_python", [False, True], ids=["compiled", "python"])
@pytest.mark.parametrize("n", [1, 3000])   # 3000 frames: several containers, objects split across them
def test_fast_blf_reads_back_like_python_cans_writer(tmp_path, n, pure_python):
    if not pure_python and B._blfenc is None and not os.environ.get("HIL_REQUIRE_C"):
        pytest.skip("the bus log's C extension is not built")
    frames = _frames(n)
    ref = can.BLFWriter(str(tmp_path / "ref.blf"), compression_level=1)
    fast = FastBLFWriter(tmp_path / "fast.blf", compression_level=1)
    fast.pure_python = pure_python
    for m in frames:
        ref.on_message_received(m)
        fast.on_message_received(m)
    ref.stop()
    fast.stop()
    a, b = _read(tmp_path / "ref.blf"), _read(tmp_path / "fast.blf")
    assert len(a) == len(b) == n
    for x, y in zip(a, b):
        assert x.equals(y, timestamp_delta=None), (x, y)
        assert x.timestamp == y.timestamp and x.channel == y.channel
    # and the files are the same bytes: header statistics, containers, objects
    assert (tmp_path / "fast.blf").read_bytes() == (tmp_path / "ref.blf").read_bytes()
    assert n == 1 or (tmp_path / "fast.blf").stat().st_size > 2 * 64   # not trivially empty


def _odd_frames():
    """Frames the run's log rarely sees: error frames (classic and FD), more data than a CAN
    FD frame carries, a frame before the file's origin, a DLC without data."""
    base = _frames(40, seed=3)
    err = can.Message(timestamp=base[0].timestamp + 1e-3, arbitration_id=0x7FF, is_error_frame=True,
                      data=bytes(range(8)), dlc=8)
    err_fd = can.Message(timestamp=base[0].timestamp + 2e-3, arbitration_id=0x10, is_error_frame=True, is_fd=True,
                         data=bytes(range(12)), dlc=12)
    big = P.fd_frame(0x101, bytes(range(70)))
    big.timestamp = base[0].timestamp + 3e-3
    early = P.fd_frame(0x100, b"\x01\x02")
    early.timestamp = base[0].timestamp - 5.0
    rtr = can.Message(timestamp=base[0].timestamp, arbitration_id=0x1ABCDEF, is_extended_id=True,
                      is_remote_frame=True, dlc=8)
    return base[:20] + [err, err_fd, big, early, rtr] + base[20:]


def test_the_compiled_bus_log_writes_the_python_loops_bytes_and_counts(tmp_path):
    if B._blfenc is None and not os.environ.get("HIL_REQUIRE_C"):
        pytest.skip("the bus log's C extension is not built")
    assert B._blfenc is not None
    frames = _odd_frames()
    logs = {}
    for pure in (False, True):
        log = BusLog(tmp_path / f"{pure}.blf")
        log.writer.pure_python = pure
        for m in frames:
            log(m)
        log.flush()
        log.close()
        logs[pure] = log
    assert (tmp_path / "False.blf").read_bytes() == (tmp_path / "True.blf").read_bytes()
    a, b = logs[False], logs[True]
    assert a.shapes == b.shapes and a.tx_frames == b.tx_frames and a.rx_frames == b.rx_frames
    # the counts are protocol.frame_shape's by direction (data beyond 64 bytes not counted)
    want = {rx: Counter((min(n, 64), fd, brs, ext) for (n, fd, brs, ext) in
                        (P.frame_shape(m) for m in frames if bool(m.is_rx) == rx)) for rx in (False, True)}
    assert a.shapes == want and a.tx_frames + a.rx_frames == len(frames)
    back = _read(tmp_path / "False.blf")
    assert len(back) == len(frames)
    assert [m.is_error_frame for m in back] == [m.is_error_frame for m in frames]
    big = back[frames.index(next(m for m in frames if len(m.data) == 70))]
    assert bytes(big.data) == bytes(range(64))


def test_fast_blf_without_stop_keeps_its_full_containers(tmp_path):
    # a killed run never calls stop(): every full container is on disk and readable
    fast = FastBLFWriter(tmp_path / "k.blf")
    frames = _frames(4000, seed=1)
    for m in frames:
        fast.on_message_received(m)
    fast._pool.shutdown(wait=True)   # the writer thread has written what it was given: the OS has it
    got = _read(tmp_path / "k.blf")
    assert 0 < len(got) < len(frames)
    assert all(x.equals(y, timestamp_delta=None, check_channel=False) for x, y in zip(got, frames))
    # without the final header the times are relative to the file's start (kept to the ms)
    start = int(frames[0].timestamp * 1000) / 1000
    assert np.allclose([x.timestamp + start for x in got], [y.timestamp for y in frames[:len(got)]], rtol=0, atol=2e-9)


@pytest.mark.parametrize("fmt", ["blf", "asc"])
def test_a_run_log_starts_at_the_run_s_wall_clock_start_and_its_frames_on_the_run_s_clock(tmp_path, fmt):
    # issue 24: python -m can.logconvert bus.blf bus.asc gave "Begin Triggerblock ... 1970"
    import datetime

    from hil.records.readback import bus_frames
    from hil.run import RunConfig, run
    m = run(RunConfig(reference="sine:5:1:5", duration_s=0.2, faults=[], log_format=fmt, out=str(tmp_path),
                      progress=False))
    started = datetime.datetime.fromisoformat(m["run"]["started_at"].replace("Z", "+00:00")).timestamp()
    log = tmp_path / f"bus.{fmt}"
    if fmt == "blf":
        reader = can.BLFReader(str(log))
        assert abs(reader.start_timestamp - started) < 1.0            # the header: the run's start
        first = next(iter(reader))
        assert abs(first.timestamp - started) < 1.0                    # what other tools show
        converted = tmp_path / "converted.asc"
        with can.ASCWriter(str(converted)) as w:
            for msg in can.BLFReader(str(log)):
                w.on_message_received(msg)
        text = converted.read_text()
    else:
        text = log.read_text()
    block = next(line for line in text.splitlines() if line.startswith("Begin Triggerblock"))
    assert str(datetime.datetime.fromtimestamp(started).year) in block and "1970" not in block
    sensors = bus_frames(log)["NODE_SENSOR"]                           # the run's clock, from 0
    assert [s["_t"] for s in sensors[:3]] == pytest.approx([0.0, 0.0004, 0.0008], abs=1e-6)


def test_a_write_that_fails_leaves_no_writer_thread(tmp_path, monkeypatch):
    # a full disk: the container write raises on the writer thread; stop() raises it and
    # still ends the thread (the leak fixture fails a test that leaves it)
    import can
    from hil.records import blf
    w = blf.FastBLFWriter(tmp_path / "x.blf")

    def full(raw):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(w, "_write_container", full)
    w.write([can.Message(arbitration_id=0x101, data=bytes(12), is_fd=True, timestamp=0.1)] * 3000)
    import pytest as _pytest
    with _pytest.raises(OSError, match="No space"):
        w.stop()
