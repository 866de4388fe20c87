"""The CAN database of the machine, defined in Python and written as a DBC file with cantools.

Every frame is an 8-byte J1939-style frame with a 29-bit identifier::

    bits 28-26  priority (3 commands, 4 feedback)
    bit  25     extended data page (0)
    bit  24     data page (0)
    bits 23-16  PDU format PF = 0xFF (proprietary B, PDU2: broadcast)
    bits 15-8   PDU specific PS = the group extension of the message
    bits 7-0    source address SA of the sending node

so the parameter group number is ``PGN = 0xFF00 + group extension`` (65280 + GE).
Source addresses: controller 0x80, ECU 0x10, operator station 0x30 by default
(``build_database(addresses=...)`` writes a DBC with others; the nodes take
theirs from the DBC they load, and frames are matched by PGN and source
address, whatever their priority bits). The J1939 network frames (address
claim, DM1) are ``j1939.py``'s, not in the DBC.

One standard parameter group is in the DBC too: **SSI2** (Slope Sensor Information 2,
PGN 61481 = 0xF029, J1939-71; PDU2, priority 3, 10 ms), the pitch and roll an
off-the-shelf inclinometer sends, from the ``INCLINOMETER`` node (source address 0xE2 by
default; the ECU emulator sends it for the machine's IMU when the machine file asks,
``[sensors] bus_attitude = "ssi2"``). Its layout (:data:`SSI2_SIGNALS`) is J1939's, with
no alive counter or checksum, and it is optional in a user's DBC.

Signals are little-endian (Intel). Every proprietary message carries, at the same place,

- ``AliveCounter``: 4 bits at bit 52 (byte 6, high nibble), incremented modulo 16
  with each frame of that message;
- ``Checksum``: 8 bits at bit 56 (byte 7), CRC-8/SAE-J1850 (polynomial 0x1D,
  initial value 0xFF, final XOR 0xFF, not reflected; check value 0x4B for
  ``b"123456789"``) over bytes 0-6 of the frame (:func:`crc8_j1850`).

Cycle times are the ``GenMsgCycleTime`` attributes (ms): 10 ms for every
command and feedback frame. docs/hardware.md tabulates the frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # annotations only: cantools loads when the database is built
    from cantools.database.can import Database

__all__ = [
    "CHECKSUM_START",
    "COMMAND_MESSAGES",
    "COUNTER_START",
    "ECU_STATES",
    "FEEDBACK_MESSAGES",
    "MESSAGES",
    "SOURCE_ADDRESS",
    "SSI2_SIGNALS",
    "MessageSpec",
    "SignalSpec",
    "build_database",
    "check_addresses",
    "crc8_j1850",
    "frame_id",
    "shipped_dbc_path",
]

COUNTER_START = 52
"""Start bit of the 4-bit alive counter in every frame."""
CHECKSUM_START = 56
"""Start bit of the 8-bit checksum (byte 7) in every frame."""
PDU_FORMAT = 0xFF
SOURCE_ADDRESS = {"CONTROLLER": 0x80, "ECU": 0x10, "OPERATOR": 0x30, "INCLINOMETER": 0xE2}
ECU_STATES = {0: "INIT", 1: "RUN", 2: "SAFE_CMD_TIMEOUT", 3: "SAFE_ALIVE", 4: "SAFE_STOP_REQUEST",
              5: "SAFE_CHECKSUM", 6: "SAFE_ADDRESS_LOST"}
"""The ECU's states as sent in ``ECU_STATUS.EcuState``; every state but RUN is safe."""


@dataclass(frozen=True)
class SignalSpec:
    """One signal: little-endian, ``length`` bits from ``start``; value = raw * scale + offset."""

    name: str
    start: int
    length: int
    signed: bool
    scale: float
    unit: str
    comment: str = ""
    offset: float = 0.0


@dataclass(frozen=True)
class MessageSpec:
    """One message: its group extension, priority, sender, cycle time (ms) and signals.

    ``pdu_format`` 0xFF (proprietary B) for the project's own messages, with
    ``checked``: an ``AliveCounter`` and a ``Checksum`` added; a standard J1939 message
    (SSI2) has its own PF and PS, no counter or checksum, and is ``required=False`` in a
    user's DBC.
    """

    name: str
    group_extension: int
    priority: int
    sender: str
    cycle_ms: int
    signals: tuple[SignalSpec, ...]
    comment: str
    pdu_format: int = PDU_FORMAT
    checked: bool = True
    required: bool = True

    @property
    def pgn(self) -> int:
        """The parameter group number (PDU2: PF and PS)."""
        return (self.pdu_format << 8) | self.group_extension


def frame_id(priority: int, group_extension: int, source_address: int,
             pdu_format: int = PDU_FORMAT) -> int:
    """The 29-bit J1939 identifier: priority, PF (0xFF: proprietary B), PS = GE, SA."""
    return (priority << 26) | (pdu_format << 16) | (group_extension << 8) | source_address


def _four(prefix: str, length: int, signed: bool, scale: float, unit: str, what: str,
          offset: float = 0.0) -> tuple[SignalSpec, ...]:
    return tuple(SignalSpec(f"{prefix}{i + 1}", i * length, length, signed, scale, unit,
                            f"{what}, leg {i + 1} (1 FL, 2 FR, 3 RL, 4 RR)", offset)
                 for i in range(4))


def _three(prefix: str, scale: float, unit: str, what: str) -> tuple[SignalSpec, ...]:
    return tuple(SignalSpec(f"{prefix}{axis}", 16 * k, 16, True, scale, unit,
                            f"{what}, {axis.lower()} axis of {{B}}")
                 for k, axis in enumerate("XYZ"))


def _flag(name: str, start: int, comment: str) -> SignalSpec:
    return SignalSpec(name, start, 1, False, 1.0, "", comment)


SSI2_SIGNALS: tuple[SignalSpec, ...] = (
    SignalSpec("PitchAngleExtRange", 0, 24, False, 1.0 / 32768.0, "deg",
               "SPN 4976: pitch, + nose up (SAE J670), 1/32768 deg/bit, -250 deg offset",
               -250.0),
    SignalSpec("RollAngleExtRange", 24, 24, False, 1.0 / 32768.0, "deg",
               "SPN 4977: roll, + right side down (SAE J670), 1/32768 deg/bit, -250 deg "
               "offset", -250.0),
    SignalSpec("PitchCompensation", 48, 2, False, 1.0, "",
               "SPN 4978: pitch compensation (3: not available, as sent here)"),
    SignalSpec("PitchFigureOfMerit", 50, 2, False, 1.0, "",
               "SPN 4979: 0 fully functional, 1 degraded, 2 error, 3 not available"),
    SignalSpec("RollCompensation", 52, 2, False, 1.0, "",
               "SPN 4980: roll compensation (3: not available, as sent here)"),
    SignalSpec("RollFigureOfMerit", 54, 2, False, 1.0, "",
               "SPN 4981: 0 fully functional, 1 degraded, 2 error, 3 not available"),
    SignalSpec("MeasurementLatency", 56, 8, False, 0.5, "ms",
               "SPN 4982: roll and pitch measurement latency, 0.5 ms/bit"),
)
"""The SSI2 layout (J1939-71 PGN 61481) as the Axiomatic tri-axial J1939 inclinometer
manual (UMAX0608XX-1000 v9B, 2.5.1.2) lists it with its SPNs, and the ifm JD inclinometer
manual (8.3) by bit position: bytes 1-3 pitch, 4-6 roll, byte 7 two bits each of pitch
compensation, pitch figure of merit, roll compensation, roll figure of merit, byte 8 the
latency."""

MESSAGES: tuple[MessageSpec, ...] = (
    MessageSpec("VALVE_CMD", 0x10, 3, "CONTROLLER", 10,
                _four("Spool", 12, True, 0.05, "%", "valve spool command, + extends the cylinder")
                + (_flag("SafeStop", 48, "1: the controller is in its safe state (stop)"),),
                "Leg valve spool commands"),
    MessageSpec("DRIVE_CMD", 0x11, 3, "CONTROLLER", 10,
                _four("Drive", 13, True, 0.005, "rad/s", "sprocket rate command, + forward"),
                "Track drive commands"),
    MessageSpec("OPERATOR_CMD", 0x20, 3, "OPERATOR", 10,
                (SignalSpec("ForwardSpeed", 0, 16, True, 0.001, "m/s", "wanted vx in {B}"),
                 SignalSpec("YawRate", 16, 16, True, 0.0001, "rad/s", "wanted wz in {B}"),
                 _flag("Deadman", 32, "1: held (drive allowed), 0: released (controlled stop)")),
                "Operator command"),
    MessageSpec("IMU_GYRO", 0x30, 4, "ECU", 10, _three("Gyro", 1e-4, "rad/s", "angular rate"),
                "IMU angular rate in {B}"),
    MessageSpec("IMU_ACCEL", 0x31, 4, "ECU", 10,
                _three("Accel", 1e-3, "m/s^2", "specific force"),
                "IMU specific force (accelerometer) in {B}"),
    MessageSpec("HIP_ENC", 0x32, 4, "ECU", 10,
                _four("Hip", 13, True, 0.0008, "rad", "hip joint angle alpha"),
                "Hip encoder angles"),
    MessageSpec("STROKE", 0x33, 4, "ECU", 10,
                _four("Stroke", 13, False, 0.0002, "m", "cylinder stroke (piston position)"),
                "Cylinder strokes"),
    MessageSpec("SPROCKET_ENC", 0x34, 4, "ECU", 10,
                _four("Sprocket", 13, False, 0.001, "rad", "sprocket angle beta, wrapped to "
                      "[0, 2 pi)"),
                "Sprocket encoder angles"),
    MessageSpec("PRESSURE_CAP", 0x35, 4, "ECU", 10,
                _four("PCap", 13, False, 5000.0, "Pa", "cap-side chamber pressure"),
                "Cap-side chamber pressures"),
    MessageSpec("PRESSURE_ROD", 0x36, 4, "ECU", 10,
                _four("PRod", 13, False, 5000.0, "Pa", "rod-side chamber pressure"),
                "Rod-side chamber pressures"),
    MessageSpec("DRIVE_TORQUE", 0x37, 4, "ECU", 10,
                _four("DriveTorque", 13, True, 5.0, "N m",
                      "track drive torque on the sprocket (motor port pressures), + forward"),
                "Track drive torques"),
    MessageSpec("ECU_STATUS", 0x3F, 4, "ECU", 10,
                (SignalSpec("EcuTime", 0, 24, False, 0.001, "s", "ECU clock, wraps at 16777 s"),
                 SignalSpec("EcuState", 24, 4, False, 1.0, "", "ECU state (value table)"),
                 SignalSpec("CmdChecksumErrors", 32, 8, False, 1.0, "",
                            "command frames with a bad checksum, saturating at 255"),
                 _flag("ValvesClosed", 40, "1: all valves held closed by the ECU"),
                 _flag("ImuValid", 41, "1: IMU values valid"),
                 _flag("HipValid", 42, "1: hip encoders valid"),
                 _flag("StrokeValid", 43, "1: stroke sensors valid"),
                 _flag("SprocketValid", 44, "1: sprocket encoders valid"),
                 _flag("PressureValid", 45, "1: pressure sensors valid"),
                 _flag("DriveValid", 46, "1: drive torque readings valid")),
                "ECU status; the last frame of each feedback cycle"),
    MessageSpec("SSI2", 0x29, 3, "INCLINOMETER", 10, SSI2_SIGNALS,
                "Slope Sensor Information 2 (J1939-71, PGN 61481): extended-range pitch "
                "and roll (SAE J670 axes: pitch + nose up, roll + right side down)",
                pdu_format=0xF0, checked=False, required=False),
)
"""Every message, in the order the feedback frames are sent within a cycle (SSI2, when
sent, after ``ECU_STATUS``)."""
COMMAND_MESSAGES = ("VALVE_CMD", "DRIVE_CMD")
FEEDBACK_MESSAGES = tuple(m.name for m in MESSAGES if m.sender == "ECU")


def crc8_j1850(data: bytes | bytearray) -> int:
    """CRC-8/SAE-J1850 of ``data`` (poly 0x1D, init 0xFF, xorout 0xFF, not reflected).

    Examples
    --------
    >>> hex(crc8_j1850(b"123456789"))
    '0x4b'
    """
    crc = 0xFF
    for byte in data:
        crc = _CRC_TABLE[crc ^ byte]
    return crc ^ 0xFF


def _crc_table() -> tuple[int, ...]:
    table = []
    for k in range(256):
        crc = k
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _crc_table()


def check_addresses(addresses: dict[str, int] | None) -> dict[str, int]:
    """The node source addresses: :data:`SOURCE_ADDRESS` updated with ``addresses``.

    Raises
    ------
    ValueError
        An unknown node, an address outside 0-253 (0xFE is the null address, 0xFF
        the global one), or two nodes on one address.
    """
    out = dict(SOURCE_ADDRESS)
    for node, sa in (addresses or {}).items():
        if node not in out:
            raise ValueError(f"unknown node {node!r} (one of {', '.join(sorted(out))})")
        if not (isinstance(sa, int) and 0 <= sa <= 0xFD):
            raise ValueError(f"source address of {node} must be 0-253 (0x00-0xFD), got {sa!r}")
        out[node] = sa
    if len(set(out.values())) != len(out):
        raise ValueError(f"two nodes on one source address: {out}")
    return out


def build_database(addresses: dict[str, int] | None = None) -> Database:
    """The CAN database as a ``cantools.database.can.Database`` (built, not read).

    Parameters
    ----------
    addresses : dict of str to int, optional
        Source addresses of the nodes (``{"ECU": 0x20}``; the others keep
        :data:`SOURCE_ADDRESS`), for a machine whose ECUs use other addresses;
        checked by :func:`check_addresses`.

    Returns
    -------
    cantools.database.can.Database
        Thirteen messages (:data:`MESSAGES`), nodes CONTROLLER, ECU, INCLINOMETER,
        OPERATOR; each proprietary one with ``AliveCounter`` and ``Checksum`` signals
        added.
    """
    from cantools.database.can import Database, Message, Node, Signal
    from cantools.database.conversion import BaseConversion

    def signal(s: SignalSpec, receivers: list[str]) -> Any:
        raw_lo = -(1 << (s.length - 1)) if s.signed else 0
        raw_hi = (1 << (s.length - 1)) - 1 if s.signed else (1 << s.length) - 1
        choices = ECU_STATES if s.name == "EcuState" else None
        return Signal(s.name, s.start, s.length, byte_order="little_endian", is_signed=s.signed,
                      conversion=BaseConversion.factory(scale=s.scale, offset=s.offset,
                                                        choices=choices),
                      minimum=raw_lo * s.scale + s.offset, maximum=raw_hi * s.scale + s.offset,
                      unit=s.unit or None, comment=s.comment or None, receivers=receivers)

    sa = check_addresses(addresses)
    nodes = sorted(sa)
    messages = []
    for m in MESSAGES:
        receivers = [n for n in nodes if n not in (m.sender, "INCLINOMETER")]  # a sensor
        sigs = [signal(s, receivers) for s in m.signals]
        if m.checked:
            sigs.append(Signal("AliveCounter", COUNTER_START, 4, byte_order="little_endian",
                               minimum=0, maximum=15, receivers=receivers,
                               comment="alive counter, +1 modulo 16 with each frame"))
            sigs.append(Signal("Checksum", CHECKSUM_START, 8, byte_order="little_endian",
                               minimum=0, maximum=255, receivers=receivers,
                               comment="CRC-8/SAE-J1850 over bytes 0-6"))
        messages.append(Message(
            frame_id=frame_id(m.priority, m.group_extension, sa[m.sender], m.pdu_format),
            name=m.name, length=8, signals=sigs, comment=m.comment, senders=[m.sender],
            cycle_time=m.cycle_ms, is_extended_frame=True))
    return Database(messages=messages,
                    nodes=[Node(n, comment=f"source address 0x{sa[n]:02X}")
                           for n in nodes],
                    version="quadcrawler-1")


def shipped_dbc_path() -> Path:
    """Path of the DBC file shipped with the package (``data/can/quadcrawler.dbc``)."""
    return Path(__file__).resolve().parent.parent / "data" / "can" / "quadcrawler.dbc"
