"""``railcal dump-dbc [DBC ...]``: messages and signals of DBC files, as text or JSON."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from railcal.cli.common import guarded, write_json
from railcal.diag.dbcdump import describe_files, format_files
from railcal.sim.ecu import bench_dbc_path


@guarded
def command(
    dbc: Annotated[Optional[list[Path]], typer.Argument(help="DBC files (default: the bench DBC dbc/railcal.dbc)")] = None,
    json_flag: Annotated[bool, typer.Option("--json", help="print JSON instead of text")] = False,
) -> None:
    """List the messages and signals of DBC files in DBC notation.

    Per message: ID, name, length, cycle time, sender, comment. Per signal: start|length@order sign,
    (factor,offset), [min|max], unit, value table, comment.
    """
    paths = list(dbc) if dbc else [bench_dbc_path()]
    if json_flag:
        write_json(describe_files(paths), "-")
    else:
        typer.echo(format_files(paths), nl=False)
