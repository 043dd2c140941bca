"""AUTOSAR E2E Profile 1 (CRC-8 + 4-bit alive counter) for classic CAN frames.

Why: railcal writes an injection correction (theta) into an ECU. A corrupted,
stale, repeated or misrouted frame must never be taken for a fresh, valid one,
in either direction. AUTOSAR E2E Profile 1 is what production ECUs use for
this on CAN, so the bench ECU can check our RC_Theta frames with its own stack
and we can check its frames the same way.

Profile 1 as implemented here (data-ID mode BOTH):

* CRC-8, polynomial 0x1D (SAE J1850), start value 0x00, final XOR 0x00, no
  reflection -- i.e. the *raw* J1850 register; ``crccheck.crc.Crc8SaeJ1850``
  uses start/XOR 0xFF and is therefore NOT the right one.  (AUTOSAR gets the
  same result by calling ``Crc_CalculateCRC8`` with start value 0xFF,
  ``IsFirstCall = FALSE`` and XOR-ing the result with 0xFF.)
* The CRC covers the data-ID low byte, then the data-ID high byte, then every
  payload byte of the protected length except the CRC byte itself.
* Alive counter in a nibble-aligned 4-bit field, 0..14 then wraps to 0;
  the value 15 is invalid.

Reference vector (AUTOSAR PRS E2E protocol, Profile 1 example): data ID
0x0123, CRC in byte 0, counter in bits 8..11, all other bytes 0x00 ->
counter 0 gives CRC 0xCC, counter 1 gives CRC 0x91.

Only stdlib and ``crccheck`` are used; cantools ``Message`` objects are only
read (duck-typed) by :func:`layout_from_message`.
"""

from __future__ import annotations

import enum
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from crccheck.crc import Crc8Base

if TYPE_CHECKING:  # pragma: no cover - typing only, keeps the module cantools-free
    from cantools.database.can import Message

__all__ = [
    "COUNTER_MAX",
    "COUNTER_INVALID",
    "DATA_ID_ATTRIBUTE",
    "Crc8E2EP1",
    "crc8_e2e_p1",
    "E2ELayout",
    "E2EStatus",
    "E2EProtector",
    "E2ECounts",
    "E2EChecker",
    "E2ESMState",
    "E2EStateMachine",
    "layout_from_message",
    "read_counter",
    "read_crc",
    "compute_crc",
]

#: Highest valid alive-counter value; the counter wraps 14 -> 0.
COUNTER_MAX = 14
#: Counter value that must never be sent (Profile 1 reserves it).
COUNTER_INVALID = 15
#: Modulus of the counter sequence (0..14).
_COUNTER_MODULO = COUNTER_MAX + 1
#: Name of the DBC message attribute (BA_DEF_ BO_) holding the 16-bit data ID.
DATA_ID_ATTRIBUTE = "E2EDataID"


class Crc8E2EP1(Crc8Base):  # type: ignore[misc]  # crccheck ships no types: its base class is Any
    """CRC-8 as used by E2E Profile 1: poly 0x1D, init 0x00, xorout 0x00.

    Same parameters as the catalogue entry CRC-8/GSM-A (check value 0x37 for
    b"123456789").
    """

    _names = ("CRC-8/AUTOSAR-E2E-P01",)
    _width = 8
    _poly = 0x1D
    _initvalue = 0x00
    _reflect_input = False
    _reflect_output = False
    _xor_output = 0x00
    _check_result = 0x37


def crc8_e2e_p1(data_id: int, data: bytes | bytearray | Iterable[int]) -> int:
    """E2E Profile 1 CRC (data-ID mode BOTH).

    ``data`` are the protected payload bytes *without* the CRC byte, in frame
    order. The CRC is computed over ``data_id & 0xFF``, ``data_id >> 8``, then
    ``data``.
    """
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"E2E data ID must be a 16-bit value, got {data_id!r}")
    t = _TABLE
    crc = t[data_id & 0xFF]
    crc = t[crc ^ (data_id >> 8)]
    for b in data:
        crc = t[crc ^ b]
    return crc


# Byte-wise lookup table built from crccheck's own definition (CRC-8 without reflection, init 0,
# xorout 0: the register after one byte b from 0 is calc([b])); ~15x faster than bitwise, same result.
_TABLE: tuple[int, ...] = tuple(Crc8E2EP1.calc(bytes((b,))) for b in range(256))


@dataclass(frozen=True, slots=True)
class E2ELayout:
    """Where Profile 1 puts CRC and counter in one frame.

    Attributes:
        data_id: 16-bit data ID (railcal.dbc uses data ID == frame ID).
        crc_byte: index of the 8-bit CRC byte (Profile 1: byte aligned).
        counter_bit: LSB position of the 4-bit counter, bit ``i`` of byte ``b``
            is ``8*b + i`` (Profile 1: multiple of 4).
        counter_length: counter width in bits; Profile 1 fixes it at 4.
        length: protected data length in bytes (the DLC, 8 on classic CAN).
    """

    data_id: int
    crc_byte: int = 0
    counter_bit: int = 8
    counter_length: int = 4
    length: int = 8

    def __post_init__(self) -> None:
        if not 0 <= self.data_id <= 0xFFFF:
            raise ValueError(f"data_id must be 16-bit, got {self.data_id!r}")
        if not 2 <= self.length <= 64:
            raise ValueError(f"length must be 2..64 bytes, got {self.length!r}")
        if self.counter_length != 4:
            raise ValueError("E2E Profile 1 uses a 4-bit counter")
        if not 0 <= self.crc_byte < self.length:
            raise ValueError(f"crc_byte {self.crc_byte} outside the {self.length}-byte frame")
        if self.counter_bit % 4 or not 0 <= self.counter_bit < 8 * self.length:
            raise ValueError(f"counter_bit {self.counter_bit} must be nibble aligned inside the frame")
        if self.counter_bit // 8 == self.crc_byte:
            raise ValueError("counter and CRC must not share a byte")

    @property
    def counter_byte(self) -> int:
        """Index of the byte holding the counter."""
        return self.counter_bit // 8

    @property
    def counter_shift(self) -> int:
        """Shift of the counter nibble inside its byte (0 or 4)."""
        return self.counter_bit % 8


def read_counter(layout: E2ELayout, payload: bytes | bytearray) -> int:
    """Alive counter (0..15) as found in ``payload``."""
    return (payload[layout.counter_byte] >> layout.counter_shift) & 0x0F


def read_crc(layout: E2ELayout, payload: bytes | bytearray) -> int:
    """CRC byte as found in ``payload``."""
    return payload[layout.crc_byte]


def compute_crc(layout: E2ELayout, payload: bytes | bytearray) -> int:
    """Profile 1 CRC of ``payload[:layout.length]``, skipping the CRC byte."""
    if len(payload) < layout.length:
        raise ValueError(f"payload has {len(payload)} bytes, layout needs {layout.length}")
    covered = bytes(payload[: layout.crc_byte]) + bytes(payload[layout.crc_byte + 1 : layout.length])
    return crc8_e2e_p1(layout.data_id, covered)


class E2EStatus(enum.Enum):
    """Result of one :meth:`E2EChecker.check` (AUTOSAR E2E_P01CheckStatusType).

    OK: CRC good, counter advanced by exactly 1 (or first frame after reset).
    REPEATED: CRC good, same counter as the last accepted frame.
    OK_SOME_LOST: CRC good, counter advanced by 2..max_delta (frames lost).
    WRONG_SEQUENCE: CRC good, counter jumped too far, or counter is 15.
    WRONG_CRC: CRC mismatch or frame too short.
    NO_NEW_DATA: no frame received since the previous check.
    """

    OK = "OK"
    REPEATED = "REPEATED"
    OK_SOME_LOST = "OK_SOME_LOST"
    WRONG_SEQUENCE = "WRONG_SEQUENCE"
    WRONG_CRC = "WRONG_CRC"
    NO_NEW_DATA = "NO_NEW_DATA"

    @property
    def is_ok(self) -> bool:
        """True for statuses whose data may be used (OK, OK_SOME_LOST)."""
        return self in (E2EStatus.OK, E2EStatus.OK_SOME_LOST)


@dataclass(frozen=True, slots=True)
class E2ECounts:
    """Running totals of a receiver's E2E checks (every :meth:`E2EChecker.check` and every
    :meth:`E2EChecker.accept_next` since construction; :meth:`E2EChecker.reset` keeps them).

    :param lost: counter slots without a valid frame, summed over every check that advanced the
        counter (OK_SOME_LOST and the resynchronising WRONG_SEQUENCE): frames dropped on the way or
        received corrupted (a WRONG_CRC frame's slot shows up as lost at the next valid frame). A
        4-bit counter wraps every 15 frames, so a run of 14 lost frames of one message looks like a
        repeat and 15 like none; runs of up to 13 are counted exactly.
    :param repeated: REPEATED results (the same counter as the last accepted frame).
    :param wrong_sequence: WRONG_SEQUENCE results (a step beyond the allowed delta, or counter 15).
    :param wrong_crc: WRONG_CRC results (CRC mismatch or frame shorter than the layout).
    """

    lost: int = 0
    repeated: int = 0
    wrong_sequence: int = 0
    wrong_crc: int = 0

    def __add__(self, other: E2ECounts) -> E2ECounts:
        if not isinstance(other, E2ECounts):
            return NotImplemented
        return E2ECounts(self.lost + other.lost, self.repeated + other.repeated,
                         self.wrong_sequence + other.wrong_sequence, self.wrong_crc + other.wrong_crc)

    def as_dict(self) -> dict[str, int]:
        """The four totals by name (for JSON summaries)."""
        return {"lost": self.lost, "repeated": self.repeated, "wrong_sequence": self.wrong_sequence,
                "wrong_crc": self.wrong_crc}


class E2EProtector:
    """Sender side: writes counter and CRC into outgoing payloads.

    One instance per transmitted message; the counter starts at
    ``initial_counter`` and advances 0..14, 0, ... with every :meth:`protect`.
    """

    def __init__(self, layout: E2ELayout, initial_counter: int = 0) -> None:
        if not 0 <= initial_counter <= COUNTER_MAX:
            raise ValueError(f"initial_counter must be 0..{COUNTER_MAX}")
        self.layout = layout
        self._counter = initial_counter

    @property
    def counter(self) -> int:
        """Counter value the next :meth:`protect` call will write."""
        return self._counter

    def protect(self, payload: bytes | bytearray) -> bytes:
        """Write counter and CRC, advance the counter, return the frame bytes.

        A ``bytearray`` argument is also updated in place; ``bytes`` is copied.
        Bits sharing the counter byte (the other nibble) are preserved. Bytes
        past ``layout.length`` are left as they are and not CRC-protected.
        """
        layout = self.layout
        buf = payload if isinstance(payload, bytearray) else bytearray(payload)
        if len(buf) < layout.length:
            raise ValueError(f"payload has {len(buf)} bytes, layout needs {layout.length}")
        mask = 0x0F << layout.counter_shift
        idx = layout.counter_byte
        buf[idx] = (buf[idx] & ~mask & 0xFF) | (self._counter << layout.counter_shift)
        buf[layout.crc_byte] = compute_crc(layout, buf)
        self._counter = (self._counter + 1) % _COUNTER_MODULO
        return bytes(buf)


class E2EChecker:
    """Receiver side: classifies each received payload (E2E_P01Check).

    Args:
        layout: frame layout and data ID.
        max_delta_counter: largest counter step between two consecutive
            receptions still accepted (1 = no loss tolerated, default 2 = one
            lost frame tolerated). As in AUTOSAR, the accepted step grows by
            one for every check that did not yield new valid data
            (NO_NEW_DATA, REPEATED, WRONG_CRC), capped at 14, and is reset on
            OK / OK_SOME_LOST. (AUTOSAR's MaxDeltaCounterInit equals
            ``max_delta_counter - 1``.)

    The first valid frame after construction or :meth:`reset` is accepted as
    OK and synchronises the counter. After WRONG_SEQUENCE the checker
    resynchronises to the received counter (as Profiles 4+ do), so a restarted
    sender costs one WRONG_SEQUENCE; trust is decided by
    :class:`E2EStateMachine`.

    The checker keeps running totals over every check (:attr:`counts`);
    :attr:`lost_frames` and :attr:`last_status` describe the last check only.
    A receiver that has verified the CRC itself may call :meth:`accept_next`
    first and :meth:`check` only when it returns False (the fast path of
    ``railcal.codec.inputs``); the totals are the same as with :meth:`check`
    on every frame.
    """

    def __init__(self, layout: E2ELayout, max_delta_counter: int = 2) -> None:
        if not 1 <= max_delta_counter <= COUNTER_MAX:
            raise ValueError(f"max_delta_counter must be 1..{COUNTER_MAX}")
        self.layout = layout
        self.max_delta_counter = max_delta_counter
        self._last_counter: int | None = None
        self._allowed_delta = max_delta_counter
        self.lost_frames = 0
        """frames missing before the last checked frame (its counter step - 1), 0 unless the last
        check advanced the counter by more than one"""
        self.last_status: E2EStatus | None = None
        self._lost_total = 0
        self._repeated_total = 0
        self._wrong_sequence_total = 0
        self._wrong_crc_total = 0

    @property
    def last_counter(self) -> int | None:
        """Counter of the last accepted frame, None before synchronisation."""
        return self._last_counter

    @property
    def counts(self) -> E2ECounts:
        """Totals over every check since construction (see :class:`E2ECounts`)."""
        return E2ECounts(self._lost_total, self._repeated_total, self._wrong_sequence_total,
                         self._wrong_crc_total)

    def reset(self) -> None:
        """Forget the counter history; the next valid frame resynchronises. The totals of
        :attr:`counts` are kept (a gap across a reset is not counted: nothing is known of it)."""
        self._last_counter = None
        self._allowed_delta = self.max_delta_counter
        self.lost_frames = 0
        self.last_status = None

    def _grow(self) -> None:
        self._allowed_delta = min(self._allowed_delta + 1, COUNTER_MAX)

    def accept_next(self, counter: int) -> bool:
        """Fast path for a frame whose CRC the caller has already verified.

        When ``counter`` is exactly the last accepted counter + 1 (mod 15), records the frame as
        :meth:`check` would (status OK, no frame lost, allowed delta back to ``max_delta_counter``)
        and returns True. Otherwise changes nothing and returns False: the caller must then pass the
        payload to :meth:`check`. An in-sequence frame adds nothing to :attr:`counts`, so the totals
        are those of :meth:`check` on every frame.

        :param counter: the frame's alive counter (0..15) as read from the payload.
        """
        last = self._last_counter
        if last is None or counter > COUNTER_MAX or (counter - last) % _COUNTER_MODULO != 1:
            return False
        self._last_counter = counter
        self._allowed_delta = self.max_delta_counter
        self.lost_frames = 0
        self.last_status = _OK
        return True

    def check(self, payload: bytes | bytearray | None) -> E2EStatus:
        """Check one received payload; pass ``None`` when no frame arrived
        within the expected cycle (gives NO_NEW_DATA)."""
        self.lost_frames = 0
        status = self._check(payload)
        self.last_status = status
        return status

    def _check(self, payload: bytes | bytearray | None) -> E2EStatus:
        layout = self.layout
        if payload is None:
            self._grow()
            return E2EStatus.NO_NEW_DATA
        if len(payload) < layout.length or compute_crc(layout, payload) != read_crc(layout, payload):
            self._grow()
            self._wrong_crc_total += 1
            return E2EStatus.WRONG_CRC
        counter = read_counter(layout, payload)
        if counter > COUNTER_MAX:
            self._wrong_sequence_total += 1
            return E2EStatus.WRONG_SEQUENCE
        if self._last_counter is None:
            self._accept(counter, lost=0)
            return E2EStatus.OK
        delta = (counter - self._last_counter) % _COUNTER_MODULO
        if delta == 0:
            self._grow()
            self._repeated_total += 1
            return E2EStatus.REPEATED
        if delta == 1:
            self._accept(counter, lost=0)
            return E2EStatus.OK
        in_window = delta <= self._allowed_delta
        self._accept(counter, lost=delta - 1)  # beyond the window too: resynchronise (class docstring)
        if in_window:
            return E2EStatus.OK_SOME_LOST
        self._wrong_sequence_total += 1
        return E2EStatus.WRONG_SEQUENCE

    def _accept(self, counter: int, lost: int) -> None:
        self._last_counter = counter
        self._allowed_delta = self.max_delta_counter
        self.lost_frames = lost
        self._lost_total += lost


_OK = E2EStatus.OK


class E2ESMState(enum.Enum):
    """States of the AUTOSAR E2E state machine (E2E_SMStateType)."""

    NODATA = "NODATA"
    INIT = "INIT"
    VALID = "VALID"
    INVALID = "INVALID"


class E2EStateMachine:
    """Windowed trust decision over checker statuses (AUTOSAR E2E_SMCheck).

    The last ``window_size`` statuses are kept; OK and OK_SOME_LOST count as
    OK, WRONG_CRC (and, by default, WRONG_SEQUENCE) count as errors, REPEATED
    and NO_NEW_DATA count as neither (so a silent sender loses VALID because
    its OK count falls below ``min_ok_state_valid``).

    Transitions, evaluated after adding the new status to the window:

    * NODATA -> INIT on the first status that is neither WRONG_CRC nor
      NO_NEW_DATA;
    * INIT -> VALID when errors <= max_error_state_init and
      OKs >= min_ok_state_init; INIT -> INVALID when
      errors > max_error_state_init;
    * VALID -> INVALID unless errors <= max_error_state_valid and
      OKs >= min_ok_state_valid;
    * INVALID -> VALID when errors <= max_error_state_invalid and
      OKs >= min_ok_state_invalid.

    Defaults (window 5): VALID after 3 OK frames with no error; VALID is lost
    after more than 2 errors or fewer than 2 OKs in the last 5 checks; from
    INVALID back to VALID needs 3 OKs and no error left in the window.

    ``wrong_sequence_is_error=False`` gives the plain AUTOSAR counting (only
    E2E_P_ERROR = WRONG_CRC counts as error); the default is stricter because
    a sequence jump on a theta write path may be replayed data.
    ``clear_to_invalid=True`` empties the window on entering INVALID
    (AUTOSAR ClearToInvalid).

    :meth:`ok_fast` is ``update(E2EStatus.OK)`` for the common case (VALID with
    a window of nothing but OK statuses) without re-counting the window.
    """

    def __init__(
        self,
        *,
        window_size: int = 5,
        min_ok_state_init: int = 3,
        max_error_state_init: int = 0,
        min_ok_state_valid: int = 2,
        max_error_state_valid: int = 2,
        min_ok_state_invalid: int = 3,
        max_error_state_invalid: int = 0,
        wrong_sequence_is_error: bool = True,
        clear_to_invalid: bool = False,
    ) -> None:
        if window_size < 1:
            raise ValueError("window_size must be >= 1")
        for name, value in (
            ("min_ok_state_init", min_ok_state_init),
            ("min_ok_state_valid", min_ok_state_valid),
            ("min_ok_state_invalid", min_ok_state_invalid),
        ):
            if not 1 <= value <= window_size:
                raise ValueError(f"{name} must be 1..window_size ({window_size}), got {value}")
        for name, value in (
            ("max_error_state_init", max_error_state_init),
            ("max_error_state_valid", max_error_state_valid),
            ("max_error_state_invalid", max_error_state_invalid),
        ):
            if not 0 <= value < window_size:
                raise ValueError(f"{name} must be 0..window_size-1 ({window_size - 1}), got {value}")
        self.window_size = window_size
        self.min_ok_state_init = min_ok_state_init
        self.max_error_state_init = max_error_state_init
        self.min_ok_state_valid = min_ok_state_valid
        self.max_error_state_valid = max_error_state_valid
        self.min_ok_state_invalid = min_ok_state_invalid
        self.max_error_state_invalid = max_error_state_invalid
        self.clear_to_invalid = clear_to_invalid
        self._errors = frozenset(
            {E2EStatus.WRONG_CRC, E2EStatus.WRONG_SEQUENCE}
            if wrong_sequence_is_error
            else {E2EStatus.WRONG_CRC}
        )
        self._window: deque[E2EStatus] = deque(maxlen=window_size)
        self._state = E2ESMState.NODATA
        self._ok_run = 0  # trailing OK / OK_SOME_LOST statuses in the window

    @property
    def state(self) -> E2ESMState:
        return self._state

    @property
    def trusted(self) -> bool:
        """True when data from this message may be used (state VALID)."""
        return self._state is E2ESMState.VALID

    @property
    def ok_count(self) -> int:
        return sum(1 for s in self._window if s.is_ok)

    @property
    def error_count(self) -> int:
        return sum(1 for s in self._window if s in self._errors)

    def reset(self) -> None:
        """Back to NODATA with an empty window (E2E_SMCheckInit)."""
        self._window.clear()
        self._state = E2ESMState.NODATA
        self._ok_run = 0

    def ok_fast(self) -> bool:
        """Feed one OK status (a frame the checker accepted in sequence); True if the state is
        VALID afterwards. Same result and same window as ``update(E2EStatus.OK) is VALID``; when
        the machine is VALID and every status in the window is OK or OK_SOME_LOST (another OK
        cannot change the state) it only appends, otherwise it calls :meth:`update`."""
        if self._state is _VALID and self._ok_run >= self.window_size:
            self._window.append(_OK)
            return True
        return self.update(_OK) is _VALID

    def update(self, status: E2EStatus) -> E2ESMState:
        """Feed one checker status, return the new state."""
        state = self._state
        if state is E2ESMState.NODATA:
            if status is not E2EStatus.WRONG_CRC and status is not E2EStatus.NO_NEW_DATA:
                self._window.append(status)
                self._ok_run = 1 if status.is_ok else 0
                self._state = E2ESMState.INIT
            return self._state

        self._window.append(status)
        self._ok_run = self._ok_run + 1 if status.is_ok else 0
        ok, err = self.ok_count, self.error_count
        if state is E2ESMState.INIT:
            if err <= self.max_error_state_init and ok >= self.min_ok_state_init:
                self._state = E2ESMState.VALID
            elif err > self.max_error_state_init:
                self._to_invalid()
        elif state is E2ESMState.VALID:
            if not (err <= self.max_error_state_valid and ok >= self.min_ok_state_valid):
                self._to_invalid()
        else:  # INVALID
            if err <= self.max_error_state_invalid and ok >= self.min_ok_state_invalid:
                self._state = E2ESMState.VALID
        return self._state

    def _to_invalid(self) -> None:
        self._state = E2ESMState.INVALID
        if self.clear_to_invalid:
            self._window.clear()
            self._ok_run = 0


_VALID = E2ESMState.VALID


def _signal_lsb_in_byte(signal: Any) -> tuple[int, int] | None:
    """(byte index, LSB bit inside byte) of a signal lying within one byte,
    for either byte order; None if it spans bytes."""
    length = signal.length
    start = signal.start
    if signal.byte_order == "little_endian":
        lsb = start
        if lsb % 8 + length > 8:
            return None
        return lsb // 8, lsb % 8
    # Motorola: cantools' start is the MSB in DBC "sawtooth" numbering.
    msb_in_byte = start % 8
    if msb_in_byte - (length - 1) < 0:
        return None
    return start // 8, msb_in_byte - (length - 1)


def layout_from_message(
    msg: Message,
    crc_signal: str = "CRC",
    counter_signal: str = "Counter",
    data_id: int | None = None,
) -> E2ELayout | None:
    """Derive the Profile 1 layout of a cantools message.

    Returns None when the message has no ``crc_signal`` or no
    ``counter_signal`` (message not E2E protected). Raises ValueError when the
    signals exist but do not fit Profile 1 (CRC not an unsigned byte-aligned
    8-bit signal, counter not an unsigned nibble-aligned 4-bit signal, or
    either one multiplexed).

    The data ID is, in order: the ``data_id`` argument, the DBC message
    attribute ``E2EDataID``, the frame ID if it fits in 16 bits.
    """
    signals = {s.name: s for s in msg.signals}
    crc = signals.get(crc_signal)
    counter = signals.get(counter_signal)
    if crc is None or counter is None:
        return None

    name = msg.name
    for sig in (crc, counter):
        if getattr(sig, "multiplexer_ids", None):
            raise ValueError(f"{name}.{sig.name}: E2E signals must not be multiplexed")
        if sig.is_signed or sig.scale != 1 or sig.offset != 0:
            raise ValueError(f"{name}.{sig.name}: E2E signals must be raw unsigned integers")
    if crc.length != 8:
        raise ValueError(f"{name}.{crc.name}: CRC must be 8 bits, is {crc.length}")
    crc_pos = _signal_lsb_in_byte(crc)
    if crc_pos is None or crc_pos[1] != 0:
        raise ValueError(f"{name}.{crc.name}: CRC must be byte aligned")
    if counter.length != 4:
        raise ValueError(f"{name}.{counter.name}: counter must be 4 bits, is {counter.length}")
    cnt_pos = _signal_lsb_in_byte(counter)
    if cnt_pos is None or cnt_pos[1] not in (0, 4):
        raise ValueError(f"{name}.{counter.name}: counter must be nibble aligned")

    if data_id is None:
        dbc = getattr(msg, "dbc", None)
        attrs = getattr(dbc, "attributes", None) or {}
        attr = attrs.get(DATA_ID_ATTRIBUTE)
        if attr is not None and attr.value is not None:
            data_id = int(attr.value)
        elif msg.frame_id <= 0xFFFF:
            data_id = msg.frame_id
        else:
            raise ValueError(
                f"{name}: frame ID 0x{msg.frame_id:X} does not fit a 16-bit data ID; "
                f"pass data_id or set the {DATA_ID_ATTRIBUTE} attribute"
            )

    return E2ELayout(
        data_id=data_id,
        crc_byte=crc_pos[0],
        counter_bit=cnt_pos[0] * 8 + cnt_pos[1],
        counter_length=4,
        length=msg.length,
    )
