"""``railcal reset-learning``: learned state back to the default (theta = 1).

With a daemon running on the state directory, the request goes to it: ``SIGUSR1`` to the pid in
the directory's lock file (``flock``-verified, so never a stale pid; why a signal and not the
bench frame: :data:`railcal.daemon.service.RESET_SIGNAL`). The daemon resets, saves the state at
once and the command waits for that save. With ``--state-dir`` and no daemon running, the two
stored generations are set aside as ``state-?.json.reset-<UTC>`` (kept, never restored
automatically); the next start begins at theta = 1.

Exit codes: 0 done, 1 nothing to reset (no stored state) or no daemon to ask (``--config`` only),
or the daemon did not confirm in time; 2 bad input (arguments, configuration, a lock file that
cannot be read or a daemon that cannot be signalled).
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from railcal.cli.common import EXIT_FAIL, EXIT_OK, boundary, fail, load_daemon_config
from railcal.daemon.state import StateStore, lock_holder, newest, read_generations

REQUEST = "reset-learning"


def _stored(directory: Path):
    """The newest valid generation in ``directory`` (read only), or None."""
    if not directory.is_dir():
        return None
    best = newest(read_generations(directory))
    return best.state if best is not None else None


@boundary
def command(
    config: Annotated[Optional[Path], typer.Option("--config", "-c", help="daemon configuration (TOML): its "
                                                   "state.directory")] = None,
    state_dir: Annotated[Optional[Path], typer.Option(help="the state directory (overrides the config's); with no "
                                                      "daemon running, its stored state is set aside")] = None,
    timeout: Annotated[float, typer.Option(min=0.1, max=600, help="wait this long for the daemon's confirming "
                                           "save, s")] = 10.0,
) -> None:
    """Reset the learned state to the default (theta = 1 in every cell, O2 offsets 0, diagnostic cleared).

    A running daemon is asked (SIGUSR1 to the pid in the state directory's lock file) and the
    command waits until it has saved the reset state. With --state-dir and no daemon running, the
    stored generations are set aside as state-?.json.reset-<UTC> and their names printed.
    Exit 0 done, 1 nothing to reset / no daemon, 2 bad input.
    """
    if config is None and state_dir is None:
        fail("give --config FILE (reset a running daemon) or --state-dir DIR (also when no daemon runs)")
    directory = state_dir
    if config is not None:
        cfg = load_daemon_config(config)
        if directory is None:
            directory = cfg.state.directory if cfg.state.directory.is_absolute() else config.parent / cfg.state.directory
    assert directory is not None
    if directory.exists() and not directory.is_dir():
        fail(f"{directory}: not a directory")
    holder = lock_holder(directory) if directory.is_dir() else None
    if holder is not None:
        _ask_daemon(directory, holder, timeout)
        return
    if state_dir is None:
        fail(f"no railcal daemon runs on {directory} (nothing holds its lock); to set its stored state aside, "
             f"run: railcal reset-learning --state-dir {directory}", EXIT_FAIL)
    _set_aside(directory)


def _ask_daemon(directory: Path, holder, timeout: float) -> None:
    how = holder.takes.get(REQUEST)
    if holder.pid is None:
        fail(f"{directory} is locked by a process whose pid is not recorded; cannot ask it to reset")
    if how is None:
        fail(f"the daemon (pid {holder.pid}) on {directory} does not take reset requests (an older railcal); "
             f"stop it and run: railcal reset-learning --state-dir {directory}", EXIT_FAIL)
    sig = getattr(signal.Signals, how, None) if how.startswith("SIG") else None
    if sig is None:
        fail(f"the daemon (pid {holder.pid}) asks for reset requests by {how!r}, which this railcal does not know")
    before = _stored(directory)
    resets_before = before.resets if before is not None else 0
    seq_before = before.seq if before is not None else -1
    try:
        os.kill(holder.pid, sig)
    except ProcessLookupError:
        fail(f"the daemon (pid {holder.pid}) on {directory} has just stopped; run again", EXIT_FAIL)
    except PermissionError:
        fail(f"not allowed to signal the daemon (pid {holder.pid}) on {directory}: run as root or as its user")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        now = _stored(directory)
        if now is not None and now.seq > seq_before and now.resets > resets_before:
            theta = "theta = 1 in every cell" if not now.cells else f"{len(now.cells)} cells"
            typer.echo(f"learning reset by the daemon (pid {holder.pid}): {theta}, saved in {directory} "
                       f"(generation {now.seq}, reset {now.resets})")
            raise typer.Exit(EXIT_OK)
        time.sleep(0.05)
    fail(f"asked the daemon (pid {holder.pid}) to reset, but it saved no reset state in {directory} within "
         f"{timeout:g} s; see its log (journalctl -u railcal) for 'learning reset' or 'state save failed'", EXIT_FAIL)


def _set_aside(directory: Path) -> None:
    if not directory.is_dir():
        fail(f"nothing to reset: {directory} does not exist", EXIT_FAIL)
    store = StateStore(directory)
    with store:  # no daemon may start on it meanwhile (a starting one exits 2 naming this pid)
        moved = store.set_aside_learning("reset")
    if not moved:
        fail(f"nothing to reset: no learned state in {directory}", EXIT_FAIL)
    for name in moved:
        typer.echo(f"set aside: {directory / name}")
    typer.echo(f"learning reset: the next daemon start on {directory} begins at theta = 1 (to undo, copy a "
               f"set-aside file back to state-a.json while no daemon runs)")
