"""Unit conversion of decoded CAN signals to SI (Pa, K, kg, s, rpm, mass fraction).

A conversion is linear, si = scale * x + offset; gauge pressures add the ambient pressure.

Fuel quantity: ECUs carry the commanded fuel either as a mass per stroke (``mg/st``, ``mg/stroke``)
or as a volume per stroke (``mm3/st``, Bosch's ``mm3/Hub``). A volume unit has the dimension
``"volume"`` (m^3) in the table; where a mass is expected (``fuel_desired``, the fuel axis of a map)
:func:`to_si` converts it with the fuel density, m = rho_fuel * V::

    1 mm3/st * 832 kg/m3 = 1e-9 m3 * 832 kg/m3 = 0.832 mg/st

The default density is that of diesel fuel at 15 degC, :data:`DIESEL_DENSITY_15C_KG_M3`: EN 590
(automotive diesel) requires 820.0-845.0 kg/m3 at 15 degC for temperate climates (arctic grades
from 800 kg/m3); 832 kg/m3 lies mid-range and is a common market value. Density falls by about
0.7 kg/m3 per K, so a fuel that the ECU meters at 60 degC is about 3 % lighter: give the bench fuel's
density (certificate of analysis, at the ECU's reference temperature) where the ECU's volume is
the one it meters.
"""

from __future__ import annotations

from typing import NamedTuple

from railcal.errors import ConfigError

DIESEL_DENSITY_15C_KG_M3 = 832.0
"""Default fuel density for volume units, kg/m^3: diesel at 15 degC, mid-range of EN 590's
820.0-845.0 kg/m^3 (temperate climate grades; density measured by EN ISO 3675 / EN ISO 12185)."""

FUEL_DENSITY_RANGE_KG_M3 = (500.0, 1200.0)
"""Plausible fuel densities, kg/m^3 (exclusive): from LPG/light naphtha to heavy fuel oil; the same
bounds as :class:`railcal.settings.InjectorSection`'s ``fuel_density_kg_m3``."""


class Linear(NamedTuple):
    scale: float
    offset: float = 0.0

    def __call__(self, x: float) -> float:
        return self.scale * x + self.offset

    def inverse(self, si: float) -> float:
        return (si - self.offset) / self.scale


_UNITS: dict[str, tuple[str, Linear]] = {}
_SPELLING: dict[str, str] = {}

PER_STROKE = ("/st", "/str", "/stroke", "/cyl", "/hub")
"""Suffixes of a fuel quantity per stroke of one cylinder (all its injections); ``Hub`` is German."""


def _add(dimension: str, conv: Linear, *names: str) -> None:
    for n in names:
        _UNITS[n.lower()] = (dimension, conv)
        _SPELLING.setdefault(n.lower(), n)


def _per_stroke(*bases: str) -> tuple[str, ...]:
    """``mm3`` -> ``mm3/st``, ``mm3/str``, ``mm3/stroke``, ``mm3/cyl``, ``mm3/hub``."""
    return tuple(f"{b}{s}" for b in bases for s in PER_STROKE)


_add("pressure", Linear(1.0), "Pa")
_add("pressure", Linear(100.0), "hPa", "mbar")
_add("pressure", Linear(1e3), "kPa")
_add("pressure", Linear(1e5), "bar")
_add("pressure", Linear(1e6), "MPa")
_add("pressure", Linear(6894.757293168), "psi")
_add("temperature", Linear(1.0), "K")
_add("temperature", Linear(1.0, 273.15), "degC", "°C", "C", "deg C", "Celsius")
_add("temperature", Linear(5.0 / 9.0, 273.15 - 32.0 * 5.0 / 9.0), "degF", "°F", "F")
_add("mass", Linear(1.0), "kg")
_add("mass", Linear(1e-3), "g")
_add("mass", Linear(1e-6), "mg", *_per_stroke("mg"))
_add("volume", Linear(1.0), "m3", "m^3", "m³")
_add("volume", Linear(1e-9), "mm3", "mm^3", "mm³", "ul", "µl", "uL", "µL",
     *_per_stroke("mm3", "mm^3", "mm³", "ul", "µl"))
_add("speed", Linear(1.0), "rpm", "1/min", "min-1", "U/min")
_add("ratio", Linear(1.0), "-", "frac", "1", "ratio", "lambda")
_add("ratio", Linear(0.01), "%", "pct")
_add("time", Linear(1.0), "s")
_add("time", Linear(1e-3), "ms")
_add("time", Linear(1e-6), "us", "µs")
_add("count", Linear(1.0), "", "cycles", "count", "counts", "enum")

DIMENSIONS = {"pressure", "temperature", "mass", "volume", "speed", "ratio", "time", "count"}


def unit_names() -> dict[str, list[str]]:
    """The known unit names by dimension, as first spelled in the table (matching is case-insensitive)."""
    out: dict[str, list[str]] = {}
    for key, (dim, _) in _UNITS.items():
        out.setdefault(dim, []).append(_SPELLING[key])
    return out


def lookup(unit: str) -> tuple[str, Linear]:
    """(dimension, conversion to SI) of a unit name; raises :class:`ConfigError` if unknown.

    A volume unit (``mm3/st``) is returned as ``"volume"`` in m^3; :func:`to_si` and
    :func:`mass_conversion` turn it into a mass.
    """
    try:
        return _UNITS[unit.strip().lower()]
    except KeyError:
        known = ", ".join(sorted({k for k in _UNITS if k}))
        raise ConfigError(f"unknown unit {unit!r} (known: {known})") from None


def check_fuel_density(fuel_density_kg_m3: float) -> float:
    """``fuel_density_kg_m3`` if plausible (:data:`FUEL_DENSITY_RANGE_KG_M3`); raises :class:`ConfigError`."""
    lo, hi = FUEL_DENSITY_RANGE_KG_M3
    if not lo < fuel_density_kg_m3 < hi:  # also refuses NaN
        raise ConfigError(f"fuel density {fuel_density_kg_m3!r} kg/m3 is implausible (expected {lo:g} < rho < {hi:g})")
    return fuel_density_kg_m3


def mass_conversion(unit: str, fuel_density_kg_m3: float = DIESEL_DENSITY_15C_KG_M3) -> Linear:
    """Conversion of a fuel quantity in ``unit`` (a mass or a volume per stroke) to kg.

    A volume is converted with m = rho_fuel * V.

    :param fuel_density_kg_m3: rho_fuel, kg/m^3; used only for volume units.
    :raises ConfigError: unknown unit, neither a mass nor a volume, or an implausible density.
    """
    dim, conv = lookup(unit)
    if dim == "mass":
        return conv
    if dim == "volume":
        rho = check_fuel_density(fuel_density_kg_m3)
        return Linear(conv.scale * rho, conv.offset * rho)
    raise ConfigError(f"unit {unit!r} is a {dim}, expected a mass or a volume of fuel")


def to_si(unit: str, dimension: str, relative: bool = False, ambient_pa: float = 101325.0,
          fuel_density_kg_m3: float = DIESEL_DENSITY_15C_KG_M3) -> Linear:
    """Conversion from ``unit`` to the SI unit of ``dimension``; gauge pressure if ``relative``.

    Where a mass is expected, a volume unit (``mm3/st``) is accepted and converted with the fuel
    density (:func:`mass_conversion`).

    :param fuel_density_kg_m3: rho_fuel for volume units where a mass is expected, kg/m^3
        (default: diesel at 15 degC, :data:`DIESEL_DENSITY_15C_KG_M3`).
    :raises ConfigError: unknown unit, wrong dimension, ``relative`` on a non-pressure, or an
        implausible density.
    """
    dim, conv = lookup(unit)
    if dimension == "mass" and dim == "volume":
        conv = mass_conversion(unit, fuel_density_kg_m3)
    elif dim != dimension and not (dimension == "ratio" and dim == "count" and unit.strip() == ""):
        raise ConfigError(f"unit {unit!r} is a {dim}, expected a {dimension}")
    if relative:
        if dimension != "pressure":
            raise ConfigError("relative=true only applies to pressures")
        conv = Linear(conv.scale, conv.offset + ambient_pa)
    return conv
