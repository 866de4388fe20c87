"""One stepping interface for both engines: commands in, sensor frames out, truth aside.

The closed loop (:func:`~quadcrawler.control.closed_loop.run_closed_loop`) and
the ECU emulator's plant (:class:`~quadcrawler.hardware.engines.EngineHardware`)
step the kinematic engine (:class:`~quadcrawler.control.closed_loop.KinematicEngine`)
and the MuJoCo plant (:class:`~quadcrawler.engines.mujoco.closed_loop.ClosedLoopPlant`)
through :class:`SimulatedEngine` alone, in the manner of a ros2_control
hardware interface with joint-velocity command interfaces:

- :meth:`SimulatedEngine.write` takes a :class:`JointCommand` (hip joint-rate
  commands to the valves, sprocket-rate commands to the drives, the pump
  unloaded or not);
- :meth:`SimulatedEngine.advance` steps the engine for ``dt`` with it;
- :meth:`SimulatedEngine.read` returns the
  :class:`~quadcrawler.sensors.SensorFrame` readings of the sensor
  samples taken since the last read (one per ``machine.sensors.imu_rate_hz``
  sample; before the first advance one reading of the machine at rest), drawn
  by a seeded :class:`~quadcrawler.sensors.SensorModel` and passed
  through the fault injector's sensor faults.

The engine's true state is kept apart, for recording and scoring only
(:meth:`SimulatedEngine.truth`, an :class:`EngineTruth`); a controller is
never handed it. The spool-percent interface of the bus
(:class:`~quadcrawler.hardware.interface.ActuatorCommand`) sits on top of
this one in :mod:`quadcrawler.hardware`: it maps spools back to joint-rate
commands and writes them here.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._arrays import frozen
from ..constants import GRAVITY
from ..hydraulics.system import stroke_length
from ..machine import machine_hydraulics
from ..sensors import SensorFrame, SensorModel, SensorTruth
from ..state import State

__all__ = ["ENGINES", "EngineInterface", "EngineTruth", "JointCommand", "SimulatedEngine"]

ENGINES = ("kinematic", "mujoco")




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


class EngineInterface(ABC):
    """A simulated machine as a controller steps it: ``write``, ``advance``, ``read``."""

    @abstractmethod
    def write(self, command: JointCommand) -> None:
        """Set the commands the next :meth:`advance` applies."""

    @abstractmethod
    def advance(self, dt: float) -> None:
        """Integrate the last written command over ``dt`` seconds."""

    @abstractmethod
    def read(self) -> tuple[SensorFrame, ...]:
        """The sensor readings taken since the last read, oldest first."""


class SimulatedEngine(EngineInterface):
    """The kinematic engine or the MuJoCo plant of a scenario behind :class:`EngineInterface`.

    Parameters
    ----------
    scenario : Scenario
        Machine, terrain, initial pose.
    engine : str
        ``"kinematic"`` or ``"mujoco"``.
    sensor_model : SensorModel
        Draws the readings (seeded by the caller).
    hydraulics : str
        The cylinders: ``"pressure"`` (the pressure model; the MuJoCo plant's oil
        drive) or ``"flow"`` (the ideal flow source; the MuJoCo plant's servos).
    controller : Controller
        The kinematic engine's source of compiled no-slip rows (not stepped here).
    inner_dt : float, s
        The kinematic engine's largest inner step; the one used is the largest
        that divides the sensor sample period.
    injector : FaultInjector, optional
        Faults in the plant and the sensors; a hole in ``ground``.
    ground : Terrain, optional
        The ground the engine drives on (default the scenario's).
    plant_settings : PlantSettings, optional
        MuJoCo plant settings.
    initial_state : State, optional
        Kinematic engine only: start here instead of
        :func:`quadcrawler.contact.initial_state`.
    sample_dt : float, s, optional
        Sensor sample period (default ``sensor_model.spec.dt``).
    """

    def __init__(self, scenario: Any, engine: str, sensor_model: SensorModel, *,
                 hydraulics: str = "pressure", controller: Any = None, inner_dt: float = 0.002,
                 injector: Any = None, ground: Any = None, plant_settings: Any = None,
                 initial_state: State | None = None, sample_dt: float | None = None) -> None:
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        self.engine = engine
        self.machine = scenario.machine
        self.hydraulics = machine_hydraulics(self.machine)
        self.sensor_model = sensor_model
        self.injector = injector
        self._ar = np.zeros(4)
        self._br = np.zeros(4)
        self._advanced = False
        sample_dt = sensor_model.spec.dt if sample_dt is None else float(sample_dt)
        ground = scenario.terrain if ground is None else ground
        self._kin: Any = None
        self._plant: Any = None
        if engine == "mujoco":
            from .mujoco.closed_loop import ClosedLoopPlant

            sc = scenario if ground is scenario.terrain else dataclasses.replace(
                scenario, terrain=ground)
            self._plant = ClosedLoopPlant(sc, plant_settings,
                                          drive="oil" if hydraulics == "pressure" else "servo")
            self._plant.injector = injector
            self._reading = self._plant.reset()
            self._plant.start_sampling(sample_dt)
            self._source: Any = self._plant
            self._oil = None if self._plant.oil is None else self._plant.oil.legs
        else:
            from ..contact import initial_state as rest_pose
            from ..control.closed_loop import KinematicEngine
            from ..control.controller import Controller, ControllerSettings

            st0 = rest_pose(scenario) if initial_state is None else initial_state
            ctrl = controller or Controller(self.machine, ControllerSettings())
            every = math.ceil(sample_dt / inner_dt - 1e-9)  # inner steps per sensor sample
            self._kin = KinematicEngine(scenario, sample_dt / every, ctrl, st0, injector, ground,
                                        hydraulics, sample_every=every)
            self._source = self._kin
            self._oil = self._kin.bank.legs if self._kin.pressure else None

    @property
    def oil(self) -> Any:
        """The pressure model's leg circuit (``p_cap``, ``p_rod``, ...), or None."""
        return self._oil

    @property
    def time(self) -> float:
        """The engine's clock, s."""
        return float(self._kin.t) if self._kin is not None else float(self._reading.t)

    # -- truth ---------------------------------------------------------------------------
    def state(self) -> State:
        """The engine's true :class:`~quadcrawler.state.State` (recording and scoring only)."""
        return self._kin.state() if self._kin is not None else self._reading.state

    def truth(self) -> EngineTruth:
        """The engine's true state now and its last step's rates (recording and scoring only)."""
        oil = self._oil
        press = {} if oil is None else {"p_cap": np.array(oil.p_cap, dtype=float),
                                        "p_rod": np.array(oil.p_rod, dtype=float),
                                        "relief_flow": np.array(oil.relief_flow, dtype=float)}
        if self._kin is not None:
            k = self._kin
            return EngineTruth(float(k.t), k.state(), k.gaps(), np.array(k.twist, dtype=float),
                               np.array(k.ar, dtype=float), np.array(k.bank.flow, dtype=float),
                               float(k.residual), **press)
        r = self._reading
        return EngineTruth(float(r.t), r.state, np.array(r.gap, dtype=float),
                           np.array(r.twist_b, dtype=float), np.array(r.alpha_rate, dtype=float),
                           np.array(r.flow, dtype=float), float(r.slip), **press)

    def _at_rest(self) -> SensorTruth:
        """What the sensors see of the machine standing (before the first advance, at t = 0:
        the MuJoCo plant's clock already holds its settling time)."""
        st = self.state()
        hyd = self.hydraulics
        beta = st.beta if self._kin is not None else self._plant.beta
        p = None if self._oil is None else np.column_stack([self._oil.p_cap, self._oil.p_rod])
        drive = (np.zeros(4) if self._kin is not None or self._plant.contact is not None
                 else None)  # standing: the drives hold no torque
        return SensorTruth(0.0, np.zeros(3), st.R_ab.T @ np.array([0.0, 0.0, GRAVITY]),
                           st.alpha.copy(), np.array(beta, dtype=float).copy(),
                           stroke_length(hyd, st.alpha) - hyd.length_min, p, drive)

    # -- the interface ---------------------------------------------------------------------
    def write(self, command: JointCommand) -> None:
        self._ar = command.alpha_rate
        self._br = command.sprocket_rate
        oil = self._oil
        if command.unload_pump and oil is not None and not oil.unloaded:
            oil.set_unloaded(True)  # a valve stuck open: the pump unloaded

    def advance(self, dt: float) -> None:
        ar, br = np.array(self._ar), np.array(self._br)
        if self._kin is not None:
            self._kin.advance(ar, br, dt)
        else:
            self._reading = self._plant.step(ar, br, dt)
        self._advanced = True

    def read(self) -> tuple[SensorFrame, ...]:
        if self._advanced:
            samples = self._source.samples
        else:  # not stepped yet: one reading of the machine at rest
            samples = [self._at_rest()]
            self._advanced = True  # read once; later reads wait for samples
        self._source.samples = []
        out = []
        inj = self.injector
        for tr in samples:
            frame = self.sensor_model.sample(tr.t, tr.gyro_b, tr.specific_force_b, tr.alpha,
                                             tr.beta, tr.stroke, tr.pressure, tr.drive_torque)
            if inj is not None:
                frame = inj.frame(frame)
            out.append(frame)
        return tuple(out)
