"""What every engine implements: :class:`Engine` (commands in, sensor frames out, truth aside).

An engine is a simulated machine as a controller steps it, in the manner of a
ros2_control hardware interface with joint-velocity command interfaces:

- :meth:`Engine.write` takes a :class:`JointCommand` (hip joint-rate commands to
  the valves, sprocket-rate commands to the drives, the pump unloaded or not);
- :meth:`Engine.advance` steps the engine for ``dt`` with it;
- :meth:`Engine.read` returns the :class:`~quadcrawler.sensors.SensorFrame`
  readings of the sensor samples taken since the last read (one per sample
  period, ``machine.sensors.imu_rate_hz`` by default; before the first advance
  one reading of the machine at rest), drawn by a seeded
  :class:`~quadcrawler.sensors.SensorModel` and passed through the fault
  injector's sensor faults;
- :meth:`Engine.truth` gives the engine's true state (an :class:`EngineTruth`),
  for recording and scoring only: a controller is never handed it;
- :meth:`Engine.reset` puts it back where it was opened (at rest, clock at 0).

Opening an engine is resetting it: a constructor leaves the engine as
:meth:`~Engine.reset` does. Engines are opened by name with
:func:`quadcrawler.engines.factory.open_engine` (the one place that picks an
engine by its kind), or by any :class:`EngineFactory`; the closed loop
(:func:`~quadcrawler.control.closed_loop.run_closed_loop`) and the ECU emulator's
plant (:class:`~quadcrawler.hardware.engines.EngineHardware`) see only this
protocol. The two engines of the package,
:class:`~quadcrawler.engines.kinematic.stepped.KinematicEngine` and
:class:`~quadcrawler.engines.mujoco.closed_loop.MujocoEngine`, share what is
common to them through :class:`SampledEngine` (the frames drawn from
:class:`~quadcrawler.sensors.SensorTruth` samples, the sensor faults, the reading
at rest, the pump unloading); a new engine may use it or implement the protocol
from scratch.

What an engine asks of a fault injector is :class:`FaultSource`
(:class:`~quadcrawler.control.faults.injection.FaultInjector` is one), so no
engine imports the control layer. The spool-percent interface of the bus
(:class:`~quadcrawler.hardware.interface.ActuatorCommand`) sits on top of this
one in :mod:`quadcrawler.hardware`: it maps spools back to joint-rate commands
and writes them here.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from .._arrays import frozen
from ..constants import GRAVITY
from ..hydraulics.system import stroke_length
from ..machine import machine_hydraulics
from ..sensors import SensorFrame, SensorModel, SensorTruth
from ..state import State

if TYPE_CHECKING:
    from ..hydraulics.pressure import HydraulicLegs
    from ..scenario import Scenario
    from ..terrain import Terrain
    from .mujoco.settings import PlantSettings

__all__ = [
    "ENGINES",
    "HYDRAULIC_MODELS",
    "Engine",
    "EngineFactory",
    "EngineOptions",
    "EngineTruth",
    "FaultSource",
    "JointCommand",
    "SampledEngine",
]

ENGINES = ("kinematic", "mujoco")
"""The engines :func:`~quadcrawler.engines.factory.open_engine` opens by name."""

HYDRAULIC_MODELS = ("pressure", "flow")
"""The cylinders an engine can have (:attr:`EngineOptions.hydraulics`)."""


@dataclass(frozen=True, eq=False)
class JointCommand:
    """One set of joint-level commands (immutable).

    Attributes
    ----------
    alpha_rate : ndarray, shape (4,), rad/s
        Hip joint-rate commands to the leg valves.
    sprocket_rate : ndarray, shape (4,), rad/s
        Sprocket-rate commands to the track drives (+ forward).
    unload_pump : bool
        Vent the pump's load-sensing line (latched: an emergency unloading, for
        a valve stuck open; only where the engine has the pressure model).
    """

    alpha_rate: np.ndarray
    sprocket_rate: np.ndarray
    unload_pump: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "alpha_rate", frozen(self.alpha_rate, (4,)))
        object.__setattr__(self, "sprocket_rate", frozen(self.sprocket_rate, (4,)))


@dataclass(frozen=True, eq=False)
class EngineTruth:
    """The engine's true state now (recording and scoring only).

    Attributes
    ----------
    t : float, s
    state : State
        Pose of {B} in {A}, hip angles, sprocket angles, outriggers.
    gap : ndarray, shape (4,), m
        Sprocket centre above its patch's support plane, minus r.
    twist_b : ndarray, shape (6,)
        [v (m/s); w (rad/s)] of {B}, in {B}, over the last step.
    alpha_rate : ndarray, shape (4,), rad/s
        Joint rates the cylinders delivered in the last step.
    flow : ndarray, shape (4,), m^3/s
        Flows delivered in the last step (+ extending).
    residual : float
        The kinematic engine's least-squares residual (m/s), the MuJoCo plant's
        patch slip (m/s).
    p_cap, p_rod, relief_flow : ndarray, shape (4,), Pa, Pa, m^3/s, or None
        Chamber pressures and relief flows (None without the pressure model).
    """

    t: float
    state: State
    gap: np.ndarray
    twist_b: np.ndarray
    alpha_rate: np.ndarray
    flow: np.ndarray
    residual: float
    p_cap: np.ndarray | None = None
    p_rod: np.ndarray | None = None
    relief_flow: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class EngineOptions:
    """How an engine is set up (beyond its scenario and sensor model).

    Attributes
    ----------
    hydraulics : str
        The cylinders: ``"pressure"`` (the pressure model; the MuJoCo plant's oil
        drive) or ``"flow"`` (the ideal flow source; the MuJoCo plant's servos).
    inner_dt : float, s
        The kinematic engine's largest inner step; the one used is the largest
        that divides the sensor sample period.
    sample_dt : float, s, or None
        Sensor sample period (None: ``sensor_model.spec.dt``).
    plant_settings : PlantSettings or None
        MuJoCo plant settings (None: the closed-loop plant's defaults).
    initial_state : State or None
        Start here instead of :func:`quadcrawler.contact.initial_state` (the
        kinematic engine only: the MuJoCo plant settles from its built pose and
        refuses one).
    """

    hydraulics: str = "pressure"
    inner_dt: float = 0.002
    sample_dt: float | None = None
    plant_settings: PlantSettings | None = None
    initial_state: State | None = None

    def __post_init__(self) -> None:
        if self.hydraulics not in HYDRAULIC_MODELS:
            raise ValueError(f"hydraulics must be one of {HYDRAULIC_MODELS}, "
                             f"got {self.hydraulics!r}")
        if not self.inner_dt > 0.0:
            raise ValueError(f"inner_dt must be positive, got {self.inner_dt!r}")
        if self.sample_dt is not None and not self.sample_dt > 0.0:
            raise ValueError(f"sample_dt must be positive, got {self.sample_dt!r}")


class FaultSource(Protocol):
    """What an engine asks of a fault injector (the plant's and the sensors' faults).

    :class:`~quadcrawler.control.faults.injection.FaultInjector` implements it; the
    engines call nothing else of it.
    """

    @property
    def one_sided_contact(self) -> bool:
        """Whether a crawler may lose the ground (a hole): contact is then one-sided."""
        ...

    def plant_terrain(self, terrain: Terrain) -> Terrain:
        """The ground the engine drives on (the controller keeps its map)."""
        ...

    def joint_rates(self, t: float, alpha_rate: np.ndarray,
                    flow: np.ndarray | None = None) -> np.ndarray:
        """The joint rates (rad/s, (4,)) the ideal cylinders really give at ``t``."""
        ...

    def sprocket_rates(self, t: float, sprocket_rate: np.ndarray) -> np.ndarray:
        """The sprocket rates (rad/s, (4,)) the tracks really turn at, at ``t``."""
        ...

    def hydraulics(self, t: float, legs: HydraulicLegs) -> None:
        """Set the physical faults of the oil active at ``t`` into ``legs`` (in place)."""
        ...

    def frame(self, frame: SensorFrame) -> SensorFrame:
        """The reading the faulty sensors give."""
        ...


@runtime_checkable
class Engine(Protocol):
    """A simulated machine as a controller steps it (see the module docstring).

    Opening an engine is resetting it: after construction it stands as after
    :meth:`reset`.
    """

    @property
    def time(self) -> float:
        """The engine's clock, s (0 when opened or reset)."""
        ...

    def reset(self) -> None:
        """Back to the machine at rest as opened, the clock at 0; the next
        :meth:`read` gives one reading at rest (the sensor noise goes on with its
        stream)."""
        ...

    def write(self, command: JointCommand) -> None:
        """Set the commands the next :meth:`advance` applies."""
        ...

    def advance(self, dt: float) -> None:
        """Integrate the last written command over ``dt`` seconds."""
        ...

    def read(self) -> tuple[SensorFrame, ...]:
        """The sensor readings taken since the last read, oldest first."""
        ...

    def truth(self) -> EngineTruth:
        """The true state now and the last step's rates (recording and scoring only)."""
        ...


class EngineFactory(Protocol):
    """Opens an engine: what :func:`~quadcrawler.engines.factory.open_engine` does for a
    name (an engine class whose constructor takes these arguments is one)."""

    def __call__(self, scenario: Scenario, sensor_model: SensorModel,
                 options: EngineOptions | None = None,
                 injector: FaultSource | None = None) -> Engine:
        ...


class SampledEngine(ABC):
    """What the package's engines share: readings drawn from samples, faults, rest.

    A subclass keeps a list of :class:`~quadcrawler.sensors.SensorTruth` samples as
    it advances and implements :meth:`_reset`, :meth:`_advance`,
    :meth:`_take_samples`, :meth:`_standing`, :meth:`truth`, :attr:`time` and
    :attr:`oil`; this class draws the frames with the sensor model, passes them
    through the injector's sensor faults, gives the reading at rest before the
    first advance and unloads the pump on command.

    Parameters
    ----------
    scenario : Scenario
        Machine, terrain, initial pose.
    sensor_model : SensorModel
        Draws the readings (seeded by the caller).
    injector : FaultSource, optional
        Faults in the plant and the sensors; the ground is
        ``injector.plant_terrain(scenario.terrain)`` (a hole dug in it).
    """

    def __init__(self, scenario: Scenario, sensor_model: SensorModel,
                 injector: FaultSource | None = None) -> None:
        self.scenario = scenario
        self.machine = scenario.machine
        self.hydraulics = machine_hydraulics(self.machine)
        self.sensor_model = sensor_model
        self.injector = injector
        self.ground = (scenario.terrain if injector is None
                       else injector.plant_terrain(scenario.terrain))
        """The ground the engine drives on (the scenario's, with the faults' holes)."""
        self._command = JointCommand(np.zeros(4), np.zeros(4))
        self._at_rest = True  # the next read gives the reading at rest

    # -- what a subclass implements ---------------------------------------------------
    @property
    @abstractmethod
    def time(self) -> float:
        """The engine's clock, s."""

    @property
    @abstractmethod
    def oil(self) -> HydraulicLegs | None:
        """The pressure model's leg circuit (``p_cap``, ``p_rod``, ...), or None."""

    @abstractmethod
    def truth(self) -> EngineTruth:
        """The true state now and the last step's rates (recording and scoring only)."""

    @abstractmethod
    def _reset(self) -> None:
        """The engine's own state back to the machine at rest, clock at 0."""

    @abstractmethod
    def _advance(self, alpha_rate_cmd: np.ndarray, sprocket_rate_cmd: np.ndarray,
                 dt: float) -> None:
        """Integrate the commands (rad/s, (4,) each, writable copies) over ``dt`` s."""

    @abstractmethod
    def _take_samples(self) -> list[SensorTruth]:
        """The samples taken since the last call, oldest first (the list emptied)."""

    @abstractmethod
    def _standing(self) -> tuple[State, np.ndarray, np.ndarray | None]:
        """The true state, the sprocket angles (rad, (4,)) and the drive torques
        (N m, (4,), or None where the engine has none) of the machine standing."""

    # -- the protocol ------------------------------------------------------------------
    def reset(self) -> None:
        self._reset()
        self._command = JointCommand(np.zeros(4), np.zeros(4))
        self._at_rest = True

    def write(self, command: JointCommand) -> None:
        self._command = command
        oil = self.oil
        if command.unload_pump and oil is not None and not oil.unloaded:
            oil.set_unloaded(True)  # a valve stuck open: the pump unloaded

    def advance(self, dt: float) -> None:
        c = self._command
        self._advance(np.array(c.alpha_rate), np.array(c.sprocket_rate), dt)
        self._at_rest = False

    def read(self) -> tuple[SensorFrame, ...]:
        if self._at_rest:  # not stepped yet: one reading of the machine at rest
            samples = [self._rest_sample()]
            self._at_rest = False  # read once; later reads wait for samples
            self._take_samples()
        else:
            samples = self._take_samples()
        inj = self.injector
        out = []
        for tr in samples:
            frame = self.sensor_model.sample(tr.t, tr.gyro_b, tr.specific_force_b, tr.alpha,
                                             tr.beta, tr.stroke, tr.pressure, tr.drive_torque)
            if inj is not None:
                frame = inj.frame(frame)
            out.append(frame)
        return tuple(out)

    # -- shared parts ------------------------------------------------------------------
    def _rest_sample(self) -> SensorTruth:
        """What the sensors see of the machine standing (before the first advance, at
        t = 0: the MuJoCo plant's clock already holds its settling time)."""
        st, beta, drive = self._standing()
        hyd = self.hydraulics
        oil = self.oil
        p = None if oil is None else np.column_stack([oil.p_cap, oil.p_rod])
        return SensorTruth(0.0, np.zeros(3), st.R_ab.T @ np.array([0.0, 0.0, GRAVITY]),
                           st.alpha.copy(), np.array(beta, dtype=float).copy(),
                           stroke_length(hyd, st.alpha) - hyd.length_min, p, drive)

    def _oil_truth(self) -> dict[str, np.ndarray]:
        """:class:`EngineTruth`'s pressure fields (empty without the pressure model)."""
        oil = self.oil
        if oil is None:
            return {}
        return {"p_cap": np.array(oil.p_cap, dtype=float),
                "p_rod": np.array(oil.p_rod, dtype=float),
                "relief_flow": np.array(oil.relief_flow, dtype=float)}
