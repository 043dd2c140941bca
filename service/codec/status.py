"""The status layout railcal reports on the bus: one table of freeze reasons, fault bits and learn
states shared by the daemon, every decoder (``status``, ``monitor``, replay, record) and the docs.

``RC_Status`` (0x3A1) carries the low byte of the freeze and fault masks (bits 0..7, the layout
of the first version); ``RC_Status2`` (0x3A2) carries both as 16-bit fields, a layout version and
the share of answers that reached the ECU before its latch. docs/bench-interface.md documents
every bit; ``tests/unit/test_status_layout.py`` checks that the document and these tables agree.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import can
from cantools.database.can import Message

from railcal.codec.dbcload import DbcSet
from railcal.codec.e2e import compute_crc, layout_from_message
from railcal.codec.outputs import FrameEncoder, decode_numbers
from railcal.errors import ConfigError

LAYOUT_VERSION = 1
"""``RC_Status2.LayoutVersion``: bump when a bit changes meaning."""


class Freeze(enum.IntFlag):
    """Why learning is frozen (``FreezeReason``; bits 0..7 also in ``RC_Status``)."""

    STALE = 1 << 0
    IMPLAUSIBLE = 1 << 1
    NOT_STEADY = 1 << 2
    LAMBDA_NOT_READY = 1 << 3
    RICH_OR_CUT = 1 << 4
    DISABLED = 1 << 5
    BUS = 1 << 6
    DIAGNOSTIC = 1 << 7
    MODEL_REJECTS = 1 << 8
    FOREIGN_SENDER = 1 << 9
    XCP = 1 << 10
    READBACK = 1 << 11
    APPLIED_DIFFERS = 1 << 12
    STATE = 1 << 13

    @staticmethod
    def describe(mask: int) -> list[str]:
        """Names of the set bits, lowest first (unknown bits as ``bit<N>``)."""
        return _names(mask, FREEZE_TABLE)


class Fault(enum.IntFlag):
    """What is wrong (``FaultBits``; bits 0..7 also in ``RC_Status``)."""

    BUS_OFF = 1 << 0
    INPUT_E2E = 1 << 1
    INPUT_TIMEOUT = 1 << 2
    THETA_AT_LIMIT = 1 << 3
    NUMERICAL = 1 << 4
    CONFIG = 1 << 5
    THETA_TX = 1 << 6
    DIAGNOSTIC = 1 << 7
    STATE_SAVE_FAILED = 1 << 8
    FOREIGN_SENDER = 1 << 9
    MODEL_REJECTS = 1 << 10
    XCP_ERROR = 1 << 11
    XCP_READBACK_MISMATCH = 1 << 12
    APPLIED_DIFFERS = 1 << 13

    @staticmethod
    def describe(mask: int) -> list[str]:
        return _names(mask, FAULT_TABLE)


FREEZE_TABLE: dict[int, tuple[str, str]] = {
    Freeze.STALE: ("stale", "an input the model needs is stale or missing, or a cycle was missed"),
    Freeze.IMPLAUSIBLE: ("implausible", "a protected input's E2E state machine is not VALID"),
    Freeze.NOT_STEADY: ("not_steady", "speed or fuel demand not steady, cell change, warm-up or resume"),
    Freeze.LAMBDA_NOT_READY: ("lambda_not_ready", "lambda sensor not ready"),
    Freeze.RICH_OR_CUT: ("rich_or_cut", "rich mixture or fuel cut-off"),
    Freeze.DISABLED: ("disabled", "learning disabled by the bench (LearnEnable)"),
    Freeze.BUS: ("bus", "CAN bus lost; reopening"),
    Freeze.DIAGNOSTIC: ("diagnostic", "implausible correction or O2 offset latched"),
    Freeze.MODEL_REJECTS: ("model_rejects", "the O2 model rejects this cycle's inputs (quantity and value logged)"),
    Freeze.FOREIGN_SENDER: ("foreign_sender", "another node sends frames with railcal's output IDs"),
    Freeze.XCP: ("xcp", "XCP link error (timeout, negative response, disconnected)"),
    Freeze.READBACK: ("readback", "XCP read-back differs from the value written"),
    Freeze.APPLIED_DIFFERS: ("applied_differs", "the theta the ECU applied is unknown or differs from the one sent"),
    Freeze.STATE: ("state", "learned state could not be restored consistently (set aside)"),
}
"""Freeze bit -> (name, meaning). Bits 14 and 15 are reserved."""

FAULT_TABLE: dict[int, tuple[str, str]] = {
    Fault.BUS_OFF: ("bus_off", "CAN bus-off, error passive or lost"),
    Fault.INPUT_E2E: ("input_e2e", "an input's E2E state machine is not VALID"),
    Fault.INPUT_TIMEOUT: ("input_timeout", "an input timed out"),
    Fault.THETA_AT_LIMIT: ("theta_at_limit", "theta at theta_min or theta_max"),
    Fault.NUMERICAL: ("numerical", "a non-finite or out-of-range theta was refused by the encoder"),
    Fault.CONFIG: ("config", "configuration error"),
    Fault.THETA_TX: ("theta_tx", "a theta transmission failed"),
    Fault.DIAGNOSTIC: ("diagnostic", "diagnostic latched: implausible correction or O2 sensor offset"),
    Fault.STATE_SAVE_FAILED: ("state_save_failed", "the last save of the learned state failed"),
    Fault.FOREIGN_SENDER: ("foreign_sender", "a frame with railcal's output ID was sent by another node"),
    Fault.MODEL_REJECTS: ("model_rejects", "the O2 model rejected the last cycle's inputs"),
    Fault.XCP_ERROR: ("xcp_error", "XCP timeout, negative response or disconnect"),
    Fault.XCP_READBACK_MISMATCH: ("xcp_readback_mismatch", "XCP read-back differs from the value written"),
    Fault.APPLIED_DIFFERS: ("applied_differs", "the ECU applied a theta other than the one sent"),
}
"""Fault bit -> (name, meaning). Bits 14 and 15 are reserved."""

LEARN_STATES: dict[int, str] = {0: "init", 1: "learning", 2: "frozen", 3: "fault", 4: "disabled"}
"""``LearnState`` codes."""
LEARN_STATE_CODES = {v: k for k, v in LEARN_STATES.items()}


def _names(mask: int, table: dict[int, tuple[str, str]]) -> list[str]:
    out = []
    for bit in range(16):
        b = 1 << bit
        if mask & b:
            entry = table.get(b)
            out.append(entry[0] if entry else f"bit{bit}")
    return out


def describe_freeze(mask: int) -> list[str]:
    return _names(mask, FREEZE_TABLE)


def describe_faults(mask: int) -> list[str]:
    return _names(mask, FAULT_TABLE)


STATUS_SIGNALS = ("LearnState", "FreezeReason", "FaultBits", "Iteration", "LastError")
"""What the daemon writes into ``output.status_message``."""
STATUS2_SIGNALS = ("LayoutVersion", "FreezeReason", "FaultBits", "OnTimeShare")
"""What the daemon writes into ``output.status2_message``."""
ON_TIME_UNKNOWN = 255
"""``RC_Status2.OnTimeShare`` when the share of answers on time is not measured."""


@dataclass(slots=True)
class StatusValues:
    """One status report of the daemon (what both status frames carry)."""

    learn_state: str
    freeze: int
    faults: int
    iteration: int
    last_error: float | None
    on_time_share: float | None = None
    """share of answers that reached the ECU before its latch, 0..1 (None: not measured)"""


@dataclass
class StatusReport:
    """The daemon's status as a listener decoded it from ``RC_Status`` (and ``RC_Status2``)."""

    learn_state: str
    freeze_reason: int
    fault_bits: int
    iteration: int
    last_error: float
    time: float
    wide: bool = False
    """True when freeze/fault come from ``RC_Status2`` (16 bits), False: the low byte only"""
    on_time_share: float | None = None

    @property
    def freeze(self) -> list[str]:
        return describe_freeze(self.freeze_reason)

    @property
    def faults(self) -> list[str]:
        return describe_faults(self.fault_bits)

    def as_dict(self) -> dict[str, Any]:
        return {"learn_state": self.learn_state, "freeze_reason": self.freeze_reason, "freeze": self.freeze,
                "fault_bits": self.fault_bits, "faults": self.faults, "iteration": self.iteration,
                "last_error": self.last_error, "on_time_share": self.on_time_share,
                "status_layout": "RC_Status2" if self.wide else "RC_Status"}


class _Checked:
    """A status message as a listener sees it: length and E2E CRC checked, then decoded."""

    def __init__(self, message: Message, data_id: int | None) -> None:
        self.message = message
        self.layout = layout_from_message(message, data_id=data_id) if message.frame_id <= 0xFFFF else None

    def decode(self, msg: can.Message) -> dict[str, float] | None:
        data = bytes(msg.data)
        if len(data) != self.message.length:
            return None
        if self.layout is not None and compute_crc(self.layout, data) != data[self.layout.crc_byte]:
            return None
        try:
            return decode_numbers(self.message, data)
        except Exception:  # noqa: BLE001 - cantools DecodeError and friends: not a valid frame
            return None


class StatusCodec:
    """Encode (daemon) and decode (tools) the status frames of ``[output]``.

    :param status_message: the 8-bit layout message (``RC_Status``) or None.
    :param status2_message: the 16-bit layout message (``RC_Status2``) or None.
    :param data_ids: E2E data ID per message name (default: the DBC attribute or frame ID).
    """

    def __init__(self, dbcs: DbcSet, status_message: str | None, status2_message: str | None,
                 data_ids: dict[str, int] | None = None) -> None:
        ids = data_ids or {}
        self.enc1 = self.enc2 = None
        self._dec: dict[tuple[int, bool], tuple[str, _Checked]] = {}
        for key, name, needed in (("status", status_message, STATUS_SIGNALS),
                                  ("status2", status2_message, STATUS2_SIGNALS)):
            if not name:
                continue
            try:
                msg = dbcs.message(name)
            except ConfigError as exc:
                raise ConfigError(f"output.{key}_message: {exc}") from None
            have = {s.name for s in msg.signals}
            missing = [n for n in needed if n not in have]
            if missing:
                raise ConfigError(f"output.{key}_message: {msg.name} lacks the signals {', '.join(missing)} "
                                  f"(railcal writes {', '.join(needed)})")
            enc = FrameEncoder(msg, ids.get(msg.name))
            if key == "status":
                self.enc1 = enc
            else:
                self.enc2 = enc
            self._dec[(msg.frame_id, msg.is_extended_frame)] = (key, _Checked(msg, ids.get(msg.name)))
        self.report: StatusReport | None = None
        self.frames = {"status": 0, "status2": 0}
        self.bad_frames = 0

    @property
    def ids(self) -> set[tuple[int, bool]]:
        """(arbitration ID, extended) of every status frame railcal sends."""
        return set(self._dec)

    # -- daemon side -------------------------------------------------------------------------------
    def encode(self, v: StatusValues) -> list[can.Message]:
        """The status frames for ``v`` (values clamped to their fields)."""
        err = v.last_error
        err = 0.0 if err is None or not math.isfinite(err) else max(min(err, 0.32767), -0.32768)
        code = LEARN_STATE_CODES[v.learn_state]
        out = []
        if self.enc1 is not None:
            out.append(self.enc1.encode({"LearnState": code, "FreezeReason": v.freeze & 0xFF,
                                         "FaultBits": v.faults & 0xFF, "Iteration": v.iteration % 65536,
                                         "LastError": round(err, 5)}))
        if self.enc2 is not None:
            share = ON_TIME_UNKNOWN if v.on_time_share is None or not math.isfinite(v.on_time_share) \
                else int(round(min(max(v.on_time_share, 0.0), 1.0) * 100))
            out.append(self.enc2.encode({"LayoutVersion": LAYOUT_VERSION, "FreezeReason": v.freeze & 0xFFFF,
                                         "FaultBits": v.faults & 0xFFFF, "OnTimeShare": share}))
        return out

    # -- listener side -----------------------------------------------------------------------------
    def kind(self, msg: can.Message) -> str | None:
        hit = self._dec.get((msg.arbitration_id, msg.is_extended_id))
        return hit[0] if hit else None

    def decode(self, msg: can.Message, t: float | None = None) -> StatusReport | None:
        """Take one frame; returns the merged report if it was a valid status frame, else None.

        ``RC_Status2`` widens the freeze/fault masks of the report; ``RC_Status`` alone gives the
        low byte (its high byte is kept from an ``RC_Status2`` seen before)."""
        hit = self._dec.get((msg.arbitration_id, msg.is_extended_id))
        if hit is None or msg.is_error_frame or msg.is_remote_frame:
            return None
        key, chk = hit
        v = chk.decode(msg)
        if v is None:
            self.bad_frames += 1
            return None
        t = msg.timestamp if t is None else t
        self.frames[key] += 1
        r = self.report
        if key == "status":
            code = int(v.get("LearnState", -1))
            freeze, faults = int(v.get("FreezeReason", 0)), int(v.get("FaultBits", 0))
            wide = r is not None and r.wide and t - r.time < 1.0
            if r is not None and wide:
                freeze |= r.freeze_reason & 0xFF00
                faults |= r.fault_bits & 0xFF00
            self.report = StatusReport(LEARN_STATES.get(code, f"code_{code}"), freeze, faults,
                                       int(v.get("Iteration", 0)), float(v.get("LastError", math.nan)), t, wide,
                                       r.on_time_share if r is not None else None)
        else:
            share = int(v.get("OnTimeShare", ON_TIME_UNKNOWN))
            on_time = None if share > 100 else share / 100.0
            if r is None:
                self.report = StatusReport("init", int(v["FreezeReason"]), int(v["FaultBits"]), 0, math.nan, t,
                                           True, on_time)
            else:
                r.freeze_reason, r.fault_bits, r.wide, r.on_time_share = \
                    int(v["FreezeReason"]), int(v["FaultBits"]), True, on_time
                r.time = max(r.time, t)
        return self.report


DOC_BEGIN = "<!-- status-bits: generated from railcal.codec.status, do not edit by hand -->"
DOC_END = "<!-- /status-bits -->"


def markdown_bit_table() -> str:
    """The freeze/fault bit table of docs/bench-interface.md (between ``DOC_BEGIN`` and ``DOC_END``)."""
    lines = [DOC_BEGIN, "", "| Bit | `FreezeReason` | meaning | `FaultBits` | meaning |", "|---|---|---|---|---|"]
    for bit in range(16):
        f = FREEZE_TABLE.get(1 << bit, ("reserved", ""))
        g = FAULT_TABLE.get(1 << bit, ("reserved", ""))
        lines.append(f"| {bit} | `{f[0]}` | {f[1]} | `{g[0]}` | {g[1]} |")
    lines += ["", "Bits 0..7 are carried by `RC_Status` and `RC_Status2`, bits 8..15 by `RC_Status2` only.", "",
              DOC_END]
    return "\n".join(lines)
