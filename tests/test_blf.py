"""The bench's own BLF writer (hil.records.blf) against python-can: the same frames written by
``can.BLFWriter`` and by ``FastBLFWriter`` read back identical with ``can.LogReader``."""
import can
import numpy as np
import pytest

from firmware_model import protocol as P
from hil.records.blf import FastBLFWriter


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


@pytest.mark.parametrize("n", [1, 3000])   # 3000 frames: several containers, objects split across them
def test_fast_blf_reads_back_like_python_cans_writer(tmp_path, n):
    frames = _frames(n)
    ref = can.BLFWriter(str(tmp_path / "ref.blf"), compression_level=1)
    fast = FastBLFWriter(tmp_path / "fast.blf", compression_level=1)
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
