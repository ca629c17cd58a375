"""``hil node``: the virtual node as its own process, on any bus."""
from __future__ import annotations

import os
import signal
import sys
import threading

from ..bus import open_bus, parse_bus
from ..errors import ConfigError, HilError


class NodeHolder:
    """Owns the bus and the current VirtualNode; ``reset`` builds a fresh one."""

    def __init__(self, bus, *, seed: int, clock: str, temperature_c: float):
        self.bus = bus
        self.lock = threading.Lock()
        self.node = None
        self.rt = None
        self.reset(seed=seed, clock=clock, temperature_c=temperature_c)

    def reset(self, *, seed: int = 0, clock: str = "lockstep", temperature_c: float = 22.0) -> None:
        from firmware_model.node import RealtimeClock, VirtualNode
        with self.lock:
            if self.rt is not None:
                self.rt.stop()
                self.rt = None
            self.node = VirtualNode(self.bus, seed=seed, clock=clock, temperature_c=temperature_c)
            if clock == "realtime":
                self.rt = RealtimeClock(self.node)
            self.node.boot()
            if self.rt is not None:
                self.rt.start()

    def sim(self):
        return self.node.sim()


def add_parser(sub) -> None:
    p = sub.add_parser("node", help="run the virtual node as its own process (for real buses and real time)")
    p.add_argument("--bus", default=os.environ.get("HIL_BUS", "virtual"),
                   help="socketcan:vcan0 or any python-can interface:channel (env HIL_BUS)")
    p.add_argument("--sim", default="127.0.0.1:47800", help="HOST:PORT of the simulation channel (default "
                                                             "127.0.0.1:47800; loopback only)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clock", default="lockstep", choices=("lockstep", "realtime"))
    p.add_argument("--temperature", type=float, default=22.0)
    p.set_defaults(func=main)


def main(args) -> int:
    from firmware_model.simserver import SimServer
    host, _, port = args.sim.rpartition(":")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"--sim: expected HOST:PORT with a port 0-65535 (0: any free port), got {args.sim!r}")
    host = host or "127.0.0.1"
    spec = parse_bus(args.bus, private_virtual=False)
    if spec.is_virtual:
        print("hil node: note: python-can's virtual bus exists only inside this process, so no bench in another "
              "process can reach this node; for a node of its own use --bus socketcan:vcan0 (or a real adapter)",
              file=sys.stderr)
    bus = open_bus(spec)
    try:
        holder = NodeHolder(bus, seed=args.seed, clock=args.clock, temperature_c=args.temperature)
        server = SimServer(host, int(port), holder).start()
    except OSError as e:     # the port is taken (another hil node?) or the host is not ours
        bus.shutdown()
        raise HilError(f"--sim {args.sim}: cannot listen for the simulation channel: {e.strerror or e}; is another "
                       "'hil node' running? Pick another port (--sim 127.0.0.1:0 takes a free one)") from None
    except BaseException:
        bus.shutdown()
        raise
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    print(f"hil node: on {spec}, simulation channel {host}:{server.server_address[1]}, clock {args.clock}",
          flush=True)
    try:
        while not stop.is_set():
            with holder.lock:
                realtime = holder.rt is not None
            if realtime:            # real time: the node's own threads read the bus and tick
                stop.wait(0.2)
                continue
            msg = bus.recv(0.2)
            if msg is None:
                continue
            with holder.lock:       # the node *now*: a reset may have replaced it during recv
                holder.node.handle(msg)   # lock-step: advances one sample and answers
    except KeyboardInterrupt:
        pass
    finally:
        server.shutdown()
        if holder.rt is not None:
            holder.rt.stop()
        bus.shutdown()
    print("hil node: stopped", file=sys.stderr)
    return 0
