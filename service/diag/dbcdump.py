"""Human-readable (and JSON) listing of DBC files: messages and signals in DBC notation.

Text form, one block per message, messages sorted by frame ID::

    0x0C0 ECU_Engine  8 bytes  10 ms  sender ECU  — Engine speed, engine-cycle counter and ...
      EngineSpeed   16|16@1+ (0.25,0) [0|16383.75] rpm  — Crankshaft speed.

The signal part is the DBC ``SG_`` notation: ``start|length@byte_order sign`` (``@1`` Intel /
little-endian, ``@0`` Motorola / big-endian; ``+`` unsigned, ``-`` signed), ``(factor,offset)``,
``[min|max]``, then the unit, the value table ``{0 Name, ...}`` and the comment. Multiplexing is
marked like in DBC (``M`` multiplexer, ``m<id>`` multiplexed), IEEE floats with ``float``.
This output is a contract (a golden-file test pins it); change it deliberately.
"""

from __future__ import annotations

from pathlib import Path

from cantools.database.can import Database, Message, Signal

from railcal.codec.dbcload import DbcSet


def _num(x: float | int | None) -> str:
    """Shortest exact text of a DBC number: 1 not 1.0, 1e-05 as written by repr."""
    if x is None:
        return ""
    if isinstance(x, float) and x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x) if isinstance(x, float) else str(x)


def _frame_id(m: Message) -> str:
    return f"0x{m.frame_id:08X}x" if m.is_extended_frame else f"0x{m.frame_id:03X}"


def _mux(s: Signal) -> str:
    if s.is_multiplexer:
        return "M"
    if s.multiplexer_ids:
        return "m" + ",".join(str(i) for i in s.multiplexer_ids)
    return ""


def signal_notation(s: Signal) -> str:
    """``16|16@1+ (0.25,0) [0|16383.75]`` (plus `` float`` for IEEE float signals)."""
    bo = "1" if s.byte_order == "little_endian" else "0"
    sign = "-" if s.is_signed else "+"
    text = f"{s.start}|{s.length}@{bo}{sign} ({_num(s.scale)},{_num(s.offset)}) [{_num(s.minimum)}|{_num(s.maximum)}]"
    return text + (" float" if s.is_float else "")


def _choices(s: Signal) -> str:
    if not s.choices:
        return ""
    return "{" + ", ".join(f"{k} {v}" for k, v in s.choices.items()) + "}"


def _clean(text: str | None) -> str:
    return " ".join(text.split()) if text else ""


def format_message(m: Message) -> list[str]:
    """Text lines of one message block (header, then one line per signal)."""
    head = f"{_frame_id(m)} {m.name}  {m.length} bytes  " + (f"{m.cycle_time} ms" if m.cycle_time else "no cycle time")
    if m.senders:
        head += f"  sender {','.join(m.senders)}"
    if m.comment:
        head += f"  — {_clean(m.comment)}"
    lines = [head]
    signals = list(m.signals)  # DBC file order
    width = max((len(s.name) + (len(_mux(s)) + 1 if _mux(s) else 0) for s in signals), default=0)
    for s in signals:
        name = s.name + (f" {_mux(s)}" if _mux(s) else "")
        parts = [f"  {name:<{width}}  {signal_notation(s)}"]
        if s.unit:
            parts.append(f" {s.unit}")
        if s.choices:
            parts.append(f"  {_choices(s)}")
        if s.comment:
            parts.append(f"  — {_clean(s.comment)}")
        lines.append("".join(parts))
    return lines


def format_database(path: Path, db: Database) -> str:
    """The text dump of one DBC file."""
    msgs = sorted(db.messages, key=lambda m: (m.is_extended_frame, m.frame_id))
    head = [f"# {path.name}" + (f"  version {db.version}" if db.version else "") + f"  {len(msgs)} messages"]
    if db.nodes:
        head.append("# nodes: " + " ".join(n.name for n in db.nodes))
    blocks = ["\n".join(format_message(m)) for m in msgs]
    return "\n".join(head) + "\n\n" + "\n\n".join(blocks) + "\n"


def format_files(paths: list[Path]) -> str:
    """Text dump of several DBC files (blank line between files).

    :raises ConfigError: a file is missing or does not parse (strict cantools).
    """
    dbcs = DbcSet.load(paths)
    return "\n".join(format_database(p, db) for p, db in dbcs.files)


def signal_dict(s: Signal) -> dict:
    return {
        "name": s.name, "start": s.start, "length": s.length,
        "byte_order": s.byte_order, "signed": s.is_signed, "float": s.is_float,
        "scale": s.scale, "offset": s.offset, "minimum": s.minimum, "maximum": s.maximum,
        "unit": s.unit or "", "receivers": list(s.receivers),
        "choices": {str(k): str(v) for k, v in s.choices.items()} if s.choices else {},
        "multiplexer": s.is_multiplexer, "multiplexer_ids": list(s.multiplexer_ids or []),
        "comment": _clean(s.comment), "notation": signal_notation(s),
    }


def message_dict(m: Message) -> dict:
    return {
        "id": m.frame_id, "id_hex": _frame_id(m), "name": m.name, "extended": m.is_extended_frame,
        "length": m.length, "cycle_time_ms": m.cycle_time, "senders": list(m.senders),
        "comment": _clean(m.comment), "signals": [signal_dict(s) for s in m.signals],
    }


def describe_files(paths: list[Path]) -> dict:
    """JSON-ready description of several DBC files."""
    dbcs = DbcSet.load(paths)
    return {"files": [{"path": str(p), "version": db.version or "", "nodes": [n.name for n in db.nodes],
                       "messages": [message_dict(m) for m in sorted(db.messages,
                                                                    key=lambda m: (m.is_extended_frame, m.frame_id))]}
                      for p, db in dbcs.files]}
