"""``railcal tune``: design (L, K) from criterion (54) for an O2 noise level and a fuel-noise budget.

It designs exactly what ``gains = "auto"`` uses at the same noise and budget (simulate and the
daemon): the same C, lead and gamma rule (:func:`railcal.numerics.tuning.design_gamma`, theta = 1).
"""

from __future__ import annotations

from typing import Annotated, Any

import typer

from railcal.cli.common import (
    EXIT_FAIL,
    JsonFile,
    JsonFlag,
    boundary,
    console,
    fail,
    load_scenario_arg,
    parse_gains,
    print_json,
    save_json,
    summary_table,
)
from railcal.numerics.criterion import evaluate
from railcal.numerics.tuning import DESIGN_THETA, design_gamma, noise_rms, step_cycles
from railcal.sim.offline import MG, assumed_sensor, design_for_point, expected_theta, point_coefficients
from railcal.sim.report import cycles_text, never_as_none


@boundary
def command(
    scenario: Annotated[str, typer.Option("--scenario", "-s")] = "paper-case1",
    point: Annotated[int, typer.Option(min=0, help="operating point of the scenario")] = 0,
    o2_noise: Annotated[float, typer.Option(min=0, max=0.05, help="O2 sensor noise sigma (mass fraction)")] = 0.001,
    budget_mg: Annotated[float, typer.Option(min=0.001, help="cycle-mean fuel RMS budget, mg")] = 0.25,
    check: Annotated[str | None, typer.Option(help="'L,K': evaluate these gains instead of designing")] = None,
    json_flag: JsonFlag = False,
    json_file: JsonFile = None,
) -> None:
    """Pick the fastest admissible gains inside the noise budget; exit 1 if none (or --check fails)."""
    scn = load_scenario_arg(scenario)
    if point >= len(scn.points):
        fail(f"--point {point}: the scenario has {len(scn.points)} points")
    scn = scn.updated(learning={"o2_noise_sigma": o2_noise, "fuel_noise_budget_mg": budget_mg})
    cal = scn.learning
    theta_star = expected_theta(scn, point)
    sensor = assumed_sensor(scn, point)
    lead = cal.resolved_lead(sensor.delay_cycles if sensor else 0)
    gamma = design_gamma(scn.points[point].desired_fuel_mg * MG)
    c = point_coefficients(scn, point)
    ok = True
    if check:
        g = parse_gains(check, "--check")
        if g == "auto" or g is None:
            fail("--check takes 'L,K'")
        gain_l, k = g
        res = evaluate(c, gamma, gain_l, k, lead, sensor)
        n = cal.cycles_per_iteration
        out: dict[str, Any] = {
            "L": gain_l, "K": k, "max_rho": res.max_rho, "margin": res.margin,
            "inner_loop_stable": res.inner_loop_stable, "criterion_holds": res.holds,
            "expected_cycles_to_1pct": step_cycles(c, gamma, gain_l, k, n, lead, sensor),
            "expected_fuel_rms_mg": noise_rms(c, gamma, gain_l, k, n, lead, o2_noise, sensor) / MG}
        ok = res.holds and out["expected_fuel_rms_mg"] <= budget_mg
    else:
        try:
            d = design_for_point(scn, point)
        except ValueError as exc:
            fail(str(exc), EXIT_FAIL)
        out = {"L": d.learning_gain, "K": d.compensation_gain, "max_rho": d.max_rho, "margin": d.margin,
               "inner_loop_stable": True, "criterion_holds": True, "expected_cycles_to_1pct": d.cycles_to_1pct,
               "expected_fuel_rms_mg": d.fuel_rms_mg, "candidates": d.candidates, "admissible": d.admissible}
    # the criterion at the converged theta*, as a run's summary reports it (SPEC appendix A)
    at_star = evaluate(c, scn.points[point].desired_fuel_mg * MG / theta_star, out["L"], out["K"], lead, sensor)
    out.update({"scenario": scn.name, "point": point, "lead": lead, "o2_noise_sigma": o2_noise, "budget_mg": budget_mg,
                "within_budget": out["expected_fuel_rms_mg"] <= budget_mg, "theta_design": DESIGN_THETA,
                "gamma_mg": gamma / MG, "theta_expected": theta_star, "max_rho_at_expected_theta": at_star.max_rho,
                "criterion_holds_at_expected_theta": at_star.holds})
    out = never_as_none(out)
    save_json(json_file, out)
    if json_flag:
        print_json(out)
    else:
        rows = [("gains L, K", f"{out['L']:g}, {out['K']:g} (lead {lead})"),
                (f"designed at gamma = m_f,des/theta, theta {DESIGN_THETA:g}", f"{out['gamma_mg']:.3f} mg"),
                ("criterion max rho / margin (design)", f"{out['max_rho']:.4f} / {out['margin']:+.4f}"),
                (f"criterion max rho at expected theta {theta_star:.4f}",
                 f"{out['max_rho_at_expected_theta']:.4f} "
                 f"({'holds' if out['criterion_holds_at_expected_theta'] else 'VIOLATED'})"),
                ("inner loop", "stable" if out["inner_loop_stable"] else "UNSTABLE"),
                ("expected cycles to 1 % (10 % step)", cycles_text(out["expected_cycles_to_1pct"])),
                (f"expected fuel RMS at sigma {o2_noise:g}",
                 f"{out['expected_fuel_rms_mg']:.3f} mg (budget {budget_mg:g})")]
        if "admissible" in out:
            rows.append(("admissible / candidates", f"{out['admissible']} / {out['candidates']}"))
        title = f"{'check' if check else 'tune'} {scn.name} point {point}"
        console.print(summary_table(title, rows))
    if not ok:
        raise typer.Exit(EXIT_FAIL)
