"""The simulation channel of a node running in its own process (``hil node``).

JSON lines over TCP on loopback, one request per line, one answer per line:
``{"op": "break_layer", "layer": 3, "when": "max", "at_s": 1.4}`` ->
``{"ok": true, "result": ...}`` or ``{"ok": false, "error": "..."}``.
Ops: the SimPort methods (break_layer, set_temperature, fast_forward, set_noise,
truth) plus ``reset`` (a fresh node with seed, temperature and clock) and ``ping``.
This is the fault insertion unit and the simulator's knowledge; the board protocol
never carries any of it.
"""
from __future__ import annotations

import json
import socketserver
import threading

OPS = ("break_layer", "set_temperature", "fast_forward", "set_noise", "truth", "reset", "ping")


class _Handler(socketserver.StreamRequestHandler):
    def handle(self):
        for line in self.rfile:
            try:
                req = json.loads(line)
                op = req.pop("op")
                if op not in OPS:
                    raise ValueError(f"op: expected one of {OPS}, got {op!r}")
                result = self.server.dispatch(op, req)
                ans = {"ok": True, "result": result}
            except Exception as e:  # answer every request; the node keeps running
                ans = {"ok": False, "error": f"{type(e).__name__}: {e}"}
            self.wfile.write((json.dumps(ans) + "\n").encode())
            self.wfile.flush()


class SimServer(socketserver.ThreadingTCPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, host: str, port: int, holder):
        """``holder`` has ``.sim()`` -> SimPort and ``.reset(**kw)``."""
        super().__init__((host, port), _Handler)
        self.holder = holder
        self.thread = threading.Thread(target=self.serve_forever, daemon=True, name="sim-server")

    def dispatch(self, op: str, kw: dict):
        if op == "ping":
            return "pong"
        if op == "reset":
            self.holder.reset(**kw)
            return None
        return getattr(self.holder.sim(), op)(**kw)

    def start(self) -> "SimServer":
        self.thread.start()
        return self
