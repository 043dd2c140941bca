"""``railcal run --config FILE``: the calibration daemon (systemd service)."""

from __future__ import annotations

import faulthandler
import signal
from pathlib import Path
from typing import Annotated

import typer

from railcal import logs
from railcal.cli.common import boundary, load_daemon_config
from railcal.daemon.service import Daemon


@boundary
def command(
    config: Annotated[Path, typer.Option("--config", "-c", help="daemon configuration (TOML)")],
    channel: Annotated[str | None, typer.Option(help="override bus.channel")] = None,
    interface: Annotated[str | None, typer.Option(help="override bus.interface")] = None,
    state_dir: Annotated[Path | None, typer.Option(help="override state.directory")] = None,
    max_cycles: Annotated[int | None, typer.Option(min=1, help="stop after this many engine cycles")] = None,
) -> None:
    """Read the ECU's frames, learn theta, write it back; stop cleanly on SIGTERM/SIGINT."""
    cfg = load_daemon_config(config)
    if channel or interface:
        cfg.bus = cfg.bus.model_copy(update={k: v for k, v in (("channel", channel), ("interface", interface)) if v})
    if state_dir:
        cfg.state = cfg.state.model_copy(update={"directory": state_dir})
    logs.setup(cfg.log.level, cfg.log.format)
    daemon = Daemon(cfg, base_dir=config.parent, source=str(config))

    def _stop(signum, _frame):
        # a stop is always bounded: if the process has not finished 20 s later, every thread's
        # stack goes to stderr (the journal) and it exits with status 1
        faulthandler.dump_traceback_later(20.0, exit=True)
        daemon.stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    raise typer.Exit(daemon.run(max_cycles=max_cycles))
