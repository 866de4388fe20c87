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

__all__ = ["PGN_SA_MASK", "AliveMonitor", "Decoded", "FrameCodec", "PackedCodec",
           "load_database"]

PGN_SA_MASK = 0x03FFFFFF
"""The bits of a 29-bit identifier that name a message: the PGN (EDP, DP, PF, PS) and the
source address, without the priority (bits 26-28)."""


def load_database(path: str | Path | None = None) -> Database:
    """Load a DBC file with cantools (default: the shipped one).

    Raises
    ------
    InputError
        The file cannot be read, is not a DBC, or lacks a message or the
        ``AliveCounter``/``Checksum`` signals the bus layer needs (a standard J1939
        message, SSI2, may be absent and has neither).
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
            if not spec.required:
                continue
            raise InputError("message missing from the database", file=file, key=spec.name)
        sigs = {s.name for s in db.get_message_by_name(spec.name).signals}
        checks = ("AliveCounter", "Checksum") if spec.checked else ()
        for need in (*checks, *(s.name for s in spec.signals)):
            if need not in sigs:
                raise InputError("signal missing from the database", file=file,
                                 key=f"{spec.name}.{need}")
    return db


@dataclass(frozen=True)
class Decoded:
    """A received frame: message name, signal values (SI), counter, and its status.

    ``status`` is ``"ok"``, ``"checksum"`` (bad CRC or length; ``values`` empty)
    or ``"unknown"`` (an identifier not in the database). A message without
    ``AliveCounter`` and ``Checksum`` (a standard J1939 one: SSI2) has ``counter`` -1
    and is ``"ok"`` at 8 bytes (nothing else to check).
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
        self.checked = {m.name: _checked(m) for m in self.db.messages}
        """Message name -> whether it carries ``AliveCounter`` and ``Checksum``."""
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
        modulo 16; the checksum is the CRC-8 of bytes 0-6 of the encoding (a message
        without them, SSI2: the values only).
        """
        msg = self._by_name[name]
        data = {}
        for sig, lo, hi in self._ranges[name]:
            x = float(values.get(sig, 0.0))
            data[sig] = min(max(x, lo), hi) if x == x else 0.0  # NaN -> 0
        if not self.checked[name]:
            raw = msg.encode(data, scaling=True, padding=False, strict=False)
            return self._can.Message(arbitration_id=msg.frame_id, data=raw,
                                     is_extended_id=True, dlc=len(raw), timestamp=timestamp,
                                     is_rx=False)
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
        if not self.checked[msg.name]:
            if len(data) != msg.length:
                return Decoded(msg.name, {}, -1, "checksum")
            return Decoded(msg.name, msg.decode(data, decode_choices=False, scaling=True),
                           -1, "ok")
        if len(data) != 8 or crc8_j1850(data[:7]) != data[7]:
            return Decoded(msg.name, {}, -1, "checksum")
        values = msg.decode(data, decode_choices=False, scaling=True)
        return Decoded(msg.name, values, int(values["AliveCounter"]), "ok")


def _checked(m) -> bool:
    """Whether cantools message ``m`` carries an ``AliveCounter`` and a ``Checksum``."""
    names = {s.name for s in m.signals}
    return "AliveCounter" in names and "Checksum" in names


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


class PackedCodec:
    """The database's frames packed and unpacked by hand: integer bit fields of one 64-bit word.

    The fast path of the controller node
    (:class:`~quadcrawler.hardware.can_bus.ControllerEndpoint`): a frame's 8 bytes are
    read as one little-endian integer and each signal is ``raw = (word >> start) & mask``
    (sign-extended for a signed signal), scaled as cantools scales it
    (``raw * scale + offset``, the same two operations, so the values are the same
    floats); encoding holds each value to its signal's range (NaN -> 0), converts it with
    the signal's own cantools conversion, ORs the fields together and writes the CRC-8
    into byte 7. :class:`FrameCodec` (cantools) stays the reference; the tests check the
    two agree on every message, in and out of range and NaN.

    Only messages of 8 bytes whose signals are all little-endian integers, with the
    ``Checksum`` in byte 7, are packed here (:meth:`supports`); a database with others
    (a user's DBC) leaves those to :class:`FrameCodec`. A standard J1939 message without
    ``AliveCounter`` and ``Checksum`` (SSI2) is packed too when its signals are such
    integers: :attr:`checked` is False for it, no counter and no CRC go in or out.

    Parameters
    ----------
    db : cantools.database.can.Database
    """

    def __init__(self, db: Database) -> None:
        import can

        self._can = can
        self.index: dict[int, int] = {}
        """Extended frame identifier without its priority (``id & PGN_SA_MASK``: the PGN and
        the source address) -> message index."""
        self.names: list[str] = []
        self.frame_ids: list[int] = []
        self.signal_names: list[tuple[str, ...]] = []
        """Per message, its signals other than ``AliveCounter`` and ``Checksum``, in the
        database's order (the order of :meth:`decode_into`'s values)."""
        self._fields: list[tuple[tuple[int, int, int, float, float, bool], ...]] = []
        self._encoders: list[tuple] = []
        self._counter_at: list[tuple[int, int]] = []
        self._supported: list[bool] = []
        self.checked: list[bool] = []
        """Per message, whether it carries ``AliveCounter`` and ``Checksum``."""
        self._counters: list[int] = []
        for i, m in enumerate(db.messages):
            sigs = [s for s in m.signals if s.name not in ("AliveCounter", "Checksum")]
            by_name = {s.name: s for s in m.signals}
            checked = "AliveCounter" in by_name and "Checksum" in by_name
            ok = (m.length == 8 and all(s.byte_order == "little_endian" and not s.is_float
                                        and s.start + s.length <= 64 for s in m.signals))
            cs = by_name.get("Checksum")
            if checked:
                ok = ok and cs is not None and cs.start == 56 and cs.length == 8
            elif cs is not None or "AliveCounter" in by_name:
                ok = False  # one of the two without the other: left to FrameCodec
            self.checked.append(checked)
            ac = by_name.get("AliveCounter")
            self.index[m.frame_id & PGN_SA_MASK] = i
            self.names.append(m.name)
            self.frame_ids.append(m.frame_id)
            self.signal_names.append(tuple(s.name for s in sigs))
            self._supported.append(bool(ok))
            self._counters.append(0)
            self._counter_at.append((ac.start, (1 << ac.length) - 1) if ac is not None
                                    else (0, 0))
            fields = []
            enc = []
            for s in sigs:
                conv = s.conversion
                identity = type(conv).__name__ == "IdentityConversion"
                fields.append((s.start, (1 << s.length) - 1,
                               (1 << (s.length - 1)) if s.is_signed else 0,
                               conv.scale, conv.offset, identity))
                enc.append((s.start, (1 << s.length) - 1, s.minimum, s.maximum,
                            conv.numeric_scaled_to_raw))
            self._fields.append(tuple(fields))
            self._encoders.append(tuple(enc))

    def supports(self, name: str) -> bool:
        """Whether message ``name`` is packed here (else use :class:`FrameCodec`)."""
        return self._supported[self.names.index(name)]

    def counter(self, index: int, data: bytes | bytearray) -> int:
        """The alive counter of message ``index``'s 8 bytes ``data``."""
        start, mask = self._counter_at[index]
        return (int.from_bytes(data, "little") >> start) & mask

    def decode_into(self, index: int, data: bytes | bytearray, out: list[float]) -> int:
        """Unpack message ``index``'s checked 8 bytes into ``out`` (its signals in
        :attr:`signal_names` order, written in place); returns the alive counter.

        The caller has checked the length and the checksum (as :meth:`FrameCodec.decode`);
        a message without an alive counter returns 0.
        """
        word = int.from_bytes(data, "little")
        j = 0
        for start, mask, sign, scale, offset, identity in self._fields[index]:
            raw = (word >> start) & mask
            if sign and raw & sign:
                raw -= sign << 1
            out[j] = raw if identity else raw * scale + offset
            j += 1
        start, mask = self._counter_at[index]
        return (word >> start) & mask

    def encode(self, index: int, values: list[float], timestamp: float = 0.0) -> can.Message:
        """The next frame of message ``index`` from ``values`` (its signals in
        :attr:`signal_names` order): as :meth:`FrameCodec.encode`, byte for byte."""
        word = 0
        for (start, mask, lo, hi, to_raw), v in zip(self._encoders[index], values, strict=True):
            x = float(v)
            x = min(max(x, lo), hi) if x == x else 0.0  # NaN -> 0
            word |= (to_raw(x) & mask) << start
        counter = self._counters[index]
        self._counters[index] = (counter + 1) & 0xF
        start, mask = self._counter_at[index]
        word |= (counter & mask) << start
        raw = bytearray(word.to_bytes(8, "little"))
        if self.checked[index]:
            raw[7] = crc8_j1850(raw[:7])
        return self._can.Message(arbitration_id=self.frame_ids[index], data=raw,
                                 is_extended_id=True, dlc=8, timestamp=timestamp, is_rx=False)
