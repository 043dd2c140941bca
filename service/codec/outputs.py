"""Encode the frames railcal writes (theta, status) with strict range checks and E2E protection."""

from __future__ import annotations

import math

import can
from cantools.database.can import Message

from railcal.codec.dbcload import DbcSet
from railcal.codec.e2e import E2EProtector, layout_from_message
from railcal.config import OutputSection
from railcal.errors import ConfigError


class FrameEncoder:
    """One output message: cantools strict encode, then E2E counter and CRC if the message has them."""

    def __init__(self, message: Message, data_id: int | None = None) -> None:
        self.message = message
        layout = layout_from_message(message, data_id=data_id)
        self.protector = E2EProtector(layout) if layout else None
        self._defaults = {s.name: 0 for s in message.signals}
        self.sent = 0

    def encode(self, values: dict[str, float | int]) -> can.Message:
        data = dict(self._defaults)
        data.update(values)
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
