"""An engine behind the hardware interface: the kinematic engine, the MuJoCo plant, any.

:class:`EngineHardware` puts an engine, stepped through the protocol the closed loop
uses (:class:`~quadcrawler.engines.interface.Engine`, opened by
:func:`~quadcrawler.engines.factory.open_engine`), behind the bus's
:class:`~quadcrawler.hardware.interface.SimulatedHardware`, so the ECU
emulator steps every engine the same way:

- :meth:`~EngineHardware.write` takes an
  :class:`~quadcrawler.hardware.interface.ActuatorCommand` and maps it back
  (the plant side of :mod:`~quadcrawler.hardware.actuators`): spool percent ->
  flow -> cylinder speed -> joint-rate command at the true hip angles
  (:func:`~quadcrawler.hardware.actuators.joint_rate_from_spool`), drive
  rad/s -> sprocket-rate command; the engine's own cylinders (the pressure
  model by default) then deliver what the oil gives;
- :meth:`~EngineHardware.advance` steps the engine for ``dt``;
- :meth:`~EngineHardware.read` returns the readings of a seeded
  :class:`~quadcrawler.sensors.SensorModel` at the engine's sensor
  samples (``machine.sensors.imu_rate_hz``, 200 Hz): every sample is drawn
  (so the noise and bias processes are those of the direct closed loop), and
  the frame of one period carries the **mean** gyro and accelerometer reading
  of its samples (the IMU's decimation filter: the integral of the rate over
  the period is kept, and the white noise falls by the square root of the
  samples averaged) and the last sample's encoders, strokes and pressures.

Ground truth is recorded once per :meth:`~EngineHardware.advance` for scoring
only (:attr:`~EngineHardware.truth`, :meth:`~EngineHardware.truth_metrics`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..engines.factory import engine_factory
from ..engines.interface import ENGINES, EngineFactory, EngineOptions, EngineTruth, JointCommand
from .actuators import ValveParams, joint_rate_from_spool
from .interface import ActuatorCommand, SensorFrame, SimulatedHardware

if TYPE_CHECKING:
    from ..state import State

__all__ = ["ENGINES", "EngineHardware", "TruthTrace"]


@dataclass(frozen=True, eq=False)
class TruthTrace:
    """The engine's true state after each advance (scoring only).

    Attributes
    ----------
    t : ndarray, shape (n,), s
    rpy : ndarray, shape (n, 3), rad
        ZYX roll, pitch, yaw of {B} in {A}.
    position_a : ndarray, shape (n, 3), m, in {A}
    alpha : ndarray, shape (n, 4), rad
    sprocket_rate : ndarray, shape (n, 4), rad/s
        The rates the tracks ran at over the last advance.
    alpha_rate_cmd : ndarray, shape (n, 4), rad/s
        The joint-rate commands the spools were mapped back to.
    """

    t: np.ndarray
    rpy: np.ndarray
    position_a: np.ndarray
    alpha: np.ndarray
    sprocket_rate: np.ndarray
    alpha_rate_cmd: np.ndarray


class EngineHardware(SimulatedHardware):
    """A scenario's engine as a :class:`~quadcrawler.hardware.interface.SimulatedHardware`.

    Parameters
    ----------
    scenario : Scenario
        Machine, terrain, initial pose.
    engine : str or EngineFactory
        A name of :data:`~quadcrawler.engines.interface.ENGINES` (``"kinematic"`` or
        ``"mujoco"``) or any :class:`~quadcrawler.engines.interface.EngineFactory`
        (as :func:`~quadcrawler.control.closed_loop.run_closed_loop` takes it).
    seed : int
        Seed of the sensor model (``numpy.random.default_rng([seed, 7])``, as the
        direct closed loop seeds its sensors).
    valve : ValveParams, optional
        The plant's valves (default ``ValveParams.for_hydraulics`` of the machine).
    hydraulics : str, optional
        ``"pressure"`` or ``"flow"`` (default: the scenario's ``[control] hydraulics``).
    plant_settings : PlantSettings, optional
        MuJoCo plant settings.
    trace_cycles : int
        Rows preallocated for :attr:`truth`.
    faults : sequence of Fault, optional
        Faults injected into the plant and its sensors, as in the direct closed loop
        (a :class:`~quadcrawler.control.faults.injection.FaultInjector` handed to the
        engine; a hole dug into the ground the plant drives on). A fault that exists
        only in the oil (a stuck spool, a leak orifice, ...) needs the pressure model:
        with ``hydraulics`` not given the run uses it, ``hydraulics="flow"`` is refused.

    Raises
    ------
    ValueError
        ``hydraulics="flow"`` with a fault of the oil.
    """

    def __init__(self, scenario: Any, engine: str | EngineFactory = "kinematic", *,
                 seed: int = 0, valve: ValveParams | None = None, hydraulics: str | None = None,
                 plant_settings: Any = None, trace_cycles: int = 10_000,
                 faults: tuple | list = ()) -> None:
        from ..control.closed_loop import control_config
        from ..machine import machine_hydraulics
        from ..sensors import SensorModel

        open_engine = engine_factory(engine)  # a name is checked here
        m = scenario.machine
        cfg = control_config(scenario)
        model = cfg.hydraulics if hydraulics is None else hydraulics
        self.injector = None
        if faults:
            from ..control.faults.injection import FaultInjector

            self.injector = FaultInjector(tuple(faults))
            if model == "flow" and self.injector.hydraulic:
                if hydraulics is not None:
                    raise ValueError("physical faults of the oil need hydraulics='pressure'")
                model = "pressure"
            self.injector.oil = model == "pressure"
        self.model = model
        """The engine's cylinders, ``"pressure"`` or ``"flow"``."""
        self.engine = engine
        self.machine = m
        self.hydraulics = machine_hydraulics(m)
        self.valve = valve or ValveParams.for_hydraulics(self.hydraulics)
        self.spec = m.sensors
        self.time = 0.0
        self._ar_cmd = np.zeros(4)
        self._br_cmd = np.zeros(4)
        self.beta_rate = np.zeros(4)
        """Sprocket rates over the last advance, rad/s (what the ECU's trace records)."""
        # the engine behind the one protocol of the closed loop
        self.sim = open_engine(scenario,
                               SensorModel(self.spec, np.random.default_rng([seed, 7])),
                               EngineOptions(hydraulics=model, inner_dt=cfg.inner_dt,
                                             plant_settings=plant_settings), self.injector)
        self._truth: EngineTruth = self.sim.truth()
        self._frame = self._frame_from(self.sim.read())  # the machine at rest
        n = trace_cycles
        self._n = 0
        self._t = np.full(n, np.nan)
        self._rpy = np.zeros((n, 3))
        self._p = np.zeros((n, 3))
        self._alpha = np.zeros((n, 4))
        self._rate = np.zeros((n, 4))
        self._cmd = np.zeros((n, 4))

    # -- truth ---------------------------------------------------------------------
    def state(self) -> State:
        """The engine's true :class:`~quadcrawler.state.State` (scoring only)."""
        return self._truth.state

    @property
    def truth(self) -> TruthTrace:
        """The true state after each advance so far."""
        n = self._n
        return TruthTrace(self._t[:n].copy(), self._rpy[:n].copy(), self._p[:n].copy(),
                          self._alpha[:n].copy(), self._rate[:n].copy(), self._cmd[:n].copy())

    def truth_metrics(self, after: float = 0.0) -> dict[str, float | None]:
        """Truth-scored roll and pitch RMS and max (deg) over the rows at ``t >= after``."""
        tr = self.truth
        keep = tr.t >= after
        if not keep.any():
            return {"roll_rms_deg": None, "roll_max_deg": None, "pitch_rms_deg": None,
                    "pitch_max_deg": None}
        rpy = np.degrees(tr.rpy[keep])
        return {"roll_rms_deg": float(np.sqrt(np.mean(rpy[:, 0] ** 2))),
                "roll_max_deg": float(np.max(np.abs(rpy[:, 0]))),
                "pitch_rms_deg": float(np.sqrt(np.mean(rpy[:, 1] ** 2))),
                "pitch_max_deg": float(np.max(np.abs(rpy[:, 1])))}

    # -- the hardware interface ------------------------------------------------------
    def write(self, command: ActuatorCommand) -> None:
        """Spools back to joint-rate commands at the true hip angles; drives as they are."""
        alpha = self.state().alpha
        self._ar_cmd = joint_rate_from_spool(self.valve, self.hydraulics, alpha,
                                             command.spool_percent)
        self._br_cmd = np.array(command.drive_rad_s, dtype=float)

    def advance(self, dt: float) -> None:
        """Step the engine ``dt`` s with the last written command."""
        from ..rotations import matrix_to_rpy

        self.sim.write(JointCommand(self._ar_cmd, self._br_cmd))
        self.sim.advance(dt)
        self._truth = self.sim.truth()
        self.time = self.sim.time
        self.beta_rate = self._br_cmd.copy()
        frames = self.sim.read()
        if frames:
            self._frame = self._frame_from(frames)
        j = self._n
        if j < self._t.size:
            st = self.state()
            self._t[j] = self.time
            self._rpy[j] = matrix_to_rpy(st.R_ab)
            self._p[j] = st.position_a
            self._alpha[j] = st.alpha
            self._rate[j] = self.beta_rate
            self._cmd[j] = self._ar_cmd
            self._n += 1

    @staticmethod
    def _frame_from(frames: tuple[SensorFrame, ...]) -> SensorFrame:
        """One period's frame: the IMU averaged over its samples, the rest the last one's."""
        last = frames[-1]
        if len(frames) == 1:
            return last
        gyro = np.mean([f.gyro_b for f in frames], axis=0)
        accel = np.mean([f.accel_b for f in frames], axis=0)
        imu_ok = all(f.valid[0] for f in frames)
        return SensorFrame(last.t, gyro, accel, last.alpha, last.stroke, last.beta,
                           last.pressure, (imu_ok, *last.valid[1:]), last.drive_torque)

    def read(self) -> SensorFrame:
        """The latest period's readings (:class:`~quadcrawler.sensors.SensorFrame`)."""
        return self._frame
