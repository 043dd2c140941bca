"""Beyond the paper: O2-sensor offset adaptation in overrun, and the implausible-correction diagnostic.

Overrun (fuel cut-off): no O2 is consumed, so once the gas path has flushed, the exhaust and the
intake O2 signals must both read fresh air (Y_O2,air = 0.232 mass fraction). Their mean deviation
from it over the flushed part of the phase is each sensor's offset; it is removed from the
measured signals afterwards. This is what removes the intake-O2 bias that the paper's method
reads as fuel error (SPEC 7: a bias of -0.02 becomes +36 % of fuel).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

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


DEFAULT_BAND = (0.82, 1.23)
"""Plausible learned theta (``learning.diagnostic_limit``'s default). An honest engine's injectors
settle anywhere in [0.85, 1.20]; the band leaves 0.03 beyond either end for the noise of the
learned mean (its 10-cycle mean wanders +/-0.015 with auto gains at the designed O2 noise) and the
transients of convergence, and catches paper case 2's intake-O2 bias (theta heading to 0.73)
when the learned mean passes 0.82 (latched at cycle 225 with L = K = -1.2, 146 with auto gains;
theta never below 0.80)."""
TREND_CYCLES = 10
TREND = 0.01
"""A learned mean outside the band that still moves outward by more than this over the last
:data:`TREND_CYCLES` learning cycles latches at once, without the debounce: fast gains move the
learned mean by up to 0.005 a cycle (paper case 2 with gains = "auto"), so a 20-cycle debounce
would let a biased sensor drive theta 0.1 past the band before learning stops. An honest engine's
learned mean does not leave the band at all, moving or not."""
BOUND_MARGIN = 0.005
"""A learned mean this close to a clamp counts as "theta at its bound": the clamp, not the engine,
holds the pattern there (with a per-cycle pattern only part of the cycles touch the clamp)."""


def diagnostic_band(limit: float | tuple[float, float]) -> tuple[float, float]:
    """The plausible band of the learned theta: ``limit`` as [low, high], or ``x`` as [1 - x, 1 + x]."""
    if isinstance(limit, (int, float)):
        return 1.0 - float(limit), 1.0 + float(limit)
    lo, hi = limit
    return float(lo), float(hi)


@dataclass
class CorrectionDiagnostic:
    """Debounced diagnostic: a learned theta outside its plausible band, or theta held at a clamp.

    Judged on each learning cycle from the cell's learned mean theta (the mean of its N-cycle
    pattern, eq 39's dtheta plus 1), which the per-cycle rail-pressure wave correction does not
    move. Production-style debouncing: a condition must hold for ``debounce_cycles`` consecutive
    learning cycles to latch; a learned mean outside the band that is still moving outward (the
    trend rule, :data:`TREND`) latches at once; once latched, learning freezes until :meth:`clear`
    (a learning reset, or the overrun adaptation re-referencing the O2 sensors).

    :param limit: plausible band [low, high] of the learned theta, or ``x`` for [1 - x, 1 + x].
        The band is asymmetric by default (:data:`DEFAULT_BAND`).
    :param debounce_cycles: consecutive learning cycles a condition must hold to latch.
    :param bounds: the clamp (theta_min, theta_max) of the learning law.
    """

    limit: float | tuple[float, float] = DEFAULT_BAND
    debounce_cycles: int = 20
    bounds: tuple[float, float] = (0.8, 1.25)
    active: bool = False
    reason: str = ""
    latches: int = 0
    """how often it latched since the process started"""
    _count: int = field(default=0, repr=False)
    _means: deque[float] = field(default_factory=lambda: deque(maxlen=TREND_CYCLES), repr=False)
    _cell: int | None = field(default=None, repr=False)

    @property
    def band(self) -> tuple[float, float]:
        return diagnostic_band(self.limit)

    def update(self, theta: float, theta_mean: float, cell: int | None = None) -> bool:
        """One learning cycle: the theta applied and the cell's learned mean; returns :attr:`active`.

        :param cell: the cell whose mean this is (a change restarts the trend, not the debounce).
        """
        lo, hi = self.bounds
        b_lo, b_hi = self.band
        if cell != self._cell:
            self._means.clear()
            self._cell = cell
        trend = theta_mean - self._means[0] if len(self._means) == self._means.maxlen else 0.0
        self._means.append(theta_mean)
        far = (theta_mean < b_lo and trend < -TREND) or (theta_mean > b_hi and trend > TREND)
        bad = ""
        if theta_mean < b_lo or theta_mean > b_hi:
            bad = (f"learned theta {theta_mean:.4f} ({100 * (theta_mean - 1):+.1f} %) exceeds the plausible band "
                   f"[{b_lo:.3g}, {b_hi:.3g}]")
        elif (theta <= lo + 1e-9 or theta >= hi - 1e-9 or theta_mean <= lo + BOUND_MARGIN
              or theta_mean >= hi - BOUND_MARGIN):
            bad = f"theta {theta:.4f} (learned {theta_mean:.4f}) at its bound [{lo:g}, {hi:g}]"
        if bad:
            self._count += 1
            if (self._count >= self.debounce_cycles or far) and not self.active:
                self.active, self.reason = True, bad
                self.latches += 1
        else:
            self._count = 0
        return self.active

    def clear(self) -> None:
        self.active, self.reason, self._count = False, "", 0
        self._means.clear()

    def describe(self) -> str:
        """The rule in words (a reason when none was recorded)."""
        b_lo, b_hi = self.band
        lo, hi = self.bounds
        return (f"implausible correction (learned theta outside [{b_lo:.3g}, {b_hi:.3g}] or theta at its bounds "
                f"{lo:g}..{hi:g}) for {self.debounce_cycles} cycles")


class DiagnosticArrays:
    """:class:`CorrectionDiagnostic` for ``runs`` independent closed loops at once (the offline
    ensemble on arrays of seeds): the same band, bound, trend and debounce rules, per run, cycle
    for cycle identical to ``runs`` scalar diagnostics fed the same values.

    :param diag: the rules (limit, debounce, bounds).
    :param runs: how many loops.
    """

    def __init__(self, diag: CorrectionDiagnostic, runs: int) -> None:
        self.diag = diag
        self.active = np.zeros(runs, dtype=bool)
        self.count = np.zeros(runs, dtype=np.int64)
        self._hist = np.zeros((runs, TREND_CYCLES))
        self._n = np.zeros(runs, dtype=np.int64)
        self._pos = np.zeros(runs, dtype=np.int64)
        self._idx = np.arange(runs)
        self._cell: int | None = None

    def update(self, theta: NDArray[np.float64], theta_mean: NDArray[np.float64],
               learn: NDArray[np.bool_], cell: int | None = None) -> NDArray[np.bool_]:
        """One cycle: per run the theta applied, the learned mean, and whether it learned (only
        learning runs are judged, as :meth:`CorrectionDiagnostic.update` is called only then).
        Returns :attr:`active`.

        :param cell: the cell of every run this cycle (the same for all); a change restarts the
            trend, as in the scalar diagnostic (a run not learning meanwhile pushes nothing, so
            restarting now or at its next learning cycle is the same)."""
        if cell != self._cell:
            self._n[:] = 0
            self._pos[:] = 0
            self._cell = cell
        d = self.diag
        lo, hi = d.bounds
        b_lo, b_hi = d.band
        idx, pos = self._idx, self._pos
        trend = np.where(self._n >= TREND_CYCLES, theta_mean - self._hist[idx, pos], 0.0)
        self._hist[idx, pos] = np.where(learn, theta_mean, self._hist[idx, pos])
        self._pos = np.where(learn, (pos + 1) % TREND_CYCLES, pos)
        self._n = np.where(learn, np.minimum(self._n + 1, TREND_CYCLES), self._n)
        below, above = theta_mean < b_lo, theta_mean > b_hi
        far = (below & (trend < -TREND)) | (above & (trend > TREND))
        bound = ((theta <= lo + 1e-9) | (theta >= hi - 1e-9) | (theta_mean <= lo + BOUND_MARGIN)
                 | (theta_mean >= hi - BOUND_MARGIN))
        bad = below | above | bound
        self.count = np.where(learn, np.where(bad, self.count + 1, 0), self.count)
        self.active |= learn & bad & ((self.count >= d.debounce_cycles) | far)
        return self.active

    def clear(self, mask: NDArray[np.bool_]) -> None:
        """:meth:`CorrectionDiagnostic.clear` for the runs in ``mask``."""
        self.active[mask] = False
        self.count[mask] = 0
        self._n[mask] = 0
        self._pos[mask] = 0
