"""Engine geometry and the valve-overlap integrals K1, K2 (eqs 28, 29; SPEC 2.7 and appendix A).

Crank angle phi in degrees, 0 = gas-exchange TDC, intake stroke 0..180. The overlap integrals are
computed once per engine from its geometry; the per-cycle back-flow (eqs 25-27) is in
:mod:`railcal.numerics.o2model`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from railcal.errors import ModelInputError


@dataclass(frozen=True)
class EngineGeometry:
    """Geometry and valve events of one cylinder, plus the manifold volumes.

    :param n_cyl: number of cylinders.
    :param bore_m: bore, m.
    :param stroke_m: stroke, m.
    :param conrod_m: connecting-rod length, m.
    :param compression_ratio: geometric compression ratio, -.
    :param ivo_deg: intake valve opening, crank deg (negative = before gas-exchange TDC).
    :param evc_deg: exhaust valve closing, crank deg.
    :param ivc_deg: intake valve closing, crank deg.
    :param overlap_area_ratio: peak effective valve flow area over the overlap, divided by the
        piston area A_K (linear ramps, appendix A), -.
    :param exhaust_manifold_volume_m3: V_e, m^3 (lumped, eq 22).
    :param intake_manifold_volume_m3: V_int, m^3 (plant EGR mixing only).
    :param exhaust_events_per_step: n_ev of SPEC 2.8 (1 = the paper's form).
    """

    n_cyl: int = 8
    bore_m: float = 0.098
    stroke_m: float = 0.106
    conrod_m: float = 0.170
    compression_ratio: float = 17.5
    ivo_deg: float = -6.0
    evc_deg: float = 18.0
    ivc_deg: float = 215.0
    overlap_area_ratio: float = 0.010
    exhaust_manifold_volume_m3: float = 2.5e-3
    intake_manifold_volume_m3: float = 4.0e-3
    exhaust_events_per_step: int = 1
    # derived, filled in __post_init__
    piston_area_m2: float = field(init=False)
    v_ivc_m3: float = field(init=False)
    k1_m3: float = field(init=False)
    k2_rad: float = field(init=False)

    def __post_init__(self) -> None:
        for name in ("bore_m", "stroke_m", "conrod_m", "exhaust_manifold_volume_m3",
                     "intake_manifold_volume_m3", "overlap_area_ratio"):
            value = getattr(self, name)
            if not (value > 0.0) or not math.isfinite(value):
                raise ModelInputError(name, value, "must be a finite number > 0")
        if not self.compression_ratio > 1.0:
            raise ModelInputError("compression_ratio", self.compression_ratio, "must be > 1")
        if self.n_cyl < 1 or self.exhaust_events_per_step < 1:
            raise ModelInputError("n_cyl", self.n_cyl, "n_cyl and exhaust_events_per_step must be >= 1")
        if not self.ivo_deg < self.evc_deg:
            raise ModelInputError("ivo_deg", self.ivo_deg, "IVO must come before EVC (valve overlap)")
        if 2.0 * self.conrod_m <= self.stroke_m:
            raise ModelInputError("conrod_m", self.conrod_m, "must exceed half the stroke")
        set_ = object.__setattr__
        set_(self, "piston_area_m2", math.pi * self.bore_m**2 / 4.0)
        set_(self, "v_ivc_m3", float(self.volume_m3(self.ivc_deg)))
        k1, k2 = overlap_integrals(self)
        set_(self, "k1_m3", k1)
        set_(self, "k2_rad", k2)

    @property
    def displacement_m3(self) -> float:
        """Swept volume of one cylinder, m^3."""
        return self.piston_area_m2 * self.stroke_m

    def volume_m3(self, phi_deg: np.ndarray | float) -> np.ndarray | float:
        """Cylinder volume V(phi) of the slider-crank, m^3 (appendix A)."""
        a = self.stroke_m / 2.0
        r = self.conrod_m / a
        phi = np.radians(phi_deg)
        v_c = self.displacement_m3 / (self.compression_ratio - 1.0)
        return v_c + self.piston_area_m2 * a * (r + 1.0 - np.cos(phi) - np.sqrt(r**2 - np.sin(phi) ** 2))

    def dvolume_dphi(self, phi_deg: np.ndarray | float) -> np.ndarray | float:
        """dV/dphi, m^3 per radian (appendix A)."""
        a = self.stroke_m / 2.0
        r = self.conrod_m / a
        phi = np.radians(phi_deg)
        return self.piston_area_m2 * a * np.sin(phi) * (1.0 + np.cos(phi) / np.sqrt(r**2 - np.sin(phi) ** 2))


def overlap_integrals(geom: EngineGeometry, points: int = 2001) -> tuple[float, float]:
    """K1 (eq 28, m^3) and K2 (eq 29, rad) over the valve overlap IVO..EVC.

    Effective areas are linear ramps (appendix A): alpha_exh = a_ov (1 - s), alpha_int = a_ov s,
    s = (phi - IVO)/(EVC - IVO). K2 uses the series-orifice area A1 A2 / sqrt(A1^2 + A2^2)
    (SPEC 2.7, eq 29 reconstructed). Trapezoid rule on ``points`` samples, phi in radians.
    """
    phi_deg = np.linspace(geom.ivo_deg, geom.evc_deg, points)
    s = (phi_deg - geom.ivo_deg) / (geom.evc_deg - geom.ivo_deg)
    a_exh = geom.overlap_area_ratio * (1.0 - s)
    a_int = geom.overlap_area_ratio * s
    sq = a_exh**2 + a_int**2
    phi = np.radians(phi_deg)
    k1 = np.trapezoid(geom.dvolume_dphi(phi_deg) * a_exh**2 / sq, phi)
    k2 = np.trapezoid(a_exh * a_int / np.sqrt(sq), phi)
    return float(k1), float(k2)
