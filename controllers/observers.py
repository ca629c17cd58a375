"""Observers of Sec. IV: HGO (eq. 6-9), TPO (eq. 10), FDeSMO (eq. 12-14, 24) and SMO.

All observers are stepped once per sample with::

    obs.step(y, u, factor, h)

y   measured displacement at sample k (µm);
u   the per-layer command held during the last period (V);
h   the controllers' PI model output h(u) for that command (V, volt-equivalent);
factor  the layer factor (n_on + f_ar)/n the model assumes (see ftc.py, trap 4).

Units: states in µm, µm/s, µm/s^2; kd33/m enters as kd33_m * 1e6 µm/(s^2 V).

Decisions:

* Trap 6 (HGO). The printed discrete form (eq. 9) diverges. We discretise the
  *continuous* HGO exactly (ZOH): xh' = A_h xh + H y + e3 w with
  A_h = [[-h1, 1, 0], [-h2, 0, 1], [-h3, -k/m, -b/m]] (the -k/m xh2 - b/m xh3 terms of
  g0, eq. 7, belong to the state matrix), H = (h1, h2, h3) = (phi1/tau, phi2/tau^2,
  phi3/tau^3) = (2200, 8e4, 1e7) from Sec. VI-A, and w = factor kd33/m (u' - h').
  The DAC holds u over each period, so u' and h' are impulses at the sample instants:
  w is applied exactly, as a jump of xh3 by factor kd33/m (Δu - Δh) at the start of
  the period, before the exact propagation (a backward-difference ramp instead lags
  by half a period). The measurement y is a sampled smooth signal, so it enters with a
  first-order hold (linear between samples); a zero-order hold of y would lag by half
  a period and leave a 2 % error at 20 Hz. A_h's eigenvalues are -2241 and
  -3015 ± 2671j rad/s.
* Eq. (10) writes h-dot inside the TPO; dimensionally it must be h (the forcing of
  eq. 5 is B u + H h), so p-hat = xh3 + b/m xh2 + k/m xh1 - factor kd33/m (u - h).
* FDeSMO: L = diag(2, 1) as printed (eq. 17), C = I. Its A0 = A - L has eigenvalues
  -3036 ± 2663j, not the printed -6800 ± 5980j (trap 6); P solves A0' P + P A0 = -Q
  with the printed Q and reproduces the printed P (6708, -8.2e-4; 4.1e-4). F = D' P
  (Assumption 4), rho = 1000, delta = 0.5 (Sec. VI-A).
* Integration of the sliding-mode observer (decision, issue 14). In the linear zone of
  eq. (14) the injection has the gain rho F1 / delta = 1.34e7 s^-2, far beyond what one
  400 µs step resolves: held over the whole sample and with f-hat by forward Euler (this
  bench's first version) it chattered and biased f-hat by 0.2-0.4 toward zero (at 40 °C
  +0.13 instead of +0.42 without a fault, -0.37 instead of -0.65 after a breakdown, on
  constant drive). Now each sample is advanced in ``SMO_SUBSTEPS`` sub-steps, over the
  period that just ended: its inputs (the HGO's x1, x2 and the TPO's p-hat) interpolated
  linearly from the previous sample to this one, u and h held (the DAC's zero-order
  hold); per sub-step the linear part A0 exactly (ZOH), the sliding term v implicitly at
  the sub-step's end (s = F e solves s + g rho s / (|s| + delta) = s_free in closed form,
  g = F Gamma D > 0: no chattering, the equivalent control emerges), and eq. (24) for
  f-hat with that end error. Against an explicit integration of the same continuous
  equations with 20000 steps a sample: steady states equal to 4 decimals with any number
  of sub-steps; under 1-100 Hz drives at 40 and 60 °C at most 0.012-0.049 apart with 1
  sub-step, 0.0015-0.0039 with 5, 0.0007-0.0016 with 10 (tests/test_observers.py). 5 it is.
  The observer starts at the HGO's first estimate.
* Trap 5 (P0). P0 is not given. It sets the adaptation speed of f-hat (units such
  that P0^-1 G' P e is in 1/s with e in µm, G in µm/s^2). Swept on this bench with the
  sub-stepped observer and the bumpless hand-over (PID/MPC/FFFB x 19/23/40 °C, the paper
  scenario, breakdowns at the 1 Hz maximum and the 100 Hz minimum): 5e4-8.5e4 fire both
  backups on the first fault at 23 °C (f-hat overshoots past r2 before the first backup
  shows); 1e5-2.8e5 switch exactly one backup per fault with no false alarm, the slowest
  detection 31 ms at 1e5, 39 ms at 1.3e5, 51 ms at 1.7e5, 83 ms at 2.8e5; 4e5 misses the
  40 °C faults. ``DEFAULT_P0 = 1.7e5``, the middle of the failing neighbours on a log scale
  (2x to 8.5e4, 2.35x to 4e5): the margin counts more than 12 ms of delay. At 60 °C the
  first fault is missed for every P0: that is trap 8 (the sign gate drops p-hat right
  after the breakdown and f-hat settles near 5 psi - 6 = -0.25 > r1), shown, not hidden.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.linalg import solve_continuous_lyapunov

from .lti import foh, zoh
from .model import ModelDescription

HGO_PHI = (22.0, 8.0, 10.0)
HGO_TAU = 0.01
SMO_L = np.diag([2.0, 1.0])
SMO_Q = np.array([[2.0, -3.0], [-3.0, 5.0]])
SMO_RHO = 1000.0
SMO_DELTA = 0.5
DEFAULT_P0 = 1.7e5

# Compiled steps (numba): the observers run every period, and at this size the
# interpreter's per-operation cost was most of their time. Each kernel is the exact
# arithmetic the docstrings below describe, on the objects' state vectors.
# HGO state: x0, x1, x2, f_prev, y_prev, has_y_prev
# SMO state: xa, xb, f_hat, v, e0, e1, m0_prev, m1_prev, p_prev, has_prev
# SMO constants: see SlidingModeFaultObserver (Phi, Gamma of one sub-step; g = F Gamma D)
_SMO_F0, _SMO_F1, _SMO_P10, _SMO_P11, _SMO_RHO, _SMO_DELTA, _SMO_KD33, _SMO_N, _SMO_TS, _SMO_P0, _SMO_DEC = range(11)
_SMO_L, _SMO_PHI, _SMO_GAM = 11, 15, 19   # 2x2 each, row-major
_SMO_NSUB, _SMO_GD, _SMO_GD0, _SMO_GD1 = 23, 24, 25, 26   # sub-steps, F Gamma D, Gamma D
SMO_SUBSTEPS = 5


@njit("void(float64[::1], float64[:, ::1], float64[::1], float64[::1], float64, float64, float64, float64, float64)", cache=True, nogil=True)
def _hgo_step(s, ad, g0, g1, kd33, y, u, factor, h):  # pragma: no cover - compiled
    f = factor * (u - h)
    x0, x1, x2 = s[0], s[1], s[2]
    x2 += kd33 * (f - s[3])   # impulse of g0 at the start of the period
    s[3] = f
    y0 = s[4] if s[5] != 0.0 else y
    s[4] = y
    s[5] = 1.0
    dy = y - y0
    n0 = ad[0, 0] * x0 + ad[0, 1] * x1 + ad[0, 2] * x2 + g0[0] * y0 + g1[0] * dy
    n1 = ad[1, 0] * x0 + ad[1, 1] * x1 + ad[1, 2] * x2 + g0[1] * y0 + g1[1] * dy
    n2 = ad[2, 0] * x0 + ad[2, 1] * x1 + ad[2, 2] * x2 + g0[2] * y0 + g1[2] * dy
    s[0], s[1], s[2] = n0, n1, n2


@njit("float64(float64[::1], float64[::1], float64, float64, float64, float64, float64, float64)", cache=True, nogil=True)
def _smo_step(s, c, m0, m1, p_hat, u, factor, h):  # pragma: no cover - compiled
    """The sliding-mode observer (eq. 12-14, 24) over the period that just ended, in
    ``SMO_SUBSTEPS`` sub-steps (see the module doc): m0, m1 (the HGO's x1, x2) and p_hat
    are this sample's, interpolated from the previous sample's; u, h the held command.
    Returns f-hat."""
    if s[9] == 0.0:                    # the first sample: start at the HGO's estimate
        s[0], s[1], s[6], s[7], s[8], s[9] = m0, m1, m0, m1, p_hat, 1.0
    xa, xb, fh = s[0], s[1], s[2]
    a0, a1, ap = s[6], s[7], s[8]
    d0, d1, dp = m0 - a0, m1 - a1, p_hat - ap
    nsub = int(c[_SMO_NSUB])
    dt = c[_SMO_TS] / nsub
    g2 = c[_SMO_KD33] * (u - h) / c[_SMO_N]
    base = factor * c[_SMO_KD33] * (u - h)
    k_f = -(g2 / c[_SMO_P0])
    F0, F1, P10, P11 = c[_SMO_F0], c[_SMO_F1], c[_SMO_P10], c[_SMO_P11]
    rho, delta, gd, gd0, gd1 = c[_SMO_RHO], c[_SMO_DELTA], c[_SMO_GD], c[_SMO_GD0], c[_SMO_GD1]
    L, ph, ga = _SMO_L, _SMO_PHI, _SMO_GAM
    v = 0.0
    e0 = e1 = 0.0
    for i in range(nsub):
        am = (i + 0.5) / nsub          # inputs at the sub-step's middle
        mi0, mi1, pi = a0 + am * d0, a1 + am * d1, ap + am * dp
        t_sgn = 0.0
        if c[_SMO_DEC] != 0.0:
            t_sgn = 1.0 if pi > 0 else (0.5 if pi == 0 else 0.0)
        force = base + g2 * fh + t_sgn * pi
        i0 = c[L] * mi0 + c[L + 1] * mi1
        i1 = c[L + 2] * mi0 + c[L + 3] * mi1 + force
        xf0 = c[ph] * xa + c[ph + 1] * xb + c[ga] * i0 + c[ga + 1] * i1
        xf1 = c[ph + 2] * xa + c[ph + 3] * xb + c[ga + 2] * i0 + c[ga + 3] * i1
        ae = (i + 1.0) / nsub          # and at its end, where v is taken
        me0, me1 = a0 + ae * d0, a1 + ae * d1
        sf = F0 * (xf0 - me0) + F1 * (xf1 - me1)
        mag = abs(sf)
        if mag > 0.0:
            q = delta + gd * rho - mag
            sig = 2.0 * mag * delta / (q + math.sqrt(q * q + 4.0 * mag * delta))
            se = sig if sf > 0.0 else -sig
            v = -rho * se / (sig + delta)
        else:
            v = 0.0
        xa = xf0 + gd0 * v
        xb = xf1 + gd1 * v
        e0, e1 = xa - me0, xb - me1
        fh += dt * k_f * (P10 * e0 + P11 * e1)   # eq. (24)
    s[0], s[1], s[2], s[3], s[4], s[5] = xa, xb, fh, v, e0, e1
    s[6], s[7], s[8] = m0, m1, p_hat
    return fh


@njit("UniTuple(float64, 2)(float64[::1], float64[:, ::1], float64[::1], float64[::1], float64, float64, float64, float64[::1], float64[::1], float64, float64, float64, float64)", cache=True, nogil=True)
def _chain_step(hs, ad, g0, g1, kd33, k_m, b_m, ss, sc, y, u, factor, h):  # pragma: no cover - compiled
    """HGO, TPO (eq. 10 with h) and the sliding-mode observer in one call: (f_hat, p_hat)."""
    _hgo_step(hs, ad, g0, g1, kd33, y, u, factor, h)
    p = hs[2] + b_m * hs[1] + k_m * hs[0] - factor * kd33 * (u - h)
    return _smo_step(ss, sc, hs[0], hs[1], p, u, factor, h), p


class HGO:
    """High-gain observer of (x, x', x'') from the displacement (eq. 6-9, trap 6)."""

    def __init__(self, model: ModelDescription | None = None, *, ts: float, phi=HGO_PHI, tau: float = HGO_TAU):
        model = model or ModelDescription()
        self.ts = ts
        h1, h2, h3 = phi[0] / tau, phi[1] / tau ** 2, phi[2] / tau ** 3
        self.gains = np.array([h1, h2, h3])
        a = np.array([[-h1, 1.0, 0.0], [-h2, 0.0, 1.0], [-h3, -model.k_m, -model.b_m]])
        b = np.array([[h1], [h2], [h3]])
        self.a_h = a
        ad, g0, g1 = foh(a, b, ts)
        self.ad = np.ascontiguousarray(ad)
        self._g0, self._g1 = np.ascontiguousarray(g0[:, 0]), np.ascontiguousarray(g1[:, 0])
        self.kd33 = model.kd33_m * 1e6
        self._s = np.zeros(6)   # x0, x1, x2, f_prev, y_prev, has_y_prev (see _hgo_step)

    @property
    def x(self) -> list[float]:
        """(x, x', x'') estimate as a list of floats; settable (initial conditions)."""
        return self._s[:3].tolist()

    @x.setter
    def x(self, value) -> None:
        self._s[:3] = value

    def step(self, y: float, u: float, factor: float, h: float):
        """y at sample k; u, h: the command held over the period that ended at k.
        Returns (x, x', x'') as a list of floats."""
        _hgo_step(self._s, self.ad, self._g0, self._g1, self.kd33, y, u, factor, h)
        return self._s[:3].tolist()


class TPO:
    """Temperature perturbation observer, eq. (10) with h (not h-dot), see module doc."""

    def __init__(self, model: ModelDescription | None = None):
        model = model or ModelDescription()
        self.k_m, self.b_m, self.kd33 = model.k_m, model.b_m, model.kd33_m * 1e6
        self.p = 0.0

    def step(self, xh, u: float, factor: float, h: float) -> float:
        self.p = float(xh[2] + self.b_m * xh[1] + self.k_m * xh[0] - factor * self.kd33 * (u - h))
        return self.p


class SlidingModeFaultObserver:
    """FDeSMO (``decouple=True``, eq. 12) or the plain SMO baseline (``decouple=False``:
    no temperature compensation, so psi(T) > 1 reads as a positive fault).

    Inputs each step: the HGO's (xh1, xh2), the TPO's p-hat, u, factor and h.
    Output: f-hat, the estimated number of lost layers (0, -1, ...) relative to the
    layers the model assumes working.
    """

    def __init__(self, model: ModelDescription | None = None, *, ts: float, decouple: bool = True,
                 p0: float = DEFAULT_P0, rho: float = SMO_RHO, delta: float = SMO_DELTA, L=SMO_L, Q=SMO_Q,
                 substeps: int = SMO_SUBSTEPS):
        model = model or ModelDescription()
        if p0 <= 0:
            raise ValueError(f"p0: expected > 0, got {p0}")
        self.ts, self.decouple, self.p0, self.rho, self.delta = ts, decouple, p0, rho, delta
        a = np.array([[0.0, 1.0], [-model.k_m, -model.b_m]])
        self.a0 = a - np.asarray(L, float)
        self.L = np.asarray(L, float)
        self.P = solve_continuous_lyapunov(self.a0.T, -np.asarray(Q, float))
        self.F = np.array([1.0, 1.0]) @ self.P  # F = D' P (Assumption 4 with C = I)
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ValueError(f"substeps: expected an integer >= 1, got {substeps!r}")
        self.substeps = substeps
        self.phi, self.gam = zoh(self.a0, np.eye(2), ts / substeps)   # one sub-step
        gam_d = self.gam @ np.ones(2)
        self.kd33 = model.kd33_m * 1e6
        self.n = model.n_nominal
        self._c = np.array([self.F[0], self.F[1], self.P[1, 0], self.P[1, 1], rho, delta, self.kd33, self.n, ts,
                            p0, float(decouple), *self.L.ravel(), *self.phi.ravel(), *self.gam.ravel(),
                            float(substeps), float(self.F @ gam_d), gam_d[0], gam_d[1]])
        self._s = np.zeros(10)   # xa, xb, f_hat, v, e0, e1, m0_prev, m1_prev, p_prev, has_prev (see _smo_step)

    x = property(lambda self: (float(self._s[0]), float(self._s[1])), doc="(x1, x2) estimate")
    f_hat = property(lambda self: float(self._s[2]), doc="the fault estimate (lost layers, 0, -1, ...)")
    v = property(lambda self: float(self._s[3]), doc="the sliding-mode injection of the last step")
    e = property(lambda self: (float(self._s[4]), float(self._s[5])), doc="the output error of the last step")

    def step(self, xh12, p_hat: float, u: float, factor: float, h: float) -> float:
        return _smo_step(self._s, self._c, xh12[0], xh12[1], p_hat, u, factor, h)


OBSERVER_KINDS = ("fdesmo", "smo", "scheduled")


class FaultObserver:
    """HGO + TPO + FDeSMO (or SMO): the whole diagnostic chain of Fig. 5.

    ``kind="scheduled"`` (this bench's diagnosis, beyond the paper; issue 14): the plain SMO
    on the model scheduled on the measured temperature. The paper's FDeSMO compensates
    temperature through the TPO's p-hat and a sign gate, which drops the compensation
    right after a breakdown, so a hot breakdown (psi = 1.15 at 60 °C) reads 5 psi - 6 =
    -0.25 and is missed (trap 8). Here the bench knows more than the paper's observer uses:
    the internal thermocouple on the bus (NODE_TEMPS) and psi(T) identified by
    ``hil identify``. Every force term of the chain takes psi-hat(T) u instead of u
    (``step2``'s ``psi``), so the model's output matches the plant's at any temperature and
    f-hat measures lost layers alone: -1 after a breakdown at 19-60 °C, 0 without, with no
    gate and no retuning per temperature. psi-hat comes from the model's table
    (``ModelDescription.psi_at``); a model without one cannot be scheduled (refused)."""

    def __init__(self, model: ModelDescription | None = None, *, ts: float, kind: str = "fdesmo",
                 p0: float = DEFAULT_P0):
        if kind not in OBSERVER_KINDS:
            raise ValueError(f"observer: expected one of {', '.join(OBSERVER_KINDS)}, got {kind!r}")
        model = model or ModelDescription()
        if kind == "scheduled" and not model.psi:
            raise ValueError("observer 'scheduled': the model has no psi(T) table to schedule on; identify one "
                             "from sweeps at several temperatures (hil identify) or use models/node-psi.toml")
        self.kind = kind
        self.model = model
        self.hgo = HGO(model, ts=ts)
        self.tpo = TPO(model)
        self.smo = SlidingModeFaultObserver(model, ts=ts, decouple=(kind == "fdesmo"), p0=p0)

    @property
    def f_hat(self) -> float:
        return self.smo.f_hat

    @property
    def p_hat(self) -> float:
        return self.tpo.p

    def step(self, y: float, u: float, factor: float, h: float) -> float:
        """HGO -> TPO -> SMO, as ``hgo.step``, ``tpo.step`` and ``smo.step`` in turn (tested),
        in one compiled call. Returns f-hat."""
        return self.step2(y, u, factor, h)[0]

    def restart(self, y: float) -> None:
        """Start the state estimates again from a measurement ``y`` after a gap in the data
        (at rest at y: the HGO's derivatives and the SMO's velocity at 0, the SMO's position
        at y); the fault estimate f-hat is kept. The HGO settles in a few ms (its poles are
        at about 2200-3000 rad/s)."""
        g, smo = self.hgo, self.smo
        g._s[:] = (y, 0.0, 0.0, g._s[3], y, 1.0)
        smo._s[3:6] = 0.0
        smo._s[9] = 0.0          # the next step starts the SMO at the HGO's estimate

    def step2(self, y: float, u: float, factor: float, h: float, psi: float = 1.0) -> tuple[float, float]:
        """``step`` returning (f-hat, p-hat); ``psi``: the temperature factor the model is
        scheduled on (``kind="scheduled"``; 1.0, the nominal model, for the others)."""
        g, t = self.hgo, self.tpo
        f_hat, t.p = _chain_step(g._s, g.ad, g._g0, g._g1, g.kd33, t.k_m, t.b_m, self.smo._s, self.smo._c,
                                 y, psi * u, factor, h)
        return f_hat, t.p
