"""Injector flow model with the correction factor theta (eqs 31, 32, 44; SPEC section 3).

    m_f = theta * c_d * A * ET * sqrt(2 rho_fuel |dP|) * sgn(dP)          (32)

dP = rail pressure - in-cylinder pressure at injection (Pa), ET the energising time (s). The factor 2
is Bernoulli's; it cancels in every ratio the learning uses (SPEC 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from railcal.errors import ModelInputError


@dataclass(frozen=True, slots=True)
class Injector:
    """Nominal orifice injector.

    :param discharge_coefficient: c_d, -.
    :param area_m2: nozzle flow area A, m^2.
    :param fuel_density_kg_m3: rho_fuel, kg/m^3.
    """

    discharge_coefficient: float
    area_m2: float
    fuel_density_kg_m3: float

    def __post_init__(self) -> None:
        for name in ("discharge_coefficient", "area_m2", "fuel_density_kg_m3"):
            v = getattr(self, name)
            if not (0.0 < v < math.inf):
                raise ModelInputError(name, v, "must be a finite number > 0")

    @property
    def flow_constant(self) -> float:
        """c_d A sqrt(2 rho_fuel): fuel mass = flow_constant * ET * sqrt(dP), kg/(s Pa^0.5)."""
        return self.discharge_coefficient * self.area_m2 * math.sqrt(2.0 * self.fuel_density_kg_m3)

    def fuel_mass(self, et_s: float, dp_pa: float, theta: float = 1.0) -> float:
        """Injected fuel mass (kg) for energising time ``et_s`` (s) at pressure difference ``dp_pa`` (eq 32)."""
        if not (0.0 <= et_s < math.inf):
            raise ModelInputError("ET", et_s, "energising time must be finite and >= 0")
        if not math.isfinite(dp_pa):
            raise ModelInputError("dP", dp_pa, "must be finite")
        if not (0.0 < theta < math.inf):
            raise ModelInputError("theta", theta, "must be finite and > 0")
        return theta * self.flow_constant * et_s * math.copysign(math.sqrt(abs(dp_pa)), dp_pa)

    def energising_time(self, m_f: float, dp_pa: float, theta: float = 1.0) -> float:
        """Inverse of (32): ET (s) that delivers ``m_f`` (kg) at ``dp_pa`` according to the model with ``theta``.

        :raises ModelInputError: dP <= 0 (no injection possible), theta <= 0 or a negative mass.
        """
        if not (0.0 < dp_pa < math.inf):
            raise ModelInputError("dP", dp_pa, "rail minus cylinder pressure must be > 0 to inject")
        if not (0.0 < theta < math.inf):
            raise ModelInputError("theta", theta, "must be finite and > 0")
        if not (0.0 <= m_f < math.inf):
            raise ModelInputError("m_f", m_f, "fuel mass must be finite and >= 0")
        return m_f / (theta * self.flow_constant * math.sqrt(dp_pa))


def flow_ratio(real: Injector, model: Injector, dp_true_pa: float, dp_sensor_pa: float) -> float:
    """Real/model delivered-fuel ratio at the same ET: the theta the EILC should converge to (SPEC 3)."""
    return (real.flow_constant * math.sqrt(dp_true_pa)) / (model.flow_constant * math.sqrt(dp_sensor_pa))
