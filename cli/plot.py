"""``railcal plot RUN.csv -o FILE.png``: the paper's figures from a simulate or replay CSV."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from railcal.cli.common import err_console, guarded
from railcal.diag.replay import plot_run_csv


@guarded
def command(
    run_csv: Annotated[Path, typer.Argument(help="CSV of 'railcal simulate --csv' or 'railcal replay --csv'")],
    output: Annotated[Path, typer.Option("--output", "-o", help="PNG file to write")],
    title: Annotated[Optional[str], typer.Option(help="figure title (default: the CSV's name)")] = None,
) -> None:
    """The paper's figures from a simulate or replay CSV.

    Fuel (actual, or estimated for a replay) vs desired, theta, predicted vs measured exhaust O2;
    the first learning cycle is marked.
    """
    info = plot_run_csv(run_csv, output, title)
    act = "never" if info["activation"] is None else f"cycle {info['activation']}"
    err_console.print(f"wrote {output}: {info['rows']} cycles, {info['fuel']} fuel, learning from {act}",
                      highlight=False, soft_wrap=True)
