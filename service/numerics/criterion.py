"""Convergence criterion of the EILC (eqs 47-54; SPEC section 6).

For a fixed operating point the per-iteration error contraction is (54')

    rho(w) = | 1 - gamma L e^{j lead w} G(e^{jw}) / (1 + gamma K G(e^{jw})) |,   w in [0, pi]

with G(z) = H (zI - Phi)^-1 T (47, 48), optionally followed by the lambda-sensor model S(z)
(transport delay z^-d and first-order lag (1-a) z/(z-a), SPEC 6.7). The derivation divides by
1 + gamma K G, so the inner loop must also be stable (SPEC 6.4, step 4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from railcal.numerics.o2model import Coefficients


@dataclass(frozen=True, slots=True)
class SensorDynamics:
    """Lambda-sensor dynamics seen by the error (SPEC 6.7).

    :param delay_cycles: transport delay, whole engine cycles.
    :param lag_pole: a = exp(-T_cycle/tau) of the first-order lag; 0 = no lag.
    """

    delay_cycles: int = 0
    lag_pole: float = 0.0

    @staticmethod
    def from_time_constant(delay_cycles: int, tau_s: float, cycle_time_s: float) -> SensorDynamics:
        """Build from a lag time constant tau (s) at a cycle time T_cycle = 120/N_e (s)."""
        return SensorDynamics(delay_cycles, math.exp(-cycle_time_s / tau_s) if tau_s > 0 else 0.0)


def transfer_polynomials(c: Coefficients, sensor: SensorDynamics | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator of G(z) (times S(z)) in descending powers of z, 1/kg."""
    c1, c2, _c3, c4, c5, c6, c7 = c
    num = np.array([c7, c5 * c4 - c1 * c7])
    den = np.array([1.0, -(c1 + c6), c1 * c6 - c2 * c5])
    if sensor is not None:
        if sensor.lag_pole:
            a = sensor.lag_pole
            num = np.polymul(num, [1.0 - a, 0.0])
            den = np.polymul(den, [1.0, -a])
        if sensor.delay_cycles:
            den = np.polymul(den, np.r_[1.0, np.zeros(sensor.delay_cycles)])
    return num, den


def transfer_function(
    c: Coefficients, z: np.ndarray | complex, sensor: SensorDynamics | None = None
) -> np.ndarray | complex:
    """G(z) = (C7 z + C5 C4 - C1 C7)/(z^2 - (C1 + C6) z + C1 C6 - C2 C5), times S(z) if given."""
    num, den = transfer_polynomials(c, sensor)
    return np.polyval(num, z) / np.polyval(den, z)


def static_gain(c: Coefficients) -> float:
    """G(1); equals -lambda_s/(m_ic + m_f) with closure (5) (SPEC 2.5)."""
    return float(np.real(transfer_function(c, 1.0)))


@dataclass(frozen=True, slots=True)
class CriterionResult:
    """Outcome of criterion (54') at one operating point."""

    max_rho: float
    """worst-case error contraction per iteration, -"""
    w_at_max: float
    """frequency of max_rho, rad per engine cycle"""
    rho_dc: float
    """rho at w = 0"""
    inner_loop_stable: bool
    """all roots of the 1 + gamma K G characteristic polynomial inside the unit circle"""
    inner_loop_radius: float
    """largest root magnitude of that polynomial"""

    @property
    def holds(self) -> bool:
        """Criterion (54') and the inner-loop check both hold."""
        return self.max_rho < 1.0 and self.inner_loop_stable

    @property
    def margin(self) -> float:
        """1 - max_rho (negative when violated)."""
        return 1.0 - self.max_rho


def evaluate(
    c: Coefficients,
    gamma_kg: float,
    learning_gain: float,
    compensation_gain: float,
    lead: int = 1,
    sensor: SensorDynamics | None = None,
    points: int = 4001,
) -> CriterionResult:
    """Evaluate (54') on ``points`` frequencies in [0, pi] and the inner-loop stability.

    :param gamma_kg: gamma = m_f,des/theta (kg), the fuel sensitivity to dtheta (44).
    """
    num, den = transfer_polynomials(c, sensor)
    w = np.linspace(0.0, math.pi, points)
    z = np.exp(1j * w)
    g = np.polyval(num, z) / np.polyval(den, z)
    gg = gamma_kg * g
    rho = np.abs(1.0 - learning_gain * np.exp(1j * lead * w) * gg / (1.0 + compensation_gain * gg))
    j = int(np.argmax(rho))
    char = np.polyadd(den, gamma_kg * compensation_gain * num)
    radius = float(np.max(np.abs(np.roots(char)))) if len(char) > 1 else 0.0
    return CriterionResult(float(rho[j]), float(w[j]), float(rho[0]), radius < 1.0, radius)


def evaluate_varying(
    c_now: Coefficients,
    c_prev: Coefficients,
    gamma_kg: float,
    learning_gain: float,
    compensation_gain: float,
    lead: int = 1,
    points: int = 4001,
) -> float:
    """max over w of the full criterion (54) with G_i != G_{i-1} (sufficient only, SPEC 6.5)."""
    w = np.linspace(0.0, math.pi, points)
    z = np.exp(1j * w)
    gi = transfer_function(c_now, z)
    gp = transfer_function(c_prev, z)
    k = compensation_gain
    q = gi / (gp * (1 + gamma_kg * k * gi)) - gamma_kg * (learning_gain * np.exp(1j * lead * w) - k) * gi / (
        1 + gamma_kg * k * gi
    )
    return float(np.max(np.abs(q)))


def gain_region(
    c: Coefficients,
    gamma_kg: float,
    l_values: np.ndarray,
    k_values: np.ndarray,
    lead: int = 1,
    sensor: SensorDynamics | None = None,
    points: int = 801,
) -> np.ndarray:
    """max rho on a grid of (L, K); entries where the inner loop is unstable are +inf.

    Returns an array of shape (len(k_values), len(l_values)).
    """
    num, den = transfer_polynomials(c, sensor)
    w = np.linspace(0.0, math.pi, points)
    z = np.exp(1j * w)
    gg = gamma_kg * np.polyval(num, z) / np.polyval(den, z)
    lead_phase = np.exp(1j * lead * w)
    out = np.empty((len(k_values), len(l_values)))
    for a, k in enumerate(k_values):
        char = np.polyadd(den, gamma_kg * k * num)
        stable = np.max(np.abs(np.roots(char))) < 1.0
        if not stable:
            out[a, :] = math.inf
            continue
        h = lead_phase * gg / (1.0 + k * gg)
        out[a, :] = np.max(np.abs(1.0 - np.outer(l_values, h)), axis=1)
    return out


def admissible_ranges(
    c: Coefficients, gamma_kg: float, lead: int = 1, sensor: SensorDynamics | None = None,
    l_span: tuple[float, float] = (-80.0, 10.0), k_span: tuple[float, float] = (-40.0, 15.0),
    steps: int = 181,
) -> dict[str, Any]:
    """Summarise where (54') holds: L range at K = 0, K = L diagonal range, and the full grid extents."""
    ls = np.linspace(*l_span, steps)
    ks = np.linspace(*k_span, steps)
    grid = gain_region(c, gamma_kg, ls, ks, lead, sensor)
    ok = grid < 1.0

    def _span(mask: np.ndarray | np.bool_, values: np.ndarray) -> list[float] | None:
        if not mask.any():
            return None
        idx = np.nonzero(mask)[0]
        return [float(values[idx[0]]), float(values[idx[-1]])]

    k0 = gain_region(c, gamma_kg, ls, np.array([0.0]), lead, sensor)[0] < 1.0
    diag = np.array([gain_region(c, gamma_kg, np.array([v]), np.array([v]), lead, sensor)[0, 0] for v in ls]) < 1.0
    return {
        "L_range_at_K0": _span(k0, ls),
        "L_eq_K_range": _span(diag, ls),
        "L_range_any_K": _span(ok.any(axis=0), ls),
        "K_range_any_L": _span(ok.any(axis=1), ks),
        "grid": {"L": [float(l_span[0]), float(l_span[1])], "K": [float(k_span[0]), float(k_span[1])], "steps": steps},
    }
