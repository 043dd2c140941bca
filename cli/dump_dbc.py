"""``railcal dump-dbc [DBC ...]``: messages and signals of DBC files, as text or JSON."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from railcal.cli.common import JsonFile, JsonFlag, boundary, print_json, save_json
from railcal.diag.dbcdump import describe_files, format_files
from railcal.sim.ecu import bench_dbc_path


@boundary
def command(
    dbc: Annotated[list[Path] | None, typer.Argument(help="DBC files (default: the bench DBC dbc/railcal.dbc)")] = None,
    json_flag: JsonFlag = False,
    json_file: JsonFile = None,
) -> None:
    """List the messages and signals of DBC files in DBC notation.

    Per message: ID, name, length, cycle time, sender, comment. Per signal: start|length@order sign,
    (factor,offset), [min|max], unit, value table, comment.
    """
    paths = list(dbc) if dbc else [bench_dbc_path()]
    if json_flag or json_file:
        doc = describe_files(paths)
        save_json(json_file, doc)
    if json_flag:
        print_json(doc)
    else:
        typer.echo(format_files(paths), nl=False)
