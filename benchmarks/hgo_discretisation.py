"""README's trap 6 figure: what discretising the high-gain observer exactly buys.

controllers.observers.HGO discretises the continuous observer exactly (u' as impulses at
the sample instants, y with a first-order hold between samples). The alternative, a
backward difference (implicit Euler, x_k = (I - Ts A)^-1 (x_{k-1} + Ts H y_k)), is stable
too but lags. Both are fed the samples of a sine y(t) (no drive term: u = h) and compared
at every sample after the first 0.2 s with the continuous observer's own steady-state
response to that sine, C (jwI - A)^-1 H, computed in closed form: the figure is the
largest error of the displacement estimate x-hat, in µm, for a sine of 4 µm amplitude.

Deterministic (no noise, no random draw): the same figures on every machine. Not a
speed benchmark (run_all.py does not run it); tests/test_observers.py checks its ratio.

    python benchmarks/hgo_discretisation.py [--freq 1 20 100] [--amplitude 4]
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controllers.model import ModelDescription  # noqa: E402
from controllers.observers import HGO  # noqa: E402

TS = 1 / 2500


def errors(freq: float, amplitude: float = 4.0, dur: float = 1.0, skip: float = 0.2) -> tuple[float, float]:
    """(exact, backward difference): the largest |x-hat - x-hat continuous|, µm."""
    exact = HGO(ModelDescription(), ts=TS)
    a, h = exact.a_h, exact.gains
    w = 2 * math.pi * freq
    g = np.linalg.solve(1j * w * np.eye(3) - a, h)          # the continuous observer's response to e^{jwt}
    back = np.linalg.inv(np.eye(3) - TS * a)
    xb = np.zeros(3)
    err_e = err_b = 0.0
    for k in range(int(dur / TS)):
        t = k * TS
        y = amplitude * math.sin(w * t)
        xe = exact.step(y, 0.0, 1.0, 0.0)
        xb = back @ (xb + TS * h * y)
        if t >= skip:
            ref = amplitude * (g[0] * complex(math.cos(w * t), math.sin(w * t))).imag
            err_e, err_b = max(err_e, abs(xe[0] - ref)), max(err_b, abs(xb[0] - ref))
    return err_e, err_b


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="The HGO's discretisation error, exact vs backward difference.")
    ap.add_argument("--freq", type=float, nargs="+", default=[1.0, 20.0, 50.0, 100.0], help="sine frequencies, Hz")
    ap.add_argument("--amplitude", type=float, default=4.0, help="sine amplitude, µm (default 4)")
    args = ap.parse_args(argv)
    print(f"HGO displacement estimate against the continuous observer, {args.amplitude:g} µm sine, 2.5 kHz")
    print("    Hz   exact µm   backward difference µm   ratio")
    for fr in args.freq:
        e, b = errors(fr, args.amplitude)
        print(f"{fr:6g}   {e:8.2g}   {b:22.2g}   {b / e:5.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
