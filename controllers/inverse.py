"""The feedforward's inverse of G(s) by NPZ-Ignore (trap 7), numpy only, so that a run's
checks (hil.run.prepare) can tell whether a model can be inverted without loading the
controllers' compiled kernels.

The right-half-plane zeros of G cannot be inverted (the inverse would be unstable): they
are dropped, keeping their DC gain (NPZ-Ignore). Only G's normalised dynamics G(s)/G(0)
are inverted, rolled off by two first-order poles at ``f_roll_hz`` so the inverse is
proper; a model whose inverse is improper even then is refused.
"""
from __future__ import annotations

import numpy as np


def npz_ignore_inverse(g_num, g_den, f_roll_hz: float = 1000.0):
    """(inv_num, inv_den, nmp_zeros) of the rolled-off NPZ-Ignore inverse of G(s)/G(0);
    ValueError if it is improper."""
    num = np.trim_zeros(np.asarray(g_num, float), "f")
    den = np.asarray(g_den, float)
    zeros = np.roots(num)
    lead = num[0]
    mp = zeros[np.real(zeros) < 0]
    nmp = zeros[np.real(zeros) >= 0]
    n_mp = np.real(np.poly(mp)) * lead
    dc_nmp = float(np.real(np.prod(-nmp))) if len(nmp) else 1.0
    n_eff = n_mp * dc_nmp  # NPZ-Ignore numerator
    dc = num[-1] / den[-1]
    tau = 1.0 / (2 * np.pi * f_roll_hz)
    roll = np.polymul([tau, 1.0], [tau, 1.0])
    inv_num = den * dc  # normalise: Gn = G / G(0)
    inv_den = np.polymul(n_eff, roll)
    if len(inv_num) > len(inv_den):
        raise ValueError("FFFB: the inverse is improper even after the roll-off; raise its order")
    return inv_num, inv_den, nmp
