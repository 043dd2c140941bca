"""Operating-point cells: a grid over engine speed and fuel demand, each with its own theta."""

from __future__ import annotations

import bisect
from collections.abc import Sequence


def cell_index(speed_edges_rpm: Sequence[float], fuel_edges_mg: Sequence[float], speed_rpm: float,
               fuel_mg: float) -> int:
    """Row-major cell number: speed band i (edges split bands), fuel band j -> i * (n_fuel) + j."""
    i = bisect.bisect_right(speed_edges_rpm, speed_rpm)
    j = bisect.bisect_right(fuel_edges_mg, fuel_mg)
    return i * (len(fuel_edges_mg) + 1) + j
