"""The engine-cycle time base shared by the daemon, the simulators and the tools.

A four-stroke engine cycle is two crankshaft revolutions: it lasts ``120 / N_e`` seconds at ``N_e``
rpm. The lambda sensor's first-order lag with time constant ``tau`` becomes, sampled once per
cycle, the pole ``a = exp(-T_cycle / tau)`` (SPEC 6.7).
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np

Speed = TypeVar("Speed", float, np.ndarray)


def cycle_time_s(rpm: Speed) -> Speed:
    """Duration of one four-stroke engine cycle at ``rpm`` (a number or an array), s (``120 / N_e``)."""
    return 120.0 / rpm


def lag_pole(tau_s: float, cycle_s: float) -> float:
    """Per-cycle pole ``exp(-T_cycle / tau)`` of a first-order lag; 0 for no lag (``tau_s <= 0``)."""
    return math.exp(-cycle_s / tau_s) if tau_s > 0 else 0.0
