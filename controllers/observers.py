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
  (Assumption 4), rho = 1000, delta = 0.5 (Sec. VI-A). The state is propagated with
  the exact ZOH of A0 with the injections held over the period; f-hat by eq. (24)
  with forward Euler.
* Trap 5 (P0). P0 is not given. It sets the adaptation speed of f-hat (units such
  that P0^-1 G' P e is in 1/s with e in µm, G in µm/s^2). Swept on this bench over the
  paper scenario (PID/MPC/FFFB x 19/23/40/60 °C, breakdowns at the 1 Hz maximum and the
  100 Hz minimum): 3e4 fires both backups on the first fault; 1e5 still does with MPC at
  23 °C (f-hat overshoots to -0.61); 1.3e5 switches exactly one backup per fault at
  19, 23 and 40 °C for all three controllers, detection 11 ms after the breakdown at
  19/23 °C and 90-320 ms at 40 °C; 2e5 starts missing the second fault at 40 °C.
  ``DEFAULT_P0 = 1.3e5``. At 60 °C the first fault is missed for every P0: that is
  trap 8 (the sign gate drops p-hat right after the breakdown), shown, not hidden.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import solve_continuous_lyapunov

from .lti import foh, zoh
from .model import ModelDescription

HGO_PHI = (22.0, 8.0, 10.0)
HGO_TAU = 0.01
SMO_L = np.diag([2.0, 1.0])
SMO_Q = np.array([[2.0, -3.0], [-3.0, 5.0]])
SMO_RHO = 1000.0
SMO_DELTA = 0.5
DEFAULT_P0 = 1.3e5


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
        self.ad, g0, g1 = foh(a, b, ts)
        self._g0, self._g1 = g0[:, 0], g1[:, 0]
        self._ad = self.ad.tolist()            # plain floats for the per-step products
        self._g0l, self._g1l = self._g0.tolist(), self._g1.tolist()
        self._y_prev: float | None = None
        self.kd33 = model.kd33_m * 1e6
        self.x = [0.0, 0.0, 0.0]
        self._f_prev = 0.0

    def step(self, y: float, u: float, factor: float, h: float):
        """y at sample k; u, h: the command held over the period that ended at k.
        Returns (x, x', x'') as a list of floats."""
        f = factor * (u - h)
        x0, x1, x2 = self.x
        x2 += self.kd33 * (f - self._f_prev)   # impulse of g0 at the start of the period
        self._f_prev = f
        y0 = y if self._y_prev is None else self._y_prev
        self._y_prev = y
        dy = y - y0
        a, g0, g1 = self._ad, self._g0l, self._g1l
        self.x = [a[0][0] * x0 + a[0][1] * x1 + a[0][2] * x2 + g0[0] * y0 + g1[0] * dy,
                  a[1][0] * x0 + a[1][1] * x1 + a[1][2] * x2 + g0[1] * y0 + g1[1] * dy,
                  a[2][0] * x0 + a[2][1] * x1 + a[2][2] * x2 + g0[2] * y0 + g1[2] * dy]
        return self.x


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
                 p0: float = DEFAULT_P0, rho: float = SMO_RHO, delta: float = SMO_DELTA, L=SMO_L, Q=SMO_Q):
        model = model or ModelDescription()
        if p0 <= 0:
            raise ValueError(f"p0: expected > 0, got {p0}")
        self.ts, self.decouple, self.p0, self.rho, self.delta = ts, decouple, p0, rho, delta
        a = np.array([[0.0, 1.0], [-model.k_m, -model.b_m]])
        self.a0 = a - np.asarray(L, float)
        self.L = np.asarray(L, float)
        self.P = solve_continuous_lyapunov(self.a0.T, -np.asarray(Q, float))
        self.F = np.array([1.0, 1.0]) @ self.P  # F = D' P (Assumption 4 with C = I)
        self.phi, self.gam = zoh(self.a0, np.eye(2), ts)
        self.kd33 = model.kd33_m * 1e6
        self.n = model.n_nominal
        self._F0, self._F1 = (float(v) for v in self.F)
        self._P10, self._P11 = float(self.P[1, 0]), float(self.P[1, 1])
        self._L, self._phi, self._gam = self.L.tolist(), self.phi.tolist(), self.gam.tolist()
        self.x = (0.0, 0.0)
        self.f_hat = 0.0
        self.v = 0.0
        self.e = (0.0, 0.0)

    def step(self, xh12, p_hat: float, u: float, factor: float, h: float) -> float:
        xa, xb = self.x
        m0, m1 = xh12[0], xh12[1]
        e0, e1 = xa - m0, xb - m1
        self.e = (e0, e1)
        fe = self._F0 * e0 + self._F1 * e1
        v = -self.rho * fe / (abs(fe) + self.delta) if fe != 0.0 else 0.0
        self.v = v
        g2 = self.kd33 * (u - h) / self.n
        # eq. (24): f_hat' = -P0^-1 G' P e, G = (0, g2)
        self.f_hat += self.ts * (-(g2 / self.p0) * (self._P10 * e0 + self._P11 * e1))
        t_sgn = (1.0 if p_hat > 0 else (0.5 if p_hat == 0 else 0.0)) if self.decouple else 0.0
        force = factor * self.kd33 * (u - h) + g2 * self.f_hat + t_sgn * p_hat
        (l00, l01), (l10, l11) = self._L
        i0 = l00 * m0 + l01 * m1 + v
        i1 = l10 * m0 + l11 * m1 + force + v
        (p00, p01), (p10, p11) = self._phi
        (q00, q01), (q10, q11) = self._gam
        self.x = (p00 * xa + p01 * xb + q00 * i0 + q01 * i1, p10 * xa + p11 * xb + q10 * i0 + q11 * i1)
        return self.f_hat


class FaultObserver:
    """HGO + TPO + FDeSMO (or SMO): the whole diagnostic chain of Fig. 5."""

    def __init__(self, model: ModelDescription | None = None, *, ts: float, kind: str = "fdesmo",
                 p0: float = DEFAULT_P0):
        if kind not in ("fdesmo", "smo"):
            raise ValueError(f"observer: expected 'fdesmo' or 'smo', got {kind!r}")
        model = model or ModelDescription()
        self.kind = kind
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
        xh = self.hgo.step(y, u, factor, h)
        p = self.tpo.step(xh, u, factor, h)
        return self.smo.step(xh, p, u, factor, h)
