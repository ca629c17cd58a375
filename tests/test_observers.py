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
from hil.run.offline import simulate
from hil.run.references import paper_profile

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
    # at 22 °C psi = 1: no fault reads 0, one lost layer reads exactly -1 (the gate is closed,
    # ((5 - 6) u + h) / (u - h) = -1); the first version, one step a sample, read about -0.7
    assert np.max(np.abs(before)) < 0.01
    assert np.median(after) == pytest.approx(-1.0, abs=0.01)
    assert np.max(np.abs(after + 1.0)) < 0.02


def test_fdesmo_returns_near_zero_once_a_backup_restores_six_layers():
    ctrl = FaultTolerantController(PID(ts=TS), ts=TS, observer="fdesmo")
    res = simulate(ctrl, sine_ref(1.0, 2.5), faults=[(1.5, 3)])
    on = np.flatnonzero(res.backups[:, 0])
    assert on.size and res.t[on[0]] >= 1.5 and res.t[on[0]] < 1.53   # backup 1 within 30 ms
    assert not res.backups[:, 1].any()                      # one fault, one backup (P0, trap 5)
    assert res.f_hat[res.t > 1.5].min() < -0.5
    late = res.f_hat[(res.t > 1.8) & (res.t < 2.5)]
    assert np.max(np.abs(late)) < 0.3


@pytest.mark.parametrize("temp", [40.0, 60.0])
def test_smo_drifts_with_temperature_where_fdesmo_does_not(temp):
    # psi(40 °C) = 1.071, psi(60 °C) = 1.150: without temperature decoupling the SMO reads
    # the extra output as a positive fault, 6 (psi - 1) u / (u - h) with u / (u - h) in
    # 0.94-1.0 on this drive (+0.41 and +0.86), so a real breakdown (-1) no longer crosses
    # r1 = -0.5 at 60 °C (Fig. 6c: "the backup layer fails to activate").
    smo = observer_alone("smo", temp, seconds=1.5)
    fde = observer_alone("fdesmo", temp, seconds=1.5)
    at22 = observer_alone("smo", 22.0, seconds=1.5)
    m = smo.t > 0.5
    psi = {40.0: 1.071, 60.0: 1.150}[temp]
    assert 6 * (psi - 1) * 0.94 - 0.005 < np.median(smo.f_hat[m]) < 6 * (psi - 1) + 0.005
    assert np.max(np.abs(at22.f_hat[m])) < 0.01
    assert np.max(np.abs(fde.f_hat[m])) < 0.01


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


# -- integration checked against analysis and a fine-step reference (issue 14) -----------------

import math as _math

from numba import njit as _njit

from controllers.hysteresis import PIModel as _PIModel
from controllers.observers import HGO as _HGO
from controllers.observers import FaultObserver as _FO
from controllers.observers import SlidingModeFaultObserver as _SMO
from firmware_model.params import PlantParams as _PP
from firmware_model.physics import DPSAPlant as _Plant

_TS = 1 / 2500
_PSI = {23: 1.004, 40: 1.071, 60: 1.150}


def _plant_data(temp, drive, t_break=None, dur=0.8):
    """Open loop, no noise or disturbance: (y, u_prev, h_prev) per sample and the chain's
    (xh0, xh1, p) and f-hat for both observers."""
    pl = _Plant(_PP(noise_um=0.0, disturbance_um=0.0), _TS, np.random.default_rng(0))
    pl.temperature_c = temp
    pl._prev_temp = temp
    m = ModelDescription()
    pi = _PIModel(m.pi_weights, m.pi_thresholds)
    obs = {k: _FO(m, ts=_TS, kind=k) for k in ("fdesmo", "smo")}
    n = int(round(dur / _TS))
    rec = np.zeros((n, 5))
    f = {k: np.zeros(n) for k in obs}
    u_prev = h_prev = 0.0
    y = pl.measure()
    for k in range(n):
        if t_break is not None and abs(k * _TS - t_break) < _TS / 2:
            pl.break_layer(3)
        for name, o in obs.items():
            f[name][k], p = o.step2(y, u_prev, 1.0, h_prev)
        g = obs["smo"].hgo
        rec[k] = (g._s[0], g._s[1], obs["fdesmo"].tpo.p, u_prev, h_prev)
        u = drive(k * _TS)
        v = np.zeros(8)
        v[1:7] = u
        pl.step(v)
        y = pl.measure()
        h_prev = pi.step(u)
        u_prev = u
    return rec, f


@_njit(cache=False)
def _fine_smo(rec, A, L, F0, F1, P10, P11, rho, delta, kd33, n, P0, dec, ts, nf):
    """Explicit Euler, nf steps a sample, of eq. (12)-(14), (24): x' = A x + L (m - x) +
    (0, factor kd33 (u - h) + g2 f + T_sgn p) + D v, with m and p linear over each sample
    and u, h held; the observer starts at the first m (as the bench's does)."""
    out = np.zeros(rec.shape[0])
    fh = 0.0
    m0p, m1p, pp = rec[0, 0], rec[0, 1], rec[0, 2]
    xa, xb = m0p, m1p
    dt = ts / nf
    for k in range(rec.shape[0]):
        m0, m1, p, u, h = rec[k, 0], rec[k, 1], rec[k, 2], rec[k, 3], rec[k, 4]
        g2 = kd33 * (u - h) / n
        for i in range(nf):
            a = i / nf
            mi0, mi1, pi = m0p + a * (m0 - m0p), m1p + a * (m1 - m1p), pp + a * (p - pp)
            e0, e1 = xa - mi0, xb - mi1
            fe = F0 * e0 + F1 * e1
            v = -rho * fe / (abs(fe) + delta)
            tsg = (1.0 if pi > 0 else 0.0) if dec else 0.0
            force = kd33 * (u - h) + g2 * fh + tsg * pi
            dxa = A[0, 0] * xa + A[0, 1] * xb + L[0, 0] * (mi0 - xa) + L[0, 1] * (mi1 - xb) + v
            dxb = A[1, 0] * xa + A[1, 1] * xb + L[1, 0] * (mi0 - xa) + L[1, 1] * (mi1 - xb) + force + v
            fh += dt * (-(g2 / P0) * (P10 * e0 + P11 * e1))
            xa += dt * dxa
            xb += dt * dxb
        m0p, m1p, pp = m0, m1, p
        out[k] = fh
    return out


def _fine(rec, decouple, nf=20000):
    s = _SMO(ts=_TS, decouple=decouple)
    return _fine_smo(rec, s.a0 + s.L, s.L, s.F[0], s.F[1], s.P[1, 0], s.P[1, 1], s.rho, s.delta, s.kd33,
                     float(s.n), s.p0, decouple, _TS, nf)


@pytest.mark.parametrize("temp", [23, 40, 60])
def test_fault_estimates_reach_the_analytic_steady_states_with_hysteresis(temp):
    # constant drive u0: the observer's forcing kd33 (u - h)(1 + f/6) (+ p-hat, FDeSMO) must match
    # the plant's kd33 (psi u - h) x (alive layers)/6, so without a fault SMO f = 6 (psi - 1) u / (u - h)
    # and FDeSMO f = 0 (p-hat > 0 compensates), and after one breakdown, with the sign gate closed
    # (p-hat < 0), FDeSMO f = ((5 psi - 6) u + h) / (u - h); h = h(u0) from the PI model
    u0 = 60.0
    h0 = _PIModel(ModelDescription().pi_weights, ModelDescription().pi_thresholds).step(u0)
    psi = _PSI[temp]
    _, f = _plant_data(temp, lambda t: u0, dur=0.5)
    assert f["smo"][-1] == pytest.approx(6 * (psi - 1) * u0 / (u0 - h0), abs=0.02)
    assert f["fdesmo"][-1] == pytest.approx(0.0, abs=0.02)
    rec, f = _plant_data(temp, lambda t: u0, t_break=0.3, dur=0.7)
    assert rec[-1, 2] < 0                                            # the gate is closed after it
    assert f["fdesmo"][-1] == pytest.approx(((5 * psi - 6) * u0 + h0) / (u0 - h0), abs=0.02)
    # the TPO's p-hat itself: kd33 [(5/6)(psi u - h) - (u - h)] after the breakdown
    kd33 = ModelDescription().kd33_m * 1e6
    assert rec[-1, 2] == pytest.approx(kd33 * ((5 / 6) * (psi * u0 - h0) - (u0 - h0)), rel=1e-3)


@pytest.mark.parametrize("freq, temp", [(1.0, 40), (20.0, 60), (100.0, 40), (100.0, 60)])
def test_sliding_mode_observer_follows_a_fine_step_integration(freq, temp):
    drive = lambda t: 50 - 40 * _math.cos(2 * _math.pi * freq * t)   # noqa: E731
    rec, f = _plant_data(temp, drive, t_break=0.5 + 0.25 / freq, dur=1.0)
    for kind, decouple in (("smo", False), ("fdesmo", True)):
        ref = _fine(rec, decouple)
        assert np.max(np.abs(f[kind] - ref)) < 0.01, kind


@_njit(cache=False)
def _fine_hgo(ys, ws, Ah, H, ts, nf):
    """xh' = A_h xh + H y(t) with y linear over each sample, and xh3 jumping by w at each
    sample's start (the held command's derivative is an impulse there)."""
    out = np.zeros((ys.shape[0], 3))
    x = np.zeros(3)
    dt = ts / nf
    y0 = ys[0]
    for k in range(ys.shape[0]):
        x[2] += ws[k]
        for i in range(nf):
            yi = y0 + (ys[k] - y0) * (i + 0.5) / nf
            d = Ah @ x + H * yi
            x = x + dt * d
        y0 = ys[k]
        out[k] = x
    return out


def test_hgo_is_its_continuous_observer_discretised_exactly():
    m = ModelDescription()
    g = _HGO(m, ts=_TS)
    rng = np.random.default_rng(5)
    n = 600
    ys = np.cumsum(rng.normal(0, 0.02, n)) + 3.0          # any sampled signal
    us = np.clip(50 + np.cumsum(rng.normal(0, 3.0, n)), 0, 100)
    pi = _PIModel(m.pi_weights, m.pi_thresholds)
    hs = np.array([pi.step(u) for u in us])
    est = np.array([g.step(y, u, 1.0, h) for y, u, h in zip(ys, us, hs)])
    f = us - hs
    ws = g.kd33 * np.diff(np.concatenate([[0.0], f]))
    ys_ref = np.concatenate([[ys[0]], ys])                  # the HGO's first step holds y
    ref = _fine_hgo(ys_ref[1:], ws, g.a_h, g.gains, _TS, 4000)
    scale = np.max(np.abs(ref), axis=0)
    assert np.max(np.abs(est - ref) / scale) < 2e-3         # Euler at 1/4000 of a sample vs the exact form


@pytest.mark.parametrize("temp", [19.0, 23.0, 40.0])
def test_mpc_converges_within_the_papers_8_7_ms_after_a_bumpless_hand_over(temp, tmp_path):
    # the paper: the error converges within 8.7 ms after reallocation (Table IV); same
    # definition as metrics.json (backup on -> |e| below the band for 10 ms)
    from hil.run import RunConfig, run
    m = run(RunConfig(controller="mpc", temperature_c=temp, out=str(tmp_path), progress=False))
    assert m["diagnosis"] == {"false_alarms": 0, "missed": 0, "unrecovered": 0}
    for f in m["faults"]:
        assert f["convergence_s"] is not None and f["convergence_s"] <= 0.0087, (temp, f)


def test_the_hand_over_takes_the_integral_back_to_the_faults_onset():
    # The integral loop on a rising stretch (65 V at the breakdown): its integral grows
    # while the breakdown goes unanswered. (At the 1 Hz peak the command sits on 100 V and
    # the anti-windup holds the integral: nothing builds up to take back.)
    from controllers.ftc import ONSET_F
    from controllers.tracking import PID
    ctrl = FaultTolerantController(PID(ts=TS), ts=TS, observer="fdesmo")
    ref = sine_ref(1.0, 2.2)
    res_plant = DPSAPlant(PlantParams(), TS, np.random.default_rng(1))
    y = res_plant.measure()
    integ, fh = [], []
    for k in range(int(2.0 / TS)):
        if k == int(1.25 / TS):
            res_plant.break_layer(3)
        s = ctrl.step(y, ref[k:k + 11])
        integ.append(ctrl.tracking.integral)
        fh.append(s.f_hat)
        res_plant.step(s.channels)
        y = res_plant.measure()
        if ctrl.hand_overs:
            break
    k_on, back = ctrl.hand_overs[0]
    onset = k_on - back
    assert fh[onset] >= ONSET_F and all(f < ONSET_F for f in fh[onset + 1:k_on])   # the last sample above
    assert integ[-1] == pytest.approx(integ[onset - 1] if onset else 0.0, abs=0.2)   # back where it was
    assert max(integ[onset:k_on]) > integ[-1] + 0.5                # what built up unanswered is gone


def test_without_the_bumpless_reset_only_fffbs_100hz_maxe_grows(tmp_path):
    # README, Recovery after reallocation: in the paper's scenario the 1 Hz breakdown comes
    # at the 100 V maximum (the anti-windup holds the integral), so taking the reset off
    # (--no-bumpless, campaigns/bumpless.toml) leaves every convergence time as it was and
    # grows the FFFB's 100 Hz MAXE (1.24 -> 1.36 µm here). A reset that did nothing would
    # give identical runs.
    from hil.commands.run import add_parser, config
    import argparse
    sub = argparse.ArgumentParser().add_subparsers()
    add_parser(sub)
    cfg = config(sub.choices["run"].parse_args(["--controller", "fffb", "--no-bumpless", "--quiet",
                                                "--out", str(tmp_path / "off")]))
    assert cfg.bumpless is False
    from hil.run import RunConfig, run
    on = run(RunConfig(controller="fffb", out=str(tmp_path / "on"), progress=False))
    off = run(cfg)
    assert (on["run"]["bumpless"], off["run"]["bumpless"]) == (True, False)
    assert [f["convergence_s"] for f in on["faults"]] == [f["convergence_s"] for f in off["faults"]]
    seg = {m: {s["name"]: s for s in r["tracking"]["segments"]} for m, r in (("on", on), ("off", off))}
    assert seg["off"]["100Hz"]["maxe_um"] > seg["on"]["100Hz"]["maxe_um"] + 0.05
    assert seg["off"]["1Hz"]["maxe_um"] == seg["on"]["1Hz"]["maxe_um"]


def test_the_exact_hgo_is_closer_to_the_continuous_observer_than_a_backward_difference():
    # README trap 6's figure, from benchmarks/hgo_discretisation.py: at 20 Hz the exact
    # discretisation is within 0.001 µm of the continuous observer's response, a
    # backward difference 0.0056 µm (6.8x). A discretisation that lagged would fail.
    import importlib.util
    from pathlib import Path
    spec = importlib.util.spec_from_file_location(
        "hgo_discretisation", Path(__file__).resolve().parents[1] / "benchmarks" / "hgo_discretisation.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    exact, backward = mod.errors(20.0)
    assert exact < 0.001 and backward > 5 * exact
