"""What ``railcal run`` meets at start, without a bus: the DBC mapping of every input, the output
route and the status frames, and on the XCP side the A2L (characteristic, cells, measurements,
events, CAN IDs: :func:`railcal.xcp.settings.check_xcp_config`), and the fixed gains against
criterion (54') over the operating range learning can run in (:func:`criterion_check`).
``check-config`` runs exactly this, so it passes only what the daemon can use."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from railcal.codec.inputs import InputCodec
from railcal.codec.routes import OutputRoute, build_route
from railcal.codec.status import StatusCodec
from railcal.config import INPUTS, DaemonConfig
from railcal.diag.mf4 import MDF_HINT, have_mdf
from railcal.errors import ConfigError, ModelInputError
from railcal.numerics.constants import AFR_ST, Y_O2_AIR
from railcal.numerics.criterion import CriterionResult, SensorDynamics, evaluate
from railcal.numerics.o2model import GasMasses, coefficients, gas_masses

FRAME_LOG_SUFFIXES = (".blf", ".asc", ".log", ".csv", ".mf4")
"""Raw-frame formats the daemon's recorder writes: python-can's SizedRotatingLogger (which refuses
``.trc`` and ``.mf4``) and, for ``.mf4``, closed MF4 segments (:mod:`railcal.daemon.recorder`)."""


@dataclass
class Preflight:
    codec: InputCodec
    route: OutputRoute
    status: StatusCodec
    warnings: list[str] = field(default_factory=list)
    """what a bench may want but should know (check-config prints them, exit 0)"""
    a2l: Any = None
    """the parsed A2L (route 'xcp' or inputs read over XCP), else None"""
    xcp_inputs: dict = field(default_factory=dict)
    """:class:`railcal.xcp.source.XcpInput` per input read over XCP"""
    criterion: dict | None = None
    """:meth:`CriterionCheck.summary` of the fixed gains (None for gains = 'auto')"""

    def sent_ids(self) -> set[tuple[int, bool]]:
        """(ID, extended) of every frame the daemon would send."""
        return self.route.sent_ids() | self.status.ids


def preflight(cfg: DaemonConfig, base_dir: Path | None = None, source: str | None = None) -> Preflight:
    """Resolve the configuration against its DBC files and the machine (interface, directories).

    :param source: the configuration file's name, put in front of every problem line.
    :raises ConfigError: one ``source: key: reason`` line per problem.
    """
    errors: list[str] = []
    if cfg.bus.interface not in can.interfaces.VALID_INTERFACES:
        errors.append(f"bus.interface: {cfg.bus.interface!r} is not a python-can interface "
                      f"(known: {', '.join(sorted(can.interfaces.VALID_INTERFACES))})")
    rec = cfg.record
    if rec.frames is not None and rec.frames.suffix.lower() not in FRAME_LOG_SUFFIXES:
        errors.append(f"record.frames: unsupported suffix {rec.frames.suffix or '(none)'!r} "
                      f"(the daemon's recorder writes {', '.join(FRAME_LOG_SUFFIXES)})")
    elif rec.frames is not None and rec.frames.suffix.lower() == ".mf4" and not have_mdf():
        errors.append(f"record.frames: {MDF_HINT}")
    for key, path in (("state.directory", cfg.state.directory), ("record.cycles_csv", rec.cycles_csv),
                      ("record.frames", rec.frames)):
        if path is None:
            continue
        path = path if path.is_absolute() or base_dir is None else base_dir / path
        problem = _unwritable(path if key == "state.directory" else path.parent)
        if problem:
            errors.append(f"{key}: {problem}")
    codec = InputCodec(cfg, base_dir)
    for name, v in codec.fixed.items():
        lo, hi = INPUTS[name][2]
        spec = cfg.inputs[name]
        lo = spec.min if spec.min is not None else lo
        hi = spec.max if spec.max is not None else hi
        if not lo <= v <= hi:
            errors.append(f"inputs.{name}.value: {v:g} (SI) is outside the physical range [{lo:g}, {hi:g}]")
    lc, out = cfg.learning, cfg.output
    crit = criterion_check(cfg, codec.fixed) if not errors else None
    crit_warnings: list[str] = []
    if crit is not None and not crit.holds:
        allowed = lc.allow_outside_criterion
        (crit_warnings if allowed else errors).append(crit.violation_text(allowed))
    elif crit is not None and crit.near_edge:
        crit_warnings.append(crit.edge_text())
    elif crit is not None and not crit.points:
        crit_warnings.append(f"learning.gains: criterion (54') not checked: none of the {crit.skipped} operating "
                             "points per cell is one where the O2 model is valid and learning can run "
                             "(fixed MAP too low?)")
    a2l, xcp_inputs = None, {}
    if out.xcp is not None and (out.route == "xcp" or any(s.a2l_measurement for s in cfg.inputs.values())):
        from railcal.xcp.settings import check_xcp_config, load_a2l
        from railcal.xcp.source import xcp_inputs as resolve

        a2l = load_a2l(out.xcp, base_dir)
        problems = check_xcp_config(out.xcp, a2l, cfg.cells, cfg.inputs, theta_bounds=(lc.theta_min, lc.theta_max),
                                    route=out.route, base_dir=base_dir)
        if problems:
            raise ConfigError("\n".join(f"{source}: {e}" if source else e for e in errors + problems))
        xcp_inputs = resolve(cfg.inputs, a2l)
    if out.route == "xcp":
        from railcal.xcp.route import XcpRoute

        route: OutputRoute = XcpRoute(a2l, out.xcp, (lc.theta_min, lc.theta_max), cfg.cells)  # no session
    else:
        route = build_route(out, codec.dbcs, (lc.theta_min, lc.theta_max))
    status = StatusCodec(codec.dbcs, out.status_message, out.status2_message, out.data_ids)
    if errors:
        raise ConfigError("\n".join(f"{source}: {e}" if source else e for e in errors))
    warnings = list(crit_warnings)
    if "engine" not in cfg.model_fields_set:
        warnings.append("engine: the paper's 6.4 L V8 geometry is used (no [engine] section): "
                        "give your engine's bore, stroke, valve events and manifold volumes")
    return Preflight(codec, route, status, warnings, a2l, xcp_inputs,
                     crit.summary() if crit is not None else None)


# -- criterion (54') over the operating range ---------------------------------------------------------

EDGE_LOOP_GAIN = 1.25
"""Near the edge: (54') holds at every checked point but fails there with the loop gain gamma G
this factor higher or lower (1.25 and 1/1.25: theta learned within the default clamps 0.8..1.25
moves gamma = m_f,des/theta (44) by that much, and so does a 25 % error of the model's G)."""

NOMINAL_STATE = {"intake_pressure": 1.35e5, "intake_temp": 320.0, "exhaust_pressure": 1.55e5, "exhaust_temp": 700.0}
"""Manifold state of the checked points where the input is a signal (a fixed value is used as
given): the paper's case-1 operating point (SPEC 9). MAP (with the exhaust pressure in the same
ratio) is raised where a point's fuel would make the charge richer than ``guard.lambda_min``."""


@dataclass(frozen=True, slots=True)
class CheckPoint:
    """One operating point at which the gains are checked (SI except rpm and mg, as in the config)."""

    cell: int
    speed_rpm: float
    fuel_mg: float
    intake_pressure_pa: float
    intake_temp_k: float
    exhaust_pressure_pa: float
    exhaust_temp_k: float
    lambda_: float

    def text(self) -> str:
        return (f"cell {self.cell}: {self.speed_rpm:g} rpm, {self.fuel_mg:.3g} mg, "
                f"MAP {self.intake_pressure_pa / 1e3:.0f} kPa, "
                f"lambda {self.lambda_:.2f}")


@dataclass
class CriterionCheck:
    """Criterion (54') of the configured fixed gains at :func:`check_points`."""

    gains: tuple[float, float]
    lead: int
    points: list[tuple[CheckPoint, CriterionResult, float]]
    """(point, result at the nominal loop gain, worst max rho with the loop gain x/÷ EDGE_LOOP_GAIN)"""
    skipped: int
    """points where the O2 model has no valid state (ModelInputError) or learning cannot run"""

    @staticmethod
    def _rho(r: CriterionResult) -> float:
        return r.max_rho if r.inner_loop_stable else math.inf

    @property
    def holds(self) -> bool:
        return all(r.holds for _, r, _ in self.points)

    @property
    def near_edge(self) -> bool:
        return self.holds and any(not edge < 1.0 for _, _, edge in self.points)

    def worst(self) -> tuple[CheckPoint, CriterionResult, float]:
        return max(self.points, key=lambda t: (not t[1].inner_loop_stable, t[1].max_rho))

    def _gains(self) -> str:
        return f"learning.gains: ({self.gains[0]:g}, {self.gains[1]:g}) with lead {self.lead}"

    def violation_text(self, allowed: bool) -> str:
        p, r, _ = self.worst()
        bad = sum(not r.holds for _, r, _ in self.points)
        why = f"max rho {r.max_rho:.4g}" + ("" if r.inner_loop_stable else
                                           f", inner loop 1 + gamma K G unstable (radius {r.inner_loop_radius:.3g})")
        head = (f"{self._gains()} violate criterion (54') at {bad} of {len(self.points)} checked operating points; "
                f"worst {p.text()}: {why}")
        if allowed:
            return head + " (accepted: learning.allow_outside_criterion = true)"
        return (head + "; choose gains inside the region (railcal tune, railcal criterion), narrow where learning runs "
                "(cells, inputs.engine_speed / fuel_desired min and max, guard.lambda_min, guard.fuel_min_mg), "
                "or set learning.allow_outside_criterion = true")

    def edge_text(self) -> str:
        p, r, _ = self.worst()
        q, _, edge = max(self.points, key=lambda t: t[2])
        return (f"{self._gains()} meet criterion (54') at all {len(self.points)} checked operating points "
                f"(worst max rho {r.max_rho:.4f}, margin {r.margin:.4f}, at {p.text()}) but not with the loop gain "
                f"{EDGE_LOOP_GAIN:g} times higher or lower (max rho {edge:.4g} at {q.text()}): close to the edge "
                "of the admissible region")

    def summary(self) -> dict:
        """JSON-ready figures for check-config."""
        doc: dict = {"gains": list(self.gains), "lead": self.lead, "points_checked": len(self.points),
                     "points_skipped": self.skipped, "holds": self.holds, "near_edge": self.near_edge,
                     "edge_loop_gain": EDGE_LOOP_GAIN}
        if self.points:
            p, r, _ = self.worst()
            doc.update({"worst_max_rho": r.max_rho if r.inner_loop_stable else None, "worst_margin": r.margin,
                        "worst_inner_loop_radius": r.inner_loop_radius, "worst_point": {
                            "cell": p.cell, "speed_rpm": p.speed_rpm, "fuel_mg": p.fuel_mg,
                            "intake_pressure_pa": p.intake_pressure_pa, "lambda": p.lambda_},
                        "worst_max_rho_at_edge": max(edge for _, _, edge in self.points)})
        return doc


def _bounds(cfg: DaemonConfig, name: str) -> tuple[float, float]:
    lo, hi = INPUTS[name][2]
    spec = cfg.inputs.get(name)
    if spec is not None:
        lo = spec.min if spec.min is not None else lo
        hi = spec.max if spec.max is not None else hi
    return lo, hi


def _band_points(edges: list[float], band: int, lo: float, hi: float) -> list[float]:
    """Lower end, middle and upper end of band ``band`` of ``edges`` within [lo, hi] (empty if outside)."""
    a = max(edges[band - 1] if band > 0 else -math.inf, lo)
    b = min(edges[band] if band < len(edges) else math.inf, hi)
    if not a <= b:
        return []
    return sorted({a, (a + b) / 2, b})


def check_points(cfg: DaemonConfig, fixed: dict[str, float]) -> tuple[list[tuple[CheckPoint, GasMasses]], int]:
    """The operating points at which :func:`criterion_check` evaluates the gains, and how many were skipped.

    Per cell, the lower end, middle and upper end of its speed band and of its fuel band (3 x 3
    points), each band clipped to where learning can run: the plausible ``engine_speed`` range,
    and desired fuel from ``guard.fuel_min_mg`` to the plausible ``fuel_desired`` maximum. The
    manifold state is the fixed value where an input is fixed, else :data:`NOMINAL_STATE`, with MAP
    raised (and the exhaust pressure with it) so that the point is no richer than
    ``guard.lambda_min`` (learning freezes richer than that); a point with a fixed MAP that is richer
    is skipped, as is one where the O2 model has no valid state (eqs 21-27).
    """
    s_lo, s_hi = _bounds(cfg, "engine_speed")
    f_lo, f_hi = _bounds(cfg, "fuel_desired")
    f_lo, f_hi = max(f_lo * 1e6, cfg.guard.fuel_min_mg, 1e-3), f_hi * 1e6  # kg -> mg; no learning at zero fuel
    geom = cfg.engine.to_geometry()
    eta_v = cfg.model.volumetric_efficiency
    state = {k: fixed.get(k, v) for k, v in NOMINAL_STATE.items()}
    fresh = fixed.get("intake_o2", Y_O2_AIR) / Y_O2_AIR  # share of fresh air in the charge
    cells = cfg.cells
    out: list[tuple[CheckPoint, GasMasses]] = []
    skipped = 0
    for i in range(len(cells.speed_edges_rpm) + 1):
        for j in range(len(cells.fuel_edges_mg) + 1):
            cell = i * (len(cells.fuel_edges_mg) + 1) + j
            for speed in _band_points(cells.speed_edges_rpm, i, s_lo, s_hi):
                for fuel in _band_points(cells.fuel_edges_mg, j, f_lo, f_hi):
                    p_i, p_e = state["intake_pressure"], state["exhaust_pressure"]
                    try:
                        m = gas_masses(geom, p_i, state["intake_temp"], p_e, state["exhaust_temp"], speed, eta_v)
                        lam = m.m_ic * fresh / (AFR_ST * fuel * 1e-6)
                        if lam < cfg.guard.lambda_min:
                            if "intake_pressure" in fixed:
                                skipped += 1  # richer than learning allows at this fixed MAP: never learned
                                continue
                            scale = cfg.guard.lambda_min / lam
                            p_i *= scale
                            p_e = p_e * scale if "exhaust_pressure" not in fixed else p_e
                            m = gas_masses(geom, p_i, state["intake_temp"], p_e, state["exhaust_temp"], speed, eta_v)
                            lam = m.m_ic * fresh / (AFR_ST * fuel * 1e-6)
                    except ModelInputError:
                        skipped += 1
                        continue
                    point = CheckPoint(cell, speed, fuel, p_i, state["intake_temp"], p_e, state["exhaust_temp"], lam)
                    out.append((point, m))
    return out, skipped


def criterion_check(cfg: DaemonConfig, fixed: dict[str, float] | None = None) -> CriterionCheck | None:
    """Criterion (54') and the inner-loop check (SPEC 6.4, 6.5) of the configured fixed gains at
    :func:`check_points`, with the model's C at each point's desired fuel, gamma = m_f,des (theta =
    1, where learning starts; (44)), the resolved lead and the ``[model]`` sensor dynamics at the
    point's speed (SPEC 6.7), as ``railcal criterion`` evaluates a scenario's points.

    :param fixed: SI values of the fixed inputs (:attr:`railcal.codec.inputs.InputCodec.fixed`).
    :returns: None for ``gains = "auto"`` (designed per cell with a margin,
        :func:`railcal.numerics.tuning.design_gains`).
    """
    lc, mdl = cfg.learning, cfg.model
    if lc.gains == "auto":
        return None
    gain_l, k = lc.gains
    lead = lc.resolved_lead(mdl.sensor_delay_cycles)
    points, skipped = check_points(cfg, fixed or {})
    results = []
    for p, m in points:
        try:
            c = coefficients(m, p.fuel_mg * 1e-6, lc.closure, cfg.engine.exhaust_events_per_step)
        except ModelInputError:  # outside the model's validity (eqs 10-16): the learner freezes there too
            skipped += 1
            continue
        pole = math.exp(-(120.0 / p.speed_rpm) / mdl.sensor_lag_s) if mdl.sensor_lag_s > 0 else 0.0
        sensor = SensorDynamics(mdl.sensor_delay_cycles, pole) if (mdl.sensor_delay_cycles or pole) else None
        gamma = p.fuel_mg * 1e-6
        res = evaluate(c, gamma, gain_l, k, lead, sensor)
        edge = max(CriterionCheck._rho(evaluate(c, gamma * f, gain_l, k, lead, sensor, points=801))
                   for f in (EDGE_LOOP_GAIN, 1.0 / EDGE_LOOP_GAIN))
        results.append((p, res, edge))
    return CriterionCheck((gain_l, k), lead, results, skipped)


def _unwritable(directory: Path) -> str | None:
    """Why the daemon could not create files in ``directory`` (created if missing), or None."""
    d = directory
    while not d.exists():
        if d.parent == d:
            break
        d = d.parent
    if not d.is_dir():
        return f"{d} is not a directory"
    if not os.access(d, os.W_OK | os.X_OK):
        return f"{d} is not writable by this user (uid {os.getuid()}); the daemon creates files below it"
    return None
