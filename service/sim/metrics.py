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


def fuel_ratio(desired_mg: np.ndarray, actual_mg: np.ndarray) -> np.ndarray:
    """Delivered/desired fuel per cycle; 1 in fuel cut-off (desired 0)."""
    ratio = np.ones(len(actual_mg))
    fuelled = desired_mg > 0
    ratio[fuelled] = actual_mg[fuelled] / desired_mg[fuelled]
    return ratio


def tail_cycles(desired_mg: np.ndarray, tail: int = 300) -> np.ndarray:
    """Indices of the last ``tail`` fuelled cycles (all of the last ``tail`` if none is fuelled)."""
    n = len(desired_mg)
    fuelled = np.nonzero(desired_mg > 0)[0]
    return fuelled[-tail:] if fuelled.size else np.arange(max(n - tail, 0), n)


def fuel_rms_after(desired_mg: np.ndarray, actual_mg: np.ndarray, tail: int = 300) -> float:
    """RMS of delivered - desired fuel over the last ``tail`` fuelled cycles (mg)."""
    last = tail_cycles(desired_mg, tail)
    resid = actual_mg[last] - desired_mg[last]
    return float(np.sqrt(np.mean(resid**2))) if resid.size else float("nan")


def fuel_summary(desired_mg: np.ndarray, actual_mg: np.ndarray, activation: int, tail: int = 300,
                 window: int = 10) -> dict:
    """Before/after fuel, steady-state error and cycles to the 1 % and 0.5 % bands.

    "After" is the mean over the last ``tail`` *fuelled* cycles (fuel cut-off phases excluded).
    """
    n = len(actual_mg)
    lo = min(20, max(activation - 1, 0))
    before = float(np.mean(actual_mg[lo:activation])) if activation > lo else float("nan")
    last = tail_cycles(desired_mg, tail)
    after = float(np.mean(actual_mg[last]))
    desired_after = float(np.mean(desired_mg[last]))
    ratio = fuel_ratio(desired_mg, actual_mg)
    # trailing mean over one iteration (``window`` cycles): the fuel error a noisy sensor lets one see
    kernel = np.ones(window) / window
    smooth = np.convolve(ratio, kernel)[:n]
    smooth[: window - 1] = ratio[: window - 1]
    return {
        "desired_fuel_mg": desired_after,
        "fuel_mg_before": before,
        "fuel_mg_after": after,
        "fuel_error_pct_after": 100.0 * (after / desired_after - 1.0) if desired_after > 0 else float("nan"),
        "fuel_rms_mg_after": fuel_rms_after(desired_mg, actual_mg, tail),
        "fuel_p2p_mg_before": float(np.ptp(actual_mg[lo:activation])) if activation > lo else float("nan"),
        "fuel_p2p_mg_after": float(np.ptp(actual_mg[last])),
        "cycles_to_1pct": cycles_to_band(ratio, activation, 0.01),
        "cycles_to_0_5pct": cycles_to_band(ratio, activation, 0.005),
        "cycles_to_1pct_iteration_mean": cycles_to_band(smooth, activation, 0.01),
    }


def ensemble_figures(desired_mg: np.ndarray, actual_runs: np.ndarray, activation: int, tail: int = 300) -> dict:
    """Convergence of the expected response: the bands on the run-mean fuel, the spread per run.

    :param actual_runs: delivered fuel, one row per noise realisation (same schedule, same gains).
    ``cycles_to_1pct`` / ``cycles_to_0_5pct`` are :func:`cycles_to_band` on the ratio of the
    per-cycle mean over the runs (same activation and bands as :func:`fuel_summary`);
    ``fuel_rms_mg_after_mean`` / ``_max`` are the mean and maximum of each run's own
    ``fuel_rms_mg_after``, i.e. the noise is averaged out of the convergence figure only.
    """
    runs = np.atleast_2d(np.asarray(actual_runs, dtype=float))
    ratio = fuel_ratio(desired_mg, runs.mean(axis=0))
    rms = np.array([fuel_rms_after(desired_mg, a, tail) for a in runs])
    return {
        "runs": int(runs.shape[0]),
        "cycles_to_1pct": cycles_to_band(ratio, activation, 0.01),
        "cycles_to_0_5pct": cycles_to_band(ratio, activation, 0.005),
        "fuel_rms_mg_after_mean": float(np.mean(rms)),
        "fuel_rms_mg_after_max": float(np.max(rms)),
    }
