"""Bus-fault injection: a python-can bus that wraps any other and breaks its traffic on
purpose (``hil run --bus-fault SPEC``, repeatable; campaign key ``bus_faults``).

SPEC is ``KIND:DIRECTION[:PARAM][@START[-END]|:RATE%]``:

* DIRECTION ``cmd``: what the bench sends (bench -> node); ``sensor``: what the bench
  receives (node -> bench). The wrapper sits on the bench's bus, so it works on any
  interface, including a real adapter to a real board.
* Timing: ``@T`` one frame, the first at or after T s (for ``silent`` and ``babble``: from
  T to the end; for ``bus-off``: at T for PARAM); ``@T0-T1`` every frame in [T0, T1);
  ``:R%`` each frame with probability R % (babble and error-frame: each period). Times are
  the run's: sample time on the lock-step clock (one period per command the bench sends),
  seconds since the start on the real-time clock. Random draws are seeded, so a run is
  reproducible.
* KIND, and what it acts on:

  ============ ============================================================ ==========
  kind         effect                                                       PARAM
  ============ ============================================================ ==========
  drop         the periodic frame (BENCH_CMD / NODE_SENSOR) is lost         -
  dup          it arrives twice                                             -
  delay        it arrives PARAM later (``5ms``, ``0.005``)                  time
  reorder      it arrives after the next one                                -
  corrupt      PARAM bits of its payload flip (default 1)                   bits
  error-frame  an error frame is put on the bus                             -
  silent       nothing of that direction gets through (every frame)         -
  babble       PARAM junk frames a period (random id and payload, default 8) frames
  bus-off      the sender is bus-off for PARAM (default 50ms): sends fail   time
               with CanOperationError (cmd), nothing arrives (sensor)
  ============ ============================================================ ==========

Every injected fault is counted per spec (``counts``) and reported through ``on_event``
(time, spec, what happened), which the bench puts in the recording and metrics.json.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import can
import numpy as np
from can import BusABC, CanOperationError

from firmware_model.protocol import ID_CMD, ID_SENSOR, Frame

from hil.errors import ConfigError
from hil.interfaces.local import copy_frame

KINDS = ("drop", "dup", "delay", "reorder", "corrupt", "error-frame", "silent", "babble", "bus-off")
DIRECTIONS = ("cmd", "sensor")
_EVENT_KINDS = ("drop", "dup", "delay", "reorder", "corrupt", "error-frame")   # @T: one frame
_PERIODIC_ONLY = ("drop", "dup", "delay", "reorder", "corrupt")
MAX_RATE_PCT = 100.0
EVENTS_PER_SPEC = 20


class BusFaultSpecError(ConfigError):
    """A --bus-fault spec that does not parse (names the spec and what was expected)."""

    def __init__(self, message: str):
        super().__init__(message, field="bus_faults")


def _time(text: str, spec: str, what: str) -> float:
    m = re.fullmatch(r"([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)(ms|us|s)?", text.strip())
    if not m:
        raise BusFaultSpecError(f"--bus-fault {spec!r}: {what}: expected a time like 5ms, 0.005 or 2s, got {text!r}")
    v = float(m.group(1)) * {"ms": 1e-3, "us": 1e-6, "s": 1.0, None: 1.0}[m.group(2)]
    if not np.isfinite(v):
        raise BusFaultSpecError(f"--bus-fault {spec!r}: {what}: expected a finite time, got {text!r}")
    return v


@dataclass(frozen=True)
class BusFault:
    kind: str
    direction: str
    param: float | None
    start: float | None
    end: float | None
    rate: float | None     # probability per frame (0..1)
    spec: str

    @classmethod
    def parse(cls, spec: str) -> "BusFault":
        usage = ("expected KIND:DIRECTION[:PARAM][@START[-END]|:RATE%], e.g. dup:cmd@1.0, drop:sensor:1%, "
                 "delay:cmd:5ms:2%, silent:sensor@1.0-1.2, bus-off:cmd@2.0")
        if not isinstance(spec, str) or not spec:
            raise BusFaultSpecError(f"--bus-fault {spec!r}: {usage}")
        body, at, window = spec.partition("@")
        parts = body.split(":")
        if len(parts) < 2:
            raise BusFaultSpecError(f"--bus-fault {spec!r}: {usage}")
        kind, direction, rest = parts[0], parts[1], parts[2:]
        if kind not in KINDS:
            raise BusFaultSpecError(f"--bus-fault {spec!r}: kind: expected one of {', '.join(KINDS)}, got {kind!r}")
        if direction not in DIRECTIONS:
            raise BusFaultSpecError(f"--bus-fault {spec!r}: direction: expected cmd (bench -> node) or sensor "
                                    f"(node -> bench), got {direction!r}")
        rate = None
        if rest and rest[-1].endswith("%"):
            try:
                pct = float(rest[-1][:-1])
            except ValueError:
                raise BusFaultSpecError(f"--bus-fault {spec!r}: rate: expected a percentage like 1%, "
                                        f"got {rest[-1]!r}") from None
            if not 0 < pct <= MAX_RATE_PCT:
                raise BusFaultSpecError(f"--bus-fault {spec!r}: rate: expected 0 < R <= 100 %, got {rest[-1]}")
            rate = pct / 100.0
            rest = rest[:-1]
        if len(rest) > 1:
            raise BusFaultSpecError(f"--bus-fault {spec!r}: {usage}")
        param = None
        if rest:
            if kind in ("delay", "bus-off"):
                param = _time(rest[0], spec, "PARAM")
            elif kind in ("corrupt", "babble"):
                if not rest[0].isdigit() or not 1 <= int(rest[0]) <= (64 if kind == "corrupt" else 100):
                    raise BusFaultSpecError(f"--bus-fault {spec!r}: PARAM: expected a whole number of "
                                            f"{'bits (1-64)' if kind == 'corrupt' else 'frames a period (1-100)'}, "
                                            f"got {rest[0]!r}")
                param = float(rest[0])
            else:
                raise BusFaultSpecError(f"--bus-fault {spec!r}: {kind} takes no PARAM, got {rest[0]!r}")
        elif kind == "delay":
            raise BusFaultSpecError(f"--bus-fault {spec!r}: delay needs its PARAM, e.g. delay:cmd:5ms:2%")
        if param is None:
            param = {"corrupt": 1.0, "babble": 8.0, "bus-off": 0.05}.get(kind)
        start = end = None
        if at:
            if rate is not None:
                raise BusFaultSpecError(f"--bus-fault {spec!r}: give a time (@T) or a rate (:R%), not both")
            a, dash, b = window.partition("-")
            start = _time(a, spec, "START")
            if dash:
                end = _time(b, spec, "END")
                if not end > start:
                    raise BusFaultSpecError(f"--bus-fault {spec!r}: expected END > START, got {window}")
        elif rate is None and kind in _EVENT_KINDS:
            raise BusFaultSpecError(f"--bus-fault {spec!r}: {kind} needs a time (@T, @T0-T1) or a rate (:R%)")
        if kind == "bus-off" and rate is not None:
            raise BusFaultSpecError(f"--bus-fault {spec!r}: bus-off takes a time (@T), not a rate")
        return cls(kind, direction, param, start, end, rate, spec)

    @property
    def one_shot(self) -> bool:
        return self.start is not None and self.end is None and self.kind in _EVENT_KINDS

    def window(self, t: float) -> bool:
        """Whether the fault's time window (not its rate) covers time ``t``."""
        if self.start is None:
            return True
        if self.kind == "bus-off":
            return self.start <= t < self.start + self.param
        if self.end is None:
            return t >= self.start
        return self.start <= t < self.end


class FaultyBus(BusABC):
    """``inner`` with ``faults`` injected (see the module doc). ``clock()`` returns the
    run's time; ``on_event(t, spec, text)`` hears every injected fault."""

    def __init__(self, inner: BusABC, faults: list[BusFault], *, seed: int = 0, clock=None, on_event=None,
                 cmd_id: int = ID_CMD, sensor_id: int = ID_SENSOR, **kwargs):
        self.inner = inner
        self.faults = list(faults)
        self.rng = np.random.default_rng([seed, 0xB05])
        self.clock = clock or (lambda: 0.0)
        self.on_event = on_event
        self.cmd_id, self.sensor_id = cmd_id, sensor_id
        self.counts = {f.spec: 0 for f in self.faults}      # frames dropped, added, changed or refused
        self.periods = {f.spec: 0 for f in self.faults}     # the periods (occasions) it acted in
        self._fired: set[str] = set()
        self._held_rx: list = []          # (release time, frame): delayed received frames
        self._held_tx: list = []          # (release time, frame): delayed sent frames
        self._reorder = {"cmd": None, "sensor": None}   # a frame waiting for the next one
        self._inject: list = []            # frames to return from recv before the inner bus's
        self._by_dir = {d: [f for f in self.faults if f.direction == d] for d in DIRECTIONS}
        self.channel_info = f"{getattr(inner, 'channel_info', inner)} with bus faults"
        super().__init__(channel=getattr(inner, "channel", None), **kwargs)

    def fileno(self) -> int:
        return self.inner.fileno()

    # -- decisions --------------------------------------------------------------------
    def _hits(self, f: BusFault, t: float) -> bool:
        if not f.window(t):
            return False
        if f.one_shot:
            if f.spec in self._fired:
                return False
            self._fired.add(f.spec)
            return True
        if f.rate is not None:
            return bool(self.rng.random() < f.rate)
        return True

    def _event(self, f: BusFault, t: float, text: str, frames: int = 1) -> None:
        """Count it (the frames it acted on, and the periods it acted in); report the first
        EVENTS_PER_SPEC of each spec (a window kind only its first frame), so a long
        silence or a high rate cannot flood the event log: the counts in ``summary()`` are
        exact."""
        self.counts[f.spec] += frames
        n = self.periods[f.spec] = self.periods[f.spec] + 1
        if self.on_event is None:
            return
        window_kind = f.kind in ("silent", "bus-off", "babble") and f.rate is None
        if n == 1 or (not window_kind and n <= EVENTS_PER_SPEC):
            self.on_event(t, f.spec, text if not window_kind else f"{text}; from here on (counted, not logged)")
        elif n == EVENTS_PER_SPEC + 1 and not window_kind:
            self.on_event(t, f.spec, "further occurrences are counted, not logged")

    def _junk(self, n: int) -> list:
        out = []
        for _ in range(n):
            size = int(self.rng.choice([0, 1, 8, 12, 20, 64]))
            out.append(can.Message(arbitration_id=int(self.rng.integers(0, 0x800)), is_fd=True,
                                   data=self.rng.integers(0, 256, size).astype(np.uint8).tobytes(),
                                   is_extended_id=False))
        return out

    def _corrupt(self, msg, bits: int):
        new = copy_frame(msg, msg.timestamp, msg.channel, msg.is_rx)
        n = len(new.data)
        if n:
            for b in self.rng.choice(8 * n, size=min(bits, 8 * n), replace=False):
                new.data[int(b) // 8] ^= 1 << (int(b) % 8)
        return new

    def _apply(self, direction: str, msg, t: float) -> list:
        """The frames that ``msg`` becomes in ``direction`` at time ``t`` (possibly none);
        frames delayed or held for a reorder come back later."""
        out = [msg]
        periodic = msg.arbitration_id == (self.cmd_id if direction == "cmd" else self.sensor_id) \
            and not msg.is_error_frame
        for f in self._by_dir[direction]:
            if f.kind in ("error-frame", "babble"):
                continue      # these add frames once a period (``_extra``), whatever the traffic
            if f.kind in ("silent", "bus-off"):
                if f.window(t) and out:
                    self._event(f, t, f"{len(out)} frame(s) lost ({f.kind})", frames=len(out))
                    out = []
                continue
            if not periodic or not out or not self._hits(f, t):
                continue
            if f.kind == "drop":
                out = []
                self._event(f, t, f"frame 0x{msg.arbitration_id:03x} dropped")
            elif f.kind == "dup":
                out = out + [copy_frame(out[-1], out[-1].timestamp, out[-1].channel, out[-1].is_rx)]
                self._event(f, t, f"frame 0x{msg.arbitration_id:03x} duplicated")
            elif f.kind == "corrupt":
                out = [self._corrupt(m, int(f.param)) for m in out]
                self._event(f, t, f"{int(f.param)} bit(s) of frame 0x{msg.arbitration_id:03x} flipped")
            elif f.kind == "delay":
                held = self._held_tx if direction == "cmd" else self._held_rx
                held.extend((t + f.param, m) for m in out)
                out = []
                self._event(f, t, f"frame 0x{msg.arbitration_id:03x} delayed {1e3 * f.param:g} ms")
            elif f.kind == "reorder":
                if self._reorder[direction] is None:
                    self._reorder[direction] = out[-1]
                    out = out[:-1]
                    self._event(f, t, f"frame 0x{msg.arbitration_id:03x} held back behind the next one")
        if periodic and out and self._reorder[direction] is not None and out[0] is not self._reorder[direction]:
            held, self._reorder[direction] = self._reorder[direction], None
            out = out + [held]
        return out

    def _extra(self, direction: str, t: float) -> list:
        """Error frames and babble of ``direction``, once per call (once a period)."""
        extra = []
        for f in self._by_dir[direction]:
            if f.kind == "error-frame" and self._hits(f, t):
                extra.append(can.Message(is_error_frame=True, arbitration_id=0, data=b"", is_extended_id=False))
                self._event(f, t, "error frame")
            elif f.kind == "babble" and f.window(t) and (f.rate is None or self.rng.random() < f.rate):
                extra += self._junk(int(f.param))
                self._event(f, t, f"{int(f.param)} junk frame(s)", frames=int(f.param))
        return extra

    def _due(self, held: list, t: float) -> list:
        due = [m for r, m in held if r <= t]
        if due:
            held[:] = [(r, m) for r, m in held if r > t]
        return due

    # -- the bus ------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        t = self.clock()
        for f in self._by_dir["cmd"]:
            if f.kind == "bus-off" and f.window(t):
                self._event(f, t, "send refused: bus-off")
                raise CanOperationError(f"bus-off (injected by --bus-fault {f.spec})")
        frames = self._due(self._held_tx, t) + self._apply("cmd", msg, t)
        if msg.arbitration_id == self.cmd_id:
            frames = self._extra("cmd", t) + frames
        for m in frames:
            self.inner.send(m, timeout)

    def _recv_internal(self, timeout: float | None):
        t = self.clock()
        if self._inject:
            return self._inject.pop(0), False
        due = self._due(self._held_rx, t)
        if due:
            self._inject.extend(due[1:])
            return due[0], False
        msg = self.inner.recv(timeout)
        if msg is None:
            return None, False
        frames = self._apply("sensor", msg, self.clock())
        if msg.arbitration_id == self.sensor_id:
            frames = self._extra("sensor", t) + frames
        if not frames:
            return None, False       # recv() goes on waiting for the rest of its timeout
        self._inject.extend(frames[1:])
        return frames[0], False

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()

    def summary(self) -> list[dict]:
        """Per spec: the spec, its kind and direction, the frames it acted on (``count``:
        dropped, added, changed or refused) and the periods it acted in (``periods``)."""
        return [{"spec": f.spec, "kind": f.kind, "direction": f.direction, "count": self.counts[f.spec],
                 "periods": self.periods[f.spec]} for f in self.faults]


def parse_bus_faults(specs) -> list[BusFault]:
    return [BusFault.parse(s) for s in specs or []]


__all__ = ["BusFault", "BusFaultSpecError", "FaultyBus", "KINDS", "parse_bus_faults", "Frame"]
