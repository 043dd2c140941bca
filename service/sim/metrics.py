"""Summary figures of a closed-loop run, defined as in SPEC appendix A ("Figures")."""

from __future__ import annotations

import numpy as np


def cycles_to_band(ratio: np.ndarray, activation: int, band: float, min_tail: int = 200) -> int:
    """Cycles after ``activation`` after which |ratio - 1| stays within ``band`` until the end.

    :param ratio: delivered/desired fuel per cycle.
    :returns: the cycle count, or -1 if that final in-band stretch is shorter than ``min_tail``.
    """
    outside = np.nonzero(~(np.abs(ratio - 1.0) <= band))[0]  # NaN counts as outside
    first_ok = int(outside[-1]) + 1 if outside.size else 0
    first_ok = max(first_ok, activation)
    if len(ratio) - first_ok < min_tail:
        return -1
    return first_ok - activation


def fuel_summary(desired_mg: np.ndarray, actual_mg: np.ndarray, activation: int, tail: int = 300) -> dict:
    """Before/after fuel, steady-state error and cycles to the 1 % and 0.5 % bands."""
    n = len(actual_mg)
    lo = min(20, max(activation - 1, 0))
    before = float(np.mean(actual_mg[lo:activation])) if activation > lo else float("nan")
    tail = min(tail, n)
    after = float(np.mean(actual_mg[n - tail:]))
    desired_after = float(np.mean(desired_mg[n - tail:]))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(desired_mg > 0, actual_mg / np.where(desired_mg > 0, desired_mg, 1.0), 1.0)
    fuelled = desired_mg[n - tail:] > 0
    resid = (actual_mg[n - tail:] - desired_mg[n - tail:])[fuelled]
    return {
        "desired_fuel_mg": desired_after,
        "fuel_mg_before": before,
        "fuel_mg_after": after,
        "fuel_error_pct_after": 100.0 * (after / desired_after - 1.0) if desired_after > 0 else float("nan"),
        "fuel_rms_mg_after": float(np.sqrt(np.mean(resid**2))) if resid.size else float("nan"),
        "fuel_p2p_mg_before": float(np.ptp(actual_mg[lo:activation])) if activation > lo else float("nan"),
        "cycles_to_1pct": cycles_to_band(ratio, activation, 0.01),
        "cycles_to_0_5pct": cycles_to_band(ratio, activation, 0.005),
    }
