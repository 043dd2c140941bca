"""Cycle assembly: asynchronous frames -> one sample per engine cycle.

A cycle closes when the ECU's cycle counter changes (``source = "counter"``) or, without a
counter, when 120/N_e seconds have passed since the last boundary (``source = "speed"``). The
sample holds the latest accepted value of every input and its age at the close.

The cycle counter is checked for plausibility: it wraps at ``wrap`` (65536 for a 16-bit counter,
256 for an 8-bit one) and may only step forward by 1..``max_jump`` (the skipped values are missed
cycles). A value outside ``0..wrap-1``, a backward step or a larger jump closes no cycle and is
counted; only when the new sequence persists (``resync_frames`` consecutive counter frames
consistent with it, e.g. a restarted ECU) does the assembler resynchronise to it: one sample marked
``resync`` with ``missed_cycles = 1`` (the cycles really missed are unknown; the learner's
iteration alignment is broken either way), instead of thousands of missed cycles or a cycle per
forged value.
"""

from __future__ import annotations

from dataclasses import dataclass

from railcal.errors import ConfigError
from railcal.numerics.timebase import cycle_time_s

DEFAULT_MAX_JUMP = 64
"""Largest forward counter step taken as missed cycles (capped below half the wrap)."""
RESYNC_FRAMES = 3
"""Consecutive counter frames of a new sequence after which the assembler resynchronises."""


@dataclass(slots=True)
class CycleSample:
    """The inputs of one engine cycle (SI)."""

    index: int
    """railcal's running cycle number (0, 1, 2, ...)"""
    time: float
    """time of the boundary, s (frame timestamp base)"""
    values: dict[str, float]
    """latest accepted value of each input, SI (fixed values included)"""
    ages: dict[str, float]
    """age of each mapped input at the boundary, s (missing: never received)"""
    stale: frozenset[str]
    """inputs older than their timeout, or never received"""
    missed_cycles: int = 0
    """cycles the counter skipped since the previous sample (0 = none)"""
    counter: int | None = None
    """the ECU's cycle counter value, if used"""
    resync: bool = False
    """the counter was resynchronised to a new sequence at this boundary (missed_cycles is 1: the
    cycles between the old and the new sequence are unknown)"""


class CycleAssembler:
    """Keeps the latest value per input and emits :class:`CycleSample` at cycle boundaries.

    :param timeouts: per mapped input, the age (s) beyond which it is stale.
    :param fixed: inputs with fixed configured values (never stale).
    :param source: ``"counter"`` or ``"speed"``.
    :param wrap: the counter's modulus: it counts 0..wrap-1, then 0 (65536: 16-bit, 256: 8-bit).
    :param max_jump: largest forward step accepted as ``max_jump - 1`` missed cycles; default
        ``min(64, wrap // 2 - 1)``. Must be below ``wrap // 2`` (a larger step is a backward one).
    :param resync_frames: consecutive counter frames consistent with an implausible new value (same
        value, or forward by 1..max_jump) after which the assembler resynchronises to it.
    :raises ConfigError: ``wrap`` < 4, ``max_jump`` outside 1..wrap//2-1, ``resync_frames`` < 1.

    Counters (cumulative): :attr:`missed_cycles`, :attr:`counter_backwards` and
    :attr:`counter_jumps` (implausible counter frames ignored), :attr:`counter_out_of_range`
    (values outside 0..wrap-1), :attr:`resyncs`.
    """

    def __init__(self, timeouts: dict[str, float], fixed: dict[str, float], source: str = "counter",
                 wrap: int = 65536, max_jump: int | None = None, resync_frames: int = RESYNC_FRAMES) -> None:
        if type(wrap) is not int or wrap < 4:
            raise ConfigError(f"cycle counter wrap must be an integer >= 4, got {wrap!r}")
        if max_jump is None:
            max_jump = min(DEFAULT_MAX_JUMP, wrap // 2 - 1)
        if type(max_jump) is not int or not 1 <= max_jump < wrap // 2:
            raise ConfigError(f"cycle counter max_jump must be 1..{wrap // 2 - 1} for wrap {wrap}, got {max_jump!r}")
        if type(resync_frames) is not int or resync_frames < 1:
            raise ConfigError(f"cycle counter resync_frames must be >= 1, got {resync_frames!r}")
        self.timeouts = timeouts
        self.fixed = dict(fixed)
        self.source = source
        self.wrap = wrap
        self.max_jump = max_jump
        self.resync_frames = resync_frames
        self.values: dict[str, float] = dict(fixed)
        self.times: dict[str, float] = {}
        self._counter: int | None = None
        self._candidate: int | None = None
        self._candidate_frames = 0
        self._next_boundary: float | None = None
        self._index = 0
        self.missed_cycles = 0
        """cycles skipped by the counter (or by the speed schedule), a resync counting as one"""
        self.counter_backwards = 0
        """counter frames ignored because the value is below the last one without a plausible wrap"""
        self.counter_jumps = 0
        """counter frames ignored because the value is more than max_jump above the last one"""
        self.counter_out_of_range = 0
        """counter frames ignored because the value is not in 0..wrap-1"""
        self.resyncs = 0
        """times the assembler resynchronised to a persisting new counter sequence"""

    def update(self, name: str, value: float, t: float) -> CycleSample | None:
        """Store one accepted value; returns a sample if this value closed a cycle."""
        if name == "cycle_counter" and self.source == "counter":
            return self._counter_update(value, t)
        self.values[name] = value
        self.times[name] = t
        if self.source == "speed":
            return self.tick(t)
        return None

    def _counter_update(self, value: float, t: float) -> CycleSample | None:
        name = "cycle_counter"
        if not 0 <= value < self.wrap:  # NaN fails too
            self.counter_out_of_range += 1
            return None
        c = int(value)
        prev = self._counter
        if prev is None:  # first value (start, or after forget): synchronise, no cycle
            self._counter = c
            self._candidate = None
            self.times[name] = t
            self.values[name] = value
            return None
        delta = (c - prev) % self.wrap
        if delta == 0:
            self._candidate = None
            self.times[name] = t
            return None  # the same cycle, periodic repeat
        if delta <= self.max_jump:
            self._candidate = None
            sample = self._close(t, missed=delta - 1)
        else:
            if c < prev:  # numerically smaller and no plausible wrap: a step back (or a restart)
                self.counter_backwards += 1
            else:
                self.counter_jumps += 1
            cand = self._candidate
            if cand is not None and (c - cand) % self.wrap <= self.max_jump:
                self._candidate_frames += 1
            else:
                self._candidate_frames = 1
            self._candidate = c
            if self._candidate_frames < self.resync_frames:
                return None  # implausible: ignored until the new sequence persists
            self._candidate = None
            self.resyncs += 1
            sample = self._close(t, missed=1)
            sample.resync = True
        self._counter = c
        self.values[name] = value
        self.times[name] = t
        sample.counter = c
        return sample

    def tick(self, now: float) -> CycleSample | None:
        """Speed-based cycles: close a cycle if its time is up (call on frames and on a timer)."""
        if self.source != "speed":
            return None
        rpm = self.values.get("engine_speed")
        if rpm is None or not rpm > 0:
            return None
        if self._next_boundary is None:
            self._next_boundary = now + cycle_time_s(rpm)
            return None
        if now < self._next_boundary:
            return None
        missed = 0
        period = cycle_time_s(rpm)
        boundary = self._next_boundary
        while now >= boundary + period:  # more than one period passed: count the skipped cycles
            boundary += period
            missed += 1
        self._next_boundary = boundary + period
        return self._close(boundary, missed)

    def _close(self, t: float, missed: int) -> CycleSample:
        ages = {n: t - self.times[n] for n in self.timeouts if n in self.times}
        stale = frozenset(n for n, to in self.timeouts.items() if n not in ages or ages[n] > to)
        self.missed_cycles += missed
        s = CycleSample(self._index, t, dict(self.values), ages, stale, missed)
        self._index += 1
        return s

    def forget(self) -> None:
        """Drop every received value (bus lost): all mapped inputs become stale."""
        self.values = dict(self.fixed)
        self.times.clear()
        self._counter = None
        self._candidate = None
        self._next_boundary = None

