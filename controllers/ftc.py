"""Fault-tolerant reallocation (eq. 16) and the complete FDeSMO-based FTC loop (Fig. 5).

Channels (0-based) follow eq. (16): U = u * (s1, 1, 1, 1, 1, 1, 1, s2), so channel 0
is backup 1, channels 1-6 are the operational layers and channel 7 is backup 2.

Backup logic, eq. (16): s_i = sgn(max(∫ max(r_i - f_hat(t - ts), 0) dt, 0)). The
integrand is never negative, so s_i latches on the first sample where
f_hat < r_i and never turns off: r1 = -0.5 for backup 1, r2 = -0.6 for backup 2.

Trap 4 (rounded fault feedback f_ar). Taken literally, f_ar = round(f_hat) = -1 after
the first breakdown tells the observers' model that only five layers work, although
backup 1 has just restored six: the model then under-predicts, the estimate cannot
return to 0 and the second backup fires on the same fault. Decision: f_ar is the
rounded *accounted* fault, minus the number of layers the logic has declared broken
(= the number of backups it switched on), and the observers' layer factor is
(n_on + f_ar) / n with n_on the number of enabled layers. After one fault and one
backup this is (7 - 1)/6 = 1: f_hat measures only faults not yet answered and returns
to about 0 once the backup works (the self-recovery of Fig. 8b); the next fault drives
it down again through r2. A third fault finds no backup: f_hat stays near -1 and the
loop reports ``unrecovered``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .hysteresis import PIModel
from .model import ModelDescription
from .observers import FaultObserver

R1, R2 = -0.5, -0.6
#: Lost measurements (``measured=False`` steps): after a gap longer than GAP_RESTART
#: samples (10 ms) the observers restart from the next measurement, and backup switching
#: waits HOLDOFF samples (20 ms) for them to settle.
GAP_RESTART = 25
HOLDOFF = 50
#: Bumpless hand-over (FaultTolerantController._hand_over): the fault is taken to have gone
#: unanswered since the last sample at which f-hat was still above ONSET_F; HISTORY samples
#: (0.2 s) of the tracking controller's integral are kept to go back to.
ONSET_F = -0.1
HISTORY = 512
BACKUPS = (0, 7)
OPERATIONAL = (1, 2, 3, 4, 5, 6)
N_CHANNELS = 8
_OPERATIONAL_MASK = sum(1 << c for c in OPERATIONAL)
# eq. (16)'s (s1, 1, 1, 1, 1, 1, 1, s2) for (s1, s2) = index bits 0 and 1
_CHANNEL_ROWS = [np.array([float(i & 1), 1, 1, 1, 1, 1, 1, float(i >> 1)]) for i in range(4)]


class Reallocation:
    """Eq. (16) backup switching with latched states."""

    def __init__(self, thresholds=(R1, R2)):
        if not thresholds[0] > thresholds[1] >= -1.0:
            raise ValueError(f"thresholds: expected r1 > r2 >= -1 (Sec. V), got {thresholds}")
        self.thresholds = tuple(thresholds)
        self.integrals = [0.0, 0.0]
        self.states = [False, False]
        self._mask = _OPERATIONAL_MASK
        self._row = _CHANNEL_ROWS[0]

    def update(self, f_hat_prev: float, ts: float) -> list[bool]:
        """Integrate with f_hat of the previous sample; returns (s1, s2)."""
        if f_hat_prev >= self.thresholds[0]:   # r1 > r2: both integrands are 0, nothing moves
            return self.states
        for i, r in enumerate(self.thresholds):
            self.integrals[i] += max(r - f_hat_prev, 0.0) * ts
            if self.integrals[i] > 0.0:
                self.states[i] = True
        s1, s2 = self.states
        self._mask = _OPERATIONAL_MASK | (1 << BACKUPS[0] if s1 else 0) | (1 << BACKUPS[1] if s2 else 0)
        self._row = _CHANNEL_ROWS[s1 + 2 * s2]
        return self.states

    @property
    def n_switched(self) -> int:
        return self.states[0] + self.states[1]

    def channels(self, u: float, out: np.ndarray) -> np.ndarray:
        """Eq. (16): u on the operational layers and on the backups switched on, else 0."""
        return np.multiply(self._row, u, out=out)

    @property
    def row(self) -> np.ndarray:
        """Eq. (16)'s (s1, 1, 1, 1, 1, 1, 1, s2) as floats: channels = row * u (shared; do
        not write to it)."""
        return self._row

    def enable_mask(self) -> int:
        return self._mask


@dataclass(slots=True)
class StepOut:
    """One period's result. The eight channel commands are ``row * u`` (eq. 16):
    ``channels`` computes them; the bench's compiled DAC conversion takes ``row`` and
    ``u`` directly."""
    u: float
    row: np.ndarray
    enable: int
    f_hat: float
    p_hat: float
    backups: tuple

    @property
    def channels(self) -> np.ndarray:
        return self.row * self.u


class FaultTolerantController:
    """Tracking controller + observer chain + reallocation, stepwise.

    ``observer=None`` runs the tracking controller alone on the six operational
    layers (no diagnosis, no backups); ``reallocate=False`` diagnoses without ever
    switching a backup (to watch an observer on its own).
    """

    def __init__(self, tracking, *, model: ModelDescription | None = None, ts: float, observer: str | None = "fdesmo",
                 thresholds=(R1, R2), p0: float | None = None, reallocate: bool = True, bumpless: bool = True):
        self.model = model or ModelDescription()
        self.tracking = tracking
        self._advance = getattr(tracking, "step_applied", None) or self._step_then_applied
        self.ts = ts
        kw = {} if p0 is None else {"p0": p0}
        self.observer = FaultObserver(self.model, ts=ts, kind=observer, **kw) if observer else None
        self.realloc = Reallocation(thresholds)
        self.reallocate = reallocate
        self.bumpless = bumpless
        self.pi = PIModel(self.model.pi_weights, self.model.pi_thresholds)
        self.u_prev = 0.0
        self.h_prev = 0.0
        self.n = self.model.n_nominal
        self.f_hat = 0.0
        self.psi_hat = 1.0     # the scheduled observer's temperature factor (set_temperature)
        self.temperature_c: float | None = None
        self._gap = 0        # consecutive steps without a measurement
        self._holdoff = 0    # steps left before backup switching may act again
        self._k = 0          # steps taken; the histories of f-hat and the integral (_hand_over)
        self._hist_f = np.zeros(HISTORY)
        self._hist_i = np.zeros(HISTORY)
        self.hand_overs: list = []   # (step, samples gone back) of each bumpless hand-over

    def _hand_over(self) -> None:
        """Bumpless hand-over (decision, issue 14). A backup switches on because a layer broke
        and the breakdown went unanswered for a while (the detection delay). Meanwhile the
        tracking controller's integral grew to make up for the missing layer; from this
        sample on the backup makes it up, so that growth would now push the output past the
        reference and be worked off only slowly (measured: 2.3 V of integral for the MPC at
        23 °C, a -0.06 µm tail for 20 ms). So the integral goes back to its value at the
        fault's onset: the last sample before the switch at which f-hat was still above
        ONSET_F (the breakdown shows in f-hat within a few samples, while the integral's
        growth follows it). A controller without an integral keeps its state."""
        hist_f, hist_i, k = self._hist_f, self._hist_i, self._k
        onset = None
        for back in range(1, min(k, HISTORY - 1) + 1):
            j = (k - back) % HISTORY
            if hist_f[j] >= ONSET_F:
                onset = j
                break
        if onset is not None and hasattr(self.tracking, "integral"):
            self.tracking.integral = float(hist_i[onset])
            self.hand_overs.append((k, (k - onset) % HISTORY))

    def stats(self) -> dict:
        """The tracking controller's own counts (MPC: its solver's; see each controller)."""
        return self.tracking.stats()

    def set_temperature(self, temp_c: float) -> None:
        """The measured (internal thermocouple) temperature: the scheduled observer takes
        psi-hat from the model's identified table there; the others ignore it."""
        self.temperature_c = float(temp_c)
        if self.observer is not None and self.observer.kind == "scheduled":
            self.psi_hat = self.model.psi_at(temp_c)

    def _step_then_applied(self, y: float, ref) -> float:
        """For a tracking controller without ``step_applied``."""
        u = self.tracking.step(y, ref)
        self.tracking.applied(u)
        return u

    @property
    def f_ar(self) -> int:
        return -self.realloc.n_switched

    @property
    def n_on(self) -> int:
        return len(OPERATIONAL) + self.realloc.n_switched

    def step(self, y: float, ref) -> StepOut:
        """One period: observers on (y, last command), reallocation, tracking command."""
        return StepOut(*self.step_values(y, ref))

    def step_values(self, y: float, ref, applied: float | None = None, measured: bool = True) -> tuple:
        """``step`` as a plain tuple in StepOut's field order (u, row, enable, f_hat, p_hat,
        backups): what the bench's loop unpacks every period.

        ``applied``: the per-layer command the actuator really held over the period that
        ended at this measurement, when it differs from the last one this controller
        returned (a late or lost command: the node held the previous one). Decision: the
        observers and the tracking controller's internal model always advance with what
        was applied, never with what was asked for; the tracking controller corrects its
        model for the difference (``correct_applied``). So a controller stepped for a
        sample whose command never went out (the bench skipped it) stays consistent: the
        next step's ``applied`` tells it what the node held instead. The hysteresis model
        of the observers is committed with the applied command at the next step (not when
        the command is computed), which gives the same sequence as before when every
        command is applied.

        ``measured=False``: ``y`` is not a measurement but a stand-in for a lost one (the
        bench bridges lost readings). Decision: the observers advance with it, so their
        time base stays right; the tracking controller only advances its model with the
        command the node held (``hold``), and no integral acts on the stand-in; no backup
        is switched on it. The command returned is the held one. After a gap of more than
        GAP_RESTART samples the observers restart from the next measurement and backup
        switching waits HOLDOFF samples: an observer run blind for that long is no basis
        for a diagnosis (tests/test_reliability.py)."""
        if not y - y == 0.0:    # NaN or inf (cheaper than math.isfinite in the hot path)
            raise ValueError(f"y: expected a finite measurement (µm), got {y!r}")
        if applied is not None and applied != self.u_prev:
            fix = getattr(self.tracking, "correct_applied", None)
            if fix is not None:
                fix(self.u_prev, applied)
            self.u_prev = applied
        self.h_prev = self.pi.step(self.u_prev)   # eq. (2)-(4) on the command of the last period
        p_hat = 0.0
        realloc = self.realloc
        observer = self.observer
        if not measured:
            self._gap += 1
        elif self._gap:
            if self._gap > GAP_RESTART and observer is not None:
                observer.restart(y)
                self._holdoff = HOLDOFF
            self._gap = 0
        if observer is not None:
            factor = (self.n_on + self.f_ar) / self.n   # trap 4
            f_prev = self.f_hat
            self.f_hat, p_hat = observer.step2(y, self.u_prev, factor, self.h_prev, self.psi_hat)
            if self._holdoff:
                self._holdoff -= 1
            elif self.reallocate and measured:
                before = realloc.n_switched
                realloc.update(f_prev, self.ts)
                if realloc.n_switched > before and self.bumpless:
                    self._hand_over()
        j = self._k % HISTORY
        self._hist_f[j] = self.f_hat
        self._hist_i[j] = getattr(self.tracking, "integral", 0.0)   # before this step's integration
        self._k += 1
        if measured:
            u = self._advance(y, ref)   # tracking.step, then tracking.applied with that command
        else:
            u = self.u_prev
            hold = getattr(self.tracking, "hold", None)
            if hold is not None:
                hold(u, ref)
        self.u_prev = u
        states = realloc.states
        return u, realloc.row, realloc.enable_mask(), self.f_hat, p_hat, (states[0], states[1])
