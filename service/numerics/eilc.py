"""Enhanced iterative learning control of theta (eq 39, causal global-time form of SPEC section 5).

    dtheta(k) = dtheta(k-N) + L e(k-N+lead) + K [e(k) - e(k-N)]

e(k) = F_e,measured(k) - F^_e,model(k) (exhaust O2 mass fractions), dtheta = theta - 1. N engine
cycles form one iteration; ``lead`` = 1 is the paper's "n+1" (fuel after IVC k first shows in
F_e(k+1)); use the total sensor delay + 1 when the lambda sensor adds transport delay (SPEC 6.7).
L must be negative (more theta -> less fuel -> more O2); K <= 0 stabilises the inner loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from railcal.errors import ModelInputError


@dataclass(frozen=True, slots=True)
class EilcSettings:
    """Settings of the learning law.

    :param learning_gain: L of eq (39), -.
    :param compensation_gain: K of eq (39), -.
    :param cycles_per_iteration: N, engine cycles.
    :param lead: error lead in cycles (1 = paper), 1 <= lead <= N.
    :param theta_min: lower clamp of theta.
    :param theta_max: upper clamp of theta.
    :param max_step_per_iteration: largest |theta(k) - theta(k-N)|; ``inf`` disables the limit.
    """

    learning_gain: float = -1.2
    compensation_gain: float = -1.2
    cycles_per_iteration: int = 10
    lead: int = 1
    theta_min: float = 0.8
    theta_max: float = 1.25
    max_step_per_iteration: float = math.inf

    def __post_init__(self) -> None:
        if not (math.isfinite(self.learning_gain) and math.isfinite(self.compensation_gain)):
            raise ModelInputError("gains", (self.learning_gain, self.compensation_gain), "must be finite")
        if self.cycles_per_iteration < 1:
            raise ModelInputError("cycles_per_iteration", self.cycles_per_iteration, "must be >= 1")
        if not (1 <= self.lead <= self.cycles_per_iteration):
            raise ModelInputError("lead", self.lead, "must be in 1..cycles_per_iteration")
        if not (0.0 < self.theta_min <= 1.0 <= self.theta_max < math.inf):
            raise ModelInputError("theta_min/theta_max", (self.theta_min, self.theta_max),
                                  "need 0 < theta_min <= 1 <= theta_max")
        if not (self.max_step_per_iteration > 0.0):
            raise ModelInputError("max_step_per_iteration", self.max_step_per_iteration, "must be > 0")


class Eilc:
    """The learning law as a small stateful object: one call per engine cycle.

    Keeps two ring buffers of N entries: the applied corrections dtheta(k-N..k-1) and the errors
    e(k-N..k-1). The stored dtheta is the one actually applied (after clamp and rate limit), so the
    law's memory never drifts from what the engine saw (anti-windup).
    """

    __slots__ = ("s", "_n", "_dtheta", "_err", "_pos", "cycles", "updates", "_lo", "_hi", "_step", "last_dtheta")

    def __init__(self, settings: EilcSettings, initial: list[float] | None = None) -> None:
        self.s = settings
        n = settings.cycles_per_iteration
        self._n = n
        self._lo = settings.theta_min - 1.0
        self._hi = settings.theta_max - 1.0
        self._step = settings.max_step_per_iteration
        self._dtheta = [0.0] * n
        if initial is not None:
            self.load_pattern(initial)
        self._err = [0.0] * n
        self._pos = 0  # index of slot holding k-N (== slot that cycle k will overwrite)
        self.cycles = 0
        self.updates = 0
        self.last_dtheta = self._dtheta[-1]

    # -- state -------------------------------------------------------------------------------------
    def pattern(self) -> list[float]:
        """The last N applied dtheta values, oldest first (what persistence stores)."""
        p = self._pos
        return self._dtheta[p:] + self._dtheta[:p]

    def clear_errors(self) -> None:
        """Forget the stored errors (after a gap or a cell change they no longer line up with the
        iteration), keeping the applied pattern."""
        self.load_pattern(self.pattern())

    def load_pattern(self, dtheta: list[float]) -> None:
        """Restore a stored dtheta pattern (oldest first); values are clamped, errors cleared."""
        if len(dtheta) != self._n:
            raise ModelInputError("dtheta pattern", len(dtheta), f"must have {self._n} entries")
        vals = []
        for v in dtheta:
            if not math.isfinite(v):
                raise ModelInputError("dtheta pattern", v, "must be finite")
            vals.append(min(max(v, self._lo), self._hi))
        self._dtheta = vals
        self._err = [0.0] * self._n
        self._pos = 0
        self.last_dtheta = vals[-1]

    @property
    def theta(self) -> float:
        """theta applied in the last cycle."""
        return 1.0 + self.last_dtheta

    def mean_theta(self) -> float:
        """Mean theta over the last iteration (the cell's learned injector/model ratio)."""
        return 1.0 + sum(self._dtheta) / self._n

    # -- per cycle ---------------------------------------------------------------------------------
    def step(self, error: float | None, learn: bool = True) -> float:
        """Take cycle k's error and return theta(k).

        :param error: e(k) = F_e,meas - F^_e (mass fraction), or ``None`` when no valid error exists
            (stale or implausible signal): it is recorded as 0 so it never drives a later update.
        :param learn: ``False`` freezes learning: theta(k) = theta(k-N) (the pattern is held), and a
            valid error is still recorded (SPEC 5: recorded errors before activation).
        """
        n = self._n
        p = self._pos
        e = 0.0 if error is None or not math.isfinite(error) else error
        if e > 1.0 or e < -1.0:  # an O2 mass-fraction difference cannot exceed 1 in magnitude
            e = 1.0 if e > 0.0 else -1.0
        d_old = self._dtheta[p]  # dtheta(k-N)
        if learn and error is not None:
            e_old = self._err[p]  # e(k-N)
            e_lead = self._err[(p + self.s.lead) % n] if self.s.lead < n else e  # e(k-N+lead)
            d = d_old + self.s.learning_gain * e_lead + self.s.compensation_gain * (e - e_old)
            step = self._step
            if d != d:  # NaN (cannot happen with clipped errors and finite gains; belt and braces)
                d = d_old
            if d > d_old + step:
                d = d_old + step
            elif d < d_old - step:
                d = d_old - step
            if d < self._lo:
                d = self._lo
            elif d > self._hi:
                d = self._hi
            self.updates += 1
        else:
            d = d_old
        self._dtheta[p] = d
        self._err[p] = e
        self._pos = p + 1 if p + 1 < n else 0
        self.cycles += 1
        self.last_dtheta = d
        return 1.0 + d
