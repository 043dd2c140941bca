"""TOML text from plain data (the JSON-mode dump of a configuration model), for ``check-config --show``.

Python's :mod:`tomllib` only reads. This writes the subset a railcal configuration needs: tables
(``[section]``, ``[inputs.engine_speed]``), strings, integers, floats, booleans, arrays and inline
tables inside arrays. TOML has no null: a ``None`` value is written as a comment (``# key: not
set``), which reads back as the key left out -- what ``None`` means in every railcal section.
``tomllib.loads(dumps(d))`` equals ``d`` without its ``None`` entries.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def key(k: str) -> str:
    """A TOML key: bare where allowed, else a quoted basic string."""
    return k if _BARE.match(k) else _string(k)


def _string(s: str) -> str:
    # JSON's escapes (\" \\ \n \t \uXXXX ...) are all valid in a TOML basic string
    return json.dumps(s, ensure_ascii=False)


def value(v: Any) -> str:
    """One TOML value (inline): scalar, array or inline table."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        if not v:
            return "{}"
        return "{ " + ", ".join(f"{key(str(k))} = {value(x)}" for k, x in v.items() if x is not None) + " }"
    raise TypeError(f"no TOML form for {type(v).__name__}")


def dumps(doc: dict[str, Any]) -> str:
    """``doc`` as TOML text: plain keys of a table first, then its sub-tables (non-empty dicts)."""
    lines: list[str] = []
    _table(doc, [], lines)
    return "\n".join(lines).strip("\n") + "\n"


def _table(d: dict[str, Any], path: list[str], lines: list[str]) -> None:
    subtables = [(k, v) for k, v in d.items() if isinstance(v, dict) and v]
    plain = [(k, v) for k, v in d.items() if not (isinstance(v, dict) and v)]
    if path and (plain or not subtables):
        lines.append("")
        lines.append("[" + ".".join(key(p) for p in path) + "]")
    for k, v in plain:
        lines.append(f"# {key(str(k))}: not set" if v is None else f"{key(str(k))} = {value(v)}")
    for k, v in subtables:
        _table(v, [*path, str(k)], lines)
