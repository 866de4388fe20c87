"""The controller side of the bus: :class:`CanHardware`, a hardware interface over python-can.

:func:`open_bus` opens any python-can interface and channel (``virtual``,
``socketcan`` ``can0``, ...), turning an unknown interface or a channel that
cannot be opened into one :class:`~quadcrawler.errors.InputError`.

:class:`ControllerEndpoint` holds everything the controller side knows of the
bus without touching it (so a replay can feed it recorded frames): it
decodes feedback and operator frames, checks their checksums and alive
counters, tracks the freshness of every message in controller cycles, unwraps
the sprocket angles (sent wrapped to [0, 2 pi): the estimator differences
them), builds the :class:`BusFeedback` (the
:class:`~quadcrawler.sensors.SensorFrame` the estimator reads, with
the ECU's state and what is wrong beside it), and encodes an
:class:`~quadcrawler.hardware.interface.ActuatorCommand` into the two
command frames. :class:`CanHardware` puts it on a bus.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import InputError
from .codec import PGN_SA_MASK, AliveMonitor, FrameCodec, PackedCodec
from .dbc import COMMAND_MESSAGES, ECU_STATES, FEEDBACK_MESSAGES, crc8_j1850
from .interface import ActuatorCommand, HardwareInterface, SensorFrame, empty_frame
from .j1939 import DEFAULT_NAMES, J1939Node, source_addresses

if TYPE_CHECKING:  # annotations only: python-can and cantools load when a bus is used
    import can
    from cantools.database.can import Database

__all__ = ["BusFeedback", "CanHardware", "ControllerEndpoint", "OperatorInput", "open_bus"]

_BURST_END = "ECU_STATUS"
_CHANNEL_MESSAGES = (("ImuValid", ("IMU_GYRO", "IMU_ACCEL")), ("HipValid", ("HIP_ENC",)),
                     ("StrokeValid", ("STROKE",)), ("SprocketValid", ("SPROCKET_ENC",)),
                     ("PressureValid", ("PRESSURE_CAP", "PRESSURE_ROD")),
                     ("DriveValid", ("DRIVE_TORQUE",)))
"""Per channel of :data:`~quadcrawler.sensors.CHANNELS`: its ``ECU_STATUS`` flag and
the feedback messages that carry it."""
_ESSENTIAL = (0, 1, 3)
"""Channels the estimate rests on (IMU, hip, sprocket): without one the node stops."""


def open_bus(interface: str, channel: str, **config: Any) -> can.BusABC:
    """Open a python-can bus; bad interface or channel -> :class:`InputError`.

    Parameters
    ----------
    interface : str
        A python-can interface name (``"virtual"``, ``"socketcan"``, ...).
    channel : str
        Its channel (``"can0"``; for ``virtual`` any name: the nodes given
        the same name share a bus).
    **config
        Passed to ``can.Bus`` (``bitrate``, ...).
    """
    import can

    if interface not in can.interfaces.VALID_INTERFACES:
        from ..errors import did_you_mean

        raise InputError("unknown CAN interface" + did_you_mean(interface,
                                                                can.interfaces.VALID_INTERFACES),
                         file="<argument>", key="--bus", value=interface)
    try:
        bus = can.Bus(interface=interface, channel=channel, **config)
        return _without_echo(bus) if interface in ECHOING_INTERFACES else bus
    except can.exceptions.CanInterfaceNotImplementedError as exc:
        raise InputError(f"CAN interface not available here: {' '.join(str(exc).split())}",
                         file="<argument>", key="--bus", value=interface) from None
    except (can.CanError, OSError, ValueError, TypeError) as exc:
        raise InputError(f"cannot open CAN channel on interface {interface!r}: "
                         f"{' '.join(str(exc).split())}", file="<argument>", key="--channel",
                         value=channel) from None


ECHOING_INTERFACES = ("udp_multicast",)
"""python-can interfaces whose bus objects receive their own frames back (the multicast
group's loopback: python-can does not filter them); :func:`open_bus` wraps them so that a
node sees, as on CAN, only the other nodes' frames."""


def _without_echo(bus: can.BusABC) -> can.BusABC:
    """``bus`` behind ``EchoFilter`` (built here: python-can loads only with a bus)."""
    import can

    class EchoFilter(can.BusABC):
        """A bus that drops its own frames coming back: each frame sent is counted by its
        identifier and bytes, and as many received frames equal to it are dropped. (A
        frame of another node equal to one sent here, identifier and source address
        included, is indistinguishable from the echo: the count keeps the number of the
        others' frames right.)"""

        def __init__(self, inner: can.BusABC) -> None:
            self._inner = inner
            self._sent: dict[tuple[int, bytes], int] = {}
            self._lock = threading.Lock()
            super().__init__(channel=getattr(inner, "channel_info", None))
            self.channel_info = getattr(inner, "channel_info", "")

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            key = (msg.arbitration_id, bytes(msg.data))
            with self._lock:
                self._sent[key] = self._sent.get(key, 0) + 1
            try:
                self._inner.send(msg, timeout)
            except BaseException:
                with self._lock:
                    self._sent[key] -= 1
                raise

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            deadline = None if timeout is None else time.monotonic() + timeout
            while True:
                left = None if deadline is None else max(0.0, deadline - time.monotonic())
                msg = self._inner.recv(left)
                if msg is None:
                    return None, False
                key = (msg.arbitration_id, bytes(msg.data))
                with self._lock:
                    n = self._sent.get(key, 0)
                    if n:
                        if n == 1:
                            del self._sent[key]
                        else:
                            self._sent[key] = n - 1
                        continue  # our own frame, back from the group
                return msg, False

        def fileno(self) -> int:
            return self._inner.fileno()

        def shutdown(self) -> None:
            try:
                self._inner.shutdown()
            finally:
                super().shutdown()

    return EchoFilter(bus)


@dataclass(frozen=True)
class OperatorInput:
    """The operator's command: wanted ``vx`` (m/s) and ``wz`` (rad/s) in {B}, deadman, freshness."""

    forward_speed: float = 0.0
    yaw_rate: float = 0.0
    deadman: bool = False
    fresh: bool = False


@dataclass(frozen=True, eq=False)
class BusFeedback:
    """The latest feedback of the bus: the sensor frame, the ECU's state, what is wrong.

    Attributes
    ----------
    frame : SensorFrame
        The readings (:class:`quadcrawler.sensors.SensorFrame`; ``t`` the
        ECU's clock, ``beta`` unwrapped). A channel is valid when the ECU flags
        it valid and each of its messages was received and is fresh.
    ecu_state : str
        ``ECU_STATUS.EcuState`` (``"RUN"``, ``"SAFE_CMD_TIMEOUT"``, ...), or
        ``"NO_FEEDBACK"`` before the first ``ECU_STATUS``.
    flags : tuple of str
        What is wrong (``"hip_enc_stale"``, ``"imu_invalid"``, ``"stroke_missing"``, ...).
    tilt : ndarray, shape (2,), rad, or None
        The inclinometer's roll and pitch (the J1939 SSI2 message, :data:`~quadcrawler.
        hardware.dbc.SSI2_SIGNALS`) in the project's convention (positive roll lifts the
        left side, positive pitch lowers the nose: SSI2's SAE J670 pitch with its sign
        turned); None when no SSI2 frame came fresh within the endpoint's
        ``stale_cycles``, or either of its figures of merit is not 0 (fully functional).
    """

    frame: SensorFrame
    ecu_state: str
    flags: tuple[str, ...]
    tilt: np.ndarray | None = None

    @property
    def usable(self) -> bool:
        """An ``ECU_STATUS`` came and the IMU, hip and sprocket channels are valid."""
        return self.ecu_state != "NO_FEEDBACK" and all(self.frame.valid[c] for c in _ESSENTIAL)


class ControllerEndpoint:
    """What the controller side knows of the bus, fed one frame at a time (no bus inside).

    Two paths, the same answers: the packed one (default) unpacks each frame by hand
    (:class:`~quadcrawler.hardware.codec.PackedCodec`) into lists allocated once and
    fills one :class:`SensorFrame`'s arrays in place; the reference one
    (``reference=True``, and any database whose frames the packed codec does not cover)
    decodes with cantools (:meth:`FrameCodec.decode`) into dicts and builds a new frame
    per call. The tests feed recorded frame sequences to both and compare.

    Parameters
    ----------
    db : cantools database, optional
        Default: the shipped DBC.
    stale_cycles : int
        A message not received fresh for this many controller cycles is stale.
    reference : bool
        Use the plain cantools path.

    Notes
    -----
    On the packed path :meth:`feedback` returns the same :class:`BusFeedback` and
    :class:`SensorFrame` objects while nothing but the readings changed: the frame's
    (read-only) arrays and its ``t`` are overwritten by the next call. Copy to keep.
    """

    def __init__(self, db: Database | None = None, stale_cycles: int = 10,
                 reference: bool = False) -> None:
        self.codec = FrameCodec(db)
        self.alive = AliveMonitor()
        self.stale_cycles = stale_cycles
        self.values: dict[str, dict[str, float]] = {}
        """The reference path's decoded values per message (empty on the packed path)."""
        self.fresh_cycle: dict[str, int] = {}
        self.checksum_in_row: dict[str, int] = {}
        self.cycle = 0
        self.frames_received = 0
        self.checksum_errors = 0
        self.unknown_frames = 0
        self._beta_raw: Any = None
        self.beta = np.zeros(4)
        """Unwrapped sprocket angles, rad (continuous from the first ``SPROCKET_ENC``)."""
        self._command_ids = {self.codec.frame_ids[n] & PGN_SA_MASK
                             for n in ("VALVE_CMD", "DRIVE_CMD")}
        self.ssi2_frames = 0
        """SSI2 frames taken (the inclinometer's; counted in ``frames_received`` too)."""
        self.network: J1939Node | None = None
        """The node's J1939 part (set by :class:`CanHardware`): takes the network frames."""
        pc = PackedCodec(self.codec.db)
        self._packed = pc
        self.reference = reference or not all(
            pc.supports(n) for n in (*FEEDBACK_MESSAGES, "OPERATOR_CMD", *COMMAND_MESSAGES))
        self._setup_packed(pc)

    def _setup_packed(self, pc: PackedCodec) -> None:
        """Buffers, signal positions and the reusable frame of the packed path."""
        idx = {name: i for i, name in enumerate(pc.names)}
        self._raw = [[0.0] * len(names) for names in pc.signal_names]
        self._have = [False] * len(pc.names)

        def pos(msg: str, signals: list[str]) -> tuple[int, tuple[int, ...]]:
            names = pc.signal_names[idx[msg]]
            return idx[msg], tuple(names.index(s) for s in signals if s in names)

        xyz, legs = "XYZ", range(1, 5)
        self._i_status, p_status = pos("ECU_STATUS", ["EcuTime", "EcuState"] + [
            f for f, _ in _CHANNEL_MESSAGES])
        self._p_status = p_status
        self._i_sprocket, self._p_sprocket = pos("SPROCKET_ENC", [f"Sprocket{i}" for i in legs])
        self._i_operator, self._p_operator = pos("OPERATOR_CMD",
                                                 ["ForwardSpeed", "YawRate", "Deadman"])
        self._i_feedback = tuple(idx[n] for n in FEEDBACK_MESSAGES)
        self._channel_msgs = tuple(tuple(idx[n] for n in names) for _, names in _CHANNEL_MESSAGES)
        self._gyro, self._accel = np.zeros(3), np.zeros(3)
        self._alpha, self._stroke, self._beta_out = np.zeros(4), np.zeros(4), np.zeros(4)
        self._drive = np.zeros(4)
        self._pressure = np.zeros((4, 2))
        flat = self._pressure.reshape(-1)
        # (message index, signal positions, target array): the frame's arrays filled in place
        self._fills = tuple((i, p, out) for (i, p), out in (
            (pos("IMU_GYRO", [f"Gyro{a}" for a in xyz]), self._gyro),
            (pos("IMU_ACCEL", [f"Accel{a}" for a in xyz]), self._accel),
            (pos("HIP_ENC", [f"Hip{i}" for i in legs]), self._alpha),
            (pos("STROKE", [f"Stroke{i}" for i in legs]), self._stroke),
            (pos("DRIVE_TORQUE", [f"DriveTorque{i}" for i in legs]), self._drive)))
        self._pressure_fills = (pos("PRESSURE_CAP", [f"PCap{i}" for i in legs]),
                                pos("PRESSURE_ROD", [f"PRod{i}" for i in legs]))
        self._pressure_flat = flat

        def readonly(a: np.ndarray) -> np.ndarray:
            v = a.view()
            v.flags.writeable = False
            return v

        self._frame = SensorFrame(0.0, readonly(self._gyro), readonly(self._accel),
                                  readonly(self._alpha), readonly(self._stroke),
                                  readonly(self._beta_out), readonly(self._pressure),
                                  (False,) * 6, readonly(self._drive))
        self._feedback: BusFeedback | None = None
        self._no_feedback = BusFeedback(empty_frame(), "NO_FEEDBACK", ("no_feedback",))
        self._operator = OperatorInput()
        self._i_valve, self._i_drive = idx["VALVE_CMD"], idx["DRIVE_CMD"]
        valve = pc.signal_names[self._i_valve]
        self._valve_vals = [0.0] * len(valve)
        self._p_valve = tuple(valve.index(f"Spool{i}") for i in legs)
        self._p_safe = valve.index("SafeStop")
        drive = pc.signal_names[self._i_drive]
        self._drive_vals = [0.0] * len(drive)
        self._p_drive = tuple(drive.index(f"Drive{i}") for i in legs)
        self._i_ssi2 = idx.get("SSI2")
        if self._i_ssi2 is not None:
            self._p_ssi2 = pos("SSI2", list(_SSI2_FIELDS))[1]
        self._tilt = np.zeros(2)
        self._tilt_out = readonly(self._tilt)

    def is_command(self, frame: can.Message) -> bool:
        """Whether ``frame`` is one of the controller's own command frames (by PGN and SA)."""
        return frame.arbitration_id & PGN_SA_MASK in self._command_ids

    def accept(self, frame: can.Message) -> bool:
        """Take one received frame; True when it ends a feedback cycle (a fresh ``ECU_STATUS``)."""
        if self.reference:
            return self._accept_reference(frame)
        pc = self._packed
        key = frame.arbitration_id & PGN_SA_MASK
        i = pc.index.get(key) if frame.is_extended_id else None
        if i is None and self.network is not None and self.network.accept(frame):
            return False  # a J1939 network frame, for the node's network part (not counted)
        self.frames_received += 1
        if i is None:
            self.unknown_frames += 1
            return False
        if key in self._command_ids:
            return False
        name = pc.names[i]
        data = frame.data
        if not pc.checked[i]:  # a standard J1939 message (SSI2): no counter, no CRC
            if len(data) == 8:
                pc.decode_into(i, data, self._raw[i])
                self._have[i] = True
                self.fresh_cycle[name] = self.cycle
                self.ssi2_frames += 1
            return False
        if len(data) != 8 or crc8_j1850(data[:7]) != data[7]:
            self.checksum_errors += 1
            self.checksum_in_row[name] = self.checksum_in_row.get(name, 0) + 1
            return False
        self.checksum_in_row[name] = 0
        if self.alive.check(name, pc.counter(i, data)) == "repeat":
            return False
        raw = self._raw[i]
        pc.decode_into(i, data, raw)
        self._have[i] = True
        self.fresh_cycle[name] = self.cycle
        if i == self._i_sprocket:
            p = self._p_sprocket
            self._unwrap_packed([raw[p[0]], raw[p[1]], raw[p[2]], raw[p[3]]])
        return i == self._i_status

    def _accept_reference(self, frame: can.Message) -> bool:
        d = self.codec.decode(frame)
        if d.status == "unknown" and self.network is not None and self.network.accept(frame):
            return False  # a J1939 network frame, for the node's network part (not counted)
        self.frames_received += 1
        if d.status == "unknown" or frame.arbitration_id & PGN_SA_MASK in self._command_ids:
            self.unknown_frames += d.status == "unknown"
            return False
        if d.status == "checksum":
            self.checksum_errors += 1
            self.checksum_in_row[d.name] = self.checksum_in_row.get(d.name, 0) + 1
            return False
        if not self.codec.checked[d.name]:  # a standard J1939 message (SSI2)
            self.values[d.name] = d.values
            self.fresh_cycle[d.name] = self.cycle
            self.ssi2_frames += 1
            return False
        self.checksum_in_row[d.name] = 0
        if self.alive.check(d.name, d.counter) == "repeat":
            return False
        self.values[d.name] = d.values
        self.fresh_cycle[d.name] = self.cycle
        if d.name == "SPROCKET_ENC":
            self._unwrap(d.values)
        return d.name == _BURST_END

    def _unwrap(self, values: dict[str, float]) -> None:
        """Sprocket angles sent wrapped to [0, 2 pi): add each change taken in (-pi, pi]
        (a sprocket turns far less than half a turn per frame)."""
        raw = np.array([values[f"Sprocket{i}"] for i in range(1, 5)])
        if self._beta_raw is None:
            self.beta = raw.copy()
        else:
            step = raw - self._beta_raw
            self.beta = self.beta + (step - 2.0 * math.pi * np.round(step / (2.0 * math.pi)))
        self._beta_raw = raw

    def _unwrap_packed(self, raw: list[float]) -> None:
        """:meth:`_unwrap` in place, leg by leg (the same operations, so the same floats)."""
        beta, prev = self.beta, self._beta_raw
        if prev is None:
            self._beta_raw = list(raw)
            beta[:] = raw
            return
        for k in range(4):
            step = raw[k] - prev[k]
            beta[k] = beta[k] + (step - _TWO_PI * round(step / _TWO_PI))
            prev[k] = raw[k]

    def end_cycle(self) -> None:
        """Mark the end of one controller cycle (freshness is counted in cycles)."""
        self.cycle += 1

    def stale(self) -> list[str]:
        """Feedback messages not received fresh within ``stale_cycles`` cycles."""
        return [n for n in FEEDBACK_MESSAGES
                if self.cycle - self.fresh_cycle.get(n, -10**9) > self.stale_cycles]

    def any_stale(self) -> bool:
        """Whether :meth:`stale` is not empty (without building the list)."""
        limit = self.cycle - self.stale_cycles
        fresh = self.fresh_cycle
        for n in FEEDBACK_MESSAGES:
            if fresh.get(n, -10**9) < limit:
                return True
        return False

    def feedback(self) -> BusFeedback:
        """The latest feedback (held values where a frame was lost; see :class:`BusFeedback`)."""
        if self.reference:
            return self._feedback_reference()
        if not self._have[self._i_status]:
            return self._no_feedback
        raw, have = self._raw, self._have
        for i, p, out in self._fills:
            r = raw[i]
            if have[i]:
                for k in range(len(p)):
                    out[k] = r[p[k]]
            else:
                out[:] = 0.0
        flat = self._pressure_flat
        for col, (i, p) in enumerate(self._pressure_fills):
            r = raw[i]
            for k in range(4):
                flat[2 * k + col] = r[p[k]] if have[i] else 0.0
        self._beta_out[:] = self.beta
        status = raw[self._i_status]
        ps = self._p_status
        # stale: not received fresh within stale_cycles (a message never received is too)
        limit = self.cycle - self.stale_cycles
        fresh = self.fresh_cycle
        ok = True
        for n in FEEDBACK_MESSAGES:
            if fresh.get(n, -10**9) < limit:
                ok = False
                break
        if ok:
            for c in range(6):
                if status[ps[2 + c]] < 0.5:
                    ok = False
                    break
        frame = self._frame
        object.__setattr__(frame, "t", float(status[ps[0]]))
        if ok:
            valid, flags = _ALL_VALID, ()
        else:
            valid, flags = self._validity(status)
        if frame.valid is not valid:
            object.__setattr__(frame, "valid", valid)
        state = ECU_STATES.get(int(status[ps[1]]), "?")
        tilt = None
        j = self._i_ssi2
        if j is not None and have[j] and fresh["SSI2"] >= limit:
            r, p = raw[j], self._p_ssi2
            if r[p[2]] == 0 and r[p[3]] == 0:  # both figures of merit: fully functional
                self._tilt[0] = math.radians(r[p[1]])
                self._tilt[1] = -math.radians(r[p[0]])
                tilt = self._tilt_out
        fb = self._feedback
        if fb is None or fb.ecu_state != state or fb.flags != flags or fb.tilt is not tilt:
            fb = self._feedback = BusFeedback(frame, state, flags, tilt)
        return fb

    def _validity(self, status: list[float]) -> tuple[tuple[bool, ...], tuple[str, ...]]:
        """Per-channel validity and the flags, when something is stale, missing or invalid."""
        ps, have = self._p_status, self._have
        names = FEEDBACK_MESSAGES
        stale = {n for n in names if self.cycle - self.fresh_cycle.get(n, -10**9)
                 > self.stale_cycles}
        missing = [n for n, i in zip(names, self._i_feedback, strict=True) if not have[i]]
        flags = tuple(f"{n.lower()}_stale" for n in names if n in stale)
        flags += tuple(f"{flag[:-5].lower()}_invalid" for c, (flag, _) in
                       enumerate(_CHANNEL_MESSAGES) if status[ps[2 + c]] < 0.5)
        flags += tuple(f"{n.lower()}_missing" for n in missing)
        valid = tuple(status[ps[2 + c]] >= 0.5 and not any(
            n in stale or not have[i]
            for n, i in zip(msg_names, self._channel_msgs[c], strict=True))
            for c, (_, msg_names) in enumerate(_CHANNEL_MESSAGES))
        return valid, flags

    def _feedback_reference(self) -> BusFeedback:
        v = self.values
        if _BURST_END not in v:
            return BusFeedback(empty_frame(), "NO_FEEDBACK", ("no_feedback",))

        def four(name: str, prefix: str) -> list[float]:
            m = v.get(name)
            return [m[f"{prefix}{i}"] for i in range(1, 5)] if m else [0.0] * 4

        def three(name: str, prefix: str) -> list[float]:
            m = v.get(name)
            return [m[f"{prefix}{a}"] for a in "XYZ"] if m else [0.0] * 3

        status = v[_BURST_END]
        stale = set(self.stale())
        missing = [n for n in FEEDBACK_MESSAGES if n not in v]
        flags = tuple(f"{n.lower()}_stale" for n in FEEDBACK_MESSAGES if n in stale)
        flags += tuple(f"{flag[:-5].lower()}_invalid" for flag, _ in _CHANNEL_MESSAGES
                       if status[flag] < 0.5)
        flags += tuple(f"{n.lower()}_missing" for n in missing)
        valid = tuple(status[flag] >= 0.5 and not any(n in stale or n not in v for n in names)
                      for flag, names in _CHANNEL_MESSAGES)
        pressure = np.column_stack([four("PRESSURE_CAP", "PCap"), four("PRESSURE_ROD", "PRod")])
        frame = SensorFrame(float(status["EcuTime"]), np.array(three("IMU_GYRO", "Gyro")),
                            np.array(three("IMU_ACCEL", "Accel")),
                            np.array(four("HIP_ENC", "Hip")), np.array(four("STROKE", "Stroke")),
                            self.beta.copy(), pressure, valid,  # type: ignore[arg-type]
                            np.array(four("DRIVE_TORQUE", "DriveTorque")))
        tilt = None
        m = v.get("SSI2")
        if m is not None and self.cycle - self.fresh_cycle["SSI2"] <= self.stale_cycles \
                and m[_SSI2_FIELDS[2]] == 0 and m[_SSI2_FIELDS[3]] == 0:
            tilt = np.array([math.radians(m[_SSI2_FIELDS[1]]),
                             -math.radians(m[_SSI2_FIELDS[0]])])
        return BusFeedback(frame, ECU_STATES.get(int(status["EcuState"]), "?"), flags, tilt)

    def sensor_frame(self) -> SensorFrame:
        """The latest feedback's :class:`SensorFrame` (:meth:`feedback` ``.frame``)."""
        return self.feedback().frame

    def operator(self) -> OperatorInput:
        """The latest operator command; not fresh when older than ``stale_cycles``."""
        if self.reference:
            m = self.values.get("OPERATOR_CMD")
            if m is None:
                return OperatorInput()
            fresh = self.cycle - self.fresh_cycle["OPERATOR_CMD"] <= self.stale_cycles
            return OperatorInput(m["ForwardSpeed"], m["YawRate"], m["Deadman"] >= 0.5, fresh)
        i = self._i_operator
        if not self._have[i]:
            return _NO_OPERATOR
        r, p = self._raw[i], self._p_operator
        fresh = self.cycle - self.fresh_cycle["OPERATOR_CMD"] <= self.stale_cycles
        op = self._operator
        vx, wz, deadman = r[p[0]], r[p[1]], r[p[2]] >= 0.5
        if (op.forward_speed != vx or op.yaw_rate != wz or op.deadman != deadman
                or op.fresh != fresh):
            op = self._operator = OperatorInput(vx, wz, deadman, fresh)
        return op

    def encode(self, command: ActuatorCommand) -> list[can.Message]:
        """The two command frames (``VALVE_CMD``, ``DRIVE_CMD``) of ``command``."""
        spool = command.spool_percent.tolist()
        drive = command.drive_rad_s.tolist()
        if self.reference:
            valve = {f"Spool{i + 1}": spool[i] for i in range(4)}
            valve["SafeStop"] = 1.0 if command.safe else 0.0
            return [self.codec.encode("VALVE_CMD", valve),
                    self.codec.encode("DRIVE_CMD",
                                      {f"Drive{i + 1}": drive[i] for i in range(4)})]
        vv, dv = self._valve_vals, self._drive_vals
        pv, pd = self._p_valve, self._p_drive
        for k in range(4):
            vv[pv[k]] = spool[k]
            dv[pd[k]] = drive[k]
        vv[self._p_safe] = 1.0 if command.safe else 0.0
        pc = self._packed
        return [pc.encode(self._i_valve, vv), pc.encode(self._i_drive, dv)]


_TWO_PI = 2.0 * math.pi
_SSI2_FIELDS = ("PitchAngleExtRange", "RollAngleExtRange", "PitchFigureOfMerit",
                "RollFigureOfMerit")
_ALL_VALID = (True,) * 6
_NO_OPERATOR = OperatorInput()


class CanHardware(HardwareInterface):
    """The machine as the controller sees it over CAN (python-can bus + endpoint).

    Parameters
    ----------
    bus : can.BusABC
        From :func:`open_bus`.
    endpoint : ControllerEndpoint, optional
    j1939 : bool
        Give the node its J1939 part (:class:`~quadcrawler.hardware.j1939.J1939Node`,
        NAME ``DEFAULT_NAMES["CONTROLLER"]`` or ``name``, the DBC's controller
        address): :func:`~quadcrawler.hardware.node.run_controller` claims the
        address and broadcasts DM1 through :meth:`serve_network`.

    Notes
    -----
    **The J1939-81 hold-off.** Once the claim is started, :meth:`write` sends nothing
    while the claim holds the node back (:attr:`~quadcrawler.hardware.j1939.AddressClaim.
    holding`: an address in 128-247, the controller's 0x80, for the 250 ms after its
    Address Claimed, and for good once the claim is lost); those cycles are counted in
    :attr:`cycles_held`. The node runs them all the same (the estimator warms up on the
    feedback; :meth:`~quadcrawler.hardware.node.ControllerNode.cycle` asks no command of
    the controller while held).
    """

    def __init__(self, bus: can.BusABC, endpoint: ControllerEndpoint | None = None,
                 j1939: bool = True, name=None) -> None:
        self.bus = bus
        self.endpoint = endpoint or ControllerEndpoint()
        self.network = (J1939Node(name or DEFAULT_NAMES["CONTROLLER"],
                                  source_addresses(self.endpoint.codec.db)["CONTROLLER"],
                                  request_on_start=True)
                        if j1939 else None)
        self.endpoint.network = self.network
        import can

        self._can_error = can.CanError
        self.frames_sent = 0
        self.feedback_stamp = 0.0
        """Bus timestamp (s, ``time.time`` scale) of the last frame that ended a feedback cycle:
        the send time on ``virtual``, the kernel's receive time on ``socketcan``."""
        self._decoding = 0.0
        self.decode_s = 0.0
        """Wall time (s) the endpoint spent taking the last feedback cycle's frames (their
        checks and decoding, not the waits for them)."""
        self.encode_s = 0.0
        """Wall time (s) of the last :meth:`write`'s encoding."""
        self.send_s = 0.0
        """Wall time (s) of the last :meth:`write`'s sends (python-can's)."""
        self.cycles_held = 0
        """Cycles whose command frames the J1939 hold-off kept off the bus."""

    def wait_feedback(self, deadline: float) -> float | None:
        """Take frames until a feedback cycle ends or the monotonic ``deadline`` (s) passes.

        Returns
        -------
        float or None
            Monotonic time (s) the cycle's last frame was taken, or None at the deadline.
        """
        clock = time.perf_counter
        while True:
            remaining = deadline - time.monotonic()
            frame = self.bus.recv(timeout=max(remaining, 0.0))
            if frame is None:
                return None
            d0 = clock()
            done = self.endpoint.accept(frame)
            self._decoding += clock() - d0
            if done:
                self.feedback_stamp = frame.timestamp
                self.decode_s, self._decoding = self._decoding, 0.0
                return time.monotonic()

    def read(self) -> SensorFrame:
        return self.endpoint.sensor_frame()

    def serve_network(self, now: float, fault_keys: list[str], start: bool = False) -> bool:
        """Send the J1939 frames due at ``now`` (the claim with ``start``, answers, DM1);
        False once the address claim is lost. Outside the timed cycle; a bus failure here
        is left to the command path to report."""
        net = self.network
        if net is None:
            return True
        frames = net.start(now) if start else net.poll(now, fault_keys)
        try:
            for f in frames:
                self.bus.send(f.message())
        except self._can_error:
            pass
        return not net.lost

    def write(self, command: ActuatorCommand) -> None:
        """Encode and send the command frames (a bus failure raises ``can.CanError``);
        the encoding's and the sending's wall times in :attr:`encode_s`, :attr:`send_s`.
        Nothing is encoded or sent while the address claim holds the node back (the
        first frame sent carries alive counter 0)."""
        net = self.network
        if net is not None and net.claim.holding:
            self.cycles_held += 1
            self.encode_s = self.send_s = 0.0
            return
        clock = time.perf_counter
        e0 = clock()
        frames = self.endpoint.encode(command)
        e1 = clock()
        for frame in frames:
            self.bus.send(frame)
            self.frames_sent += 1
        self.encode_s, self.send_s = e1 - e0, clock() - e1
