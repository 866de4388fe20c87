"""The ECU emulator: the machine side of the bus, with its command watchdog.

Each cycle (10 ms) :meth:`EcuEmulator.cycle` takes every frame waiting on
its bus, decodes the command frames (``VALVE_CMD``, ``DRIVE_CMD``), runs the
watchdog, writes the commands to the plant it was given (any
:class:`~quadcrawler.hardware.interface.SimulatedHardware`), advances it one
period, and sends the eight feedback frames (``ECU_STATUS`` last).

Watchdog (states of ``ECU_STATUS.EcuState``, :data:`~quadcrawler.hardware.dbc.ECU_STATES`):

- ``SAFE_CMD_TIMEOUT``: the newest *fresh* frame of a command message
  (checksum good, alive counter advanced) is older than ``command_timeout``
  (200 ms), so a stopped alive counter also ends here;
- ``SAFE_ALIVE``: ``alive_limit`` (3) repeats in a row of a command counter;
- ``SAFE_CHECKSUM``: ``checksum_limit`` (3) bad frames in a row of one command message;
- ``SAFE_STOP_REQUEST``: the controller set ``VALVE_CMD.SafeStop``;
- ``SAFE_ADDRESS_LOST``: its J1939 address claim was lost (:mod:`~quadcrawler.hardware.j1939`);
  for good, and nothing is sent but Cannot Claim.

**Valve check** (:class:`ValveCheck`, J1939 code ``ecu_valve_stuck``): a leg whose
spool is held open beyond the deadband in one direction for
:data:`~quadcrawler.hardware.j1939.VALVE_STUCK_WINDOW` (0.3 s), long enough for
the valve model (the plant's valve parameters: flow from the spool, cylinder
speed from the chamber area) to predict at least
:data:`~quadcrawler.hardware.j1939.VALVE_STUCK_MIN_TRAVEL` (3 mm) of stroke, while
the stroke sensor moved less than
:data:`~quadcrawler.hardware.j1939.VALVE_STUCK_FRACTION` (20 %) of it in the commanded
direction (not at all, or the other way: a spool stuck closed or open), is stuck; it
clears when a later window sees the leg follow. It is reported (DM1), not acted on.

:class:`OperatorStation` is the scripted operator's node: its ``OPERATOR_CMD``
each cycle and its J1939 address claim (0x30 by default).

In every safe state the valves are closed (spool 0) and the drive commands
ramp from their last value to zero at ``track_deceleration`` (rad/s^2 of
sprocket rate). The safe state latches: it is left only after fresh
commands with ``SafeStop`` = 0 and every value zero for ``rearm_time``.
Before the first command the ECU is in ``INIT`` (valves closed, drives 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .codec import AliveMonitor, FrameCodec
from .dbc import ECU_STATES, MESSAGES
from .interface import ActuatorCommand, SimulatedHardware
from .j1939 import (
    DEFAULT_NAMES,
    VALVE_STUCK_FRACTION,
    VALVE_STUCK_MIN_TRAVEL,
    VALVE_STUCK_WINDOW,
    J1939Node,
    Name,
    ecu_fault_keys,
    source_addresses,
)

if TYPE_CHECKING:  # annotations only: python-can and cantools load when a bus is used
    import can
    from cantools.database.can import Database

__all__ = ["EcuEmulator", "EcuSettings", "FeedbackFault", "OperatorStation", "ValveCheck",
           "ssi2_values"]

_STATE_CODE = {v: k for k, v in ECU_STATES.items()}
_FEEDBACK = tuple(m for m in MESSAGES if m.sender == "ECU")
_SSI2 = next(m for m in MESSAGES if m.name == "SSI2")
_WITH_SSI2 = _FEEDBACK[:-1] + (_SSI2, _FEEDBACK[-1])  # SSI2 before ECU_STATUS


def ssi2_values(accel_b, imu_valid: bool) -> dict[str, float]:
    """The SSI2 signals (:data:`~quadcrawler.hardware.dbc.SSI2_SIGNALS`) an
    accelerometer-based inclinometer sends for the specific force ``accel_b`` (m/s^2, in
    {B}): the tilt of gravity, ``roll = atan2(f_y, f_z)``, ``pitch = atan2(-f_x,
    hypot(f_y, f_z))`` in the project's convention, sent in SAE J670's (pitch + nose
    up: the sign turned; roll + right side down: as is), in degrees; figures of merit 0
    (fully functional) or 2 (error) when the IMU is not valid; compensation 3 (not
    available); latency 0 (the tilt of the sample the same cycle sends)."""
    import math

    fx, fy, fz = (float(a) for a in accel_b)
    roll = math.atan2(fy, fz)
    pitch = math.atan2(-fx, math.hypot(fy, fz))
    fom = 0.0 if imu_valid else 2.0
    return {"PitchAngleExtRange": -math.degrees(pitch), "RollAngleExtRange": math.degrees(roll),
            "PitchCompensation": 3.0, "PitchFigureOfMerit": fom, "RollCompensation": 3.0,
            "RollFigureOfMerit": fom, "MeasurementLatency": 0.0}


@dataclass(frozen=True)
class EcuSettings:
    """ECU timing and watchdog settings (s, rad/s^2)."""

    period: float = 0.01
    command_timeout: float = 0.2
    alive_limit: int = 3
    checksum_limit: int = 3
    track_deceleration: float = 4.0
    rearm_time: float = 0.1


@dataclass(frozen=True)
class FeedbackFault:
    """A fault the ECU puts on its own feedback frames (for the tests).

    Attributes
    ----------
    kind : str
        ``"drop"`` (the frame is not sent), ``"duplicate"`` (sent twice),
        ``"corrupt"`` (one bit of byte 0 flipped after encoding, so the
        checksum fails), ``"delay"`` (every feedback frame of ``cycles``
        cycles held back by ``delay`` and then sent at once: a stall),
        ``"freeze_counter"`` (the frame of cycle ``cycle`` sent again in place
        of every later one: the sender's application stopped),
        ``"out_of_range"`` (the message's first signal sent at its DBC maximum, a
        good frame carrying a full-scale reading: the controller's guards reject it).
    cycle : int
        First ECU cycle affected.
    cycles : int
        Cycles affected (drop, duplicate, corrupt).
    message : str
        The feedback message affected (not for ``"delay"``).
    delay : float, s
    """

    kind: str
    cycle: int
    cycles: int = 1
    message: str = "HIP_ENC"
    delay: float = 0.05

    def active(self, k: int) -> bool:
        return self.cycle <= k < self.cycle + self.cycles


class ValveCheck:
    """The ECU's own view of its leg valves: a spool held open, a stroke that stays still.

    Parameters
    ----------
    valve : ValveParams
        The valves' deadband and flow (the plant's).
    hydraulics : HydraulicSystem
        The chamber areas.

    Attributes
    ----------
    stuck : list of bool
        Legs found stuck (cleared when a later window sees the leg follow).
    events : list of (float, str)
    """

    def __init__(self, valve, hydraulics) -> None:
        self.deadband = float(valve.deadband_percent)
        self.max_flow = float(valve.max_flow)
        self.cap = [float(x) for x in hydraulics.cap_area]
        self.rod = [float(x) for x in hydraulics.rod_area]
        self.stuck = [False] * 4
        self.events: list[tuple[float, str]] = []
        self._since: list[float | None] = [None] * 4
        self._sign = [0] * 4
        self._predicted = [0.0] * 4
        self._from = [0.0] * 4
        self._last: list[float] | None = None

    @property
    def any_stuck(self) -> bool:
        return any(self.stuck)

    def update(self, now: float, spool, dt: float, stroke, stroke_valid: bool) -> None:
        """One cycle: ``spool`` (%) applied over the last ``dt`` s, ``stroke`` (m) read after.

        ``spool`` is what the ECU applied (zero in a safe state, which restarts the watch)."""
        if not stroke_valid:
            self._last = None
            self._since = [None] * 4
            return
        x = [float(v) for v in stroke]
        last, self._last = self._last, x
        if last is None:
            return
        d = self.deadband
        for i in range(4):
            u = float(spool[i])
            sign = (u > d) - (u < -d)
            if sign == 0 or sign != self._sign[i] or self._since[i] is None:
                self._sign[i] = sign
                self._since[i] = None if sign == 0 else now - dt
                self._predicted[i] = 0.0
                self._from[i] = last[i]
                if sign == 0:
                    continue
            q = self.max_flow * (abs(u) - d) / (100.0 - d)
            self._predicted[i] += q / (self.cap[i] if sign > 0 else self.rod[i]) * dt
            since = self._since[i]
            if since is None or now - since < VALVE_STUCK_WINDOW - 1e-9:
                continue
            predicted, moved = self._predicted[i], self._sign[i] * (x[i] - self._from[i])
            if predicted >= VALVE_STUCK_MIN_TRAVEL:
                stuck = moved < VALVE_STUCK_FRACTION * predicted
                if stuck != self.stuck[i]:
                    self.stuck[i] = stuck
                    self.events.append((now, f"valve {i + 1} {'stuck' if stuck else 'follows'}"
                                        f": stroke {1e3 * moved:.1f} mm of {1e3 * predicted:.1f}"
                                        f" mm predicted over {now - since:.2f} s"))
            self._since[i], self._predicted[i], self._from[i] = now, 0.0, x[i]


class EcuEmulator:
    """The machine side: commands in, plant stepped, feedback out, over any python-can bus.

    Parameters
    ----------
    plant : SimulatedHardware
        The machine behind the ECU.
    bus : can.BusABC
        Its own bus object (python-can; ``virtual``, ``socketcan``, ...).
    settings : EcuSettings, optional
    fault : FeedbackFault, optional
    db : cantools database, optional
        Default: the shipped DBC.
    trace_cycles : int
        Cycles of the preallocated trace (``t``, ``state``, applied ``spool``
        and ``drive``).
    name : Name, optional
        Its J1939 NAME (default ``DEFAULT_NAMES["ECU"]``); its source address
        is the DBC's. It claims the address in its first cycle, broadcasts DM1
        while in a safe state or a device is invalid, and on a lost claim
        enters ``SAFE_ADDRESS_LOST`` (valves closed, tracks stopped, nothing
        sent but Cannot Claim). ``j1939=False``: none of this.
    valve_check : bool
        Run the :class:`ValveCheck` (a plant with ``valve`` and ``hydraulics``
        attributes; others: off) and report ``ecu_valve_stuck``.
    bus_attitude : str, optional
        ``"ssi2"``: also send the IMU's tilt as the J1939 slope-sensor message SSI2
        (:func:`ssi2_values`, from the inclinometer's source address, before
        ``ECU_STATUS`` in each feedback cycle), as the machine's inclinometer would;
        ``"off"``: not. Default: the plant's machine file (``plant.spec.bus_attitude``,
        ``[sensors] bus_attitude``), else off. A database without SSI2: not sent.

    Notes
    -----
    The SSI2 tilt is the accelerometer's, computed from the same sampled reading the
    ``IMU_ACCEL`` frame carries (its noise, bias and faults included, and the machine's
    own accelerations: an inclinometer cannot tell them from tilt), not from the
    plant's true attitude: the ECU emulator sees only what the sensors read.
    """

    def __init__(self, plant: SimulatedHardware, bus: can.BusABC,
                 settings: EcuSettings | None = None, fault: FeedbackFault | None = None,
                 db: Database | None = None, trace_cycles: int = 100_000,
                 name: Name | None = None, j1939: bool = True,
                 valve_check: bool = True, bus_attitude: str | None = None) -> None:
        import can

        self._can_error = can.CanError
        self.plant = plant
        self.bus = bus
        self.settings = settings or EcuSettings()
        self.fault = fault
        self.codec = FrameCodec(db)
        self.network = (J1939Node(name or DEFAULT_NAMES["ECU"],
                                  source_addresses(self.codec.db)["ECU"]) if j1939 else None)
        self._valid: tuple = ()
        if bus_attitude is None:
            bus_attitude = getattr(getattr(plant, "spec", None), "bus_attitude", "off")
        if bus_attitude not in ("off", "ssi2"):
            raise ValueError(f"bus_attitude must be 'off' or 'ssi2', got {bus_attitude!r}")
        self.ssi2 = bus_attitude == "ssi2" and "SSI2" in self.codec.frame_ids
        """Whether the SSI2 frames are sent."""
        self._feedback_specs = _WITH_SSI2 if self.ssi2 else _FEEDBACK
        valve, hyd = getattr(plant, "valve", None), getattr(plant, "hydraulics", None)
        self.valve_check = (ValveCheck(valve, hyd) if valve_check and valve is not None
                            and hyd is not None else None)
        self.alive = AliveMonitor()
        self.state = "INIT"
        self.k = 0
        self.time = 0.0
        self.spool = np.zeros(4)
        self.drive = np.zeros(4)
        self._cmd = {"VALVE_CMD": None, "DRIVE_CMD": None}
        self._fresh_at = {"VALVE_CMD": -np.inf, "DRIVE_CMD": -np.inf}
        self._checksum_in_row = {"VALVE_CMD": 0, "DRIVE_CMD": 0}
        self._zero_since: float | None = None
        self._held: list = []
        self._frozen: dict[str, object] = {}
        self.frames_sent = 0
        self.frames_received = 0
        self.checksum_errors = 0
        self.error: str | None = None
        self.safe_since: float | None = None
        self.last_command_at: float | None = None
        n = trace_cycles
        self.trace_t = np.full(n, np.nan)
        self.trace_state = np.zeros(n, dtype=np.int8)
        self.trace_spool = np.zeros((n, 4))
        self.trace_drive = np.zeros((n, 4))
        self.trace_rate = np.zeros((n, 4))

    # -- commands -------------------------------------------------------------------------
    def _receive(self, now: float) -> None:
        while True:
            frame = self.bus.recv(timeout=0.0)
            if frame is None:
                return
            if self.network is not None and self.network.accept(frame):
                continue
            d = self.codec.decode(frame)
            if d.name not in self._cmd:
                continue
            self.frames_received += 1
            if d.status == "checksum":
                self.checksum_errors += 1
                self._checksum_in_row[d.name] += 1
                continue
            self._checksum_in_row[d.name] = 0
            if self.alive.check(d.name, d.counter) != "repeat":
                self._cmd[d.name] = d.values
                self._fresh_at[d.name] = now
                self.last_command_at = now

    def _watchdog(self, now: float) -> None:
        s = self.settings
        valve, drive = self._cmd["VALVE_CMD"], self._cmd["DRIVE_CMD"]
        if self.state == "SAFE_ADDRESS_LOST":
            return  # for good: the address is another node's
        if valve is None or drive is None:
            return  # INIT until both command messages arrived
        age = now - min(self._fresh_at.values())
        reason = None
        if age > s.command_timeout:
            reason = "SAFE_CMD_TIMEOUT"
        elif max(self.alive.repeats_in_row.values(), default=0) >= s.alive_limit:
            reason = "SAFE_ALIVE"
        elif max(self._checksum_in_row.values()) >= s.checksum_limit:
            reason = "SAFE_CHECKSUM"
        elif valve["SafeStop"] >= 0.5:
            reason = "SAFE_STOP_REQUEST"
        if self.state in ("INIT", "RUN"):
            if reason is not None:
                self.state = reason
                self.safe_since = now
            else:
                self.state = "RUN"
            return
        # latched safe: re-arm only on fresh all-zero commands for rearm_time
        zero = (reason is None and all(abs(v) < 1e-9 for k, v in valve.items()
                                       if k.startswith("Spool"))
                and all(abs(v) < 1e-9 for k, v in drive.items() if k.startswith("Drive")))
        if not zero:
            self._zero_since = None
        elif self._zero_since is None:
            self._zero_since = now
        elif now - self._zero_since >= s.rearm_time:
            self.state = "RUN"
            self.safe_since = None
            self._zero_since = None

    def _apply(self) -> None:
        s = self.settings
        if self.state == "RUN":
            valve, drive = self._cmd["VALVE_CMD"], self._cmd["DRIVE_CMD"]
            self.spool = np.array([valve[f"Spool{i}"] for i in range(1, 5)])
            self.drive = np.array([drive[f"Drive{i}"] for i in range(1, 5)])
            return
        self.spool = np.zeros(4)
        step = s.track_deceleration * s.period
        self.drive = np.sign(self.drive) * np.maximum(np.abs(self.drive) - step, 0.0)

    # -- feedback -------------------------------------------------------------------------
    def _feedback_values(self) -> dict[str, dict[str, float]]:
        f = self.plant.read()  # a quadcrawler.sensors.SensorFrame
        v: dict[str, dict[str, float]] = {
            "IMU_GYRO": dict(zip(("GyroX", "GyroY", "GyroZ"), f.gyro_b.tolist(), strict=True)),
            "IMU_ACCEL": dict(zip(("AccelX", "AccelY", "AccelZ"), f.accel_b.tolist(), strict=True)),
        }
        beta = np.mod(np.asarray(f.beta, dtype=float), 2.0 * np.pi)  # the encoder wraps
        for name, prefix, arr in (("HIP_ENC", "Hip", f.alpha), ("STROKE", "Stroke", f.stroke),
                                  ("SPROCKET_ENC", "Sprocket", beta),
                                  ("PRESSURE_CAP", "PCap", f.pressure[:, 0]),
                                  ("PRESSURE_ROD", "PRod", f.pressure[:, 1]),
                                  ("DRIVE_TORQUE", "DriveTorque", f.drive_torque)):
            v[name] = {f"{prefix}{i + 1}": float(x) for i, x in enumerate(arr)}
        self._valid = tuple(f.valid)
        if self.valve_check is not None:
            self.valve_check.update(self.time + self.settings.period, self.spool,
                                    self.settings.period, f.stroke, bool(f.valid[2]))
        ok = [1.0 if x else 0.0 for x in f.valid]
        if self.ssi2:
            v["SSI2"] = ssi2_values(f.accel_b, bool(f.valid[0]))
        v["ECU_STATUS"] = {"EcuTime": self.time % 16777.0, "EcuState": _STATE_CODE[self.state],
                           "CmdChecksumErrors": min(self.checksum_errors, 255),
                           "ValvesClosed": float(not np.any(self.spool)),
                           "ImuValid": ok[0], "HipValid": ok[1], "StrokeValid": ok[2],
                           "SprocketValid": ok[3], "PressureValid": ok[4],
                           "DriveValid": ok[5] if len(ok) > 5 else 0.0}
        return v

    def _frames(self) -> list:
        values = self._feedback_values()
        fault = self.fault
        out = []
        for spec in self._feedback_specs:
            vals = values[spec.name]
            if fault is not None and fault.kind == "out_of_range" and \
                    spec.name == fault.message and fault.active(self.k):
                vals = dict(vals)
                first = next(iter(vals))
                sig = self.codec.db.get_message_by_name(spec.name).get_signal_by_name(first)
                vals[first] = float(sig.maximum)
            frame = self.codec.encode(spec.name, vals)
            if fault is not None and spec.name == fault.message:
                if fault.kind == "freeze_counter" and self.k >= fault.cycle:
                    frame = self._frozen.setdefault(spec.name, frame)
                elif fault.active(self.k):
                    if fault.kind == "drop":
                        continue
                    if fault.kind == "corrupt":
                        data = bytearray(frame.data)
                        data[0] ^= 0x01
                        frame.data = data
                    elif fault.kind == "duplicate":
                        out.append(frame)
            out.append(frame)
        return out

    def cycle(self, now: float) -> bool:
        """One ECU cycle at monotonic time ``now`` (s); False once the bus failed."""
        net = self.network
        try:
            if net is not None and self.k == 0:
                for f in net.start(now):
                    self.bus.send(f.message())
            self._receive(now)
            if net is not None and net.lost and self.state != "SAFE_ADDRESS_LOST":
                self.state = "SAFE_ADDRESS_LOST"
                self.safe_since = now
            self._watchdog(now)
            self._apply()
            self.plant.write(ActuatorCommand(self.spool, self.drive, self.state != "RUN"))
            self.plant.advance(self.settings.period)
            frames = self._frames()
            fault = self.fault
            if fault is not None and fault.kind == "delay":
                n_held = int(round(fault.delay / self.settings.period))
                if fault.cycle <= self.k < fault.cycle + n_held:
                    self._held.extend(frames)
                    frames = []
                elif self._held:
                    frames = self._held + frames
                    self._held = []
            if self.state == "SAFE_ADDRESS_LOST":
                frames = []  # no address: no feedback
            for frame in frames:
                self.bus.send(frame)
                self.frames_sent += 1
            if net is not None:  # after the feedback cycle: claim answers, DM1
                keys = ecu_fault_keys(self.state, self._valid)
                if self.valve_check is not None and self.valve_check.any_stuck:
                    keys.append("ecu_valve_stuck")
                for f in net.poll(now, keys):
                    self.bus.send(f.message())
        except self._can_error as exc:
            self.error = f"CAN bus error on the ECU side: {' '.join(str(exc).split())}"
            self.state = "SAFE_CMD_TIMEOUT"
            return False
        j = self.k
        if j < self.trace_t.size:
            self.trace_t[j] = now
            self.trace_state[j] = _STATE_CODE[self.state]
            self.trace_spool[j] = self.spool
            self.trace_drive[j] = self.drive
            self.trace_rate[j] = getattr(self.plant, "beta_rate", np.full(4, np.nan))
        self.k += 1
        self.time += self.settings.period
        return True


class OperatorStation:
    """The scripted operator's node: ``OPERATOR_CMD`` each cycle, its J1939 address claim.

    Parameters
    ----------
    operator : object
        ``operator.values(t) -> dict`` of the ``OPERATOR_CMD`` signals (a
        :class:`~quadcrawler.hardware.node.ScriptedOperator`).
    bus : can.BusABC
        Its own bus object; every frame waiting on it is taken each cycle (the
        network frames handed to its :class:`~quadcrawler.hardware.j1939.J1939Node`).
    db : cantools database, optional
        Default: the shipped DBC (its source address: the DBC's ``OPERATOR``).
    name : Name, optional
        Default ``DEFAULT_NAMES["OPERATOR"]``.
    j1939 : bool
        Claim the address (at the first cycle; a lost claim stops its frames).
    """

    def __init__(self, operator, bus: can.BusABC, db: Database | None = None,
                 name: Name | None = None, j1939: bool = True) -> None:
        self.operator = operator
        self.bus = bus
        self.codec = FrameCodec(db)
        self.network = (J1939Node(name or DEFAULT_NAMES["OPERATOR"],
                                  source_addresses(self.codec.db)["OPERATOR"]) if j1939 else None)
        self.k = 0
        self.frames_sent = 0

    def cycle(self, t: float, now: float | None = None) -> None:
        """Send the operator's frame of time ``t`` (s into the script); ``now``: the node's
        clock for the J1939 timers (default ``t``)."""
        now = t if now is None else now
        net = self.network
        if net is not None:
            if self.k == 0:
                for f in net.start(now):
                    self.bus.send(f.message())
            while (frame := self.bus.recv(timeout=0.0)) is not None:
                net.accept(frame)
        if net is None or not net.lost:
            self.bus.send(self.codec.encode("OPERATOR_CMD", self.operator.values(t)))
            self.frames_sent += 1
        if net is not None:
            for f in net.poll(now):
                self.bus.send(f.message())
        self.k += 1
