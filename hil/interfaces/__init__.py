"""python-can bus interfaces of this project, registered with python-can under the
``can.interface`` entry points (pyproject.toml), so ``--bus``, ``can.Bus(interface=...)``
and python-can's own tools (``python -m can.logger -i hil-ipc -c NAME``) open them like
any interface:

* ``hil-local`` (``local.LocalBus``): in one process, for the lock-step bench and its
  in-process node; python-can's ``virtual`` semantics without its per-frame deep copy and
  locked queue.
* ``hil-ipc`` (``ipc.IpcBus``): between processes of one machine, without root or kernel
  modules (Unix datagram sockets); the real-time node's default transport.

``faults.FaultyBus`` wraps any bus to inject bus faults (``hil run --bus-fault``);
``spec`` parses ``--bus`` and opens what it names.

Knows frames only (firmware_model.protocol) and the error root; never imports hil.run,
hil.records, hil.scoring, hil.campaign, hil.identify or hil.commands.
"""
