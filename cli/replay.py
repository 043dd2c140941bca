"""``railcal replay LOG --config CFG``: the calibrator offline over a recorded raw-frame log."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from railcal.cli.common import EXIT_FAIL, console, guarded, summary_table, write_json
from railcal.cli.simulate import fuel_rows
from railcal.config import load_config
from railcal.diag.replay import replay_log, trace_arrays, write_csv


@guarded
def command(
    log: Annotated[Path, typer.Argument(help="raw-frame log: .blf, .asc, candump -l .log (any can.LogReader format)")],
    config: Annotated[Path, typer.Option("--config", "-c", help="the daemon configuration the log was recorded with")],
    json_out: Annotated[Optional[Path], typer.Option("--json", help="write the summary as JSON ('-' = stdout)")] = None,
    csv_out: Annotated[Optional[Path], typer.Option("--csv", help="write one row per engine cycle")] = None,
    plot: Annotated[Optional[Path], typer.Option(help="write the paper's figures as PNG")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no table")] = False,
) -> None:
    """Run the calibrator offline over a recorded raw-frame log.

    codec -> cycle assembler -> learner over the log's frames, with the frame timestamps; nothing is sent.

    The delivered fuel is not on the bus: it is ESTIMATED from the O2 error,
    m_est = m_des - e (m_ic + m_f)/lambda_s (SPEC 7), and the summary says so (fuel_is_estimate).
    Exit 1 if the log holds no engine cycle for this configuration.
    """
    cfg = load_config(config)
    rp = replay_log(log, cfg, config.parent)
    summary = rp.summary(log)
    if csv_out:
        write_csv(rp.rows, csv_out)
    if plot and rp.rows:
        from railcal.sim.plot import plot_arrays

        tr = trace_arrays(rp.rows)
        plot_arrays(tr["cycle"], tr["desired_mg"], tr["estimated_mg"], tr["theta"], tr["fe_predicted"],
                    tr["fe_measured"], plot, f"railcal replay: {log.name} (fuel estimated from the O2 error)",
                    summary["activation_cycle"] if summary["learning_cycles"] else None, actual_label="estimated")
    if not quiet and str(json_out) != "-":
        if summary["cycles"]:
            rows = [("fuel", "ESTIMATED from the O2 error")] + fuel_rows(summary) + [
                ("frames / cycles / learning cycles",
                 f"{summary['frames']} / {summary['cycles']} / {summary['learning_cycles']}"),
                ("first learning cycle", str(summary["activation_cycle"]) if summary["learning_cycles"] else "never"),
                ("frames rejected", f"{summary['frames_rejected']}" + (
                    " (" + ", ".join(f"{k} {v}" for k, v in summary["rejected_by_reason"].items()) + ")"
                    if summary["rejected_by_reason"] else "")),
                ("theta per cell", ", ".join(f"{c}: {v:.4f}" for c, v in summary["theta_by_cell"].items()) or "none"),
            ]
            if "criterion_max_rho" in summary:
                rows.append(("criterion (54) max rho", f"{summary['criterion_max_rho']:.4f} "
                                                       f"({'holds' if summary['criterion_holds'] else 'VIOLATED'})"))
            if summary["live_theta_max_diff"] is not None:
                rows.append(("daemon's theta in the log (max |diff|)",
                             f"{summary['live_theta_final']:.4f} ({summary['live_theta_max_diff']:.1e})"))
            console.print(summary_table(f"replay {log.name}: {summary['cycles']} cycles", rows))
        if "log_truncated" in summary:
            typer.echo(f"warning: log ends early: {summary['log_truncated']}", err=True)
    write_json(summary, json_out)
    if not summary["cycles"]:
        typer.echo(f"no engine cycle in {log} with this configuration "
                   f"({summary['frames']} frames, {summary['frames_unknown']} with unknown IDs)", err=True)
        raise typer.Exit(EXIT_FAIL)
