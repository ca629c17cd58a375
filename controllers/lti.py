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


def tf_bilinear(num, den, ts: float):
    """Discrete (A, B, C, D) of num(s)/den(s) under the bilinear (Tustin) map; keeps the
    phase of biproper filters such as model inverses better than ZOH."""
    from scipy.signal import cont2discrete
    a, b, c, d = tf2ss(np.asarray(num, float), np.asarray(den, float))
    ad, bd, cd, dd, _ = cont2discrete((a, b, c, d), ts, method="bilinear")
    return ad, bd, cd, dd
