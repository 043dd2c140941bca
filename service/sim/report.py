"""What the run commands (simulate, demo, replay, ecu-sim) report, and the command-line overrides
of a scenario they run.

"Never" has one spelling per medium: ``None`` in a summary (``null`` in JSON), ``"never"`` in text.
The figures of :mod:`railcal.sim.metrics` and :mod:`railcal.sim.offline` still return -1 for "never
reached" (``cycles_to_band``, ``diagnostic_cycle``), and :func:`railcal.numerics.tuning.step_cycles`
its horizon for a step that does not settle; :func:`never_as_none` turns those into None before a
summary leaves railcal.
"""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np

from railcal.numerics.tuning import step_cycles
from railcal.scenario import Scenario

NEVER_KEYS = ("diagnostic_cycle", "diagnostic_cleared_cycle")
"""Summary keys besides ``cycles_to_*`` where -1 means "never"."""

STEP_HORIZON: int = inspect.signature(step_cycles).parameters["horizon"].default
"""What ``step_cycles`` returns for a step that does not settle (``expected_cycles_to_*`` keys)."""


def _never(key: str, v: Any) -> bool:
    if not isinstance(v, int) or isinstance(v, bool):
        return False
    if key.startswith("expected_cycles_to_"):
        return v >= STEP_HORIZON
    return (key.startswith("cycles_to_") or key in NEVER_KEYS) and v < 0


def never_as_none(summary: Any) -> Any:
    """A copy of ``summary`` with every "never" sentinel replaced by None, at any depth: -1 in
    ``cycles_to_*`` and ``diagnostic_cycle``, the step horizon in ``expected_cycles_to_*``."""
    if isinstance(summary, dict):
        return {k: None if _never(k, v) else never_as_none(v) for k, v in summary.items()}
    if isinstance(summary, list):
        return [never_as_none(v) for v in summary]
    return summary


def cycles_text(v: int | None) -> str:
    """A cycle count for a table: ``"never"`` for None (or a negative count)."""
    return "never" if v is None or v < 0 else str(v)


def theta_figures(theta: Any, cycles_per_iteration: int) -> dict:
    """The learned correction factor of a run, as the pattern it is (issue 16).

    The EILC learns a pattern of N = ``cycles_per_iteration`` theta values (one per position in the
    iteration); the last cycle's theta is one phase of it. The learned factor is the pattern's mean
    over the last iteration (what :meth:`railcal.numerics.eilc.Eilc.mean_theta` stores per cell),
    its spread the min, max and standard deviation over the same N cycles.

    :returns: ``theta_learned``, ``theta_pattern_min``, ``theta_pattern_max``, ``theta_pattern_std``,
        plus ``theta_final`` and ``theta_mean_last_iteration`` (= ``theta_learned``, kept for readers
        of the earlier summaries); NaN for an empty run.
    """
    t = np.asarray(theta, dtype=float)
    last = t[-cycles_per_iteration:]
    if last.size == 0:
        nan = float("nan")
        return dict.fromkeys(("theta_final", "theta_learned", "theta_mean_last_iteration", "theta_pattern_min",
                              "theta_pattern_max", "theta_pattern_std"), nan)
    mean = float(np.mean(last))
    return {"theta_final": float(t[-1]), "theta_learned": mean, "theta_mean_last_iteration": mean,
            "theta_pattern_min": float(np.min(last)), "theta_pattern_max": float(np.max(last)),
            "theta_pattern_std": float(np.std(last))}


def theta_text(s: dict) -> str:
    """"mean (min..max)" of :func:`theta_figures` keys (the mean alone if a summary has no spread)."""
    mean = s.get("theta_learned", s.get("theta_mean_last_iteration"))
    if mean is None:
        return "n/a"
    if s.get("theta_pattern_min") is None:
        return f"{mean:.5f}"
    return f"{mean:.5f} ({s['theta_pattern_min']:.4f}..{s['theta_pattern_max']:.4f})"


THETA_ROW = "theta learned: pattern mean (min..max)"
"""The pattern is the last iteration's N theta values (:func:`theta_figures`)."""


def fuel_rows(s: dict) -> list[tuple[str, str]]:
    """Table rows of the fuel summary shared by simulate, demo and replay."""
    return [
        ("desired fuel", f"{s['desired_fuel_mg']:.3f} mg"),
        ("fuel before (cycles 20..activation)", f"{s['fuel_mg_before']:.3f} mg"),
        ("fuel after (last 300 cycles)", f"{s['fuel_mg_after']:.3f} mg"),
        ("steady-state error", f"{s['fuel_error_pct_after']:+.3f} %"),
        ("cycles to 1 % / 0.5 %", f"{cycles_text(s['cycles_to_1pct'])} / {cycles_text(s['cycles_to_0_5pct'])}"),
        (THETA_ROW, theta_text(s)),
    ]


def apply_overrides(scn: Scenario, gains: str | None, lead: int | None, o2_noise: float | None,
                    diagnostic: bool | None = None, overrun: bool | None = None) -> Scenario:
    """Scenario with the command line's --gains auto / --lead / --o2-noise / --diagnostic /
    --overrun-adaptation applied (None = the scenario's own setting)."""
    learning: dict = {}
    changes: dict = {}
    if diagnostic is not None:
        learning["diagnostic"] = diagnostic
    if overrun is not None:
        learning["overrun_adaptation"] = overrun
    if gains is not None and gains.strip() == "auto":
        learning["gains"] = "auto"
    if lead is not None:
        learning["lead"] = lead
    if o2_noise is not None:
        learning["o2_noise_sigma"] = o2_noise
        changes["lambda_sensor"] = {"noise_sigma": o2_noise}
    if learning:
        changes["learning"] = learning
    return scn.updated(**changes) if changes else scn
