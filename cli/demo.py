"""``railcal demo``: ECU simulator + daemon on an in-process virtual bus (no hardware, no root)."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from railcal import logs
from railcal.cli.common import EXIT_FAIL, console, err_console, guarded, summary_table, write_json
from railcal.cli.simulate import fuel_rows
from railcal.scenario import load_scenario
from railcal.sim.demo import run_demo


@guarded
def command(
    scenario: Annotated[str, typer.Option("--scenario", "-s", help="shipped scenario name or TOML file")] = "paper-case1",
    cycles: Annotated[int, typer.Option(min=50, help="engine cycles")] = 1500,
    speed: Annotated[float, typer.Option(min=0.1, max=50, help="engine time / wall time")] = 10.0,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="write the summary as JSON ('-' = stdout)")] = None,
    state_dir: Annotated[Optional[Path], typer.Option(help="daemon state directory (default: a temporary one)")] = None,
    plot: Annotated[Optional[Path], typer.Option(help="write the paper's figures as PNG")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """Run paper case 1 (or another scenario) through real CAN frames on a virtual bus."""
    logs.setup("warning")
    scn = load_scenario(scenario)
    with tempfile.TemporaryDirectory(prefix="railcal-demo-") as tmp:
        sdir = state_dir or Path(tmp)
        show = not quiet and str(json_out) != "-"
        with Progress(TextColumn("[bold]engine cycles"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                      console=err_console, disable=not show, transient=True) as prog:
            task = prog.add_task("cycles", total=cycles)
            summary = run_demo(scn, cycles, speed, sdir, progress=lambda k: prog.update(task, completed=k + 1))
    if plot:
        from railcal.sim.plot import plot_arrays
        import numpy as np

        tr = summary.pop("_trace")
        plot_arrays(np.arange(len(tr["actual_mg"])), tr["desired_mg"], tr["actual_mg"], tr["theta"], tr["fe_predicted"],
                    tr["fe_measured"], plot, f"railcal demo: {scn.name} over a virtual CAN bus",
                    summary["activation_cycle"])
    summary.pop("_trace", None)
    if show:
        rows = fuel_rows(summary) + [
            ("frames received / sent", f"{summary['frames_rx']} / {summary['frames_tx']}"),
            ("frames rejected", str(summary["frames_rejected"])),
            ("ECU theta frames accepted / rejected", f"{summary['ecu_theta_rx']} / {summary['ecu_theta_rejected']}"),
        ]
        console.print(summary_table(f"demo {scn.name}: {summary['cycles']} cycles at {speed:g}x", rows))
    write_json(summary, json_out)
    if summary["ecu_theta_rx"] == 0:
        raise typer.Exit(EXIT_FAIL)
