"""Tracking controllers: integral/PID, MPC (OSQP) and feedforward + feedback.

Every controller is a deterministic stepwise object::

    u = ctrl.step(y, ref)       # y: measured displacement (µm) at sample k
                                # ref: reference r[k], r[k+1], ..., r[k+p] (µm)
    ctrl.applied(u_applied)     # optional: the command actually applied (V)

and returns the per-layer voltage u (V, within [u_min, u_max]) shared by the active
layers (eq. 16). Units: displacement µm, voltage V, time s.

Trap 3 (units of k_i). The paper's k_i = 1000 acts on bench signals: sensor volts in,
DAC volts out. On this bench the sensor gives 0.7 V/µm and the amplifier x10, so the
physical gain is 1000 * 0.7 * 10 = 7000 V/(µm s), the default here; ``bench_ki`` does
the conversion for any other sensor. With 1000 V/(µm s) the 1 Hz RMSE is several times
the paper's.
"""
from __future__ import annotations

import signal

import numpy as np
import osqp
import scipy.sparse as sp
from numba import njit

from .hysteresis import PIInverse
from .inverse import npz_ignore_inverse
from .lti import tf_bilinear, tf_zoh
from .model import ModelDescription

OSQP_SIGINT = 10  # osqp.SolverStatus.OSQP_SIGINT
UPDATE_FAILED = -100   # our status for an OSQP update that refused its data


class _quiet_stdout:
    """Keep OSQP's messages off the user's stdout for a block: its extension prints errors
    whatever ``verbose`` says, through Python's ``sys.stdout`` and through C's stdout (file
    descriptor 1), so both are pointed at nothing. Only around the QP path (about 1 % of
    MPC steps); it costs a few µs."""

    _null = None

    def __enter__(self):
        import io
        import os
        import sys
        try:
            sys.stdout.flush()
        except (OSError, ValueError, AttributeError):
            pass
        self._py = sys.stdout
        sys.stdout = io.StringIO()
        if _quiet_stdout._null is None:
            _quiet_stdout._null = os.open(os.devnull, os.O_WRONLY)
        try:
            self._saved = os.dup(1)
        except OSError:
            self._saved = None
            return self
        os.dup2(_quiet_stdout._null, 1)
        return self

    def __exit__(self, *exc):
        import os
        import sys
        sys.stdout = self._py
        if self._saved is not None:
            _c_fflush()          # C's stdout buffer too, before fd 1 points back at the user
            os.dup2(self._saved, 1)
            os.close(self._saved)
        return False


def _c_fflush() -> None:
    try:
        import ctypes
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass
PAPER_KI_BENCH = 1000.0  # (DAC V) / (sensor V * s), Sec. VI-D


def bench_ki(ki_bench: float = PAPER_KI_BENCH, *, sensor_v_per_um: float = 0.7, amplifier_gain: float = 10.0) -> float:
    """Convert an integral gain on bench signals to V/(µm s)."""
    return ki_bench * sensor_v_per_um * amplifier_gain


DEFAULT_KI = bench_ki()  # 7000 V/(µm s)


class PID:
    """u = kp e + ki ∫e dt + kd de/dt, e = r - y, with output limits and anti-windup.

    Gains: kp [V/µm], ki [V/(µm s)], kd [V s/µm]. Paper (eq. 19): kp = kd = 0,
    ki = 1000 on bench signals = 7000 V/(µm s) here (trap 3).
    Anti-windup by conditional integration: the integrator does not move further into
    a limit the output already sits at. The derivative acts on the measurement (no
    kick on reference steps).
    """

    def __init__(self, *, ts: float, kp: float = 0.0, ki: float = DEFAULT_KI, kd: float = 0.0,
                 u_min: float = 0.0, u_max: float = 100.0, integral0: float = 0.0):
        if ts <= 0:
            raise ValueError(f"ts: expected > 0 s, got {ts}")
        if u_min >= u_max:
            raise ValueError(f"u_min/u_max: expected u_min < u_max, got {u_min} and {u_max}")
        self.ts, self.kp, self.ki, self.kd = ts, kp, ki, kd
        self.u_min, self.u_max = u_min, u_max
        self.integral = integral0
        self._y_prev: float | None = None
        self.saturated = 0

    def step(self, y: float, ref) -> float:
        r = ref[0] if np.ndim(ref) else ref
        e = r - y
        d = 0.0 if self._y_prev is None or self.kd == 0 else -self.kd * (y - self._y_prev) / self.ts
        self._y_prev = y
        cand = self.integral + self.ki * e * self.ts
        u_unsat = self.kp * e + cand + d
        if (u_unsat > self.u_max and e > 0) or (u_unsat < self.u_min and e < 0):
            u_unsat = self.kp * e + self.integral + d  # hold the integrator
        else:
            self.integral = cand
        u = min(max(u_unsat, self.u_min), self.u_max)
        self.saturated += u != u_unsat
        return u

    def stats(self) -> dict:
        """Counts of the controller's own (none: an integral loop cannot fail)."""
        return {}

    def applied(self, u: float) -> None:  # noqa: D401 - interface
        pass

    def correct_applied(self, sent: float, actual: float) -> None:
        """The node held ``actual`` instead of ``sent``: a PID keeps no model of its command."""

    def hold(self, u: float, ref) -> None:
        """A sample without a measurement: the integral waits (nothing to integrate)."""


    def step_applied(self, y: float, ref) -> float:
        """``step`` then ``applied`` (a PID keeps nothing of the applied command)."""
        return self.step(y, ref)


@njit("Tuple((boolean, float64))(float64[:, ::1], float64[::1], float64[::1], float64, float64[::1], int64, float64, float64, float64)", cache=True, nogil=True)
def _mpc_unconstrained(gain, w, x, y, ref, p, u_prev, lo, hi):  # pragma: no cover - compiled
    """U* = gain @ w with w = (x, y, r_{k+1..k+p}, u_{k-1}), a short preview held at its
    last value (as ``MPC.qp_terms`` pads it). Returns (inside, u*_k): inside is False as
    soon as one move of U* leaves [lo, hi]."""
    n = x.shape[0]
    for i in range(n):
        w[i] = x[i]
    w[n] = y
    nr = ref.shape[0] - 1
    last = ref[nr] if nr >= 1 else ref[0]
    for i in range(p):
        w[n + 1 + i] = ref[1 + i] if i < nr else last
    w[n + 1 + p] = u_prev
    z0 = 0.0
    for i in range(gain.shape[0]):
        z = 0.0
        for j in range(gain.shape[1]):
            z += gain[i, j] * w[j]
        if z < lo or z > hi:
            return False, 0.0
        if i == 0:
            z0 = z
    return True, z0


@njit("Tuple((boolean, float64, float64))(float64[:, ::1], float64[::1], float64[::1], float64, float64[::1], int64, "
      "float64, float64, float64, float64, float64, float64)", cache=True, nogil=True)
def _mpc_exact_step(gain, w, x, y, ref, p, u_prev, integral, ki, ts, u_min, u_max):  # pragma: no cover - compiled
    """``MPC.step`` up to the QP: the conditionally integrated u_I, then the closed form.
    Returns (inside, u, u_I); when not inside, the caller solves the QP with u_I."""
    e = ref[0] - y
    if ki != 0.0:
        if not ((u_prev >= u_max and e > 0) or (u_prev <= u_min and e < 0)):
            integral = integral + ki * e * ts   # conditional integration (anti-windup)
    ok, z0 = _mpc_unconstrained(gain, w, x, y, ref, p, u_prev, u_min - integral, u_max - integral)
    return ok, min(max(z0 + integral, u_min), u_max), integral


@njit("Tuple((boolean, int64))(float64[:, ::1], float64[:, ::1], float64[::1], float64, float64, int64[::1], "
      "int64[::1], float64[::1], float64[::1], float64[::1], float64[:, ::1], int64)", cache=True, nogil=True)
def _box_qp(hess, gain, w, lo, hi, act, free, z, rhs, x, chol, max_iter):  # pragma: no cover - compiled
    """The MPC's QP  min 1/2 U'HU + q'U  s.t. lo <= U <= hi,  with q = -H U* and
    U* = gain @ w the unconstrained minimiser (w as ``_mpc_unconstrained`` left it),
    solved exactly by the primal-dual active-set method and certified by its KKT
    conditions. U is left in ``x``.

    Start: the bounds U* violates (``act``: -1 at lo, +1 at hi, 0 free). Each iteration
    fixes the active moves at their bounds, solves H_FF U_F = (H U*)_F - H_FA U_A for the
    free ones (Cholesky in ``chol``) and checks every free move within its bounds and
    every active bound's multiplier of the right sign (g = H (U - U*): g_i >= 0 at lo,
    g_i <= 0 at hi), each to 1e-9 relative. When both hold, U (clipped to the box) is the
    QP's unique solution (H > 0). Otherwise free moves outside the box become active,
    active bounds with a wrong-signed multiplier are released, and again. Returns
    (certified, iterations); not certified within ``max_iter`` iterations, the caller
    solves with OSQP. ``act``, ``free``, ``z``, ``rhs`` (length m) and ``chol`` (m x m)
    are scratch, allocated once by the caller."""
    m = hess.shape[0]
    for i in range(m):
        s = 0.0
        for j in range(w.shape[0]):
            s += gain[i, j] * w[j]
        z[i] = s
        act[i] = -1 if s < lo else (1 if s > hi else 0)
    scale = 1.0 + max(abs(lo), abs(hi))
    hmax = 0.0
    for i in range(m):
        for j in range(m):
            hmax = max(hmax, abs(hess[i, j]))
    tol_x = 1e-9 * scale
    for it in range(max_iter):
        nf = 0
        for i in range(m):
            x[i] = lo if act[i] < 0 else (hi if act[i] > 0 else 0.0)
            if act[i] == 0:
                free[nf] = i
                nf += 1
        for a in range(nf):          # (H U*)_F - H_FA U_A
            i = free[a]
            r = 0.0
            for j in range(m):
                r += hess[i, j] * (z[j] - x[j])
            rhs[a] = r
        for a in range(nf):          # H_FF = L L'
            for b in range(a + 1):
                s = hess[free[a], free[b]]
                for c in range(b):
                    s -= chol[a, c] * chol[b, c]
                if a == b:
                    if s <= 0.0:
                        return False, it + 1     # not positive definite (never for H > 0)
                    chol[a, a] = np.sqrt(s)
                else:
                    chol[a, b] = s / chol[b, b]
        for a in range(nf):          # L y = rhs, then L' U_F = y
            s = rhs[a]
            for c in range(a):
                s -= chol[a, c] * rhs[c]
            rhs[a] = s / chol[a, a]
        for a in range(nf - 1, -1, -1):
            s = rhs[a]
            for c in range(a + 1, nf):
                s -= chol[c, a] * rhs[c]
            rhs[a] = s / chol[a, a]
        xmax = 0.0
        for a in range(nf):
            x[free[a]] = rhs[a]
        for i in range(m):
            xmax = max(xmax, abs(x[i]))
        tol_g = 1e-9 * (1.0 + hmax * (xmax + scale))
        changed = False
        for i in range(m):
            if act[i] == 0:
                if x[i] < lo - tol_x:
                    act[i], changed = -1, True
                elif x[i] > hi + tol_x:
                    act[i], changed = 1, True
            else:
                g = 0.0
                for j in range(m):
                    g += hess[i, j] * (x[j] - z[j])
                if (act[i] < 0 and g < -tol_g) or (act[i] > 0 and g > tol_g):
                    act[i], changed = 0, True
        if not changed:
            for i in range(m):
                x[i] = min(max(x[i], lo), hi)
            return True, it + 1
    return False, max_iter


@njit("void(float64[:, ::1], float64[::1], float64[::1], float64)", cache=True, nogil=True)
def _lti_advance(a, b, x, u):  # pragma: no cover - compiled
    """x <- A x + b u in place."""
    n = x.shape[0]
    tmp = np.empty(n)
    for i in range(n):
        acc = b[i] * u
        for j in range(n):
            acc += a[i, j] * x[j]
        tmp[i] = acc
    for i in range(n):
        x[i] = tmp[i]


@njit("Tuple((boolean, float64, float64))(float64[:, ::1], float64[::1], float64[::1], float64[:, ::1], "
      "float64[::1], float64, float64[::1], int64, float64, float64, float64, float64, float64, float64)",
      cache=True, nogil=True)
def _mpc_exact_advance(gain, w, x, a, b, y, ref, p, u_prev, integral, ki, ts, u_min, u_max):  # pragma: no cover
    """``_mpc_exact_step``, and when the closed form settles the step, also the model
    advance of ``MPC.applied`` with that command (x <- A x + b u)."""
    ok, u, integral = _mpc_exact_step(gain, w, x, y, ref, p, u_prev, integral, ki, ts, u_min, u_max)
    if ok:
        _lti_advance(a, b, x, u)
    return ok, u, integral


@njit("float64(float64[:, ::1], float64[::1], float64[::1], float64, float64[::1], float64)", cache=True, nogil=True)
def _lti_output_advance(a, b, c, d, x, u):  # pragma: no cover - compiled
    """y = c x + d u, then x <- A x + b u in place; returns y."""
    y = d * u
    for j in range(x.shape[0]):
        y += c[j] * x[j]
    _lti_advance(a, b, x, u)
    return y


def _ref_vector(ref) -> np.ndarray:
    """The reference as the kernels take it: a non-empty C-contiguous float64 vector."""
    if (type(ref) is np.ndarray and ref.dtype == np.float64 and ref.ndim == 1 and ref.shape[0]
            and ref.flags.c_contiguous):
        return ref   # the loop's own slices of the profile: nothing to convert
    ref = np.ascontiguousarray(np.atleast_1d(np.asarray(ref, dtype=float)))
    if ref.ndim != 1 or not ref.shape[0]:
        raise ValueError(f"ref: expected r[k] (a number) or r[k], r[k+1], ... (1-D), got shape {ref.shape}")
    return ref


class MPC:
    """MPC on the nominal G(s) of eq. (20) with integral action, solved with OSQP.

    Model: G(s) discretised by ZOH at ts (trap 7: G, not Table I, as the paper says;
    its 1.3 kHz resonance and RHP zeros differ from the plant). G's feedthrough
    1.441e-3 µm/V (2 % of its DC gain) is dropped so that the prediction is causal.
    The state is estimated by running the model on the applied commands; the output
    disturbance d = y - C x is taken constant over the horizon (offset-free).

    QP over U = (u_k .. u_{k+m-1}), u held after m:
        min  sum_{i=1..p} q (y_{k+i} - r_{k+i})^2 + r_du sum (u_{k+i} - u_{k+i-1})^2
        s.t. u_min - u_I <= u_{k+i} <= u_max - u_I
    with the integral term u_I = ki ∫e dt added to u_k (ki default 1000 V/(µm s):
    the integral removes what the model cannot). Units: q [1/µm^2], r_du [1/V^2].
    Set up once; per step only q and the bounds change (warm started). The solver
    status is checked every step; on failure the last good command is held and
    counted in ``failures``. OSQP catches SIGINT during a solve; an interrupted solve
    re-raises it, so Ctrl-C reaches the bench (found by the Ctrl-C test: the signal was
    silently eaten whenever it landed inside a solve).

    Decision (exact shortcut, ``exact_shortcut=True``, the default): the QP is strictly
    convex (H > 0) with box constraints only, so when the unconstrained minimiser
    U* = -H^-1 q lies inside the box it *is* the QP's solution. U* is linear in
    (x, y, r_{k+1..k+p}, u_{k-1}); one precomputed matrix-vector product gives it
    (compiled: under a microsecond). OSQP is called only when U* leaves the box, i.e. when a bound is
    active, and its status is checked as before. The command equals OSQP's to
    OSQP's tolerance (tested); ``exact_shortcut=False`` solves every step with OSQP.
    ``solves`` counts OSQP solves, ``exact`` the steps the closed form settled.

    Decision (exact box QP, also with ``exact_shortcut``): when U* leaves the box, a
    compiled primal-dual active-set solve (``_box_qp``) starts from the bounds U* violates
    and stops when the KKT conditions hold (free moves inside the box, the active bounds'
    multipliers of the right sign, to 1e-9 relative): then its U is the QP's unique
    solution, exact where OSQP's is within its eps, and OSQP is not called. OSQP solves
    the steps it cannot certify within ``box_max_iter`` (2 m) iterations; ``active_set``
    counts the steps it settled. Why: the QP steps are about 1 % of a run, and OSQP took
    35 µs on them in a warm loop and 100-380 µs on the real-time clock (cold between
    samples), so they made up most of the loop's p99 latency (issue 12); the compiled
    solve takes about 2 µs. In the paper run the first active set was right at
    62 of its 66 QP steps and a second iteration settled the other 4; on a closed loop
    that reaches both bounds its commands agree with OSQP's at eps 1e-9 to 3e-8 V (tested).
    """

    def __init__(self, model: ModelDescription | None = None, *, ts: float, p: int = 10, m: int = 10,
                 q: float = 1.0, r_du: float = 2e-5, ki: float = 1000.0, u_min: float = 0.0,
                 u_max: float = 100.0, eps: float = 1e-6, max_iter: int = 200, exact_shortcut: bool = True):
        if not 1 <= m <= p:
            raise ValueError(f"m: expected 1 <= m <= p = {p}, got {m}")
        if not (np.isfinite(u_min) and np.isfinite(u_max) and u_min < u_max):
            raise ValueError(f"u_min/u_max: expected finite bounds with u_min < u_max, got {u_min} and {u_max}")
        for name, v in (("q", q), ("r_du", r_du), ("ki", ki), ("eps", eps)):
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite number >= 0, got {v}")
        if max_iter < 1:
            raise ValueError(f"max_iter: expected >= 1, got {max_iter}")
        model = model or ModelDescription()
        self.ts, self.p, self.m = ts, p, m
        self.u_min, self.u_max, self.ki = u_min, u_max, ki
        a, b, c, _ = tf_zoh(model.g_num, model.g_den, ts)
        self.a, self.b, self.c = np.ascontiguousarray(a), np.ascontiguousarray(b[:, 0]), c[0]
        n = a.shape[0]
        # prediction y_{k+i} = c A^i x + sum_j c A^{i-1-j} b u_{k+j}
        psi = np.zeros((p, n))
        theta = np.zeros((p, m))
        apow = np.eye(n)
        markov = []
        for i in range(p):
            markov.append(self.c @ apow @ self.b)
            apow = apow @ a
            psi[i] = self.c @ apow
        for i in range(p):
            for j in range(m):
                if j <= i:
                    if j < m - 1:
                        theta[i, j] = markov[i - j]
                    else:  # last move held to the end of the horizon
                        theta[i, j] = sum(markov[: i - j + 1])
        self.psi, self.theta = psi, theta
        s = np.eye(m) - np.eye(m, k=-1)
        self.hess = 2 * (q * theta.T @ theta + r_du * s.T @ s)
        self._q_y = 2 * q * theta.T
        self._q_u = 2 * r_du * s.T[:, 0]
        self.solver = osqp.OSQP()
        self.solver.setup(P=sp.triu(sp.csc_matrix(self.hess)).tocsc(), q=np.zeros(m), A=sp.identity(m, format="csc"),
                          l=np.full(m, u_min), u=np.full(m, u_max), verbose=False, eps_abs=eps, eps_rel=eps,
                          max_iter=max_iter, polishing=False, warm_starting=True, adaptive_rho=True,
                          check_termination=5)
        raw = getattr(self.solver, "_solver", None)
        self._raw = raw if raw is not None and hasattr(raw, "update_data_vec") and hasattr(raw, "solution") else None
        # U* = G w with w = (x, y, r_{k+1..k+p}, u_{k-1}): from q = Qy (psi x + (y - c x) 1 - r) - qu u_{k-1}
        hinv = np.linalg.inv(self.hess)
        ones = np.ones(p)
        self._gain = np.hstack([-hinv @ self._q_y @ (psi - np.outer(ones, self.c)),
                                (-hinv @ self._q_y @ ones)[:, None],
                                hinv @ self._q_y,
                                (hinv @ self._q_u)[:, None]])
        self._w = np.zeros(n + p + 2)
        self.exact_shortcut = exact_shortcut
        self.x = np.zeros(n)
        self.u_prev = 0.0
        self.integral = 0.0
        self.failures = 0
        self.inaccurate = 0
        self.solves = 0
        self.exact = 0
        self.last_status = "unsolved"
        self._lo = np.empty(m)
        self._hi = np.empty(m)
        # the compiled box QP (see the class doc): its scratch, allocated once
        self.active_set = 0
        self.active_set_first = 0     # of those, settled by its first iteration (the start was the answer)
        self.box_max_iter = 2 * m
        self._act, self._free = np.zeros(m, np.int64), np.zeros(m, np.int64)
        self._z, self._rhs, self._xqp = np.zeros(m), np.zeros(m), np.zeros(m)
        self._chol = np.zeros((m, m))

    def qp_terms(self, y: float, ref) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The linear term and the bounds of this step's QP (for tests and benchmarks)."""
        ref = np.asarray(ref, dtype=float)
        if ref.shape[0] < self.p + 1:
            ref = np.concatenate([ref, np.full(self.p + 1 - ref.shape[0], ref[-1])])
        d = y - self.c @ self.x
        free = self.psi @ self.x + d
        qv = self._q_y @ (free - ref[1:self.p + 1]) - self._q_u * self.u_prev
        lo, hi = self._lo, self._hi
        lo.fill(self.u_min - self.integral)
        hi.fill(self.u_max - self.integral)
        return qv, lo, hi

    def step(self, y: float, ref) -> float:
        ref = _ref_vector(ref)
        if self.exact_shortcut:   # the integral and the closed form in one compiled call
            ok, u, self.integral = _mpc_exact_step(self._gain, self._w, self.x, y, ref, self.p, self.u_prev,
                                                   self.integral, self.ki, self.ts, self.u_min, self.u_max)
            if ok:
                self.exact += 1
                self.last_status = 1
                return u
            u = self._box_step()
            if u is not None:
                return u
        elif self.ki:
            e = ref[0] - y
            cand = self.integral + self.ki * e * self.ts
            if not ((self.u_prev >= self.u_max and e > 0) or (self.u_prev <= self.u_min and e < 0)):
                self.integral = cand  # conditional integration (anti-windup)
        return self._qp_step(y, ref)

    def step_applied(self, y: float, ref) -> float:
        """``u = step(y, ref)`` then ``applied(u)``, what the fault-tolerant loop does every
        period; when the closed form settles the step, one compiled call does both."""
        if not self.exact_shortcut:
            u = self.step(y, ref)
        else:
            ref = _ref_vector(ref)
            ok, u, self.integral = _mpc_exact_advance(self._gain, self._w, self.x, self.a, self.b, y, ref, self.p,
                                                      self.u_prev, self.integral, self.ki, self.ts, self.u_min,
                                                      self.u_max)
            if ok:
                self.exact += 1
                self.last_status = 1
                self.u_prev = u
                return u
            u = self._box_step()
            if u is None:
                u = self._qp_step(y, ref)
        self.applied(u)
        return u

    def _box_step(self) -> float | None:
        """The command from the compiled box QP (``_box_qp``, on the ``w`` this step's closed
        form has just filled), or None when it is not certified (OSQP then solves)."""
        ok, iterations = _box_qp(self.hess, self._gain, self._w, self.u_min - self.integral, self.u_max - self.integral,
                        self._act, self._free, self._z, self._rhs, self._xqp, self._chol, self.box_max_iter)
        if not ok or not np.isfinite(self._xqp[0]):   # nothing finite to certify: OSQP's path
            return None
        self.active_set += 1
        self.active_set_first += iterations == 1
        self.last_status = 1
        return self._on_bound(self._xqp[0] + self.integral)

    def _qp_step(self, y: float, ref: np.ndarray) -> float:
        """The rest of ``step`` when a bound is active: solve the QP with this step's u_I.

        Every solve's status is checked. Decision (fallback): a solve that does not reach a
        solution (status other than solved / solved inaccurate, a failed update, or a
        non-finite result) is counted in ``failures``, and the command is the first move of
        the unconstrained minimiser, clipped to the bounds: the QP-free approximation of the
        same cost (holding the last good command instead would hold 0 V for good when no
        solve ever succeeds, which is what OSQP with max_iter=1 did). Inaccurate solves are
        used and counted in ``inaccurate``. OSQP's own messages (it prints errors on stdout
        from C) are kept off the user's stdout (``_quiet_stdout``)."""
        qv, lo, hi = self.qp_terms(y, ref)
        with _quiet_stdout():
            status, x0 = self._solve(qv, lo, hi)
        self.solves += 1
        self.last_status = status
        if status == OSQP_SIGINT:
            # OSQP listens for SIGINT during a solve and swallows it ("Solver interrupted"):
            # hand the Ctrl-C back to Python so the caller's handler sees it.
            signal.raise_signal(signal.SIGINT)
        if status in (1, 2) and np.isfinite(x0):  # OSQP_SOLVED or OSQP_SOLVED_INACCURATE
            self.inaccurate += status == 2
            u = x0 + self.integral
        else:
            self.failures += 1
            _, z0 = _mpc_unconstrained(self._gain, self._w, self.x, y, ref, self.p, self.u_prev, -np.inf, np.inf)
            u = z0 + self.integral
            if not np.isfinite(u):
                u = self.u_prev
        return self._on_bound(u)

    def _on_bound(self, u: float) -> float:
        """A QP step's command, clamped to the bounds, and within 1e-6 of the range from a
        bound: the bound.

        Decision: OSQP stops within its eps of an active bound (99.99999999 V for 100 V),
        and the exact solve's bound comes back as (u_max - u_I) + u_I, which floating point
        need not make u_max. Left there, the command never equalled the bound, so the
        anti-windup (no integration while u sits on the bound the error pushes towards)
        never held the integral: it wound up at every saturation (a 20 Hz test: 19.7 V
        apart from the exact solve afterwards)."""
        u = min(max(u, self.u_min), self.u_max)
        tol = 1e-6 * (self.u_max - self.u_min)
        if u >= self.u_max - tol:
            return self.u_max
        if u <= self.u_min + tol:
            return self.u_min
        return u

    def _unconstrained(self, y: float, ref) -> float | None:
        """First move of the unconstrained minimiser if it satisfies every bound, else None."""
        ref = _ref_vector(ref)
        ok, z0 = _mpc_unconstrained(self._gain, self._w, self.x, y, ref, self.p, self.u_prev,
                                    self.u_min - self.integral, self.u_max - self.integral)
        return z0 if ok else None

    def _solve(self, qv, lo, hi) -> tuple[int, float]:
        """Update and solve; returns (status_val, first move). Uses the extension object
        directly when this osqp has one (osqp-python 1.x: saves ~10 µs of result
        packing per step), else the public API."""
        raw = self._raw
        if raw is not None:
            if raw.update_data_vec(q=qv, l=lo, u=hi):
                return UPDATE_FAILED, float("nan")     # the data was refused: nothing was solved
            raw.solve()
            return int(raw.info.status_val), float(raw.solution.x[0])
        self.solver.update(q=qv, l=lo, u=hi)
        res = self.solver.solve(raise_error=False)
        return int(res.info.status_val), float(res.x[0]) if res.x is not None else float("nan")

    def solve_qp(self, y: float, ref) -> np.ndarray:
        """Solve this step's QP without advancing anything (tests, benchmarks)."""
        qv, lo, hi = self.qp_terms(y, ref)
        self.solver.update(q=qv, l=lo, u=hi)
        res = self.solver.solve(raise_error=False)
        if res.info.status_val not in (1, 2):
            raise RuntimeError(f"OSQP status {res.info.status}")
        return np.array(res.x)

    def stats(self) -> dict:
        """The solver's counts: steps by the closed form (``exact``), by the compiled box QP
        (``active_set``; ``active_set_first`` of them in its first iteration: the bounds the
        minimiser crosses were the active set), by OSQP (``solves``), and OSQP's failed and
        inaccurate solves."""
        return {"mpc_failures": self.failures, "mpc_inaccurate": self.inaccurate, "mpc_solves": self.solves,
                "mpc_exact": self.exact, "mpc_active_set": self.active_set,
                "mpc_active_set_first": self.active_set_first}

    def applied(self, u: float) -> None:
        """Advance the internal model with the command actually applied."""
        _lti_advance(self.a, self.b, self.x, u)
        self.u_prev = u

    def correct_applied(self, sent: float, actual: float) -> None:
        """The last ``applied(sent)`` was in fact ``actual`` (the node held another command):
        the model is linear, so its state moves by b (actual - sent)."""
        self.x += self.b * (actual - sent)
        self.u_prev = actual

    def hold(self, u: float, ref) -> None:
        """A sample without a measurement: the model advances with the held command, the
        integral waits."""
        self.applied(u)



class FFFB:
    """Feedforward + feedback (Sec. VI-D 3): approximate inverse of G(s) by NPZ-Ignore,
    cascaded with the inverse Prandtl-Ishlinskii model, plus integral feedback.

    NPZ-Ignore: G(s) = K N_mp(s) N_nmp(s) / D(s); the right-half-plane zeros N_nmp
    (8227 ± 11702j rad/s for eq. 20) are replaced by their DC value, so the inverse
    D(s) / (K N_mp(s) N_nmp(0)) is stable. It is improper by two orders, so it is
    rolled off by 1/(tau s + 1)^2 (tau = 1/(2 pi f_roll), f_roll = 1 kHz) and
    discretised with the bilinear map; the reference is read ``preview`` samples ahead
    to compensate the roll-off and hold delays.

    Decision (static gain): G(s) already contains the mean hysteresis slope (its DC
    gain 0.0732 µm/V differs from d33 = 0.0675 µm/V), so only its normalised dynamics
    G(s)/G(0) are inverted; the static map is 1/d33 followed by the PI inverse, which
    is exact for the model of eq. (1)-(4): u = PI^-1( Gn^-1[r] / d33 ).
    Feedback: integral, ki in V/(µm s) (default 7000, trap 3).
    """

    def __init__(self, model: ModelDescription | None = None, *, ts: float, ki: float = DEFAULT_KI,
                 f_roll_hz: float = 1000.0, preview: int = 1, u_min: float = 0.0, u_max: float = 100.0):
        model = model or ModelDescription()
        self.ts, self.ki, self.preview = ts, ki, preview
        self.u_min, self.u_max = u_min, u_max
        inv_num, inv_den, nmp = npz_ignore_inverse(model.g_num, model.g_den, f_roll_hz)
        self.nmp_zeros = nmp
        self.a, self.b, self.c, self.d = tf_bilinear(inv_num, inv_den, ts)
        # the filter's step in one compiled call: contiguous A, b, c and the state
        self._ab = (np.ascontiguousarray(self.a, dtype=float), np.ascontiguousarray(self.b[:, 0], dtype=float),
                    np.ascontiguousarray(self.c[0], dtype=float), float(self.d[0, 0]))
        self.x = np.zeros(self.a.shape[0])
        self.d33 = model.d33_um_per_v
        self.inverse = PIInverse(model.pi_weights, model.pi_thresholds, u_min=u_min, u_max=u_max)
        self.integral = 0.0
        self.u_prev = 0.0
        self.last_ff = 0.0

    def feedforward(self, r_ahead: float) -> float:
        """v = C x + D r, x <- A x + B r (the rolled-off inverse of Gn), then PI^-1(v / d33)."""
        a, b, c, d = self._ab
        v = _lti_output_advance(a, b, c, d, self.x, float(r_ahead))
        return self.inverse.step(v / self.d33)

    def step(self, y: float, ref) -> float:
        if type(ref) is not np.ndarray or ref.ndim != 1:
            ref = np.atleast_1d(ref)
        r_ahead = ref[min(self.preview, len(ref) - 1)]
        uff = self.feedforward(r_ahead)
        self.last_ff = uff
        e = ref[0] - y
        cand = self.integral + self.ki * e * self.ts
        u = uff + cand
        if (u > self.u_max and e > 0) or (u < self.u_min and e < 0):
            u = uff + self.integral
        else:
            self.integral = cand
        return min(max(u, self.u_min), self.u_max)

    def stats(self) -> dict:
        """Counts of the controller's own (none)."""
        return {}

    def applied(self, u: float) -> None:
        self.u_prev = u

    def correct_applied(self, sent: float, actual: float) -> None:
        """The node held ``actual``: the feedforward filter runs on the reference alone."""
        self.u_prev = actual

    def hold(self, u: float, ref) -> None:
        """A sample without a measurement: the feedforward filter advances with the reference
        (its time base), the integral waits."""
        if type(ref) is not np.ndarray or ref.ndim != 1:
            ref = np.atleast_1d(ref)
        self.last_ff = self.feedforward(ref[min(self.preview, len(ref) - 1)])
        self.u_prev = u

    def step_applied(self, y: float, ref) -> float:
        """``u = step(y, ref)`` then ``applied(u)``."""
        self.u_prev = u = self.step(y, ref)
        return u
