"""SAE J1939 network conventions by hand: NAME, address claim, DM1 diagnostics, BAM transport.

The project's own frames (``dbc.py``) are proprietary-B parameter groups; this
module adds the few standard network frames a node on a heavy-machine bus is
expected to send, encoded and decoded here without a J1939 stack:

- the 64-bit **NAME** of J1939-81 (:class:`Name`), sent little-endian;
- **Address Claimed** (PGN 0xEE00, to the global address 0xFF, the NAME as
  data), **Cannot Claim** (the same PGN from the null address 0xFE), and the
  **Request** (PGN 0xEA00) for Address Claimed (data ``00 EE 00``);
- the per-node claim state machine :class:`AddressClaim` (J1939-81 4.4.2,
  4.5.3): the claim at start, 250 ms for contention; of two NAMEs claiming one
  address the lower NAME value wins; the loser sends Cannot Claim and stops;
- **DM1** active diagnostic trouble codes (PGN 0xFECA, J1939-73 5.7.1): two
  lamp bytes, then 4 bytes per DTC (SPN 19 bits, FMI 5 bits, CM bit,
  occurrence count 7 bits; the version-4 layout, CM = 0); one DTC fits a
  frame, more go over the **BAM** transport protocol (J1939-21 5.10:
  TP.CM_BAM PGN 0xEC00 control byte 32, TP.DT PGN 0xEB00, 50 ms between
  packets), reassembled by :class:`BamReassembler`;
- :class:`Dm1Sender` (the J1939-73 rule: once per second while a fault is
  active and at once on a change; one "no active faults" DM1 when they clear);
- :data:`FAULT_CODES`, the project's SPN/FMI table (proprietary SPNs
  520192-524287), with the mapping of the node's latches, the ECU's safe states
  and the sensor guards onto it (:func:`node_fault_keys`, :func:`ecu_fault_keys`);
- :class:`J1939Node`, the claim + DM1 + network monitor a bus node holds
  (the ECU emulator and the controller node), and :func:`decode_dm1_frames`
  for a bus log.

The module is one coherent unit (over 800 lines): the network frames, the claim
and DM1 state machines and the fault table they broadcast are one protocol layer,
tested together; split, each part would import the others.

Frames are :class:`Frame` (identifier, data); :meth:`Frame.message` makes the
``can.Message``. Identifiers are read by PGN and source address
(:func:`split_id`), never compared whole, so any priority is accepted.

**Identical NAMEs.** Two copies of one controller have the same NAME; neither
can win by NAME. The rule implemented: a received Address Claimed for the
node's own address is always another node's (python-can buses do not echo a
node's own frames unless ``receive_own_messages`` is set, which the project
never sets). A node still in its 250 ms contention window that receives its
own address with a NAME lower than *or equal to* its own gives up (Cannot
Claim, stop); a node that holds its address defends it (sends its claim again)
against an equal or higher NAME, and gives it up to a lower one. So of two
identical controllers the later one stops (it hears the first one's defence
inside its window), and two started together both stop (neither can tell
itself from the other). Nodes that only watch (:class:`NetworkMonitor`) record
the contention and the Cannot Claim.

**Hold-off.** J1939-81 lets a node with an address in 128-247 (the controller's
0x80) send other traffic only 250 ms after its claim (:attr:`AddressClaim.holding`):
the controller node runs its cycles from the start but keeps its command frames (and
DM1) off the bus until its claim has stood 250 ms
(:class:`~quadcrawler.hardware.can_bus.CanHardware`), so a controller that loses its
claim sends no command frame at all; :func:`~quadcrawler.hardware.replay.replay_log`
rebuilds the cycles held back from the feedback logged before the first command.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

if TYPE_CHECKING:  # annotations only: python-can loads when a frame is made a message
    import can

__all__ = [
    "ADDRESS_CLAIM_TIMEOUT",
    "CONTENTION_HOLD",
    "DEFAULT_NAMES",
    "FAULT_CODES",
    "GLOBAL_ADDRESS",
    "GUARD_REJECTS",
    "HOLD_OFF_ADDRESSES",
    "NULL_ADDRESS",
    "PGN_ADDRESS_CLAIMED",
    "PGN_DM1",
    "PGN_REQUEST",
    "PGN_TP_CM",
    "PGN_TP_DT",
    "VALVE_STUCK_FRACTION",
    "VALVE_STUCK_MIN_TRAVEL",
    "VALVE_STUCK_WINDOW",
    "AddressClaim",
    "BamReassembler",
    "Dm1Sender",
    "Dtc",
    "FaultCode",
    "Frame",
    "J1939Node",
    "Lamps",
    "Name",
    "NetworkMonitor",
    "address_claimed_frame",
    "bam_frames",
    "cannot_claim_frame",
    "decode_dm1",
    "decode_dm1_frames",
    "dm1_frames",
    "ecu_fault_keys",
    "encode_dm1",
    "fault_code_table",
    "fmi_name",
    "latch_fault_key",
    "make_id",
    "monitor_fault_key",
    "monitor_fault_keys",
    "node_fault_keys",
    "request_frame",
    "source_addresses",
    "split_id"
]

PGN_ADDRESS_CLAIMED = 0xEE00
PGN_REQUEST = 0xEA00
PGN_TP_CM = 0xEC00
PGN_TP_DT = 0xEB00
PGN_DM1 = 0xFECA
GLOBAL_ADDRESS = 0xFF
NULL_ADDRESS = 0xFE
ADDRESS_CLAIM_TIMEOUT = 0.25
"""s: how long a claim waits for contention (J1939-81 4.4.4.3)."""
HOLD_OFF_ADDRESSES = (128, 247)
"""Source addresses whose node sends no other traffic until its claim has stood for
:data:`ADDRESS_CLAIM_TIMEOUT` (J1939-81)."""
BAM_CONTROL = 32
BAM_PACKET_GAP = 0.05
"""s: time between the TP.DT packets of a BAM (J1939-21: 50-200 ms)."""
BAM_TIMEOUT = 0.75
"""s: T1, the longest gap between two packets of one BAM before the receiver drops it."""
DM1_PERIOD = 1.0
"""s: DM1 repetition while a fault is active (J1939-73)."""
_PRIORITY = {PGN_ADDRESS_CLAIMED: 6, PGN_REQUEST: 6, PGN_DM1: 6, PGN_TP_CM: 7, PGN_TP_DT: 7}
_NETWORK_PF = frozenset((0xEE, 0xEA, 0xEC, 0xEB))
_NOTHING: list = []  # returned when there is nothing to send; never appended to


# -- identifiers --------------------------------------------------------------------------
def make_id(priority: int, pgn: int, source: int, destination: int = GLOBAL_ADDRESS) -> int:
    """The 29-bit identifier: priority (3), EDP/DP + PF + PS (the PGN; PDU1: PS = destination), SA.

    Raises
    ------
    ValueError
        A field out of its range.
    """
    if not (0 <= priority <= 7 and 0 <= pgn < 1 << 18 and 0 <= source <= 0xFF
            and 0 <= destination <= 0xFF):
        raise ValueError(f"J1939 identifier field out of range: priority {priority}, "
                         f"PGN {pgn:#x}, SA {source:#x}, DA {destination:#x}")
    pf = (pgn >> 8) & 0xFF
    if pf < 240:  # PDU1: destination specific, the PGN's PS byte is 0
        pgn = (pgn & 0x3FF00) | destination
    return (priority << 26) | (pgn << 8) | source


def split_id(can_id: int) -> tuple[int, int, int, int]:
    """``(priority, pgn, destination, source)`` of a 29-bit identifier (PDU2: destination 0xFF)."""
    priority = (can_id >> 26) & 0x7
    pf = (can_id >> 16) & 0xFF
    ps = (can_id >> 8) & 0xFF
    page = (can_id >> 24) & 0x3
    if pf < 240:
        return priority, (page << 16) | (pf << 8), ps, can_id & 0xFF
    return priority, (page << 16) | (pf << 8) | ps, GLOBAL_ADDRESS, can_id & 0xFF


class Frame(NamedTuple):
    """A frame as this module makes it: the 29-bit identifier and the data bytes."""

    can_id: int
    data: bytes

    def message(self, timestamp: float = 0.0) -> can.Message:
        """The frame as a ``can.Message`` (extended identifier)."""
        import can

        return can.Message(arbitration_id=self.can_id, data=self.data, is_extended_id=True,
                           dlc=len(self.data), timestamp=timestamp, is_rx=False)


def _frame(pgn: int, source: int, data: bytes, destination: int = GLOBAL_ADDRESS) -> Frame:
    return Frame(make_id(_PRIORITY[pgn], pgn, source, destination), bytes(data))


# -- NAME ---------------------------------------------------------------------------------
_NAME_FIELDS = (  # (field, first bit, bits) of J1939-81 4.1.1
    ("identity_number", 0, 21), ("manufacturer_code", 21, 11), ("ecu_instance", 32, 3),
    ("function_instance", 35, 5), ("function", 40, 8), ("vehicle_system", 49, 7),
    ("vehicle_system_instance", 56, 4), ("industry_group", 60, 3),
    ("arbitrary_address_capable", 63, 1))
"""Bit 48 is reserved (0)."""


@dataclass(frozen=True)
class Name:
    """The 64-bit J1939 NAME (J1939-81 4.1.1), field by field; a lower value wins a claim.

    Attributes
    ----------
    identity_number : int, 21 bits
        The device's serial number (unique per manufacturer).
    manufacturer_code : int, 11 bits
    ecu_instance : int, 3 bits
    function_instance : int, 5 bits
    function : int, 8 bits
    vehicle_system : int, 7 bits
    vehicle_system_instance : int, 4 bits
    industry_group : int, 3 bits
        3: construction.
    arbitrary_address_capable : bool
    """

    identity_number: int
    manufacturer_code: int = 0
    ecu_instance: int = 0
    function_instance: int = 0
    function: int = 0
    vehicle_system: int = 0
    vehicle_system_instance: int = 0
    industry_group: int = 0
    arbitrary_address_capable: bool = False

    def __post_init__(self) -> None:
        for fname, _, bits in _NAME_FIELDS:
            v = int(getattr(self, fname))
            if not 0 <= v < 1 << bits:
                raise ValueError(f"NAME field {fname} must be 0..{(1 << bits) - 1}, got {v}")

    @property
    def value(self) -> int:
        """The NAME as a 64-bit integer (the value compared in an address claim)."""
        out = 0
        for fname, first, _ in _NAME_FIELDS:
            out |= int(getattr(self, fname)) << first
        return out

    def to_bytes(self) -> bytes:
        """The 8 data bytes of an Address Claimed frame (least significant byte first)."""
        return self.value.to_bytes(8, "little")

    @classmethod
    def from_value(cls, value: int) -> Name:
        """The NAME of a 64-bit integer (the reserved bit 48 is ignored)."""
        kw: dict[str, Any] = {f: (value >> first) & ((1 << bits) - 1)
                              for f, first, bits in _NAME_FIELDS}
        kw["arbitrary_address_capable"] = bool(kw["arbitrary_address_capable"])
        return cls(**kw)

    @classmethod
    def from_bytes(cls, data: bytes | bytearray) -> Name:
        """The NAME of an Address Claimed frame's 8 data bytes."""
        if len(data) != 8:
            raise ValueError(f"a NAME is 8 bytes, got {len(data)}")
        return cls.from_value(int.from_bytes(bytes(data), "little"))


DEFAULT_NAMES = {
    "CONTROLLER": Name(identity_number=1, function=130, industry_group=3),
    "ECU": Name(identity_number=1, function=129, industry_group=3),
    "OPERATOR": Name(identity_number=1, function=131, industry_group=3),
}
"""The nodes' NAMEs. Placeholders: manufacturer code 0 (no SAE-assigned code), functions
129-131 of the industry-group-specific range (not taken from the SAE's function list),
industry group 3 (construction)."""


def address_claimed_frame(name: Name, source: int) -> Frame:
    """Address Claimed: PGN 0xEE00 to 0xFF from ``source``, the NAME as data."""
    return _frame(PGN_ADDRESS_CLAIMED, source, name.to_bytes())


def cannot_claim_frame(name: Name) -> Frame:
    """Cannot Claim: Address Claimed from the null address 0xFE."""
    return _frame(PGN_ADDRESS_CLAIMED, NULL_ADDRESS, name.to_bytes())


def request_frame(pgn: int, source: int, destination: int = GLOBAL_ADDRESS) -> Frame:
    """Request (PGN 0xEA00) for ``pgn`` (3 bytes, least significant first)."""
    return _frame(PGN_REQUEST, source, pgn.to_bytes(3, "little"), destination)


# -- address claim ------------------------------------------------------------------------
@dataclass
class AddressClaim:
    """One node's claim of its source address (see the module docstring for the rules).

    ``state``: ``"unclaimed"`` -> :meth:`start` -> ``"claiming"`` -> (250 ms without
    a winning contender, :meth:`update`) ``"claimed"``; ``"lost"`` once another
    NAME won (the node must stop: :attr:`lost`). ``events``: ``(t, text)``.
    """

    name: Name
    address: int
    state: str = "unclaimed"
    since: float = 0.0
    contended: int = 0
    lost_to: Name | None = None
    events: list[tuple[float, str]] = field(default_factory=list)

    @property
    def lost(self) -> bool:
        return self.state == "lost"

    def start(self, now: float) -> list[Frame]:
        """Claim the address at ``now`` (s): the Address Claimed frame to send."""
        self.state = "claiming"
        self.since = now
        return [address_claimed_frame(self.name, self.address)]

    def update(self, now: float) -> None:
        """A claim not contested for 250 ms holds."""
        if self.state == "claiming" and now - self.since >= ADDRESS_CLAIM_TIMEOUT:
            self.state = "claimed"
            self.events.append((now, f"address 0x{self.address:02X} claimed"))

    def may_transmit(self) -> bool:
        """Whether the node may send with its address (claiming or claimed, not lost)."""
        return self.state in ("claiming", "claimed")

    @property
    def holding(self) -> bool:
        """Whether the node must send nothing but network frames now: the claim lost, or
        (J1939-81 4.5.2, an address in 128-247, the controller's 0x80) still claiming,
        i.e. not yet 250 ms after its Address Claimed without a winning contender. Nodes
        at 0-127 and 248-253 (the ECU's 0x10, the operator's 0x30) may send at once."""
        return self.state == "lost" or (self.state == "claiming"
                                        and HOLD_OFF_ADDRESSES[0] <= self.address
                                        <= HOLD_OFF_ADDRESSES[1])

    def on_frame(self, pgn: int, destination: int, source: int, data: bytes,
                 now: float) -> list[Frame]:
        """React to one received network frame; the frames to send in answer."""
        if self.state == "unclaimed":
            return []
        if pgn == PGN_REQUEST and destination in (GLOBAL_ADDRESS, self.address) \
                and len(data) >= 3 and int.from_bytes(data[:3], "little") == PGN_ADDRESS_CLAIMED:
            return [cannot_claim_frame(self.name) if self.lost
                    else address_claimed_frame(self.name, self.address)]
        if pgn != PGN_ADDRESS_CLAIMED or source != self.address or len(data) != 8 or self.lost:
            return []
        other = Name.from_bytes(data)
        self.contended += 1
        mine = self.name.value
        if other.value < mine or (other.value == mine and self.state == "claiming"):
            self.state = "lost"
            self.lost_to = other
            why = "an identical NAME" if other.value == mine else f"NAME 0x{other.value:016X}"
            self.events.append((now, f"address 0x{self.address:02X} lost to {why}: "
                                "cannot claim, stopping"))
            return [cannot_claim_frame(self.name)]
        what = "an identical NAME" if other.value == mine else f"NAME 0x{other.value:016X}"
        self.events.append((now, f"address 0x{self.address:02X} defended against {what}"))
        return [address_claimed_frame(self.name, self.address)]


@dataclass
class NetworkMonitor:
    """What a node sees of the others' claims: address -> NAME, contentions, Cannot Claims."""

    names: dict[int, int] = field(default_factory=dict)
    events: list[tuple[float, str]] = field(default_factory=list)
    last_contention: float | None = None

    def on_claim(self, source: int, data: bytes, now: float) -> None:
        if len(data) != 8:
            return
        value = int.from_bytes(bytes(data), "little")
        if source == NULL_ADDRESS:
            self.events.append((now, f"cannot claim from NAME 0x{value:016X}"))
            self.last_contention = now
            return
        before = self.names.get(source)
        if before is not None and before != value:
            self.events.append((now, f"address 0x{source:02X} contended: NAME "
                                f"0x{before:016X} and 0x{value:016X}"))
            self.last_contention = now
        self.names[source] = min(value, before) if before is not None else value


# -- DM1 ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Lamps:
    """DM1 lamp status, each 0 off / 1 on (J1939-73: MIL, red stop, amber warning, protect)."""

    malfunction: int = 0
    red_stop: int = 0
    amber_warning: int = 0
    protect: int = 0

    def to_bytes(self) -> bytes:
        """Byte 1: MIL bits 8-7, RSL 6-5, AWL 4-3, PL 2-1; byte 2 (flash): 0xFF, no flashing."""
        return bytes((self.malfunction << 6 | self.red_stop << 4 | self.amber_warning << 2
                      | self.protect, 0xFF))

    @classmethod
    def from_byte(cls, b: int) -> Lamps:
        return cls((b >> 6) & 3, (b >> 4) & 3, (b >> 2) & 3, b & 3)


@dataclass(frozen=True)
class Dtc:
    """A diagnostic trouble code: SPN (19 bits), FMI (5 bits), occurrence count (7 bits), CM."""

    spn: int
    fmi: int
    oc: int = 1
    cm: int = 0

    def __post_init__(self) -> None:
        if not (0 <= self.spn < 1 << 19 and 0 <= self.fmi < 32 and 0 <= self.oc < 128
                and self.cm in (0, 1)):
            raise ValueError(f"DTC out of range: SPN {self.spn}, FMI {self.fmi}, OC {self.oc}, "
                             f"CM {self.cm}")

    def to_bytes(self) -> bytes:
        """4 bytes: SPN bits 0-7, 8-15, then SPN bits 16-18 in bits 8-6 with the FMI in 5-1,
        then CM in bit 8 with the OC in 7-1 (J1939-73 version 4)."""
        return bytes((self.spn & 0xFF, (self.spn >> 8) & 0xFF,
                      ((self.spn >> 16) & 0x7) << 5 | self.fmi, self.cm << 7 | self.oc))

    @classmethod
    def from_bytes(cls, b: bytes | bytearray) -> Dtc:
        return cls(b[0] | b[1] << 8 | (b[2] >> 5) << 16, b[2] & 0x1F, b[3] & 0x7F, b[3] >> 7)


def encode_dm1(dtcs: Sequence[Dtc], lamps: Lamps = Lamps()) -> bytes:
    """DM1 data: lamps, then the DTCs; no DTC -> the "no active faults" DTC (all zeros);
    padded with 0xFF to 8 bytes when it fits one frame."""
    body = lamps.to_bytes() + b"".join(d.to_bytes() for d in dtcs) if dtcs else \
        lamps.to_bytes() + bytes(4)
    return body + b"\xff" * (8 - len(body)) if len(body) < 8 else body


def decode_dm1(data: bytes | bytearray) -> tuple[Lamps, list[Dtc]]:
    """Lamps and DTCs of DM1 data (the all-zero "no active faults" DTC and 0xFF padding dropped)."""
    if len(data) < 6:
        raise ValueError(f"DM1 data is at least 6 bytes, got {len(data)}")
    out = []
    for k in range(2, len(data) - 3, 4):
        chunk = bytes(data[k:k + 4])
        if chunk == b"\xff\xff\xff\xff":
            continue
        d = Dtc.from_bytes(chunk)
        if d.spn != 0:
            out.append(d)
    return Lamps.from_byte(data[0]), out


def bam_frames(pgn: int, source: int, data: bytes) -> list[Frame]:
    """A BAM: TP.CM_BAM (control 32, size, packets, 0xFF, PGN) then the TP.DT packets
    (sequence 1.., 7 bytes each, the last padded with 0xFF); 9-1785 bytes."""
    n = len(data)
    if not 9 <= n <= 1785:
        raise ValueError(f"a BAM carries 9-1785 bytes, got {n}")
    packets = (n + 6) // 7
    cm = bytes((BAM_CONTROL, n & 0xFF, n >> 8, packets, 0xFF)) + pgn.to_bytes(3, "little")
    out = [_frame(PGN_TP_CM, source, cm)]
    for k in range(packets):
        chunk = data[7 * k:7 * k + 7]
        out.append(_frame(PGN_TP_DT, source, bytes((k + 1,)) + chunk + b"\xff" * (7 - len(chunk))))
    return out


def dm1_frames(dtcs: Sequence[Dtc], source: int, lamps: Lamps = Lamps()) -> list[Frame]:
    """The frames of one DM1: a single frame for up to one DTC, else a BAM."""
    data = encode_dm1(dtcs, lamps)
    return [_frame(PGN_DM1, source, data)] if len(data) <= 8 else bam_frames(PGN_DM1, source, data)


@dataclass
class _Session:
    pgn: int
    size: int
    packets: int
    next_seq: int
    last_t: float
    data: bytearray


class BamReassembler:
    """Reassemble BAM transfers per source address (J1939-21).

    :meth:`feed` takes every frame; it returns ``(pgn, source, data)`` when a
    transfer completes. A packet out of sequence (one lost) or a gap over
    :data:`BAM_TIMEOUT` drops the transfer (counted in ``aborted``); a new
    TP.CM_BAM from the same source replaces an unfinished one.
    """

    def __init__(self) -> None:
        self._sessions: dict[int, _Session] = {}
        self.aborted = 0
        self.completed = 0

    def feed(self, can_id: int, data: bytes | bytearray, t: float
             ) -> tuple[int, int, bytes] | None:
        _, pgn, _, source = split_id(can_id)
        if pgn == PGN_TP_CM and len(data) >= 8 and data[0] == BAM_CONTROL:
            if source in self._sessions:
                self.aborted += 1
            size, packets = data[1] | data[2] << 8, data[3]
            if packets != (size + 6) // 7 or size < 9:
                self._sessions.pop(source, None)
                self.aborted += 1
                return None
            self._sessions[source] = _Session(int.from_bytes(bytes(data[5:8]), "little"), size,
                                              packets, 1, t, bytearray())
            return None
        if pgn != PGN_TP_DT or len(data) != 8:
            return None
        s = self._sessions.get(source)
        if s is None:
            return None
        if data[0] != s.next_seq or t - s.last_t > BAM_TIMEOUT:
            del self._sessions[source]
            self.aborted += 1
            return None
        s.data += bytes(data[1:])
        s.next_seq += 1
        s.last_t = t
        if s.next_seq > s.packets:
            del self._sessions[source]
            self.completed += 1
            return s.pgn, source, bytes(s.data[:s.size])
        return None


@dataclass(frozen=True)
class FaultCode:
    """One row of the project's fault table: key, SPN, FMI, who sends it, lamp, what it means."""

    key: str
    spn: int
    fmi: int
    sender: str
    lamp: str
    description: str


_FMI = {2: "data erratic, intermittent or incorrect", 7: "mechanical system not responding",
        9: "abnormal update rate", 12: "bad intelligent device or component",
        13: "out of calibration", 14: "special instructions",
        18: "data valid but below normal operating range - moderately severe",
        19: "received network data in error", 31: "condition exists"}
"""The FMIs the table uses, with their J1939-73 names."""


def _codes() -> tuple[FaultCode, ...]:
    from ..sensors import CHANNELS

    rows = [
        FaultCode("node_feedback_stale", 520192, 9, "CONTROLLER", "stop",
                  "node latch `feedback stale`: no feedback cycle or a stale feedback message "
                  "for 10 cycles"),
        FaultCode("node_checksum", 520193, 19, "CONTROLLER", "stop",
                  "node latch `MSG: N checksum failures in a row`"),
        FaultCode("node_alive", 520194, 9, "CONTROLLER", "stop",
                  "node latch `MSG: alive counter stopped`"),
        FaultCode("node_bus_error", 520195, 12, "CONTROLLER", "stop",
                  "node latch `bus_error` (the CAN interface failed; rarely sendable)"),
        FaultCode("node_non_finite", 520196, 2, "CONTROLLER", "stop",
                  "node latch `non-finite command from the controller`"),
        FaultCode("node_controller_safe", 520197, 31, "CONTROLLER", "stop",
                  "node latch `controller safe state` (the posture controller's own)"),
        FaultCode("address_lost", 520198, 14, "ANY", "stop",
                  "the node lost its address claim (recorded; not broadcast: it has no address)"),
        FaultCode("address_contended", 520199, 31, "ANY", "warning",
                  "another node claimed this node's address, or a Cannot Claim was seen "
                  "(held 2 s after the last)"),
        FaultCode("ecu_cmd_timeout", 520208, 9, "ECU", "stop",
                  "ECU safe state SAFE_CMD_TIMEOUT: no fresh command frame for 200 ms"),
        FaultCode("ecu_alive", 520209, 9, "ECU", "stop",
                  "ECU safe state SAFE_ALIVE: 3 repeats in a row of a command counter"),
        FaultCode("ecu_stop_request", 520210, 31, "ECU", "stop",
                  "ECU safe state SAFE_STOP_REQUEST: the controller set VALVE_CMD.SafeStop"),
        FaultCode("ecu_checksum", 520211, 19, "ECU", "stop",
                  "ECU safe state SAFE_CHECKSUM: 3 bad command frames in a row"),
        FaultCode("ecu_valve_stuck", 520212, 7, "ECU", "stop",
                  "a leg valve not responding: spool commanded open beyond the deadband, the "
                  f"valve model's stroke travel over {VALVE_STUCK_WINDOW:g} s at least "
                  f"{1e3 * VALVE_STUCK_MIN_TRAVEL:g} mm, the stroke sensor's under "
                  f"{VALVE_STUCK_FRACTION:g} of it in the commanded direction (ECU "
                  "emulator; clears when the leg follows again)"),
    ]
    for k, ch in enumerate(CHANNELS):
        rows.append(FaultCode(f"guard_{ch}", 520224 + k, 2, "CONTROLLER", "warning",
                              f"sensor guard (control/guards.py) rejecting the {ch} channel "
                              "3 samples in a row"))
    for k, ch in enumerate(CHANNELS):
        rows.append(FaultCode(f"ecu_{ch}_invalid", 520240 + k, 12, "ECU", "warning",
                              f"the ECU's {ch} device reports invalid (ECU_STATUS flag 0)"))
    for k, (kind, leg, fmi, lamp, what) in enumerate(_monitor_rows()):
        rows.append(FaultCode(monitor_fault_key(kind, leg), 520256 + k, fmi, "CONTROLLER",
                              lamp, f"fault monitor (control/faults/detection.py) `{kind}`"
                              f"{'' if leg is None else f' leg {leg}'}: {what}"))
    return tuple(rows)


_MONITOR_KINDS = (  # (kind, per leg, FMI, lamp, what), the FaultEvent kinds
    ("stuck_cylinder", True, 7, "stop", "the cylinder does not follow its valve (tracking "
     "or oil balance)"),
    ("pressure_loss", True, 18, "stop", "oil lost from the cap chamber (a leak, a relief "
     "open)"),
    ("lost_contact", True, 31, "stop", "the crawler lost its support"),
    ("track_stopped", True, 7, "stop", "the sprocket stands against its command"),
    ("imu_bias", False, 13, "warning", "the IMU's tilt disagrees with its gyro"),
    ("sensor_dropout", False, 9, "warning", "the IMU missing, rejected or frozen"),
    ("sensor_dropout", True, 9, "warning", "the hip encoder missing or frozen"),
    ("track_slip", False, 31, "warning", "the gyro's yaw rate disagrees with the tracks"),
    ("pump_unloaded", False, 31, "stop", "the pump unloaded (a frozen leg ran away)"),
)
"""Detections of :class:`~quadcrawler.control.faults.detection.FaultMonitor` broadcast as
DM1 codes (``sensor_recovered`` clears a ``sensor_dropout``)."""


def _monitor_rows() -> list[tuple[str, int | None, int, str, str]]:
    out = []
    for kind, per_leg, fmi, lamp, what in _MONITOR_KINDS:
        legs: tuple[int | None, ...] = (1, 2, 3, 4) if per_leg else (None,)
        out += [(kind, leg, fmi, lamp, what) for leg in legs]
    return out


def monitor_fault_key(kind: str, leg: int | None) -> str:
    """The fault key of a monitor detection (``FaultEvent`` kind and leg; pump_unloaded
    and track_slip have no leg, a ``sensor_dropout`` without one is the IMU's)."""
    if kind in ("pump_unloaded", "track_slip"):
        leg = None
    return f"monitor_{kind}" if leg is None else f"monitor_{kind}_{leg}"


def monitor_fault_keys(events: Iterable[Any]) -> list[str]:
    """The active fault keys of a monitor's events, oldest first: every detection since
    the start, a ``sensor_dropout`` until its ``sensor_recovered``."""
    active: dict[str, None] = {}
    for e in events:
        if e.kind == "sensor_recovered":
            active.pop(monitor_fault_key("sensor_dropout", e.leg), None)
        else:
            key = monitor_fault_key(e.kind, e.leg)
            if key in _BY_KEY:
                active[key] = None
    return list(active)


VALVE_STUCK_WINDOW = 0.3
"""s: how long the ECU's valve check watches a spool held open in one direction."""
VALVE_STUCK_MIN_TRAVEL = 0.003
"""m: the stroke travel the valve model must predict over the window before a still stroke
counts. At 1 mm the fault-free course (kinematic engine, pressure model) trips it: the
static valve model overpredicts small commands (the spool's dead time and lag, the load);
at 3 mm nothing on the course trips it, fault-free or with a stuck spool (the posture
commands are smaller): the check catches large commands only."""
VALVE_STUCK_FRACTION = 0.2
"""The measured travel, as a fraction of the predicted, under which the valve is stuck."""


FAULT_CODES: tuple[FaultCode, ...] = _codes()
"""The project's SPN/FMI codes (proprietary SPNs, 520192-524287); docs/hardware.md lists them."""
_BY_KEY = {c.key: c for c in FAULT_CODES}
_ECU_STATE_KEY = {"SAFE_CMD_TIMEOUT": "ecu_cmd_timeout", "SAFE_ALIVE": "ecu_alive",
                  "SAFE_STOP_REQUEST": "ecu_stop_request", "SAFE_CHECKSUM": "ecu_checksum",
                  "SAFE_ADDRESS_LOST": "address_lost"}
GUARD_REJECTS = 3
"""Consecutive guard rejects of a channel that make its DM1 code active."""
CONTENTION_HOLD = 2.0
"""s: how long a seen address contention stays an active DM1 code."""


def fmi_name(fmi: int) -> str:
    """The J1939-73 name of an FMI the table uses."""
    return _FMI.get(fmi, "")


def latch_fault_key(reason: str) -> str:
    """The fault key of a node latch reason (the strings of
    :meth:`~quadcrawler.hardware.node.ControllerNode.latch`)."""
    if reason == "feedback stale":
        return "node_feedback_stale"
    if reason.endswith("checksum failures in a row"):
        return "node_checksum"
    if reason.endswith("alive counter stopped"):
        return "node_alive"
    if reason == "bus_error":
        return "node_bus_error"
    if reason.startswith("non-finite"):
        return "node_non_finite"
    if reason == "address claim lost":
        return "address_lost"
    return "node_controller_safe"


def node_fault_keys(latched: str | None, consecutive_rejects: Sequence[int] | None = None
                    ) -> list[str]:
    """The controller node's active fault keys: its latch, the guards' rejected channels."""
    from ..sensors import CHANNELS

    out = [] if latched is None else [latch_fault_key(latched)]
    if consecutive_rejects is not None:
        out += [f"guard_{ch}" for ch, n in zip(CHANNELS, consecutive_rejects, strict=False)
                if n >= GUARD_REJECTS]
    return out


def ecu_fault_keys(state: str, valid: Sequence[bool] = ()) -> list[str]:
    """The ECU's active fault keys: its safe state (not INIT or RUN), invalid devices."""
    from ..sensors import CHANNELS

    out = [_ECU_STATE_KEY[state]] if state in _ECU_STATE_KEY else []
    return out + [f"ecu_{ch}_invalid" for ch, ok in zip(CHANNELS, valid, strict=False) if not ok]


class Dm1Sender:
    """DM1 broadcasting of one node: at once on a change, every second while faults are
    active, one "no active faults" DM1 when they clear; BAM packets 50 ms apart.

    :meth:`update` takes the active fault keys (:data:`FAULT_CODES`) at ``now``
    and returns the frames due; occurrence counts rise by one each time a code
    becomes active (saturating at 126).
    """

    def __init__(self, source: int) -> None:
        self.source = source
        self.active: tuple[str, ...] = ()
        self.occurrences: dict[str, int] = {}
        self.last_sent: float | None = None
        self._queue: list[tuple[float, Frame]] = []
        self.dm1_sent = 0

    @property
    def pending(self) -> bool:
        """Faults active, or packets of a BAM still to send."""
        return bool(self.active) or bool(self._queue)

    def update(self, now: float, keys: Iterable[str]) -> list[Frame]:
        active = tuple(dict.fromkeys(keys))
        changed = active != self.active
        if changed:
            for k in active:
                if k not in self.active:
                    self.occurrences[k] = min(self.occurrences.get(k, 0) + 1, 126)
            self.active = active
        due_again = bool(active) and self.last_sent is not None and \
            now - self.last_sent >= DM1_PERIOD - 1e-9
        if changed or due_again:
            self._queue = []  # a newer DM1 replaces packets not yet sent
            codes = [_BY_KEY[k] for k in active]
            lamps = Lamps(red_stop=int(any(c.lamp == "stop" for c in codes)),
                          amber_warning=int(any(c.lamp == "warning" for c in codes)))
            frames = dm1_frames([Dtc(c.spn, c.fmi, self.occurrences[c.key]) for c in codes],
                                self.source, lamps)
            self._queue = [(now + (BAM_PACKET_GAP * k if k > 0 else 0.0), f)
                           for k, f in enumerate(frames)]
            self.last_sent = now
            self.dm1_sent += 1
        out = [f for t, f in self._queue if t <= now + 1e-9]
        if out:
            self._queue = self._queue[len(out):]
        return out


class J1939Node:
    """The network part of a bus node: its address claim, DM1 sender and monitor.

    Parameters
    ----------
    name : Name
    address : int
        Its source address (from the DBC: :func:`source_addresses`).

    Use: :meth:`start` once (frames to send), :meth:`accept` every received
    frame (True when it was a network frame, queued here), :meth:`poll` each
    cycle on the node's clock with its active fault keys (frames to send);
    stop the node when :attr:`lost`. ``received_dm1``: ``(t, source, Dtc)`` of
    the other nodes' DM1s.
    """

    def __init__(self, name: Name, address: int, *, request_on_start: bool = False) -> None:
        self.request_on_start = request_on_start
        """Follow the claim with a Request for Address Claimed (:meth:`start`)."""
        self.claim = AddressClaim(name, address)
        self.dm1 = Dm1Sender(address)
        self.monitor = NetworkMonitor()
        self.reassembler = BamReassembler()
        self.received_dm1: list[tuple[float, int, Dtc]] = []
        self._out: list[Frame] = []
        self._inbox: list[tuple[int, bytes]] = []
        self.frames_sent = 0
        self.frames_received = 0

    @property
    def lost(self) -> bool:
        return self.claim.lost

    @property
    def events(self) -> list[tuple[float, str]]:
        return sorted(self.claim.events + self.monitor.events)

    def start(self, now: float) -> list[Frame]:
        """The node's Address Claimed; with :attr:`request_on_start` (the controller node)
        then a Request for Address Claimed (from the null address, to all): every node
        holding an address answers with its claim, so a node claiming an address already
        held hears the holder twice (its defence and its answer). On CAN once would do; on
        a lossy transport (``udp_multicast`` drops datagrams when a socket falls behind) a
        lost defence would leave two controllers on one address."""
        frames = self.claim.start(now)
        if self.request_on_start:
            frames.append(request_frame(PGN_ADDRESS_CLAIMED, NULL_ADDRESS))
        return frames

    def accept(self, frame: Any) -> bool:
        """Take a received frame if it is a J1939 network frame (claim, request, DM1, TP);
        it is handled at the next :meth:`poll`, on the node's clock."""
        can_id = frame.arbitration_id
        pf = (can_id >> 16) & 0xFF
        if not frame.is_extended_id or not (pf in _NETWORK_PF or (pf == 0xFE and (
                can_id >> 8) & 0xFF == 0xCA)):
            return False
        self._inbox.append((can_id, bytes(frame.data)))
        return True

    def _handle(self, can_id: int, data: bytes, t: float) -> None:
        self.frames_received += 1
        _, pgn, dest, source = split_id(can_id)
        if pgn == PGN_ADDRESS_CLAIMED:
            self.monitor.on_claim(source, data, t)
            if source == self.claim.address:  # another node claims this node's address
                self.monitor.last_contention = t
        self._out += self.claim.on_frame(pgn, dest, source, data, t)
        done = self.reassembler.feed(can_id, data, t)
        if done is not None and done[0] == PGN_DM1:
            payload = done[2]
        elif pgn == PGN_DM1 and 6 <= len(data) <= 8:
            payload = data
        else:
            return
        for d in decode_dm1(payload)[1]:
            self.received_dm1.append((t, source, d))

    def poll(self, now: float, fault_keys: Sequence[str] = ()) -> list[Frame]:
        """Handle the frames taken since the last poll; the frames to send now: answers to
        them, then DM1 (once lost: only Cannot Claim)."""
        if self._inbox:
            inbox, self._inbox = self._inbox, []
            for can_id, data in inbox:
                self._handle(can_id, data, now)
        self.claim.update(now)
        m = self.monitor.last_contention
        if (not self._out and not fault_keys and not self.dm1.pending
                and (m is None or now - m > CONTENTION_HOLD)):
            return _NOTHING  # the usual cycle: nothing to send, nothing allocated
        out, self._out = self._out, []
        if not self.claim.may_transmit():
            out = [f for f in out if f.can_id & 0xFF == NULL_ADDRESS]  # Cannot Claim only
        elif self.claim.holding:
            pass  # claim answers only: DM1 waits for the end of the hold-off
        else:
            keys = list(fault_keys)
            if m is not None and now - m <= CONTENTION_HOLD:
                keys.append("address_contended")
            out += self.dm1.update(now, keys)
        self.frames_sent += len(out)
        return out

def source_addresses(db: Any) -> dict[str, int]:
    """Node name -> source address, read from a cantools database's frame identifiers."""
    out: dict[str, int] = {}
    for m in db.messages:
        for s in m.senders:
            out.setdefault(s, m.frame_id & 0xFF)
    return out


def decode_dm1_frames(messages: Iterable[Any]) -> list[tuple[float, int, int, int, int]]:
    """Every DTC of the DM1s in ``messages`` (``can.Message``-like: arbitration_id, data,
    timestamp), single-frame or BAM: ``(t, source, spn, fmi, oc)`` in order; a "no active
    faults" DM1 gives one row with spn, fmi, oc = 0. Other frames are skipped."""
    out: list[tuple[float, int, int, int, int]] = []
    bam = BamReassembler()
    for msg in messages:
        if not getattr(msg, "is_extended_id", True):
            continue
        can_id = msg.arbitration_id
        data = bytes(msg.data)
        t = float(msg.timestamp)
        _, pgn, _, source = split_id(can_id)
        done = bam.feed(can_id, data, t)
        if done is not None and done[0] == PGN_DM1:
            payload = done[2]
        elif pgn == PGN_DM1 and 6 <= len(data) <= 8:
            payload = data
        else:
            continue
        try:
            dtcs = decode_dm1(payload)[1]
        except ValueError:
            continue
        if dtcs:
            out += [(t, source, d.spn, d.fmi, d.oc) for d in dtcs]
        else:
            out.append((t, source, 0, 0, 0))
    return out


def fault_code_table() -> str:
    """The fault table of docs/hardware.md (markdown), made from :data:`FAULT_CODES`."""
    rows = ["| key | SPN | FMI | sent by | lamp | what |", "|---|---|---|---|---|---|"]
    rows += [f"| `{c.key}` | {c.spn} | {c.fmi} ({fmi_name(c.fmi)}) | {c.sender} | {c.lamp} | "
             f"{c.description} |" for c in FAULT_CODES]
    return "\n".join(rows)
