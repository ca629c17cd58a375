"""The model's response, vectorised for the fit: the backlash operators of eq. (4) over a
whole sweep at once (``backlash_outputs``, equal to controllers.hysteresis.PIModel's
per-sample recursion: tested), the exact ZOH of the stack's dynamics as a filter, and the
identified model simulated on a drive (``simulate_model``)."""
from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from controllers.lti import zoh
from controllers.model import ModelDescription


def backlash_outputs(u: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """H_i[u] of eq. (4) for every sample and operator (memory starts at 0).

    Computed per monotone run of u rather than per sample: while u does not fall,
    min(u_k + r, H_{k-1}) = H_{k-1} (H never leaves [u - r, u + r]), so
    H_k = max(H_start, u_k - r) over the whole run; while it falls, H_k = min(H_start,
    u_k + r). A sweep has a few hundred runs against thousands of samples, which makes
    threshold refinement (hundreds of evaluations) affordable. Equal to the per-sample
    recursion (tested)."""
    u = np.asarray(u, float)
    r = np.asarray(thresholds, float)
    n = len(u)
    out = np.empty((n, len(r)))
    if n == 0:
        return out
    out[0] = np.maximum(u[0] - r, np.minimum(u[0] + r, 0.0))
    if n == 1:
        return out
    step = np.sign(np.diff(u))
    nz = np.flatnonzero(step)
    if nz.size == 0:   # constant input: the state stays where sample 0 left it
        out[1:] = out[0]
        return out
    # a flat step keeps the direction before it (the first flat steps: the first direction)
    idx = np.maximum.accumulate(np.where(step != 0, np.arange(n - 1), 0))
    idx[:nz[0]] = nz[0]
    direction = step[idx]                                  # direction of the step into sample k + 1
    starts = np.flatnonzero(np.diff(direction)) + 1        # run boundaries, in step indices
    bounds = np.concatenate([[0], starts, [n - 1]]) + 1    # run j covers samples bounds[j]..bounds[j+1]-1
    h = out[0]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if direction[a - 1] > 0:
            np.maximum(h, u[a:b, None] - r, out=out[a:b])
        else:
            np.minimum(h, u[a:b, None] + r, out=out[a:b])
        h = out[b - 1]
    return out


def filter_coeffs(k_m: float, b_m: float, ts: float):
    """lfilter coefficients of the exact ZOH of x'' + b_m x' + k_m x = k_m F, mapping
    F[k] (held over [k, k+1)) to x at sample k+1: with x_{k+1} = Ad x_k + Bd F_k,
    X(z) z = C adj(zI - Ad) Bd / det(zI - Ad) F(z)."""
    a = np.array([[0.0, 1.0], [-k_m, -b_m]])
    ad, bd = zoh(a, np.array([[0.0], [k_m]]), ts)
    b0, b1 = bd[0, 0], bd[1, 0]
    num = np.array([b0, ad[0, 1] * b1 - ad[1, 1] * b0])
    den = np.array([1.0, -np.trace(ad), np.linalg.det(ad)])
    return num, den


ZERO_THRESHOLD_V = 0.1  # operators below this threshold are the identity (absorbed, weight 0)


def regressors(sw, thresholds: np.ndarray) -> np.ndarray:
    """u and the outputs of the operators with a non-zero threshold."""
    h = backlash_outputs(sw.u, thresholds[thresholds >= ZERO_THRESHOLD_V])
    return np.column_stack([sw.u, h])


def simulate_model(model: ModelDescription, u: np.ndarray, ts: float, psi: float = 1.0, settle: bool = False):
    """Output of the identified model for a drive u (µm, response to u[k] at k+1)."""
    thr = np.asarray(model.pi_thresholds)
    h = backlash_outputs(u, thr) @ np.asarray(model.pi_weights)
    f = model.d33_um_per_v * (psi * u - h)
    if settle:
        return f
    num, den = filter_coeffs(model.k_m, model.b_m, ts)
    return lfilter(num, den, f)
