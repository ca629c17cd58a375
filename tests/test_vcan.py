"""The same bench over real SocketCAN (vcan0): node and bench as separate processes.

Marked ``vcan``: skipped with a reason where no vcan0 exists; CI runs them inside
../shared/vcan-vm/vcan-vm.sh, whose guest kernel has vcan (and runs Python ~15x slower,
so the scenarios here are short)."""
import json

import can
import pytest

from firmware_model import protocol as P
from firmware_model.node import VirtualNode
from hil.interfaces.spec import open_bus
from hil.run import RunConfig, run
from hil.records.readback import bus_frames, rrd_series

pytestmark = pytest.mark.vcan

# Real-time runs here use normal scheduling, unpinned: in the emulated VM a node cannot keep
# 2.5 kHz, and under SCHED_FIFO it then spins its CPU and starves the records writer and the
# bench pinned beside it (a 0.2 s run took minutes). SCHED_FIFO is tested on the host.
VM_SCHED = {"sched": "other", "pin_cpus": False}


@pytest.fixture(scope="module")
def node_process():
    """One node process for the module: every run resets it through the simulation channel
    (its seed, clock and temperature), and each start costs ~30 s of imports in the VM."""
    from hil.run.nodes import NodeProcess
    node = NodeProcess("socketcan:vcan0")
    try:
        assert "hil node: on socketcan:vcan0" in node.wait_ready(connect=False)
        yield node.sim_address
    finally:
        node.close()


def test_node_answers_over_socketcan_back_to_back():
    bench, nbus = open_bus("socketcan:vcan0"), open_bus("socketcan:vcan0")
    try:
        node = VirtualNode(nbus, seed=0)
        node.service()
        ctrl = P.codec("NODE_CONTROL").encode({"Request": P.REQ_START, "WatchdogPeriods": 25, "ChamberSetpoint": 0,
                                               "SetpointValid": 0, "LockstepTimeout": 2.0})
        bench.send(can.Message(arbitration_id=P.ID_CONTROL, is_fd=True, bitrate_switch=True, is_extended_id=False,
                               data=ctrl))
        node.service(timeout=2.0)
        cmd = P.tuple_codec("BENCH_CMD", P.CMD_FIELDS)
        sensors = []
        for k in range(1, 51):
            bench.send(can.Message(arbitration_id=P.ID_CMD, is_fd=True, bitrate_switch=True, is_extended_id=False,
                                   data=cmd.pack(k, 0x7E, *([30000] * 8))))
            node.service(timeout=2.0)
        while (m := bench.recv(0.5)) is not None:
            if m.arbitration_id == P.ID_SENSOR:
                assert m.is_fd and len(m.data) == 12
                sensors.append(P.codec("NODE_SENSOR").decode(bytes(m.data)))
        assert [s["Sample"] for s in sensors] == list(range(51))   # sample 0 + one per command
        assert node.bad.as_dict() == {"unknown_id": 0, "wrong_length": 0, "crc": 0, "counter": 0, "out_of_range": 0,
                                      "wrong_state": 0, "error_frames": 0}
    finally:
        bench.shutdown()
        nbus.shutdown()


# The tests with the node in the bench's process (or one the run starts) come before the first
# use of node_process: once that node listens on vcan0 it would answer their commands too.
def test_in_process_node_on_socketcan(tmp_path):
    m = run(RunConfig(bus="socketcan:vcan0", controller="mpc", reference="step:0.05:1:4", duration_s=0.2,
                      faults=[], out=str(tmp_path), progress=False, node_timeout_s=20.0))
    assert m["status"] == "completed", m["error"]
    assert m["tracking"]["segments"][1]["maxe_um"] is not None
    assert abs(m["tracking"]["segments"][1]["rmse_um"]) < 1.0


def test_realtime_run_over_vcan_with_the_node_process_the_run_starts(tmp_path):
    # the real-time split over real SocketCAN: `hil run --realtime --bus socketcan:vcan0` starts
    # its own node process on vcan0 and stops it. No timing is asserted (the VM runs Python ~15x
    # slower): every sample is answered, skipped or lost, the records agree, the node is gone.
    # A bench at 1/15 of its speed may leave the node 255 periods (0.1 s, the longest watchdog
    # the DBC allows) without a command as the run starts (seen once in CI: safe at 0.11 s; three
    # runs of the same in the VM completed, answering 15, 198 and 239 of 500 samples): then the
    # node goes safe, as a board would, and the run ends failed with that reason. Either way the
    # accounting must hold for every sample that ran.
    from hil.run import Run
    r = Run(RunConfig(bus="socketcan:vcan0", clock="realtime", controller="pid", reference="sine:5:1:6",
                      duration_s=0.2, faults=[], out=str(tmp_path), progress=False, node_timeout_s=20.0,
                      watchdog_periods=255, max_miss_rate=1.0, **VM_SCHED))
    m = r.execute()
    assert m["status"] == "completed" or "node went to SAFE state" in (m["error"] or ""), m["error"]
    assert m["run"]["bus"] == "socketcan:vcan0"
    link = m["link"]
    steps = m["timing"]["steps"]
    if m["status"] == "completed":
        assert link["readings"] + link["lost"] == steps == 500
    else:
        # a run the node stopped: in the VM once 8 readings + 252 lost of 261 steps, one sample
        # neither read nor counted lost (on hil-ipc the same stop accounts for every sample:
        # 686 + 0 of 686). Open: which path leaves it out (issue 22's notes); at most one here.
        assert steps - 1 <= link["readings"] + link["lost"] <= steps
    assert m["timing"]["answered"] > 0
    assert m["timing"]["answered"] + link["skipped"] == link["readings"]
    frames = bus_frames(tmp_path / "bus.blf")
    assert len(frames["BENCH_CMD"]) == m["timing"]["answered"] + link["blind"] - link["send_errors"]
    assert m["node"]["late_commands"] is not None
    assert r.node.proc.poll() is not None          # the node process ended with the run


def test_lockstep_run_against_a_separate_node_process(node_process, tmp_path):
    m = run(RunConfig(bus="socketcan:vcan0", node="external", sim=node_process, controller="pid",
                      reference="sine:5:1:6", duration_s=0.6, faults=["3@max>0.3"], out=str(tmp_path),
                      progress=False, node_timeout_s=20.0))
    assert m["status"] == "completed", m["error"]
    assert m["run"]["bus"] == "socketcan:vcan0"
    assert m["timing"]["steps"] == 1500
    f = m["faults"][0]
    assert f["layer"] == 3 and f["backup_layer"] == 1
    assert 0 < f["t_detected_s"] - f["t_fault_s"] < 0.05
    assert m["diagnosis"]["false_alarms"] == 0
    assert m["tracking"]["segments"][0]["rmse_um"] < 0.2
    frames = bus_frames(tmp_path / "bus.blf")
    assert len(frames["BENCH_CMD"]) == 1500 and len(frames["NODE_SENSOR"]) == 1501   # + the answer to the last
    assert "/tracking/sensor" in rrd_series(tmp_path / "run.rrd")
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["faults"][0]["t_fault_s"] == pytest.approx(f["t_fault_s"])


def test_realtime_run_against_a_separate_node_process(node_process, tmp_path):
    # a node the user started (--node external) on its own real-time clock
    m = run(RunConfig(bus="socketcan:vcan0", node="external", sim=node_process, clock="realtime", controller="pid",
                      reference="sine:5:1:6", duration_s=0.2, faults=[], out=str(tmp_path), progress=False,
                      node_timeout_s=20.0, watchdog_periods=255, max_miss_rate=1.0, **VM_SCHED))
    assert m["status"] == "completed", m["error"]
    link = m["link"]
    assert link["readings"] + link["lost"] == m["timing"]["steps"] == 500


def test_bus_faults_over_socketcan_are_survived_and_counted(node_process, tmp_path):
    # a duplicated and a lost command, and 2 % lost readings, against a node in another process
    m = run(RunConfig(bus="socketcan:vcan0", node="external", sim=node_process, controller="pid",
                      reference="sine:5:1:6", duration_s=0.4, faults=["3@0.25"], out=str(tmp_path), progress=False,
                      node_timeout_s=20.0, answer_timeout_s=0.5,
                      bus_faults=["dup:cmd@0.1", "drop:cmd@0.15", "drop:sensor:2%"]))
    assert m["status"] == "completed", m["error"]
    assert m["timing"]["steps"] == 1000
    counts = {b["spec"]: b["count"] for b in m["bus_faults"]}
    assert counts["dup:cmd@0.1"] == 1 and counts["drop:cmd@0.15"] == 1 and counts["drop:sensor:2%"] > 5
    assert m["link"]["lost"] == counts["drop:sensor:2%"]
    assert m["faults"][0]["t_detected_s"] is not None and m["diagnosis"]["false_alarms"] == 0
