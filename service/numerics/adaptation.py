"""Beyond the paper: O2-sensor offset adaptation in overrun, and the implausible-correction diagnostic.

Overrun (fuel cut-off): no O2 is consumed, so once the gas path has flushed, the exhaust and the
intake O2 signals must both read fresh air (Y_O2,air = 0.232 mass fraction). Their mean deviation
from it over the flushed part of the phase is each sensor's offset; it is removed from the
measured signals afterwards. This is what removes the intake-O2 bias that the paper's method
reads as fuel error (SPEC 7: a bias of -0.02 becomes +36 % of fuel).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from railcal.numerics.constants import Y_O2_AIR


@dataclass
class OverrunAdapter:
    """Learns additive offsets of the exhaust and intake O2 signals during fuel cut-off.

    :param settle_cycles: overrun cycles to wait before averaging (gas path flushing).
    :param min_cycles: averaged cycles needed before an offset is taken.
    :param max_offset: plausible offset magnitude (mass fraction); larger ones are refused and
        flagged (:attr:`implausible`) instead of applied.
    :param reference: what both sensors must read in overrun.
    """

    settle_cycles: int = 12
    min_cycles: int = 10
    max_offset: float = 0.03
    reference: float = Y_O2_AIR
    exhaust_offset: float = 0.0
    intake_offset: float = 0.0
    adaptations: int = 0
    implausible: bool = False
    _run: int = field(default=0, repr=False)
    _sum_e: float = field(default=0.0, repr=False)
    _sum_i: float = field(default=0.0, repr=False)
    _n: int = field(default=0, repr=False)

    def update(self, overrun: bool, fe_raw: float | None, fi_raw: float | None) -> bool:
        """Feed one cycle (raw, uncorrected signals); returns True when new offsets were taken
        (at the end of an overrun phase long enough to average)."""
        if overrun:
            self._run += 1
            if self._run > self.settle_cycles and fe_raw is not None and math.isfinite(fe_raw):
                self._sum_e += fe_raw
                self._sum_i += fi_raw if fi_raw is not None and math.isfinite(fi_raw) else self.reference
                self._n += 1
            return False
        took = False
        if self._n >= self.min_cycles:
            off_e = self._sum_e / self._n - self.reference
            off_i = self._sum_i / self._n - self.reference
            if abs(off_e) <= self.max_offset and abs(off_i) <= self.max_offset:
                self.exhaust_offset, self.intake_offset = off_e, off_i
                self.adaptations += 1
                self.implausible = False
                took = True
            else:
                self.implausible = True
        self._run, self._sum_e, self._sum_i, self._n = 0, 0.0, 0.0, 0
        return took

    def correct_exhaust(self, fe: float) -> float:
        return fe - self.exhaust_offset

    def correct_intake(self, fi: float) -> float:
        return fi - self.intake_offset


@dataclass
class CorrectionDiagnostic:
    """Debounced diagnostic: theta at its bounds, or a learned injector error beyond ``limit``.

    Production-style debouncing: the condition must hold for ``debounce_cycles`` consecutive
    cycles to latch; once latched, learning freezes until :meth:`clear`.
    """

    limit: float = 0.15
    debounce_cycles: int = 20
    bounds: tuple[float, float] = (0.8, 1.25)
    active: bool = False
    reason: str = ""
    _count: int = field(default=0, repr=False)

    def update(self, theta: float, theta_mean: float) -> bool:
        lo, hi = self.bounds
        bad = ""
        if abs(theta_mean - 1.0) > self.limit:
            bad = f"learned injector correction {100 * (theta_mean - 1):+.1f} % exceeds +/-{100 * self.limit:.0f} %"
        elif theta <= lo + 1e-9 or theta >= hi - 1e-9:
            bad = f"theta {theta:.4f} at its bound"
        if bad:
            self._count += 1
            if self._count >= self.debounce_cycles and not self.active:
                self.active, self.reason = True, bad
        else:
            self._count = 0
        return self.active

    def clear(self) -> None:
        self.active, self.reason, self._count = False, "", 0
