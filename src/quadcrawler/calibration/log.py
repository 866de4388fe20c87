"""A bus log decoded with the DBC: every message's signals as arrays, and the machine's cycles.

:func:`decode_log` reads a BLF or ASC log (:func:`~quadcrawler.hardware.replay.read_log`),
puts the frames in bus-timestamp order and decodes every frame of the database
(checksum checked; the fast hand-packed codec where it applies, cantools otherwise),
message by message: a :class:`DecodedLog` of timestamps and signal columns with their
units. Frames with a bad checksum or length are counted and left out; identifiers not
in the database are counted. A log in which no frame belongs to the database (a log of
another DBC) is an :class:`~quadcrawler.errors.InputError`.

:func:`machine_cycles` turns the decoded log into one row per ECU feedback cycle (its
``ECU_STATUS`` frame closes it): the feedback of that cycle and the command the ECU
applied while stepping into it (the last ``VALVE_CMD``/``DRIVE_CMD`` logged before the
cycle's first feedback frame) -- the series the fit works on (:class:`MachineCycles`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError

if TYPE_CHECKING:  # annotations only
    from cantools.database.can import Database

__all__ = ["FEEDBACK_MESSAGES", "DecodedLog", "MachineCycles", "MessageColumns", "decode_log",
           "machine_cycles"]

FEEDBACK_MESSAGES = ("IMU_GYRO", "IMU_ACCEL", "HIP_ENC", "STROKE", "SPROCKET_ENC",
                     "PRESSURE_CAP", "PRESSURE_ROD", "DRIVE_TORQUE")
"""The ECU's feedback frames of one cycle (``ECU_STATUS`` closes it)."""


@dataclass(frozen=True, eq=False)
class MessageColumns:
    """One message's frames: bus timestamps and every signal's values (SI, DBC units).

    Attributes
    ----------
    name : str
    frame_id : int
    time : ndarray, shape (n,), s (the log's timestamps)
    signals : dict of str -> ndarray, shape (n,)
        Every DBC signal of the message, counter and checksum included.
    units : dict of str -> str
    comments : dict of str -> str
    """

    name: str
    frame_id: int
    time: np.ndarray
    signals: dict[str, np.ndarray]
    units: dict[str, str]
    comments: dict[str, str]


@dataclass(frozen=True, eq=False)
class DecodedLog:
    """A decoded bus log: the messages of the database found in it, the rest counted."""

    file: Path
    messages: dict[str, MessageColumns]
    frames: int
    bad_checksum: int
    unknown: int
    t0: float
    order: list[tuple[str, int]] = field(repr=False, default_factory=list)
    """Every decoded frame in time order: (message name, row in its columns)."""


def decode_log(path: str | Path, db: Database | None = None) -> DecodedLog:
    """Read and decode a BLF or ASC bus log with the database ``db`` (default the shipped).

    Raises
    ------
    InputError
        Missing, unreadable, empty or corrupt log; no frame of the database in it.
    """
    from ..hardware.codec import PGN_SA_MASK, PackedCodec, load_database
    from ..hardware.dbc import crc8_j1850
    from ..hardware.replay import read_log

    file = Path(path)
    frames = read_log(file)
    db = load_database() if db is None else db
    frames.sort(key=lambda f: f.timestamp)  # stable: frames of one stamp keep their order
    packed = PackedCodec(db)
    by_id = {m.frame_id & PGN_SA_MASK: m for m in db.messages}  # by PGN and source address
    rows: dict[str, list] = {m.name: [] for m in db.messages}
    times: dict[str, list[float]] = {m.name: [] for m in db.messages}
    order: list[tuple[str, int]] = []
    bad = unknown = 0
    for f in frames:
        msg = by_id.get(f.arbitration_id & PGN_SA_MASK) if f.is_extended_id else None
        if msg is None:
            unknown += 1
            continue
        data = bytes(f.data)
        if len(data) != 8 or crc8_j1850(data[:7]) != data[7]:
            bad += 1
            continue
        i = packed.index[msg.frame_id & PGN_SA_MASK]
        if packed.supports(msg.name):
            out = [0.0] * len(packed.signal_names[i])
            counter = packed.decode_into(i, data, out)
            word = int.from_bytes(data, "little")
            values = dict(zip(packed.signal_names[i], out, strict=True))
            values["AliveCounter"] = float(counter)
            values["Checksum"] = float(word >> 56)
        else:
            values = {k: float(v) for k, v in
                      msg.decode(data, decode_choices=False, scaling=True).items()}
        order.append((msg.name, len(rows[msg.name])))
        rows[msg.name].append(values)
        times[msg.name].append(float(f.timestamp))
    if not order:
        raise InputError(f"no frame of the CAN database in it ({len(frames)} frames, "
                         f"{unknown} of unknown identifiers, {bad} with a bad checksum): a log "
                         "of another DBC?", file=file)
    t0 = float(frames[0].timestamp)
    messages = {}
    for m in db.messages:
        if not rows[m.name]:
            continue
        names = [s.name for s in m.signals]
        sig = {n: np.array([r.get(n, np.nan) for r in rows[m.name]], dtype=float)
               for n in names}
        messages[m.name] = MessageColumns(
            m.name, m.frame_id, np.array(times[m.name]) - t0, sig,
            {s.name: s.unit or "" for s in m.signals},
            {s.name: s.comment or "" for s in m.signals})
    return DecodedLog(file, messages, len(frames), bad, unknown, t0, order)


@dataclass(frozen=True, eq=False)
class MachineCycles:
    """One row per ECU feedback cycle: the command applied into it and its feedback.

    Channels a log lacks are NaN (:attr:`present` names the messages found).

    Attributes
    ----------
    t : ndarray, shape (n,), s
        Time of each cycle from the first: the ECU's clock (``EcuTime`` of its
        ``ECU_STATUS``), else the log's timestamps.
    spool : ndarray, shape (n, 4), %
        The ``VALVE_CMD`` the ECU applied while stepping into the cycle (0 before any).
    drive : ndarray, shape (n, 4), rad/s
    safe : ndarray, shape (n,), bool
        The applied command had ``SafeStop`` set.
    alpha, stroke, beta : ndarray, shape (n, 4), rad, m, rad
    p_cap, p_rod : ndarray, shape (n, 4), Pa
    torque : ndarray, shape (n, 4), N m
    gyro, accel : ndarray, shape (n, 3), rad/s, m/s^2
    present : frozenset of str
    """

    t: np.ndarray
    spool: np.ndarray
    drive: np.ndarray
    safe: np.ndarray
    alpha: np.ndarray
    stroke: np.ndarray
    beta: np.ndarray
    p_cap: np.ndarray
    p_rod: np.ndarray
    torque: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    present: frozenset[str]

    @property
    def n(self) -> int:
        return int(self.t.size)

    @property
    def period(self) -> float:
        """The median cycle, s."""
        return float(np.median(np.diff(self.t))) if self.t.size > 1 else 0.01


_CHANNELS = {  # message -> (attribute, signal prefix, count)
    "HIP_ENC": ("alpha", "Hip", 4), "STROKE": ("stroke", "Stroke", 4),
    "SPROCKET_ENC": ("beta", "Sprocket", 4), "PRESSURE_CAP": ("p_cap", "PCap", 4),
    "PRESSURE_ROD": ("p_rod", "PRod", 4), "DRIVE_TORQUE": ("torque", "DriveTorque", 4),
    "IMU_GYRO": ("gyro", "Gyro", 3), "IMU_ACCEL": ("accel", "Accel", 3),
}


def _names(prefix: str, count: int) -> list[str]:
    return [f"{prefix}{i + 1}" for i in range(4)] if count == 4 else [
        f"{prefix}{a}" for a in "XYZ"]


ECU_CLOCK_WRAP = 16777.216
"""The ``EcuTime`` signal wraps here, s (24 bits of 1 ms)."""


def _cycle_times(status: MessageColumns) -> np.ndarray:
    """The cycles' times, s from the first: the ECU's own clock (``EcuTime``, unwrapped),
    which is the machine's time also where the log's stamps are not (a lockstep run
    faster than real time); the log's stamps where that clock does not advance."""
    ecu = status.signals.get("EcuTime")
    if ecu is not None and ecu.size > 1:
        d = np.diff(ecu)
        d = np.where(d < -0.5 * ECU_CLOCK_WRAP, d + ECU_CLOCK_WRAP, d)
        if np.all(d > 0.0):
            return np.concatenate([[0.0], np.cumsum(d)])
    return status.time - status.time[0]


def machine_cycles(log: DecodedLog) -> MachineCycles:
    """The log's ECU cycles (see the module docstring).

    Raises
    ------
    InputError
        The log holds no ``ECU_STATUS`` frame (no machine feedback at all).
    """
    if "ECU_STATUS" not in log.messages:
        raise InputError("no ECU_STATUS frame: the log holds no machine feedback cycle",
                         file=log.file)
    n = log.messages["ECU_STATUS"].time.size
    arrays = {attr: np.full((n, c), np.nan) for attr, _, c in _CHANNELS.values()}
    spool = np.zeros((n, 4))
    drive = np.zeros((n, 4))
    safe = np.zeros(n, dtype=bool)
    cur_spool = np.zeros(4)
    cur_drive = np.zeros(4)
    cur_safe = False
    k = 0
    started = False  # the current cycle's first feedback frame was seen
    msgs = log.messages
    for name, row in log.order:
        if name == "VALVE_CMD":
            s = msgs[name].signals
            cur_spool = np.array([s[f"Spool{i + 1}"][row] for i in range(4)])
            cur_safe = bool(s["SafeStop"][row] > 0.5)
        elif name == "DRIVE_CMD":
            s = msgs[name].signals
            cur_drive = np.array([s[f"Drive{i + 1}"][row] for i in range(4)])
        elif name in _CHANNELS or name == "ECU_STATUS":
            if k >= n:
                break  # feedback after the last ECU_STATUS: a cycle the log cut off
            if not started:
                spool[k], drive[k], safe[k] = cur_spool, cur_drive, cur_safe
                started = True
            if name == "ECU_STATUS":
                k += 1
                started = False
            else:
                attr, prefix, count = _CHANNELS[name]
                s = msgs[name].signals
                arrays[attr][k] = [s[x][row] for x in _names(prefix, count)]
    return MachineCycles(_cycle_times(msgs["ECU_STATUS"]), spool, drive, safe,
                         arrays["alpha"], arrays["stroke"], arrays["beta"], arrays["p_cap"],
                         arrays["p_rod"], arrays["torque"], arrays["gyro"], arrays["accel"],
                         frozenset(msgs))
