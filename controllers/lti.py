"""Small LTI helpers: transfer function to state space, exact ZOH and bilinear
discretisation.

The state-space realisation and the bilinear map are written here rather than taken
from scipy.signal: importing scipy.signal costs about 0.5 s (it pulls in scipy.stats),
a fifth of a whole `hil run` of the paper's scenario, for two textbook formulas. Tests
check both against scipy.signal.tf2ss and cont2discrete.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm


def tf2ss(num, den) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of the proper transfer function num(s)/den(s) (coefficients in
    descending powers) in controller canonical form: the first row of A holds the
    negated denominator coefficients, B = e1, D the direct feedthrough.

    Same realisation as scipy.signal.tf2ss, so either gives the same matrices (a static
    gain included: one inert state, so that shapes stay 2-D downstream)."""
    num = np.trim_zeros(np.atleast_1d(np.asarray(num, float)), "f")
    den = np.trim_zeros(np.atleast_1d(np.asarray(den, float)), "f")
    if den.size == 0:
        raise ValueError("tf2ss: the denominator is zero")
    if num.size > den.size:
        raise ValueError(f"tf2ss: expected a proper transfer function, got numerator degree {num.size - 1} "
                         f"> denominator degree {den.size - 1}")
    if num.size == 0:
        num = np.zeros(1)
    num, den = num / den[0], den / den[0]
    n = den.size - 1
    num = np.concatenate([np.zeros(den.size - num.size), num])
    d = np.array([[num[0]]])
    if n == 0:  # a static gain: one inert state (A = B = C = 0), as scipy gives it
        return np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), d
    a = np.zeros((n, n))
    a[0, :] = -den[1:]
    a[1:, :-1] = np.eye(n - 1)
    b = np.zeros((n, 1))
    b[0, 0] = 1.0
    c = (num[1:] - num[0] * den[1:]).reshape(1, n)
    return a, b, c, d


def bilinear_ss(a, b, c, d, ts: float):
    """Bilinear (Tustin) map of a continuous state-space model with period ts:
    Ad = (I - A ts/2)^-1 (I + A ts/2), Bd = (I - A ts/2)^-1 B ts,
    Cd = C (I - A ts/2)^-1, Dd = D + C Bd / 2 (the generalised bilinear transform with
    alpha = 1/2, as scipy.signal.cont2discrete(method="bilinear") computes it)."""
    n = a.shape[0]
    ima = np.eye(n) - 0.5 * ts * a
    ad = np.linalg.solve(ima, np.eye(n) + 0.5 * ts * a)
    bd = np.linalg.solve(ima, ts * b)
    cd = np.linalg.solve(ima.T, c.T).T
    dd = d + 0.5 * (c @ bd)
    return ad, bd, cd, dd


def zoh(a: np.ndarray, b: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of x' = a x + b u."""
    n, m = a.shape[0], b.shape[1]
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a * ts
    big[:n, n:] = b * ts
    e = expm(big)
    return e[:n, :n], e[:n, n:]


def tf_zoh(num, den, ts: float):
    """Discrete (A, B, C, D) of num(s)/den(s) under ZOH."""
    a, b, c, d = tf2ss(np.asarray(num, float), np.asarray(den, float))
    ad, bd = zoh(a, b, ts)
    return ad, bd, c, d


def _time_scaled(poly, w0: float) -> np.ndarray:
    p = np.asarray(poly, float)
    deg = len(p) - 1
    return p * w0 ** np.arange(deg, -1, -1)


def tf_bilinear(num, den, ts: float, w0: float | None = None):
    """Discrete (A, B, C, D) of num(s)/den(s) under the bilinear (Tustin) map; keeps the
    phase of biproper filters such as model inverses better than ZOH.

    The polynomials of eq. (20) span 12 decades, so the map is computed in scaled time
    s = w0 * s' (w0 = 1/ts by default), which leaves the discrete system unchanged but
    keeps the matrices well conditioned."""
    w0 = w0 or 1.0 / ts
    num = np.trim_zeros(np.asarray(num, float), "f")
    den = np.trim_zeros(np.asarray(den, float), "f")
    pad = len(den) - len(num)
    if pad < 0:
        raise ValueError("tf_bilinear: expected a proper transfer function")
    num_s = _time_scaled(np.concatenate([np.zeros(pad), num]), w0)
    den_s = _time_scaled(den, w0)
    num_s, den_s = num_s / den_s[0], den_s / den_s[0]
    a, b, c, d = tf2ss(num_s, den_s)
    return bilinear_ss(a, b, c, d, ts * w0)


def foh(a: np.ndarray, b: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First-order-hold discretisation: the input ramps linearly from u_{k-1} to u_k.

    Returns (Phi, G0, G1) with x_k = Phi x_{k-1} + G0 u_{k-1} + G1 (u_k - u_{k-1}).
    Exact for inputs that are linear over each period (a sampled smooth signal)."""
    n, m = a.shape[0], b.shape[1]
    big = np.zeros((n + 2 * m, n + 2 * m))
    big[:n, :n] = a * ts
    big[:n, n:n + m] = b * ts
    big[n:n + m, n + m:] = np.eye(m)
    e = expm(big)
    return e[:n, :n], e[:n, n:n + m], e[:n, n + m:]
