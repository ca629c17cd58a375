"""The same loop as a run, called directly: plant physics and controller, no bus,
no codec, no node firmware. Used by tests (closed-loop checks of the algorithms) and
by the benchmarks (what the bus and codec cost). Runs never use it."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_model.params import PlantParams
from firmware_model.physics import DPSAPlant


@dataclass
class OfflineResult:
    t: np.ndarray
    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    f_hat: np.ndarray
    p_hat: np.ndarray
    backups: np.ndarray
    fault_times: list

    def rmse(self, t0: float, t1: float) -> float:
        m = (self.t >= t0) & (self.t < t1)
        return float(np.sqrt(np.mean((self.r[m] - self.y[m]) ** 2)))

    def maxe(self, t0: float, t1: float) -> float:
        m = (self.t >= t0) & (self.t < t1)
        return float(np.max(np.abs(self.r[m] - self.y[m])))


def simulate(ctrl, ref: np.ndarray, *, ts: float = 1 / 2500, temperature_c: float = 22.0, faults=(),
             seed: int = 0, plant_params: PlantParams | None = None, preview: int = 11,
             steps: int | None = None) -> OfflineResult:
    """``ctrl`` is a FaultTolerantController; ``faults`` are (time_s, channel) pairs."""
    plant = DPSAPlant(plant_params or PlantParams(), ts, np.random.default_rng(seed))
    plant.temperature_c = temperature_c
    plant._prev_temp = temperature_c
    n = steps or len(ref) - preview
    out = {k: np.zeros(n) for k in ("y", "u", "f", "p")}
    backups = np.zeros((n, 2), bool)
    pending = sorted(faults)
    fired = []
    y = plant.measure()
    for k in range(n):
        t = k * ts
        while pending and t >= pending[0][0]:
            plant.break_layer(pending[0][1])
            fired.append(t)
            pending.pop(0)
        s = ctrl.step(y, ref[k:k + preview])
        out["y"][k], out["u"][k], out["f"][k], out["p"][k] = y, s.u, s.f_hat, s.p_hat
        backups[k] = s.backups
        plant.step(s.channels)
        y = plant.measure()
    return OfflineResult(np.arange(n) * ts, ref[:n], out["y"], out["u"], out["f"], out["p"], backups, fired)
