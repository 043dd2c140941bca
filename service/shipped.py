"""The files shipped inside the package, looked up in one place.

DBC files, example configurations and the A2L live in ``railcal.dbc`` (the design card's ``dbc/``),
scenarios in ``railcal.scenarios``, the systemd templates in ``railcal.systemd``. A configuration
names a shipped file as ``builtin:NAME``; everything else is a path, relative to the directory of
the file that names it.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

BUILTIN_PREFIX = "builtin:"
"""prefix of a configuration value naming a shipped file (``dbc = ["builtin:railcal.dbc"]``)"""


def shipped_file(name: str, package: str = "railcal.dbc") -> Path:
    """The path of a file shipped in ``package`` (a real file: the package is installed unzipped)."""
    return Path(str(resources.files(package) / name))


def resolve(item: str, base: Path | None = None, package: str = "railcal.dbc") -> Path:
    """``builtin:NAME`` -> the shipped file; a relative path -> against ``base``; else as given."""
    if item.startswith(BUILTIN_PREFIX):
        return shipped_file(item[len(BUILTIN_PREFIX):], package)
    p = Path(item)
    return p if p.is_absolute() or base is None else base / p


def shipped_names(package: str, suffix: str) -> list[str]:
    """Names (without ``suffix``) of the files in ``package`` ending in ``suffix``, sorted."""
    return sorted(p.name[: -len(suffix)] for p in resources.files(package).iterdir() if p.name.endswith(suffix))
