"""The hardware interface (ros2_control style) and an in-memory machine behind it.

A controller talks to a machine only through :meth:`HardwareInterface.read`
(a timestamped :class:`~quadcrawler.sensors.SensorFrame`, the one
sensor-frame type of the package: the estimator reads the same object) and
:meth:`HardwareInterface.write` (an :class:`ActuatorCommand`), so the same controller runs against a
simulator, a mock or the CAN bus (:class:`~quadcrawler.hardware.can_bus.CanHardware`).
A :class:`SimulatedHardware` also advances its own time (:meth:`SimulatedHardware.advance`);
the ECU emulator steps one behind the bus.

:class:`FakeHydraulicPlant` is the trivially integrated machine the bus
layer is tested with until the kinematic engine and the MuJoCo plant
implement this interface: spool commands pass the valve model of
:mod:`~quadcrawler.hardware.actuators` into joint rates, which are
integrated within the joint limits; sprockets follow their drive commands
with a first-order lag; the platform stands still and level (gyro 0,
accelerometer ``(0, 0, g)`` in {B}).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from .._arrays import frozen
from ..constants import GRAVITY
from ..hydraulics.system import HydraulicSystem, stroke_length
from ..sensors import SensorFrame
from .actuators import ValveParams, joint_rate_from_spool

__all__ = [
    "ActuatorCommand",
    "FakeHydraulicPlant",
    "HardwareInterface",
    "SensorFrame",
    "SimulatedHardware",
    "empty_frame",
]




def empty_frame() -> SensorFrame:
    """A :class:`SensorFrame` of zeros with every channel not valid (before any feedback)."""
    z = np.zeros(4)
    return SensorFrame(0.0, np.zeros(3), np.zeros(3), z, z.copy(), z.copy(), np.zeros((4, 2)),
                       (False, False, False, False, False, False))


@dataclass(frozen=True, eq=False)
class ActuatorCommand:
    """One set of actuator commands (immutable).

    Attributes
    ----------
    spool_percent : ndarray, shape (4,), %
        Leg valve spool commands in [-100, 100], + extends the cylinder.
    drive_rad_s : ndarray, shape (4,), rad/s
        Sprocket rate commands, + drives forward.
    safe : bool
        The sender is in its safe state (stop); the machine closes the valves.

    Raises
    ------
    ValueError
        A non-finite spool or drive value (nothing non-finite is ever encoded).
    """

    spool_percent: np.ndarray
    drive_rad_s: np.ndarray
    safe: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "spool_percent", frozen(self.spool_percent, (4,)))
        object.__setattr__(self, "drive_rad_s", frozen(self.drive_rad_s, (4,)))
        if not (np.all(np.isfinite(self.spool_percent)) and np.all(np.isfinite(self.drive_rad_s))):
            raise ValueError("an actuator command must be finite (the controller node stops "
                             f"instead): spool {self.spool_percent}, drive {self.drive_rad_s}")

    @classmethod
    def stop(cls, drive_rad_s: np.ndarray | None = None, safe: bool = True) -> ActuatorCommand:
        """Valves closed; drives at ``drive_rad_s`` (default zero)."""
        return cls(np.zeros(4), np.zeros(4) if drive_rad_s is None else drive_rad_s, safe)


class HardwareInterface(ABC):
    """What a controller sees of a machine: ``read()`` sensors, ``write()`` commands."""

    @abstractmethod
    def read(self) -> SensorFrame:
        """The latest sensor values."""

    @abstractmethod
    def write(self, command: ActuatorCommand) -> None:
        """Send (apply) a set of actuator commands."""


class SimulatedHardware(HardwareInterface):
    """A machine in software: it also advances its own time."""

    @abstractmethod
    def advance(self, dt: float) -> None:
        """Integrate the last written command over ``dt`` seconds."""


@dataclass
class FakeHydraulicPlant(SimulatedHardware):
    """A trivially integrated machine: valves to joint rates, drives to sprocket rates.

    Explicit Euler steps: ``alpha += joint_rate_from_spool(valve, hydraulics, alpha, spool) dt``
    (held within the limits); sprocket rates ``+= (1 - exp(-dt / tau)) (command - rate)``.

    Parameters
    ----------
    hydraulics : HydraulicSystem
        Cylinder geometry (``dL/dalpha``, areas, stroke).
    alpha_limits : tuple of ndarray, shape (4,) each, rad
        Joint limits (lower, upper); the angles are held within them.
    alpha0 : ndarray, shape (4,), rad
        Initial hip angles.
    valve : ValveParams
        The plant's valves (may differ from the controller's; ``for_machine``
        takes :meth:`ValveParams.for_hydraulics` of the machine).
    drive_time_constant : float, s
        First-order lag of the sprocket rates behind their commands.
    load_pressure : float, Pa
        Cap-side pressure at rest (the rod side is a tenth of it).
    """

    hydraulics: HydraulicSystem
    alpha_limits: tuple[np.ndarray, np.ndarray]
    alpha0: np.ndarray
    valve: ValveParams = field(default_factory=ValveParams)
    drive_time_constant: float = 0.05
    load_pressure: float = 8e6
    time: float = field(init=False, default=0.0)
    alpha: np.ndarray = field(init=False)
    beta: np.ndarray = field(init=False)
    beta_rate: np.ndarray = field(init=False)
    alpha_rate: np.ndarray = field(init=False)
    command: ActuatorCommand = field(init=False)

    def __post_init__(self) -> None:
        self.alpha = np.array(self.alpha0, dtype=float).reshape(4)
        self.beta = np.zeros(4)
        self.beta_rate = np.zeros(4)
        self.alpha_rate = np.zeros(4)
        self.command = ActuatorCommand.stop(safe=False)

    def write(self, command: ActuatorCommand) -> None:
        self.command = command

    def advance(self, dt: float) -> None:
        self.alpha_rate = joint_rate_from_spool(self.valve, self.hydraulics, self.alpha,
                                                self.command.spool_percent)
        lo, hi = self.alpha_limits
        self.alpha = np.clip(self.alpha + self.alpha_rate * dt, lo, hi)
        lag = 1.0 - math.exp(-dt / self.drive_time_constant)
        self.beta_rate = self.beta_rate + lag * (self.command.drive_rad_s - self.beta_rate)
        self.beta = np.mod(self.beta + self.beta_rate * dt, 2.0 * math.pi)
        self.time += dt

    def read(self) -> SensorFrame:
        hyd = self.hydraulics
        stroke = stroke_length(hyd, self.alpha) - hyd.length_min
        flow_part = self.command.spool_percent / 100.0
        cap = self.load_pressure * (1.0 + 0.2 * flow_part)
        pressure = np.column_stack([cap, 0.1 * self.load_pressure * (1.0 - 0.2 * flow_part)])
        return SensorFrame(self.time, np.zeros(3), np.array([0.0, 0.0, GRAVITY]),
                           self.alpha.copy(), stroke, self.beta.copy(), pressure)

    @classmethod
    def for_machine(cls, machine, alpha0: np.ndarray | None = None,
                    valve: ValveParams | None = None) -> FakeHydraulicPlant:
        """The fake plant of a :class:`~quadcrawler.machine.Machine` (its hydraulics, limits)."""
        from ..machine import machine_hydraulics

        a0 = np.radians([60.0] * 4) if alpha0 is None else np.asarray(alpha0, dtype=float)
        hyd = machine_hydraulics(machine)
        return cls(hyd, (machine.alpha_lower, machine.alpha_upper), a0,
                   valve or ValveParams.for_hydraulics(hyd))
