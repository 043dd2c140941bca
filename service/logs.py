"""Structured logs to stderr (journald collects them under systemd): logfmt or JSON lines."""

from __future__ import annotations

import json
import logging
import sys
import time

_RESERVED = set(logging.LogRecord("", 0, "", 0, "", (), None).__dict__) | {"message", "asctime"}


def _fields(record: logging.LogRecord) -> dict:
    out = {"ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
           "level": record.levelname.lower(), "logger": record.name, "event": record.getMessage()}
    for k, v in record.__dict__.items():
        if k not in _RESERVED and not k.startswith("_"):
            out[k] = v
    if record.exc_info:
        out["exc"] = logging.Formatter().formatException(record.exc_info)
    return out


class LogfmtFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        parts = []
        for k, v in _fields(record).items():
            s = f"{v:.6g}" if isinstance(v, float) else str(v)
            if not s or any(c in s for c in ' "=\n'):
                s = json.dumps(s)
            parts.append(f"{k}={s}")
        return " ".join(parts)


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return json.dumps(_fields(record), default=str)


class _StderrHandler(logging.StreamHandler):
    """A StreamHandler on whatever ``sys.stderr`` is at the time of each record (a test runner or a
    daemonising wrapper may replace it; a handler bound to a closed stream prints 'Logging error')."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def setup(level: str = "info", fmt: str = "logfmt", stream=None) -> None:
    """Route the ``railcal`` loggers to ``stream`` (default: the current stderr) in the chosen format."""
    handler = logging.StreamHandler(stream) if stream is not None else _StderrHandler()
    handler.setFormatter(JsonFormatter() if fmt == "json" else LogfmtFormatter())
    root = logging.getLogger("railcal")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False
