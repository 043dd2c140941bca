"""Encode the frames railcal writes (theta, status) with strict range checks and E2E protection."""

from __future__ import annotations

import math
import random

import can
from cantools.database.can import Message

from railcal.codec.dbcload import DbcSet
from railcal.codec.e2e import E2EProtector, layout_from_message
from railcal.config import OutputSection
from railcal.errors import ConfigError


STATUS_SIGNALS = ("LearnState", "FreezeReason", "FaultBits", "Iteration", "LastError")
"""What the daemon writes into ``output.status_message`` (docs/bench-interface.md)."""


class EncodeRangeError(ValueError):
    """A value outside its signal's physical or raw range (what cantools' strict encode refuses)."""


class FastPacker:
    """Strict encoder of one plain (not multiplexed, integer-coded) message, 10-20x cheaper than
    ``Message.encode(strict=True)``: per signal a range check on the physical value and on the raw
    value, cantools' own scaled-to-raw conversion, and a shift into one little- and one big-endian
    integer. Built only when it reproduces ``Message.encode(strict=True)`` bit for bit on a set of
    test values (:meth:`build`), so a DBC feature it does not model falls back to cantools."""

    def __init__(self, message: Message) -> None:
        n = message.length
        self.length = n
        self.fields = []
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
            self.fields.append((sig.name, sig.conversion.numeric_scaled_to_raw, lo, hi, raw_lo, raw_hi,
                                (1 << sig.length) - 1, shift, le, choices))

    def pack(self, values: dict) -> bytes:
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
    def build(cls, message: Message) -> "FastPacker | None":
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

    def __init__(self, message: Message, data_id: int | None = None) -> None:
        self.message = message
        layout = layout_from_message(message, data_id=data_id)
        self.protector = E2EProtector(layout) if layout else None
        self._defaults = {s.name: 0 for s in message.signals}
        self._names = frozenset(self._defaults)
        self.packer = FastPacker.build(message)
        self.sent = 0

    def encode(self, values: dict[str, float | int]) -> can.Message:
        if not self._names.issuperset(values):  # as cantools' strict encode: no unknown signal
            raise EncodeRangeError(f"{self.message.name} has no signal "
                                   f"{', '.join(sorted(set(values) - self._names))}")
        data = dict(self._defaults)
        data.update(values)
        if self.packer is not None:
            payload = bytearray(self.packer.pack(data))
        else:
            payload = bytearray(self.message.encode(data, scaling=True, strict=True))
        if self.protector is not None:
            payload = bytearray(self.protector.protect(payload))
        return can.Message(arbitration_id=self.message.frame_id, is_extended_id=self.message.is_extended_frame,
                           data=bytes(payload), is_fd=False)


class OutputCodec:
    """The theta and status encoders of the configuration.

    :param theta_bounds: the configured clamp; a theta outside it (or NaN) is refused here as a
        last line of defence, whatever the learning law did.
    """

    def __init__(self, cfg: OutputSection, dbcs: DbcSet, theta_bounds: tuple[float, float]) -> None:
        self.cfg = cfg
        msg = dbcs.message(cfg.theta_message)
        names = {s.name for s in msg.signals}
        for sig in (cfg.theta_signal, cfg.cell_signal, cfg.valid_signal):
            if sig is not None and sig not in names:
                raise ConfigError(f"output: signal {sig!r} is not in {msg.name}")
        tsig = msg.get_signal_by_name(cfg.theta_signal)
        lo, hi = theta_bounds
        if (tsig.minimum is not None and lo < tsig.minimum) or (tsig.maximum is not None and hi > tsig.maximum):
            raise ConfigError(f"learning.theta_min/theta_max [{lo}, {hi}] exceed {msg.name}.{tsig.name}'s "
                              f"range [{tsig.minimum}, {tsig.maximum}]")
        self.theta = FrameEncoder(msg, cfg.data_ids.get(msg.name))
        self._has_ref = "CycleRef" in names
        self.status = None
        if cfg.status_message:
            smsg = dbcs.message(cfg.status_message)
            missing = [n for n in STATUS_SIGNALS if n not in {s.name for s in smsg.signals}]
            if missing:
                raise ConfigError(f"output.status_message: {smsg.name} lacks the signals {', '.join(missing)} "
                                  f"(railcal writes {', '.join(STATUS_SIGNALS)})")
            self.status = FrameEncoder(smsg, cfg.data_ids.get(smsg.name))
        self.bounds = theta_bounds
        self.refused = 0

    @property
    def ids(self) -> set[int]:
        """Every arbitration ID railcal may send."""
        out = {self.theta.message.frame_id}
        if self.status:
            out.add(self.status.message.frame_id)
        return out

    def theta_frame(self, theta: float, cell: int, valid: bool = True, cycle_ref: int | None = None) -> can.Message:
        lo, hi = self.bounds
        if not (math.isfinite(theta) and lo <= theta <= hi):
            self.refused += 1
            theta, valid = 1.0, False  # never send a wild theta: nominal injector, marked invalid
        c = self.cfg
        values: dict[str, float | int] = {c.theta_signal: round(theta, 4)}
        if c.cell_signal:
            values[c.cell_signal] = min(max(cell, 0), 255)
        if c.valid_signal:
            values[c.valid_signal] = 1 if valid else 0
        if cycle_ref is not None and self._has_ref:
            values["CycleRef"] = cycle_ref & 0xFF
        return self.theta.encode(values)

    def status_frame(self, values: dict[str, float | int]) -> can.Message | None:
        return self.status.encode(values) if self.status else None
