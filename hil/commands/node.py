"""``hil node``: the virtual node as its own process, on any bus.

One thread serves the frames, the node's sample clock and the simulation channel
(``firmware_model.runner``). ``hil run --realtime`` starts this command itself; on a
real or virtual SocketCAN bus a user starts it by hand next to ``hil run --node external``.
"""
from __future__ import annotations

import os
import signal
import sys

from hil.interfaces.spec import open_bus, parse_bus
from hil.errors import ConfigError, HilError


def add_parser(sub) -> None:
    p = sub.add_parser("node", help="run the virtual node as its own process (for real buses and real time)",
                       description="The virtual amplifier/sensor node as its own process: it answers the frames of "
                                   "the DBC on --bus (lock-step: one sample per command; real time: its own 2.5 kHz "
                                   "clock) and serves the simulation channel (fault injection, ground truth) on "
                                   "--sim. Stop it with Ctrl-C or SIGTERM.")
    p.add_argument("--bus", default=os.environ.get("HIL_BUS", "virtual"),
                   help="socketcan:vcan0, hil-ipc:NAME or any python-can interface:channel (env HIL_BUS)")
    p.add_argument("--sim", default="127.0.0.1:47800",
                   help="HOST:PORT of the simulation channel (default 127.0.0.1:47800; port 0 takes a free one). "
                        "Loopback only unless --sim-allow-remote-unauthenticated")
    p.add_argument("--sim-allow-remote-unauthenticated", action="store_true",
                   help="let the simulation channel listen on a non-loopback address; it has no authentication, so "
                        "anyone who reaches the port can break layers and read the ground truth")
    p.add_argument("--seed", type=int, default=0, help="seed of the node's noise and disturbance (default 0; the "
                                                        "bench's 'reset' request sets it per run)")
    p.add_argument("--clock", default="lockstep", choices=("lockstep", "realtime"),
                   help="lockstep (default: one sample per BENCH_CMD) or realtime (2.5 kHz of its own)")
    p.add_argument("--temperature", type=float, default=22.0, help="chamber temperature at start, °C (default 22)")
    p.add_argument("--rt-priority", type=int, default=None, metavar="PRIO",
                   help="real time: run under SCHED_FIFO at this priority where permitted (default: normal "
                        "scheduling)")
    p.add_argument("--cpu", type=int, default=None, help="pin the process to this CPU")
    p.add_argument("--firmware", default=None, choices=("c", "python"),
                   help="the node's firmware: c (firmware_model/firmware; the default where it is built) or python")
    p.add_argument("--spin-us", type=float, default=300.0,
                   help="real time: poll (instead of sleeping) this long before each sample instant (default 300)")
    p.add_argument("--die-with-parent", action="store_true",
                   help="end when the process that started this one ends (hil run --realtime starts it so)")
    p.set_defaults(func=main)


def main(args) -> int:
    from firmware_model.node import SimRequestError
    from firmware_model.rt import Hygiene, die_with_parent
    from firmware_model.runner import NodeRunner
    from firmware_model.simserver import SimServer
    if args.die_with_parent:
        die_with_parent()
    host, _, port = args.sim.rpartition(":")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"--sim: expected HOST:PORT with a port 0-65535 (0: any free port), got {args.sim!r}")
    host = (host or "127.0.0.1").strip("[]")
    spec = parse_bus(args.bus, private_virtual=False)
    if spec.is_virtual:
        print("hil node: note: python-can's virtual bus exists only inside this process, so no bench in another "
              "process can reach this node; for a node of its own use --bus socketcan:vcan0, hil-ipc:NAME (this "
              "machine) or a real adapter", file=sys.stderr)
    hyg = Hygiene(fifo=args.rt_priority is not None, priority=args.rt_priority or 50,
                  cpus=None if args.cpu is None else [args.cpu], gc_off=args.clock == "realtime")
    bus = open_bus(spec)
    try:
        from firmware_model import c_firmware_missing
        if args.firmware == "c" and c_firmware_missing():
            raise ConfigError(f"--firmware c: {c_firmware_missing()}; or run --firmware python")
        if not 0 <= args.spin_us <= 400:
            raise ConfigError(f"--spin-us: expected 0-400 µs (a sample period is 400 µs), got {args.spin_us:g}")
        runner = NodeRunner(bus, seed=args.seed, clock=args.clock, temperature_c=args.temperature,
                            hygiene=hyg.apply(), spin_s=args.spin_us * 1e-6, firmware=args.firmware)
        runner.server = SimServer(host, int(port), runner, allow_remote=args.sim_allow_remote_unauthenticated,
                                  between=runner._drain)
    except SimRequestError as e:
        bus.shutdown()
        raise ConfigError(str(e)) from None
    except OSError as e:     # the port is taken (another hil node?) or the host is not ours
        bus.shutdown()
        raise HilError(f"--sim {args.sim}: cannot listen for the simulation channel: {e.strerror or e}; is another "
                       "'hil node' running? Pick another port (--sim 127.0.0.1:0 takes a free one)") from None
    except BaseException:
        bus.shutdown()
        raise
    signal.signal(signal.SIGTERM, lambda *a: runner.stop())
    addr = runner.server.server_address
    if args.sim_allow_remote_unauthenticated:
        print(f"hil node: warning: the simulation channel on {addr[0]}:{addr[1]} has no authentication",
              file=sys.stderr)
    print(f"hil node: on {spec}, simulation channel {addr[0]}:{addr[1]}, clock {args.clock}, "
          f"{hyg.report.get('sched')}", flush=True)
    try:
        runner.run()
    except KeyboardInterrupt:
        pass
    finally:
        runner.server.close()
        hyg.release()
        bus.shutdown()
    print("hil node: stopped", file=sys.stderr)
    return 0
