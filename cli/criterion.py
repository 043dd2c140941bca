"""``railcal criterion``: convergence criterion (54) and the admissible gain region."""

from __future__ import annotations

from typing import Annotated

import typer

from railcal.cli.common import (
    EXIT_FAIL,
    JsonFile,
    JsonFlag,
    boundary,
    console,
    load_scenario_arg,
    parse_gains,
    print_json,
    save_json,
    summary_table,
)
from railcal.sim.offline import point_criterion


@boundary
def command(
    scenario: Annotated[str, typer.Option("--scenario", "-s",
                                          help="shipped scenario name or TOML file")] = "paper-case1",
    gains: Annotated[str | None, typer.Option(help="'L,K' (default: the scenario's)")] = None,
    json_flag: JsonFlag = False,
    json_file: JsonFile = None,
) -> None:
    """Evaluate criterion (54') at each operating point; exit 0 if it holds everywhere, 1 if not."""
    scn = load_scenario_arg(scenario)
    g = parse_gains(gains)
    if g == "auto":
        scn = scn.updated(learning={"gains": "auto"})
        g = None
    points = []
    all_hold = True
    for i in range(len(scn.points)):
        if scn.points[i].desired_fuel_mg <= 0:
            continue  # fuel cut-off: nothing is learned there
        res, info = point_criterion(scn, i, g, with_region=True)
        all_hold &= res.holds
        info.update({"max_rho": res.max_rho, "w_at_max": res.w_at_max, "rho_dc": res.rho_dc,
                     "inner_loop_stable": res.inner_loop_stable, "inner_loop_radius": res.inner_loop_radius,
                     "margin": res.margin, "holds": res.holds})
        points.append(info)
    result = {"scenario": scn.name, "holds": all_hold, "points": points}
    save_json(json_file, result)
    if json_flag:
        print_json(result)
    else:
        for p in points:
            r = p["region"]

            def span(v):
                return "none" if v is None else f"[{v[0]:g}, {v[1]:g}]"

            rows = [
                ("gains L, K", f"{p['gains'][0]:g}, {p['gains'][1]:g} (lead {p['lead']})"),
                ("max rho", f"{p['max_rho']:.4f} at w = {p['w_at_max']:.3f} rad/cycle"),
                ("rho at w = 0", f"{p['rho_dc']:.4f}"),
                ("inner loop 1/(1 + gamma K G)", f"{'stable' if p['inner_loop_stable'] else 'UNSTABLE'} "
                                                  f"(radius {p['inner_loop_radius']:.3f})"),
                ("margin 1 - max rho", f"{p['margin']:+.4f}"),
                ("admissible L at K = 0", span(r["L_range_at_K0"])),
                ("admissible L = K", span(r["L_eq_K_range"])),
                ("criterion", "holds" if p["holds"] else "VIOLATED"),
            ]
            console.print(summary_table(f"{scn.name} point {p['point']} ({p['speed_rpm']:g} rpm)", rows))
    if not all_hold:
        raise typer.Exit(EXIT_FAIL)
