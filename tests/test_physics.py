"""The DPSA physics against Table I and the paper's statements (expected numbers and
where they come from are in each test)."""
import numpy as np
import pytest

from firmware_model.chamber import Chamber
from firmware_model.params import ChamberParams, PlantParams
from firmware_model.physics import DPSAPlant, PIHysteresisBank, PsiCurve

TS = 1 / 2500
OPERATIONAL = np.array([0, 1, 1, 1, 1, 1, 1, 0], float)


def quiet_plant(**kw):
    p = PlantParams(disturbance_um=0.0, noise_um=0.0, **kw)
    return DPSAPlant(p, TS, np.random.default_rng(0))


def static_loop(plant_params=PlantParams(), scale=1.0, n=2001):
    """Quasi-static 0 -> 100 -> 0 V sweep of one layer; returns u, up, down (µm, x6 layers)."""
    bank = PIHysteresisBank(plant_params.pi_weights, plant_params.pi_thresholds, 1)
    d33 = plant_params.d33_um_per_v
    u = np.linspace(0, 100, n)
    up = np.array([d33 * (v - bank.update(np.array([v]), scale)[0]) for v in u])
    down = np.array([d33 * (v - bank.update(np.array([v]), scale)[0]) for v in u[::-1]])[::-1]
    return u, up, down


def test_static_gain_and_loop_match_table_one():
    # Table I with h read as volt-equivalent (trap 1): x = d33 (u - h), d33 = 1.1/1.63e7 m/V.
    # Expected (worked out by hand from Table I): 0.0675 µm/V; x(100 V) = 0.0675 * (100 - h(100)),
    # h(100) = sum w_i (100 - j_i) = -0.680 V -> 6.991 µm; loop width max 0.155 µm = 2.2 % of stroke.
    p = PlantParams()
    assert p.d33_um_per_v == pytest.approx(0.06748, rel=1e-3)
    u, up, down = static_loop(p)
    assert up[0] == pytest.approx(0.0, abs=1e-9)
    assert up[-1] == pytest.approx(6.991, abs=0.002)
    width = down - up
    assert width.max() == pytest.approx(0.155, abs=0.003)
    assert width.max() / up[-1] == pytest.approx(0.022, abs=0.001)
    assert np.all(width >= -1e-12)            # descending branch above the ascending one
    assert np.all(np.diff(up) > 0)            # no branch slopes downwards (it would, read in µm)


def test_plant_static_output_is_six_layers_of_the_model():
    plant = quiet_plant()
    for _ in range(2500):                      # 1 s at 50 V: settled
        x = plant.step(OPERATIONAL * 50.0)
    _, up, _ = static_loop()
    assert x == pytest.approx(np.interp(50.0, np.linspace(0, 100, 2001), up), abs=1e-6)


def test_step_response_frequency_and_damping_from_table_one():
    # k/m = 1.63e7 -> wn = 4037 rad/s (642.6 Hz); b/m = 6070 -> zeta = 6070/(2*4037) = 0.752.
    # With zeta = 0.752 the overshoot is exp(-pi zeta / sqrt(1 - zeta^2)) = 2.78 % and the
    # damped period 2 pi / (wn sqrt(1 - zeta^2)) = 2.36 ms. Sampled finely (ts = 10 µs, the
    # ZOH discretisation is exact for any period).
    p = PlantParams(disturbance_um=0.0, noise_um=0.0, pi_weights=(0.0,) * 9)
    ts = 1e-5
    plant = DPSAPlant(p, ts, np.random.default_rng(0))
    x = np.array([plant.step(OPERATIONAL * 50.0) for _ in range(1000)])
    final = p.d33_um_per_v * 50.0
    overshoot = x.max() / final - 1
    zeta = -np.log(overshoot) / np.sqrt(np.pi ** 2 + np.log(overshoot) ** 2)
    t_peak = (np.argmax(x) + 1) * ts
    wd = np.pi / t_peak
    wn = wd / np.sqrt(1 - zeta ** 2)
    assert p.natural_frequency_hz == pytest.approx(642.6, abs=0.5)
    assert zeta == pytest.approx(0.752, abs=0.005)
    assert wn / (2 * np.pi) == pytest.approx(642.6, rel=0.01)


def test_discretisation_does_not_depend_on_the_period():
    a = DPSAPlant(PlantParams(disturbance_um=0.0, noise_um=0.0), TS, np.random.default_rng(0))
    b = DPSAPlant(PlantParams(disturbance_um=0.0, noise_um=0.0), TS / 2, np.random.default_rng(0))
    for k in range(50):
        v = OPERATIONAL * (30.0 + 20.0 * np.sin(k / 5))
        xa = a.step(v)
        b.step(v)
        xb = b.step(v)
    assert xa == pytest.approx(xb, abs=1e-9)


def test_one_breakdown_removes_one_sixth():
    full, broken = quiet_plant(), quiet_plant()
    broken.break_layer(3)
    for _ in range(2500):
        xf = full.step(OPERATIONAL * 70.0)
        xb = broken.step(OPERATIONAL * 70.0)
    assert xb / xf == pytest.approx(5 / 6, rel=1e-9)
    # a backup on restores it exactly (same voltage, same hysteresis)
    restored = quiet_plant()
    restored.break_layer(3)
    v = OPERATIONAL.copy()
    v[0] = 1.0
    for _ in range(2500):
        xr = restored.step(v * 70.0)
    assert xr == pytest.approx(xf, rel=1e-9)


def test_breakdown_is_permanent_and_layer_checked():
    plant = quiet_plant()
    plant.break_layer(2)
    assert plant.alive[2] == 0
    with pytest.raises(ValueError, match="layer"):
        plant.break_layer(8)


def test_psi_default_points_and_minimum_at_22c():
    psi = PsiCurve(PlantParams().psi_points)
    assert [round(psi(t), 4) for t in (19, 22, 23, 40, 60)] == [1.030, 1.000, 1.004, 1.071, 1.150]
    temps = np.linspace(10, 80, 701)
    vals = np.array([psi(t) for t in temps])
    assert temps[np.argmin(vals)] == pytest.approx(22.0, abs=0.1)
    assert np.all(vals >= 1.0 - 1e-12)


def test_psi_scales_the_output():
    outs = {}
    for temp in (22.0, 60.0):
        plant = quiet_plant(pi_weights=(0.0,) * 9)
        plant.temperature_c = temp
        plant._prev_temp = temp
        for _ in range(2500):
            outs[temp] = plant.step(OPERATIONAL * 50.0)
    assert outs[60.0] / outs[22.0] == pytest.approx(1.150, rel=1e-6)


def test_loop_broader_below_22c_and_unchanged_above():
    p = PlantParams()
    widths = {}
    for temp in (19.0, 22.0, 40.0):
        plant = quiet_plant()
        plant.temperature_c = temp
        _, up, down = static_loop(p, plant.hysteresis_scale())
        widths[temp] = (down - up).max()
    assert widths[19.0] > 1.2 * widths[22.0]
    assert widths[40.0] == pytest.approx(widths[22.0])


def test_thermal_expansion_rate_at_one_degree_per_minute():
    # Sec. II-C: heating at 1 °C/min expands the stack by about 0.04 µm/s (20 s measurement).
    plant = quiet_plant()
    plant.temperature_c = 22.0
    x0 = plant.step(np.zeros(8))
    n = int(20 / TS)
    for k in range(n):
        plant.temperature_c = 22.0 + (k + 1) * TS / 60.0
        x = plant.step(np.zeros(8))
    rate = (x - x0) / 20.0
    assert rate == pytest.approx(0.04, rel=0.01)  # constant while heating (Fig. 3f)


def test_disturbance_bounded_and_noise_seeded():
    p = PlantParams(disturbance_um=0.01)
    plant = DPSAPlant(p, TS, np.random.default_rng(5))
    d = np.array([plant.disturbance(k * TS) for k in range(25000)])
    assert np.max(np.abs(d)) <= 0.01 + 1e-12
    a = [DPSAPlant(p, TS, np.random.default_rng(5)).measure() for _ in range(2)]
    assert a[0] == a[1]


def test_chamber_heats_at_its_rate_and_internal_tc_lags():
    ch = Chamber(ChamberParams(tc_noise_c=0.0), np.random.default_rng(0))
    ch.soak_at(22.0)
    ch.set_setpoint(40.0)
    for _ in range(60):
        ch.step(1.0)
    assert ch.air == pytest.approx(23.0, abs=0.05)     # 1 °C/min ramp
    assert ch.internal < ch.body < ch.air               # each lags the one before
    for _ in range(7200):
        ch.step(1.0)
    assert ch.internal == pytest.approx(40.0, abs=0.05)
    with pytest.raises(ValueError, match="setpoint"):
        ch.set_setpoint(500.0)


def test_compiled_plant_step_is_eq_1_to_4_in_numpy():
    # The plant's step is a compiled kernel. Reference: the same period written with numpy
    # from eq. (1)-(4) (PIHysteresisBank for eq. 4, the ZOH matrices for the mechanics),
    # over random volts that leave 0-100 V (clamped), a breakdown, and a cold body (the
    # loop broadens). Expected equal to rounding.
    from firmware_model.physics import zoh_matrices
    p = PlantParams(noise_um=0.0)
    plant = DPSAPlant(p, TS, np.random.default_rng(5))
    plant.temperature_c = 18.0
    bank = PIHysteresisBank(p.pi_weights, p.pi_thresholds, 8)
    ad, bd = zoh_matrices(p.k_m, p.b_m, TS)
    alive, x, t = np.ones(8), np.zeros(2), 0.0
    rng = np.random.default_rng(1)
    for k in range(2000):
        if k == 700:
            plant.break_layer(3)
            alive[3] = 0.0
        v = rng.uniform(-20.0, 120.0, 8)
        u = np.clip(v, 0.0, 100.0)
        h = bank.update(u, plant.hysteresis_scale())
        f = p.d33_um_per_v / p.n_nominal * float(alive @ (plant.psi * u - h)) + plant.disturbance(t)
        x = ad @ x + bd * f
        t += TS
        assert plant.step(v) == pytest.approx(x[0], rel=1e-12, abs=1e-12)
    assert np.allclose(plant.hyst.state, bank.state, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="volts: expected 8 channel voltages"):
        plant.step(np.zeros(7))


def test_step_takes_any_eight_voltages_the_same_way():
    # a list, ints, a strided column of a table: converted, and the same period as a plain
    # float64 vector (the kernel itself reads only C-contiguous float64)
    table = np.tile(np.array([0, 10, 20, 30, 40, 50, 60, 70], dtype=float)[:, None], (1, 3))
    runs = []
    for volts in (table[:, 1], [0, 10, 20, 30, 40, 50, 60, 70], np.arange(0, 80, 10), table[:, 0].copy()):
        plant = DPSAPlant(PlantParams(noise_um=0.0), TS, np.random.default_rng(5))
        runs.append([plant.step(volts) for _ in range(50)])
    assert all(r == runs[-1] for r in runs)
    assert runs[-1][-1] > 0.5


def test_step_measure_is_step_then_measure():
    # the node's one compiled call: same displacement, same readings, same noise stream
    plants = [DPSAPlant(PlantParams(), TS, np.random.default_rng(9)) for _ in range(2)]
    v = np.full(8, 60.0)
    a, b = [], []
    for _ in range(5000):   # past the first 4096-sample noise block
        x, reading = plants[0].step_measure(v)
        a.append(reading)
        assert x == plants[1].step(v)
        b.append(plants[1].measure())
    assert a == b
    assert np.std(np.diff(a[-1000:])) > 0.5 * PlantParams().noise_um   # noise is in there


def test_thermal_expansion_in_the_kernel_is_the_documented_recursion():
    # x = mechanics + x_th with x_th += e dT - x_th ts / tau (tau finite here), dT the
    # body temperature's change since the last period; the compiled period must add
    # exactly that to the same plant without expansion
    kw = dict(disturbance_um=0.0, noise_um=0.0, expansion_tau_s=3.0)
    hot = DPSAPlant(PlantParams(**kw), TS, np.random.default_rng(0))
    cold = DPSAPlant(PlantParams(expansion_um_per_c=0.0, **kw), TS, np.random.default_rng(0))
    e, x_th, prev = PlantParams().expansion_um_per_c, 0.0, None
    v = np.full(8, 30.0)
    for k in range(4000):
        temp = 22.0 + 3.0 * np.sin(k / 300.0)
        hot.temperature_c = cold.temperature_c = temp
        if prev is not None and (temp != prev or x_th):
            x_th += e * (temp - prev) - x_th * TS / 3.0
        prev = temp
        assert hot.step(v) - cold.step(v) == pytest.approx(x_th, abs=1e-12)
    assert hot.x_thermal == pytest.approx(x_th, abs=1e-15) and abs(x_th) > 0.1


def test_disturbance_can_be_changed_and_reaches_the_physics():
    plant = DPSAPlant(PlantParams(noise_um=0.0, disturbance_um=0.02), TS, np.random.default_rng(1))
    moved = [plant.step(np.zeros(8)) for _ in range(2500)]
    assert np.max(np.abs(moved)) > 1e-3            # d(t) alone moves the stack at 0 V
    plant.set_disturbance(0.0)
    for _ in range(5000):                          # let the mechanics ring down
        x = plant.step(np.zeros(8))
    assert abs(x) < 1e-9 and plant.disturbance(1.0) == 0.0
    with pytest.raises(ValueError, match="disturbance_um: expected >= 0"):
        plant.set_disturbance(-1.0)


def test_psi_curve_is_scipys_pchip_inside_and_linear_outside():
    # the node's own PCHIP (no scipy.interpolate at start-up) against scipy's, on the
    # default points and on random monotone and non-monotone ones
    from scipy.interpolate import PchipInterpolator
    from firmware_model.params import PlantParams
    from firmware_model.physics import PsiCurve
    rng = np.random.default_rng(3)
    sets = [PlantParams().psi_points]
    for i in range(200):
        t = np.sort(rng.choice(np.arange(0, 120, 0.5), size=int(rng.integers(2, 8)), replace=False))
        v = rng.normal(1.0, 0.1, len(t)) if i % 2 else 1.0 + np.cumsum(rng.uniform(0, 0.05, len(t)))
        sets.append(tuple(zip(t, v)))
    for pts in sets:
        t = np.array([p[0] for p in pts])
        v = np.array([p[1] for p in pts])
        c, ref = PsiCurve(pts), PchipInterpolator(t, v)
        x = np.concatenate([np.linspace(t[0], t[-1], 97), t])      # the breakpoints too
        np.testing.assert_allclose([c(xx) for xx in x], ref(x), rtol=0, atol=1e-12)
        d = ref.derivative()
        assert c(t[0] - 5) == pytest.approx(v[0] - 5 * d(t[0]), abs=1e-12)
        assert c(t[-1] + 5) == pytest.approx(v[-1] + 5 * d(t[-1]), abs=1e-12)
