"""Small LTI helpers: transfer function to state space and exact ZOH discretisation."""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm
from scipy.signal import tf2ss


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
    from scipy.signal import cont2discrete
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
    ad, bd, cd, dd, _ = cont2discrete((a, b, c, d), ts * w0, method="bilinear")
    return ad, bd, cd, dd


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
