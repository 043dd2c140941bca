"""What every railcal command shares: the error boundary, the output conventions, reading user files.

Exit codes (every command): 0 success; 1 the command ran and the result is negative (criterion
violated, no gains in budget, daemon silent, log truncated); 2 bad input: arguments, a
configuration, scenario or data file, an output path, a bus that cannot be opened (one
``error: FILE: what is wrong`` line per problem on stderr); 3 an internal error (one line; the
traceback with ``railcal --debug CMD``). Usage errors typer finds itself are 2 as well.

Output: a table on stdout; ``--json`` puts the JSON document there instead (errors and warnings
stay on stderr); ``--json-file PATH`` writes it to a file. Every JSON document carries
``railcal_version``; "never" is ``null`` in JSON and ``never`` in text. Output files are written
atomically (:mod:`railcal.fileio`). Piped output is laid out as wide as it needs, not at 80 columns.
"""

from __future__ import annotations

import csv
import functools
import json
import math
import os
import sys
import tomllib
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, Literal, NoReturn, ParamSpec, TypeVar

import typer
from rich.console import Console, ConsoleDimensions
from rich.table import Table

from railcal.config import DaemonConfig, load_config
from railcal.errors import ConfigError, RailcalError
from railcal.scenario import Scenario, load_scenario

EXIT_OK = 0
EXIT_FAIL = 1  # the command ran, the result is negative (criterion violated, target missed)
EXIT_USAGE = 2  # bad arguments, configuration, scenario, data file, output path or bus
EXIT_INTERNAL = 3  # a bug: anything railcal did not expect

MAX_CYCLES = 10_000_000
"""Longest simulated run a command accepts (the scenario's own ``cycles`` bound)."""

PIPE_WIDTH = 1000
"""Console width when the output is not a terminal (and COLUMNS is not set): no cut at 80 columns."""


class PipeConsole(Console):
    """A rich console as wide as the terminal it writes to, and :data:`PIPE_WIDTH` when piped."""

    @property
    def size(self) -> ConsoleDimensions:
        dims = super().size
        if self._width is None and not self.is_terminal and "COLUMNS" not in self._environ:
            return ConsoleDimensions(PIPE_WIDTH, dims.height)
        return dims

    @size.setter
    def size(self, new_size: tuple[int, int]) -> None:
        # super() reads properties but cannot assign them, so the base setter is called directly;
        # mypy types Console.size read on the class as the property's value, not the property object
        Console.size.fset(self, new_size)  # type: ignore[attr-defined]


console = PipeConsole()
err_console = PipeConsole(stderr=True)

JsonFlag = Annotated[bool, typer.Option("--json", help="print the summary as JSON on stdout instead of the table")]
JsonFile = Annotated[Path | None, typer.Option("--json-file", metavar="PATH",
                                                  help="also write the summary as JSON to PATH (atomically)")]

_debug = False


def set_debug(on: bool) -> None:
    """``railcal --debug``: internal errors print their traceback."""
    global _debug
    _debug = on


def fail(message: str, code: int = EXIT_USAGE) -> NoReturn:
    """Print ``error: message`` (each line of it) to stderr, plain text (scripts grep it), and exit."""
    for line in str(message).splitlines() or [""]:
        typer.echo(f"error: {line}", err=True)
    raise typer.Exit(code)


def warn(message: str) -> None:
    """``warning: message`` on stderr; the command goes on."""
    typer.echo(f"warning: {message}", err=True)


def parse_gains(text: str | None, option: str = "--gains") -> tuple[float, float] | None | Literal["auto"]:
    """``"L,K"`` -> (L, K); ``"auto"`` is returned as is. Errors name ``option``."""
    if text is None:
        return None
    if text.strip() == "auto":
        return "auto"
    try:
        l_text, k_text = text.split(",")
        gains = (float(l_text), float(k_text))
    except ValueError:
        fail(f"{option}: expected 'L,K' (two numbers), got {text!r}")
    if not all(math.isfinite(g) for g in gains):
        fail(f"{option}: values must be finite")
    return gains


# -- JSON ------------------------------------------------------------------------------------------

def railcal_version() -> str:
    """The installed distribution's version (``railcal.__version__`` when not installed)."""
    from importlib import metadata

    try:
        return metadata.version("railcal")
    except metadata.PackageNotFoundError:
        from railcal import __version__

        return __version__


def _clean(obj: Any) -> Any:
    """JSON-safe: NaN/inf -> None, numpy scalars and arrays -> Python, tuples -> lists, paths -> str."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):  # numpy scalar or array
        return _clean(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def json_document(data: dict) -> dict:
    """``data`` as the JSON document of a command: ``railcal_version`` first, JSON-safe values."""
    return {"railcal_version": railcal_version(), **_clean(data)}


def json_text(data: dict) -> str:
    return json.dumps(json_document(data), indent=2, allow_nan=False) + "\n"


def save_json(path: Path | None, data: dict) -> None:
    """``--json-file PATH``: the JSON document written atomically (nothing for None)."""
    if path is not None:
        from railcal.fileio import atomic_write_text

        atomic_write_text(path, json_text(data))


def print_json(data: dict) -> None:
    """The JSON document on stdout (``--json``)."""
    sys.stdout.write(json_text(data))
    sys.stdout.flush()


def check_plot_path(plot: Path | None, option: str = "--plot") -> None:
    """Refuse an image suffix matplotlib cannot write before any work is done."""
    if plot is not None:
        from railcal.sim.plot import image_format

        try:
            image_format(plot)
        except ValueError as exc:
            fail(f"{option} {exc}")


def summary_table(title: str, rows: list[tuple[str, str]]) -> Table:
    table = Table(title=title, show_header=True, header_style="bold")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for k, v in rows:
        table.add_row(k, v)
    return table


# -- reading the user's files ----------------------------------------------------------------------

def _is(a: object, b: str | Path) -> bool:
    try:
        return os.path.realpath(str(a)) == os.path.realpath(str(b))
    except (TypeError, ValueError):
        return False


@contextmanager
def reading(path: str | Path) -> Iterator[None]:
    """Inside: a failure to read the user's file ``path`` becomes a :class:`ConfigError` naming it
    (undecodable text, a directory, nesting too deep for the parser, TOML or CSV syntax, I/O).

    Errors naming another file (a DBC the configuration refers to) keep their own name.
    """
    try:
        yield
    except RailcalError:
        raise
    except UnicodeDecodeError as exc:
        bad = exc.object[exc.start:exc.start + 1].hex() if isinstance(exc.object, (bytes, bytearray)) else "?"
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{bad} at offset {exc.start})") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply to read") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: TOML syntax error: {exc}") from None
    except csv.Error as exc:
        raise ConfigError(f"{path}: not a valid CSV file: {exc}") from None
    except OSError as exc:
        if exc.filename is None or _is(exc.filename, path):
            raise ConfigError(f"{path}: {exc.strerror or exc}") from None
        raise


def load_daemon_config(path: Path) -> DaemonConfig:
    """:func:`railcal.config.load_config` with every reading failure named, plus the checks the
    configuration model does not make yet and that would otherwise fail later in the codec.

    :raises ConfigError: ``file: key: reason``.
    """
    with reading(path):
        cfg = load_config(path)
    for name, data_id in cfg.output.data_ids.items():
        if not 0 <= data_id <= 0xFFFF:
            raise ConfigError(f"{path}: output.data_ids.{name}: must be a 16-bit E2E data ID (0..65535), got {data_id}")
    return cfg


def load_scenario_arg(name_or_path: str) -> Scenario:
    """:func:`railcal.scenario.load_scenario` with every reading failure named, plus the seed bound
    numpy's generator needs.

    :raises ConfigError: ``file: key: reason``.
    """
    with reading(name_or_path):
        scn = load_scenario(name_or_path)
    if scn.seed < 0:
        raise ConfigError(f"{name_or_path}: seed: must be >= 0 (a numpy seed), got {scn.seed}")
    return scn


# -- the error boundary ----------------------------------------------------------------------------

def _os_error_text(exc: OSError) -> str:
    what = exc.strerror or str(exc)
    if exc.filename is not None and exc.filename2 is not None:
        return f"{exc.filename} -> {exc.filename2}: {what}"
    if exc.filename is not None:
        return f"{exc.filename}: {what}"
    return what


def describe_error(exc: BaseException) -> tuple[int, str]:
    """(exit code, message) for an exception that reached the boundary.

    Bad input -- railcal's own errors, I/O on the user's files, a bus that cannot be opened,
    text that is not UTF-8, nesting or numbers too large to handle -- is 2; anything else is an
    internal error, 3.
    """
    can = sys.modules.get("can")
    if isinstance(exc, RailcalError):
        return EXIT_USAGE, str(exc)
    if can is not None and isinstance(exc, can.CanError):
        return EXIT_USAGE, f"CAN bus: {exc}"
    if isinstance(exc, OSError):
        return EXIT_USAGE, _os_error_text(exc)
    if isinstance(exc, UnicodeDecodeError):
        return EXIT_USAGE, f"input is not UTF-8 text ({exc.reason} at byte {exc.start})"
    if isinstance(exc, RecursionError):
        return EXIT_USAGE, "input nested too deeply to process"
    if isinstance(exc, tomllib.TOMLDecodeError):
        return EXIT_USAGE, f"TOML syntax error: {exc}"
    if isinstance(exc, OverflowError):
        return EXIT_USAGE, f"number too large: {exc}"
    first = (str(exc).splitlines() or [""])[0]
    return EXIT_INTERNAL, (f"internal error: {type(exc).__name__}: {first} "
                           "(this is a bug; 'railcal --debug ...' prints the traceback)")


def _option_names() -> dict[str, str]:
    """Parameter name -> the option as typed (``o2_noise`` -> ``--o2-noise``) for the running command."""
    try:
        from typer._click.globals import get_current_context  # typer vendors click

        ctx = get_current_context(silent=True)
    except ImportError:
        ctx = None
    if ctx is None:
        return {}
    return {p.name: max(p.opts, key=len) for p in ctx.command.params if p.name and getattr(p, "opts", None)}


def _check_finite(kwargs: dict) -> None:
    """Float options must be finite numbers (typer accepts ``inf`` where no bound stops it)."""
    bad = [k for k, v in kwargs.items() if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        names = _option_names()
        fail("; ".join(f"{names.get(k, '--' + k.replace('_', '-'))}: must be a finite number, got {kwargs[k]}"
                       for k in bad))


P = ParamSpec("P")
R = TypeVar("R")


def boundary(func: Callable[P, R]) -> Callable[P, R]:
    """The error boundary of a command: no exception leaves it as a traceback.

    Exits (``typer.Exit``) and typer's usage errors pass; everything else becomes one
    ``error: ...`` line per problem on stderr and the exit code of :func:`describe_error`. Under
    ``railcal --debug`` the traceback is printed as well.
    """
    if getattr(func, "railcal_boundary", False):
        return func

    @functools.wraps(func)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            _check_finite(kwargs)
            return func(*args, **kwargs)
        except (typer.Exit, typer.Abort, typer.TyperException):
            raise
        except Exception as exc:  # noqa: BLE001 - this is the one place that catches everything
            code, message = describe_error(exc)
            if _debug:
                traceback.print_exception(exc, file=sys.stderr)
            fail(message, code)

    wrapper.railcal_boundary = True  # type: ignore[attr-defined]  # a marker attribute on a function object
    return wrapper



def parse_cycle_window(option: str, text: str | None) -> tuple[int, int] | None:
    """``"FIRST-LAST"`` engine cycles (inclusive) -> (first, last); None passes through."""
    if text is None:
        return None
    try:
        first, last = (int(x) for x in text.split("-"))
    except ValueError:
        fail(f"{option}: expected FIRST-LAST (engine cycles), got {text!r}")
    if not 0 <= first <= last:
        fail(f"{option}: need 0 <= FIRST <= LAST, got {text!r}")
    return first, last


LateShare = Annotated[float, typer.Option(min=0.0, max=1.0, help="fault injection: this seeded share of the "
                                          "answers misses the ECU's latch (the injection uses the answer before)")]
"""``--late-share`` of ``demo`` and ``ecu-sim``."""
Fallback = Annotated[str | None, typer.Option(help="fault injection: FIRST-LAST engine cycles in which the "
                                                "ECU ignores railcal (theta = 1)")]
"""``--fallback`` of ``demo`` and ``ecu-sim`` (parsed by :func:`parse_cycle_window`)."""
