"""Every railcal command against a corpus of bad inputs: exit 2 (1 where the result is negative),
one ``error:`` line per problem, never a traceback, and nothing left behind that looks like a result.

The corpus is ``tests/data/bad/`` (see its README) plus three files derived at test time from
shipped ones, so they stay valid in every other respect: a scenario with ``seed = -1`` (from the
shipped paper-case1), a configuration with ``output.data_ids = {RC_Theta = -1}`` (from
dbc/railcal-bench.toml) and a BLF cut in the middle (from tests/data/demo-case1.blf).

Every case runs in-process through typer's CliRunner on the real application
(``railcal.cli.app``); a sample of them runs again as real subprocesses of the installed
``railcal`` console script. Each case runs in its own directory with an empty ``out/`` the command
may be asked to write into: after a failure ``out/`` must still be empty (no output, no temporary
file).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import uuid
from importlib import resources
from pathlib import Path

import pytest
from conftest import ROOT, subprocess_env
from typer.testing import CliRunner

from railcal.cli.app import COMMANDS, app

BAD = ROOT / "tests" / "data" / "bad"
GOOD_LOG = ROOT / "tests" / "data" / "demo-case1.blf"
GOOD_CFG = ROOT / "tests" / "data" / "demo-case1.toml"
BENCH_TOML = ROOT / "dbc" / "railcal-bench.toml"
RAILCAL = Path(sys.executable).with_name("railcal")

GEN = "{gen}"
"""Placeholder for the directory of the derived files (the ``derived`` fixture)."""
CHAN = "{chan}"
"""Placeholder for a virtual-bus channel of the case's own."""

CONFIGS = ["latin1.toml", "directory.toml", "empty.toml", "deep-array.toml", "syntax.toml", "data-ids-scalar.toml",
           "missing.toml", f"{GEN}/data-id-range.toml"]
SCENARIOS = ["latin1.toml", "directory.toml", "empty.toml", "deep-array.toml", "syntax.toml", "missing.toml",
             f"{GEN}/seed-negative.toml"]
LOGS = ["empty.blf", "corrupt.blf", "garbage.blf", "garbage.asc", "garbage.csv", "directory.toml", "missing.blf",
        "latin1.toml"]
CSVS = ["empty.csv", "garbage.csv", "latin1.csv", "garbage-values.csv", "directory.toml", "missing.csv", "corrupt.blf"]
DBCS = ["not-a-dbc.dbc", "empty.toml", "directory.toml", "missing.dbc"]


def _bad(name: str) -> str:
    return name if name.startswith(GEN) else str(BAD / name)


def cases() -> list[tuple[str, list[str], int]]:
    """(id, argv, expected exit code) for every command: each bad file argument, each bad option value."""
    out: list[tuple[str, list[str], int]] = []

    def add(cid: str, argv: list[str], code: int = 2) -> None:
        out.append((cid, argv, code))

    for f in CONFIGS:
        cfg = _bad(f)
        add(f"check-config:{f}", ["check-config", cfg])
        add(f"run:{f}", ["run", "--config", cfg])
        add(f"status:{f}", ["status", "--config", cfg, "--interface", "virtual", "--channel", CHAN, "--timeout", "0.1"])
        add(f"monitor:{f}", ["monitor", "--config", cfg, "--interface", "virtual", "--channel", CHAN,
                             "--duration", "0.1"])
        add(f"record:{f}", ["record", "--config", cfg, "--csv", "out/c.csv", "--log", "out/f.blf", "--duration", "0.1"])
        add(f"replay-config:{f}", ["replay", str(GOOD_LOG), "--config", cfg, "--csv", "out/r.csv"])
    for f in SCENARIOS + ["no-such-shipped-scenario"]:
        scn = _bad(f) if f != "no-such-shipped-scenario" else f
        add(f"simulate:{f}", ["simulate", "-s", scn, "--csv", "out/s.csv", "--json-file", "out/s.json"])
        add(f"criterion:{f}", ["criterion", "-s", scn])
        add(f"tune:{f}", ["tune", "-s", scn])
        add(f"demo:{f}", ["demo", "-s", scn, "--json-file", "out/d.json"])
        add(f"ecu-sim:{f}", ["ecu-sim", "-s", scn, "--interface", "virtual", "--channel", CHAN, "--cycles", "5"])
    for f in LOGS:
        add(f"replay:{f}", ["replay", _bad(f), "--config", str(GOOD_CFG), "--csv", "out/r.csv",
                            "--json-file", "out/r.json"])
    add("replay:truncated.blf", ["replay", f"{GEN}/truncated.blf", "--config", str(GOOD_CFG)], 1)
    for f in CSVS:
        add(f"identify-sensor:{f}", ["identify-sensor", _bad(f), "--json-file", "out/i.json"])
        add(f"plot:{f}", ["plot", _bad(f), "-o", "out/p.png"])
    for f in DBCS:
        add(f"dump-dbc:{f}", ["dump-dbc", _bad(f)])

    options = {
        "simulate": [["--cycles", "0"], ["--cycles", "1e20"], ["--cycles", "100000000000000000000"], ["--gains", "x"],
                     ["--gains", "-1,nan"], ["--gains", "-1,inf"], ["--o2-noise", "inf"], ["--o2-noise", "-1"],
                     ["--lead", "0"], ["--ensemble", "-1"], ["--plot", "out/x.xyz"], ["--csv", "out/none/x.csv"],
                     ["--plot", "out/none/x.png"], ["--json-file", "out"], ["--json-file", "out/none/x.json"],
                     ["--csv", "out/same", "--json-file", "out/same"], ["--json", "-"]],
        "criterion": [["--gains", "a,b"], ["--gains", "-1"], ["--json-file", "out/none/c.json"]],
        "tune": [["--point", "99"], ["--point", "100000000000000000000"], ["--check", "auto"], ["--check", "x"],
                 ["--o2-noise", "nan"], ["--budget-mg", "0"]],
        "demo": [["--route", "nope"], ["--cycles", "10"],
                 ["--cycles", "100000000000000000000"], ["--speed", "0"], ["--speed", "nan"], ["--plot", "out/x.xyz"],
                 ["--json-file", "out/none/x.json"], ["--plot", "out"]],
        "ecu-sim": [["--interface", "no-such-interface"], ["--mute", "garbage"], ["--mute", "ECU_Engine@a-b"],
                    ["--speed", "0"], ["--theta-timeout-ms", "-5"],
                    ["--interface", "virtual", "--csv", "out/none/e.csv"],
                    ["--interface", "virtual", "--json-file", "out"]],
        "identify-sensor": [["--period", "0"], ["--max-delay", "-1"], ["--max-lag", "inf"]],
        "run": [["--config", str(BENCH_TOML), "--max-cycles", "0"]],
        "monitor": [["--config", str(BENCH_TOML), "--interface", "no-such-interface", "--duration", "0.1"],
                    ["--config", str(BENCH_TOML), "--interface", "virtual", "--duration", "0"],
                    ["--config", str(BENCH_TOML), "--interface", "virtual", "--refresh", "inf", "--duration", "0.1"]],
        "status": [["--config", str(BENCH_TOML), "--interface", "no-such-interface", "--timeout", "0.1"],
                   ["--config", str(BENCH_TOML), "--interface", "virtual", "--timeout", "0"]],
        "record": [["--config", str(BENCH_TOML), "--csv", "out/c.csv", "--log", "out/f.unknown", "--duration", "0.1"],
                   ["--config", str(BENCH_TOML), "--csv", "out/c.csv", "--log", "out/none/f.blf", "--duration", "0.1"],
                   ["--config", str(BENCH_TOML), "--csv", "out/none/c.csv", "--log", "out/f.blf", "--duration", "0.1"],
                   ["--config", str(BENCH_TOML), "--csv", "out/c.csv", "--log", "out/f.blf",
                    "--interface", "no-such-interface", "--duration", "0.1"],
                   ["--config", str(BENCH_TOML), "--csv", "out/c.csv", "--log", "out/f.blf", "--duration", "-1"]],
        "replay": [[str(GOOD_LOG), "--config", str(GOOD_CFG), "--plot", "out/x.xyz"],
                   [str(GOOD_LOG), "--config", str(GOOD_CFG), "--csv", "out/none/x.csv"],
                   [str(GOOD_LOG), "--config", str(GOOD_CFG), "--json-file", "out"]],
        "plot": [[f"{GEN}/run.csv", "-o", "out/x.xyz"], [f"{GEN}/run.csv", "-o", "out"],
                 [f"{GEN}/run.csv", "-o", "out/none/x.png"],
                 [f"{GEN}/run.csv", "-o", "out/p.png", "--json-file", "out"]],
        "install-service": [["--root", str(BAD / "empty.toml")], ["--bitrate", "1"]],
        "check-config": [[str(BENCH_TOML), "--json-file", "out/none/x.json"]],
        "dump-dbc": [["--json-file", "out"]],
        "reset-learning": [[], ["--state-dir", str(BENCH_TOML)], ["--state-dir", "out", "--timeout", "0"],
                           ["--config", str(BAD / "empty.toml")]],
    }
    for cmd, variants in options.items():
        for argv in variants:
            add(f"{cmd}:{' '.join(argv)}", [cmd, *argv])
    return out


CASES = cases()


@pytest.fixture(scope="module")
def derived(tmp_path_factory) -> Path:
    """The bad files made from shipped ones (valid in every other respect)."""
    d = tmp_path_factory.mktemp("derived")
    text = (resources.files("railcal.scenarios") / "paper-case1.toml").read_text()
    text, n = re.subn(r"(?m)^seed\s*=.*$", "seed = -1", text)
    (d / "seed-negative.toml").write_text(text if n else "seed = -1\n" + text)
    cfg, n = re.subn(r"(?m)^\[output\]$", "[output]\ndata_ids = { RC_Theta = -1 }", BENCH_TOML.read_text())
    assert n == 1
    (d / "data-id-range.toml").write_text(cfg)
    data = GOOD_LOG.read_bytes()
    (d / "truncated.blf").write_bytes(data[: len(data) // 2])
    r = CliRunner().invoke(app, ["simulate", "--cycles", "300", "--csv", str(d / "run.csv"), "-q"])
    assert r.exit_code == 0, r.output
    return d


def _argv(argv: list[str], derived: Path) -> list[str]:
    chan = f"railcal-bad-{uuid.uuid4().hex[:8]}"
    return [a.replace(GEN, str(derived)).replace(CHAN, chan) for a in argv]


def _check(cid: str, code: int, expected: int, stdout: str, stderr: str) -> None:
    """Exit code, no traceback; an exit 2 says why, in ``error: ...`` lines only (typer's usage box aside)."""
    text = stdout + stderr
    assert code == expected, f"{cid}: exit {code}, expected {expected}\nstdout:\n{stdout}\nstderr:\n{stderr}"
    assert "Traceback" not in text, f"{cid}: traceback\n{text}"
    assert "internal error" not in stderr, f"{cid}: {stderr}"
    if expected == 2:
        lines = [ln for ln in stderr.splitlines() if ln.strip()]
        assert lines, f"{cid}: exit 2 without a message"
        if lines[0].startswith("error:"):
            assert all(ln.startswith("error: ") for ln in lines), f"{cid}: not one error line per problem:\n{stderr}"
            assert len(lines[0]) > len("error: ") + 3, f"{cid}: {stderr}"


def test_every_command_is_in_the_corpus():
    covered = {argv[0] for _, argv, _ in CASES}
    assert covered == set(COMMANDS), set(COMMANDS) - covered


@pytest.mark.parametrize("cid,argv,expected", CASES, ids=[c[0] for c in CASES])
def test_bad_input_in_process(cid, argv, expected, derived, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "out").mkdir()
    r = CliRunner().invoke(app, _argv(argv, derived))
    assert r.exception is None or isinstance(r.exception, SystemExit), f"{cid}: {r.exception!r}"
    _check(cid, r.exit_code, expected, r.stdout, r.stderr)
    if expected == 2:
        assert sorted(os.listdir(tmp_path / "out")) == [], f"{cid}: left behind {os.listdir(tmp_path / 'out')}"


SUBPROCESS_SAMPLE = [
    "check-config:latin1.toml", "check-config:directory.toml", "check-config:deep-array.toml",
    f"check-config:{GEN}/data-id-range.toml", "simulate:directory.toml", f"simulate:{GEN}/seed-negative.toml",
    "simulate:--cycles 1e20", "simulate:--csv out/none/x.csv", "replay:corrupt.blf", "replay:empty.blf",
    "replay:truncated.blf", "identify-sensor:latin1.csv", "plot:garbage.csv", "demo:--route nope",
    f"record:--config {BENCH_TOML} --csv out/c.csv --log out/f.unknown --duration 0.1",
    "ecu-sim:--interface no-such-interface", "dump-dbc:not-a-dbc.dbc", "install-service:--bitrate 1",
]


@pytest.mark.parametrize("cid", SUBPROCESS_SAMPLE)
def test_bad_input_as_a_real_process(cid, derived, tmp_path):
    (tmp_path / "out").mkdir()
    _, argv, expected = next(c for c in CASES if c[0] == cid)
    r = subprocess.run([str(RAILCAL), *_argv(argv, derived)], capture_output=True, text=True, cwd=tmp_path,
                       env=subprocess_env(), timeout=300)
    _check(cid, r.returncode, expected, r.stdout, r.stderr)
    if expected == 2:
        assert sorted(os.listdir(tmp_path / "out")) == []


def test_truncated_log_replays_what_it_holds(derived, tmp_path):
    """Half of the fixture BLF: the first half of the run is replayed, a warning says why it stops, exit 1."""
    import json

    r = subprocess.run([str(RAILCAL), "replay", str(derived / "truncated.blf"), "--config", str(GOOD_CFG), "--json",
                        "--csv", str(tmp_path / "r.csv")], capture_output=True, text=True, env=subprocess_env(),
                       timeout=300)
    assert r.returncode == 1, r.stderr
    s = json.loads(r.stdout)
    assert s["truncated"] is True and "header says" in s["log_truncated"]
    assert s["frames"] > 5000 and s["cycles"] > 100  # replayed what it holds
    assert "warning:" in r.stderr and "ends early" in r.stderr and "Traceback" not in r.stderr
    # comment + header + the cycles it holds
    assert len((tmp_path / "r.csv").read_text().splitlines()) == s["cycles"] + 2
    whole = CliRunner().invoke(app, ["replay", str(GOOD_LOG), "--config", str(GOOD_CFG), "--json"])
    assert whole.exit_code == 0 and '"truncated": false' in whole.stdout


def test_plot_to_dev_full_names_the_real_path(tmp_path):
    """``-o /dev/full``: a PNG is written to exactly that path (no ``.png`` appended), the full device is an error."""
    csv_path = tmp_path / "s.csv"
    assert CliRunner().invoke(app, ["simulate", "--cycles", "300", "--csv", str(csv_path), "-q"]).exit_code == 0
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    existed = os.path.exists("/dev/full.png")
    r = subprocess.run([str(RAILCAL), "plot", str(csv_path), "-o", "/dev/full"], capture_output=True, text=True,
                       env=subprocess_env(), timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == "error: /dev/full: No space left on device", r.stderr
    assert os.path.exists("/dev/full.png") == existed  # nothing written next to the device
    r = CliRunner().invoke(app, ["plot", str(csv_path), "-o", str(tmp_path / "noext")])
    assert r.exit_code == 0 and "wrote " + str(tmp_path / "noext") + " (PNG)" in r.stderr
    assert (tmp_path / "noext").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not (tmp_path / "noext.png").exists()
