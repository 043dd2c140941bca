"""Gain design from criterion (54): the fastest admissible (L, K) inside a fuel-noise budget.

For each candidate the design evaluates, on the linearised loop of SPEC 6.2 (G with the lambda
sensor model, gamma = m_f,des/theta):

* criterion (54') with a margin, and the inner-loop stability check (SPEC 6.4);
* noise: white O2-sensor noise n (sigma, mass fraction) reaches the delivered fuel through
  T(z) = gamma C(z) / (1 + gamma G(z) C(z)), C(z) = [L z^(lead-N) + K (1 - z^-N)] / (1 - z^-N)
  (the EILC law (39) as a repetitive controller); fuel RMS = sigma sqrt(mean |T|^2 over w);
* speed: cycles until the fuel error of a 10 % step in injector flow stays inside 1 %, from a
  time-domain run of the same linear loop.

Everything is linear and per operating point: the design is re-run when the cell changes.

One rule for gamma, wherever gains are designed (``railcal tune``, ``gains = "auto"`` in
``railcal simulate`` and in the daemon's learner): gamma = m_f,des / theta with theta = 1
(:data:`DESIGN_THETA`; SPEC 6.4 step 2, "the expected converged theta, or 1"). A cell's gains are
designed when the cell is first met, before anything is learned there, and the daemon cannot know
the converged theta* (it needs the real injector); so the design uses the nominal model's gain,
and ``tune`` and ``simulate`` design exactly what the daemon does. The criterion a run reports is
evaluated at theta* (SPEC appendix A, "Figures"); with theta* > 1 the true loop gain is smaller by
1/theta*, which slows the loop but keeps it inside (54) (the design keeps a margin).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from railcal.numerics.criterion import SensorDynamics, evaluate, transfer_polynomials
from railcal.numerics.o2model import Coefficients

DESIGN_THETA = 1.0
"""theta of the design's gamma = m_f,des / theta (see the module docstring)."""


def design_gamma(m_f_des_kg: float) -> float:
    """gamma (kg) of the gain design for desired fuel ``m_f_des_kg``: m_f,des / :data:`DESIGN_THETA`
    (eq 44, gamma = nominal model fuel at the commanded ET)."""
    return m_f_des_kg / DESIGN_THETA


@dataclass(frozen=True, slots=True)
class GainDesign:
    """The chosen gains and their expected figures."""

    learning_gain: float
    compensation_gain: float
    max_rho: float
    margin: float
    cycles_to_1pct: int
    fuel_rms_mg: float
    candidates: int
    admissible: int


# `l` is the paper's learning gain L (eq 38), a parameter name callers may pass: kept as it is.
def noise_rms(c: Coefficients, gamma_kg: float, l: float, k: float, n: int, lead: int, sigma: float,  # noqa: E741
              sensor: SensorDynamics | None = None, points: int = 16384) -> float:
    """Cycle-mean fuel RMS (kg) caused by white O2 noise of ``sigma`` through the closed loop."""
    num, den = transfer_polynomials(c, sensor)
    w = (np.arange(points) + 0.5) * math.pi / points  # midpoints: never exactly on a harmonic
    z = np.exp(1j * w)
    g = np.polyval(num, z) / np.polyval(den, z)
    zn = z ** (-n)
    ctrl = (l * z ** (lead - n) + k * (1.0 - zn)) / (1.0 - zn)
    t = gamma_kg * ctrl / (1.0 + gamma_kg * g * ctrl)
    return float(sigma * math.sqrt(np.mean(np.abs(t) ** 2)))


def step_cycles(c: Coefficients, gamma_kg: float, l: float, k: float, n: int, lead: int,  # noqa: E741 (L, eq 38)
                sensor: SensorDynamics | None = None, step: float = 0.10, band: float = 0.01,
                horizon: int = 3000) -> int:
    """Cycles until a ``step`` (relative) injector-flow error stays within ``band`` (linear loop).

    Returns ``horizon`` if it does not settle. The plant is G (2 states) plus the sensor model,
    driven by d - gamma dtheta with d = step * gamma (a flow error of ``step``).
    """
    num, den = transfer_polynomials(c, sensor)
    # difference equation y(k) = -sum a_i y(k-i) + sum b_i u(k-i), den monic, num lower degree
    a = den[1:]
    deg = len(den) - 1
    b = np.zeros(deg)
    b[deg - len(num):] = num  # b[j] multiplies u(k-1-j)... aligned so that y = num/den u
    ys = [0.0] * deg
    us = [0.0] * deg
    dth = [0.0] * n
    es = [0.0] * n
    last_out = 0
    d = step * gamma_kg
    for kk in range(horizon):
        # output of the plant at this cycle from past inputs
        y = -sum(a[i] * ys[-1 - i] for i in range(deg)) + sum(b[i] * us[-1 - i] for i in range(deg))
        e = y
        p = kk % n
        e_old = es[p]
        e_lead = es[(p + lead) % n] if lead < n else e
        dt = dth[p] + l * e_lead + k * (e - e_old)
        dth[p] = dt
        es[p] = e
        u = d - gamma_kg * dt  # fuel error entering the plant
        ys.append(y)
        us.append(u)
        ys.pop(0)
        us.pop(0)
        if abs(u) > band * gamma_kg:
            last_out = kk + 1
        if kk - last_out > 4 * n and kk > 8 * n:
            return last_out
    return horizon


def design_gains(c: Coefficients, gamma_kg: float, n: int, lead: int, o2_sigma: float, budget_kg: float,
                 sensor: SensorDynamics | None = None, min_margin: float = 0.02,
                 l_grid: np.ndarray | None = None, k_grid: np.ndarray | None = None) -> GainDesign:
    """Fastest (L, K) with criterion margin >= ``min_margin``, a stable inner loop and fuel RMS
    <= ``budget_kg`` at O2 noise ``o2_sigma``.

    Every candidate is judged as :func:`railcal.numerics.criterion.evaluate` (801 frequencies) and
    :func:`noise_rms` (4096) would judge it, one row of L values per K at a time (G and the
    frequency grids do not depend on the gains): the same figures, the noise RMS to rounding.

    :raises ValueError: no candidate satisfies the constraints (the budget is too tight).
    """
    l_grid = np.linspace(-40.0, -0.5, 80) if l_grid is None else l_grid
    k_grid = np.linspace(-20.0, 6.0, 27) if k_grid is None else k_grid
    ls = np.asarray(l_grid, dtype=float)
    num, den = transfer_polynomials(c, sensor)
    # criterion (54') grid, as evaluate(points=801)
    w = np.linspace(0.0, math.pi, 801)
    z = np.exp(1j * w)
    gg = gamma_kg * (np.polyval(num, z) / np.polyval(den, z))
    lead_phase = np.exp(1j * lead * w)
    # noise grid, as noise_rms(points=4096)
    pts = 4096
    zn_ = np.exp(1j * ((np.arange(pts) + 0.5) * math.pi / pts))
    g_n = np.polyval(num, zn_) / np.polyval(den, zn_)
    q = 1.0 - zn_ ** (-n)
    z_lead = zn_ ** (lead - n)
    a = gamma_kg * g_n
    q_r, q_i, zl_r, zl_i, a_r, a_i = q.real, q.imag, z_lead.real, z_lead.imag, a.real, a.imag
    feasible = []
    total = 0
    for k in k_grid:
        k = float(k)
        total += len(ls)
        char = np.polyadd(den, gamma_kg * k * num)
        radius = float(np.max(np.abs(np.roots(char)))) if len(char) > 1 else 0.0
        if not radius < 1.0:
            continue
        rho = np.abs(1.0 - ls[:, None] * lead_phase * gg / (1.0 + k * gg))
        max_rho = rho[np.arange(len(ls)), np.argmax(rho, axis=1)]
        ok = ~(1.0 - max_rho < min_margin)
        if not ok.any():
            continue
        # T = gamma C / (1 + gamma G C) with C = u/q, u = L z^(lead-N) + K q, q = 1 - z^-N:
        # |T|^2 = gamma^2 |u|^2 / |q + gamma G u|^2, in real arithmetic
        lk = ls[ok, None]
        u_r, u_i = lk * zl_r + k * q_r, lk * zl_i + k * q_i
        v_r = q_r + (a_r * u_r - a_i * u_i)
        v_i = q_i + (a_r * u_i + a_i * u_r)
        t2 = (gamma_kg * gamma_kg) * (u_r * u_r + u_i * u_i) / (v_r * v_r + v_i * v_i)
        rms = o2_sigma * np.sqrt(np.mean(t2, axis=1))
        for gain_l, mr, r in zip(ls[ok].tolist(), max_rho[ok].tolist(), rms.tolist()):
            if r <= budget_kg:
                feasible.append((mr, gain_l, k, r))
    if not feasible:
        raise ValueError("no admissible gains meet the fuel-noise budget; raise the budget or lower the noise")
    # rank by a cheap proxy first, then the time-domain settle on the best few
    scored = []
    for max_rho, gain_l, k, rms in feasible:
        scored.append((_dc_rate(c, gamma_kg, gain_l, k, lead, sensor), max_rho, gain_l, k, rms))
    scored.sort()
    best: tuple[tuple[int, float], float, float, float, float, int] | None = None
    for _, max_rho, gain_l, k, rms in scored[:40]:
        cyc = step_cycles(c, gamma_kg, gain_l, k, n, lead, sensor)
        key = (cyc, rms)
        if best is None or key < best[0]:
            best = (key, gain_l, k, max_rho, rms, cyc)
    assert best is not None  # feasible is not empty (checked above), so neither is scored[:40]
    (_, gain_l, k, max_rho, rms, cyc) = best
    return GainDesign(gain_l, k, max_rho, 1.0 - max_rho, cyc, rms * 1e6, total, len(feasible))


def design_for_fuel(c: Coefficients, m_f_des_kg: float, n: int, lead: int, o2_sigma: float, budget_kg: float,
                    sensor: SensorDynamics | None = None) -> GainDesign:
    """:func:`design_gains` with the one gamma rule (:func:`design_gamma`): what ``tune``,
    ``gains = "auto"`` offline and the daemon's learner all call.

    :param c: the calibrator model's C1..C7 at the operating point and desired fuel (SPEC 6.4 step 1).
    :param m_f_des_kg: desired fuel per cylinder per cycle, kg.
    :raises ValueError: no candidate satisfies the constraints.
    """
    return design_gains(c, design_gamma(m_f_des_kg), n, lead, o2_sigma, budget_kg, sensor)


def _dc_rate(c: Coefficients, gamma_kg: float, gain_l: float, k: float, lead: int,
             sensor: SensorDynamics | None) -> float:
    res = evaluate(c, gamma_kg, gain_l, k, lead, sensor, points=3)
    return res.rho_dc
