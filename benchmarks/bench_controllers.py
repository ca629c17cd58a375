"""Per-step cost of each controller and observer, and the MPC's OSQP update+solve against
an exact dense active-set solve of the same QP (daqp), measured in the same run.

    .venv/bin/pip install -e '.[bench]' && .venv/bin/python benchmarks/bench_controllers.py
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import best_per_call, figures, quick, table  # noqa: E402

from controllers.ftc import FaultTolerantController  # noqa: E402
from controllers.lti import tf_zoh  # noqa: E402
from controllers.model import ModelDescription  # noqa: E402
from controllers.observers import FaultObserver  # noqa: E402
from controllers.tracking import FFFB, MPC, PID  # noqa: E402

TS = 1 / 2500


def reference(n=6000):
    t = np.arange(n + 20) * TS
    return 3.5 - 2.8 * np.cos(2 * np.pi * 50 * t)


def stepper(obj, ref):
    state = {"k": 0, "y": 0.0}

    def step():
        k = state["k"] % 6000
        u = obj.step(state["y"], ref[k:k + 11])
        obj.applied(u)
        state["y"] = 0.9 * state["y"] + 0.1 * 0.0675 * u
        state["k"] += 1
    return step


def model_stepper(obj, ref):
    """Closed loop on the MPC's own model G(s) (ZOH): the loop the MPC is tuned for,
    where bounds bind only at the reference's extremes."""
    a, b, c, _ = tf_zoh(ModelDescription().g_num, ModelDescription().g_den, TS)
    b, c = b[:, 0], c[0]
    state = {"k": 0, "x": np.zeros(a.shape[0])}

    def step():
        k = state["k"] % 6000
        x = state["x"]
        u = obj.step(float(c @ x), ref[k:k + 11])
        obj.applied(u)
        state["x"] = a @ x + b * u
        state["k"] += 1
    return step


CALLS = quick(5000, 300)


def main() -> None:
    ref = reference()
    rows = []
    for name, make in (("PID (integral)", lambda: PID(ts=TS)), ("MPC, first-order stand-in plant (bounds bind often)", lambda: MPC(ts=TS)),
                       ("FFFB", lambda: FFFB(ts=TS))):
        t = best_per_call(stepper(make(), ref), CALLS)
        rows.append((name, f"{t * 1e6:.1f} µs"))
    # the MPC on its own model at 50 Hz: closed form where no bound binds vs OSQP on every step
    for label, shortcut in (("closed form + OSQP when a bound binds", True), ("OSQP on every step", False)):
        mpc = MPC(ts=TS, exact_shortcut=shortcut)
        t = best_per_call(model_stepper(mpc, ref), CALLS)
        share = mpc.solves / max(mpc.solves + mpc.exact, 1)
        rows.append((f"MPC on G(s), {label}", f"{t * 1e6:.1f} µs ({share:.0%} OSQP)"))
    for kind in ("fdesmo", "smo"):
        obs = FaultObserver(ts=TS, kind=kind)
        st = {"k": 0}

        def obs_step(obs=obs, st=st):
            st["k"] += 1
            obs.step(3.0 + 0.01 * np.sin(st["k"] / 10), 45.0, 1.0, 0.1)
        rows.append((f"observer HGO+TPO+{kind.upper()}", f"{best_per_call(obs_step, CALLS) * 1e6:.1f} µs"))
    ftc = FaultTolerantController(MPC(ts=TS), ts=TS, observer="fdesmo")
    st2 = {"k": 0}

    def ftc_step():
        k = st2["k"] % 6000
        ftc.step(3.0, ref[k:k + 11])
        st2["k"] += 1
    best_ftc = best_per_call(ftc_step, CALLS)
    rows.append(("complete FTC: MPC + FDeSMO + reallocation (y held at 3 µm)", f"{best_ftc * 1e6:.1f} µs"))
    print(table(rows, ["per-step cost", "time"]))
    figures("controllers", [{"figure": "complete FTC step: MPC + FDeSMO + reallocation", "value": best_ftc * 1e6,
                             "unit": "µs"}])

    # -- MPC: OSQP update + solve vs daqp on the same QPs ---------------------------------------
    try:
        import daqp
    except ImportError:
        print("\n(daqp not installed: pip install -e '.[bench]' for the OSQP / exact-solve ratio)")
        return
    mpc = MPC(ts=TS)
    qps = []
    y = 0.0
    for k in range(2000):   # record the real QPs of a closed loop (bounds active at times)
        qv, lo, hi = mpc.qp_terms(y, ref[k:k + 11])
        qps.append((qv.copy(), lo.copy(), hi.copy()))
        u = mpc.step(y, ref[k:k + 11])
        mpc.applied(u)
        y = 0.9 * y + 0.1 * 0.0675 * u
    h = np.ascontiguousarray(mpc.hess)
    a0 = np.zeros((0, mpc.m))
    it = {"i": 0}

    def osqp_solve():
        qv, lo, hi = qps[it["i"] % len(qps)]
        it["i"] += 1
        mpc._solve(qv, lo, hi)

    def daqp_solve():
        qv, lo, hi = qps[it["i"] % len(qps)]
        it["i"] += 1
        daqp.solve(h, qv, a0, hi, lo)

    t_osqp = best_per_call(osqp_solve, CALLS)
    t_daqp = best_per_call(daqp_solve, CALLS)
    worst = 0.0
    active = 0
    for qv, lo, hi in qps[::10]:
        _, x1 = mpc._solve(qv, lo, hi)
        x2, _, flag, _ = daqp.solve(h, qv, a0, hi, lo)
        worst = max(worst, abs(x1 - x2[0]))
        active += bool(np.any(np.isclose(x2, lo, atol=1e-6) | np.isclose(x2, hi, atol=1e-6)))
    print(f"\nMPC QP (m = {mpc.m} moves, box bounds), {len(qps)} QPs from a 50 Hz closed loop "
          f"({active}/{len(qps[::10])} sampled with an active bound):")
    print(f"  OSQP update + solve (warm started): {t_osqp * 1e6:.1f} µs")
    print(f"  daqp exact dense active-set solve:  {t_daqp * 1e6:.1f} µs")
    print(f"  ratio OSQP / daqp: {t_osqp / t_daqp:.2f} (target <= 3)")
    print(f"  largest difference in the applied move: {worst:.2e} V")


if __name__ == "__main__":
    main()
