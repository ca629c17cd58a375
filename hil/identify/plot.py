"""The picture of a fit (``plot_fit``: the analogue of the paper's Fig. 4) and the
measured frequency response it draws (``measured_frf``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from controllers.model import ModelDescription

from hil.identify.pimodel import simulate_model
from hil.identify.sweep import Sweep


MAX_PLOTTED_LOGS = 8


def plot_fit(model: ModelDescription, sweeps: list[Sweep], path: str | Path) -> Path:
    """A picture of the fit (the analogue of the paper's Fig. 4), one row per log (the
    first MAX_PLOTTED_LOGS): measured and model displacement over time, the model error,
    and the hysteresis loop (displacement against voltage, less the best straight line,
    since the loop is only ~2 % of the stroke wide). A last row sets the identified G(s)
    against the paper's eq. (20)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    path = Path(path)
    shown = sweeps[:MAX_PLOTTED_LOGS]
    fig, axes = plt.subplots(len(shown) + 1, 3, figsize=(13, 2.5 * (len(shown) + 1)), squeeze=False,
                             gridspec_kw={"width_ratios": [2.2, 2.2, 1.3]})
    _plot_transfer_functions(axes[-1], model, shown[0].ts, shown)
    for row, sw in zip(axes, shown):
        yhat = simulate_model(model, sw.u, sw.ts, psi=model.psi_at(sw.temperature_c))
        yhat = yhat + float(np.nanmean(sw.y - yhat))
        e = sw.y - yhat          # NaN where a reading was lost: a gap in the lines
        t = np.arange(1, len(sw.u) + 1) * sw.ts
        name = Path(sw.path).parent.name or Path(sw.path).name
        row[0].plot(t, sw.y, color="tab:blue", lw=1.0, label="measured")
        row[0].plot(t, yhat, color="tab:orange", lw=0.8, ls="--", label="model")
        row[0].set_title(f"{name}  ({sw.temperature_c:.1f} °C)", fontsize=9, loc="left")
        row[0].set_ylabel("µm")
        row[1].plot(t, 1e3 * e, color="tab:red", lw=0.6)
        row[1].set_title(f"model error: RMSE {np.sqrt(np.nanmean(e ** 2)):.4f} µm, MAXE {np.nanmax(np.abs(e)):.4f} µm",
                         fontsize=9, loc="left")
        row[1].set_ylabel("nm")
        # the loop is ~2 % of the stroke wide: show it against the best straight line; of a
        # sweep with many cycles (a chirp) only its first two loops, the slow ones (all of
        # them drawn over each other are a solid blob)
        m = sw.measured
        line = np.polyfit(sw.u[m], sw.y[m], 1)
        end, loops = _first_loops(sw.u, 2)
        row[2].plot(sw.u[:end], (sw.y - np.polyval(line, sw.u))[:end], color="tab:blue", lw=0.8)
        row[2].plot(sw.u[:end], (yhat - np.polyval(line, sw.u))[:end], color="tab:orange", lw=0.6, ls="--")
        row[2].set_title("hysteresis: y − best line in u" + (f" (first {loops})" if end < len(sw.u) else ""),
                         fontsize=9, loc="left")
        row[2].set_ylabel("µm")
        for ax in row:
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8, loc="upper left")
    axes[-2][0].set_xlabel("time (s)")
    axes[-2][1].set_xlabel("time (s)")
    axes[-2][2].set_xlabel("volts per layer (V)")
    more = f" (first {MAX_PLOTTED_LOGS} of {len(sweeps)} logs)" if len(sweeps) > len(shown) else ""
    fig.suptitle(f"identified model against the sweeps{more}: {model.source}", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _first_loops(u: np.ndarray, loops: int) -> tuple[int, int]:
    """(end, loops): the samples up to the end of the first ``loops`` loops of u (a loop:
    up and back down, two reversals), or all of them when u has no more than that."""
    d = np.diff(u)
    d = d[np.abs(d) > 1e-6 * max(float(np.ptp(u)), 1e-12)]
    idx = np.flatnonzero(np.abs(np.diff(u)) > 1e-6 * max(float(np.ptp(u)), 1e-12))
    if len(d) < 3:
        return len(u), 0
    rev = idx[1:][np.sign(d[1:]) != np.sign(d[:-1])]
    if len(rev) <= 2 * loops + 2:
        return len(u), 0
    return int(rev[2 * loops]) + 1, loops


FRF_SEGMENT = 1024        # samples per Welch segment: 2.4 Hz resolution at 2.5 kHz
FRF_MIN_COHERENCE = 0.9   # measured points drawn where the coherence reaches this


def measured_frf(sw: Sweep) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(f Hz, H1 = Pyu/Puu in µm/V, coherence) of a sweep by Welch's method (Hann
    segments of FRF_SEGMENT, half overlap, detrended); lost readings are interpolated for
    the estimate. H1 carries the hysteresis (it is the best linear fit at each frequency),
    so its gain sits near the loop's mean slope, as G(s)'s DC gain does."""
    from scipy.signal import coherence, csd, welch
    y = sw.y.copy()
    bad = ~np.isfinite(y)
    if bad.any():
        k = np.arange(len(y))
        y[bad] = np.interp(k[bad], k[~bad], y[~bad])
    n = min(FRF_SEGMENT, len(y) // 4)
    fs = 1.0 / sw.ts
    f, puu = welch(sw.u, fs=fs, nperseg=n, detrend="linear")
    _, puy = csd(sw.u, y, fs=fs, nperseg=n, detrend="linear")
    _, coh = coherence(sw.u, y, fs=fs, nperseg=n, detrend="linear")
    with np.errstate(divide="ignore", invalid="ignore"):
        h = puy / puu
    return f[1:], h[1:], coh[1:]


def _plot_transfer_functions(row, model: ModelDescription, ts: float, sweeps: list[Sweep] = ()) -> None:
    """Last row of plot_fit: the frequency response measured from the sweeps (H1 by
    Welch's method, points where the coherence is at least FRF_MIN_COHERENCE) against the
    identified G(s) and the paper's eq. (20) (trap 7: G(s) and Table I disagree), as
    magnitude, phase, and the coherence itself."""
    paper = ModelDescription()
    f = np.logspace(0, np.log10(0.5 / ts), 400)
    s_ = 2j * np.pi * f
    for md, label, style in ((model, "identified G(s)", dict(color="tab:orange")),
                             (paper, "paper's eq. (20)", dict(color="tab:gray", ls="--"))):
        g = np.polyval(md.g_num, s_) / np.polyval(md.g_den, s_)
        row[0].loglog(f, np.abs(g), label=label, **style)
        row[1].semilogx(f, np.degrees(np.unwrap(np.angle(g))), **style)
    colors = ("tab:blue", "tab:green", "tab:purple", "tab:brown")
    for i, sw in enumerate(sweeps[:len(colors)]):
        if len(sw.u) < 4 * 64:
            continue
        fm, h, coh = measured_frf(sw)
        good = (coh >= FRF_MIN_COHERENCE) & np.isfinite(h)
        name = Path(sw.path).parent.name or Path(sw.path).name
        row[2].semilogx(fm, coh, color=colors[i], lw=0.8, label=name)
        if good.sum() >= 3:
            row[0].loglog(fm[good], np.abs(h[good]), ".", ms=3, color=colors[i], label=f"measured: {name}")
            row[1].semilogx(fm[good], np.degrees(np.angle(h[good])), ".", ms=3, color=colors[i])
    row[0].set_title("frequency response: magnitude (µm/V)", fontsize=9, loc="left")
    row[0].set_xlabel("Hz")
    row[0].legend(fontsize=7, loc="lower left")
    row[1].set_title("phase (°)", fontsize=9, loc="left")
    row[1].set_xlabel("Hz")
    row[2].axhline(FRF_MIN_COHERENCE, color="grey", lw=0.7, ls=":")
    row[2].set_ylim(0, 1.05)
    row[2].set_title(f"coherence (points drawn from {FRF_MIN_COHERENCE:g})", fontsize=9, loc="left")
    row[2].set_xlabel("Hz")
    if sweeps:
        row[2].legend(fontsize=7, loc="lower left")
    for ax in row:
        ax.grid(alpha=0.3, which="both")
