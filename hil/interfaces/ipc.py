"""``hil-ipc``: a python-can bus between the processes of one machine, without root,
kernel modules or a network.

Every bus on channel NAME binds one UDP socket on the loopback interface and announces
its port as a file in the channel's folder (``$XDG_RUNTIME_DIR/hil-ipc/NAME`` or
``/tmp/hil-ipc-<uid>/NAME``, mode 0700); sending a frame is one ``sendto`` to each other
participant's port, so every participant receives every frame but its own, as on a CAN
bus (python-can's tools can join: ``python -m can.logger -i hil-ipc -c NAME``). The
kernel keeps datagram boundaries and wakes a blocked receiver, so a waiting bench sleeps
instead of spinning.

Why UDP on loopback and not Unix datagram sockets, which cost about half as much per
frame: a Unix datagram socket queues at most ``net.unix.max_dgram_qlen`` datagrams (10 on
these machines, and changing it needs root), so a receiver that is busy for 4 ms (ten
samples) loses frames; that is what the first real-time runs over it showed (readings
lost after the bench's one-off garbage collection). A UDP socket queues up to its
receive buffer (about 300 frames here with the default 208 KiB).

Why not python-can's ``udp_multicast``: measured here (benchmarks/bench_transport.py) it
costs more per frame (msgpack encoding, IPv6 multicast through the network stack) and
every process receives its own frames back and must filter them; a real-time run over
it missed 631 of 10^4 samples (issue 12).

Frame encoding: ``<d I B B`` (timestamp, arbitration id, flags, dlc) then the data. The
participants are the ``<pid>-<port>.udp`` files of the folder. A bus that joins or leaves
the channel announces it by writing a new value into the channel's ``.generation`` file
(8 bytes, mapped into every participant's memory); every send compares it with the value
the sender last read (a memory read, no system call) and re-reads the folder when it
changed, so a bus is sent to from the first frame after it has opened (issue 23: python-
can's back-to-back tests lost the first frames when only the folder's mtime, looked at
every ``REFRESH_S``, told). The folder is also re-read when its mtime changes (one
``stat`` at most every ``REFRESH_S`` = 50 ms: a ``stat`` took up to 22 µs at p99 here, too
much for every frame) and at once when a frame arrives from a port not yet known; a file
whose process is gone (a killed participant, which announced nothing) is removed when
the folder is read. A receiver whose queue is full loses the frame, as a CAN controller
with a full receive buffer does.
"""
from __future__ import annotations

import errno
import mmap
import os
import socket
import struct
import tempfile
import time
from pathlib import Path

import can
from can import BusABC, CanInitializationError, CanOperationError

from firmware_model.protocol import Frame
from firmware_model.rt import pid_alive

_HEAD = struct.Struct("<dIBB")
REFRESH_S = 0.05
_OPEN: dict = {}        # id(bus) -> channel of every bus open in this process (open_channels)
_EXT, _RTR, _ERR, _FD, _BRS, _ESI = 1, 2, 4, 8, 16, 32


def channel_dir(channel: str) -> Path:
    """The folder of channel ``channel`` (created private to this user)."""
    if not channel or "/" in channel or channel in (".", ".."):
        raise ValueError(f"hil-ipc channel: expected a plain name, got {channel!r}")
    base = os.environ.get("XDG_RUNTIME_DIR")
    root = Path(base) / "hil-ipc" if base and os.path.isdir(base) else Path(tempfile.gettempdir()) / f"hil-ipc-{os.getuid()}"
    d = root / channel
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    return d


def _generation(folder: Path) -> mmap.mmap:
    """The channel's generation counter (8 bytes of ``.generation``), mapped."""
    fd = os.open(folder / ".generation", os.O_RDWR | os.O_CREAT, 0o600)
    try:
        if os.fstat(fd).st_size < 8:
            os.ftruncate(fd, 8)     # two buses creating it at once both make it 8 bytes of 0
        return mmap.mmap(fd, 8)
    finally:
        os.close(fd)


def _announce(gen: mmap.mmap) -> None:
    """A new generation: every participant re-reads the folder before its next send (the
    value only has to differ from every one read before: the clock's nanoseconds and pid)."""
    struct.pack_into("<Q", gen, 0, (time.monotonic_ns() ^ (os.getpid() << 40)) & 0xFFFFFFFFFFFFFFFF)


def encode(msg: can.Message, timestamp: float | None = None) -> bytes:
    """The datagram of ``msg`` (with ``timestamp`` instead of its own, if given)."""
    flags = ((_EXT if msg.is_extended_id else 0) | (_RTR if msg.is_remote_frame else 0)
             | (_ERR if msg.is_error_frame else 0) | (_FD if msg.is_fd else 0)
             | (_BRS if msg.bitrate_switch else 0) | (_ESI if msg.error_state_indicator else 0))
    ts = msg.timestamp if timestamp is None else timestamp
    return _HEAD.pack(ts, msg.arbitration_id, flags, msg.dlc) + bytes(msg.data)


def decode(raw: bytes, channel) -> Frame:
    ts, arb, flags, dlc = _HEAD.unpack_from(raw)
    new = object.__new__(Frame)
    new.timestamp = ts
    new.arbitration_id = arb
    new.is_extended_id = bool(flags & _EXT)
    new.is_remote_frame = bool(flags & _RTR)
    new.is_error_frame = bool(flags & _ERR)
    new.channel = channel
    new.dlc = dlc
    new.data = bytearray(raw[_HEAD.size:])
    new.is_fd = bool(flags & _FD)
    new.is_rx = True
    new.bitrate_switch = bool(flags & _BRS)
    new.error_state_indicator = bool(flags & _ESI)
    return new


class IpcBus(BusABC):
    """See the module doc."""

    def __init__(self, channel: str = "hil-ipc", *, receive_own_messages: bool = False,
                 preserve_timestamps: bool = False, rx_buffer: int = 1 << 20, **kwargs) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_id = channel
        self.channel_info = f"hil-ipc channel {channel}"
        self.receive_own_messages = receive_own_messages
        self.preserve_timestamps = preserve_timestamps
        self.overflows = 0
        try:
            self._dir = channel_dir(channel)
        except (OSError, ValueError) as e:
            raise CanInitializationError(f"hil-ipc: cannot use channel {channel!r}: {e}") from e
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rx_buffer)
            self._sock.bind(("127.0.0.1", 0))
        except OSError as e:
            self._sock.close()
            raise CanInitializationError(f"hil-ipc: cannot bind a loopback UDP socket: {e}") from e
        self._sock.setblocking(False)
        self.port = self._sock.getsockname()[1]
        self._path = self._dir / f"{os.getpid()}-{self.port}.udp"
        try:
            self._path.touch()
        except OSError as e:
            self._sock.close()
            raise CanInitializationError(f"hil-ipc: cannot announce {self._path}: {e}") from e
        self._own: list[Frame] = []
        self._peers: list = []
        self._known: set = set()
        self._mtime = -1
        self._next_refresh = 0.0
        try:
            self._gen = _generation(self._dir)
        except (OSError, ValueError) as e:
            self._sock.close()
            self._path.unlink(missing_ok=True)
            raise CanInitializationError(f"hil-ipc: cannot map {self._dir / '.generation'}: {e}") from e
        _announce(self._gen)
        self._seen = self._gen[:8]
        self._open = True
        _OPEN[id(self)] = channel
        self._refresh()

    def fileno(self) -> int:
        return self._sock.fileno()

    def _refresh(self) -> None:
        gen = self._gen[:8]
        joined = gen != self._seen          # a bus joined or left since the folder was read
        now = time.monotonic()
        if not joined and now < self._next_refresh:
            return
        self._seen = gen
        self._next_refresh = now + REFRESH_S
        st = os.stat(self._dir).st_mtime_ns
        if joined or st != self._mtime:
            self._mtime = st
            peers = []
            for p in self._dir.glob("*.udp"):
                if p == self._path:
                    continue
                pid, _, port = p.stem.partition("-")
                if not (pid.isdigit() and port.isdigit()):
                    continue
                if not pid_alive(int(pid)):
                    try:
                        p.unlink()        # a participant that was killed
                    except OSError:
                        pass
                    continue
                peers.append(("127.0.0.1", int(port)))
            self._peers = peers
            self._known = {p[1] for p in peers}

    def _check_if_open(self) -> None:
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        raw = encode(msg, None if self.preserve_timestamps else time.time())
        try:
            self._refresh()
        except OSError as e:
            raise CanOperationError(f"hil-ipc: channel folder {self._dir} is gone: {e}") from e
        sendto = self._sock.sendto
        for peer in self._peers:
            try:
                sendto(raw, peer)
            except (BlockingIOError, ConnectionRefusedError):
                self.overflows += 1          # that receiver is full or gone: the frame is lost for it
            except OSError as e:
                if e.errno in (errno.ENOBUFS, errno.EAGAIN):
                    self.overflows += 1
                else:
                    raise CanOperationError(f"hil-ipc: send to {peer} failed: {e}") from e
        if self.receive_own_messages:
            own = decode(raw, self.channel_id)
            own.is_rx = False
            self._own.append(own)

    def _recv_internal(self, timeout: float | None):
        self._check_if_open()
        if self._own:
            return self._own.pop(0), False
        sock = self._sock
        try:
            raw, addr = sock.recvfrom(65536)
            if addr[1] not in self._known:
                self._next_refresh = 0.0
            return decode(raw, self.channel_id), False
        except (BlockingIOError, ConnectionRefusedError):
            pass
        if timeout is not None and timeout <= 0:
            return None, False
        import select
        try:
            ready, _, _ = select.select([sock], [], [], timeout)
        except (OSError, ValueError) as e:
            if not self._open:
                return None, False
            raise CanOperationError(f"hil-ipc: receive failed: {e}") from e
        if not ready:
            return None, False
        try:
            raw, addr = sock.recvfrom(65536)
            if addr[1] not in self._known:
                self._next_refresh = 0.0
            return decode(raw, self.channel_id), False
        except (BlockingIOError, ConnectionRefusedError):
            return None, False

    def recv(self, timeout: float | None = None):
        """BusABC.recv; without filters a waiting frame is returned directly."""
        if self._filters is None and self._open and not self._own:
            try:
                raw, addr = self._sock.recvfrom(65536)
                if addr[1] not in self._known and addr[1] != self.port:
                    self._next_refresh = 0.0     # someone new is talking: read the folder again
                return decode(raw, self.channel_id)
            except BlockingIOError:
                if timeout is not None and timeout <= 0:
                    return None
            except ConnectionRefusedError:   # a port we sent to was closed: not our receive queue
                pass
        return super().recv(timeout)

    def shutdown(self) -> None:
        super().shutdown()
        if self._open:
            self._open = False
            _OPEN.pop(id(self), None)
            self._sock.close()
            try:
                self._path.unlink()
            except OSError:
                pass
            _announce(self._gen)       # the others stop sending to this port
            self._gen.close()

    @staticmethod
    def _detect_available_configs():
        base = os.environ.get("XDG_RUNTIME_DIR")
        root = Path(base) / "hil-ipc" if base and os.path.isdir(base) else Path(tempfile.gettempdir()) / f"hil-ipc-{os.getuid()}"
        names = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        return [{"interface": "hil-ipc", "channel": n} for n in names]


def open_channels() -> dict[str, int]:
    """Channel name -> hil-ipc buses open on it in this process (tests: nothing left open)."""
    out: dict[str, int] = {}
    for ch in list(_OPEN.values()):
        out[ch] = out.get(ch, 0) + 1
    return out
