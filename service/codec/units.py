"""Unit conversion of decoded CAN signals to SI (Pa, K, kg, s, rpm, mass fraction).

A conversion is linear, si = scale * x + offset; gauge pressures add the ambient pressure.
"""

from __future__ import annotations

from typing import NamedTuple

from railcal.errors import ConfigError


class Linear(NamedTuple):
    scale: float
    offset: float = 0.0

    def __call__(self, x: float) -> float:
        return self.scale * x + self.offset

    def inverse(self, si: float) -> float:
        return (si - self.offset) / self.scale


_UNITS: dict[str, tuple[str, Linear]] = {}


def _add(dimension: str, conv: Linear, *names: str) -> None:
    for n in names:
        _UNITS[n.lower()] = (dimension, conv)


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
_add("mass", Linear(1e-6), "mg", "mg/str", "mg/stroke", "mg/cyl")
_add("speed", Linear(1.0), "rpm", "1/min", "min-1", "U/min")
_add("ratio", Linear(1.0), "-", "frac", "1", "ratio", "lambda")
_add("ratio", Linear(0.01), "%", "pct")
_add("time", Linear(1.0), "s")
_add("time", Linear(1e-3), "ms")
_add("time", Linear(1e-6), "us", "µs")
_add("count", Linear(1.0), "", "cycles", "count", "counts", "enum")

DIMENSIONS = {"pressure", "temperature", "mass", "speed", "ratio", "time", "count"}


def lookup(unit: str) -> tuple[str, Linear]:
    """(dimension, conversion to SI) of a unit name; raises :class:`ConfigError` if unknown."""
    try:
        return _UNITS[unit.strip().lower()]
    except KeyError:
        known = ", ".join(sorted({k for k in _UNITS if k}))
        raise ConfigError(f"unknown unit {unit!r} (known: {known})") from None


def to_si(unit: str, dimension: str, relative: bool = False, ambient_pa: float = 101325.0) -> Linear:
    """Conversion from ``unit`` to the SI unit of ``dimension``; gauge pressure if ``relative``."""
    dim, conv = lookup(unit)
    if dim != dimension and not (dimension == "ratio" and dim == "count" and unit.strip() == ""):
        raise ConfigError(f"unit {unit!r} is a {dim}, expected a {dimension}")
    if relative:
        if dimension != "pressure":
            raise ConfigError("relative=true only applies to pressures")
        conv = Linear(conv.scale, conv.offset + ambient_pa)
    return conv
