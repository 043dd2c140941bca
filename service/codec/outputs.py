"""Strict frame encoding for what railcal writes (theta routes, status): range checks and E2E protection."""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Sequence
from typing import cast

import can
from cantools.database.can import Message

from railcal.codec.e2e import _COUNTER_MODULO, _TABLE, E2ELayout, E2EProtector, layout_from_message


def decode_numbers(message: Message, data: bytes) -> dict[str, float]:
    """``message.decode(data, decode_choices=False)`` typed as what it returns for a message that is
    not a container: signal name -> number (without ``decode_choices`` no value-table names).

    :raises cantools.database.DecodeError: the data do not decode.
    """
    return cast("dict[str, float]", message.decode(data, decode_choices=False))


class EncodeRangeError(ValueError):
    """A value outside its signal's physical or raw range (what cantools' strict encode refuses)."""


_Field = tuple[str, Callable[[float], int], float, float, int, int, int, int, bool, frozenset[int]]
"""name, scaled-to-raw, physical min/max, raw min/max, bit mask, shift, little-endian, value-table raws"""


class FastPacker:
    """Strict encoder of one plain (not multiplexed, integer-coded) message, 10-20x cheaper than
    ``Message.encode(strict=True)``: per signal a range check on the physical value and on the raw
    value, cantools' own scaled-to-raw conversion, and a shift into one little- and one big-endian
    integer. Built only when it reproduces ``Message.encode(strict=True)`` bit for bit on a set of
    test values (:meth:`build`), so a DBC feature it does not model falls back to cantools."""

    def __init__(self, message: Message) -> None:
        n = message.length
        self.length = n
        self.fields: list[_Field] = []
        for sig in message.signals:
            tol = abs(sig.conversion.scale) * 1e-6  # cantools' own tolerance on the physical range
            lo = sig.minimum - tol if sig.minimum is not None else -math.inf
            hi = sig.maximum + tol if sig.maximum is not None else math.inf
            raw_lo, raw_hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed \
                else (0, (1 << sig.length) - 1)
            if sig.byte_order == "little_endian":
                shift, le = sig.start, True
            else:  # Motorola: start is the MSB in cantools' sawtooth numbering
                lsb_seq = 8 * (sig.start // 8) + (7 - sig.start % 8) + sig.length - 1
                shift, le = 8 * n - 1 - lsb_seq, False
            choices = frozenset(sig.conversion.choices or ())  # raw values of the value table: no range check
            # integer-coded signals only (build() refuses float ones): cantools' conversion rounds to int
            to_raw = cast(Callable[[float], int], sig.conversion.numeric_scaled_to_raw)
            self.fields.append((sig.name, to_raw, lo, hi, raw_lo, raw_hi,
                                (1 << sig.length) - 1, shift, le, choices))

    def pack(self, values: dict[str, float]) -> bytes:
        le = be = 0
        for name, to_raw, lo, hi, raw_lo, raw_hi, mask, shift, is_le, choices in self.fields:
            v = values[name]
            if not lo <= v <= hi:  # NaN fails too
                if not (choices and math.isfinite(v) and to_raw(v) in choices):
                    raise EncodeRangeError(f"{name} = {v!r} is outside [{lo}, {hi}]")
            raw = to_raw(v)
            if not raw_lo <= raw <= raw_hi:
                raise EncodeRangeError(f"{name} = {v!r} (raw {raw}) does not fit its {mask.bit_length()} bits")
            if is_le:
                le |= (raw & mask) << shift
            else:
                be |= (raw & mask) << shift
        if not be:
            return le.to_bytes(self.length, "little")
        b = be.to_bytes(self.length, "big")
        if not le:
            return b
        return bytes(x | y for x, y in zip(le.to_bytes(self.length, "little"), b))

    @classmethod
    def build(cls, message: Message) -> FastPacker | None:
        if message.is_multiplexed() or getattr(message, "is_container", False) or message.length > 64 \
                or any(s.is_float or s.conversion.is_float for s in message.signals):
            return None
        try:
            packer = cls(message)
        except (AttributeError, TypeError, ValueError):
            return None
        rng = random.Random(0x3A1)
        cases = []
        for pick in ("min", "max", "zero") + ("random",) * 64:
            vals = {}
            for s in message.signals:
                lo = s.minimum if s.minimum is not None else (s.offset if not s.is_signed else s.offset - s.scale)
                hi = s.maximum if s.maximum is not None else s.offset + s.scale * ((1 << min(s.length, 16)) - 1)
                if pick == "min":
                    v = lo
                elif pick == "max":
                    v = hi
                elif pick == "zero":
                    v = min(max(0, lo), hi)
                else:
                    v = lo + (hi - lo) * rng.random()
                    if s.scale == 1 and s.offset == 0:
                        v = int(round(v))
                vals[s.name] = v
            cases.append(vals)
        for vals in cases:
            try:
                ref = message.encode(vals, scaling=True, strict=True)
            except Exception:  # noqa: BLE001 - a value cantools refuses: not a comparison point
                continue
            try:
                if packer.pack(vals) != bytes(ref):
                    return None
            except EncodeRangeError:
                return None
        return packer


class FrameEncoder:
    """One output message: strict encode (:class:`FastPacker`, or cantools where it does not
    apply), then E2E counter and CRC if the message has them."""

    def __init__(self, message: Message, data_id: int | None = None, layout: E2ELayout | None = None,
                 protect: bool | None = None) -> None:
        """:param layout: the E2E layout (default: from the message's ``CRC``/``Counter`` signals).
        :param protect: False sends the CRC/counter signals as plain zeros (E2E off)."""
        self.message = message
        if layout is None and protect is not False:
            layout = layout_from_message(message, data_id=data_id)
        self.protector = E2EProtector(layout) if layout and protect is not False else None
        self._defaults = {s.name: 0 for s in message.signals}
        self._names = frozenset(self._defaults)
        self.packer = FastPacker.build(message)
        self.sent = 0

    def encode(self, values: dict[str, float | int]) -> can.Message:
        if not self._names.issuperset(values):  # as cantools' strict encode: no unknown signal
            raise EncodeRangeError(f"{self.message.name} has no signal "
                                   f"{', '.join(sorted(set(values) - self._names))}")
        data: dict[str, float] = dict(self._defaults)
        data.update(values)
        if self.packer is not None:
            payload = bytearray(self.packer.pack(data))
        else:
            payload = bytearray(self.message.encode(data, scaling=True, strict=True))
        if self.protector is not None:
            payload = bytearray(self.protector.protect(payload))
        return can.Message(arbitration_id=self.message.frame_id, is_extended_id=self.message.is_extended_frame,
                           data=bytes(payload), is_fd=False)


class SlotEncoder:
    """Per-frame encoder of one output message in which only a fixed list of signals (the slots)
    change from frame to frame, the others staying at physical 0 as :class:`FrameEncoder` sends
    them: the constant part is packed once, each slot's value is range-checked like
    :class:`FastPacker` and shifted into one integer, then the E2E Profile 1 counter and CRC are
    written (:class:`railcal.codec.e2e.E2EProtector`'s rule, with the data-ID prefix of the CRC
    precomputed). Several times cheaper than building a signal dict for :class:`FrameEncoder` on the
    per-cycle path. Built only when it reproduces :class:`FrameEncoder` bit for bit on a set of test
    values (:meth:`build`); a layout it does not model (a big-endian slot, floats, multiplexing)
    gets None and the caller keeps the :class:`FrameEncoder`.

    :param message: the cantools message.
    :param slots: the signals given to :meth:`pack`, in that order.
    :param layout: the E2E layout (None: the message is sent without counter and CRC).
    """

    def __init__(self, message: Message, slots: Sequence[str], layout: E2ELayout | None) -> None:
        packer = FastPacker(message)
        fields = {f[0]: f for f in packer.fields}
        n = message.length
        self.length = n
        self.slots = []
        keep = (1 << (8 * n)) - 1
        for name in slots:
            _, to_raw, lo, hi, raw_lo, raw_hi, mask, shift, le, choices = fields[name]
            if not le:
                raise ValueError(f"{name}: big-endian slot")
            sig = message.get_signal_by_name(name)
            ident = sig.conversion.scale == 1 and sig.conversion.offset == 0 and not sig.conversion.is_float
            self.slots.append((name, None if ident else to_raw, lo, hi, raw_lo, raw_hi, mask, shift, choices))
            keep &= ~(mask << shift)
        base = int.from_bytes(packer.pack({s.name: 0 for s in message.signals}), "little")
        self.layout = layout
        if layout is not None:
            keep &= ~(0xFF << (8 * layout.crc_byte)) & ~(0x0F << layout.counter_bit)
            self._crc0 = _TABLE[_TABLE[layout.data_id & 0xFF] ^ (layout.data_id >> 8)]
            self._covered = tuple(i for i in range(layout.length) if i != layout.crc_byte)
        self.base = base & keep
        self._counter = 0

    @property
    def counter(self) -> int:
        """E2E counter the next :meth:`pack` writes."""
        return self._counter

    def pack(self, *values: float) -> bytes:
        """The payload for the slot values (physical, in slot order).

        :raises EncodeRangeError: a value outside its signal's physical or raw range (NaN too).
        """
        v = self.base
        for (name, to_raw, lo, hi, raw_lo, raw_hi, mask, shift, choices), x in zip(self.slots, values):
            if to_raw is None and type(x) is int and raw_lo <= x <= raw_hi and lo <= x <= hi:
                v |= (x & mask) << shift  # an integer signal given an int in range: raw == physical
                continue
            if not lo <= x <= hi:
                if not (choices and math.isfinite(x) and round(x) in choices):
                    raise EncodeRangeError(f"{name} = {x!r} is outside [{lo}, {hi}]")
            raw = round(x) if to_raw is None else to_raw(x)
            if not raw_lo <= raw <= raw_hi:
                raise EncodeRangeError(f"{name} = {x!r} (raw {raw}) does not fit its {mask.bit_length()} bits")
            v |= (raw & mask) << shift
        layout = self.layout
        if layout is None:
            return v.to_bytes(self.length, "little")
        v |= self._counter << layout.counter_bit
        self._counter = (self._counter + 1) % _COUNTER_MODULO
        b = v.to_bytes(self.length, "little")
        t = _TABLE
        crc = self._crc0
        for i in self._covered:
            crc = t[crc ^ b[i]]
        return (v | crc << (8 * layout.crc_byte)).to_bytes(self.length, "little")

    @classmethod
    def build(cls, message: Message, slots: Sequence[str], layout: E2ELayout | None,
              samples: Sequence[Sequence[float]]) -> SlotEncoder | None:
        """The slot encoder, or None where it does not apply or differs from :class:`FrameEncoder`
        on any of ``samples`` (slot value tuples) over two full counter periods."""
        if FastPacker.build(message) is None:
            return None
        try:
            enc = cls(message, slots, layout)
        except (AttributeError, KeyError, TypeError, ValueError):
            return None
        ref = FrameEncoder(message, layout=layout, protect=layout is not None)
        probe = cls(message, slots, layout)
        for k in range(2 * _COUNTER_MODULO):
            vals = samples[k % len(samples)]
            try:
                want = ref.encode(dict(zip(slots, vals))).data
            except EncodeRangeError:
                continue
            try:
                if probe.pack(*vals) != bytes(want):
                    return None
            except EncodeRangeError:
                return None
        return enc
