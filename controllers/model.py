"""The model every controller and observer is built from.

Defaults are the paper's: Table I (22 °C, no breakdown), the Prandtl-Ishlinskii
weights and thresholds, and the nominal transfer function G(s) of eq. (20). A model
file (TOML, written by ``hil identify``) replaces any of them.

Units: k_m [1/s^2], b_m [1/s], kd33_m [m/(s^2 V)] as in Table I; the controllers
work on displacement in µm and per-layer voltage in V, so the static gain is
d33 = kd33_m / k_m * 1e6 µm/V. G(s) maps per-layer volts (all operational layers at
the same voltage) to µm.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

G_NUM = (1.441e-3, 259.5, -4.365e6, 5.795e10)
G_DEN = (1.0, 1.851e4, 1.405e8, 7.922e11)
PI_WEIGHTS = (0.039, -0.055, -0.025, -0.021, -0.020, 0.294, -0.264, -0.008, 0.009)
PI_THRESHOLDS = (1.4e-4, 6.699, 20.477, 34.741, 45.494, 49.584, 51.794, 74.585, 78.652)


class ModelFileError(ValueError):
    """A model file is unreadable or has a wrong key/value (names the file and key)."""


def read_toml(path: Path, what: str, error: type[Exception]) -> dict:
    """A TOML file's content, or ``error`` with one line saying what is wrong with the file
    (missing, a folder, not text, unreadable, not TOML); ``what`` names the kind of file.
    Model and campaign files are read by it."""
    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise error(f"{path}: is a folder; expected a {what} (TOML)") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file; expected a {what} (TOML)") from None
    except OSError as e:
        raise error(f"{path}: cannot read it: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: not valid TOML: {e}") from None


PSI_MARGIN_C = 2.0   # psi is trusted this far outside the identified temperatures (°C)


@dataclass(frozen=True, kw_only=True)
class ModelDescription:
    k_m: float = 1.63e7
    b_m: float = 6.07e3
    kd33_m: float = 1.1
    n_nominal: int = 6
    pi_weights: tuple[float, ...] = PI_WEIGHTS
    pi_thresholds: tuple[float, ...] = PI_THRESHOLDS
    g_num: tuple[float, ...] = G_NUM
    g_den: tuple[float, ...] = G_DEN
    u_max: float = 100.0
    #: psi at temperatures where it was identified (°C -> -); empty for the paper's model.
    psi: dict = field(default_factory=dict)
    source: str = "paper Table I and eq. (20)"

    @property
    def d33_um_per_v(self) -> float:
        return self.kd33_m / self.k_m * 1e6

    @property
    def g_dc_gain(self) -> float:
        return self.g_num[-1] / self.g_den[-1]

    def validate(self, where: str = "model") -> None:
        """Every value finite and in a range a DPSA can have (one line naming the key): a
        model that validates can build every controller and observer without overflow."""
        def bad(key, want, got):
            raise ModelFileError(f"{where}: {key}: expected {want}, got {got!r}")

        def finite(x):
            return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

        for name, hi in (("k_m", 1e12), ("b_m", 1e8), ("kd33_m", 1e6), ("u_max", 1000.0)):
            v = getattr(self, name)
            if not (finite(v) and 0 < v <= hi):
                bad(name, f"a finite number > 0 and <= {hi:g}", v)
        if isinstance(self.n_nominal, bool) or not isinstance(self.n_nominal, int) or not 1 <= self.n_nominal <= 8:
            bad("n_nominal", "an integer 1-8 (operational layers)", self.n_nominal)
        if len(self.pi_weights) != len(self.pi_thresholds):
            raise ModelFileError(f"{where}: pi_weights and pi_thresholds: expected equal lengths, got "
                                 f"{len(self.pi_weights)} and {len(self.pi_thresholds)}")
        for key, vals, lo, hi in (("pi_weights", self.pi_weights, -10.0, 10.0),
                                  ("pi_thresholds", self.pi_thresholds, 0.0, self.u_max)):
            for i, x in enumerate(vals):
                if not (finite(x) and lo <= x <= hi):
                    bad(f"{key}[{i}]", f"a finite number {lo:g}..{hi:g}" + (" (eq. 4: >= 0)" if lo == 0 else ""), x)
        for key, vals in (("g_num", self.g_num), ("g_den", self.g_den)):
            if not vals or not all(finite(x) for x in vals):
                bad(key, "a list of finite numbers", list(vals))
        if not any(x != 0 for x in self.g_num):
            bad("g_num", "a non-zero numerator (G(s) = 0 cannot be controlled or inverted)", list(self.g_num))
        if len(self.g_den) < 2 or self.g_den[0] == 0:
            raise ModelFileError(f"{where}: g_den: expected a polynomial with a non-zero leading coefficient")
        if len(self.g_num) > len(self.g_den):
            raise ModelFileError(f"{where}: g_num: expected a proper transfer function (degree <= g_den)")
        if not np.all(np.real(np.roots(self.g_den)) < 0):
            raise ModelFileError(f"{where}: g_den: expected a stable denominator")
        for t, v in self.psi.items():
            if not (finite(t) and -100 <= t <= 300):
                bad("psi", "temperatures as finite numbers -100..300 °C", t)
            if not (finite(v) and 0.1 <= v <= 10):
                bad(f"psi.{t:g}", "a finite factor 0.1..10", v)

    def to_toml(self) -> str:
        d = asdict(self)
        lines = ["# piezo-hil model description (controllers.model.ModelDescription)",
                 f"source = {_toml(d.pop('source'))}"]
        psi = d.pop("psi")
        for k, v in d.items():
            lines.append(f"{k} = {_toml(v)}")
        if psi:
            ts = sorted(float(t) for t in psi)
            lines.append("")
            lines.append(f"# psi identified at {', '.join(f'{t:g}' for t in ts)} °C: between them interpolated, "
                         f"outside {ts[0] - PSI_MARGIN_C:g}..{ts[-1] + PSI_MARGIN_C:g} °C")
            lines.append("# held at the nearest end and flagged (a run there warns: metrics.json 'warnings')")
            lines.append("[psi]")
            for t, v in sorted(psi.items(), key=lambda kv: float(kv[0])):
                lines.append(f'"{float(t):g}" = {float(v)!r}')
        return "\n".join(lines) + "\n"

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_toml())

    @classmethod
    def load(cls, path: str | Path) -> "ModelDescription":
        path = Path(path)
        return cls.from_dict(read_toml(path, "model file", ModelFileError), where=str(path))

    @classmethod
    def from_dict(cls, data: dict, where: str = "model") -> "ModelDescription":
        known = {f.name: f for f in fields(cls)}
        kw = {}
        for k, v in data.items():
            if k not in known:
                raise ModelFileError(f"{where}: unknown key '{k}'; expected one of {sorted(known)}")
            if k in ("pi_weights", "pi_thresholds", "g_num", "g_den"):
                if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                      for x in v):
                    raise ModelFileError(f"{where}: {k}: expected a list of numbers, got {v!r}")
                v = tuple(float(x) for x in v)
            elif k == "psi":
                if not isinstance(v, dict):
                    raise ModelFileError(f"{where}: psi: expected a table of temperature = psi")
                try:
                    v = {float(t): float(p) for t, p in v.items()}
                except ValueError:
                    raise ModelFileError(f"{where}: psi: expected numeric temperatures and values") from None
            elif k == "source":
                v = str(v)
            elif k == "n_nominal":
                if isinstance(v, bool) or not isinstance(v, int):
                    raise ModelFileError(f"{where}: n_nominal: expected an integer 1-8, got {v!r}")
            elif isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ModelFileError(f"{where}: {k}: expected a number, got {v!r}")
            kw[k] = v
        m = cls(**kw)
        m.validate(where)
        return m

    def psi_range(self) -> tuple[float, float] | None:
        """The temperatures psi was identified at, lowest and highest (None: no schedule)."""
        if not self.psi:
            return None
        ts = [float(t) for t in self.psi]
        return min(ts), max(ts)

    def psi_extrapolated(self, temp_c: float) -> bool:
        """True where psi_at(temp_c) is not backed by identification: more than
        PSI_MARGIN_C outside the identified temperatures (a model without a schedule
        claims none, so nothing is flagged)."""
        r = self.psi_range()
        return r is not None and not r[0] - PSI_MARGIN_C <= temp_c <= r[1] + PSI_MARGIN_C

    def psi_at(self, temp_c: float) -> float:
        """psi from the identified schedule (linear in between, 1.0 if none).

        Decision: outside the identified temperatures psi is held at the nearest end (no
        extrapolation: psi(T) is not known to be linear beyond the data); psi_extrapolated
        says when a temperature is that far out, and the bench warns then."""
        if not self.psi:
            return 1.0
        t = np.array(sorted(self.psi))
        v = np.array([self.psi[k] for k in t])
        return float(np.interp(temp_c, t, v))


def _toml(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    return repr(float(v))
