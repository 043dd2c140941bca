"""Small helpers shared by the CLI commands: output, JSON, error exits."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any, NoReturn

import typer
from rich.console import Console
from rich.table import Table

from railcal.errors import RailcalError

console = Console()
err_console = Console(stderr=True)

EXIT_OK = 0
EXIT_FAIL = 1  # the command ran, the result is negative (criterion violated, target missed)
EXIT_USAGE = 2  # bad arguments, configuration or scenario


def fail(message: str, code: int = EXIT_USAGE) -> NoReturn:
    """Print ``error: message`` to stderr (plain text, no wrapping: scripts grep it) and exit."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def parse_gains(text: str | None) -> tuple[float, float] | None | str:
    """``"L,K"`` -> (L, K); ``"auto"`` is returned as is."""
    if text is None:
        return None
    if text.strip() == "auto":
        return "auto"
    try:
        l_text, k_text = text.split(",")
        gains = (float(l_text), float(k_text))
    except ValueError:
        fail(f"--gains: expected 'L,K' (two numbers), got {text!r}")
    if not all(math.isfinite(g) for g in gains):
        fail("--gains: values must be finite")
    return gains


def _clean(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def write_json(data: dict, target: str | Path | None) -> None:
    """Write ``data`` as JSON to a file, or to stdout for ``"-"``; NaN/inf become null."""
    if target is None:
        return
    text = json.dumps(_clean(data), indent=2, sort_keys=False)
    if str(target) == "-":
        sys.stdout.write(text + "\n")
    else:
        try:
            Path(target).write_text(text + "\n")
        except OSError as exc:
            fail(f"{target}: {exc.strerror or exc}")


def summary_table(title: str, rows: list[tuple[str, str]]) -> Table:
    table = Table(title=title, show_header=True, header_style="bold")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for k, v in rows:
        table.add_row(k, v)
    return table


def guarded(func):
    """Turn railcal's own errors into a clear message and exit code 2 (never a traceback)."""
    import functools

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except RailcalError as exc:
            fail(str(exc))

    return wrapper
