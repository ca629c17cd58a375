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


class PIModel:
    """h(u) = sum_j w_j F_rj[u] with the backlash operators of eq. (4).

    Scalar input, nine operators: plain Python floats (0.9 µs a step here, against
    2.3 µs for the same arithmetic in numpy, whose per-call cost dominates at this size).
    ``state`` is the operators' memory as a list of floats."""

    def __init__(self, weights, thresholds):
        self.w = np.asarray(weights, dtype=float)
        self.r = np.asarray(thresholds, dtype=float)
        if self.w.shape != self.r.shape:
            raise ValueError(f"pi_weights/pi_thresholds: expected equal lengths, got {self.w.size} and {self.r.size}")
        if np.any(~(self.r >= 0)):
            raise ValueError(f"pi_thresholds: expected every threshold >= 0 (eq. 4), got {self.r.tolist()}")
        self._rw = tuple(zip(self.r.tolist(), self.w.tolist()))
        self.state = [0.0] * len(self._rw)

    def _apply(self, u: float, commit: bool) -> float:
        out = 0.0
        new = []
        for s, (r, w) in zip(self.state, self._rw):
            if s > u + r:        # eq. (4): max(u - r, min(u + r, s))
                s = u + r
            elif s < u - r:
                s = u - r
            new.append(s)
            out += w * s
        if commit:
            self.state = new
        return out

    def peek(self, u: float) -> float:
        """h(u) from the current memory, without committing."""
        return self._apply(u, False)

    def step(self, u: float) -> float:
        return self._apply(u, True)

    def reset(self) -> None:
        self.state = [0.0] * len(self._rw)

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
        u = self.u
        for _ in range(self.iterations):
            un = min(max(v + self.model.peek(u), self.u_min), self.u_max)
            if abs(un - u) < self.tol:
                u = un
                break
            u = un
        self.model.step(u)
        self.u = u
        return u
