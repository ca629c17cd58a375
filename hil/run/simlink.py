"""The bench's side of the simulation channel: fault injection and ground truth.

``TcpSim`` talks to a ``hil node`` process over its TCP simulation channel; an in-process
node (hil.run.nodes.InProcessNode) offers the same calls directly. The loop never sends
any of this over the board protocol.
"""
from __future__ import annotations

import json
import socket

from hil.errors import BusTimeoutError, HilError


class TcpSim:
    def __init__(self, address: str, timeout: float = 30.0):
        from hil.run.settings import sim_address
        host, port = sim_address(address)
        try:
            self.sock = socket.create_connection((host, port), timeout=timeout)
        except OSError as e:
            raise HilError(f"cannot reach the node's simulation channel at {address}: {e}; "
                           f"is 'hil node --sim {address}' running?") from e
        self.file = self.sock.makefile("rwb")

    def _call(self, op: str, **kw):
        self.file.write((json.dumps({"op": op, **kw}) + "\n").encode())
        self.file.flush()
        line = self.file.readline()
        if not line:
            raise BusTimeoutError(f"simulation channel closed while waiting for '{op}'")
        ans = json.loads(line)
        if not ans["ok"]:
            raise HilError(f"node simulation channel: {op}: {ans['error']}")
        return ans["result"]

    def reset(self, **kw):
        return self._call("reset", **kw)

    def break_layer(self, layer: int, *, at_s=None, when: str = "now"):
        return self._call("break_layer", layer=layer, at_s=at_s, when=when)

    def set_temperature(self, temp_c: float):
        return self._call("set_temperature", temp_c=temp_c)

    def fast_forward(self, seconds: float):
        return self._call("fast_forward", seconds=seconds)

    def set_noise(self, noise_um=None, disturbance_um=None):
        return self._call("set_noise", noise_um=noise_um, disturbance_um=disturbance_um)

    def truth(self) -> dict:
        return self._call("truth")

    def close(self) -> None:
        try:
            self.file.close()
            self.sock.close()
        except OSError:
            pass
