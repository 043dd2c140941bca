"""The "real" engine for simulation: O2 dynamics with the real injector, rail-pressure waves, EGR
loop and lambda-sensor dynamics (SPEC sections 8, 9 and appendix A).

The plant uses the same O2 model as the calibrator (section 2) but is fed the fuel the *real*
injector delivers at the *true* rail pressure, sampled at each of the n_cyl injections of a cycle.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from railcal.numerics.constants import LAMBDA_S, R_AIR, Y_O2_AIR
from railcal.numerics.geometry import EngineGeometry
from railcal.numerics.injector import Injector
from railcal.numerics.o2model import Closure, O2Model


@dataclass(frozen=True, slots=True)
class RailWave:
    """One sinusoidal rail-pressure component: amplitude (Pa), frequency (Hz), phase (rad)."""

    amplitude_pa: float
    frequency_hz: float
    phase_rad: float = 0.0


@dataclass(frozen=True)
class RailPressure:
    """True rail pressure p_rail(t) = p_mean + sum_j A_j sin(2 pi f_j t + phase_j), Pa."""

    mean_pa: float
    waves: tuple[RailWave, ...] = ()

    def at(self, t_s: float | np.ndarray) -> float | np.ndarray:
        """Rail pressure at time(s) t (s), Pa."""
        p = self.mean_pa + 0.0 * np.asarray(t_s, dtype=float) if isinstance(t_s, np.ndarray) else self.mean_pa
        for w in self.waves:
            p = p + w.amplitude_pa * np.sin(2.0 * math.pi * w.frequency_hz * t_s + w.phase_rad)
        return p

    def mean_sqrt_dp(self, t0_s: np.ndarray, cycle_s: np.ndarray, n_cyl: int, p_cyl_pa: float,
                     mean_pa: np.ndarray | None = None) -> np.ndarray:
        """Per cycle: mean over the n_cyl injections of sqrt(p_rail(t) - p_cyl), Pa^0.5.

        Injection j of a cycle starting at t0 with length T happens at t0 + j T/n_cyl (appendix A).
        ``mean_pa`` (one value per cycle) replaces ``self.mean_pa`` when the mean follows a schedule.
        """
        j = np.arange(n_cyl)
        t = np.asarray(t0_s)[:, None] + np.asarray(cycle_s)[:, None] * j[None, :] / n_cyl
        p = self.at(t)
        if mean_pa is not None:
            p = p - self.mean_pa + np.asarray(mean_pa)[:, None]
        per_cycle: np.ndarray = np.sqrt(np.maximum(p - p_cyl_pa, 0.0)).mean(axis=1)  # numpy types mean(axis=) Any
        return per_cycle


class SensorModel:
    """Lambda-sensor output model: transport delay (cycles), then first-order lag, then bias + noise.

    Applied to the plant's F_e (with bias/noise, the "measurement") and, without bias/noise, to the
    model's F^_e so both pass the same dynamics before they are compared (SPEC 6.7).
    """

    __slots__ = ("delay", "lag_pole", "bias", "noise_sigma", "_buf", "_y", "_rng")

    def __init__(self, initial: float, delay_cycles: int = 0, lag_pole: float = 0.0, bias: float = 0.0,
                 noise_sigma: float = 0.0, rng: np.random.Generator | None = None) -> None:
        self.delay = delay_cycles
        self.lag_pole = lag_pole
        self.bias = bias
        self.noise_sigma = noise_sigma
        self._buf: deque[float] = deque([initial] * delay_cycles)
        self._y = initial
        self._rng = rng

    def update(self, x: float) -> float:
        """Feed this cycle's true value; return the sensor output for it."""
        if self.delay:
            self._buf.append(x)
            x = self._buf.popleft()
        a = self.lag_pole
        self._y = a * self._y + (1.0 - a) * x if a else x
        return self.output

    @property
    def output(self) -> float:
        """Current sensor reading (with bias and a fresh noise sample if configured)."""
        y = self._y + self.bias
        if self.noise_sigma and self._rng is not None:
            y += self._rng.normal(0.0, self.noise_sigma)
        return y

    @property
    def clean_output(self) -> float:
        """Current reading without bias and noise."""
        return self._y


def egr_steady_intake_o2(egr: float, m_ic: float, m_f: float) -> float:
    """Intake O2 fraction at EGR steady state (appendix A):
    F_i,ss = ((1 - x) Y - x lambda_s m_f/(m_ic + m_f)) / (1 - x m_ic/(m_ic + m_f))."""
    s = m_ic + m_f
    return ((1.0 - egr) * Y_O2_AIR - egr * LAMBDA_S * m_f / s) / (1.0 - egr * m_ic / s)


@dataclass
class EnginePlant:
    """The simulated engine: real injector, true rail pressure, EGR loop and plant O2 state.

    :param geom: engine geometry.
    :param injector: the *real* injector.
    :param rail: true rail pressure.
    :param cyl_pressure_pa: in-cylinder pressure at injection, Pa.
    :param closure: mass-balance closure of the plant's O2 model.
    """

    geom: EngineGeometry
    injector: Injector
    rail: RailPressure
    cyl_pressure_pa: float = 6e6
    closure: Closure = "eq5"
    o2: O2Model = field(init=False)
    f_i: float = field(init=False, default=Y_O2_AIR)

    def __post_init__(self) -> None:
        self.o2 = O2Model(self.geom, self.closure)

    def initialise(self, p_i: float, t_i: float, p_e: float, t_e: float, speed_rpm: float, eta_v: float,
                   egr: float, m_f: float) -> None:
        """Start at the steady state for fuel ``m_f`` with F_i at its EGR steady state."""
        self.o2.coefficients_for(p_i, t_i, p_e, t_e, speed_rpm, eta_v, m_f)
        masses = self.o2.masses
        assert masses is not None  # coefficients_for has just set them
        self.f_i = egr_steady_intake_o2(egr, masses.m_ic, m_f)
        self.o2.reset_to_fixed_point(p_i, t_i, p_e, t_e, speed_rpm, eta_v, self.f_i, m_f)

    def delivered_fuel(self, et_s: float, t0_s: float, cycle_s: float) -> float:
        """Cycle-mean fuel mass (kg) the real injector delivers at ET over the n_cyl injections."""
        sq = float(self.rail.mean_sqrt_dp(np.array([t0_s]), np.array([cycle_s]), self.geom.n_cyl,
                                          self.cyl_pressure_pa)[0])
        return self.injector.flow_constant * et_s * sq

    def step(self, p_i: float, t_i: float, p_e: float, t_e: float, speed_rpm: float, eta_v: float, egr: float,
             m_f: float) -> float:
        """One engine cycle with delivered fuel ``m_f`` (kg): O2 update, then EGR/intake mixing.

        Returns the plant's new exhaust O2 fraction F_e.
        """
        f_e_old = self.o2.f_e
        f_e = self.o2.step(p_i, t_i, p_e, t_e, speed_rpm, eta_v, self.f_i, m_f)
        if egr:
            masses = self.o2.masses
            assert masses is not None  # O2Model.step has just set them
            m_ic = masses.m_ic
            f_in = (1.0 - egr) * Y_O2_AIR + egr * f_e_old
            m_im = p_i * self.geom.intake_manifold_volume_m3 / (R_AIR * t_i)
            a_im = math.exp(-self.geom.n_cyl * m_ic / m_im)
            self.f_i = f_in + a_im * (self.f_i - f_in)
        else:
            self.f_i = Y_O2_AIR
        return f_e
