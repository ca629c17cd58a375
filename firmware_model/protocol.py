"""The CAN FD protocol between bench and node: one DBC file is the contract.

``load_database()`` returns the cantools database of ``dbc/piezo_hil.dbc``.
``FastCodec`` is compiled *from that database* for the per-period hot path: for
little-endian integer signals it packs and unpacks with integer shifts instead of
cantools' general machinery (about 10x faster); the test suite checks it bit for
bit against cantools on random values, so the DBC stays the single source of truth.

``frame_bits`` / ``bus_load`` compute the bus load of frames actually sent, CAN FD
with bit-rate switch, stuff bits counted worst case (see ``frame_bits``).
"""
from __future__ import annotations

import math
import os
from binascii import crc_hqx
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass

from functools import lru_cache
from importlib import resources

import can
import cantools

try:
    if os.environ.get("PIEZO_HIL_PURE_PYTHON"):
        raise ImportError("PIEZO_HIL_PURE_PYTHON is set")
    from firmware_model import _pzcodec
except ImportError:
    _pzcodec = None

DBC_NAME = "piezo_hil.dbc"

# frame ids, from the DBC (checked in tests)
ID_CONTROL = 0x010
ID_CMD = 0x100
ID_SENSOR = 0x101
ID_STATUS = 0x180
ID_TEMPS = 0x181

STATE_BOOT, STATE_READY, STATE_RUNNING, STATE_SAFE = 0, 1, 2, 3
STATE_NAMES = {0: "boot", 1: "ready", 2: "running", 3: "safe"}
REQ_NONE, REQ_START, REQ_STOP, REQ_RESET = 0, 1, 2, 3
SAFE_NONE, SAFE_WATCHDOG, SAFE_REQUEST, SAFE_FAULT = 0, 1, 2, 3
SAFE_REASONS = {0: "none", 1: "watchdog", 2: "request", 3: "fault"}

CAN_FD_DLCS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


class Frame(can.Message):
    """A ``can.Message`` whose deep copy is a plain slot copy.

    python-can's virtual bus deep-copies every frame for every receiver. The stock
    ``Message.__deepcopy__`` goes through ``copy.deepcopy`` of the data and the full
    constructor (about 5 µs here, a tenth of a lock-step period's budget); this copy
    gives an equal, independent message (its own ``bytearray``) in about 1 µs.
    Everything else is ``can.Message``: any python-can bus, reader or writer takes it.
    """

    __slots__ = ()

    def __deepcopy__(self, memo) -> "Frame":
        # channel is a str, an int or None: immutable, shared
        return _frame(self.timestamp, self.arbitration_id, self.is_extended_id, self.is_remote_frame,
                      self.is_error_frame, self.channel, self.dlc, bytearray(self.data), self.is_fd, self.is_rx,
                      self.bitrate_switch, self.error_state_indicator)


def _frame(timestamp, arbitration_id, is_extended_id, is_remote_frame, is_error_frame, channel, dlc, data,
           is_fd, is_rx, bitrate_switch, error_state_indicator) -> Frame:
    """Every slot of a Frame set directly, without the keyword constructor's work."""
    new = object.__new__(Frame)
    new.timestamp = timestamp
    new.arbitration_id = arbitration_id
    new.is_extended_id = is_extended_id
    new.is_remote_frame = is_remote_frame
    new.is_error_frame = is_error_frame
    new.channel = channel
    new.dlc = dlc
    new.data = data
    new.is_fd = is_fd
    new.is_rx = is_rx
    new.bitrate_switch = bitrate_switch
    new.error_state_indicator = error_state_indicator
    return new


def fd_frame(frame_id: int, data: bytes) -> Frame:
    """A CAN FD frame with bit-rate switch and an 11-bit id, as every frame of the DBC.

    Equal to ``Frame(arbitration_id=frame_id, is_extended_id=False, is_fd=True,
    bitrate_switch=True, data=data)`` (tested), built without the keyword constructor
    (0.6 µs against 1.3 µs; two frames go each way every period)."""
    data = bytearray(data)
    return _frame(0.0, frame_id, False, False, False, None, len(data), data, True, True, True, False)


class ProtocolError(ValueError):
    """A frame does not match the DBC (names the frame and what was expected)."""


def dbc_path() -> str:
    return str(resources.files("firmware_model") / "dbc" / DBC_NAME)


@lru_cache(maxsize=1)
def load_database() -> cantools.database.can.Database:
    return cantools.database.load_file(dbc_path())


@dataclass(frozen=True)
class _Sig:
    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    is_int: bool


CRC_SIGNAL = "Crc"
CRC_INIT = 0xFFFF


def crc16(data) -> int:
    """CRC-16/CCITT-FALSE (polynomial 0x1021, initial value 0xFFFF, no reflection, no
    final XOR): ``binascii.crc_hqx`` with 0xFFFF, in C (0.17 µs for 18 bytes here).
    Check value: crc16(b"123456789") == 0x29B1 (tested)."""
    return crc_hqx(data, CRC_INIT)


class FastCodec:
    """Encode/decode one DBC message with integer bit operations, compiled from the DBC.

    Only little-endian (Intel) integer signals are supported; the constructor refuses
    anything else with the message and signal named, so a DBC change cannot silently
    break the fast path. Physical values are rounded to the raw integer like cantools
    does, and raw values outside the signal's bit width raise ``ProtocolError``.

    End-to-end protection (DBC version 2): a message with a 16-bit, byte-aligned signal
    ``Crc`` carries a CRC-16/CCITT-FALSE over its payload without the two Crc bytes,
    followed by the frame id as two little-endian bytes (the data ID, as AUTOSAR E2E
    profiles do, so a frame of one id cannot pass for another). ``encode`` and ``pack``
    compute it, ``unpack`` checks it (None on a mismatch), ``decode`` returns it as it is
    and ``crc_ok`` checks it.

    ``pack(*fields)`` / ``unpack(data)`` work on tuples of raw integers, the cheapest form
    for the per-period frames. A field is a signal, or a group ``"Prefix*"`` of the
    one-bit signals Prefix1..PrefixN on consecutive bits, taken as one bit mask (the
    eight channel enables of BENCH_CMD travel as one integer on the hot path, although
    the DBC names each bit). The Crc is not a field: pack computes it. Both functions
    are generated from the DBC's signal plan when the codec is built (straight-line
    shifts and masks over <= 64-bit struct words, range checks included), so no
    per-signal loop runs per frame.
    """

    def __init__(self, message, fields: tuple[str, ...] | None = None):
        self.name = message.name
        self.frame_id = message.frame_id
        self.length = message.length
        self.is_fd = message.is_fd
        sigs = []
        for s in message.signals:
            if s.byte_order != "little_endian" or s.is_float or s.is_multiplexer or s.multiplexer_ids:
                raise ProtocolError(f"{message.name}.{s.name}: FastCodec expects plain little-endian integer signals")
            is_int = float(s.scale).is_integer() and float(s.offset).is_integer()
            sigs.append(_Sig(s.name, s.start, s.length, s.is_signed, float(s.scale), float(s.offset), is_int))
        self.signals = tuple(sigs)
        self.names = tuple(s.name for s in sigs)
        by_name = {s.name: s for s in sigs}
        crc = by_name.get(CRC_SIGNAL)
        if crc is not None and (crc.length != 16 or crc.start % 8 or crc.signed or crc.scale != 1 or crc.offset):
            raise ProtocolError(f"{message.name}.{CRC_SIGNAL}: expected an unsigned 16-bit, byte-aligned CRC signal")
        self.crc_offset = None if crc is None else crc.start // 8
        self._data_id = self.frame_id.to_bytes(2, "little")
        # (name, start, mask, signed bit or 0, lo, hi, scale, offset, plain) per signal
        self._plan = tuple(
            (s.name, s.start, (1 << s.length) - 1, (1 << (s.length - 1)) if s.signed else 0,
             -(1 << (s.length - 1)) if s.signed else 0,
             (1 << (s.length - 1)) - 1 if s.signed else (1 << s.length) - 1,
             s.scale, s.offset, s.scale == 1 and s.offset == 0) for s in sigs)
        if fields is None:
            fields = tuple(n for n in self.names if n != CRC_SIGNAL)
        self.fields = tuple(fields)
        # (start bit, width, signed bit, lo, hi) per field
        self._fields = tuple(self._field(f, by_name) for f in self.fields)
        self.py_pack, self.py_unpack = self._generated()
        compiled = self._compiled()
        self._pack, self._unpack = compiled[:2] if compiled else (self.py_pack, self.py_unpack)
        #: ``pack_scaled(*head, u, row, scale, limit, volts, k)``: the payload with the last
        #: len(row) fields the DAC codes of row * u, those volts written to volts[k]
        #: (firmware_model/codec/_pzcodec.c has the arithmetic); None without the extension
        self.pack_scaled = compiled[2] if compiled else None

    def _compiled(self):
        """The C pack/unpack over the same plan (firmware_model/codec/_pzcodec.c): 0.2 µs
        where the generated Python takes about 1 µs to pack BENCH_CMD and 0.7 µs to unpack
        NODE_SENSOR. None without the extension (an install without a compiler) or with
        ``PIEZO_HIL_PURE_PYTHON=1``; the generated functions stay ``py_pack``/``py_unpack``,
        and the tests check both give the same frames and errors."""
        if _pzcodec is None or any(w > 63 for _s, w, *_r in self._fields):
            return None
        c = _pzcodec.Codec(self.length, self._fields, -1 if self.crc_offset is None else self.crc_offset,
                           self.frame_id)
        return c.pack, c.unpack, c.pack_scaled

    def _field(self, f: str, by_name: dict) -> tuple:
        if f.endswith("*"):
            prefix = f[:-1]
            bits = sorted((s for s in self.signals if s.name.startswith(prefix) and s.name[len(prefix):].isdigit()),
                          key=lambda s: int(s.name[len(prefix):]))
            if not bits or any(s.length != 1 for s in bits) or \
                    [s.start for s in bits] != list(range(bits[0].start, bits[0].start + len(bits))) or \
                    [int(s.name[len(prefix):]) for s in bits] != list(range(1, len(bits) + 1)):
                raise ProtocolError(f"{self.name}: field {f!r}: expected one-bit signals {prefix}1..{prefix}N on "
                                    "consecutive bits")
            return bits[0].start, len(bits), 0, 0, (1 << len(bits)) - 1
        s = by_name.get(f)
        if s is None or f == CRC_SIGNAL:
            raise ProtocolError(f"{self.name}: no signal {f!r} to pack (the Crc is computed); signals: {self.names}")
        sbit = (1 << (s.length - 1)) if s.signed else 0
        lo, hi = (-sbit, sbit - 1) if s.signed else (0, (1 << s.length) - 1)
        return s.start, s.length, sbit, lo, hi

    def _words(self):
        """[(byte offset, bytes, struct code)] splitting the payload into 8-byte words and
        a 4/2/1-byte tail, if no signal crosses a word boundary; else None."""
        words, off = [], 0
        while off < self.length:
            n = next(n for n in (8, 4, 2, 1) if n <= self.length - off)
            words.append((off, n, {8: "Q", 4: "I", 2: "H", 1: "B"}[n]))
            off += n
        for s in self.signals:
            if not any(8 * o <= s.start and s.start + s.length <= 8 * (o + n) for o, n, _c in words):
                return None
        return words

    @property
    def layout(self) -> str:
        """'words' (bit fields inside <= 64-bit struct words) or 'integer' (a signal
        crosses a word boundary: one Python integer for the whole payload)."""
        return "words" if self._words() is not None else "integer"

    def _crc_source(self, data: str) -> str:
        """Python expression of the CRC of payload ``data`` (its Crc bytes left out)."""
        o, n = self.crc_offset, self.length
        expr = f"_crc(_data[0:{o}], 0xFFFF)" if o else "0xFFFF"
        if o + 2 < n:
            expr = f"_crc(_data[{o + 2}:{n}], {expr})"
        return f"_crc(_ID, {expr})".replace("_data", data)

    def _generated(self):
        """pack/unpack over ``self.fields``, generated from the signal plan (see class doc).

        When every signal lies inside one little-endian word of a split of the payload
        into 8-byte words (and a 4/2/1-byte tail), the words go through one ``struct``
        and the fields are shifted out of words of at most 64 bits; otherwise the whole
        payload is one Python integer (NODE_SENSOR's 12 bytes as a 96-bit integer cost
        about twice the split)."""
        import struct
        args = [f"v{i}" for i in range(len(self._fields))]
        checks = " and ".join(f"{lo} <= {a} <= {hi}" for a, (_st, _w, _sb, lo, hi) in zip(args, self._fields))
        ns: dict = {"_crc": crc_hqx, "_ID": self._data_id}
        words = self._words()
        if words is not None:
            ns["_S"] = struct.Struct("<" + "".join(code for _o, _n, code in words))
            names = [f"w{i}" for i in range(len(words))]
            packed = []
            for off, nbytes, _c in words:
                lo_bit, hi_bit = 8 * off, 8 * (off + nbytes)
                terms = [f"(({a} & {(1 << w) - 1}) << {st - lo_bit})" for a, (st, w, *_r) in zip(args, self._fields)
                         if lo_bit <= st < hi_bit]
                packed.append(" | ".join(terms) or "0")
            pack_value = f"_S.pack({', '.join(packed)})"
            unpack_head = f"{', '.join(names)}, = _S.unpack(data)"

            def word_of(st):   # (the word's name, the field's shift inside it)
                i = next(i for i, (off, nb, _c) in enumerate(words) if 8 * off <= st < 8 * (off + nb))
                return names[i], st - 8 * words[i][0]
        else:
            word = " | ".join(f"(({a} & {(1 << w) - 1}) << {st})" for a, (st, w, *_r) in zip(args, self._fields))
            pack_value = f"({word}).to_bytes({self.length}, 'little')"
            unpack_head = "w = int.from_bytes(data, 'little')"

            def word_of(st):
                return "w", st
        out = []
        for st, w, sbit, *_r in self._fields:
            name, shift = word_of(st)
            f = f"(({name} >> {shift}) & {(1 << w) - 1})"
            out.append(f"({f} - (({f} & {sbit}) << 1))" if sbit else f)
        if self.crc_offset is None:
            pack_body = f"    return {pack_value}\n"
            crc_check = ""
        else:
            o = self.crc_offset
            pack_body = (f"    b = {pack_value}\n"
                         f"    return b[:{o}] + {self._crc_source('b')}.to_bytes(2, 'little') + b[{o + 2}:]\n")
            crc_check = (f"    if {self._crc_source('data')} != data[{o}] | (data[{o + 1}] << 8):\n"
                         f"        return None\n")
        src = (f"def pack({', '.join(args)}):\n"
               f"    if not ({checks or 'True'}):\n"
               f"        raise ValueError('a raw value is outside its signal range')\n"
               f"{pack_body}"
               f"def unpack(data):\n"
               f"{crc_check}"
               f"    {unpack_head}\n"
               f"    return ({', '.join(out)},)\n")
        exec(compile(src, f"<FastCodec {self.name}>", "exec"), ns)
        return ns["pack"], ns["unpack"]

    def pack(self, *values) -> bytes:
        """Raw integers of ``fields`` in order -> data bytes (the Crc computed)."""
        try:
            return self._pack(*values)
        except Exception as e:  # struct.error / ValueError / TypeError: range, type or count
            if len(values) != len(self._fields):
                raise ProtocolError(f"{self.name}: expected {len(self._fields)} values {self.fields}, "
                                    f"got {len(values)}") from None
            for v, name, (_st, _w, _sb, lo, hi) in zip(values, self.fields, self._fields):
                if not isinstance(v, int):
                    raise ProtocolError(f"{self.name}.{name}: expected a raw integer, got {v!r}") from None
                if not lo <= v <= hi:
                    raise ProtocolError(f"{self.name}.{name}: raw value {v} outside {lo}..{hi}") from None
            raise ProtocolError(f"{self.name}: cannot pack {values}: {e}") from None

    @property
    def raw_unpack(self):
        """``unpack`` without the length check, for a caller that has checked it: the
        fields as a tuple, or None when the Crc does not match."""
        return self._unpack

    @property
    def raw_pack(self):
        """``pack`` without the error translation, for a caller whose values are in range
        by construction (an out-of-range value still raises, as ``struct.error`` or
        ``ValueError`` without the signal's name)."""
        return self._pack

    def unpack(self, data: bytes) -> tuple | None:
        """Data bytes -> raw integers of ``fields`` in order; None if the Crc does not match."""
        if len(data) != self.length:
            raise ProtocolError(f"{self.name}: expected {self.length} data bytes, got {len(data)}")
        return self._unpack(data)

    def crc(self, data: bytes) -> int:
        """The Crc that ``data`` should carry (its own Crc bytes are not part of it)."""
        if self.crc_offset is None:
            raise ProtocolError(f"{self.name}: no {CRC_SIGNAL} signal")
        o = self.crc_offset
        return crc_hqx(self._data_id, crc_hqx(bytes(data[o + 2:]), crc_hqx(bytes(data[:o]), CRC_INIT)))

    def crc_ok(self, data: bytes) -> bool:
        """Whether ``data`` has this message's length and a matching Crc (True for a
        message without Crc of the right length)."""
        if len(data) != self.length:
            return False
        if self.crc_offset is None:
            return True
        o = self.crc_offset
        return self.crc(data) == data[o] | (data[o + 1] << 8)

    def encode(self, values: dict, *, seal: bool = True) -> bytes:
        """Physical values -> data bytes, like cantools. ``seal``: compute the Crc (a
        ``Crc`` in ``values`` is then not needed and ignored); else it is taken from
        ``values`` like any signal (to build a frame with a wrong one)."""
        word = 0
        for name, start, mask, _sbit, lo, hi, scale, offset, plain in self._plan:
            if name == CRC_SIGNAL and seal:
                continue
            try:
                phys = values[name]
            except KeyError:
                raise ProtocolError(f"{self.name}: missing signal '{name}'") from None
            try:
                raw = int(phys) if plain else int(round((phys - offset) / scale))
            except (TypeError, ValueError, OverflowError):
                raise ProtocolError(f"{self.name}.{name}: expected a finite number, got {phys!r}") from None
            if raw < lo or raw > hi:
                raise ProtocolError(f"{self.name}.{name}: raw value {raw} outside {lo}..{hi}")
            word |= (raw & mask) << start
        data = word.to_bytes(self.length, "little")
        if seal and self.crc_offset is not None:
            o = self.crc_offset
            data = data[:o] + self.crc(data).to_bytes(2, "little") + data[o + 2:]
        return data

    def decode(self, data: bytes) -> dict:
        """Data bytes -> physical values of every signal (Crc as it is; see ``crc_ok``)."""
        if len(data) != self.length:
            raise ProtocolError(f"{self.name}: expected {self.length} data bytes, got {len(data)}")
        word = int.from_bytes(data, "little")
        out = {}
        for name, start, mask, sbit, _lo, _hi, scale, offset, plain in self._plan:
            raw = (word >> start) & mask
            if sbit and raw & sbit:
                raw -= mask + 1
            out[name] = raw if plain else raw * scale + offset
        return out


@lru_cache(maxsize=None)
def codec(name: str, fields: tuple[str, ...] | None = None) -> FastCodec:
    """The FastCodec of DBC message ``name``; ``fields`` as in FastCodec (default: every
    signal but the Crc, one by one)."""
    return FastCodec(load_database().get_message_by_name(name), fields)


# the tuple order the per-period code relies on ("Enable*": the eight enable bits as one mask)
CMD_FIELDS = ("Counter", "Enable*", "Ch1", "Ch2", "Ch3", "Ch4", "Ch5", "Ch6", "Ch7", "Ch8")
SENSOR_FIELDS = ("Counter", "State", "Clamped", "Late", "Sensor", "Sample")


def tuple_codec(name: str, fields: tuple[str, ...]) -> FastCodec:
    """``codec(name, fields)``: the DBC must have these signals (groups as in FastCodec),
    so a DBC edit that renames or moves them fails loudly instead of shifting values."""
    return codec(name, tuple(fields))


def enable_mask(values: dict, prefix: str = "Enable") -> int:
    """The channel bit mask of a decoded message's Enable1..Enable8 (or Applied1..8)."""
    return sum(int(values[f"{prefix}{i + 1}"]) << i for i in range(8))


def enable_bits(mask: int, prefix: str = "Enable") -> dict:
    """Enable1..Enable8 of a channel bit mask, for ``FastCodec.encode``."""
    return {f"{prefix}{i + 1}": (mask >> i) & 1 for i in range(8)}


# -- bus load -------------------------------------------------------------------------

def _crc_bits(n_bytes: int, fd: bool) -> int:
    if not fd:
        return 15
    return 17 if n_bytes <= 16 else 21


def frame_bits(n_bytes: int, *, fd: bool = True, brs: bool = True, extended: bool = False) -> tuple[int, int]:
    """Bits of one data frame as (nominal-rate bits, data-rate bits), worst-case stuffing.

    Classical CAN: SOF+ID+RTR/IDE+r0+DLC+data+CRC are stuffed dynamically, at most one
    stuff bit per 4 bits after the first (worst case (L-1)//4), followed by CRC delimiter,
    ACK slot+delimiter, EOF (7) and intermission (3).
    CAN FD (ISO 11898-1:2015): arbitration SOF+ID(11/29)+RRS+IDE+FDF+res+BRS at the
    nominal rate, dynamically stuffed; then ESI+DLC+data, dynamically stuffed, then the
    stuff count (4 bits) and the CRC (17 or 21 bits) with fixed stuff bits (one before
    the stuff count and one every 4 bits), and the CRC delimiter, all at the data rate
    when BRS is set; then ACK (2), EOF (7), intermission (3) at the nominal rate.
    """
    if fd and n_bytes not in CAN_FD_DLCS:
        raise ProtocolError(f"CAN FD frame: expected a length in {CAN_FD_DLCS}, got {n_bytes}")
    if not fd and n_bytes > 8:
        raise ProtocolError(f"classic CAN frame: expected at most 8 bytes, got {n_bytes}")
    id_bits = 29 + 2 if extended else 11  # extended: SRR + IDE inside the 29-bit id field
    if not fd:
        stuffed = 1 + id_bits + 3 + 4 + 8 * n_bytes + 15
        return stuffed + (stuffed - 1) // 4 + 1 + 2 + 7 + 3, 0
    arb = 1 + id_bits + 5  # SOF, id, RRS, IDE, FDF, res, BRS
    arb += (arb - 1) // 4
    data = 1 + 4 + 8 * n_bytes  # ESI, DLC, data
    data += (data - 1) // 4
    crc = _crc_bits(n_bytes, fd)
    tail = 4 + crc
    tail += 1 + math.ceil(tail / 4)  # fixed stuff bits
    tail += 1  # CRC delimiter
    after = 2 + 7 + 3
    if brs:
        return arb + after, data + tail
    return arb + data + tail + after, 0


def frame_time_s(n_bytes: int, *, nominal_bitrate: float = 1e6, data_bitrate: float = 5e6,
                 fd: bool = True, brs: bool = True, extended: bool = False) -> float:
    nom, dat = frame_bits(n_bytes, fd=fd, brs=brs, extended=extended)
    return nom / nominal_bitrate + dat / data_bitrate


def frame_shape(msg) -> tuple:
    """What the bus time of a frame depends on: (n_bytes, is_fd, brs, extended)."""
    return len(msg.data), msg.is_fd, msg.bitrate_switch, msg.is_extended_id


def bus_load(frames, duration_s: float, *, nominal_bitrate: float = 1e6,
             data_bitrate: float = 5e6) -> float:
    """Fraction of ``duration_s`` the bus is busy carrying ``frames``.

    ``frames`` are python-can Messages or ``frame_shape`` tuples (n_bytes, is_fd, brs,
    extended), or a mapping of such tuples to how many frames had that shape (the
    bench's bus log counts them so).
    """
    if duration_s <= 0:
        raise ValueError(f"duration_s: expected > 0, got {duration_s}")
    if isinstance(frames, Mapping):
        counts = frames
    else:
        counts = Counter(f if isinstance(f, tuple) else frame_shape(f) for f in frames)
    busy = 0.0
    for (n, fd, brs, ext), count in counts.items():
        busy += count * frame_time_s(n, nominal_bitrate=nominal_bitrate, data_bitrate=data_bitrate,
                                     fd=fd, brs=brs and fd, extended=ext)
    return busy / duration_s


def period_load(rate_hz: float = 2500.0, *, nominal_bitrate: float = 1e6, data_bitrate: float = 5e6) -> float:
    """Bus load of one control period: one BENCH_CMD and one NODE_SENSOR frame, plus the
    100 ms heartbeat and temperature frames averaged over their period."""
    db = load_database()
    per_period = frame_time_s(db.get_message_by_name("BENCH_CMD").length, nominal_bitrate=nominal_bitrate,
                              data_bitrate=data_bitrate)
    per_period += frame_time_s(db.get_message_by_name("NODE_SENSOR").length, nominal_bitrate=nominal_bitrate,
                               data_bitrate=data_bitrate)
    slow = (frame_time_s(db.get_message_by_name("NODE_STATUS").length, nominal_bitrate=nominal_bitrate,
                         data_bitrate=data_bitrate)
            + frame_time_s(db.get_message_by_name("NODE_TEMPS").length, nominal_bitrate=nominal_bitrate,
                           data_bitrate=data_bitrate)) / (0.1 * rate_hz)
    return (per_period + slow) * rate_hz
