"""Tracking controllers on simple plant models inside the tests (no bus)."""
import numpy as np
import pytest

from controllers.hysteresis import PIInverse, PIModel
from controllers.lti import bilinear_ss, tf2ss, tf_bilinear, tf_zoh
from controllers.model import ModelDescription, ModelFileError
from controllers.tracking import DEFAULT_KI, FFFB, MPC, PID, bench_ki

TS = 1 / 2500
G = 0.0675  # µm/V, static plant gain of the six layers


def static_loop(ctrl, r):
    """y[k+1] = G u[k]: a static plant with the one-sample delay of the bench."""
    y, ys, us = 0.0, [], []
    for k in range(len(r) - 11):
        u = ctrl.step(y, r[k:k + 11])
        ctrl.applied(u)
        ys.append(y)
        us.append(u)
        y = G * u
    return np.array(ys), np.array(us)


@pytest.mark.parametrize("num,den", [
    ([9.11], [1.0, 1.2, 2.4, 1.25]),                     # three poles, no zero
    ([2.0, 3.0, 5.0], [1.0, 4.0, 7.0]),                  # biproper: direct feedthrough
    ([0.0, 0.0, 1.0, 2.0], [2.0, 6.0, 8.0, 4.0]),        # leading zeros, den not monic
    ([3.0], [2.0]),                                      # static gain: no states
])
@pytest.mark.filterwarnings("ignore::scipy.signal.BadCoefficients")
def test_lti_helpers_match_scipy_signal(num, den):
    # Our realisation and bilinear map replace scipy.signal (0.5 s to import); they must
    # give scipy's matrices, not only the same transfer function.
    from scipy.signal import cont2discrete
    from scipy.signal import tf2ss as scipy_tf2ss
    ours, ref = tf2ss(num, den), scipy_tf2ss(num, den)
    for m_ours, m_ref in zip(ours, ref):
        assert m_ours.shape == m_ref.shape
        np.testing.assert_allclose(m_ours, m_ref, rtol=1e-12, atol=0)
    if np.any(ours[0]):
        dt = 1e-3
        got = bilinear_ss(*ours, dt)
        want = cont2discrete(ref, dt, method="bilinear")[:4]
        for m_ours, m_ref in zip(got, want):
            np.testing.assert_allclose(m_ours, m_ref, rtol=1e-10, atol=1e-14)


def test_tf_bilinear_of_the_model_matches_the_scipy_path():
    # The model's eq. (20) polynomials span 12 decades; tf_bilinear maps them in scaled time.
    from scipy.signal import cont2discrete
    from scipy.signal import tf2ss as scipy_tf2ss
    md = ModelDescription()
    num, den = np.asarray(md.g_num, float), np.asarray(md.g_den, float)
    w0 = 1 / TS
    scale = lambda p: p * w0 ** np.arange(len(p) - 1, -1, -1)
    num_s = scale(np.concatenate([np.zeros(len(den) - len(num)), num]))
    den_s = scale(den)
    want = cont2discrete(scipy_tf2ss(num_s / den_s[0], den_s / den_s[0]), TS * w0, method="bilinear")[:4]
    for got, ref in zip(tf_bilinear(num, den, TS), want):
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-15)


def test_tf2ss_rejects_improper_and_zero_denominators():
    with pytest.raises(ValueError, match="proper"):
        tf2ss([1.0, 0.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="denominator"):
        tf2ss([1.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="proper"):
        tf_bilinear([1.0, 0.0, 0.0], [1.0, 1.0], TS)


def test_paper_ki_in_physical_units():
    # 1000 (DAC V)/(sensor V s) x 0.7 sensor V/µm x 10 (amplifier) = 7000 V/(µm s)
    assert bench_ki(1000.0) == pytest.approx(7000.0)
    assert DEFAULT_KI == pytest.approx(7000.0)


def test_integral_loop_steady_state_and_bandwidth():
    pid = PID(ts=TS)
    ys, _ = static_loop(pid, np.full(3000, 3.0))
    assert ys[-1] == pytest.approx(3.0, abs=1e-9)
    # integral loop on a static gain: first order, bandwidth wc = ki G = 472.5 rad/s (75.2 Hz).
    wc = DEFAULT_KI * G
    f = wc / (2 * np.pi)
    t = np.arange(int(1.0 / TS)) * TS
    r = 1.0 + np.sin(2 * np.pi * f * t)
    ys, _ = static_loop(PID(ts=TS), r)
    amp = (ys[-1250:].max() - ys[-1250:].min()) / 2
    assert amp == pytest.approx(1 / np.sqrt(2), rel=0.1)


def test_pid_limits_and_anti_windup():
    pid = PID(ts=TS)
    r = np.concatenate([np.full(1250, 10.0), np.full(1250, 3.0)])  # 10 µm is out of reach (6.75 max)
    ys, us = static_loop(pid, r)
    assert us.max() <= 100.0 and us.min() >= 0.0
    assert pid.integral <= 100.0 + 1e-9                # did not wind up while saturated
    k = 1250 + int(0.02 / TS)                          # 20 ms after the reference came back in reach
    assert ys[k] == pytest.approx(3.0, abs=0.05)


def g_plant(model):
    a, b, c, _ = tf_zoh(model.g_num, model.g_den, TS)
    return a, b[:, 0], c[0]


def closed_loop_on_g(mpc, r):
    """The MPC against its own model G(s); returns the commands."""
    a, b, c = g_plant(ModelDescription())
    x = np.zeros(3)
    us = []
    for k in range(len(r) - 11):
        u = mpc.step(float(c @ x), r[k:k + 11])
        mpc.applied(u)
        us.append(u)
        x = a @ x + b * u
    return np.array(us)


def test_mpc_respects_bounds():
    mpc = MPC(ts=TS)
    t = np.arange(2000) * TS
    us = closed_loop_on_g(mpc, 5 + 6 * np.sin(2 * np.pi * 20 * t))   # -1..11 µm: both bounds active
    assert us.min() >= 0.0 and us.max() <= 100.0
    assert np.isclose(us.min(), 0.0) and np.isclose(us.max(), 100.0)  # it did hit both
    assert mpc.failures == 0


def test_mpc_matches_the_unconstrained_closed_form_when_no_bound_is_active():
    mpc = MPC(ts=TS, ki=0.0, eps=1e-9, max_iter=20000)
    for _ in range(500):          # the model's state after holding 40 V (2.93 µm)
        mpc.applied(40.0)
    ref = np.full(11, 3.0)
    qv, lo, hi = mpc.qp_terms(2.9, ref)
    closed = -np.linalg.solve(mpc.hess, qv)
    assert np.all(closed > lo) and np.all(closed < hi)  # the test is only valid if no bound binds
    x = mpc.solve_qp(2.9, ref)
    assert x == pytest.approx(closed, abs=1e-4)


def test_mpc_exact_shortcut_gives_osqps_commands_and_leaves_active_bounds_to_osqp():
    # the same closed loop three times: closed form where no bound binds and the compiled
    # box QP where one does (the default); closed form and OSQP (the box QP given no
    # iteration); OSQP on every step. The reference reaches both bounds, so every path is taken
    t = np.arange(1500) * TS
    r = 5 + 6 * np.sin(2 * np.pi * 20 * t)
    runs = {}
    for name in ("box", "closed+osqp", "osqp"):
        mpc = MPC(ts=TS, eps=1e-9, max_iter=20000, exact_shortcut=name != "osqp")
        if name == "closed+osqp":
            mpc.box_max_iter = 0
        runs[name] = (closed_loop_on_g(mpc, r), mpc)
    (u_box, box), (u_fast, fast), (u_osqp, osqp_only) = runs["box"], runs["closed+osqp"], runs["osqp"]
    assert box.exact > 0 and box.active_set > 0 and box.solves == 0   # the box QP settled every QP step
    assert 0 < box.active_set_first <= box.active_set and fast.active_set_first == 0
    assert fast.exact > 0 and fast.active_set == 0 and fast.solves > 0
    assert osqp_only.exact == 0 and osqp_only.active_set == 0 and osqp_only.solves == len(u_osqp)
    assert np.max(np.abs(u_fast - u_osqp)) < 1e-3             # V, over the whole run
    assert np.max(np.abs(u_box - u_osqp)) < 1e-5              # the exact solve is OSQP's, closer
    # the run hit both bounds (where a QP had to answer); the exact solve puts the
    # command on the bound itself
    assert u_box.min() == u_fast.min() == u_osqp.min() == 0.0
    assert u_box.max() == u_fast.max() == u_osqp.max() == 100.0


def _kkt_residual(h, qv, lo, hi, x):
    """The largest violation of the box QP's KKT conditions at x (numpy, independent of
    the compiled solve): bounds, and the gradient's sign on each active bound / zero on
    each free move."""
    g = h @ x + qv
    at_lo, at_hi = np.isclose(x, lo, rtol=0, atol=1e-9), np.isclose(x, hi, rtol=0, atol=1e-9)
    free = ~(at_lo | at_hi)
    viol = [np.max(np.maximum(lo - x, 0)), np.max(np.maximum(x - hi, 0))]
    viol.append(np.max(np.abs(g[free]), initial=0.0) / (1 + np.max(np.abs(qv))))
    viol.append(np.max(np.maximum(-g[at_lo], 0), initial=0.0) / (1 + np.max(np.abs(qv))))
    viol.append(np.max(np.maximum(g[at_hi], 0), initial=0.0) / (1 + np.max(np.abs(qv))))
    return max(viol)


def test_box_qp_solves_the_mpcs_qp_exactly_where_bounds_bind():
    # QPs of a closed loop that drives into both bounds, from many states: the compiled
    # solve must meet the KKT conditions and agree with OSQP run to a tight tolerance
    from controllers.tracking import _box_qp
    mpc = MPC(ts=TS, eps=1e-10, max_iter=50000)
    a, b, c = g_plant(ModelDescription())
    rng = np.random.default_rng(7)
    x = np.zeros(3)
    checked = iters_max = 0
    m = mpc.m
    act, free = np.zeros(m, np.int64), np.zeros(m, np.int64)
    z, rhs, xq, chol = np.zeros(m), np.zeros(m), np.zeros(m), np.zeros((m, m))
    for k in range(3000):
        ref = np.full(11, rng.uniform(-2.0, 9.0)) + rng.normal(0, 0.5, 11)   # some out of reach
        y = float(c @ x)
        qv, lo, hi = mpc.qp_terms(y, ref)
        lo, hi = float(lo[0]), float(hi[0])
        inside = mpc._unconstrained(y, ref)   # also fills w for this step
        if inside is None:
            ok, iters = _box_qp(mpc.hess, mpc._gain, mpc._w, lo, hi, act, free, z, rhs, xq, chol, 2 * m)
            assert ok, f"QP {k} not certified"
            iters_max = max(iters_max, iters)
            assert _kkt_residual(mpc.hess, qv, lo, hi, xq) < 1e-7
            ref_x = mpc.solve_qp(y, ref)
            assert np.max(np.abs(xq - ref_x)) < 1e-4, k     # OSQP at eps 1e-10
            checked += 1
        u = mpc.step(y, ref)
        mpc.applied(u)
        x = a @ x + b * u
    assert checked > 300            # bounds bound often enough for the test to mean something
    assert iters_max >= 2           # and the first active set was not always the answer


def test_box_qp_hands_an_uncertified_qp_to_osqp():
    # with no iteration allowed nothing is certified: OSQP answers, the command is OSQP's
    mpc, ref = MPC(ts=TS), np.full(11, 20.0)   # beyond the stroke: the upper bound binds
    u_box = MPC(ts=TS).step(0.0, ref)
    mpc.box_max_iter = 0
    u = mpc.step(0.0, ref)
    assert mpc.solves == 1 and mpc.active_set == 0
    assert u == pytest.approx(u_box, abs=1e-3)


#: each controller, the state that must come out the same both ways, and the MPC paths the drive takes
STATE = {"mpc": (lambda: MPC(ts=TS), ("x", "u_prev", "integral", "exact", "solves", "active_set", "failures"), "closed form and box QP"),
         "mpc-osqp": (lambda: MPC(ts=TS, exact_shortcut=False), ("x", "u_prev", "integral", "exact", "solves", "active_set", "failures"),
                      "OSQP"),
         "pid": (lambda: PID(ts=TS), ("integral", "_y_prev", "saturated"), None),
         "fffb": (lambda: FFFB(ts=TS), ("x", "integral", "u_prev", "last_ff"), None)}


@pytest.mark.parametrize("kind", STATE)
def test_step_applied_is_step_then_applied(kind):
    # the fault-tolerant loop calls step_applied (the MPC fuses the model advance into the
    # closed form); it must be step + applied exactly, through both MPC paths (bounds hit)
    t = np.arange(1500) * TS
    r = 5 + 6 * np.sin(2 * np.pi * 20 * t)
    a, b, c = g_plant(ModelDescription())
    make, state, paths = STATE[kind]
    runs = []
    for fused in (False, True):
        ctrl, x, us = make(), np.zeros(3), []
        for k in range(len(r) - 11):
            y = float(c @ x)
            if fused:
                u = ctrl.step_applied(y, r[k:k + 11])
            else:
                u = ctrl.step(y, r[k:k + 11])
                ctrl.applied(u)
            us.append(u)
            x = a @ x + b * u
        runs.append((us, ctrl))
    (u_pair, pair), (u_fused, fused) = runs
    assert u_pair == u_fused                                   # bit for bit
    assert max(u_pair) > 99.0 and min(u_pair) < 1.0                # near or at both limits
    for name in state:
        assert np.array_equal(getattr(pair, name), getattr(fused, name)), name
    if paths == "closed form and box QP":
        assert fused.exact > 0 and fused.active_set > 0        # both paths were taken
    elif paths == "OSQP":
        assert fused.exact == 0 and fused.solves > 0


def test_mpc_shortcut_pads_a_short_preview_like_the_qp():
    mpc = MPC(ts=TS, ki=0.0, eps=1e-9, max_iter=20000)
    for _ in range(500):
        mpc.applied(40.0)
    ref = np.array([3.0, 3.0, 3.05])          # the profile's last samples: 2 of 10 ahead
    closed = mpc._unconstrained(2.9, ref)
    assert closed is not None
    assert closed == pytest.approx(mpc.solve_qp(2.9, ref)[0], abs=1e-4)


def test_mpc_tracks_its_own_model_at_100_hz_with_preview():
    mpc = MPC(ts=TS)
    a, b, c = g_plant(ModelDescription())
    x = np.zeros(3)
    t = np.arange(3000) * TS
    r = 3.5 - 2.8 * np.cos(2 * np.pi * 100 * t)
    err = []
    for k in range(len(r) - 11):
        y = float(c @ x)
        err.append(r[k] - y)
        u = mpc.step(y, r[k:k + 11])
        mpc.applied(u)
        x = a @ x + b * u
    assert np.sqrt(np.mean(np.square(err[1000:]))) < 0.1  # µm, 3.6 % of the 2.8 µm amplitude


def _fallback(mpc, y, ref):
    """The documented fallback of a failed solve: the unconstrained minimiser's first move
    plus the integral, clipped to the bounds."""
    from controllers.tracking import _mpc_unconstrained
    _, z0 = _mpc_unconstrained(mpc._gain, mpc._w, mpc.x, y, np.asarray(ref, float), mpc.p, mpc.u_prev,
                               -np.inf, np.inf)
    return min(max(z0 + mpc.integral, mpc.u_min), mpc.u_max)


def test_mpc_falls_back_to_the_clipped_unconstrained_move_when_the_solver_fails():
    mpc = MPC(ts=TS, exact_shortcut=False)   # OSQP on every step
    u_good = mpc.step(0.0, np.full(11, 2.0))
    mpc.applied(u_good)
    mpc.solver.update_settings(max_iter=1, check_termination=1)  # cannot converge now
    ref = np.full(11, 6.0)
    u = mpc.step(0.0, ref)
    assert mpc.failures == 1 and mpc.last_status == 7      # OSQP_MAX_ITER_REACHED, counted
    assert u == pytest.approx(_fallback(mpc, 0.0, ref)) and u != pytest.approx(u_good)
    assert 0.0 <= u <= 100.0


def test_pi_inverse_cancels_the_pi_model():
    m = ModelDescription()
    inv = PIInverse(m.pi_weights, m.pi_thresholds)
    model = PIModel(m.pi_weights, m.pi_thresholds)
    rng = np.random.default_rng(3)
    # random walk of linear inputs inside what 0-100 V can reach on every branch
    v = np.clip(50 + np.cumsum(rng.normal(0, 2.0, 4000)), 5, 90)
    err = []
    for vk in v:
        u = inv.step(vk)
        err.append(u - model.step(u) - vk)
    assert np.max(np.abs(err)) < 1e-6   # V; the fixed point converges to 1e-9 per step


def test_fffb_npz_ignore_finds_the_rhp_zeros_and_tracks_the_model_open_loop():
    m = ModelDescription()
    ff = FFFB(m, ts=TS, ki=0.0)
    assert sorted(np.round(ff.nmp_zeros.imag)) == [-11702.0, 11702.0]
    assert np.allclose(ff.nmp_zeros.real, 8226.86, atol=0.5)
    # plant = PI model followed by d33 * Gn(s) (with G's feedthrough, held input)
    pi = PIModel(m.pi_weights, m.pi_thresholds)
    a, b, c, d = tf_zoh(m.g_num, m.g_den, TS)
    b, c, d = b[:, 0], c[0], float(d[0, 0])
    dc = m.g_dc_gain
    x = np.zeros(3)
    t = np.arange(5000) * TS
    r = 3.5 - 2.8 * np.cos(2 * np.pi * 10 * t)
    err, v = [], 0.0
    for k in range(len(r) - 11):
        y = m.d33_um_per_v * (float(c @ x) + d * v) / dc
        err.append(r[k] - y)
        u = ff.step(y, r[k:k + 11])
        v = u - pi.step(u)
        x = a @ x + b * v
    assert np.sqrt(np.mean(np.square(err[1000:]))) < 0.05  # µm at 10 Hz without any feedback


def test_fffb_compiled_filter_step_is_the_state_space_formula():
    # the feedforward's inverse filter runs in one compiled call; it must be
    # v = C x + D r, x <- A x + B r of the filter's own (A, B, C, D), and feedforward()
    # that filter followed by the PI inverse of v / d33
    from controllers.tracking import _lti_output_advance
    m = ModelDescription()
    ff, ff2 = FFFB(m, ts=TS, ki=0.0), FFFB(m, ts=TS, ki=0.0)
    inv = PIInverse(m.pi_weights, m.pi_thresholds)
    a, b, c, d = ff._ab
    x_ref, x = np.zeros(ff.a.shape[0]), np.zeros(ff.a.shape[0])
    rng = np.random.default_rng(4)
    for r in rng.uniform(0.0, 7.0, 3000):
        v_ref = float(ff.c[0] @ x_ref + ff.d[0, 0] * r)
        x_ref = ff.a @ x_ref + ff.b[:, 0] * r
        v = _lti_output_advance(a, b, c, d, x, r)
        assert v == pytest.approx(v_ref, rel=1e-9, abs=1e-12)
        assert np.allclose(x, x_ref, rtol=1e-9, atol=1e-12)
        assert ff2.feedforward(r) == inv.step(v / ff2.d33)
    assert np.array_equal(ff2.x, x)


def test_model_file_round_trip_and_clear_errors(tmp_path):
    m = ModelDescription(k_m=1.5e7, psi={22.0: 1.0, 40.0: 1.07}, source="test")
    p = tmp_path / "model.toml"
    m.save(p)
    back = ModelDescription.load(p)
    assert back == m
    p.write_text("bogus = 1\n" + p.read_text())
    with pytest.raises(ModelFileError, match="unknown key 'bogus'"):
        ModelDescription.load(p)
    p.write_text('k_m = "fast"\n')
    with pytest.raises(ModelFileError, match="k_m: expected a number"):
        ModelDescription.load(p)
    p.write_text('pi_weights = [0.5, 0.1]\npi_thresholds = [0.0, -3.0]\n')
    with pytest.raises(ModelFileError, match=r"pi_thresholds\[1\]: expected a finite number 0..100 \(eq. 4: >= 0\), got -3.0"):
        ModelDescription.load(p)
    p.write_text('g_num = [1.0]\ng_den = [1.0, -5.0, 6.0]\n')
    with pytest.raises(ModelFileError, match="stable"):
        ModelDescription.load(p)


def test_mpc_hands_a_swallowed_ctrl_c_back_to_python(monkeypatch):
    # OSQP catches SIGINT inside a solve and returns OSQP_SIGINT; the MPC must re-raise it
    import signal
    seen = []
    prev = signal.signal(signal.SIGINT, lambda *a: seen.append(a[0]))
    try:
        mpc = MPC(ts=TS, exact_shortcut=False)
        u0 = mpc.step(0.0, np.full(11, 2.0))
        mpc.applied(u0)
        monkeypatch.setattr(mpc, "_solve", lambda q, lo, hi: (10, float("nan")))
        u = mpc.step(0.0, np.full(11, 3.0))
    finally:
        signal.signal(signal.SIGINT, prev)
    assert seen == [signal.SIGINT]
    assert u == pytest.approx(_fallback(mpc, 0.0, np.full(11, 3.0))) and mpc.failures == 1


def test_compiled_pi_model_is_eq_4_operator_by_operator():
    # PIModel steps through a compiled loop; reference: eq. (4) per operator in plain Python,
    # max(u - r, min(u + r, s)), over a random walk that reverses often.
    m = ModelDescription()
    pi = PIModel(m.pi_weights, m.pi_thresholds)
    state = [0.0] * len(m.pi_thresholds)
    u = 0.0
    rng = np.random.default_rng(4)
    for _ in range(3000):
        u = float(np.clip(u + rng.normal(0, 8), -5, 105))
        state = [max(u - r, min(u + r, s)) for s, r in zip(state, m.pi_thresholds)]
        h = sum(w * s for w, s in zip(m.pi_weights, state))
        peek = pi.peek(u)
        assert pi.step(u) == pytest.approx(h, abs=1e-12) and peek == pytest.approx(h, abs=1e-12)
    assert np.allclose(pi.state, state, atol=1e-12)


@pytest.mark.parametrize("path", ["box", "osqp"])
def test_mpc_integral_is_held_while_the_command_sits_on_a_bound(path):
    # a reference out of reach: the command goes to 100 V and stays; the anti-windup must
    # then hold the integral. OSQP stops within its eps of the bound (99.99999999 V); the
    # command is snapped to the bound, else the integral wound up at every saturation
    mpc = MPC(ts=TS, exact_shortcut=path == "box")
    ref = np.full(11, 20.0)
    us, integrals = [], []
    for _ in range(60):
        us.append(mpc.step_applied(0.0, ref))
        integrals.append(mpc.integral)
    assert us[-1] == 100.0 and all(u == 100.0 for u in us[5:])
    assert integrals[-1] == integrals[5] > 0.0       # held once on the bound
    assert (mpc.active_set if path == "box" else mpc.solves) > 0


def test_a_qp_command_within_a_millionth_of_the_range_of_a_bound_is_the_bound():
    mpc = MPC(ts=TS)
    ui = -47.24408867569316                  # an integral term for which the bound does not come back
    assert (100.0 - ui) + ui < 100.0         # (u_max - u_I) + u_I: floating point need not give u_max
    for u, expected in ((100.0 - 1e-14, 100.0), ((100.0 - ui) + ui, 100.0), (99.99999999, 100.0),
                        (100.5, 100.0), (1e-12, 0.0), (-3.0, 0.0), (99.9998, 99.9998), (0.0002, 0.0002)):
        assert mpc._on_bound(u) == expected, u


def test_the_box_qp_certifies_nothing_from_a_non_finite_input():
    # what the closed form left in w is not finite: no command comes from the box QP (the
    # step goes to OSQP's path, whose failures fall back to a clipped finite move)
    mpc = MPC(ts=TS)
    ref = np.full(11, 20.0)                 # beyond the stroke: a bound binds
    mpc._unconstrained(0.0, ref)            # fills w for this step
    assert mpc._box_step() == 100.0 and mpc.active_set == 1
    mpc._w[:] = np.nan
    assert mpc._box_step() is None and mpc.active_set == 1
