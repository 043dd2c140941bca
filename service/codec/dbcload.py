"""Load DBC files (cantools, strict) and find messages across several of them."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cantools
from cantools.database.can import Database, Message

from railcal.errors import ConfigError

J1939_PGN_MASK = 0x03FFFF00
"""29-bit ID bits that make up the J1939 PGN (priority and source address ignored)."""
J1939_PDU1_MASK = 0x03FF0000
"""The bits a PDU1 message (PDU format < 240) is matched on: data page and PDU format. Its PDU
specific byte is the destination address, so it matches whatever the destination too."""
J1939_NULL_ADDRESS = 0xFE
"""The J1939 null source address: DBC files of J1939 ECUs often carry it in place of the sender's."""


def j1939_match(frame_id: int) -> tuple[int, int]:
    """(bits, mask) a received 29-bit ID must satisfy, ``id & mask == bits``, to be the J1939
    message ``frame_id``: the PGN whatever the priority and source address, and for a PDU1
    message (PDU format < 240) whatever the destination address as well."""
    pdu_format = (frame_id >> 16) & 0xFF
    mask = J1939_PDU1_MASK if pdu_format < 240 else J1939_PGN_MASK
    return frame_id & mask, mask


@dataclass
class DbcSet:
    """Several DBC files, looked up by message name."""

    files: list[tuple[Path, Database]]

    @classmethod
    def load(cls, paths: list[Path]) -> "DbcSet":
        loaded = []
        for p in paths:
            try:
                loaded.append((p, cantools.database.load_file(str(p), database_format="dbc", strict=True)))
            except FileNotFoundError:
                raise ConfigError(f"dbc: {p}: file not found") from None
            except Exception as exc:  # cantools raises several parse error types
                raise ConfigError(f"dbc: {p}: cannot load: {exc}") from None
        return cls(loaded)

    def message(self, name: str, dbc: str | None = None) -> Message:
        """The message called ``name`` (in the file whose name or path is ``dbc``, if given).

        :raises ConfigError: not found, or defined in several files without ``dbc``.
        """
        return self.find(name, dbc)[1]

    def find(self, name: str, dbc: str | None = None) -> tuple[Path, Message]:
        """(file, message) of the message called ``name``; as :meth:`message`."""
        hits = []
        for path, db in self.files:
            if dbc is not None and dbc not in (path.name, str(path)):
                continue
            try:
                hits.append((path, db.get_message_by_name(name)))
            except KeyError:
                continue
        if not hits:
            where = f" in {dbc}" if dbc else ""
            raise ConfigError(f"message {name!r} not found{where} (files: {', '.join(p.name for p, _ in self.files)})")
        if len(hits) > 1:
            raise ConfigError(f"message {name!r} is defined in several DBC files "
                              f"({', '.join(p.name for p, _ in hits)}): set 'dbc' to choose")
        return hits[0]
