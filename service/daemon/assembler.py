"""Cycle assembly: asynchronous frames -> one sample per engine cycle.

A cycle closes when the ECU's cycle counter changes (``source = "counter"``) or, without a
counter, when 120/N_e seconds have passed since the last boundary (``source = "speed"``). The
sample holds the latest accepted value of every input and its age at the close.
"""

from __future__ import annotations

from dataclasses import dataclass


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


class CycleAssembler:
    """Keeps the latest value per input and emits :class:`CycleSample` at cycle boundaries.

    :param timeouts: per mapped input, the age (s) beyond which it is stale.
    :param fixed: inputs with fixed configured values (never stale).
    :param source: ``"counter"`` or ``"speed"``.
    :param counter_modulo: wrap of the ECU counter (16-bit by default).
    """

    def __init__(self, timeouts: dict[str, float], fixed: dict[str, float], source: str = "counter",
                 counter_modulo: int = 65536) -> None:
        self.timeouts = timeouts
        self.fixed = dict(fixed)
        self.source = source
        self.modulo = counter_modulo
        self.values: dict[str, float] = dict(fixed)
        self.times: dict[str, float] = {}
        self._counter: int | None = None
        self._next_boundary: float | None = None
        self._index = 0
        self.missed_cycles = 0

    def update(self, name: str, value: float, t: float) -> CycleSample | None:
        """Store one accepted value; returns a sample if this value closed a cycle."""
        if name == "cycle_counter" and self.source == "counter":
            c = int(value)
            prev = self._counter
            self._counter = c
            if prev is None:
                self.times[name] = t
                self.values[name] = value
                return None
            delta = (c - prev) % self.modulo
            if delta == 0:
                self.times[name] = t
                return None  # the same cycle, periodic repeat
            sample = self._close(t, missed=delta - 1 if delta < self.modulo // 2 else 0)
            self.values[name] = value
            self.times[name] = t
            sample.counter = c
            return sample
        self.values[name] = value
        self.times[name] = t
        if self.source == "speed":
            return self.tick(t)
        return None

    def tick(self, now: float) -> CycleSample | None:
        """Speed-based cycles: close a cycle if its time is up (call on frames and on a timer)."""
        if self.source != "speed":
            return None
        rpm = self.values.get("engine_speed")
        if rpm is None or not rpm > 0:
            return None
        if self._next_boundary is None:
            self._next_boundary = now + 120.0 / rpm
            return None
        if now < self._next_boundary:
            return None
        missed = 0
        period = 120.0 / rpm
        boundary = self._next_boundary
        while now >= boundary + period:  # more than one period passed: count the skipped cycles
            boundary += period
            missed += 1
        self._next_boundary = boundary + period
        return self._close(boundary, missed)

    def stale_now(self, now: float) -> frozenset[str]:
        """Inputs that are stale at time ``now``."""
        out = []
        for name, timeout in self.timeouts.items():
            t = self.times.get(name)
            if t is None or now - t > timeout:
                out.append(name)
        return frozenset(out)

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
        self._next_boundary = None

