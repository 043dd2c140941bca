"""Install railcal as systemd template instances, one per CAN channel.

``install(channel="can1")`` writes, below ``root`` (``/`` on a bench PC, a throwaway directory
when staging an image or testing):

* ``etc/systemd/system/railcal@.service``: the template unit shared by every instance,
* ``etc/systemd/network/80-railcal-CHANNEL.network``: systemd-networkd brings the channel up,
* ``etc/railcal/CHANNEL.toml``: the instance's config, with ``[bus] channel/bitrate`` and
  ``[state] directory = "/var/lib/railcal/CHANNEL"`` (the unit's ``StateDirectory=railcal/%i``).

Everything a user types is validated first (:class:`railcal.errors.ConfigError`, one line): the
values end up in unit files, where a newline would add directives and a ``%`` would be expanded.
"""

from __future__ import annotations

import os
import re
import shutil
import stat
import sys
import tomllib
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path, PurePosixPath

from railcal.errors import ConfigError
from railcal.shipped import shipped_file

UNIT_TEMPLATE = "railcal@.service"
NETWORK_TEMPLATE = "80-railcal.network"
CONFIG_TEMPLATE = "railcal-bench.toml"  # in railcal.dbc
OLD_UNIT = "railcal.service"  # the single unit of railcal <= 0.1 (migration: see README)

UNIT_DIR = PurePosixPath("/etc/systemd/system")
NETWORK_DIR = PurePosixPath("/etc/systemd/network")
CONFIG_DIR = PurePosixPath("/etc/railcal")
STATE_ROOT = PurePosixPath("/var/lib/railcal")

#: classic CAN bit rates a socketcan controller can be set to (bit/s)
BITRATE_MIN, BITRATE_MAX = 10_000, 1_000_000
IFNAMSIZ = 16  # Linux: interface names are at most IFNAMSIZ - 1 = 15 bytes

#: paths the unit hides from the service: PrivateTmp= (/tmp, /var/tmp), ProtectHome= (the rest)
HIDDEN_PREFIXES = ("/tmp", "/var/tmp", "/home", "/root", "/run/user")

_CONTROL = re.compile(r"[\x00-\x1f\x7f]")
_INSTANCE_SAFE = re.compile(r"[A-Za-z0-9_.-]+")
# characters systemd would interpret in ExecStart= (quoting, $VAR, %specifier, escapes)
_EXEC_UNSAFE = re.compile(r"[\s\"'\\$%;]")


# ----------------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------------
def validate_channel(name: str, what: str = "--channel") -> str:
    """Check that ``name`` is a Linux interface name usable as a systemd instance and file name.

    Linux (``dev_valid_name()``) accepts 1..15 bytes except ``/``, ``:``, whitespace, ``.`` and
    ``..``; railcal further keeps to letters, digits, ``_ . -`` because the name becomes
    ``railcal@NAME.service``, ``/etc/railcal/NAME.toml`` and a networkd ``Name=`` match (where
    ``*?[`` are globs).

    :param name: the channel, e.g. ``"can1"``.
    :param what: how the value is called in messages.
    :returns: ``name`` unchanged.
    :raises ConfigError: naming what is wrong.
    """
    if not name:
        raise ConfigError(f"{what}: an interface name must not be empty")
    if _CONTROL.search(name):
        raise ConfigError(f"{what} {name!r}: contains a newline or control character")
    if name in (".", ".."):
        raise ConfigError(f"{what} {name!r}: not a valid Linux interface name")
    if len(name.encode()) >= IFNAMSIZ:
        raise ConfigError(f"{what} {name!r}: longer than {IFNAMSIZ - 1} bytes, the Linux limit for interface names")
    bad = sorted({c for c in name if c in "/:" or c.isspace()})
    if bad:
        raise ConfigError(f"{what} {name!r}: Linux interface names cannot contain {' '.join(map(repr, bad))}")
    if not _INSTANCE_SAFE.fullmatch(name):
        raise ConfigError(f"{what} {name!r}: use letters, digits, '_', '.' or '-' (the name becomes a systemd "
                          "instance, a file name and a networkd match)")
    return name


def validate_bitrate(bitrate: int) -> int:
    """:raises ConfigError: outside :data:`BITRATE_MIN` .. :data:`BITRATE_MAX` bit/s (classic CAN)."""
    if isinstance(bitrate, bool) or not isinstance(bitrate, int) or not BITRATE_MIN <= bitrate <= BITRATE_MAX:
        raise ConfigError(f"--bitrate {bitrate!r}: a classic CAN bit rate is {BITRATE_MIN}..{BITRATE_MAX} bit/s")
    return bitrate


def _hidden_by_unit(path: str) -> str | None:
    """The sandbox directive that hides ``path`` from the service, or None."""
    for prefix in HIDDEN_PREFIXES:
        if path == prefix or path.startswith(prefix + "/"):
            return "PrivateTmp=yes" if prefix in ("/tmp", "/var/tmp") else "ProtectHome=yes"
    return None


class _Root:
    """Paths on the target system (``/opt/x``) and where they are on disk (``ROOT/opt/x``)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(os.path.abspath(root))

    @property
    def is_host(self) -> bool:
        return self.root == Path("/")

    def target(self, path: str) -> str:
        """``path`` as the target system sees it: a path below a staging root loses the root."""
        p = os.path.normpath(path)
        if not self.is_host:
            r = str(self.root)
            if p == r or p.startswith(r + "/"):
                p = "/" + os.path.relpath(p, r) if p != r else "/"
                p = os.path.normpath(p)
        return p

    def disk(self, target: str) -> Path:
        """Where ``target`` is written: ROOT/target."""
        return self.root / target.lstrip("/")

    def lookup(self, target: str) -> Path:
        """Where ``target`` is read: ROOT/target if it exists, else the host's ``target`` (a staging
        root holds what the install adds; the OS under it, e.g. /usr/bin/python3, is the host's)."""
        staged = self.disk(target)
        return staged if self.is_host or os.path.lexists(staged) else Path(target)

    def resolve(self, target: str, seen: list[str] | None = None) -> str:
        """Follow symlinks of ``target`` the way the target system will (absolute links stay in root).

        :param seen: collects every path walked through on the way (links and directories).
        """
        parts = [p for p in target.split("/") if p]
        done: list[str] = []
        hops = 0
        while parts:
            part = parts.pop(0)
            if part == ".":
                continue
            if part == "..":
                if done:
                    done.pop()
                continue
            walked = "/" + "/".join(done + [part])
            if seen is not None:
                seen.append(walked)
            cand = self.lookup(walked)
            if cand.is_symlink():
                hops += 1
                if hops > 40:
                    raise ConfigError(f"{target}: too many levels of symbolic links")
                link = os.readlink(cand)
                if link.startswith("/"):
                    done = []
                parts = [p for p in link.split("/") if p] + parts
            else:
                done.append(part)
        return "/" + "/".join(done)


def _check_reachable(root: _Root, target: str, what: str) -> None:
    """The service's transient user must reach ``target``: not hidden, every directory o+x, file o+rx."""
    walked: list[str] = [target]
    root.resolve(target, walked)
    for shown in walked:
        directive = _hidden_by_unit(shown)
        if directive:
            via = "" if shown == target else f" (through {shown})"
            raise ConfigError(f"{what} {target}{via}: the unit's {directive} hides this path from the service; "
                              "install railcal outside /tmp, /var/tmp and /home, e.g. a venv under /opt/railcal")
    real = root.resolve(target)
    try:
        st = root.lookup(real).stat()
    except OSError as exc:
        raise ConfigError(f"{what} {target}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{what} {target}: not a regular file")
    if st.st_mode & 0o005 != 0o005:
        raise ConfigError(f"{what} {target}: mode {stat.S_IMODE(st.st_mode):04o}; the service runs as a transient "
                          "user (DynamicUser=yes) and needs it readable and executable by others (chmod o+rx)")
    parent = PurePosixPath(real).parent
    while parent != PurePosixPath("/"):  # "/" itself: a staging root stands for the target's /
        d = root.lookup(str(parent))
        try:
            mode = d.stat().st_mode
        except OSError as exc:
            raise ConfigError(f"{what} {target}: {d}: {exc.strerror or exc}") from None
        if mode & 0o001 == 0:
            raise ConfigError(f"{what} {target}: the directory {parent} has mode {stat.S_IMODE(mode):04o}; the "
                              "service runs as a transient user (DynamicUser=yes) that cannot enter it (chmod o+x)")
        parent = parent.parent


def _interpreter(path: Path) -> str | None:
    """The interpreter named by a ``#!`` line, or None (a binary, or ``#!/usr/bin/env``)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(256)
    except OSError:
        return None
    if not head.startswith(b"#!"):
        return None
    line = head[2:].split(b"\n", 1)[0].strip()
    if not line:
        return None
    interp = os.fsdecode(line.split()[0])
    return None if os.path.basename(interp) == "env" else interp


def validate_executable(executable: str, root: Path = Path("/")) -> str:
    """Check the railcal command the unit will run and return its path on the target system.

    :param executable: path of the ``railcal`` command; below ``root`` or as the target sees it.
    :param root: staging root (``/`` on the bench PC); what is not below it is looked up on the host.
    :returns: the normalised absolute path for ``ExecStart=``.
    :raises ConfigError: a newline or control character, a relative path, characters systemd would
        interpret, a path the unit hides (``/tmp``, ``/var/tmp``, ``/home``, ...), a file that is
        missing or that the service's transient user cannot read, and the same for its ``#!``
        interpreter (a venv made from a Python under /home or /root cannot run as a service).
    """
    if _CONTROL.search(executable):
        raise ConfigError(f"--executable {executable!r}: contains a newline or control character")
    if not executable.startswith("/"):
        raise ConfigError(f"--executable {executable!r}: must be an absolute path")
    m = _EXEC_UNSAFE.search(executable)
    if m:
        raise ConfigError(f"--executable {executable!r}: contains {m.group()!r}, which systemd would interpret in "
                          "ExecStart= (use a path without spaces, quotes, '\\', '$', '%' or ';')")
    r = _Root(root)
    target = r.target(executable)
    _check_reachable(r, target, "--executable")
    if not os.access(r.lookup(r.resolve(target)), os.X_OK):
        raise ConfigError(f"--executable {target}: not executable")
    interp = _interpreter(r.lookup(r.resolve(target)))
    if interp is not None:
        _check_reachable(r, r.target(interp), f"--executable {target}: its interpreter")
    return target


def default_executable() -> str:
    """The ``railcal`` command of the running installation.

    The script next to ``sys.executable`` (a venv's ``bin/railcal``; ``sudo`` resets ``PATH``, so
    ``PATH`` alone could find another installation), else ``railcal`` on ``PATH``.

    :raises ConfigError: no such command; the message asks for ``--executable``.
    """
    beside = Path(sys.executable).parent / "railcal"
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    found = shutil.which("railcal")
    if found:
        return os.path.abspath(found)
    raise ConfigError("cannot find the railcal command of this installation: give --executable PATH")


# ----------------------------------------------------------------------------------------------
# names
# ----------------------------------------------------------------------------------------------
def unit_name(channel: str) -> str:
    """``railcal@CHANNEL.service``."""
    return f"railcal@{validate_channel(channel)}.service"


def network_name(channel: str) -> str:
    """``80-railcal-CHANNEL.network``."""
    return f"80-railcal-{validate_channel(channel)}.network"


def instance_config(name: str) -> Path:
    """The config of instance ``name``: ``/etc/railcal/NAME.toml`` (``railcal@NAME.service`` reads it).

    For ``status --instance can1`` and ``monitor --instance can1``.

    :raises ConfigError: ``name`` is not a valid instance (channel) name.
    """
    return Path(str(CONFIG_DIR / f"{validate_channel(name, '--instance')}.toml"))


def state_directory(name: str) -> Path:
    """``/var/lib/railcal/NAME``: the instance's ``StateDirectory=railcal/%i``."""
    return Path(str(STATE_ROOT / validate_channel(name)))


# ----------------------------------------------------------------------------------------------
# rendering
# ----------------------------------------------------------------------------------------------
def documentation_uris(root: Path = Path("/")) -> list[str]:
    """``Documentation=`` targets that exist where railcal is installed.

    A source checkout (editable install) has README.md and docs/; an installed wheel carries the
    README as the long description in its ``*.dist-info/METADATA``.

    :param root: staging root; paths below it are given as the target system sees them.
    """
    import railcal

    r = _Root(root)

    def uri(path: Path) -> str:
        return Path(r.target(os.path.abspath(path))).as_uri()

    pkg = Path(railcal.__file__).resolve().parent
    checkout = pkg.parent
    uris: list[str] = []
    if (checkout / "README.md").is_file() and (checkout / "pyproject.toml").is_file():
        uris.append(uri(checkout / "README.md"))
        for doc in sorted((checkout / "docs").glob("*.md")):
            uris.append(uri(doc))
        return uris
    try:
        dist = metadata.distribution("railcal")
    except metadata.PackageNotFoundError:
        return uris
    for f in dist.files or []:
        if f.name in ("METADATA", "PKG-INFO") and f.parent.name.endswith((".dist-info", ".egg-info")):
            uris.append(uri(Path(str(f.locate()))))
            break
    return uris


def render_unit(executable: str, documentation: list[str] | None = None, root: Path = Path("/")) -> str:
    """The template unit with ``ExecStart=`` on ``executable`` (already validated).

    :param documentation: URIs for ``Documentation=``; default :func:`documentation_uris`.
    """
    if _CONTROL.search(executable) or _EXEC_UNSAFE.search(executable):
        raise ConfigError(f"executable {executable!r}: not usable in ExecStart=")
    docs = documentation_uris(root) if documentation is None else documentation
    # Documentation= expands %specifiers; percent-encoded URIs need %% (systemd.unit(5), Specifiers)
    doc_line = " ".join(d.replace("%", "%%") for d in docs if not _CONTROL.search(d) and " " not in d)
    text = shipped_file(UNIT_TEMPLATE, "railcal.systemd").read_text()
    if doc_line:
        text = text.replace("@DOCS@", doc_line)
    else:
        text = text.replace("Documentation=@DOCS@\n", "")
    return text.replace("@RAILCAL@", executable)


def render_network(channel: str, bitrate: int) -> str:
    """``80-railcal-CHANNEL.network``: systemd-networkd sets ``BitRate=`` and brings the link up."""
    validate_channel(channel)
    validate_bitrate(bitrate)
    text = shipped_file(NETWORK_TEMPLATE, "railcal.systemd").read_text()
    return text.replace("@CHANNEL@", channel).replace("@BITRATE@", str(bitrate))


def _set_key(text: str, section: str, key: str, literal: str) -> str:
    """Set ``key = literal`` in ``[section]`` of a TOML text, keeping comments and layout."""
    lines = text.splitlines(keepends=True)
    header = re.compile(rf"^\s*\[\s*{re.escape(section)}\s*\]\s*(#.*)?$")
    any_header = re.compile(r"^\s*\[")
    assign = re.compile(rf"^(\s*{re.escape(key)}\s*=\s*)(\"(?:[^\"\\]|\\.)*\"|[^#\s]+)(.*)$", re.S)
    start = next((i for i, line in enumerate(lines) if header.match(line)), None)
    if start is None:
        sep = "" if not lines or lines[-1].endswith("\n") else "\n"
        return text + f"{sep}\n[{section}]\n{key} = {literal}\n"
    end = next((i for i in range(start + 1, len(lines)) if any_header.match(lines[i])), len(lines))
    for i in range(start + 1, end):
        m = assign.match(lines[i])
        if m:
            lines[i] = f"{m.group(1)}{literal}{m.group(3)}"
            return "".join(lines)
    lines.insert(start + 1, f"{key} = {literal}\n")
    return "".join(lines)


def _toml_string(value: str) -> str:
    return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'


def render_config(channel: str, bitrate: int, template: str | None = None) -> str:
    """The instance config: the bench template with this channel, bit rate and state directory.

    :param template: TOML text; default ``railcal.dbc/railcal-bench.toml``.
    :raises ConfigError: the result does not carry the values (a template this code cannot edit).
    """
    validate_channel(channel)
    validate_bitrate(bitrate)
    text = template if template is not None else shipped_file(CONFIG_TEMPLATE).read_text()
    state = str(state_directory(channel))
    text = _set_key(text, "bus", "interface", '"socketcan"')
    text = _set_key(text, "bus", "channel", _toml_string(channel))
    text = _set_key(text, "bus", "bitrate", str(bitrate))
    text = _set_key(text, "state", "directory", _toml_string(state))
    data = tomllib.loads(text)
    got = (data.get("bus", {}).get("channel"), data.get("bus", {}).get("bitrate"),
           data.get("state", {}).get("directory"))
    if got != (channel, bitrate, state):
        raise ConfigError(f"config template: could not set [bus] channel/bitrate and [state] directory (got {got})")
    return text


# ----------------------------------------------------------------------------------------------
# install
# ----------------------------------------------------------------------------------------------
@dataclass
class Installed:
    """What :func:`install` did; paths as the target system sees them."""

    channel: str
    unit: str
    network: str
    config: str
    executable: str
    written: list[str] = field(default_factory=list)
    kept: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def next_steps(self) -> str:
        unit = unit_name(self.channel).removesuffix(".service")
        return (f"next: edit {self.config} (engine, [model], signal map), then\n"
                f"  {self.executable} check-config {self.config}\n"
                "  systemctl enable --now systemd-networkd\n"
                f"  networkctl reload   # reads {PurePosixPath(self.network).name}\n"
                "  systemctl daemon-reload\n"
                f"  systemctl enable --now {unit}\n"
                f"  journalctl -u {unit} -f")


def _write(disk: Path, text: str, replace: bool) -> bool:
    """Write ``text`` to ``disk`` (mode 0644) through a temp file; False if kept (exists, not ``replace``)."""
    tmp = disk.with_name(f".{disk.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    try:
        data = text.encode()
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fchmod(fh.fileno(), 0o644)
            os.fsync(fh.fileno())
        if replace:
            os.replace(tmp, disk)
            return True
        try:
            os.link(tmp, disk)  # atomic "create if absent": never clobbers a file made meanwhile
        except FileExistsError:
            return False
        return True
    finally:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass


def _exec_start(unit_text: str) -> str | None:
    m = re.search(r"^ExecStart=(\S+)", unit_text, re.M)
    return m.group(1) if m else None


def install(channel: str = "can0", bitrate: int = 500_000, executable: str | None = None,
            root: Path = Path("/"), force: bool = False) -> Installed:
    """Install (or add) the instance ``railcal@CHANNEL.service`` below ``root``.

    The template unit is railcal's own file and is always rewritten (local changes belong in a
    drop-in: ``systemctl edit railcal@CHANNEL``). The channel's ``.network`` file and config are
    the user's once written: an existing one is kept unless ``force``. Other instances' files
    are never touched.

    :param channel: CAN interface, also the instance name.
    :param bitrate: bit/s, for the ``.network`` file and the config's ``[bus] bitrate``.
    :param executable: the ``railcal`` command (default :func:`default_executable`).
    :param root: staging root; files go to ROOT/etc/systemd/system, ROOT/etc/systemd/network and
        ROOT/etc/railcal, and ``executable`` may be given below ROOT.
    :param force: replace an existing config and ``.network`` file of this channel.
    :raises ConfigError: invalid input (nothing is written then) or a file that cannot be written.
    """
    validate_channel(channel)
    validate_bitrate(bitrate)
    r = _Root(root)
    if r.root.exists() and not r.root.is_dir():
        raise ConfigError(f"--root {root}: not a directory")
    exe = validate_executable(executable if executable is not None else default_executable(), r.root)
    unit_text = render_unit(exe, root=r.root)
    net_text = render_network(channel, bitrate)
    cfg_text = render_config(channel, bitrate)

    unit_t = str(UNIT_DIR / UNIT_TEMPLATE)
    net_t = str(NETWORK_DIR / network_name(channel))
    cfg_t = str(CONFIG_DIR / f"{channel}.toml")
    done = Installed(channel, unit_t, net_t, cfg_t, exe)

    unit_disk = r.disk(unit_t)
    if unit_disk.is_file():
        try:
            old = _exec_start(unit_disk.read_text(errors="replace"))
        except OSError:
            old = None
        if old and old != exe:
            done.warnings.append(f"{unit_t} now runs {exe} for every instance (it ran {old})")
    if r.disk(str(UNIT_DIR / OLD_UNIT)).exists():
        done.warnings.append(f"{UNIT_DIR / OLD_UNIT} (the single unit of older versions) is still installed: "
                             "move it over as the README's 'Moving from railcal.service' says")
    for target, text, replace in ((unit_t, unit_text, True), (net_t, net_text, force), (cfg_t, cfg_text, force)):
        disk = r.disk(target)
        try:
            disk.parent.mkdir(parents=True, exist_ok=True)
            if disk.is_symlink() or (disk.exists() and not disk.is_file()):
                raise ConfigError(f"{target}: exists and is not a regular file; remove it first")
            if _write(disk, text, replace):
                done.written.append(target)
            else:
                done.kept.append(target)
        except OSError as exc:
            hint = " (run as root: sudo railcal install-service ...)" if isinstance(exc, PermissionError) else ""
            raise ConfigError(f"cannot write {disk}: {exc.strerror or exc}{hint}") from None
    if cfg_t in done.kept:
        _check_kept_config(r.disk(cfg_t), cfg_t, channel, bitrate, done)
    return done


def _check_kept_config(disk: Path, target: str, channel: str, bitrate: int, done: Installed) -> None:
    """Warn when a kept config disagrees with this install (channel, bit rate, state directory)."""
    try:
        data = tomllib.loads(disk.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        done.warnings.append(f"kept {target}, which does not parse ({exc}); --force replaces it")
        return
    bus, state = data.get("bus", {}), data.get("state", {})
    want_state = str(state_directory(channel))
    if bus.get("channel") != channel:
        done.warnings.append(f"kept {target}: its [bus] channel is {bus.get('channel')!r}, not {channel!r}")
    if bus.get("bitrate") not in (None, bitrate):
        done.warnings.append(f"kept {target}: its [bus] bitrate is {bus.get('bitrate')}, not {bitrate}")
    if state.get("directory") != want_state:
        done.warnings.append(f"kept {target}: its [state] directory is {state.get('directory')!r}; the unit "
                             f"lets the daemon write only {want_state!r} (StateDirectory=railcal/%i)")
