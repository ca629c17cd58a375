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
* No threads: ``poll(timeout)`` accepts, reads and answers whatever is ready, so the
  node's one thread interleaves the channel with its frames and its clock.
"""
from __future__ import annotations

import json
import math
import selectors
import socket

from .node import SimRequestError, TEMPERATURE_RANGE_C

OPS = {"break_layer": {"layer", "at_s", "when"}, "set_temperature": {"temp_c"}, "fast_forward": {"seconds"},
       "set_noise": {"noise_um", "disturbance_um"}, "truth": set(), "reset": {"seed", "clock", "temperature_c"},
       "ping": set()}
MAX_LINE = 1 << 20   # bytes of one request line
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
        self._buf: dict[socket.socket, bytearray] = {}

    def fileno(self) -> int:
        """The selector's descriptor: readable when a connection or a request is waiting."""
        return self.sel.fileno()

    def poll(self, timeout: float = 0.0) -> int:
        """Serve what is ready within ``timeout``; returns the number of requests answered."""
        n = 0
        for key, _ in self.sel.select(timeout):
            if key.data is None:
                try:
                    conn, _addr = self.sock.accept()
                except OSError:
                    continue
                conn.setblocking(False)
                self._buf[conn] = bytearray()
                self.sel.register(conn, selectors.EVENT_READ, "conn")
                continue
            n += self._read(key.fileobj)
        return n

    def _read(self, conn: socket.socket) -> int:
        try:
            data = conn.recv(65536)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:
            data = b""
        if not data:
            self._close(conn)
            return 0
        buf = self._buf[conn]
        buf += data
        n = 0
        while True:
            i = buf.find(b"\n")
            if i < 0:
                break
            line = bytes(buf[:i])
            del buf[:i + 1]
            self._answer(conn, self.handle_line(line))
            n += 1
        if len(buf) > MAX_LINE:
            self._answer(conn, {"ok": False, "error": f"request line longer than {MAX_LINE} bytes; connection closed"})
            self._close(conn)
        return n

    def handle_line(self, line: bytes) -> dict:
        """One request line -> its answer (never raises)."""
        try:
            req = json.loads(line)
            if not isinstance(req, dict):
                raise SimRequestError("expected a JSON object with an 'op'")
            op = req.pop("op", None)
            if op not in OPS:
                raise SimRequestError(f"op: expected one of {sorted(OPS)}, got {op!r}")
            extra = sorted(set(req) - OPS[op])
            if extra:
                raise SimRequestError(f"{op}: unknown key(s) {extra}; expected some of {sorted(OPS[op])}")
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
        return getattr(sim, op)(**kw)

    def _answer(self, conn: socket.socket, ans: dict) -> None:
        try:
            conn.settimeout(0.5)   # a client that does not read cannot hold the node
            conn.sendall((json.dumps(ans, allow_nan=False) + "\n").encode())
            conn.setblocking(False)
        except (OSError, ValueError):
            self._close(conn)

    def _close(self, conn: socket.socket) -> None:
        try:
            self.sel.unregister(conn)
        except (KeyError, ValueError):
            pass
        self._buf.pop(conn, None)
        conn.close()

    def close(self) -> None:
        for conn in list(self._buf):
            self._close(conn)
        try:
            self.sel.unregister(self.sock)
        except (KeyError, ValueError):
            pass
        self.sock.close()
        self.sel.close()
