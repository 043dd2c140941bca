"""Output routes: how theta reaches the ECU, behind one interface with encode and decode.

A route turns (theta, cell, valid, cycle reference) into what the ECU reads, and decodes it back
for everyone who needs to see it (the ECU simulator applying it, ``railcal status`` and
``monitor`` showing it, the recorder and replay attributing it to a cycle, the foreign-sender
check). The daemon only calls :meth:`OutputRoute.deliver`.

- :class:`MessageRoute`: theta in a DBC message. The bench frame ``RC_Theta`` (``route =
  "bench"``) and an ECU's own trim message (``route = "ecu-message"``: any message and signal,
  theta as a factor, a percent trim ``(theta - 1) * 100`` or ``scale * theta + offset``, cell,
  valid and cycle-reference signals only where configured, E2E on or off, J1939 source address).
- the XCP characteristic route lives in :mod:`railcal.xcp` and implements the same interface.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import can
from can.typechecking import CanFilter
from cantools.database.can import Message, Signal

from railcal.codec.dbcload import DbcSet
from railcal.codec.e2e import compute_crc, layout_from_message
from railcal.codec.outputs import FrameEncoder, SlotEncoder, decode_numbers
from railcal.errors import ConfigError

if TYPE_CHECKING:  # typing only: at run time the codec does not import the configuration
    from railcal.config import OutputSection


@dataclass
class ThetaReport:
    """A theta as the ECU receives it (decoded from the route)."""

    theta: float
    cell: int | None
    valid: bool | None
    time: float
    cycle_ref: int | None = None
    """low byte of the ECU cycle counter this theta answers (if the route carries it)"""


class OutputRoute:
    """The interface every route implements.

    :ivar kind: ``"bench"``, ``"ecu-message"`` or ``"xcp"``.
    :ivar target: what is written, for logs, status and the state identity (e.g. ``RC_Theta.Theta``).
    """

    kind = "abstract"
    target = ""
    refused = 0
    """thetas outside the bounds (or NaN) replaced by the neutral value before sending"""

    def encode(self, theta: float, cell: int, valid: bool = True, cycle_ref: int | None = None) -> list[can.Message]:
        raise NotImplementedError

    def deliver(self, theta: float, cell: int, valid: bool, cycle_ref: int | None,
                send: Callable[[can.Message], bool]) -> bool:
        """Bring theta to the ECU; frame routes send through ``send`` (the bus edge). True if delivered."""
        ok = True
        for frame in self.encode(theta, cell, valid, cycle_ref):
            ok = send(frame) and ok
        return ok

    def decode(self, msg: can.Message, t: float | None = None) -> ThetaReport | None:
        """A frame of this route, decoded and checked (length, CRC); None for any other frame."""
        raise NotImplementedError

    def matches(self, msg: can.Message) -> bool:
        """Is this frame one of this route's? (Here: its ID is one of :meth:`sent_ids`.)"""
        return (msg.arbitration_id, msg.is_extended_id) in self.sent_ids()

    def sent_ids(self) -> set[tuple[int, bool]]:
        """(arbitration ID, extended) of the frames this route sends."""
        return set()

    def receive_filters(self) -> list[CanFilter]:
        """python-can ``can_filters`` matching this route's frames (for the ECU side and listeners)."""
        return [{"can_id": fid, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext}
                for fid, ext in sorted(self.sent_ids())]

    def close(self) -> None:
        """Release what the route holds (connections); frame routes hold nothing."""

    def freeze_bits(self) -> int:
        """Freeze reasons of the route itself, ORed into the daemon's (the XCP route's link and read-back)."""
        return 0

    def fault_bits(self) -> int:
        """Fault bits of the route itself, ORed into the daemon's."""
        return 0


@dataclass(frozen=True)
class ThetaForm:
    """How theta is written into the signal: ``signal = scale * theta + offset``."""

    scale: float = 1.0
    offset: float = 0.0

    @classmethod
    def named(cls, form: str, scale: float = 1.0, offset: float = 0.0) -> ThetaForm:
        if form == "factor":
            return cls(1.0, 0.0)
        if form == "percent":
            return cls(100.0, -100.0)  # (theta - 1) * 100
        if form == "scale_offset":
            if scale == 0 or not (math.isfinite(scale) and math.isfinite(offset)):
                raise ConfigError("output.theta_scale must be finite and non-zero")
            return cls(scale, offset)
        raise ConfigError(f"output.theta_form: unknown form {form!r} (factor, percent, scale_offset)")

    def to_signal(self, theta: float) -> float:
        return self.scale * theta + self.offset

    def to_theta(self, value: float) -> float:
        return (value - self.offset) / self.scale


class MessageRoute(OutputRoute):
    """Theta in a DBC message (the bench's ``RC_Theta`` or an ECU's own trim message).

    :param message: the cantools message.
    :param theta_signal: signal receiving theta in ``form``.
    :param bounds: the configured clamp; a theta outside it (or NaN) is never sent: the neutral
        value 1.0 goes out instead, marked invalid where the message has a valid signal.
    :param cell_signal, valid_signal, cycle_ref_signal: optional signals (None: not sent).
    :param e2e: protect with E2E profile 1 (None: if the message has the CRC and counter signals).
    :param source_address: J1939 source address put into the ID's low byte (29-bit IDs only).
    """

    def __init__(self, message: Message, theta_signal: str, bounds: tuple[float, float], *,
                 kind: str = "bench", form: ThetaForm = ThetaForm(), cell_signal: str | None = None,
                 valid_signal: str | None = None, cycle_ref_signal: str | None = None,
                 e2e: bool | None = None, crc_signal: str = "CRC", counter_signal: str = "Counter",
                 data_id: int | None = None, source_address: int | None = None) -> None:
        self.kind = kind
        self.message = message
        names = {s.name for s in message.signals}
        for key, sig in (("theta_signal", theta_signal), ("cell_signal", cell_signal),
                         ("valid_signal", valid_signal), ("cycle_ref_signal", cycle_ref_signal)):
            if sig is not None and sig not in names:
                raise ConfigError(f"output.{key}: signal {sig!r} is not in {message.name} "
                                  f"(signals: {', '.join(sorted(names))})")
        self.theta_signal, self.cell_signal, self.valid_signal = theta_signal, cell_signal, valid_signal
        self.cycle_ref_signal = cycle_ref_signal
        self.form = form
        self.bounds = bounds
        self.target = f"{message.name}.{theta_signal}"
        tsig = message.get_signal_by_name(theta_signal)
        lo, hi = sorted((form.to_signal(bounds[0]), form.to_signal(bounds[1])))
        if (tsig.minimum is not None and lo < tsig.minimum - 1e-9) or \
                (tsig.maximum is not None and hi > tsig.maximum + 1e-9):
            raise ConfigError(f"learning.theta_min/theta_max [{bounds[0]}, {bounds[1]}] give {message.name}."
                              f"{tsig.name} = [{lo:g}, {hi:g}], outside its range [{tsig.minimum}, {tsig.maximum}]")
        self._resolution = abs(tsig.scale) if tsig.scale else 0.0
        self._ref_mask = 0xFF
        if cycle_ref_signal is not None:
            self._ref_mask = (1 << message.get_signal_by_name(cycle_ref_signal).length) - 1
        has_e2e = crc_signal in names and counter_signal in names
        if e2e and not has_e2e:
            raise ConfigError(f"output.e2e: {message.name} has no {crc_signal!r}/{counter_signal!r} signals")
        self.e2e = has_e2e if e2e is None else bool(e2e)
        layout = None
        if self.e2e:
            try:
                layout = layout_from_message(message, crc_signal, counter_signal, data_id)
            except ValueError as exc:
                raise ConfigError(f"output.e2e: {exc}") from None
        self.encoder = FrameEncoder(message, data_id, layout=layout, protect=self.e2e)
        self._layout = layout
        self._slots = tuple(s for s in (theta_signal, cell_signal, valid_signal, cycle_ref_signal) if s is not None)
        self.fast = SlotEncoder.build(message, self._slots, layout if self.e2e else None,
                                      self._samples(tsig, bounds))
        """the per-cycle encoder (None: :attr:`encoder` and a signal dict, for layouts it does not model)"""
        fid = message.frame_id
        if source_address is not None:
            if not message.is_extended_frame:
                raise ConfigError(f"output.source_address: {message.name} is not a 29-bit (J1939) message")
            fid = (fid & ~0xFF) | source_address
        self.frame_id = fid
        self.extended = message.is_extended_frame
        self.source_address = source_address
        self.refused = 0

    def sent_ids(self) -> set[tuple[int, bool]]:
        return {(self.frame_id, self.extended)}

    def _samples(self, tsig: Signal, bounds: tuple[float, float]) -> list[tuple[float, ...]]:
        """Slot value tuples on which the slot encoder must equal the reference encoder."""
        rng = random.Random(0x3A0)
        out = []
        for k in range(40):
            theta = bounds[0] + (bounds[1] - bounds[0]) * (k % 3 / 2 if k < 3 else rng.random())
            vals: list[float] = [self._quantise(self.form.to_signal(theta))]
            if self.cell_signal:
                vals.append(min(k, 255) if k < 3 else rng.randrange(0, 256))
            if self.valid_signal:
                vals.append(k % 2)
            if self.cycle_ref_signal:
                vals.append(rng.randrange(0, self._ref_mask + 1))
            out.append(tuple(vals))
        return out

    def encode(self, theta: float, cell: int, valid: bool = True, cycle_ref: int | None = None) -> list[can.Message]:
        lo, hi = self.bounds
        if not (math.isfinite(theta) and lo <= theta <= hi):
            self.refused += 1
            theta, valid = 1.0, False  # never send a wild theta: nominal injector, marked invalid
        fast = self.fast
        if fast is not None:
            r = self._resolution
            v = self.form.scale * theta + self.form.offset
            vals: list[float] = [round(v / r) * r if r else v]
            if self.cell_signal:
                vals.append(min(max(cell, 0), 255))
            if self.valid_signal:
                vals.append(1 if valid else 0)
            if self.cycle_ref_signal:
                vals.append(0 if cycle_ref is None else cycle_ref & self._ref_mask)
            return [can.Message(arbitration_id=self.frame_id, is_extended_id=self.extended,
                                data=fast.pack(*vals), is_fd=False)]
        values: dict[str, float | int] = {self.theta_signal: self._quantise(self.form.to_signal(theta))}
        if self.cell_signal:
            values[self.cell_signal] = min(max(cell, 0), 255)
        if self.valid_signal:
            values[self.valid_signal] = 1 if valid else 0
        if self.cycle_ref_signal and cycle_ref is not None:
            values[self.cycle_ref_signal] = cycle_ref & self._ref_mask
        msg = self.encoder.encode(values)
        if self.frame_id != msg.arbitration_id:
            msg.arbitration_id = self.frame_id
        return [msg]

    def _quantise(self, v: float) -> float:
        r = self._resolution
        return round(v / r) * r if r else v

    def matches(self, msg: can.Message) -> bool:
        """Is this frame one of this route's (by ID; J1939 by PGN with our source address)?"""
        return msg.arbitration_id == self.frame_id and msg.is_extended_id == self.extended

    def decode(self, msg: can.Message, t: float | None = None) -> ThetaReport | None:
        if not self.matches(msg) or msg.is_error_frame or msg.is_remote_frame:
            return None
        data = bytes(msg.data)
        if len(data) != self.message.length:
            return None
        if self._layout is not None and compute_crc(self._layout, data) != data[self._layout.crc_byte]:
            return None
        try:
            v = decode_numbers(self.message, data)
        except Exception:  # noqa: BLE001 - cantools DecodeError and friends: not a valid frame
            return None
        cell = v.get(self.cell_signal) if self.cell_signal else None
        valid = v.get(self.valid_signal) if self.valid_signal else None
        ref = v.get(self.cycle_ref_signal) if self.cycle_ref_signal else None
        return ThetaReport(self.form.to_theta(float(v[self.theta_signal])), None if cell is None else int(cell),
                           None if valid is None else bool(valid), msg.timestamp if t is None else t,
                           None if ref is None else int(ref))


def build_route(output: OutputSection, dbcs: DbcSet, bounds: tuple[float, float]) -> OutputRoute:
    """The route ``[output]`` describes (``route = "bench"`` or ``"ecu-message"``).

    :raises ConfigError: naming the key (``output.theta_message``, ``output.theta_signal``, ...).
    """
    if output.route == "xcp":
        raise ConfigError("output.route: 'xcp' is built by railcal.xcp (needs the A2L and an XCP link)")
    try:
        msg = dbcs.message(output.theta_message, output.dbc)
    except ConfigError as exc:
        raise ConfigError(f"output.theta_message: {exc}") from None
    return MessageRoute(
        msg, output.theta_signal, bounds, kind=output.route,
        form=ThetaForm.named(output.theta_form, output.theta_scale, output.theta_offset),
        cell_signal=output.cell_signal, valid_signal=output.valid_signal,
        cycle_ref_signal=output.cycle_ref_signal, e2e=output.e2e, crc_signal=output.crc_signal,
        counter_signal=output.counter_signal, data_id=output.data_ids.get(msg.name),
        source_address=output.source_address)
