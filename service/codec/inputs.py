"""Decode received frames into validated SI values of the calibrator's logical inputs.

Per frame: ID lookup (exact, or J1939 PGN ignoring the source address), DLC check, E2E check where
the message has CRC/Counter signals, cantools decode, unit conversion to SI, plausibility range,
rate-of-change check. Every rejection is counted per input and reason and the value never
reaches the model.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import can
from cantools.database.can import Message

from railcal.codec.dbcload import J1939_PGN_MASK, DbcSet
from railcal.codec.e2e import E2EChecker, E2ESMState, E2EStateMachine, E2EStatus, layout_from_message
from railcal.codec.units import Linear, to_si
from railcal.config import INPUTS, DaemonConfig, InputSpec
from railcal.errors import ConfigError
from railcal.numerics.constants import M_EXHAUST, M_O2, AFR_ST, LAMBDA_S

RATE_RESYNC = 3
"""After this many consecutive rate rejections the new level is accepted (a real step, not a spike)."""


@dataclass(slots=True)
class Channel:
    """One mapped logical input."""

    name: str
    signal: str
    conv: Linear
    lo: float
    hi: float
    max_rate: float | None
    timeout_s: float
    o2_quantity: str | None = None
    last_value: float | None = None
    last_time: float = 0.0
    rate_strikes: int = 0

    def convert(self, raw: float) -> float:
        """Decoded physical value -> SI; exhaust O2 -> mass fraction (SPEC 7)."""
        v = self.conv(raw)
        q = self.o2_quantity
        if q is None or q == "o2_mass_fraction":
            return v
        if q == "lambda":
            if v < 1.0:
                return 0.0  # rich or stoichiometric: no O2 left
            return LAMBDA_S * (v - 1.0) / (v * AFR_ST + 1.0)
        return v * M_O2 / M_EXHAUST  # mole fraction


@dataclass
class FrameDecoder:
    """Everything needed for one subscribed message."""

    message: Message
    channels: list[Channel]
    e2e: E2EChecker | None = None
    e2e_sm: E2EStateMachine | None = None
    frames: int = 0


@dataclass
class Rejections:
    """Counters of everything refused, by input (or message) and reason."""

    by_input: Counter = field(default_factory=Counter)
    by_reason: Counter = field(default_factory=Counter)

    def add(self, who: str, reason: str) -> None:
        self.by_input[who] += 1
        self.by_reason[reason] += 1

    @property
    def total(self) -> int:
        return sum(self.by_reason.values())


class InputCodec:
    """Subscribed messages of the configuration, and their decoding.

    :param cfg: daemon configuration (``dbc`` and ``inputs`` sections).
    :param base_dir: directory relative DBC paths are resolved against.
    """

    def __init__(self, cfg: DaemonConfig, base_dir: Path | None = None, dbcs: DbcSet | None = None) -> None:
        self.dbcs = dbcs or DbcSet.load(cfg.dbc_paths(base_dir))
        self.fixed: dict[str, float] = {}
        self.channels: dict[str, Channel] = {}
        self.rejections = Rejections()
        self.unknown_frames = 0
        by_msg: dict[int, FrameDecoder] = {}
        self._j1939: list[tuple[int, FrameDecoder]] = []
        j1939_decs: list[FrameDecoder] = []
        for name, spec in cfg.inputs.items():
            dim, _, (lo, hi), rate = INPUTS[name]
            if spec.value is not None:
                conv = to_si(spec.unit or _si_unit(dim), dim, spec.relative, spec.ambient_pa)
                v = conv(spec.value)
                if spec.quantity == "lambda":
                    v = Channel(name, "", Linear(1.0), lo, hi, None, 0.0, "lambda").convert(v)
                self.fixed[name] = v
                continue
            try:
                msg = self.dbcs.message(spec.message, spec.dbc)  # type: ignore[arg-type]
            except ConfigError as exc:
                raise ConfigError(f"inputs.{name}.message: {exc}") from None
            try:
                sig = msg.get_signal_by_name(spec.signal)
            except KeyError:
                raise ConfigError(f"inputs.{name}.signal: {spec.signal!r} is not a signal of {msg.name}") from None
            unit = spec.unit if spec.unit is not None else (sig.unit or "")
            if name == "exhaust_o2" and spec.quantity == "lambda" and unit in ("", "-"):
                unit = "-"
            try:
                conv = to_si(unit, dim, spec.relative, spec.ambient_pa)
            except ConfigError as exc:
                raise ConfigError(f"inputs.{name}.unit: DBC signal {msg.name}.{sig.name}: {exc}") from None
            if spec.j1939 and not msg.is_extended_frame:
                raise ConfigError(f"inputs.{name}.j1939: {msg.name} is not a 29-bit message")
            timeout = spec.timeout_ms / 1000.0 if spec.timeout_ms else 5.0 * (msg.cycle_time or 100) / 1000.0
            ch = Channel(name, sig.name, conv, spec.min if spec.min is not None else lo,
                         spec.max if spec.max is not None else hi,
                         spec.max_rate_per_s if spec.max_rate_per_s is not None else rate, timeout,
                         spec.quantity if name == "exhaust_o2" else None)
            self.channels[name] = ch
            dec = by_msg.get(id(msg))
            if dec is None:
                dec = FrameDecoder(msg, [])
                try:
                    layout = layout_from_message(msg) if msg.frame_id <= 0xFFFF else None
                except ValueError as exc:
                    raise ConfigError(f"inputs.{name}: {msg.name} has CRC/Counter signals that do not fit "
                                      f"E2E profile 1: {exc}") from None
                if layout is not None:
                    dec.e2e = E2EChecker(layout)
                    dec.e2e_sm = E2EStateMachine()
                by_msg[id(msg)] = dec
            if spec.j1939 and dec not in j1939_decs:
                j1939_decs.append(dec)
                self._j1939.append((msg.frame_id & J1939_PGN_MASK, dec))
            dec.channels.append(ch)
        self.decoders: dict[tuple[int, bool], FrameDecoder | None] = {}
        for dec in by_msg.values():
            if dec not in j1939_decs:
                self.decoders[(dec.message.frame_id, dec.message.is_extended_frame)] = dec

    # -- subscriptions -----------------------------------------------------------------------------
    def kernel_filters(self) -> list[dict]:
        """python-can ``can_filters`` for exactly the subscribed messages."""
        out = []
        for (fid, ext), dec in self.decoders.items():
            if dec is not None:
                out.append({"can_id": fid, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext})
        for pgn_bits, _ in self._j1939:
            out.append({"can_id": pgn_bits, "can_mask": J1939_PGN_MASK, "extended": True})
        return out

    def lookup(self, arbitration_id: int, extended: bool) -> FrameDecoder | None:
        key = (arbitration_id, extended)
        try:
            return self.decoders[key]
        except KeyError:
            dec = None
            if extended:
                for pgn_bits, d in self._j1939:
                    if arbitration_id & J1939_PGN_MASK == pgn_bits:
                        dec = d
                        break
            if len(self.decoders) < 4096:  # cache misses too, bounded against ID floods
                self.decoders[key] = dec
            return dec

    def e2e_trusted(self) -> dict[str, bool]:
        """Per protected message: is it trusted (E2E state machine VALID)?"""
        return {d.message.name: d.e2e_sm.trusted for d in self._all() if d.e2e_sm is not None}

    def _all(self) -> list[FrameDecoder]:
        seen, out = set(), []
        for d in list(self.decoders.values()) + [d for _, d in self._j1939]:
            if d is not None and id(d) not in seen:
                seen.add(id(d))
                out.append(d)
        return out

    # -- per frame ---------------------------------------------------------------------------------
    def decode(self, msg: can.Message) -> list[tuple[Channel, float]]:
        """Accepted (channel, SI value) pairs of one frame; rejections are counted, never raised."""
        if msg.is_error_frame or msg.is_remote_frame:
            return []
        dec = self.lookup(msg.arbitration_id, msg.is_extended_id)
        if dec is None:
            self.unknown_frames += 1
            return []
        m = dec.message
        data = msg.data
        if len(data) != m.length:
            self.rejections.add(m.name, "dlc")
            return []
        if dec.e2e is not None:
            status = dec.e2e.check(data)
            state = dec.e2e_sm.update(status)  # type: ignore[union-attr]
            if status is E2EStatus.WRONG_CRC or status is E2EStatus.WRONG_SEQUENCE:
                self.rejections.add(m.name, "e2e_crc" if status is E2EStatus.WRONG_CRC else "e2e_sequence")
                return []
            if status is E2EStatus.REPEATED:
                self.rejections.add(m.name, "e2e_repeated")
                return []
            if state is not E2ESMState.VALID:
                self.rejections.add(m.name, "e2e_not_trusted")
                return []
        try:
            values = m.decode(data, decode_choices=False)
        except Exception:  # cantools DecodeError and friends (unknown multiplexer id, ...)
            self.rejections.add(m.name, "decode")
            return []
        dec.frames += 1
        out = []
        t = msg.timestamp
        for ch in dec.channels:
            raw = values.get(ch.signal)
            if raw is None:
                continue  # multiplexed message: signal not in this frame
            try:
                v = ch.convert(float(raw))
            except (TypeError, ValueError, OverflowError):
                self.rejections.add(ch.name, "decode")
                continue
            if not math.isfinite(v):
                self.rejections.add(ch.name, "non_finite")
                continue
            if not (ch.lo <= v <= ch.hi):
                self.rejections.add(ch.name, "range")
                continue
            if ch.max_rate is not None and ch.last_value is not None:
                dt = max(t - ch.last_time, 1e-3)
                if abs(v - ch.last_value) > ch.max_rate * dt:
                    ch.rate_strikes += 1
                    if ch.rate_strikes < RATE_RESYNC:
                        self.rejections.add(ch.name, "rate")
                        continue
            ch.rate_strikes = 0
            ch.last_value = v
            ch.last_time = t
            out.append((ch, v))
        return out


def _si_unit(dim: str) -> str:
    return {"pressure": "Pa", "temperature": "K", "mass": "kg", "speed": "rpm", "ratio": "-", "time": "s",
            "count": ""}[dim]
