"""The breakdown schedule of a run: fault specs as ``--fault`` takes them."""
from __future__ import annotations

from dataclasses import dataclass

from hil.errors import ConfigError

PAPER_FAULTS = ("3@max>1.4", "5@min>3.1")


@dataclass
class FaultSpec:
    layer: int
    when: str          # now | time | max | min
    at_s: float = 0.0

    @classmethod
    def parse(cls, text: str) -> "FaultSpec":
        """``L@T`` (layer L at T s), ``L@max>T`` / ``L@min>T`` (next max/min after T)."""
        if not isinstance(text, str):
            raise ConfigError(f"--fault {text!r}: expected a fault spec string such as '3@max>1.4' (quoted: the "
                              "shell reads > as a redirection)")
        layer_s, sep, rest = text.partition("@")
        err = ConfigError(f"--fault {text!r}: expected LAYER@TIME, LAYER@max>TIME or LAYER@min>TIME "
                          "(layer 1-8, time in s), e.g. --fault '3@max>1.4' (quoted: the shell reads > as a "
                          "redirection)")
        if not sep or not layer_s.isdigit():
            raise err
        layer = int(layer_s)
        if not 1 <= layer <= 8:
            raise ConfigError(f"--fault {text!r}: layer: expected 1-8, got {layer}")
        try:
            when, t = (rest[:3], float(rest[4:])) if rest.startswith(("max>", "min>")) else ("time", float(rest))
        except ValueError:
            raise err from None
        if not (t >= 0 and t < 1e6):   # NaN, inf and negative times never happen
            raise ConfigError(f"--fault {text!r}: time: expected a finite number of seconds >= 0, got {t}")
        return cls(layer, when, t)


def parse_faults(items) -> list[FaultSpec]:
    out = []
    for it in items or []:
        if it == "paper":
            out += [FaultSpec.parse(s) for s in PAPER_FAULTS]
        elif it == "none":
            continue
        else:
            out.append(FaultSpec.parse(it))
    return out
