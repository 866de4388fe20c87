"""Frames in and out through cantools: alive counters, checksums, and their checks.

:class:`FrameCodec` encodes a message's signal values (held to the signal
ranges of the database) with its next alive counter and the CRC-8 over bytes
0-6 into a ``can.Message``, and decodes a received frame after checking its
length and checksum; a frame is found by its PGN and source address, whatever
its priority bits. :class:`AliveMonitor` classifies each frame's counter
(next, repeated, jumped). Both the controller side and the ECU use them;
nothing here touches a bus.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import InputError
from .dbc import crc8_j1850, shipped_dbc_path

if TYPE_CHECKING:  # annotations only: python-can and cantools load when a bus is used
    import can
    from cantools.database.can import Database

__all__ = ["PGN_SA_MASK", "AliveMonitor", "Decoded", "FrameCodec", "load_database"]

PGN_SA_MASK = 0x03FFFFFF
"""The bits of a 29-bit identifier that name a message: the PGN (EDP, DP, PF, PS) and the
source address, without the priority (bits 26-28)."""


def load_database(path: str | Path | None = None) -> Database:
    """Load a DBC file with cantools (default: the shipped one).

    Raises
    ------
    InputError
        The file cannot be read, is not a DBC, or lacks a message or the
        ``AliveCounter``/``Checksum`` signals the bus layer needs.
    """
    import cantools

    from .dbc import MESSAGES

    file = shipped_dbc_path() if path is None else Path(path)
    try:
        db = cantools.database.load_file(str(file), database_format="dbc", strict=True)
    except FileNotFoundError:
        raise InputError("no such file", file=file) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", file=file) from None
    except Exception as exc:  # cantools raises its ParseError, ValueError, UnicodeError, ...
        raise InputError(f"not a valid DBC file: {' '.join(str(exc).split())[:120]}",
                         file=file) from None
    names = {m.name for m in db.messages}
    for spec in MESSAGES:
        if spec.name not in names:
            raise InputError("message missing from the database", file=file, key=spec.name)
        sigs = {s.name for s in db.get_message_by_name(spec.name).signals}
        for need in ("AliveCounter", "Checksum", *(s.name for s in spec.signals)):
            if need not in sigs:
                raise InputError("signal missing from the database", file=file,
                                 key=f"{spec.name}.{need}")
    return db


@dataclass(frozen=True)
class Decoded:
    """A received frame: message name, signal values (SI), counter, and its status.

    ``status`` is ``"ok"``, ``"checksum"`` (bad CRC or length; ``values`` empty)
    or ``"unknown"`` (an identifier not in the database).
    """

    name: str
    values: dict[str, float]
    counter: int
    status: str


class FrameCodec:
    """Encode and decode the database's frames (one per node: it owns the send counters).

    Parameters
    ----------
    db : cantools.database.can.Database
        From :func:`load_database` (default: the shipped DBC).
    """

    def __init__(self, db: Database | None = None) -> None:
        import can

        self._can = can
        self.db = load_database() if db is None else db
        self._by_name = {m.name: m for m in self.db.messages}
        # by PGN and source address (the identifier without its 3 priority bits): a frame
        # sent at another priority is the same message (J1939-21)
        self._by_key = {m.frame_id & PGN_SA_MASK: m for m in self.db.messages}
        self._ranges = {m.name: [(s.name, s.minimum, s.maximum) for s in m.signals
                                 if s.name not in ("AliveCounter", "Checksum")]
                        for m in self.db.messages}
        self._counters = {m.name: 0 for m in self.db.messages}
        self.frame_ids = {m.name: m.frame_id for m in self.db.messages}
        # messages whose checksum is byte 7 as it stands (8 bits from bit 56, Intel, scale
        # 1, offset 0): encoded once and the CRC written into that byte
        self._crc_in_byte7 = {m.name: any(
            sig.name == "Checksum" and sig.start == 56 and sig.length == 8
            and sig.byte_order == "little_endian" and sig.scale == 1 and sig.offset == 0
            for sig in m.signals) and m.length == 8 for m in self.db.messages}

    def encode(self, name: str, values: dict[str, float],
               timestamp: float = 0.0) -> can.Message:
        """The next frame of message ``name`` (a ``can.Message``, 29-bit identifier).

        Values are held to their signal's range; the alive counter advances
        modulo 16; the checksum is the CRC-8 of bytes 0-6 of the encoding.
        """
        msg = self._by_name[name]
        data = {}
        for sig, lo, hi in self._ranges[name]:
            x = float(values.get(sig, 0.0))
            data[sig] = min(max(x, lo), hi) if x == x else 0.0  # NaN -> 0
        counter = self._counters[name]
        self._counters[name] = (counter + 1) & 0xF
        data["AliveCounter"] = counter
        data["Checksum"] = 0
        if self._crc_in_byte7[name]:  # the values are in range already (clamped above)
            raw = bytearray(msg.encode(data, scaling=True, padding=False, strict=False))
            raw[7] = crc8_j1850(bytes(raw[:7]))
            raw = bytes(raw)
        else:
            raw = msg.encode(data, scaling=True, padding=False, strict=True)
            data["Checksum"] = crc8_j1850(raw[:7])
            raw = msg.encode(data, scaling=True, padding=False, strict=True)
        return self._can.Message(arbitration_id=msg.frame_id, data=raw, is_extended_id=True,
                                 dlc=8, timestamp=timestamp, is_rx=False)

    def decode(self, frame: can.Message) -> Decoded:
        """Check and decode a received ``can.Message``."""
        msg = (self._by_key.get(frame.arbitration_id & PGN_SA_MASK) if frame.is_extended_id
               else None)
        if msg is None:
            return Decoded("", {}, -1, "unknown")
        data = bytes(frame.data)
        if len(data) != 8 or crc8_j1850(data[:7]) != data[7]:
            return Decoded(msg.name, {}, -1, "checksum")
        values = msg.decode(data, decode_choices=False, scaling=True)
        return Decoded(msg.name, values, int(values["AliveCounter"]), "ok")


class AliveMonitor:
    """Classify each frame's 4-bit alive counter, per message.

    ``check(name, counter)`` returns ``"next"`` (first frame, or the previous
    counter + 1), ``"repeat"`` (the same counter again: a duplicate, or a
    sender whose application stopped) or ``"jump"`` (frames lost, or out of
    order); ``lost`` counts the frames a jump skipped, ``repeats_in_row`` the
    current run of repeats per message.
    """

    def __init__(self) -> None:
        self.last: dict[str, int] = {}
        self.repeats_in_row: dict[str, int] = {}
        self.repeats = 0
        self.jumps = 0
        self.lost = 0

    def check(self, name: str, counter: int) -> str:
        last = self.last.get(name)
        self.last[name] = counter
        if last is None or counter == (last + 1) & 0xF:
            self.repeats_in_row[name] = 0
            return "next"
        if counter == last:
            self.repeats_in_row[name] = self.repeats_in_row.get(name, 0) + 1
            self.repeats += 1
            return "repeat"
        self.repeats_in_row[name] = 0
        self.jumps += 1
        self.lost += (counter - last - 1) & 0xF
        return "jump"
