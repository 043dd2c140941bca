"""Decode received frames into validated SI values of the calibrator's logical inputs.

Per frame: ID lookup (exact, or J1939 PGN ignoring the source address, and for PDU1 the
destination address), DLC check, E2E check where the message has CRC/Counter signals, signal
decode, unit conversion to SI, plausibility range, rate-of-change check. Every rejection is
counted per input and reason and the value never reaches the model. A frame is used whole or not
at all: when one of its signals fails decoding, the finiteness, range or rate check, none of its
signals is delivered (each failing signal is counted under its reason as before, the frame once
in :attr:`Rejections.implausible_frames`), so a forged frame with a valid E2E protection but an
implausible value cannot slip its other signals (e.g. the cycle counter) through.

Fast path: at start-up each subscribed message gets a decoder generated from its cantools signal
definitions (shifts and masks on one ``int.from_bytes`` of the payload, the DBC scale and offset,
the unit conversion), with the E2E Profile 1 CRC inlined and the common "counter + 1, state machine
VALID" case handled by the public fast path of ``railcal.codec.e2e`` (``E2EChecker.accept_next``,
``E2EStateMachine.ok_fast``). Only the signals that are mapped are decoded. The generated extraction is
checked against ``cantools.Message.decode`` on synthetic payloads before it is used; messages it
does not cover (multiplexed, float signals, containers) and every unusual E2E case go through the
reference path (``E2EChecker.check``, ``E2EStateMachine.update``, ``Message.decode``), so the results
and counters are those of :meth:`InputCodec.decode_reference` on every frame
(``bench/bench_bus.py`` checks that frame by frame). ``InputCodec(..., fast=False)`` disables it.

E2E totals (lost frames, repeats, wrong sequences, CRC errors) are kept by each message's
``E2EChecker`` over every check and read with :meth:`InputCodec.e2e_counts` (all messages) and
:meth:`InputCodec.e2e_counts_by_message`.
"""

from __future__ import annotations

import logging
import math
import random
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import can
from cantools.database.can import Message

from railcal.codec.dbcload import J1939_NULL_ADDRESS, DbcSet, j1939_match
from railcal.codec.e2e import (Crc8E2EP1, E2EChecker, E2ECounts, E2ESMState, E2EStateMachine, E2EStatus,
                               layout_from_message)
from railcal.codec.units import DIESEL_DENSITY_15C_KG_M3, Linear, to_si
from railcal.config import INPUTS, DaemonConfig, InputSpec
from railcal.errors import ConfigError
from railcal.numerics.constants import M_EXHAUST, M_O2, AFR_ST, LAMBDA_S

log = logging.getLogger("railcal.codec")

RATE_RESYNC = 3
"""A value that jumps faster than the rate limit is rejected; when the new level persists, its
``RATE_RESYNC``-th consecutive frame is accepted as the new baseline (a real step, not a spike).
"Consecutive" counts the frames that passed DLC and E2E: a frame in which the value does not jump
against the last delivered one ends the run, even if the frame is refused for another signal."""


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
    """the last value delivered (the rate check's baseline)"""
    last_time: float = 0.0
    rate_strikes: int = 0
    """consecutive frames whose value jumped faster than ``max_rate`` against ``last_value``"""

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
    """frames that passed DLC, E2E and decoding (a frame refused whole for an implausible signal
    included; see :attr:`Rejections.implausible_frames`)"""
    fast: Callable[[bytes, float], list] | None = field(default=None, repr=False, compare=False)
    """the generated decoder (None: reference path), compiled from this decoder's message, channels,
    checker and state machine at construction"""

    @property
    def e2e_counts(self) -> E2ECounts | None:
        """E2E totals of this message over every check (None: not E2E protected)."""
        return self.e2e.counts if self.e2e is not None else None

    @property
    def lost_total(self) -> int:
        """Frames missing according to the sender's E2E counter, over every check."""
        return self.e2e.counts.lost if self.e2e is not None else 0

    @property
    def sequence_errors(self) -> int:
        """WRONG_SEQUENCE results so far."""
        return self.e2e.counts.wrong_sequence if self.e2e is not None else 0


@dataclass
class Rejections:
    """Counters of everything refused, by input (or message) and reason.

    Frame-level refusals (dlc, e2e_*, decode of the whole message) are counted under the message
    name, signal-level ones (decode, non_finite, range, rate) under the input name; :attr:`total`
    is their sum. A frame refused whole because of a signal-level refusal is counted once more in
    :attr:`implausible_frames` (by message name), not in :attr:`total`.
    """

    by_input: Counter = field(default_factory=Counter)
    by_reason: Counter = field(default_factory=Counter)
    implausible_frames: Counter = field(default_factory=Counter)
    """message name -> frames that passed E2E but were refused whole (none of their signals
    delivered) because at least one signal failed decode, non_finite, range or rate"""

    def add(self, who: str, reason: str) -> None:
        self.by_input[who] += 1
        self.by_reason[reason] += 1

    def add_implausible_frame(self, message: str) -> None:
        self.implausible_frames[message] += 1

    @property
    def total(self) -> int:
        return sum(self.by_reason.values())

    @property
    def implausible_frames_total(self) -> int:
        return sum(self.implausible_frames.values())


class InputCodec:
    """Subscribed messages of the configuration, and their decoding.

    :param cfg: daemon configuration (``dbc`` and ``inputs`` sections).
    :param base_dir: directory relative DBC paths are resolved against.
    :param fast: use the generated per-message decoders (same results as the reference path).
    """

    def __init__(self, cfg: DaemonConfig, base_dir: Path | None = None, dbcs: DbcSet | None = None,
                 fast: bool = True) -> None:
        self.dbcs = dbcs or DbcSet.load(cfg.dbc_paths(base_dir))
        self.fixed: dict[str, float] = {}
        self.channels: dict[str, Channel] = {}
        self.rejections = Rejections()
        self.unknown_frames = 0
        by_msg: dict[int, FrameDecoder] = {}
        self._j1939: list[tuple[int, int, FrameDecoder]] = []
        """(bits, mask, decoder) of the inputs matched as J1939 (:func:`railcal.codec.dbcload.j1939_match`)"""
        self.warnings: list[str] = []
        """hints on the mapping that does not stop it from working (logged, and for check-config)"""
        j1939_decs: list[FrameDecoder] = []
        # a fuel input in a volume unit (mm3/st) becomes a mass with the one fuel density of the
        # configuration: the injector model's (eq 31), else diesel at 15 degC
        rho = cfg.injector.fuel_density_kg_m3 if cfg.injector is not None else DIESEL_DENSITY_15C_KG_M3
        for name, spec in cfg.inputs.items():
            dim, _, (lo, hi), rate = INPUTS[name]
            if spec.a2l_measurement is not None:
                continue  # read over XCP: railcal.xcp.source.XcpSource
            if spec.value is not None:
                conv = to_si(spec.unit or _si_unit(dim), dim, spec.relative, spec.ambient_pa, rho)
                v = conv(spec.value)
                if spec.quantity == "lambda":
                    v = Channel(name, "", Linear(1.0), lo, hi, None, 0.0, "lambda").convert(v)
                self.fixed[name] = v
                continue
            try:
                dbc_path, msg = self.dbcs.find(spec.message, spec.dbc)  # type: ignore[arg-type]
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
                conv = to_si(unit, dim, spec.relative, spec.ambient_pa, rho)
            except ConfigError as exc:
                raise ConfigError(f"inputs.{name}.unit: DBC signal {msg.name}.{sig.name}: {exc}") from None
            if spec.j1939 and not msg.is_extended_frame:
                raise ConfigError(f"inputs.{name}.j1939: {msg.name} is not a 29-bit message")
            if (not spec.j1939 and msg.is_extended_frame and msg.frame_id & 0xFF == J1939_NULL_ADDRESS
                    and not any(msg.name in w for w in self.warnings)):
                hint = (f"inputs.{name}: {dbc_path.name} message {msg.name} has ID 0x{msg.frame_id:08X}, whose "
                        f"source address is the J1939 null address 0xFE: the ECU sends it with its own address, "
                        f"so it would never match; set inputs.{name}.j1939 = true (matched by PGN, any source "
                        f"address) for every input of {msg.name}")
                self.warnings.append(hint)
                log.warning("configuration", extra={"warning": hint})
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
                self._j1939.append((*j1939_match(msg.frame_id), dec))
            dec.channels.append(ch)
        for dec in by_msg.values():
            # a frame's other values go in before its cycle counter closes the cycle, whatever the
            # [inputs] order: the sample a new counter completes carries that frame's speed and fuel
            dec.channels.sort(key=lambda c: c.name == "cycle_counter")
        self._decoders: list[FrameDecoder] = list(by_msg.values())
        """each subscribed message's decoder once, in configuration order"""
        self._by_key: dict[tuple[int, bool], FrameDecoder | None] = {}
        """(ID, extended) -> decoder; exact IDs, then the lookup cache (J1939 matches and misses)"""
        for dec in self._decoders:
            if dec not in j1939_decs:
                self._by_key[(dec.message.frame_id, dec.message.is_extended_frame)] = dec
        self._exact_keys = list(self._by_key)
        # fast lookup by bare ID (no tuple per frame); filled lazily through lookup()
        self._std: dict[int, FrameDecoder | None] = {}
        self._ext: dict[int, FrameDecoder | None] = {}
        self._trusted_pairs = [(d.message.name, d.e2e_sm) for d in self._decoders if d.e2e_sm is not None]
        self.fast = fast
        self.compiled: list[str] = []
        """names of the messages decoded by a generated decoder"""
        if fast:
            for dec in self._decoders:
                dec.fast = _compile(dec, self.rejections.add, self.rejections.add_implausible_frame,
                                    self._e2e_slow)
                if dec.fast is not None:
                    self.compiled.append(dec.message.name)
        else:
            self.decode = self.decode_reference  # type: ignore[method-assign]

    # -- subscriptions -----------------------------------------------------------------------------
    def kernel_filters(self) -> list[dict]:
        """python-can ``can_filters`` for exactly the subscribed messages."""
        out = []
        for fid, ext in self._exact_keys:
            out.append({"can_id": fid, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext})
        for bits, mask, _ in self._j1939:
            out.append({"can_id": bits, "can_mask": mask, "extended": True})
        return out

    def lookup(self, arbitration_id: int, extended: bool) -> FrameDecoder | None:
        """The decoder of a frame ID (exact match, or J1939 PGN ignoring the source address);
        None when the ID is not subscribed."""
        key = (arbitration_id, extended)
        try:
            return self._by_key[key]
        except KeyError:
            dec = None
            if extended:
                for bits, mask, d in self._j1939:
                    if arbitration_id & mask == bits:
                        dec = d
                        break
            if len(self._by_key) < 4096:  # cache misses too, bounded against ID floods
                self._by_key[key] = dec
            return dec

    def decoders(self) -> list[FrameDecoder]:
        """Every subscribed message's decoder, each once, in configuration order."""
        return list(self._decoders)

    def protected_messages(self) -> list[str]:
        """Names of the subscribed messages with E2E protection (CRC and Counter signals)."""
        return [name for name, _ in self._trusted_pairs]

    def frames_by_message(self) -> dict[str, int]:
        """Per subscribed message: frames that passed DLC, E2E and decoding (:attr:`FrameDecoder.frames`)."""
        return {d.message.name: d.frames for d in self._decoders}

    def frames_decoded(self) -> int:
        """Sum of :meth:`frames_by_message`."""
        return sum(d.frames for d in self._decoders)

    def counter_wrap(self, name: str = "cycle_counter") -> int | None:
        """``2 ** bits`` of the DBC signal mapped to input ``name`` when it is a raw unsigned integer
        (scale 1, offset 0): the wrap of a counter carried in it (65536 for a 16-bit cycle counter,
        256 for an 8-bit one), for ``CycleAssembler(wrap=...)``. None when ``name`` is not mapped
        to a signal or the signal is scaled, signed or float."""
        for d in self._decoders:
            for ch in d.channels:
                if ch.name != name:
                    continue
                sig = d.message.get_signal_by_name(ch.signal)
                if sig.is_signed or getattr(sig, "is_float", False) or sig.scale != 1 or sig.offset != 0:
                    return None
                return 1 << sig.length
        return None

    def e2e_trusted(self) -> dict[str, bool]:
        """Per protected message: is it trusted (E2E state machine VALID)?"""
        return {name: sm.trusted for name, sm in self._trusted_pairs}

    def e2e_counts(self) -> E2ECounts:
        """E2E totals over every check of every protected message: lost frames, repeats, wrong
        sequences, CRC errors (:class:`railcal.codec.e2e.E2ECounts`, kept by each message's
        ``E2EChecker``)."""
        total = E2ECounts()
        for d in self._decoders:
            if d.e2e is not None:
                total = total + d.e2e.counts
        return total

    def e2e_counts_by_message(self) -> dict[str, E2ECounts]:
        """:meth:`e2e_counts` per protected message."""
        return {d.message.name: d.e2e.counts for d in self._decoders if d.e2e is not None}

    def e2e_lost(self) -> int:
        """Relevant frames lost so far according to the senders' E2E counters (``e2e_counts().lost``)."""
        return self.e2e_counts().lost

    def e2e_sequence_errors(self) -> int:
        """WRONG_SEQUENCE results so far (``e2e_counts().wrong_sequence``)."""
        return self.e2e_counts().wrong_sequence

    def _all(self) -> list[FrameDecoder]:
        """Private alias of :meth:`decoders` (kept for older callers)."""
        return list(self._decoders)

    # -- per frame ---------------------------------------------------------------------------------
    def decode(self, msg: can.Message) -> list[tuple[Channel, float]]:
        """Accepted (channel, SI value) pairs of one frame; rejections are counted, never raised."""
        if msg.is_error_frame or msg.is_remote_frame:
            return []
        aid = msg.arbitration_id
        if msg.is_extended_id:
            dec = self._ext.get(aid, _MISS)
            if dec is _MISS:
                dec = self.lookup(aid, True)
                if len(self._ext) < 4096:
                    self._ext[aid] = dec
        else:
            dec = self._std.get(aid, _MISS)
            if dec is _MISS:
                dec = self.lookup(aid, False)
                if len(self._std) < 4096:
                    self._std[aid] = dec
        if dec is None:
            self.unknown_frames += 1
            return []
        fast = dec.fast
        if fast is not None:
            return fast(msg.data, msg.timestamp)
        return self._decode_with(dec, msg)

    def decode_reference(self, msg: can.Message) -> list[tuple[Channel, float]]:
        """:meth:`decode` without the generated decoders: ``E2EChecker.check``,
        ``E2EStateMachine.update`` and ``cantools.Message.decode`` on every frame."""
        if msg.is_error_frame or msg.is_remote_frame:
            return []
        dec = self.lookup(msg.arbitration_id, msg.is_extended_id)
        if dec is None:
            self.unknown_frames += 1
            return []
        return self._decode_with(dec, msg)

    def _e2e_slow(self, dec: FrameDecoder, data: bytes | bytearray) -> bool:
        """The full E2E check and state machine update of one frame; False (counted) if refused."""
        status = dec.e2e.check(data)  # type: ignore[union-attr]
        state = dec.e2e_sm.update(status)  # type: ignore[union-attr]
        name = dec.message.name
        if status is E2EStatus.WRONG_CRC or status is E2EStatus.WRONG_SEQUENCE:
            self.rejections.add(name, "e2e_crc" if status is E2EStatus.WRONG_CRC else "e2e_sequence")
            return False
        if status is E2EStatus.REPEATED:
            self.rejections.add(name, "e2e_repeated")
            return False
        if state is not E2ESMState.VALID:
            self.rejections.add(name, "e2e_not_trusted")
            return False
        return True

    def _decode_with(self, dec: FrameDecoder, msg: can.Message) -> list[tuple[Channel, float]]:
        m = dec.message
        data = msg.data
        if len(data) != m.length:
            self.rejections.add(m.name, "dlc")
            return []
        if dec.e2e is not None and not self._e2e_slow(dec, data):
            return []
        try:
            values = m.decode(data, decode_choices=False)
        except Exception:  # cantools DecodeError and friends (unknown multiplexer id, ...)
            self.rejections.add(m.name, "decode")
            return []
        dec.frames += 1
        out = []
        bad = False
        t = msg.timestamp
        for ch in dec.channels:
            raw = values.get(ch.signal)
            if raw is None:
                continue  # multiplexed message: signal not in this frame
            v = judge_value(ch, raw, t, self.rejections)
            if v is None:
                bad = True
                continue
            out.append((ch, v))
        if bad:  # one implausible signal refuses the whole frame: nothing of it is delivered
            self.rejections.add_implausible_frame(m.name)
            return []
        for ch, v in out:
            accept_value(ch, v, t)
        return out


def judge_value(ch: Channel, raw: Any, t: float, rejections: Rejections) -> float | None:
    """One value's checks, as every source applies them: conversion to SI, finite, the plausible
    range, the rate limit (a level that persists for :data:`RATE_RESYNC` values becomes the new
    baseline). The SI value, or None after counting the rejection by reason; nothing is committed
    (a frame is accepted or refused whole: :func:`accept_value` then)."""
    try:
        v = ch.convert(float(raw))
    except (TypeError, ValueError, OverflowError):
        rejections.add(ch.name, "decode")
        return None
    if not math.isfinite(v):
        rejections.add(ch.name, "non_finite")
        return None
    if not (ch.lo <= v <= ch.hi):
        rejections.add(ch.name, "range")
        return None
    if ch.max_rate is not None and ch.last_value is not None:
        dt = max(t - ch.last_time, 1e-3)
        if abs(v - ch.last_value) > ch.max_rate * dt:
            ch.rate_strikes += 1
            if ch.rate_strikes < RATE_RESYNC:
                rejections.add(ch.name, "rate")
                return None
            # the RATE_RESYNC-th value of a persisting level: the new baseline, if accepted
        else:
            ch.rate_strikes = 0
    return v


def accept_value(ch: Channel, v: float, t: float) -> None:
    """Commit an accepted value: the rate limit's baseline."""
    ch.rate_strikes = 0
    ch.last_value = v
    ch.last_time = t


def _si_unit(dim: str) -> str:
    return {"pressure": "Pa", "temperature": "K", "mass": "kg", "speed": "rpm", "ratio": "-", "time": "s",
            "count": ""}[dim]


# -- generated decoders ----------------------------------------------------------------------------
_MISS = object()
_CRC_TABLE = tuple(Crc8E2EP1.calc(bytes((b,))) for b in range(256))  # the table of railcal.codec.e2e
_SELF_CHECK_PAYLOADS = 64


def _literal(x: object) -> str | None:
    """Source text that evaluates to exactly ``x`` (int or float), or None."""
    if type(x) is int:
        return repr(x)
    if type(x) is float and math.isfinite(x):
        return repr(x)  # repr round-trips exactly
    return None


def _signal_source(sig, length: int) -> tuple[str, list[str]] | None:
    """('le' or 'be', statements computing ``p`` = the scaled signal value as cantools returns it
    with ``decode_choices=False``) for an integer signal; None if not supported."""
    conv = getattr(sig, "conversion", None)
    if conv is None or getattr(sig, "is_float", False) or getattr(conv, "is_float", False):
        return None
    if getattr(sig, "multiplexer_ids", None):
        return None
    n = sig.length
    if not 1 <= n <= 8 * length:
        return None
    if sig.byte_order == "little_endian":
        word, lsb = "le", sig.start
    elif sig.byte_order == "big_endian":
        word = "be"
        msb = 8 * (length - 1 - sig.start // 8) + sig.start % 8
        lsb = msb - (n - 1)
    else:
        return None
    if lsb < 0 or lsb + n > 8 * length:
        return None
    mask = (1 << n) - 1
    bits = f"({word} >> {lsb}) & {mask}" if lsb else f"{word} & {mask}"
    scale_v, offset_v = getattr(conv, "scale", None), getattr(conv, "offset", None)
    scale, offset = _literal(scale_v), _literal(offset_v)
    if scale is None or offset is None:
        return None
    # cantools: raw * scale + offset. "+ 0" is left out only where it cannot change the result
    # (it turns -0.0 into 0.0, and r * scale is -0.0 only for r == 0 with a negative scale).
    if scale == "1" and offset == "0":
        expr = "{r}"
    elif offset_v == 0 and scale_v > 0:
        expr = "{r} * " + scale
    else:
        expr = "{r} * " + scale + " + " + offset
    if sig.is_signed:
        body = [f"r = {bits}", f"if r >= {1 << (n - 1)}: r -= {1 << n}", "p = " + expr.format(r="r")]
    else:
        body = ["p = " + expr.format(r=f"({bits})" if expr != "{r}" else bits)]
    return word, body


_CHANNEL_TEMPLATE = """\
        try:
            x = float({p})
            cv = {c}.conv
            if {c}.o2_quantity is None and type(cv) is Linear:
                {v} = cv[0] * x + cv[1]
            else:
                {v} = {c}.convert(x)
        except (TypeError, ValueError, OverflowError):
            rej({c}.name, "decode")
            bad = True
        else:
            if not isfinite({v}):
                rej({c}.name, "non_finite")
                bad = True
            elif not ({c}.lo <= {v} <= {c}.hi):
                rej({c}.name, "range")
                bad = True
            else:
                mr = {c}.max_rate
                if mr is not None:
                    lv = {c}.last_value
                    if lv is not None:
                        dt = t - {c}.last_time
                        if dt < 0.001:
                            dt = 0.001
                        if abs({v} - lv) > mr * dt:
                            k = {c}.rate_strikes + 1
                            {c}.rate_strikes = k
                            if k < RATE_RESYNC:
                                rej({c}.name, "rate")
                                bad = True
                            else:
                                resync = True
                        elif {c}.rate_strikes:
                            {c}.rate_strikes = 0
"""

# E2E: the CRC is computed inline; an in-sequence counter and a VALID state machine take the
# public fast path of railcal.codec.e2e, everything else the full check (InputCodec._e2e_slow).
_E2E_TEMPLATE = """\
        {crc}
        if c == data[{crc_byte}]:
            if accept({cnt_expr}):
                if not sm_ok():
                    rej(NAME, "e2e_not_trusted")
                    return []
            elif not slow(dec, data):
                return []
        elif not slow(dec, data):
            return []
"""


def _compile(dec: FrameDecoder, rej: Callable[[str, str], None], implausible: Callable[[str], None],
             slow: Callable[[FrameDecoder, bytes], bool]) -> Callable[[bytes, float], list] | None:
    """The generated decoder of one message, or None when the reference path must be used.

    The generated code does what :meth:`InputCodec._decode_with` does, in the same order, with the
    same counters: DLC, E2E (``E2EChecker.accept_next`` + ``E2EStateMachine.ok_fast``, else the full
    check), signal extraction, then every channel's checks; the frame is delivered (baselines
    updated) only when no channel failed."""
    m = dec.message
    if m.is_multiplexed() or getattr(m, "is_container", False) or not dec.channels:
        return None
    if (dec.e2e is None) != (dec.e2e_sm is None):
        return None  # half a protection: only the reference path knows what to do
    if dec.e2e is not None and dec.e2e.layout.length > m.length:
        return None  # every frame is too short for the layout: the checker says WRONG_CRC
    length = m.length
    sig_var: dict[str, str] = {}
    words: set[str] = set()
    extract: list[str] = []
    for ch in dec.channels:
        if ch.signal in sig_var:
            continue
        try:
            sig = m.get_signal_by_name(ch.signal)
        except KeyError:
            return None
        src = _signal_source(sig, length)
        if src is None:
            return None
        word, body = src
        words.add(word)
        var = f"p{len(sig_var)}"
        sig_var[ch.signal] = var
        extract += [line.replace("p =", f"{var} =") for line in body]
    word_lines = []
    if "le" in words:
        word_lines.append("le = from_bytes(data, 'little')")
    if "be" in words:
        word_lines.append("be = from_bytes(data, 'big')")
    chans = [f"c{i}" for i in range(len(dec.channels))]
    vals = [f"v{i}" for i in range(len(dec.channels))]

    lines = [f"def _factory(dec, accept, sm_ok, rej, implausible, slow, {', '.join(chans)}):",
             f"    NAME = {m.name!r}",
             "    def decode(data, t):",
             f"        if len(data) != {length}:",
             "            rej(NAME, 'dlc')",
             "            return []"]
    if dec.e2e is not None:
        lay = dec.e2e.layout
        pos = [i for i in range(lay.length) if i != lay.crc_byte]
        k = _CRC_TABLE[_CRC_TABLE[lay.data_id & 0xFF] ^ (lay.data_id >> 8)]
        crc = [f"c = T[{k} ^ data[{pos[0]}]]"] + [f"c = T[c ^ data[{i}]]" for i in pos[1:]]
        cnt = f"data[{lay.counter_byte}]" + (f" >> {lay.counter_shift}" if lay.counter_shift else "")
        lines.append(_E2E_TEMPLATE.format(crc="\n        ".join(crc), crc_byte=lay.crc_byte,
                                          cnt_expr=f"({cnt}) & 15" if lay.counter_shift else f"{cnt} & 15"
                                          ).rstrip("\n"))
    lines += ["        " + s for s in word_lines + extract]
    lines += ["        dec.frames += 1", "        bad = False", "        resync = False"]
    for i, ch in enumerate(dec.channels):
        lines.append(_CHANNEL_TEMPLATE.format(p=sig_var[ch.signal], c=chans[i], v=vals[i]).rstrip("\n"))
    lines += ["        if bad:",
              "            implausible(NAME)",
              "            return []",
              "        if resync:",
              *[f"            {c}.rate_strikes = 0" for c in chans]]
    for c, v in zip(chans, vals):
        lines += [f"        {c}.last_value = {v}", f"        {c}.last_time = t"]
    lines += [f"        return [{', '.join(f'({c}, {v})' for c, v in zip(chans, vals))}]",
              "    def extract(data):",
              *["        " + s for s in word_lines + extract],
              f"        return ({', '.join(sig_var.values())},)",
              "    return decode, extract"]
    src = "\n".join(lines) + "\n"
    ns: dict = {}
    env = dict(globals())
    env.update(T=_CRC_TABLE, isfinite=math.isfinite, from_bytes=int.from_bytes, Linear=Linear)
    try:
        exec(compile(src, f"<railcal decoder {m.name}>", "exec"), env, ns)
    except SyntaxError:  # pragma: no cover - a generator bug; the reference path still works
        return None
    accept = dec.e2e.accept_next if dec.e2e is not None else None
    sm_ok = dec.e2e_sm.ok_fast if dec.e2e_sm is not None else None
    decode, extract = ns["_factory"](dec, accept, sm_ok, rej, implausible, slow, *dec.channels)
    if not _extraction_matches_cantools(m, list(sig_var), extract):
        return None
    decode.source = src  # type: ignore[attr-defined]
    decode.extract = extract  # type: ignore[attr-defined]
    return decode


def _extraction_matches_cantools(m: Message, signals: list[str], extract: Callable) -> bool:
    """The generated signal extraction equals ``Message.decode`` on all-0, all-1 and random payloads."""
    rng = random.Random(0x3A0)
    payloads = [bytes(m.length), b"\xff" * m.length]
    payloads += [bytes(rng.getrandbits(8) for _ in range(m.length)) for _ in range(_SELF_CHECK_PAYLOADS)]
    for data in payloads:
        try:
            ref = m.decode(data, decode_choices=False)
        except Exception:  # noqa: BLE001 - nothing to compare against
            continue
        got = extract(data)
        for name, value in zip(signals, got):
            r = ref.get(name)
            if r is None or float(r) != float(value):
                return False
    return True
