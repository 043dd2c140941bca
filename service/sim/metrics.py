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


def fuel_summary(desired_mg: np.ndarray, actual_mg: np.ndarray, activation: int, tail: int = 300,
                 window: int = 10) -> dict:
    """Before/after fuel, steady-state error and cycles to the 1 % and 0.5 % bands.

    "After" is the mean over the last ``tail`` *fuelled* cycles (fuel cut-off phases excluded).
    """
    n = len(actual_mg)
    lo = min(20, max(activation - 1, 0))
    before = float(np.mean(actual_mg[lo:activation])) if activation > lo else float("nan")
    fuelled = np.nonzero(desired_mg > 0)[0]
    last = fuelled[-tail:] if fuelled.size else np.arange(max(n - tail, 0), n)
    after = float(np.mean(actual_mg[last]))
    desired_after = float(np.mean(desired_mg[last]))
    ratio = np.ones(n)
    ratio[fuelled] = actual_mg[fuelled] / desired_mg[fuelled]
    resid = actual_mg[last] - desired_mg[last]
    # trailing mean over one iteration (``window`` cycles): the fuel error a noisy sensor lets one see
    kernel = np.ones(window) / window
    smooth = np.convolve(ratio, kernel)[:n]
    smooth[: window - 1] = ratio[: window - 1]
    return {
        "desired_fuel_mg": desired_after,
        "fuel_mg_before": before,
        "fuel_mg_after": after,
        "fuel_error_pct_after": 100.0 * (after / desired_after - 1.0) if desired_after > 0 else float("nan"),
        "fuel_rms_mg_after": float(np.sqrt(np.mean(resid**2))) if resid.size else float("nan"),
        "fuel_p2p_mg_before": float(np.ptp(actual_mg[lo:activation])) if activation > lo else float("nan"),
        "fuel_p2p_mg_after": float(np.ptp(actual_mg[last])),
        "cycles_to_1pct": cycles_to_band(ratio, activation, 0.01),
        "cycles_to_0_5pct": cycles_to_band(ratio, activation, 0.005),
        "cycles_to_1pct_iteration_mean": cycles_to_band(smooth, activation, 0.01),
    }
