"""One back-to-back suite over every bus the bench opens in one machine, held to python-can's
contract as python-can's own suite holds its interfaces (two buses on one channel): what
one sends the other receives, whole and in order, from the first frame after both opened;
timeouts; filters; receive_own_messages; CAN FD with BRS; shutdown. ``virtual`` is the
reference: every other back-end must behave as it does."""
from __future__ import annotations

import time
import uuid

import can
import pytest

from hil.interfaces.faults import FaultyBus

KINDS = ("virtual", "hil-local", "hil-ipc", "faulty-idle")


def _open(kind: str, channel: str, **kw) -> can.BusABC:
    if kind == "faulty-idle":          # the bus-fault wrapper with nothing to inject
        return FaultyBus(can.Bus(interface="hil-local", channel=channel, **kw), [])
    return can.Bus(interface=kind, channel=channel, **kw)


@pytest.fixture(params=KINDS)
def pair(request):
    channel = f"b2b-{uuid.uuid4().hex[:8]}"
    opened = []

    def bus(**kw):
        b = _open(request.param, channel, **kw)
        opened.append(b)
        return b
    bus.kind = request.param
    yield bus
    for b in opened:
        b.shutdown()


def _same(sent: can.Message, got: can.Message | None) -> None:
    assert got is not None, "no message was received"
    for field in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "is_fd",
                  "bitrate_switch", "error_state_indicator"):
        assert getattr(got, field) == getattr(sent, field), (field, got, sent)
    if not sent.is_remote_frame:
        assert bytes(got.data) == bytes(sent.data)
    assert got.is_rx


FRAMES = {
    "standard": can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02\x03\x04\x05\x06\x07\x08"),
    "extended": can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\xff\x00"),
    "remote": can.Message(arbitration_id=0x42, is_extended_id=False, is_remote_frame=True, dlc=4),
    "short-dlc": can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\xaa\xbb\xcc"),
    "empty": can.Message(arbitration_id=0x10, is_extended_id=False, data=b""),
    "fd": can.Message(arbitration_id=0x300, is_extended_id=False, is_fd=True, data=bytes(range(64))),
    "fd-brs": can.Message(arbitration_id=0x301, is_extended_id=False, is_fd=True, bitrate_switch=True,
                          data=bytes(range(48))),
    "fd-esi": can.Message(arbitration_id=0x302, is_extended_id=True, is_fd=True, error_state_indicator=True,
                          data=bytes(12)),
}


@pytest.mark.parametrize("name", FRAMES)
def test_a_frame_sent_right_after_both_buses_open_arrives_whole(pair, name):
    a, b = pair(), pair()
    a.send(FRAMES[name])
    _same(FRAMES[name], b.recv(2.0))
    b.send(FRAMES[name])          # and the other way
    _same(FRAMES[name], a.recv(2.0))


def test_a_bus_that_joins_receives_the_next_frame(pair):
    a, b = pair(), pair()
    a.send(FRAMES["standard"])
    _same(FRAMES["standard"], b.recv(2.0))
    c = pair()                      # joins an active channel: the next frame of a reaches it
    a.send(FRAMES["extended"])
    _same(FRAMES["extended"], c.recv(2.0))
    _same(FRAMES["extended"], b.recv(2.0))


def test_frames_arrive_in_order_and_none_twice(pair):
    a, b = pair(), pair()
    for i in range(200):
        a.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=i.to_bytes(2, "little")))
    got = []
    while (m := b.recv(0.5)) is not None:
        got.append(int.from_bytes(m.data, "little"))
    assert got == list(range(200))


def test_receive_times_out_with_none_after_the_timeout(pair):
    pair()                      # a second bus on the channel, sending nothing
    b = pair()
    assert b.recv(0) is None
    t0 = time.monotonic()
    assert b.recv(0.1) is None
    assert time.monotonic() - t0 >= 0.09        # it waited (never returns None early)


def test_own_frames_only_when_asked_for(pair):
    a, b = pair(receive_own_messages=True), pair()
    msg = FRAMES["standard"]
    b.send(msg)
    _same(msg, a.recv(2.0))
    a.send(msg)
    own = a.recv(2.0)
    assert own is not None and own.arbitration_id == msg.arbitration_id and not own.is_rx
    _same(msg, b.recv(2.0))
    assert b.recv(0.05) is None                 # b did not ask for its own


def test_filters_pass_only_matching_frames(pair):
    a, b = pair(), pair()
    b.set_filters([{"can_id": 0x300, "can_mask": 0x7F0, "extended": False}])
    for fid in (0x123, 0x301, 0x7FF, 0x30F):
        a.send(can.Message(arbitration_id=fid, is_extended_id=False, data=b"\x00"))
    got = []
    while (m := b.recv(0.2)) is not None:
        got.append(m.arbitration_id)
    assert got == [0x301, 0x30F]
    b.set_filters(None)
    a.send(FRAMES["standard"])
    _same(FRAMES["standard"], b.recv(2.0))


def test_shutdown_is_idempotent_and_a_closed_bus_refuses_to_send(pair):
    a, b = pair(), pair()
    a.shutdown()
    a.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send(FRAMES["standard"])
    b.send(FRAMES["standard"])        # the other still works, alone on the channel
    assert b.recv(0.05) is None


def test_the_leak_fixture_sees_an_open_bus(request):
    # tests/conftest.py: a bus left open fails the test; here the watch itself is asked
    from tests.conftest import open_buses
    before = open_buses()
    leaks = [_open(k, f"leak-{uuid.uuid4().hex[:6]}") for k in KINDS]
    try:
        grown = {k: n for k, n in open_buses().items() if n > before.get(k, 0)}
        assert set(grown) == {"virtual", "hil-local", "hil-ipc"}, grown
    finally:
        for b in leaks:
            b.shutdown()
    assert open_buses() == before


def test_hil_local_send_fd_delivers_what_sending_the_fd_frame_delivers():
    """LocalBus.send_fd (the in-process node's send) equals send(protocol.fd_frame(...)),
    to every other bus on the channel and to its own when asked, and not after shutdown."""
    from firmware_model import protocol as P
    channel = f"b2b-{uuid.uuid4().hex[:8]}"
    a = can.Bus(interface="hil-local", channel=channel, receive_own_messages=True)
    b, c = (can.Bus(interface="hil-local", channel=channel) for _ in range(2))
    try:
        data = bytes(range(12))
        a.send_fd(0x101, data)
        a.send(P.fd_frame(0x101, data))
        for bus in (a, b, c):
            x, y = bus.recv(0.0), bus.recv(0.0)
            for field in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "is_fd",
                          "bitrate_switch", "error_state_indicator", "is_rx", "channel"):
                assert getattr(x, field) == getattr(y, field), (field, x, y)
            assert bytes(x.data) == data and x.data is not y.data and x.is_rx == (bus is not a)
            assert bus.recv(0.0) is None
        c.shutdown()                       # a bus that leaves gets nothing more; the others still do
        a.send_fd(0x100, b"\x01")
        assert b.recv(0.0).data == bytearray(b"\x01") and a.recv(0.0) is not None and len(c._queue) == 0
        b.shutdown()
        with pytest.raises(can.CanOperationError):
            b.send_fd(0x100, b"\x01")
    finally:
        for bus in (a, b, c):
            bus.shutdown()
