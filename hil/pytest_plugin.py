"""pytest fixtures that run the bench, so that bench sequences are ordinary pytest tests
and get pytest's reports (JUnit with ``--junitxml``, -k selection, parametrisation).

Registered through the ``pytest11`` entry point of piezo-hil: installed, pytest loads it
by itself. Fixtures:

* ``hil_run(**options)``: one run (the options of ``hil.run.engine.RunConfig``: controller,
  observer, temperature_c, reference, faults, limits, ...) into a fresh folder under
  pytest's tmp_path; returns its metrics.json as a dict, with ``m["out"]`` its folder.
  ``progress`` is off unless asked for.
* ``hil_node``: a ``hil node`` process of its own on a new ``hil-ipc`` channel, started
  for the test and stopped after it; ``hil_node.run_options`` are the options that
  point ``hil_run`` at it (``hil_run(**hil_node.run_options, ...)``).
* ``hil_campaign(path_or_toml)``: a campaign (a file, or its TOML text) run into a fresh
  folder; returns the campaign's summary (``tables.json``'s content, ``results``: every
  case's results.jsonl entry, ``out``: the folder).

Nothing heavy is imported until a fixture is used."""
from __future__ import annotations

import uuid

import pytest


@pytest.fixture
def hil_run(tmp_path):
    from hil.run import RunConfig, run
    count = [0]

    def _run(**options):
        count[0] += 1
        out = options.pop("out", None) or str(tmp_path / f"run{count[0]}")
        options.setdefault("progress", False)
        m = run(RunConfig(out=out, **options))
        m["out"] = out
        return m
    return _run


class _Node:
    def __init__(self, proc, bus: str, sim: str):
        self.proc, self.bus, self.sim = proc, bus, sim
        self.run_options = {"bus": bus, "node": "external", "sim": sim}


@pytest.fixture
def hil_node():
    from hil.run.nodes import NodeProcess
    bus = f"hil-ipc:pytest-{uuid.uuid4().hex[:8]}"
    node = NodeProcess(bus)
    try:
        node.wait_ready(connect=False)       # "hil node: on BUS, simulation channel HOST:PORT, ..."
    except Exception as e:
        node.close()
        raise RuntimeError(f"hil node did not start: {e}") from None
    yield _Node(node.proc, bus, node.sim_address)
    node.close()


@pytest.fixture
def hil_campaign(tmp_path):
    from pathlib import Path

    from hil.campaign import run_campaign
    count = [0]

    def _campaign(path_or_toml, **options):
        count[0] += 1
        src = Path(str(path_or_toml)) if "\n" not in str(path_or_toml) else None
        if src is None:
            src = tmp_path / f"campaign{count[0]}.toml"
            src.write_text(str(path_or_toml))
        out = options.pop("out", None) or tmp_path / f"campaign{count[0]}"
        options.setdefault("progress", False)
        summary = run_campaign(src, out, **options)
        summary["out"] = str(out)
        return summary
    return _campaign
