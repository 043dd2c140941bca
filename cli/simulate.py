"""``railcal simulate``: the closed loop offline (no bus) on a scenario."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from railcal.cli.common import console, guarded, parse_gains, summary_table, write_json
from railcal.scenario import load_scenario
from railcal.sim.offline import run_summary, simulate


def fuel_rows(s: dict) -> list[tuple[str, str]]:
    """Table rows of the fuel summary shared by simulate, demo and replay."""
    def cyc(v):
        return "never" if v is None or v < 0 else str(v)

    return [
        ("desired fuel", f"{s['desired_fuel_mg']:.3f} mg"),
        ("fuel before (cycles 20..activation)", f"{s['fuel_mg_before']:.3f} mg"),
        ("fuel after (last 300 cycles)", f"{s['fuel_mg_after']:.3f} mg"),
        ("steady-state error", f"{s['fuel_error_pct_after']:+.3f} %"),
        ("cycles to 1 % / 0.5 %", f"{cyc(s['cycles_to_1pct'])} / {cyc(s['cycles_to_0_5pct'])}"),
        ("theta final", f"{s['theta_final']:.5f}"),
    ]


@guarded
def command(
    scenario: Annotated[str, typer.Option("--scenario", "-s", help="shipped scenario name or TOML file")] = "paper-case1",
    cycles: Annotated[Optional[int], typer.Option(min=1, help="engine cycles (default: the scenario's)")] = None,
    gains: Annotated[Optional[str], typer.Option(help="'L,K' learning and compensation gains")] = None,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="write the summary as JSON ('-' = stdout)")] = None,
    csv_out: Annotated[Optional[Path], typer.Option("--csv", help="write one row per engine cycle")] = None,
    plot: Annotated[Optional[Path], typer.Option(help="write the paper's figures as PNG")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no table")] = False,
) -> None:
    """Run the calibrator against the simulated engine and print the paper's figures."""
    scn = load_scenario(scenario)
    g = parse_gains(gains)
    trace = simulate(scn, cycles, g)
    summary = run_summary(scn, trace, g)
    if csv_out:
        trace.write_csv(csv_out)
    if plot:
        from railcal.sim.plot import plot_trace

        plot_trace(trace, plot, title=f"railcal simulate: {scn.name}", activation=scn.calibrator.activation_cycle)
    if not quiet and str(json_out) != "-":
        rows = fuel_rows(summary) + [
            ("gains L, K", f"{summary['gains'][0]:g}, {summary['gains'][1]:g}"),
            ("criterion (54) max rho", f"{summary['criterion_max_rho']:.4f} "
                                       f"({'holds' if summary['criterion_holds'] else 'VIOLATED'})"),
        ]
        console.print(summary_table(f"{scn.name}: {summary['cycles']} cycles", rows))
    write_json(summary, json_out)
