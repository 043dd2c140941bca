"""One CLI convention, on every command (issue 12 item 6).

``--json`` is a flag that puts the JSON document on stdout instead of the table; ``--json-file PATH``
writes the same document to a file; every document carries ``railcal_version``; "never" is null in
JSON and ``never`` in text; piped output is not cut at 80 columns; ``demo --route``; the error
boundary's exit 3 and ``railcal --debug``. Real files, a real virtual bus, real subprocesses of the
installed console script where the process matters (pipes, --debug).
"""

from __future__ import annotations

import ast
import json
import os
import re
import subprocess
import sys
import uuid
from importlib import metadata
from pathlib import Path

import pytest
import typer
from conftest import ROOT, subprocess_env
from typer.testing import CliRunner

import railcal
from railcal.cli.app import COMMANDS, app

DATA = ROOT / "tests" / "data"
LOG, LOG_CFG = DATA / "demo-case1.blf", DATA / "demo-case1.toml"
BENCH_TOML = ROOT / "dbc" / "railcal-bench.toml"
RAILCAL = Path(sys.executable).with_name("railcal")
NO_SUMMARY = {"run", "install-service"}
"""Commands without a summary to print: the daemon, and the installer."""

NEVER_KEY = re.compile(r"^(cycles_to_|expected_cycles_to_|diagnostic_cycle$|activation_cycle$)")
"""Summary keys whose "never" used to be -1."""

runner = CliRunner()


def chan() -> str:
    return f"railcal-conv-{uuid.uuid4().hex[:8]}"


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("conv")
    run_csv, step_csv = d / "run.csv", d / "step.csv"
    assert runner.invoke(app, ["simulate", "--cycles", "400", "--csv", str(run_csv), "-q"]).exit_code == 0
    assert runner.invoke(app, ["simulate", "-s", "sensor-step-test", "--csv", str(step_csv), "-q"]).exit_code == 0
    return {"dir": d, "run_csv": run_csv, "step_csv": step_csv}


def _click_commands():
    return typer.main.get_command(app).commands


def test_json_is_a_flag_and_json_file_one_option_on_every_summary_command():
    for name, cmd in _click_commands().items():
        opts = {o: p for p in cmd.params for o in getattr(p, "opts", [])}
        if name in NO_SUMMARY:
            assert "--json" not in opts and "--json-file" not in opts, name
            continue
        assert "--json" in opts and opts["--json"].is_flag, f"{name}: --json must be a plain flag"
        assert "--json-file" in opts and not opts["--json-file"].is_flag, f"{name}: --json-file PATH"
        assert not any("json" in o for o in opts if o not in ("--json", "--json-file")), f"{name}: {sorted(opts)}"


def test_every_command_is_behind_the_boundary():
    registered = {c.name: c.callback for c in app.registered_commands}
    assert set(registered) == set(COMMANDS)
    assert all(getattr(f, "railcal_boundary", False) for f in registered.values())


def test_no_command_module_imports_another():
    """Shared code lives in railcal.cli.common or the library (apply_overrides, fuel_rows: railcal.sim.report)."""
    for path in (ROOT / "cli").glob("*.py"):
        if path.name == "app.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("railcal.cli"):
                assert node.module == "railcal.cli.common", f"{path.name} imports {node.module}"


def _cases(files, tmp: Path) -> list[tuple[str, list[str], int]]:
    return [
        ("simulate", ["simulate", "--cycles", "400"], 0),
        ("criterion", ["criterion"], 0),
        ("tune", ["tune", "--check", "-1.2,-1.2"], 0),
        ("identify-sensor", ["identify-sensor", str(files["step_csv"])], 0),
        ("check-config", ["check-config", str(BENCH_TOML)], 0),
        ("dump-dbc", ["dump-dbc"], 0),
        ("replay", ["replay", str(LOG), "--config", str(LOG_CFG)], 0),
        ("plot", ["plot", str(files["run_csv"]), "-o", str(tmp / "run.png")], 0),
        ("demo", ["demo", "--cycles", "100", "--speed", "20", "--route", "bench",
                  "--state-dir", str(tmp / "state")], 0),
        ("ecu-sim", ["ecu-sim", "--interface", "virtual", "--channel", chan(), "--cycles", "20", "--speed", "50"], 0),
        ("status", ["status", "-c", str(BENCH_TOML), "--interface", "virtual", "--channel", chan(), "--timeout", "0.2",
                    "--state-dir", str(tmp)], 1),
        ("monitor", ["monitor", "-c", str(BENCH_TOML), "--interface", "virtual", "--channel", chan(),
                     "--duration", "0.2"], 1),
        ("reset-learning", ["reset-learning", "--state-dir", str(tmp / "no-state")], 1),
        ("record", ["record", "-c", str(BENCH_TOML), "--interface", "virtual", "--channel", chan(), "--duration", "0.2",
                    "--csv", str(tmp / "rec.csv"), "--log", str(tmp / "rec.blf")], 1),
    ]


def _walk(doc, path=""):
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _walk(v, f"{path}.{k}")
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _walk(v, f"{path}[{i}]")
    else:
        yield path, doc


def test_json_on_stdout_and_in_the_file_with_the_version(files, tmp_path):
    version = metadata.version("railcal")
    assert version == railcal.__version__
    cases = _cases(files, tmp_path)
    assert {c[0] for c in cases} == set(COMMANDS) - NO_SUMMARY
    for name, argv, code in cases:
        jf = tmp_path / f"{name}.json"
        r = runner.invoke(app, [*argv, "--json", "--json-file", str(jf)])
        assert r.exit_code == code, f"{name}: {r.exit_code}\n{r.stdout}\n{r.stderr}\n{r.exception!r}"
        doc = json.loads(r.stdout)  # stdout is the document and nothing else: no table
        assert next(iter(doc)) == "railcal_version" and doc["railcal_version"] == version, name
        assert json.loads(jf.read_text()) == doc, f"{name}: --json-file differs from --json"
        for where, v in _walk(doc):
            if NEVER_KEY.match(where.rsplit(".", 1)[-1]):
                assert v is None or v >= 0, f"{name}: {where} = {v} (never is null)"
        table = runner.invoke(app, argv)  # without --json: the table, no JSON
        assert table.exit_code == code and not table.stdout.lstrip().startswith("{"), name
    assert not list(tmp_path.glob(".*")), "temporary files left behind"


def test_never_is_null_in_json_and_never_in_text():
    doc = json.loads(runner.invoke(app, ["simulate", "--cycles", "400", "--json"]).stdout)
    assert doc["cycles_to_1pct"] is None and doc["cycles_to_0_5pct"] is None and doc["diagnostic_cycle"] is None
    assert "never / never" in runner.invoke(app, ["simulate", "--cycles", "400"]).stdout
    converged = json.loads(runner.invoke(app, ["simulate", "--json"]).stdout)
    assert converged["cycles_to_1pct"] == 422  # SPEC 9, a count where there is one
    slow = runner.invoke(app, ["tune", "--check", "-0.01,0", "--json"])  # a 10 % step never settles to 1 %
    assert json.loads(slow.stdout)["expected_cycles_to_1pct"] is None
    assert "never" in runner.invoke(app, ["tune", "--check", "-0.01,0"]).stdout


def test_errors_stay_on_stderr_with_json():
    r = runner.invoke(app, ["simulate", "-s", "no-such-scenario", "--json"])
    assert r.exit_code == 2 and r.stdout == "" and r.stderr.startswith("error: no-such-scenario: ")


def test_piped_output_is_not_cut_at_80_columns():
    env = {k: v for k, v in subprocess_env().items() if k != "COLUMNS"}
    r = subprocess.run([str(RAILCAL), "check-config", str(BENCH_TOML)], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    first = r.stdout.splitlines()[0]
    assert re.fullmatch(r"OK \S+: \d+ mapped inputs, .* sends 0x3A0(, 0x[0-9A-F]+)*", first) and len(first) > 80, first
    # a table wider than 80 columns keeps its rows whole when not written to a terminal
    import io

    from railcal.cli.common import PipeConsole, summary_table

    out = io.StringIO()
    PipeConsole(file=out, _environ={}).print(summary_table("wide", [("a figure " * 8, "a value " * 8)]))
    row = next(ln for ln in out.getvalue().splitlines() if "a figure" in ln)
    assert row.count("a figure") == 8 and row.count("a value") == 8 and len(row) > 130, out.getvalue()


def test_demo_route():
    assert runner.invoke(app, ["demo", "--help"]).stdout.count("bench") >= 1
    assert runner.invoke(app, ["demo", "--route", "can-fd"]).exit_code == 2  # typer's own check


BROKEN = """
from railcal.cli import app as cli
from railcal.cli.common import boundary

def broken() -> None:
    {}["a key that is not there"]

cli.app.command("broken")(boundary(broken))
cli.main()
"""


def test_internal_error_is_exit_3_and_the_traceback_only_under_debug():
    """A bug (here a KeyError in a command) through the real entry point: one line, exit 3."""
    plain = subprocess.run([sys.executable, "-c", BROKEN, "broken"], capture_output=True, text=True,
                           env=subprocess_env(), timeout=120)
    assert plain.returncode == 3 and "Traceback" not in plain.stderr
    assert plain.stderr.count("\n") == 1 and plain.stderr.startswith("error: internal error: KeyError: ")
    debug = subprocess.run([sys.executable, "-c", BROKEN, "--debug", "broken"], capture_output=True, text=True,
                           env=subprocess_env(), timeout=120)
    assert debug.returncode == 3 and "Traceback (most recent call last)" in debug.stderr
    assert debug.stderr.rstrip().splitlines()[-1] == plain.stderr.rstrip()


def test_a_failed_command_leaves_none_of_its_outputs(tmp_path):
    """simulate writes its CSV, then the figure fails on a full device: the CSV is not left behind either."""
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    r = subprocess.run([str(RAILCAL), "simulate", "--cycles", "300", "--csv", str(tmp_path / "run.csv"),
                        "--json-file", str(tmp_path / "run.json"), "--plot", "/dev/full"], capture_output=True,
                       text=True, env=subprocess_env(), timeout=300)
    assert r.returncode == 2 and r.stderr == "error: /dev/full: No space left on device\n", r.stderr
    assert os.listdir(tmp_path) == []


def test_an_output_nothing_was_written_to_is_not_created(tmp_path):
    """A log without an engine cycle (exit 1): the CSV holds the header, there is no figure to draw."""
    import can

    log = tmp_path / "one-frame.asc"
    with can.Logger(str(log)) as w:
        w.on_message_received(can.Message(arbitration_id=0x123, data=b"\x00" * 8, timestamp=1.0))
    r = runner.invoke(app, ["replay", str(log), "--config", str(LOG_CFG), "--csv", str(tmp_path / "r.csv"),
                            "--plot", str(tmp_path / "r.png")])
    assert r.exit_code == 1 and "no engine cycle" in r.stderr
    assert (tmp_path / "r.csv").read_text().startswith("# railcal cycle record") and not (tmp_path / "r.png").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one-frame.asc", "r.csv"]
