"""The simulation channel of a node running in its own process (``hil node``).

JSON lines over TCP, one request per line, one answer per line:
``{"op": "break_layer", "layer": 3, "when": "max", "at_s": 1.4}`` ->
``{"ok": true, "result": ...}`` or ``{"ok": false, "error": "..."}``.
Ops: the SimPort methods (break_layer, set_temperature, fast_forward, set_noise,
truth) plus ``reset`` (a fresh node with seed, temperature and clock) and ``ping``.
This is the fault insertion unit and the simulator's knowledge; the board protocol
never carries any of it.

Safety (decisions):

* The channel is unauthenticated, so it listens on loopback only; ``allow_remote=True``
  (``hil node --sim-allow-remote-unauthenticated``) is the only way to bind another
  address, and the node says so when it starts.
* Every request is checked before it acts: a known op, only that op's keys, finite
  numbers within range (``SimPort`` and ``_reset_args``). A bad request is answered with
  an error naming the field; nothing is raised in the node, so no request can stop its
  clock or switch off its watchdog.
* Bounded work: a line longer than ``MAX_LINE`` bytes is answered with an error and its
  connection closed (the buffer never grows past it); ``fast_forward`` advances in
  slices and services the node's frames in between.
* No client can stall the node (issue 25: one client sending ``truth`` lines without
  reading took the real-time node from 2,500 sensor frames a second to 5). Requests are
  answered one at a time, each answer written without blocking, and one ``poll`` answers
  requests for at most ``POLL_BUDGET_S`` (at least one): the rest wait in their
  connection's buffer for the next poll, and nothing more is read from a connection
  while it has a whole request waiting. A client's answers wait in an outbox of at most
  ``MAX_OUTBOX`` bytes (its socket's send buffer is ``SEND_BUFFER`` bytes): a client that
  does not read its answers is disconnected when the outbox would grow past it, counted
  in ``dropped_clients`` and said on stderr, long before the node's clock notices. At
  most ``MAX_CLIENTS`` connections are served at once; more are closed as they come.
* No threads: ``poll(timeout)`` accepts, reads and answers whatever is ready, so the
  node's one thread interleaves the channel with its frames and its clock.
"""
from __future__ import annotations

import json
import math
import selectors
import socket
import sys
import time
from collections import deque

from .node import SimRequestError, TEMPERATURE_RANGE_C

#: op -> (the keys it needs, the keys it may take besides)
OPS = {"break_layer": ({"layer"}, {"at_s", "when"}), "set_temperature": ({"temp_c"}, set()),
       "fast_forward": ({"seconds"}, set()), "set_noise": (set(), {"noise_um", "disturbance_um"}),
       "truth": (set(), set()), "reset": (set(), {"seed", "clock", "temperature_c"}), "ping": (set(), set())}
MAX_LINE = 1 << 20      # bytes of one request line
MAX_OUTBOX = 1 << 16    # bytes of answers a client may leave unread beyond its socket's buffer
SEND_BUFFER = 1 << 14   # SO_SNDBUF of a client's socket (the kernel doubles it)
POLL_BUDGET_S = 200e-6  # one poll answers requests for this long (at least one)
MAX_CLIENTS = 64
LOOPBACK = ("127.0.0.1", "::1", "localhost")


def _reset_args(kw: dict) -> dict:
    seed = kw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 63:
        raise SimRequestError(f"seed: expected an integer 0..2**63-1, got {seed!r}")
    clock = kw.get("clock", "lockstep")
    if clock not in ("lockstep", "realtime"):
        raise SimRequestError(f"clock: expected 'lockstep' or 'realtime', got {clock!r}")
    t = kw.get("temperature_c", 22.0)
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or \
            not TEMPERATURE_RANGE_C[0] <= t <= TEMPERATURE_RANGE_C[1]:
        raise SimRequestError(f"temperature_c: expected a finite number {TEMPERATURE_RANGE_C[0]:g}.."
                              f"{TEMPERATURE_RANGE_C[1]:g}, got {t!r}")
    return {"seed": seed, "clock": clock, "temperature_c": float(t)}


class _Client:
    """One connection: the bytes read and not yet answered, the answers not yet sent."""
    __slots__ = ("sock", "name", "inbuf", "outbox", "events")

    def __init__(self, sock: socket.socket, name: str):
        self.sock, self.name = sock, name
        self.inbuf, self.outbox = bytearray(), bytearray()
        self.events = 0

    def has_request(self) -> bool:
        return b"\n" in self.inbuf


class SimServer:
    """Non-blocking JSON-lines server for a ``holder`` with ``.sim()`` -> SimPort and
    ``.reset(seed=, clock=, temperature_c=)``; ``between()`` is called between the slices
    of a long request (the runner services its bus there)."""

    def __init__(self, host: str, port: int, holder, *, allow_remote: bool = False, between=None):
        if host not in LOOPBACK and not allow_remote:
            raise SimRequestError(f"--sim {host}:{port}: the simulation channel is unauthenticated and listens on "
                                  "loopback only (127.0.0.1 or ::1); pass --sim-allow-remote-unauthenticated to "
                                  "listen on another address")
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((host, port))
            self.sock.listen(8)
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        self.server_address = self.sock.getsockname()
        self.holder = holder
        self.between = between
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.sock, selectors.EVENT_READ, None)
        # readable while a request waits unanswered (the runner waits on fileno())
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._woken = False
        self.sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._clients: dict[socket.socket, _Client] = {}
        self._ready: deque[_Client] = deque()     # clients with a whole request waiting, in turn
        self.dropped_clients = 0                  # disconnected for not reading their answers
        self.refused_clients = 0                  # closed on arrival: MAX_CLIENTS were connected

    def fileno(self) -> int:
        """The selector's descriptor: readable when a connection or a request is waiting."""
        return self.sel.fileno()

    def poll(self, timeout: float = 0.0) -> int:
        """Serve what is ready within ``timeout``; returns the number of requests answered
        (at most ``POLL_BUDGET_S`` of them, see the module doc)."""
        for key, mask in self.sel.select(0.0 if self._ready else timeout):
            if key.data is None:
                self._accept()
            elif key.data != "wake":
                c = key.data
                if mask & selectors.EVENT_WRITE:
                    self._flush(c)
                if mask & selectors.EVENT_READ and c.sock in self._clients:
                    self._recv(c)
        n = 0
        t0 = time.perf_counter()
        while self._ready and (n == 0 or time.perf_counter() - t0 < POLL_BUDGET_S):
            c = self._ready.popleft()
            if c.sock not in self._clients:
                continue
            i = c.inbuf.find(b"\n")
            line = bytes(c.inbuf[:i])
            del c.inbuf[:i + 1]
            n += 1
            self._answer(c, self.handle_line(line))
            if c.sock in self._clients:
                if c.has_request():
                    self._ready.append(c)
                self._interest(c)
        self._wake()
        return n

    def _accept(self) -> None:
        try:
            conn, addr = self.sock.accept()
        except OSError:
            return
        if len(self._clients) >= MAX_CLIENTS:
            self.refused_clients += 1
            conn.close()
            return
        conn.setblocking(False)
        try:
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
        except OSError:
            pass
        c = _Client(conn, f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) else str(addr))
        self._clients[conn] = c
        self._interest(c)

    def _recv(self, c: _Client) -> None:
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._close(c)
            return
        c.inbuf += data
        if c.has_request():
            self._ready.append(c)
        elif len(c.inbuf) > MAX_LINE:
            self._answer(c, {"ok": False, "error": f"request line longer than {MAX_LINE} bytes; connection closed"})
            self._flush(c)
            self._close(c)
            return
        self._interest(c)

    def _interest(self, c: _Client) -> None:
        """Read only while no whole request waits; watch for writing while answers wait."""
        ev = (0 if c.has_request() else selectors.EVENT_READ) | (selectors.EVENT_WRITE if c.outbox else 0)
        if ev == c.events:
            return
        if c.events and ev:
            self.sel.modify(c.sock, ev, c)
        elif ev:
            self.sel.register(c.sock, ev, c)
        else:
            self.sel.unregister(c.sock)
        c.events = ev

    def _wake(self) -> None:
        """The wake socket readable exactly while a request waits unanswered."""
        if self._ready and not self._woken:
            try:
                self._wake_w.send(b"w")
                self._woken = True
            except OSError:
                pass
        elif not self._ready and self._woken:
            try:
                while self._wake_r.recv(64):
                    pass
            except OSError:
                pass
            self._woken = False

    def handle_line(self, line: bytes) -> dict:
        """One request line -> its answer (never raises)."""
        try:
            req = json.loads(line)
            if not isinstance(req, dict):
                raise SimRequestError("expected a JSON object with an 'op'")
            op = req.pop("op", None)
            if not isinstance(op, str) or op not in OPS:
                raise SimRequestError(f"op: expected one of {sorted(OPS)}, got {op!r}")
            need, may = OPS[op]
            extra = sorted(set(req) - need - may)
            if extra:
                raise SimRequestError(f"{op}: unknown key(s) {extra}; expected some of {sorted(need | may)}")
            missing = sorted(need - set(req))
            if missing:
                raise SimRequestError(f"{op}: {', '.join(missing)}: required")
            result = self.dispatch(op, req)
            json.dumps(result, allow_nan=False)   # an answer is always valid JSON
            return {"ok": True, "result": result}
        except Exception as e:  # answer every request; the node keeps running
            return {"ok": False, "error": f"{type(e).__name__}: {e}"}

    def dispatch(self, op: str, kw: dict):
        if op == "ping":
            return "pong"
        if op == "reset":
            self.holder.reset(**_reset_args(kw))
            return None
        sim = self.holder.sim()
        if op == "fast_forward":
            return sim.fast_forward(kw.get("seconds"), between=self.between)
        if op == "truth":   # the channel's own counts beside the node's
            return {**sim.truth(), "sim_channel": {"dropped_clients": getattr(self, "dropped_clients", 0),
                                                   "refused_clients": getattr(self, "refused_clients", 0)}}
        return getattr(sim, op)(**kw)

    def _answer(self, c: _Client, ans: dict) -> None:
        """Queue the answer and send what the socket takes now, never waiting: a client
        whose unread answers outgrow ``MAX_OUTBOX`` is disconnected."""
        data = (json.dumps(ans, allow_nan=False) + "\n").encode()
        if len(c.outbox) + len(data) > MAX_OUTBOX:
            self.dropped_clients += 1
            print(f"hil node: simulation channel: disconnected {c.name}: it left {len(c.outbox)} bytes of answers "
                  f"unread (more than {MAX_OUTBOX}); a client must read each answer", file=sys.stderr, flush=True)
            self._close(c)
            return
        c.outbox += data
        self._flush(c)

    def _flush(self, c: _Client) -> None:
        while c.outbox:
            try:
                sent = c.sock.send(c.outbox)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._close(c)
                return
            del c.outbox[:sent]
        if c.sock in self._clients:
            self._interest(c)

    def _close(self, c: _Client) -> None:
        if self._clients.pop(c.sock, None) is None:
            return
        if c.events:
            try:
                self.sel.unregister(c.sock)
            except (KeyError, ValueError):
                pass
        c.events = 0
        c.sock.close()

    def close(self) -> None:
        for c in list(self._clients.values()):
            self._close(c)
        for s in (self.sock, self._wake_r):
            try:
                self.sel.unregister(s)
            except (KeyError, ValueError):
                pass
        self.sock.close()
        self._wake_r.close()
        self._wake_w.close()
        self.sel.close()
