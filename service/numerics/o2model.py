"""Cycle-by-cycle O2 mass-fraction model (Yan & Wang 2011, eqs 1-30; SPEC section 2).

State x = [F_c, F_e]: O2 mass fraction of the in-cylinder charge and of the exhaust manifold at the
k-th intake-valve closing. Input m_f (kg per cylinder per cycle), exogenous F_i (intake O2 mass
fraction). Mass balance closure is eq (5), m_ce = m_ic + m_ec + m_f (SPEC 2.4 explains why not eq 30;
``closure="eq30"`` exists only to reproduce that comparison).

Everything here is SI: Pa, K, kg, m^3, rpm for engine speed. All O2 quantities are mass fractions
in [0, 1], never percent (SPEC 6.6).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Generic, Literal, NamedTuple, TypeAlias

from typing_extensions import TypeVar  # TypeVar(default=...) (PEP 696) is in typing from Python 3.13

from railcal.errors import ModelInputError
from railcal.numerics.constants import AFR_ST, LAMBDA_S, M_EXHAUST, M_O2, R_AIR, Y_O2_AIR
from railcal.numerics.geometry import EngineGeometry

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

Closure = Literal["eq5", "eq30"]

FloatOrArray: TypeAlias = "float | npt.NDArray[np.float64]"
"""A signal of one cycle: a number, or one number per noise seed (the ``*_array`` functions)."""

F = TypeVar("F", default=float, covariant=True)
"""The field type of :class:`GasMasses` and :class:`Coefficients`: float, or arrays from the
``*_array`` functions (``GasMasses[FloatOrArray]``)."""


class GasMasses(NamedTuple, Generic[F]):
    """Per-cylinder, per-cycle gas masses of eqs (21)-(27), kg."""

    m_c: F
    """trapped cylinder mass at IVC (21)"""
    m_e: F
    """exhaust manifold mass (22)"""
    m_ic: F
    """intake manifold -> cylinder (24)"""
    m_ec: F
    """exhaust manifold -> cylinder back-flow in the overlap (25), clipped at 0"""


class Coefficients(NamedTuple, Generic[F]):
    """LPV coefficients C1..C7 of eqs (10)-(16) at one cycle."""

    c1: F
    c2: F
    c3: F
    c4: F
    c5: F
    c6: F
    c7: F


def _positive(name: str, value: float) -> None:
    # one comparison rejects NaN, zero and negative values
    if not (0.0 < value < math.inf):
        raise ModelInputError(name, value, "must be a finite number > 0")


def gas_masses(
    geom: EngineGeometry,
    p_i: float,
    t_i: float,
    p_e: float,
    t_e: float,
    speed_rpm: float,
    eta_v: float,
) -> GasMasses:
    """Gas masses from the manifold signals (eqs 21-27).

    :param p_i: intake manifold pressure (MAP), Pa absolute.
    :param t_i: intake manifold temperature (MAT), K.
    :param p_e: exhaust manifold pressure, Pa absolute.
    :param t_e: exhaust manifold temperature, K.
    :param speed_rpm: engine speed N_e, rpm.
    :param eta_v: volumetric efficiency referenced to V_IVC (SPEC 2.6), -.
    :raises ModelInputError: a non-physical input, or eta_v so large that the residual gas
        m_c - m_ic - m_ec would be negative.
    """
    _positive("p_i", p_i)
    _positive("T_i", t_i)
    _positive("p_e", p_e)
    _positive("T_e", t_e)
    _positive("speed_rpm", speed_rpm)
    if not (0.0 < eta_v <= 1.0):
        raise ModelInputError("eta_v", eta_v, "volumetric efficiency must be in (0, 1]")
    d_i = p_i / (R_AIR * t_i)  # charge density during the overlap, kg/m^3
    m_c = d_i * geom.v_ivc_m3  # (21)
    m_e = p_e * geom.exhaust_manifold_volume_m3 / (R_AIR * t_e)  # (22)
    m_ic = eta_v * m_c  # (24)
    dp = p_e - p_i
    # (27): orifice flow through the overlap, integral over crank angle turned into time
    dm_rest_b = math.copysign(1.0, dp) * geom.piston_area_m2 * math.sqrt(2.0 * d_i * abs(dp)) * geom.k2_rad / (
        2.0 * math.pi * speed_rpm / 60.0
    )
    m_ec = d_i * geom.k1_m3 + dm_rest_b  # (25), (26)
    if m_ec < 0.0:
        m_ec = 0.0
    if m_c - m_ic - m_ec < 0.0:
        raise ModelInputError(
            "eta_v", eta_v, f"residual gas would be negative: eta_v must be <= 1 - m_ec/m_c = {1 - m_ec / m_c:.4f}"
        )
    return GasMasses(m_c, m_e, m_ic, m_ec)


def coefficients(g: GasMasses, m_f: float, closure: Closure = "eq5", n_ev: int = 1) -> Coefficients:
    """C1..C7 of eqs (10)-(16) for fuel mass ``m_f`` (kg), in the compact beta form of SPEC 2.5.

    ``n_ev`` > 1 aggregates n_ev identical exhaust events per step (SPEC 2.8):
    beta_eff = 1 - (1 - m_ce/m_e)^n_ev.

    :raises ModelInputError: m_f negative or NaN, or m_ce/m_e outside [0, 1].
    """
    if not (0.0 <= m_f < math.inf):
        raise ModelInputError("m_f", m_f, "fuel mass must be finite and >= 0")
    m_c, m_e, m_ic, m_ec = g
    m_ce = m_ic + m_ec + m_f if closure == "eq5" else m_ic + m_ec  # (5) or (30)
    beta = m_ce / m_e
    if not (0.0 <= beta <= 1.0):
        raise ModelInputError("m_ce/m_e", beta, "exhaust mass exchange ratio must lie in [0, 1]")
    if n_ev != 1:
        beta = 1.0 - (1.0 - beta) ** n_ev
    m = m_c + m_f
    return Coefficients(
        1.0 - (m_ce - beta * m_ec) / m,  # (10)
        m_ec * (1.0 - beta) / m_c,  # (11)
        m_ic / m_c,  # (12)
        -LAMBDA_S * (m - m_ce + beta * m_ec) / (m_c * m),  # (13)
        beta * m_c / m,  # (14)
        1.0 - beta,  # (15)
        -beta * LAMBDA_S / m,  # (16)
    )


def fixed_point(c: Coefficients, f_i: float, m_f: float) -> tuple[float, float]:
    """Steady state (F_c*, F_e*) of eqs (8)-(9) for constant F_i and m_f (2x2 solve)."""
    if not (0.0 <= f_i <= 1.0):
        raise ModelInputError("F_i", f_i, "intake O2 mass fraction must be in [0, 1]")
    if not (0.0 <= m_f < math.inf):
        raise ModelInputError("m_f", m_f, "fuel mass must be finite and >= 0")
    c1, c2, c3, c4, c5, c6, c7 = c
    b1 = c3 * f_i + c4 * m_f
    b2 = c7 * m_f
    a11, a12, a21, a22 = 1.0 - c1, -c2, -c5, 1.0 - c6
    det = a11 * a22 - a12 * a21
    return (b1 * a22 - a12 * b2) / det, (a11 * b2 - a21 * b1) / det


def global_balance(m_ic: float, f_i: float, m_f: float) -> float:
    """Exhaust O2 fraction from the engine's global O2 balance, SPEC eq (2.4a)."""
    return (m_ic * f_i - LAMBDA_S * m_f) / (m_ic + m_f)


class O2Model:
    """The open-loop O2 model of section 2 as a small stateful object.

    :param geom: engine geometry (V_IVC, V_e, K1, K2, n_ev).
    :param closure: mass-balance closure, ``"eq5"`` (correct) or ``"eq30"`` (paper's inconsistency).

    Coefficients are cached on their inputs: at a steady operating point with constant demand the
    per-cycle cost is one cache comparison and the two-line state update.
    """

    __slots__ = ("geom", "closure", "f_c", "f_e", "_key", "_mf", "_masses", "_coef")

    def __init__(self, geom: EngineGeometry, closure: Closure = "eq5") -> None:
        self.geom = geom
        self.closure = closure
        self.f_c = Y_O2_AIR
        self.f_e = Y_O2_AIR
        self._key: tuple[float, float, float, float, float, float] | None = None
        self._mf: float | None = None
        self._masses: GasMasses | None = None
        self._coef: Coefficients | None = None

    def coefficients_for(
        self, p_i: float, t_i: float, p_e: float, t_e: float, speed_rpm: float, eta_v: float, m_f: float
    ) -> Coefficients:
        """C1..C7 for these signals; gas masses and coefficients are cached separately on their inputs."""
        key = (p_i, t_i, p_e, t_e, speed_rpm, eta_v)
        masses = self._masses
        if key != self._key or masses is None:  # masses is None only while _key is None
            masses = self._masses = gas_masses(self.geom, p_i, t_i, p_e, t_e, speed_rpm, eta_v)
            self._key = key
            self._mf = None
        coef = self._coef
        if m_f != self._mf or coef is None:  # coef is None only while _mf is None
            coef = self._coef = coefficients(masses, m_f, self.closure, self.geom.exhaust_events_per_step)
            self._mf = m_f
        return coef

    @property
    def masses(self) -> GasMasses | None:
        """Gas masses of the last evaluated cycle."""
        return self._masses

    def reset_to_fixed_point(
        self, p_i: float, t_i: float, p_e: float, t_e: float, speed_rpm: float, eta_v: float, f_i: float, m_f: float
    ) -> None:
        """Put the state at its steady state for these inputs."""
        c = self.coefficients_for(p_i, t_i, p_e, t_e, speed_rpm, eta_v, m_f)
        self.f_c, self.f_e = fixed_point(c, f_i, m_f)

    def step(
        self, p_i: float, t_i: float, p_e: float, t_e: float, speed_rpm: float, eta_v: float, f_i: float, m_f: float
    ) -> float:
        """Advance one engine cycle with fuel ``m_f`` (kg) and return the new F_e (eqs 8, 9).

        :raises ModelInputError: non-physical inputs, F_i outside [0, 1], or a rich cycle
            (m_c F_c < lambda_s m_f: eq 3 needs excess O2).
        """
        c1, c2, c3, c4, c5, c6, c7 = self.coefficients_for(p_i, t_i, p_e, t_e, speed_rpm, eta_v, m_f)
        if not (0.0 <= f_i <= 1.0):
            raise ModelInputError("F_i", f_i, "intake O2 mass fraction must be in [0, 1]")
        f_c, f_e = self.f_c, self.f_e
        # _masses: set by coefficients_for (above), typed Optional for the state before the first call
        if self._masses.m_c * f_c < LAMBDA_S * m_f:  # type: ignore[union-attr]
            raise ModelInputError("m_f", m_f, "rich mixture: m_c F_c < lambda_s m_f (combustion model needs O2 excess)")
        self.f_c = c1 * f_c + c2 * f_e + c3 * f_i + c4 * m_f
        self.f_e = c5 * f_c + c6 * f_e + c7 * m_f
        return self.f_e


# --- lambda <-> O2 (SPEC section 7) -------------------------------------------------------------


def lambda_to_o2(lam: float) -> float:
    """Exhaust O2 mass fraction from a wideband lambda reading (complete lean combustion).

    F_e = lambda_s (lambda - 1) / (lambda AFR_st + 1).
    """
    if not (1.0 <= lam < math.inf):
        raise ModelInputError("lambda", lam, "must be finite and >= 1 (lean)")
    return LAMBDA_S * (lam - 1.0) / (lam * AFR_ST + 1.0)


def o2_to_lambda(f_e: float) -> float:
    """Inverse of :func:`lambda_to_o2`: lambda = (Y AFR_st + F_e) / (AFR_st (Y - F_e))."""
    if not (0.0 <= f_e < Y_O2_AIR):
        raise ModelInputError("F_e", f_e, f"exhaust O2 mass fraction must be in [0, {Y_O2_AIR})")
    return (Y_O2_AIR * AFR_ST + f_e) / (AFR_ST * (Y_O2_AIR - f_e))


def o2_mole_to_mass(x_o2: float, molar_mass_exhaust: float = M_EXHAUST) -> float:
    """O2 mass fraction from a wet O2 mole fraction (0..1): F = x M_O2 / M_exh."""
    if not (0.0 <= x_o2 <= 1.0):
        raise ModelInputError("x_O2", x_o2, "O2 mole fraction must be in [0, 1]")
    return x_o2 * M_O2 / molar_mass_exhaust


# --- the same equations on arrays (one value per noise seed; railcal.sim.offline's ensemble) -----


def _positive_array(name: str, value: FloatOrArray) -> None:
    import numpy as np

    v = np.asarray(value, dtype=float)
    if not np.all((0.0 < v) & (v < math.inf)):
        raise ModelInputError(name, float(v.flat[np.argmin((0.0 < v) & (v < math.inf))]), "must be a finite number > 0")


def gas_masses_array(geom: EngineGeometry, p_i: FloatOrArray, t_i: FloatOrArray, p_e: FloatOrArray,
                     t_e: FloatOrArray, speed_rpm: FloatOrArray, eta_v: float) -> GasMasses[FloatOrArray]:
    """:func:`gas_masses` (eqs 21-27) element-wise on arrays of signals (numpy broadcasting).

    :raises ModelInputError: as :func:`gas_masses`, if any element fails.
    """
    import numpy as np

    for name, v in (("p_i", p_i), ("T_i", t_i), ("p_e", p_e), ("T_e", t_e), ("speed_rpm", speed_rpm)):
        _positive_array(name, v)
    if not (0.0 < eta_v <= 1.0):
        raise ModelInputError("eta_v", eta_v, "volumetric efficiency must be in (0, 1]")
    d_i = p_i / (R_AIR * t_i)  # (21)-(24) as in gas_masses
    m_c = d_i * geom.v_ivc_m3
    m_e = p_e * geom.exhaust_manifold_volume_m3 / (R_AIR * t_e)
    m_ic = eta_v * m_c
    dp = p_e - p_i
    dm_rest_b = np.copysign(1.0, dp) * geom.piston_area_m2 * np.sqrt(2.0 * d_i * np.abs(dp)) * geom.k2_rad / (
        2.0 * math.pi * speed_rpm / 60.0)  # (27)
    m_ec = np.maximum(d_i * geom.k1_m3 + dm_rest_b, 0.0)  # (25), (26)
    if np.any(m_c - m_ic - m_ec < 0.0):
        raise ModelInputError("eta_v", eta_v, "residual gas would be negative: eta_v too large for 1 - m_ec/m_c")
    return GasMasses(m_c, m_e, m_ic, m_ec)


def coefficients_array(g: GasMasses[FloatOrArray], m_f: FloatOrArray, closure: Closure = "eq5",
                       n_ev: int = 1) -> Coefficients[FloatOrArray]:
    """:func:`coefficients` (eqs 10-16, beta form of SPEC 2.5) element-wise on arrays.

    :raises ModelInputError: as :func:`coefficients`, if any element fails.
    """
    import numpy as np

    mf = np.asarray(m_f, dtype=float)
    if not np.all((0.0 <= mf) & (mf < math.inf)):
        raise ModelInputError("m_f", float(np.min(mf)), "fuel mass must be finite and >= 0")
    m_c, m_e, m_ic, m_ec = g
    m_ce = m_ic + m_ec + m_f if closure == "eq5" else m_ic + m_ec + 0.0 * mf  # (5) or (30)
    beta = m_ce / m_e
    if not np.all((0.0 <= beta) & (beta <= 1.0)):
        raise ModelInputError("m_ce/m_e", float(np.max(beta)), "exhaust mass exchange ratio must lie in [0, 1]")
    if n_ev != 1:
        beta = 1.0 - (1.0 - beta) ** n_ev
    m = m_c + m_f
    return Coefficients(1.0 - (m_ce - beta * m_ec) / m, m_ec * (1.0 - beta) / m_c, m_ic / m_c + 0.0 * m,
                        -LAMBDA_S * (m - m_ce + beta * m_ec) / (m_c * m), beta * m_c / m, 1.0 - beta,
                        -beta * LAMBDA_S / m)


def fixed_point_array(c: Coefficients[FloatOrArray], f_i: FloatOrArray,
                      m_f: FloatOrArray) -> tuple[FloatOrArray, FloatOrArray]:
    """:func:`fixed_point` element-wise on arrays: (F_c*, F_e*)."""
    import numpy as np

    if not np.all((0.0 <= np.asarray(f_i)) & (np.asarray(f_i) <= 1.0)):
        raise ModelInputError("F_i", float(np.min(f_i)), "intake O2 mass fraction must be in [0, 1]")
    c1, c2, c3, c4, c5, c6, c7 = c
    b1 = c3 * f_i + c4 * m_f
    b2 = c7 * m_f
    a11, a12, a21, a22 = 1.0 - c1, -c2, -c5, 1.0 - c6
    det = a11 * a22 - a12 * a21
    return (b1 * a22 - a12 * b2) / det, (a11 * b2 - a21 * b1) / det
