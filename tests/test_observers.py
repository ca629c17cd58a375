"""Observers and reallocation on the node's physics (no bus)."""
import numpy as np
import pytest

from controllers.ftc import FaultTolerantController, Reallocation
from controllers.hysteresis import PIModel
from controllers.model import ModelDescription
from controllers.observers import HGO, FaultObserver, SlidingModeFaultObserver
from controllers.tracking import PID
from firmware_model.params import PlantParams
from firmware_model.physics import DPSAPlant
from hil.offline import simulate
from hil.references import paper_profile

TS = 1 / 2500
OPERATIONAL = np.array([0, 1, 1, 1, 1, 1, 1, 0], float)


def sine_ref(f=1.0, seconds=3.0, lo=0.7, hi=6.3):
    t = np.arange(int(seconds / TS) + 20) * TS
    return lo + (hi - lo) * (1 - np.cos(2 * np.pi * f * t)) / 2


def test_hgo_discretisation_is_stable_and_converges_on_a_known_signal():
    hgo = HGO(ts=TS)
    assert np.all(np.real(np.linalg.eigvals(hgo.a_h)) < 0)
    assert np.all(np.abs(np.linalg.eigvals(hgo.ad)) < 1)
    # known signal: the noiseless plant under a 20 Hz drive, with a wrong initial estimate
    plant = DPSAPlant(PlantParams(noise_um=0.0, disturbance_um=0.0), TS, np.random.default_rng(0))
    pi = PIModel(ModelDescription().pi_weights, ModelDescription().pi_thresholds)
    hgo.x = np.array([2.0, 500.0, 0.0])
    u_prev, h_prev = 0.0, 0.0
    errs = []
    for k in range(1250):
        u = 50 + 40 * np.sin(2 * np.pi * 20 * k * TS)
        x_true, v_true = plant.state
        xh = hgo.step(plant.displacement_um, u_prev, 1.0, h_prev)
        errs.append((xh[0] - x_true, xh[1] - v_true, v_true))
        h_prev, u_prev = pi.step(u), u
        plant.step(OPERATIONAL * u)
    e = np.array(errs[250:])              # after 0.1 s
    assert np.max(np.abs(e[:, 0])) < 3e-3                         # µm: 0.1 % of the 2.7 µm amplitude
    assert np.max(np.abs(e[:, 1])) < 0.05 * np.max(np.abs(e[:, 2]))  # within 5 % of the velocity amplitude


def test_smo_lyapunov_matrix_reproduces_the_papers_p():
    smo = SlidingModeFaultObserver(ts=TS)
    assert smo.P[0, 0] == pytest.approx(6.7e3, rel=0.01)
    assert smo.P[0, 1] == pytest.approx(-8.2e-4, rel=0.01)
    assert smo.P[1, 1] == pytest.approx(4.1e-4, rel=0.01)
    # trap 6: A - LC with L = diag(2, 1) has eigenvalues -3036 ± 2663j, not the printed -6800 ± 5980j
    ev = np.linalg.eigvals(smo.a0)
    assert sorted(np.round(ev.imag)) == [-2663.0, 2663.0]
    assert np.allclose(ev.real, -3036.5)


def observer_alone(kind, temp, fault_t=None, seconds=2.0):
    """PID on the six operational layers, observer watching, no reallocation."""
    ctrl = FaultTolerantController(PID(ts=TS), ts=TS, observer=kind, reallocate=False)
    faults = [(fault_t, 3)] if fault_t is not None else []
    return simulate(ctrl, sine_ref(1.0, seconds), temperature_c=temp, faults=faults)


def test_fdesmo_estimate_goes_to_about_minus_one_after_losing_a_layer():
    res = observer_alone("fdesmo", 22.0, fault_t=1.0)
    before = res.f_hat[(res.t > 0.5) & (res.t < 1.0)]
    after = res.f_hat[(res.t > 1.3) & (res.t < 1.8)]
    assert np.max(np.abs(before)) < 0.15
    assert np.median(after) == pytest.approx(-1.0, abs=0.2)


def test_fdesmo_returns_near_zero_once_a_backup_restores_six_layers():
    ctrl = FaultTolerantController(PID(ts=TS), ts=TS, observer="fdesmo")
    res = simulate(ctrl, sine_ref(1.0, 2.5), faults=[(1.5, 3)])
    on = np.flatnonzero(res.backups[:, 0])
    assert on.size and res.t[on[0]] >= 1.5 and res.t[on[0]] < 1.53   # backup 1 within 30 ms
    assert not res.backups[:, 1].any()                      # one fault, one backup (P0, trap 5)
    assert res.f_hat[res.t > 1.5].min() < -0.5
    late = res.f_hat[(res.t > 1.8) & (res.t < 2.5)]
    assert np.max(np.abs(late)) < 0.3


@pytest.mark.parametrize("temp, smo_min", [(40.0, 0.15), (60.0, 0.5)])
def test_smo_drifts_with_temperature_where_fdesmo_does_not(temp, smo_min):
    # psi(40 °C) = 1.071, psi(60 °C) = 1.150: without temperature decoupling the SMO reads
    # the extra output as a positive fault (+0.21 and +0.66 here), so a real breakdown
    # (-1) no longer crosses r1 = -0.5 (Fig. 6c: "the backup layer fails to activate").
    smo = observer_alone("smo", temp, seconds=1.5)
    fde = observer_alone("fdesmo", temp, seconds=1.5)
    at22 = observer_alone("smo", 22.0, seconds=1.5)
    m = smo.t > 0.5
    assert np.median(smo.f_hat[m]) > smo_min
    assert np.max(np.abs(at22.f_hat[m])) < 0.05
    assert np.max(np.abs(fde.f_hat[m])) < 0.05


def test_reallocation_logic_latches_first_then_second_backup():
    r = Reallocation()
    seq = [0.0] * 5 + [-0.55] * 3 + [-0.1] * 10 + [-0.65] * 2 + [0.0] * 5
    states = [tuple(r.update(f, TS)) for f in seq]
    assert states[4] == (False, False)
    assert states[5] == (True, False)       # first sample below r1 = -0.5
    assert states[17] == (True, False)      # latched while f_hat recovers
    assert states[18] == (True, True)       # below r2 = -0.6
    assert states[-1] == (True, True)
    assert r.enable_mask() == 0xFF
    ch = r.channels(42.0, np.zeros(8))
    assert np.all(ch == 42.0)
    with pytest.raises(ValueError, match="r1 > r2"):
        Reallocation((-0.6, -0.5))


def test_full_loop_first_fault_first_backup_second_fault_second_backup():
    t = np.arange(int(3.3 / TS)) * TS
    ref = paper_profile(0.7, 6.29, t)
    ctrl = FaultTolerantController(PID(ts=TS), ts=TS, observer="fdesmo")
    res = simulate(ctrl, ref, faults=[(1.5, 2), (2.5, 4)], steps=int(3.0 / TS))
    on1 = res.t[np.argmax(res.backups[:, 0])]
    on2 = res.t[np.argmax(res.backups[:, 1])]
    assert res.backups[:, 0].any() and res.backups[:, 1].any()
    assert on1 >= 1.5 and on1 < 1.55
    assert on2 >= 2.5 and on2 < 2.6
    assert np.max(np.abs(res.f_hat[res.t > 2.8])) < 0.3


def test_step_and_step_values_agree_field_by_field():
    # the bench unpacks step_values(); StepOut names the same values. Two identical loops,
    # one through each, over two faults (both backups switch, the rows change)
    t = np.arange(int(3.3 / TS)) * TS
    ref = paper_profile(0.7, 6.29, t)
    ctrls = [FaultTolerantController(PID(ts=TS), ts=TS, observer="fdesmo") for _ in range(2)]
    plants = [DPSAPlant(PlantParams(), TS, np.random.default_rng(2)) for _ in range(2)]
    seen = set()
    for k in range(int(3.0 / TS)):
        if k in (int(1.5 / TS), int(2.5 / TS)):
            for p in plants:
                p.break_layer(2 if k < int(2.0 / TS) else 4)
        out = ctrls[0].step(plants[0].measure(), ref[k:k + 11])
        u, row, enable, f_hat, p_hat, backups = ctrls[1].step_values(plants[1].measure(), ref[k:k + 11])
        assert (out.u, out.enable, out.f_hat, out.p_hat, out.backups) == (u, enable, f_hat, p_hat, backups)
        assert np.array_equal(out.channels, row * u) and np.array_equal(out.row, row)
        assert enable == sum(1 << c for c in range(8) if row[c])          # the mask names the row's channels
        seen.add(backups)
        plants[0].step(out.channels)
        plants[1].step(row * u)
    assert seen == {(False, False), (True, False), (True, True)}


def test_observer_kind_is_checked():
    with pytest.raises(ValueError, match="observer"):
        FaultObserver(ts=TS, kind="kalman")


def test_observer_chain_in_one_call_equals_hgo_tpo_smo_in_turn():
    # FaultObserver.step runs HGO, TPO and the SMO in one compiled call; stepping the three
    # objects in turn on the same inputs must give the same f-hat and p-hat bit for bit.
    fused, parts = FaultObserver(ts=TS), FaultObserver(ts=TS)
    rng = np.random.default_rng(2)
    for k in range(3000):
        y, u, h = 3.0 + np.sin(k * 0.01) + 0.01 * rng.standard_normal(), 40.0 + 10 * np.sin(k * 0.013), 0.1
        factor = 1.0 if k < 1500 else 5 / 6
        f1 = fused.step(y, u, factor, h)
        xh = parts.hgo.step(y, u, factor, h)
        p2 = parts.tpo.step(xh, u, factor, h)
        f2 = parts.smo.step(xh, p2, u, factor, h)
        assert (f1, fused.p_hat) == (f2, p2)
    assert fused.hgo.x == parts.hgo.x and fused.smo.x == parts.smo.x and fused.smo.e == parts.smo.e
    assert fused.f_hat != 0.0
