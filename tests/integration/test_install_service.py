"""``railcal install-service`` into throwaway roots: validation, instances per channel, --force,
the README's bench-PC steps (a venv under /opt from a clone) and ``systemd-analyze verify``.

The fast tests stage a venv as ``python3 -m venv /opt/railcal`` leaves it (Debian's /usr/bin/python3,
``bin/railcal`` as pip writes console scripts) below the root; the slow test runs the README steps
for real (pip install of a copy of this checkout) and then the installed ``railcal``.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from railcal.cli.app import app
from railcal.config import load_config
from railcal.errors import ConfigError
from railcal.systemd import install as inst

REPO = Path(__file__).resolve().parents[2]
SYSTEM_PYTHON = Path("/usr/bin/python3")  # what a fresh Debian/Ubuntu bench PC has

CONSOLE_SCRIPT = """#!{python}
# -*- coding: utf-8 -*-
import re
import sys
from railcal.cli.app import main
if __name__ == '__main__':
    sys.argv[0] = re.sub(r'(-script\\.pyw|\\.exe)?$', '', sys.argv[0])
    sys.exit(main())
"""


def stage_venv(root: Path, prefix: str = "opt/railcal") -> Path:
    """A venv at ROOT/PREFIX made by the system Python, with pip's ``railcal`` console script.

    :returns: the script's path below ``root``.
    """
    venv = root / prefix
    if SYSTEM_PYTHON.exists():
        r = subprocess.run([str(SYSTEM_PYTHON), "-m", "venv", "--without-pip", str(venv)], capture_output=True,
                           text=True)
        assert r.returncode == 0, r.stderr
    else:  # the layout venv makes: bin/python -> an interpreter outside the hidden trees
        (venv / "bin").mkdir(parents=True)
        (venv / "bin/python").symlink_to("/bin/sh")
    script = venv / "bin/railcal"
    script.write_text(CONSOLE_SCRIPT.format(python=f"/{prefix}/bin/python"))
    script.chmod(0o755)
    return script


def run_cli(*args: str):
    return CliRunner().invoke(app, ["install-service", *args])


def one_line_error(result, *needles: str) -> str:
    """Exit 2, exactly one ``error:`` line, no traceback; returns the line."""
    out = result.output
    assert result.exit_code == 2, out
    assert "Traceback" not in out and result.exception is None or isinstance(result.exception, SystemExit), out
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), out
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def root(tmp_path) -> Path:
    r = tmp_path / "root"
    r.mkdir()
    stage_venv(r)
    return r


EXE = "/opt/railcal/bin/railcal"


def files_below(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted((root / "etc").rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------------------------
# what is written
# ----------------------------------------------------------------------------------------------
def test_install_writes_instance_unit_network_and_config(root):
    r = run_cli("--root", str(root), "--channel", "can1", "--bitrate", "250000", "--executable", EXE)
    assert r.exit_code == 0, r.output
    unit = (root / "etc/systemd/system/railcal@.service").read_text()
    assert f"ExecStart={EXE} run --config /etc/railcal/%i.toml" in unit
    assert "StateDirectory=railcal/%i" in unit and "RestartPreventExitStatus=2" in unit
    assert not (root / "etc/systemd/system/railcal.service").exists()
    net = (root / "etc/systemd/network/80-railcal-can1.network").read_text()
    assert re.search(r"^Name=can1$", net, re.M) and re.search(r"^BitRate=250000$", net, re.M)
    assert not (root / "etc/systemd/network/80-railcal-can0.network").exists()
    cfg_path = root / "etc/railcal/can1.toml"
    data = tomllib.loads(cfg_path.read_text())
    assert data["bus"] == {**data["bus"], "interface": "socketcan", "channel": "can1", "bitrate": 250000}
    assert data["state"]["directory"] == "/var/lib/railcal/can1"
    cfg = load_config(cfg_path)  # the daemon accepts it as written
    assert cfg.bus.bitrate == 250000 and str(cfg.state.directory) == "/var/lib/railcal/can1"
    for p in (cfg_path, root / "etc/systemd/system/railcal@.service"):
        assert p.stat().st_mode & 0o777 == 0o644  # the dynamic user must read the config
    assert "systemctl enable --now railcal@can1" in r.output
    assert "wrote /etc/railcal/can1.toml" in r.output


def test_second_channel_adds_an_instance_and_leaves_the_first_intact(root):
    assert run_cli("--root", str(root), "--channel", "can0", "--executable", EXE).exit_code == 0
    cfg0 = root / "etc/railcal/can0.toml"
    cfg0.write_text(cfg0.read_text().replace("volumetric_efficiency = 0.92", "volumetric_efficiency = 0.88"))
    before = files_below(root)
    r = run_cli("--root", str(root), "--channel", "can1", "--bitrate", "1000000", "--executable", EXE)
    assert r.exit_code == 0, r.output
    after = files_below(root)
    for name in ("etc/railcal/can0.toml", "etc/systemd/network/80-railcal-can0.network"):
        assert after[name] == before[name]
    assert after["etc/systemd/system/railcal@.service"] == before["etc/systemd/system/railcal@.service"]
    assert set(after) - set(before) == {"etc/railcal/can1.toml", "etc/systemd/network/80-railcal-can1.network"}
    states = {tomllib.loads(after[f"etc/railcal/can{i}.toml"].decode())["state"]["directory"] for i in (0, 1)}
    assert states == {"/var/lib/railcal/can0", "/var/lib/railcal/can1"}


def test_rerun_keeps_an_edited_config_unless_force(root):
    assert run_cli("--root", str(root), "--channel", "can0", "--executable", EXE).exit_code == 0
    cfg = root / "etc/railcal/can0.toml"
    net = root / "etc/systemd/network/80-railcal-can0.network"
    edited = cfg.read_text().replace("theta_max = 1.25", "theta_max = 1.2")
    cfg.write_text(edited)
    r = run_cli("--root", str(root), "--channel", "can0", "--bitrate", "250000", "--executable", EXE)
    assert r.exit_code == 0, r.output
    assert cfg.read_text() == edited
    assert "BitRate=500000" in net.read_text()  # kept as well: it is the user's file once written
    assert "kept  /etc/railcal/can0.toml" in r.output
    assert "its [bus] bitrate is 500000, not 250000" in r.output  # the mismatch is said, not hidden
    r = run_cli("--root", str(root), "--channel", "can0", "--bitrate", "250000", "--executable", EXE, "--force")
    assert r.exit_code == 0, r.output
    assert "theta_max = 1.25" in cfg.read_text() and "bitrate = 250000" in cfg.read_text()
    assert "BitRate=250000" in net.read_text()
    assert not list(root.rglob(".*.tmp"))  # no temp files left behind


def test_old_single_unit_is_reported(root):
    (root / "etc/systemd/system").mkdir(parents=True)
    (root / "etc/systemd/system/railcal.service").write_text("[Service]\nExecStart=/x\n")
    r = run_cli("--root", str(root), "--executable", EXE)
    assert r.exit_code == 0 and "Moving from railcal.service" in r.output, r.output


def test_unit_keeps_the_daemon_contract_and_expands_specifiers_safely(tmp_path):
    text = inst.render_unit(EXE, ["file:///opt/rail%20cal/README.md"])
    for line in ("Type=notify", "NotifyAccess=main", "WatchdogSec=10s", "Restart=on-failure",
                 "RestartPreventExitStatus=2", "DynamicUser=yes", "StateDirectory=railcal/%i",
                 "SystemCallFilter=@system-service", "SystemCallErrorNumber=EPERM", "PrivateUsers=yes",
                 "RestrictAddressFamilies=AF_CAN AF_UNIX", "IPAddressDeny=any", "MemoryDenyWriteExecute=yes"):
        assert re.search(rf"^{re.escape(line)}$", text, re.M), line
    assert "Documentation=file:///opt/rail%%20cal/README.md" in text  # %% : systemd expands specifiers
    assert not re.search(r"^PrivateNetwork=", text, re.M)  # can0 lives in the host's namespace
    # every directive of the sandbox has its reason: a comment line right above it
    lines = text.splitlines()
    sandbox = lines[next(i for i, ln in enumerate(lines) if ln.startswith("# --- sandbox")):lines.index("[Install]")]
    directives = [i for i, ln in enumerate(sandbox) if ln and not ln.startswith("#")]
    assert len(directives) >= 35
    for i in directives:
        assert sandbox[i - 1].startswith("#"), f"no reason given above {sandbox[i]}"


def test_documentation_points_to_files_that_exist():
    uris = inst.documentation_uris()
    assert uris
    for u in uris:
        assert u.startswith("file://")
        assert Path(u.removeprefix("file://")).is_file(), u


def test_instance_config_names_the_instance_file():
    assert inst.instance_config("can1") == Path("/etc/railcal/can1.toml")
    assert inst.state_directory("vcan0") == Path("/var/lib/railcal/vcan0")
    for bad in ("../etc/passwd", "", "can 1", "a\nb", "x" * 16):
        with pytest.raises(ConfigError, match="--instance"):
            inst.instance_config(bad)


# ----------------------------------------------------------------------------------------------
# what is refused: exit 2, one line, nothing written
# ----------------------------------------------------------------------------------------------
BAD_CHANNELS = {
    "can0\nExecStartPre=/bin/sh": "newline or control character",
    "can0\r": "newline or control character",
    "can\t0": "newline or control character",
    "../": "cannot contain '/'",
    "..": "not a valid Linux interface name",
    ".": "not a valid Linux interface name",
    "": "must not be empty",
    "can 0": "cannot contain ' '",
    "can:0": "cannot contain ':'",
    "a" * 16: "longer than 15 bytes",
    "cän0" * 4: "longer than 15 bytes",
    "can*": "use letters, digits",
    "can%i": "use letters, digits",
}


@pytest.mark.parametrize("channel", list(BAD_CHANNELS), ids=[repr(c)[:20] for c in BAD_CHANNELS])
def test_bad_channel_is_refused_and_nothing_written(root, channel):
    r = run_cli("--root", str(root), "--channel", channel, "--executable", EXE)
    one_line_error(r, "--channel", BAD_CHANNELS[channel])
    assert not (root / "etc").exists()


def test_valid_interface_names_pass():
    for name in ("can0", "vcan1", "slcan0", "can_ecu-1.2", "a", "x" * 15):
        assert inst.validate_channel(name) == name


@pytest.mark.parametrize("bitrate, ok", [(9999, False), (10000, True), (1000000, True), (1000001, False),
                                         (0, False), (-500000, False)])
def test_bitrate_range(root, bitrate, ok):
    r = run_cli("--root", str(root), "--bitrate", str(bitrate), "--executable", EXE)
    if ok:
        assert r.exit_code == 0, r.output
    else:
        one_line_error(r, "--bitrate", "10000..1000000")


def test_bad_executables_are_refused(root):
    cases = {
        EXE + "\nExecStartPre=/bin/sh -c id": "newline or control character",
        "opt/railcal/bin/railcal": "absolute path",
        "/opt/rail cal/bin/railcal": "systemd would interpret",
        "/opt/railcal/bin/rail%ical": "systemd would interpret",
        "/opt/railcal/bin/$RAILCAL": "systemd would interpret",
        "/opt/railcal/bin/missing": "No such file or directory",
        "/opt/railcal/bin": "not a regular file",
    }
    for exe, why in cases.items():
        one_line_error(run_cli("--root", str(root), "--executable", exe), "--executable", why)
    assert not (root / "etc").exists()


@pytest.mark.parametrize("where", ["tmp/railcal", "var/tmp/railcal", "home/bench/venv", "root/venv"])
def test_executable_hidden_by_the_sandbox_is_refused(tmp_path, where):
    root = tmp_path / "root"
    exe = stage_venv(root, where)
    line = one_line_error(run_cli("--root", str(root), "--executable", str(exe)), "hides this path from the service")
    assert ("PrivateTmp=yes" if "tmp" in where else "ProtectHome=yes") in line


def test_link_or_interpreter_into_home_is_refused(tmp_path):
    root = tmp_path / "root"
    stage_venv(root, "home/bench/venv")
    (root / "usr/local/bin").mkdir(parents=True)
    (root / "usr/local/bin/railcal").symlink_to("/home/bench/venv/bin/railcal")
    one_line_error(run_cli("--root", str(root), "--executable", "/usr/local/bin/railcal"),
                   "through /home", "ProtectHome=yes")
    # a venv under /opt made from a Python under /home (pyenv, conda): the script is fine, its
    # interpreter is not
    exe = stage_venv(root, "opt/railcal")
    (root / "opt/railcal/bin/python").unlink()
    (root / "opt/railcal/bin/python").symlink_to("/home/bench/venv/bin/python")
    one_line_error(run_cli("--root", str(root), "--executable", str(exe)), "its interpreter", "ProtectHome=yes")


def test_executable_the_dynamic_user_cannot_reach_is_refused(root):
    (root / "opt/railcal").chmod(0o700)
    one_line_error(run_cli("--root", str(root), "--executable", EXE), "/opt/railcal has mode 0700", "o+x")
    (root / "opt/railcal").chmod(0o755)
    (root / EXE.lstrip("/")).chmod(0o750)
    one_line_error(run_cli("--root", str(root), "--executable", EXE), "mode 0750", "o+rx")


def test_unwritable_target_is_one_line(root):
    (root / "etc").write_text("not a directory")
    one_line_error(run_cli("--root", str(root), "--executable", EXE), "cannot write")


def test_executable_given_below_the_root_is_written_as_the_target_sees_it(root):
    r = run_cli("--root", str(root), "--executable", str(root / EXE.lstrip("/")))
    assert r.exit_code == 0, r.output
    assert f"ExecStart={EXE} run" in (root / "etc/systemd/system/railcal@.service").read_text()


def test_config_template_without_the_keys_still_gets_them():
    text = inst.render_config("can7", 125000, template='dbc = ["builtin:railcal.dbc"]\n[bus]\n# nothing\n')
    data = tomllib.loads(text)
    assert data["bus"] == {"interface": "socketcan", "channel": "can7", "bitrate": 125000}
    assert data["state"]["directory"] == "/var/lib/railcal/can7"
    # a [bus] bitrate further down, after a sub-table, is not mistaken for [bus]'s own key
    text = inst.render_config("can7", 125000, template='[bus]\nchannel = "x"\n[bus2]\nbitrate = 1\n')
    data = tomllib.loads(text)
    assert data["bus"]["bitrate"] == 125000 and data["bus2"]["bitrate"] == 1


# ----------------------------------------------------------------------------------------------
# systemd's own checks on what was installed
# ----------------------------------------------------------------------------------------------
def add_os_units(root: Path) -> None:
    """The OS's unit files (sysinit.target, ...) into the root, as a Debian install has them."""
    for src in (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system")):
        if src.is_dir():
            shutil.copytree(src, root / "usr/lib/systemd/system", symlinks=True, dirs_exist_ok=True)
            return
    pytest.skip("no /usr/lib/systemd/system here to stand for the OS's units")


def verify(root: Path, unit: str) -> subprocess.CompletedProcess:
    return subprocess.run(["systemd-analyze", "verify", f"--root={root}", unit], capture_output=True, text=True)


def exposure(root: Path, unit: str) -> float:
    r = subprocess.run(["systemd-analyze", "security", "--offline=yes", f"--root={root}", "--no-pager", unit],
                       capture_output=True, text=True)
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", r.stdout)
    assert m, r.stdout + r.stderr
    return float(m.group(1))


needs_systemd = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                   reason="systemd-analyze not installed (scripts/test installs systemd)")


@needs_systemd
def test_two_instances_verify_and_score_at_most_2(root):
    for ch in ("can0", "can1"):
        assert run_cli("--root", str(root), "--channel", ch, "--executable", EXE).exit_code == 0
    add_os_units(root)
    for ch in ("can0", "can1"):
        r = verify(root, f"railcal@{ch}.service")
        assert r.returncode == 0 and "railcal@" not in r.stderr, r.stderr
        assert exposure(root, f"railcal@{ch}.service") <= 2.0
    # the check is real: a missing executable fails it
    (root / EXE.lstrip("/")).unlink()
    r = verify(root, "railcal@can0.service")
    assert r.returncode != 0 and "/opt/railcal/bin/railcal" in r.stderr


@needs_systemd
def test_security_score_before_and_after():
    """The single unit of 0.1.0 scored 3.0; the template must stay at 2.0 or lower."""
    score = {}
    for name, text in (("old", OLD_UNIT), ("new", inst.render_unit(EXE, []))):
        d = Path(os.environ.get("TMPDIR", "/tmp")) / f"railcal-score-{os.getpid()}-{name}"
        (d / "etc/systemd/system").mkdir(parents=True, exist_ok=True)
        unit = "railcal.service" if name == "old" else "railcal@.service"
        (d / "etc/systemd/system" / unit).write_text(text)
        try:
            score[name] = exposure(d, "railcal.service" if name == "old" else "railcal@can0.service")
        finally:
            shutil.rmtree(d)
    assert score["old"] == pytest.approx(3.0, abs=0.05)
    assert score["new"] <= 2.0
    print(f"systemd-analyze security --offline=yes: {score['old']} -> {score['new']}")


# the unit as railcal 0.1.0 shipped it (git show 5a9d40b:service/systemd/railcal.service, minus comments)
OLD_UNIT = """[Unit]
Description=railcal
After=network.target
[Service]
Type=notify
NotifyAccess=main
ExecStart=/opt/railcal/bin/railcal run --config /etc/railcal/railcal.toml
Restart=on-failure
WatchdogSec=10s
DynamicUser=yes
StateDirectory=railcal
StateDirectoryMode=0700
ConfigurationDirectory=railcal
CapabilityBoundingSet=
AmbientCapabilities=
NoNewPrivileges=yes
ProtectSystem=strict
ProtectHome=yes
PrivateTmp=yes
PrivateDevices=yes
ProtectKernelTunables=yes
ProtectKernelModules=yes
ProtectKernelLogs=yes
ProtectControlGroups=yes
ProtectClock=yes
ProtectHostname=yes
RestrictNamespaces=yes
RestrictRealtime=yes
RestrictSUIDSGID=yes
LockPersonality=yes
SystemCallArchitectures=native
RestrictAddressFamilies=AF_CAN AF_UNIX AF_NETLINK
IPAddressDeny=any
UMask=0077
[Install]
WantedBy=multi-user.target
"""


# ----------------------------------------------------------------------------------------------
# the README's bench-PC steps, verbatim but below a throwaway root
# ----------------------------------------------------------------------------------------------
def copy_checkout(dest: Path) -> None:
    """What ``git clone`` of this checkout holds (tracked and new files, nothing ignored)."""
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                           capture_output=True, check=True).stdout.split(b"\0")
    for rel in filter(None, files):
        src = REPO / os.fsdecode(rel)
        if src.is_file():
            (dest / os.fsdecode(rel)).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / os.fsdecode(rel))


@pytest.mark.slow
def test_readme_bench_pc_steps_into_a_throwaway_root(tmp_path):
    """python3 -m venv /opt/railcal; /opt/railcal/bin/pip install CLONE; railcal install-service;
    systemd-analyze verify - with every path below ROOT."""
    if not SYSTEM_PYTHON.exists():
        pytest.skip("no /usr/bin/python3 (the bench PC's Python) here")
    if subprocess.run([str(SYSTEM_PYTHON), "-c", "import ensurepip, venv"], capture_output=True).returncode:
        pytest.skip("/usr/bin/python3 cannot make venvs (apt install python3-venv)")
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    root = tmp_path / "root"
    clone = tmp_path / "clone"
    copy_checkout(clone)
    venv = root / "opt/railcal"
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    env["PATH"] = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"  # sudo's secure_path
    steps = [
        [str(SYSTEM_PYTHON), "-m", "venv", str(venv)],
        [str(venv / "bin/pip"), "install", "-q", "--disable-pip-version-check", str(clone)],
        [str(venv / "bin/railcal"), "install-service", "--root", str(root), "--channel", "can0", "--bitrate", "500000"],
        [str(venv / "bin/railcal"), "install-service", "--root", str(root), "--channel", "can1", "--bitrate", "250000"],
    ]
    for step in steps:
        r = subprocess.run(step, capture_output=True, text=True, env=env, cwd=tmp_path)
        assert r.returncode == 0, f"{step}:\n{r.stdout}\n{r.stderr}"
    unit = (root / "etc/systemd/system/railcal@.service").read_text()
    assert "ExecStart=/opt/railcal/bin/railcal run --config /etc/railcal/%i.toml" in unit
    docs = re.findall(r"^Documentation=(file://\S+)", unit, re.M)
    assert docs and all((root / d.removeprefix("file:///")).is_file() for d in docs), docs  # resolves once installed
    for ch in ("can0", "can1"):
        r = subprocess.run([str(venv / "bin/railcal"), "check-config", str(root / f"etc/railcal/{ch}.toml")],
                           capture_output=True, text=True, env=env)
        assert r.returncode == 0, r.stdout + r.stderr
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed: the install passed, verify not run")
    add_os_units(root)
    for ch in ("can0", "can1"):
        r = verify(root, f"railcal@{ch}.service")
        assert r.returncode == 0 and "railcal@" not in r.stderr, r.stderr
    assert exposure(root, "railcal@can1.service") <= 2.0
