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
from typing import Annotated, Any

import typer

from railcal.cli.common import (
    EXIT_FAIL,
    EXIT_OK,
    JsonFile,
    JsonFlag,
    boundary,
    fail,
    load_daemon_config,
    print_json,
    save_json,
)
from railcal.daemon.state import SLOTS, LockHolder, StateStore, lock_holder, newest, read_generations

REQUEST = "reset-learning"


def _stored(directory: Path):
    """The newest valid generation in ``directory`` (read only), or None."""
    if not directory.is_dir():
        return None
    best = newest(read_generations(directory))
    return best.state if best is not None else None


@boundary
def command(
    config: Annotated[Path | None, typer.Option("--config", "-c", help="daemon configuration (TOML): its "
                                                   "state.directory")] = None,
    state_dir: Annotated[Path | None, typer.Option(help="the state directory (overrides the config's); with no "
                                                      "daemon running, its stored state is set aside")] = None,
    timeout: Annotated[float, typer.Option(min=0.1, max=600, help="wait this long for the daemon's confirming "
                                           "save, s")] = 10.0,
    json_flag: JsonFlag = False,
    json_file: JsonFile = None,
) -> None:
    """Reset the learned state to the default (theta = 1 in every cell, O2 offsets 0, diagnostic cleared).

    A running daemon is asked (SIGUSR1 to the pid in the state directory's lock file) and the command
    waits until it has saved the reset state. With --state-dir and no daemon running, the stored
    generations are set aside as state-?.json.reset-<UTC> and their names printed.
    Exit 0 done, 1 nothing to reset / no daemon / no confirmation, 2 bad input.
    """
    if config is None and state_dir is None:
        fail("give --config FILE (reset a running daemon) or --state-dir DIR (also when no daemon runs)")
    directory = state_dir
    if config is not None:
        cfg = load_daemon_config(config)
        if directory is None:
            sd = cfg.state.directory
            directory = sd if sd.is_absolute() else config.parent / sd
    assert directory is not None
    if directory.exists() and not directory.is_dir():
        fail(f"{directory}: not a directory")
    holder = lock_holder(directory) if directory.is_dir() else None
    report: dict[str, Any] = {"state_directory": str(directory), "reset": False, "action": "none", "pid": None,
              "generation": None, "resets": None, "set_aside": [], "message": ""}
    if holder is not None:
        _ask_daemon(directory, holder, timeout, report)
    elif state_dir is None:
        report["message"] = (f"no railcal daemon runs on {directory} (nothing holds its lock); to set its stored "
                             f"state aside, run: railcal reset-learning --state-dir {directory}")
    else:
        _set_aside(directory, report)
    save_json(json_file, report)
    if json_flag:
        print_json(report)
    elif report["reset"]:
        for path in report["set_aside"]:
            typer.echo(f"set aside: {path}")
        typer.echo(report["message"])
    else:
        typer.echo(f"error: {report['message']}", err=True)
    raise typer.Exit(EXIT_OK if report["reset"] else EXIT_FAIL)


def _ask_daemon(directory: Path, holder: LockHolder, timeout: float, report: dict[str, Any]) -> None:
    how = holder.takes.get(REQUEST)
    report["pid"] = pid = holder.pid
    if pid is None:
        fail(f"{directory} is locked by a process whose pid is not recorded; cannot ask it to reset")
    if how is None:
        report["message"] = (f"the daemon (pid {holder.pid}) on {directory} does not take reset requests (an older "
                             f"railcal); stop it and run: railcal reset-learning --state-dir {directory}")
        return
    if how not in signal.Signals.__members__:
        fail(f"the daemon (pid {holder.pid}) asks for reset requests by {how!r}, which this railcal does not know")
    sig = signal.Signals[how]
    before = _stored(directory)
    resets_before = before.resets if before is not None else 0
    seq_before = before.seq if before is not None else -1
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        report["message"] = f"the daemon (pid {holder.pid}) on {directory} has just stopped; run again"
        return
    except PermissionError:
        fail(f"not allowed to signal the daemon (pid {holder.pid}) on {directory}: run as root or as its user")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        now = _stored(directory)
        if now is not None and now.seq > seq_before and now.resets > resets_before:
            theta = "theta = 1 in every cell" if not now.cells else f"{len(now.cells)} cells"
            report.update(reset=True, action="daemon", generation=now.seq, resets=now.resets,
                          message=f"learning reset by the daemon (pid {holder.pid}): {theta}, saved in {directory} "
                                  f"(generation {now.seq}, reset {now.resets})")
            return
        time.sleep(0.05)
    report["message"] = (f"asked the daemon (pid {holder.pid}) to reset, but it saved no reset state in {directory} "
                         f"within {timeout:g} s; see its log (journalctl -u railcal) for 'learning reset' or "
                         f"'state save failed'")


def _set_aside(directory: Path, report: dict[str, Any]) -> None:
    if not directory.is_dir():
        report["message"] = f"nothing to reset: {directory} does not exist"
        return
    if not any(os.path.lexists(directory / name) for name in SLOTS):  # no lock file made where nothing is stored
        report["message"] = f"nothing to reset: no learned state in {directory}"
        return
    store = StateStore(directory)
    with store:  # no daemon may start on it meanwhile (a starting one exits 2 naming this pid)
        moved = store.set_aside_learning("reset")
    if not moved:
        report["message"] = f"nothing to reset: no learned state in {directory}"
        return
    report.update(reset=True, action="set_aside", set_aside=[str(directory / name) for name in moved],
                  message=f"learning reset: the next daemon start on {directory} begins at theta = 1 (to undo, "
                          f"copy a set-aside file back to state-a.json while no daemon runs)")
