"""Where the node lives during a run; the bench reaches it only through frames (and the
simulation channel, for fault injection and scoring).

* ``InProcessNode``: a VirtualNode on its own bus object in this process, pumped by the
  lock-step loop after each command (the default on the lock-step clock, on ``hil-local``).
* ``NodeProcess``: ``hil node`` as a child process that the run starts and stops itself
  (the default on the real-time clock, on ``hil-ipc``, and for ``--bus socketcan:...``
  with ``--realtime``). It dies with the bench: the kernel sends it SIGTERM if the bench
  process dies (Linux), and ``close()`` stops it on every exit of the run, Ctrl-C and
  failures included.
* ``ExternalNode`` (``--node external``): started by the user (a ``hil node`` process, or a
  real board); the bench connects to its simulation channel if it has one
  (``hil.run.simlink.TcpSim``).

Each gives the run ``sim`` (the simulation channel, or None), ``pump`` (None but for the
node in this process) and ``close()`` -> what the node's process said on stderr.
"""
from __future__ import annotations

import os
import selectors
import subprocess
import sys
import time

from firmware_model.rt import PARENT_ENV, stop_process

from hil.interfaces.spec import BusSpec, open_bus
from hil.errors import HilError
from hil.run.simlink import TcpSim


class InProcessNode:
    """A VirtualNode on its own bus object in this process (lock-step)."""

    def __init__(self, spec: BusSpec, *, seed: int, temperature_c: float, plant: dict | None = None,
                 firmware: str | None = None):
        from firmware_model.node import node_class
        from firmware_model.params import NodeConfig
        from hil.run.settings import plant_params
        config = NodeConfig(plant=plant_params(plant)) if plant else None
        cls = node_class(firmware)
        self.bus = open_bus(spec)
        self.node = cls(self.bus, config=config, seed=seed, clock="lockstep", temperature_c=temperature_c)
        self.sim = self.node.sim()
        self.node.boot()
        self.pump = self.node.service     # everything queued for the node, after each command

    def close(self) -> str:
        self.bus.shutdown()
        return ""


class ExternalNode:
    """A node this run did not start (``--node external``): a ``hil node`` process with a
    simulation channel at ``sim`` (HOST:PORT), or a real board (no channel: nothing is
    injected, nothing scored against ground truth)."""

    pump = None

    def __init__(self, sim: str | None, *, seed: int, clock: str, temperature_c: float):
        self.sim = TcpSim(sim) if sim else None
        if self.sim is not None:
            self.sim.reset(seed=seed, clock=clock, temperature_c=temperature_c)

    def close(self) -> str:
        if self.sim is not None:
            self.sim.close()
        return ""


class NodeProcess:
    """``hil node`` as a child process of this run (see module doc)."""

    #: waited while the process lives (a dead one is reported at once): a node starts in
    #: about a second here, in minutes in an emulated VM (imports at 1/15 of the speed)
    READY_TIMEOUT_S = 600.0

    def __init__(self, spec: BusSpec | str, *, clock: str | None = None, temperature_c: float | None = None,
                 rt_priority: int | None = None, cpu: int | None = None, spin_us: float | None = None,
                 sim: str = "127.0.0.1:0", firmware: str | None = None):
        """``hil node`` on ``spec`` with its simulation channel at ``sim`` (port 0: one the
        node chooses, read from its first line). None: the node's own default."""
        cmd = [sys.executable, "-m", "hil", "node", "--bus", str(spec), "--sim", sim]
        for flag, value in (("--clock", clock), ("--temperature", None if temperature_c is None
                                                  else repr(float(temperature_c))),
                            ("--rt-priority", rt_priority), ("--cpu", cpu), ("--firmware", firmware),
                            ("--spin-us", None if spin_us is None else repr(float(spin_us)))):
            if value is not None:
                cmd += [flag, str(value)]
        cmd.append("--die-with-parent")
        env = {**os.environ, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1"),
               PARENT_ENV: str(os.getpid())}      # --die-with-parent: also if this process dies first
        try:
            self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
        except OSError as e:
            raise HilError(f"cannot start the node process ({' '.join(cmd[:4])} ...): {e}") from e
        self.sim = None
        self.pump = None
        self.hello = ""
        self.sim_address = None
        self._t0 = time.monotonic()

    def wait_ready(self, connect: bool = True) -> str:
        """Wait for the node's 'on BUS, simulation channel HOST:PORT' line; returns it, and
        connects to the simulation channel (``sim``) unless ``connect`` is False."""
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        line = b""
        try:
            while not line.endswith(b"\n"):
                left = self.READY_TIMEOUT_S - (time.monotonic() - self._t0)
                if left <= 0 or not sel.select(left):
                    raise HilError(f"the node process did not start within {self.READY_TIMEOUT_S:g} s")
                chunk = os.read(self.proc.stdout.fileno(), 4096)
                if not chunk:
                    err = self.proc.stderr.read().decode(errors="replace").strip()
                    self.proc.wait(5)
                    raise HilError(f"the node process exited before it was ready (code {self.proc.returncode}): "
                                   f"{err.splitlines()[-1] if err else 'no message'}")
                line += chunk
        finally:
            sel.close()
        self.hello = line.decode(errors="replace").strip()
        self.sim_address = self.hello.split("simulation channel ", 1)[-1].split(",", 1)[0].strip()
        if connect:
            self.sim = TcpSim(self.sim_address)
        return self.hello

    def close(self) -> str:
        """Stop the node process (SIGTERM, then SIGKILL after 5 s); returns its stderr."""
        if self.sim is not None:
            self.sim.close()
        stop_process(self.proc)
        err = b""
        try:
            err = self.proc.stderr.read() or b""
        except (OSError, ValueError):
            pass
        for f in (self.proc.stdout, self.proc.stderr):
            try:
                f.close()
            except OSError:
                pass
        return err.decode(errors="replace")
