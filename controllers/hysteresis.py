"""Prandtl-Ishlinskii model (eq. 2-4) and its inverse, as the controllers use them.

``PIModel.step(u)`` returns h(u) (volt-equivalent, see firmware_model.params trap 1)
and commits the operators' memory. ``PIInverse`` is the *inverse multiplicative
structure* used by the FFFB controller: given the wanted linear input v = u - h(u) it
returns u. u - h(u) is strictly increasing on every branch because no partial sum of
the Table I weights reaches 1, so u = v + h(u) is a contraction (|dh/du| <= max
partial weight sum = 0.30 < 1) and a few fixed-point iterations from the previous u
solve it to 1e-9 V without the one-sample delay of the textbook structure.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit("float64(float64[::1], float64[::1], float64[::1], float64, boolean)", cache=True, nogil=True)
def _pi_apply(state, r, w, u, commit):  # pragma: no cover - compiled
    """h(u) = sum_j w_j max(u - r_j, min(u + r_j, s_j)) (eq. 4); the new memory is written
    to ``state`` only if ``commit``."""
    out = 0.0
    for j in range(state.shape[0]):
        s = state[j]
        if s > u + r[j]:
            s = u + r[j]
        elif s < u - r[j]:
            s = u - r[j]
        if commit:
            state[j] = s
        out += w[j] * s
    return out


@njit("float64(float64[::1], float64[::1], float64[::1], float64, float64, float64, float64, int64, float64)", cache=True, nogil=True)
def _pi_invert(state, r, w, v, u, u_min, u_max, iterations, tol):  # pragma: no cover - compiled
    """The fixed point u = clamp(v + h(u)) from u (see PIInverse), then commit h(u)."""
    for _ in range(iterations):
        un = min(max(v + _pi_apply(state, r, w, u, False), u_min), u_max)
        if abs(un - u) < tol:
            u = un
            break
        u = un
    _pi_apply(state, r, w, u, True)
    return u


class PIModel:
    """h(u) = sum_j w_j F_rj[u] with the backlash operators of eq. (4).

    Scalar input, nine operators, stepped every period: a compiled loop (``_pi_apply``;
    numpy's per-call cost dominates at this size, and plain Python took 0.9 µs).
    ``state`` is the operators' memory (float array)."""

    def __init__(self, weights, thresholds):
        self.w = np.ascontiguousarray(weights, dtype=float)
        self.r = np.ascontiguousarray(thresholds, dtype=float)
        if self.w.shape != self.r.shape:
            raise ValueError(f"pi_weights/pi_thresholds: expected equal lengths, got {self.w.size} and {self.r.size}")
        if np.any(~(self.r >= 0)):
            raise ValueError(f"pi_thresholds: expected every threshold >= 0 (eq. 4), got {self.r.tolist()}")
        self.state = np.zeros(self.r.size)

    def _apply(self, u: float, commit: bool) -> float:
        return _pi_apply(self.state, self.r, self.w, float(u), commit)

    def peek(self, u: float) -> float:
        """h(u) from the current memory, without committing."""
        return self._apply(u, False)

    def step(self, u: float) -> float:
        return _pi_apply(self.state, self.r, self.w, float(u), True)

    def reset(self) -> None:
        self.state[:] = 0.0

    def max_slope(self) -> float:
        """Largest |dh/du| over all branches: the largest |partial sum| of weights."""
        order = np.argsort(self.r)
        c = np.cumsum(self.w[order])
        return float(np.max(np.abs(c)))


class PIInverse:
    def __init__(self, weights, thresholds, *, u_min: float = 0.0, u_max: float = 100.0, iterations: int = 30,
                 tol: float = 1e-9):
        self.model = PIModel(weights, thresholds)
        if self.model.max_slope() >= 1.0:
            raise ValueError("pi_weights: the inverse needs every partial weight sum below 1 "
                             f"(got {self.model.max_slope():.3f}); u - h(u) would not be monotone")
        self.u_min, self.u_max = u_min, u_max
        self.iterations, self.tol = iterations, tol
        self.u = 0.0

    def step(self, v: float) -> float:
        """u with u - h(u) = v (clamped to [u_min, u_max]); commits the memory."""
        m = self.model
        self.u = _pi_invert(m.state, m.r, m.w, float(v), self.u, self.u_min, self.u_max, self.iterations, self.tol)
        return self.u
