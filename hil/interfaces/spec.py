"""Open a python-can bus from a ``--bus`` spec.

Specs: ``hil-local`` (in process, the default on the lock-step clock), ``hil-ipc``
(between processes of this machine, the default on the real-time clock), ``virtual``
(python-can's in-process virtual bus), each with an optional ``:NAME``; ``socketcan:vcan0``,
or any python-can ``interface:channel``. A bare ``hil-local``, ``hil-ipc`` or ``virtual``
gets a channel name of its own, so parallel runs do not hear each other.
Every bus is opened CAN FD with ``ignore_config=True``, so a bench never picks up
``~/can.conf`` or CAN_* environment variables by accident.
"""
from __future__ import annotations

import uuid
from dataclasses import dataclass

import can

from hil.errors import BusOpenError, ConfigError

VCAN_HINT = ("create it with: sudo modprobe vcan && sudo ip link add dev {ch} type vcan && "
             "sudo ip link set {ch} mtu 72 up   (mtu 72 = CAN FD)")


@dataclass(frozen=True)
class BusSpec:
    interface: str
    channel: str

    def __str__(self) -> str:
        return f"{self.interface}:{self.channel}"

    @property
    def is_virtual(self) -> bool:
        """In-process only (python-can's virtual bus or hil-local): no other process hears it."""
        return self.interface in ("virtual", "hil-local")


PRIVATE = ("virtual", "hil-local", "hil-ipc")


def default_bus(clock: str) -> str:
    """The bus of a run that names none: in process on the lock-step clock, between
    processes on the real-time clock (the node runs in a process of its own)."""
    return "hil-ipc" if clock == "realtime" else "hil-local"


def parse_bus(spec: str, *, private_virtual: bool = True) -> BusSpec:
    """A bare ``virtual``, ``hil-local`` or ``hil-ipc`` gets a private channel name (so
    parallel runs do not hear each other) unless ``private_virtual`` is False."""
    if not spec or not isinstance(spec, str):
        raise ConfigError(f"--bus: expected 'hil-local', 'hil-ipc', 'virtual', 'socketcan:vcan0' or "
                          f"'interface:channel', got {spec!r}")
    if spec in PRIVATE:
        return BusSpec(spec, f"piezo-hil-{uuid.uuid4().hex[:8]}" if private_virtual else "piezo-hil")
    if ":" not in spec:
        interfaces = sorted(can.interfaces.VALID_INTERFACES)
        raise ConfigError(f"--bus: expected 'interface:channel' (e.g. socketcan:vcan0), got {spec!r}; "
                          f"known interfaces: {', '.join(interfaces)}")
    iface, channel = spec.split(":", 1)
    if iface not in can.interfaces.VALID_INTERFACES:
        raise ConfigError(f"--bus: unknown python-can interface '{iface}'; expected one of "
                          f"{', '.join(sorted(can.interfaces.VALID_INTERFACES))}")
    if not channel:
        raise ConfigError(f"--bus: expected a channel after '{iface}:'")
    return BusSpec(iface, channel)


def open_bus(spec: BusSpec | str, **kwargs) -> can.BusABC:
    """Open the bus (CAN FD). Raises BusOpenError naming the interface, the channel and
    what to install or run."""
    if isinstance(spec, str):
        spec = parse_bus(spec)
    try:
        return can.Bus(interface=spec.interface, channel=spec.channel, fd=True, ignore_config=True, **kwargs)
    except ImportError as e:
        raise BusOpenError(f"cannot open {spec}: the python-can back-end '{spec.interface}' needs a package "
                           f"that is not installed ({e}); install it with pip") from e
    except (OSError, can.CanError, ValueError) as e:
        hint = ""
        if spec.interface == "socketcan":
            hint = "; is the interface there and up? " + VCAN_HINT.format(ch=spec.channel)
            if "Address family not supported" in str(e) or getattr(e, "errno", None) == 97:
                hint = ("; this kernel has no SocketCAN (AF_CAN). Use --bus virtual, or a machine/VM with "
                        "the can, can_raw and vcan modules")
        raise BusOpenError(f"cannot open {spec.interface} channel '{spec.channel}': {e}{hint}") from e
