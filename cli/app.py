"""railcal command line: one thin module per command, the logic lives in the library.

Every command is registered behind the one error boundary (:func:`railcal.cli.common.boundary`):
exit 0 / 1 (negative result) / 2 (bad input) / 3 (internal error), never a traceback unless
``railcal --debug CMD`` asks for it.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Iterable
from typing import Annotated, Any

import typer

from railcal.cli.common import EXIT_INTERNAL, boundary, describe_error, set_debug

COMMANDS: dict[str, str] = {
    "simulate": "simulate", "criterion": "criterion", "tune": "tune", "identify-sensor": "identify_sensor",
    "demo": "demo", "run": "run", "ecu-sim": "ecu_sim", "check-config": "check_config",
    "install-service": "install_service", "dump-dbc": "dump_dbc", "replay": "replay", "record": "record",
    "monitor": "monitor", "status": "status", "plot": "plot", "reset-learning": "reset_learning",
}
"""command name -> its module in railcal.cli (imported only when the command is registered: a
command's start-up pays for its own imports, not every command's, e.g. simulate needs no python-can)"""


def command_function(name: str) -> Callable[..., Any]:
    """The typer function of command ``name``."""
    return importlib.import_module(f"railcal.cli.{COMMANDS[name]}").command  # type: ignore[no-any-return]


def build_app(names: Iterable[str] | None = None) -> typer.Typer:
    """The railcal Typer app with the commands ``names`` (all if None), each behind the boundary."""
    a = typer.Typer(name="railcal",
                    help="On-line injector calibration from the exhaust O2 fraction (Yan & Wang 2011, EILC) over CAN.",
                    no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
    for name in COMMANDS if names is None else names:
        a.command(name)(boundary(command_function(name)))
    a.callback()(_root)
    return a


def __getattr__(name: str) -> Any:
    if name == "app":  # the full app (tests, python -m railcal.cli.app), built on first use
        built = globals()["app"] = build_app()
        return built
    raise AttributeError(name)


def _root(debug: Annotated[bool, typer.Option("--debug", help="print the traceback of an internal error")] = False) -> None:
    """On-line injector calibration from the exhaust O2 fraction (Yan & Wang 2011, EILC) over CAN.

    Exit codes: 0 success, 1 negative result, 2 bad input (arguments, files, bus), 3 internal error.
    """
    set_debug(debug)


def main() -> None:  # console-script entry point
    try:
        cli = globals().get("app")  # the full app if a caller built it already
        if cli is None:  # only the command asked for (the first argument that is not an option)
            cmd = next((a for a in sys.argv[1:] if not a.startswith("-")), None)
            cli = build_app([cmd] if cmd in COMMANDS else None)
        cli()
    except Exception as exc:  # noqa: BLE001 - outside any command (typer itself): still one line
        import traceback

        from railcal.cli import common

        code, message = describe_error(exc)
        if common._debug:
            traceback.print_exception(exc, file=sys.stderr)
        print(f"error: {message}", file=sys.stderr)
        sys.exit(code if code != 0 else EXIT_INTERNAL)


if __name__ == "__main__":
    main()
