"""railcal command line: one thin module per command, the logic lives in the library.

Every command is registered behind the one error boundary (:func:`railcal.cli.common.boundary`):
exit 0 / 1 (negative result) / 2 (bad input) / 3 (internal error), never a traceback unless
``railcal --debug CMD`` asks for it.
"""

from __future__ import annotations

from typing import Annotated

import typer

from railcal.cli import (check_config, criterion, demo, dump_dbc, ecu_sim, identify_sensor, install_service, monitor,
                         plot, record, replay, reset_learning, run, simulate, status, tune)
from railcal.cli.common import EXIT_INTERNAL, boundary, describe_error, set_debug

app = typer.Typer(
    name="railcal",
    help="On-line injector calibration from the exhaust O2 fraction (Yan & Wang 2011, EILC) over CAN.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

COMMANDS = {
    "simulate": simulate.command,
    "criterion": criterion.command,
    "tune": tune.command,
    "identify-sensor": identify_sensor.command,
    "demo": demo.command,
    "run": run.command,
    "ecu-sim": ecu_sim.command,
    "check-config": check_config.command,
    "install-service": install_service.command,
    "dump-dbc": dump_dbc.command,
    "replay": replay.command,
    "record": record.command,
    "monitor": monitor.command,
    "status": status.command,
    "plot": plot.command,
    "reset-learning": reset_learning.command,
}

for _name, _func in COMMANDS.items():
    app.command(_name)(boundary(_func))


@app.callback()
def _root(debug: Annotated[bool, typer.Option("--debug", help="print the traceback of an internal error")] = False) -> None:
    """On-line injector calibration from the exhaust O2 fraction (Yan & Wang 2011, EILC) over CAN.

    Exit codes: 0 success, 1 negative result, 2 bad input (arguments, files, bus), 3 internal error.
    """
    set_debug(debug)


def main() -> None:  # console-script entry point
    try:
        app()
    except Exception as exc:  # noqa: BLE001 - outside any command (typer itself): still one line
        import sys
        import traceback

        from railcal.cli import common

        code, message = describe_error(exc)
        if common._debug:
            traceback.print_exception(exc, file=sys.stderr)
        print(f"error: {message}", file=sys.stderr)
        sys.exit(code if code != 0 else EXIT_INTERNAL)


if __name__ == "__main__":
    main()
