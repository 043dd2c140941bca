"""What the ECU applied, against what railcal sent: the latch timing and "learn only from what was applied".

A real ECU latches the injection quantity at a fixed crank angle; an answer that arrives after it
acts one cycle late, and an ECU in fallback ignores railcal altogether. The O2 error of a cycle is
the consequence of the theta *applied* at that cycle's injection, so a cycle whose applied theta is
unknown, or is not a theta railcal sent (fallback, clamp), must not update the learned pattern.
A late latch is known (the echo names the answer used) and is learned from as applied: skipping
it would tune the pattern for on-time cycles only, and every late one would then carry its
neighbour's full wave correction (paper case 1 at 30 % late: fuel p2p 1.29 mg skipped, 0.91 mg
learned from). The share on time is reported either way.

Cycle numbering (the daemon's, by the ECU cycle counter ``c`` that closes a sample): the answer to
the sample closed by counter ``c`` carries ``CycleRef = c`` and is meant for injection ``c``; the
O2 of that sample shows injection ``c - 1 - sensor_delay``; the ECU's echo (``ECU_Injection``:
``ThetaApplied``, ``ThetaCycleRef``, ``ThetaSource``) in the same sample is the one of injection
``c - 1`` (sent after it).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

ON_TIME_WINDOW = 100
"""Cycles over which the share of answers on time is reported."""
LATCH_MIN_ECHOES = 50
"""Echoes with a cycle reference needed before the latch delay is judged (``lead = "auto"``)."""
LATCH_HYSTERESIS = 0.2
"""The measured latch delay moves from n to n + 1 cycles when the mean delay of the answers used
exceeds n + 0.5 + this, and back when it falls below n + 0.5 - this: a late share wandering around
one half (a latch right at the answer's arrival) does not toggle the lead every few cycles."""
MAX_LATCH_CYCLES = 4


@dataclass(slots=True)
class AppliedCheck:
    """The verdict on the injection whose O2 the current sample measures."""

    known: bool
    """an echo of that injection was received"""
    differs: bool
    """applied theta unknown, an ECU fallback, or not what railcal sent (beyond the tolerance)"""
    on_time: bool | None
    """the ECU used the answer meant for that injection (None: the echo carries no cycle reference)"""


class AppliedTracker:
    """Sent thetas per cycle, ECU echoes per cycle, and the share of answers on time.

    :param tolerance: largest |applied - sent| still taken as "the ECU applied our theta"
        (covers the signal resolution of the echo).
    :param ref_modulo: wrap of the cycle reference in the echo (8 bits on the bench DBC).
    :param delay_cycles: cycles between an injection and the O2 sample that shows it, beyond the
        one of the numbering above (the lambda transport delay).
    """

    def __init__(self, tolerance: float = 2e-4, ref_modulo: int = 256, delay_cycles: int = 0) -> None:
        self.tol = tolerance
        self.mod = ref_modulo
        self.delay = delay_cycles
        self._sent: dict[int, float] = {}
        self._echo: dict[int, tuple[float, int | None, bool]] = {}
        self._on_time: deque[bool] = deque(maxlen=ON_TIME_WINDOW)
        self._delays: deque[int] = deque(maxlen=ON_TIME_WINDOW)
        self.latch_cycles = 0
        """measured latch delay: cycles between the injection an answer was meant for and the one
        that used it (0 = on time), with :data:`LATCH_HYSTERESIS`"""
        self.checked = 0
        self.differs = 0
        self.unknown = 0
        self.late = 0

    # -- feeding -----------------------------------------------------------------------------------
    def sent(self, cycle: int, theta: float) -> None:
        """railcal sent ``theta`` as the answer for injection ``cycle`` (its CycleRef)."""
        self._sent[cycle] = theta
        self._forget(cycle)

    def echo(self, cycle: int, applied: float | None, ref: int | None, from_railcal: bool = True) -> None:
        """The ECU's echo of injection ``cycle``: the theta applied, the CycleRef of the answer it
        used (None if the echo has none), and whether it applied railcal's value at all."""
        if applied is None or not math.isfinite(applied):
            return
        self._echo[cycle] = (applied, ref, from_railcal)
        if ref is not None and from_railcal:
            self._on_time.append(ref % self.mod == cycle % self.mod)
            delay = (cycle - ref) % self.mod
            if delay <= MAX_LATCH_CYCLES:  # beyond: an answer from before a gap, not a latch delay
                self._delays.append(delay)
                self._judge_latch()

    def _judge_latch(self) -> None:
        if len(self._delays) < LATCH_MIN_ECHOES:
            return
        mean = sum(self._delays) / len(self._delays)
        n = self.latch_cycles
        if mean > n + 0.5 + LATCH_HYSTERESIS:
            self.latch_cycles = min(round(mean), MAX_LATCH_CYCLES)
        elif n > 0 and mean < n - 0.5 - LATCH_HYSTERESIS:
            self.latch_cycles = max(round(mean), 0)

    @property
    def mean_delay(self) -> float | None:
        """Mean latch delay of the last answers used, cycles (None before any echo with a reference)."""
        return sum(self._delays) / len(self._delays) if self._delays else None

    def _forget(self, cycle: int) -> None:
        for d in (self._sent, self._echo):
            for k in [k for k in d if k < cycle - 64]:
                del d[k]

    # -- verdicts ----------------------------------------------------------------------------------
    def check(self, closing_counter: int) -> AppliedCheck:
        """The injection measured by the sample closed by ``closing_counter``."""
        k = closing_counter - 1 - self.delay
        self.checked += 1
        echo = self._echo.get(k)
        sent = self._sent.get(k)
        if echo is None or sent is None:
            self.unknown += 1
            return AppliedCheck(False, True, None)
        applied, ref, mine = echo
        on_time = None if ref is None else ref % self.mod == k % self.mod
        if on_time is False:
            self.late += 1
        # the value the ECU should have applied: the answer it says it used (a late latch uses the
        # previous one: known, and learned from as applied), else the answer meant for k
        expected = sent
        if on_time is False:
            expected = next((v for c, v in self._sent.items() if c % self.mod == ref % self.mod), None)  # type: ignore[operator]
        differs = (not mine) or expected is None or abs(applied - expected) > self.tol
        if differs:
            self.differs += 1
        return AppliedCheck(True, differs, on_time)

    @property
    def on_time_share(self) -> float | None:
        """Share of the last answers the ECU used at the injection they were meant for."""
        return sum(self._on_time) / len(self._on_time) if self._on_time else None

    def counters(self) -> dict:
        return {"applied_checked": self.checked, "applied_differs": self.differs,
                "applied_unknown": self.unknown, "answers_late": self.late, "on_time_share": self.on_time_share,
                "latch_delay_cycles": self.latch_cycles, "latch_delay_mean": self.mean_delay}
