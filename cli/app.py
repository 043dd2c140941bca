"""railcal command line: one thin module per command, the logic lives in the library."""

from __future__ import annotations

import typer

from railcal.cli import (check_config, criterion, demo, dump_dbc, ecu_sim, identify_sensor, install_service, monitor,
                         plot, record, replay, run, simulate, status, tune)

app = typer.Typer(
    name="railcal",
    help="On-line injector calibration from the exhaust O2 fraction (Yan & Wang 2011, EILC) over CAN.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

app.command("simulate")(simulate.command)
app.command("criterion")(criterion.command)
app.command("tune")(tune.command)
app.command("identify-sensor")(identify_sensor.command)
app.command("demo")(demo.command)
app.command("run")(run.command)
app.command("ecu-sim")(ecu_sim.command)
app.command("check-config")(check_config.command)
app.command("install-service")(install_service.command)
app.command("dump-dbc")(dump_dbc.command)
app.command("replay")(replay.command)
app.command("record")(record.command)
app.command("monitor")(monitor.command)
app.command("status")(status.command)
app.command("plot")(plot.command)


def main() -> None:  # console-script entry point
    app()


if __name__ == "__main__":
    main()
