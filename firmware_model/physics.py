"""Stepwise physics of the distributed piezoelectric stack actuator (eq. 1-4).

The plant is a pure object with no bus: ``step(volts)`` holds the eight channel
voltages for one sample period (zero-order hold, like the DAC) and returns the
true displacement at the end of it.

Discretisation: the mechanics x'' + (b/m) x' + (k/m) x = (k/m) * f is linear and
f is constant over a sample (ZOH input, hysteresis evaluated on the held voltage),
so the state is propagated with the exact matrix exponential. The result does not
depend on the period: two steps of ts/2 with the same held input equal one of ts.

Per layer i (8 layers), with n = 6 nominal layers and a_i = 1 while the layer is
intact and 0 after its breakdown:

    f = d33/n * sum_i a_i * (psi(T) * u_i - h_i(u_i)) + d(t)

so six intact layers at equal voltage give eq. (1) with f_a = 0, and losing one
removes exactly 1/6 of the output ((1 + f_a/n) with f_a = -1). h_i is the
Prandtl-Ishlinskii model of eq. (2)-(4) with each layer's own operator memory
(volt-equivalent, trap 1 in params.py).
"""
from __future__ import annotations

import bisect
import math

import numpy as np
from numba import njit
from scipy.linalg import expm

from .params import N_CHANNELS, PlantParams

NOISE_BLOCK = 4096   # sensor noise samples drawn from the generator at a time


def pchip_slopes(t: list[float], v: list[float]) -> list[float]:
    """The slopes of the monotone cubic (PCHIP) through (t, v), by the rules scipy's
    PchipInterpolator uses (Fritsch-Butland: 0 at a local extremum or flat piece, else the
    weighted harmonic mean of the neighbouring secants; one-sided three-point ends, kept
    shape-preserving). Written here so the node does not load scipy.interpolate (0.37 s of
    its start-up); tests/test_physics.py checks it against scipy's."""
    n = len(t)
    h = [t[i + 1] - t[i] for i in range(n - 1)]
    m = [(v[i + 1] - v[i]) / h[i] for i in range(n - 1)]
    if n == 2:
        return [m[0], m[0]]
    d = [0.0] * n
    for k in range(1, n - 1):
        if m[k - 1] * m[k] <= 0:
            continue
        w1, w2 = 2 * h[k] + h[k - 1], h[k] + 2 * h[k - 1]
        d[k] = (w1 + w2) / (w1 / m[k - 1] + w2 / m[k])

    def edge(h0, h1, m0, m1):
        e = ((2 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
        if math.copysign(1, e) != math.copysign(1, m0) or e == 0 or m0 == 0:
            return 0.0
        if math.copysign(1, m0) != math.copysign(1, m1) and abs(e) > abs(3 * m0):
            return 3 * m0
        return e
    d[0] = edge(h[0], h[1], m[0], m[1])
    d[-1] = edge(h[-1], h[-2], m[-1], m[-2])
    return d


class PsiCurve:
    """psi(T): PCHIP through the support points, linear outside (trap 8)."""

    def __init__(self, points: tuple[tuple[float, float], ...]):
        t = [float(p[0]) for p in points]
        v = [float(p[1]) for p in points]
        if len(t) < 2:
            raise ValueError("psi_points: expected at least two (temperature, psi) points")
        if any(b <= a for a, b in zip(t, t[1:])):
            raise ValueError("psi_points: expected strictly increasing temperatures")
        d = pchip_slopes(t, v)
        self._lo, self._hi = t[0], t[-1]
        self._dlo, self._dhi = d[0], d[-1]
        self._vlo, self._vhi = v[0], v[-1]
        # per interval, the cubic Hermite piece c0 dt^3 + c1 dt^2 + c2 dt + c3 (plain floats:
        # the chamber sets the temperature every 10 ms)
        self._breaks = t
        self._coef = []
        for i in range(len(t) - 1):
            hi = t[i + 1] - t[i]
            mi = (v[i + 1] - v[i]) / hi
            self._coef.append(((d[i] + d[i + 1] - 2 * mi) / hi ** 2, (3 * mi - 2 * d[i] - d[i + 1]) / hi, d[i], v[i]))

    def __call__(self, temp_c: float) -> float:
        if temp_c < self._lo:
            return self._vlo + self._dlo * (temp_c - self._lo)
        if temp_c > self._hi:
            return self._vhi + self._dhi * (temp_c - self._hi)
        i = min(bisect.bisect_right(self._breaks, temp_c) - 1, len(self._coef) - 1)
        c0, c1, c2, c3 = self._coef[i]
        dt = temp_c - self._breaks[i]
        return ((c0 * dt + c1) * dt + c2) * dt + c3


class PIHysteresisBank:
    """Prandtl-Ishlinskii operators of eq. (4) for several channels at once.

    state[c, j] is the output of backlash operator j of channel c; it starts at 0
    (a discharged stack). ``update(u)`` applies eq. (4) and returns h per channel.
    """

    def __init__(self, weights, thresholds, channels: int):
        self.w = np.ascontiguousarray(weights, dtype=float)
        self.r = np.ascontiguousarray(thresholds, dtype=float)
        self.state = np.zeros((channels, len(self.r)))

    def update(self, u: np.ndarray, weight_scale: float = 1.0) -> np.ndarray:
        uc = u[:, None]
        s = np.minimum(uc + self.r, self.state)
        np.maximum(uc - self.r, s, out=self.state)
        return (self.state @ self.w) * weight_scale


def zoh_matrices(k_m: float, b_m: float, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH of x'' + b_m x' + k_m x = k_m f: returns (Ad, Bd) for [x, x']."""
    a = np.array([[0.0, 1.0], [-k_m, -b_m]])
    b = np.array([[0.0], [k_m]])
    m = np.zeros((3, 3))
    m[:2, :2] = a * ts
    m[:2, 2:] = b * ts
    e = expm(m)
    return e[:2, :2], e[:2, 2]


# _plant_step's coefficient vector: indices into DPSAPlant._coef
_GAIN, _PSI, _HSCALE, _A00, _A01, _A10, _A11, _B0, _B1 = range(9)
_D_AMP, _D_OMEGA, _D_PHASE = 9, 12, 15   # three each
_TEMP, _EXPANSION, _TS, _TAU = 18, 19, 20, 21   # body temperature, thermal expansion (_plant_advance)
N_COEF = 22
# DPSAPlant._th: the thermal expansion's state
_XTH, _PREV_TEMP, _HAS_PREV = 0, 1, 2


@njit("UniTuple(float64, 2)(float64[::1], float64[:, ::1], float64[::1], float64[:, ::1], float64[::1], float64[::1], float64[::1], float64)", cache=True, nogil=True)
def _plant_step(volts, st, r, aw, alive, coef, state, t):  # pragma: no cover - compiled
    """One period of eq. (1)-(4), compiled: clamp, PI operators in place (eq. 4), the
    force of all layers, the disturbance, the exact ZOH of the mechanics. Returns
    (x, f) and updates ``st`` (operators) and ``state`` ([x, x']) in place. The same
    arithmetic as ``PIHysteresisBank.update`` and eq. (1) (tested against them)."""
    su = 0.0
    sh = 0.0
    for c in range(st.shape[0]):
        u = volts[c]
        if u > 100.0:
            u = 100.0
        if not u > 0.0:     # also maps NaN to 0 V
            u = 0.0
        su += alive[c] * u
        for j in range(st.shape[1]):
            v = st[c, j]
            hi = u + r[j]
            if v > hi:
                v = hi
            lo = u - r[j]
            if v < lo:
                v = lo
            st[c, j] = v
            sh += aw[c, j] * v
    tw = 2.0 * math.pi * t
    d = 0.0
    for i in range(3):
        d += coef[_D_AMP + i] * math.sin(tw * coef[_D_OMEGA + i] + coef[_D_PHASE + i])
    f = coef[_GAIN] * (coef[_PSI] * su - coef[_HSCALE] * sh) + d
    s0, s1 = state[0], state[1]
    x0 = coef[_A00] * s0 + coef[_A01] * s1 + coef[_B0] * f
    state[1] = coef[_A10] * s0 + coef[_A11] * s1 + coef[_B1] * f
    state[0] = x0
    return x0, f


@njit("UniTuple(float64, 3)(float64[::1], float64[:, ::1], float64[::1], float64[:, ::1], float64[::1], "
      "float64[::1], float64[::1], float64[::1], float64, float64[::1], int64, float64)", cache=True, nogil=True)
def _plant_advance(volts, st, r, aw, alive, coef, state, th, t, noise, i, noise_um):  # pragma: no cover
    """A whole period of the plant, compiled: ``_plant_step`` (eq. 1-4), the thermal
    expansion driven by the body temperature's change since the last period, and, when
    ``i`` >= 0, the sensor reading x + noise_um * noise[i]. Returns (x, reading, f).
    The same arithmetic, in the same order, as the Python it replaced (tested)."""
    x0, f = _plant_step(volts, st, r, aw, alive, coef, state, t)
    temp = coef[_TEMP]
    if th[_HAS_PREV] != 0.0 and (temp != th[_PREV_TEMP] or th[_XTH] != 0.0):
        dtemp = temp - th[_PREV_TEMP]
        th[_XTH] += coef[_EXPANSION] * dtemp - th[_XTH] * coef[_TS] / coef[_TAU]
    th[_PREV_TEMP] = temp
    th[_HAS_PREV] = 1.0
    x = x0 + th[_XTH]
    y = x + noise_um * noise[i] if i >= 0 else x
    return x, y, f


class DPSAPlant:
    """Eight-layer DPSA with breakdown, temperature, disturbance and noise.

    Temperature enters through ``temperature_c`` (the actuator body, set by the
    chamber model every sample). ``rng`` draws the disturbance phases and the
    sensor noise, so a seed fixes the whole run.
    """

    def __init__(self, params: PlantParams, ts: float, rng: np.random.Generator):
        params.validate()
        self.p = params
        self.ts = ts
        self.rng = rng
        self.psi_curve = PsiCurve(params.psi_points)
        self.hyst = PIHysteresisBank(params.pi_weights, params.pi_thresholds, N_CHANNELS)
        self.alive = np.ones(N_CHANNELS)
        self.state = np.zeros(2)  # x [µm], x' [µm/s]
        self._ad, self._bd = zoh_matrices(params.k_m, params.b_m, ts)
        (self._a00, self._a01), (self._a10, self._a11) = self._ad.tolist()
        self._b0, self._b1 = self._bd.tolist()
        # per-step work buffers: clamped volts, operator bounds u -/+ r, alive x weights
        self._u = np.zeros(N_CHANNELS)
        self._lo = np.zeros((N_CHANNELS, len(self.hyst.r)))
        self._hi = np.zeros_like(self._lo)
        self._aw = np.outer(self.alive, self.hyst.w)
        self._gain = params.d33_um_per_v / params.n_nominal
        self._th = np.zeros(3)   # x_thermal, previous body temperature, whether there is one
        self.temperature_c = 22.0
        self.t = 0.0
        # d(t): three sines with seeded frequencies (0.5-40 Hz) and phases, bounded by
        # disturbance_um (sum of amplitudes).
        self._d_freq = [float(v) for v in rng.uniform(0.5, 40.0, 3)]
        self._d_phase = [float(v) for v in rng.uniform(0, 2 * np.pi, 3)]
        self._d_amp = [0.5 * params.disturbance_um, 0.3 * params.disturbance_um, 0.2 * params.disturbance_um]
        self._coef = np.zeros(N_COEF)
        self._coef[_GAIN] = self._gain
        self._coef[_A00:_B1 + 1] = [self._a00, self._a01, self._a10, self._a11, self._b0, self._b1]
        self._coef[_D_AMP:_D_AMP + 3] = self._d_amp
        self._coef[_D_OMEGA:_D_OMEGA + 3] = self._d_freq
        self._coef[_D_PHASE:_D_PHASE + 3] = self._d_phase
        self._coef[_PSI], self._coef[_HSCALE], self._coef[_TEMP] = self.psi, self._hscale, self._temp
        self._coef[_EXPANSION], self._coef[_TS], self._coef[_TAU] = params.expansion_um_per_c, ts, params.expansion_tau_s
        self.noise_um = params.noise_um
        self._noise = np.zeros(0)   # white noise, drawn in blocks of NOISE_BLOCK
        self._noise_i = 0
        self.last_force = 0.0

    # -- ground truth -------------------------------------------------------------
    @property
    def temperature_c(self) -> float:
        return self._temp

    @temperature_c.setter
    def temperature_c(self, value: float) -> None:
        # psi and the hysteresis scale change only with temperature: cache them
        self._temp = float(value)
        self.psi = self.psi_curve(self._temp)
        cold = 22.0 - self._temp
        self._hscale = 1.0 + self.p.cold_hysteresis_per_c * cold if cold > 0 else 1.0
        coef = getattr(self, "_coef", None)
        if coef is not None:
            coef[_PSI], coef[_HSCALE], coef[_TEMP] = self.psi, self._hscale, self._temp

    @property
    def x_thermal(self) -> float:
        """Thermal expansion accumulated since the sensor was zeroed (µm)."""
        return float(self._th[_XTH])

    @x_thermal.setter
    def x_thermal(self, value: float) -> None:
        self._th[_XTH] = value

    @property
    def _prev_temp(self) -> float | None:
        """The body temperature of the last period (None before the first)."""
        return float(self._th[_PREV_TEMP]) if self._th[_HAS_PREV] else None

    @_prev_temp.setter
    def _prev_temp(self, value: float | None) -> None:
        self._th[_HAS_PREV] = value is not None
        self._th[_PREV_TEMP] = 0.0 if value is None else value

    def set_disturbance(self, disturbance_um: float) -> None:
        """New bound of d(t) (the sum of its three amplitudes), same frequencies and phases."""
        if disturbance_um < 0:
            raise ValueError(f"disturbance_um: expected >= 0, got {disturbance_um}")
        self._d_amp = [0.5 * disturbance_um, 0.3 * disturbance_um, 0.2 * disturbance_um]
        self._coef[_D_AMP:_D_AMP + 3] = self._d_amp

    @property
    def displacement_um(self) -> float:
        return float(self.state[0] + self.x_thermal)

    def break_layer(self, channel: int) -> None:
        """Permanent breakdown (thermal crack): the layer stops contributing."""
        if not 0 <= channel < N_CHANNELS:
            raise ValueError(f"layer: expected a channel 0..{N_CHANNELS - 1}, got {channel}")
        self.alive[channel] = 0.0
        self._aw = np.outer(self.alive, self.hyst.w)

    def disturbance(self, t: float) -> float:
        a, f, ph = self._d_amp, self._d_freq, self._d_phase
        tw = 2 * math.pi * t
        return (a[0] * math.sin(tw * f[0] + ph[0]) + a[1] * math.sin(tw * f[1] + ph[1])
                + a[2] * math.sin(tw * f[2] + ph[2]))

    # -- stepping -----------------------------------------------------------------
    def hysteresis_scale(self) -> float:
        return self._hscale

    def step(self, volts: np.ndarray) -> float:
        """Hold ``volts`` (8 channels, clamped to 0-100 V) for one period.

        The arithmetic of ``PIHysteresisBank.update`` and eq. (1), fused in one compiled
        kernel (``_plant_step``: this runs every period, and numpy's per-call cost at
        eight channels was most of the plant's time): the operators are updated in
        place, and sum_i a_i (psi u_i - s h_i) = psi (a . u) - s sum_ij a_i w_j state_ij.
        """
        if (type(volts) is not np.ndarray or volts.dtype != np.float64 or volts.shape != (N_CHANNELS,)
                or not volts.flags.c_contiguous):
            volts = np.ascontiguousarray(volts, dtype=float)   # the kernel reads exactly 8 float64, unchecked
            if volts.shape != (N_CHANNELS,):
                raise ValueError(f"volts: expected {N_CHANNELS} channel voltages, got shape {volts.shape}")
        return self._advance(volts, -1)[0]

    def step_measure(self, volts: np.ndarray) -> tuple[float, float]:
        """``step(volts)`` and then ``measure()``, in one compiled call: (true displacement,
        reading), the same numbers and the same noise stream. What the node does every
        sample; ``volts`` must be a C-contiguous float64 array of the eight channels (the
        node's own DAC buffer: not checked)."""
        return self._advance(volts, self._noise_index())

    def _advance(self, volts: np.ndarray, i: int) -> tuple[float, float]:
        """One compiled period (``_plant_advance``); a reading with noise[i] if i >= 0."""
        x, y, self.last_force = _plant_advance(volts, self.hyst.state, self.hyst.r, self._aw, self.alive,
                                               self._coef, self.state, self._th, self.t, self._noise, i,
                                               self.noise_um)
        self.t += self.ts
        return x, y

    def _noise_index(self) -> int:
        """The next sample of the sensor's noise stream (drawn in blocks), or -1 without noise."""
        if self.noise_um <= 0:
            return -1
        i = self._noise_i
        if i >= self._noise.shape[0]:
            self._noise = self.rng.standard_normal(NOISE_BLOCK)
            i = 0
        self._noise_i = i + 1
        return i

    def advance_idle(self, seconds: float, temp_fn, dt: float = 1.0) -> None:
        """Fast-forward an idle soak: channels at 0 V, mechanics at rest.

        ``temp_fn(dt)`` advances the chamber by dt and returns the body temperature.
        Only the thermal states move; the mechanical state relaxes to its rest point and the
        sensor is zeroed at the end (see PlantParams.expansion_um_per_c).
        """
        steps = max(1, int(math.ceil(seconds / dt)))
        dt = seconds / steps
        self.hyst.update(np.zeros(N_CHANNELS))
        for _ in range(steps):
            temp = temp_fn(dt)
            self.temperature_c = temp
            self._prev_temp = temp
        self.state[:] = 0.0
        self.x_thermal = 0.0  # the sensor is zeroed after a soak (params.expansion_um_per_c)
        self.t += seconds

    def measure(self) -> float:
        """Capacitive sensor reading (µm) with seeded white noise (drawn in blocks)."""
        i = self._noise_index()
        x = self.displacement_um
        return x if i < 0 else x + self.noise_um * float(self._noise[i])
