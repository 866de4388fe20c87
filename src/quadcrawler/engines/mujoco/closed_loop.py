"""The MuJoCo plant stepped by a controller: :class:`ClosedLoopPlant`, and as an engine.

* :class:`ClosedLoopPlant`: the plant of a scenario stepped command by command
  through the hydraulic cylinders (servo or oil drive), with its own
  :class:`PlantReading` and :class:`~quadcrawler.sensors.SensorTruth` samples;
* :class:`MujocoEngine`: that plant behind the engine protocol
  (:class:`~quadcrawler.engines.interface.Engine`), as the closed loop and the
  ECU emulator step it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ...hydraulics.system import stroke_length
from ...rotations import cross_rows
from ...sensors import SensorModel, SensorTruth
from ...state import State
from ...terrain import FlatTerrain
from ..interface import EngineOptions, EngineTruth, FaultSource, SampledEngine
from .build import build_plant
from .oil_drive import OilDrive
from .run import set_friction
from .settings import SURFACEVEL_SEED, PlantSettings
from .track_contact import BELT_FORCE

if TYPE_CHECKING:
    from ...hydraulics.pressure import HydraulicLegs
    from ...scenario import Scenario

__all__ = ["ClosedLoopPlant", "MujocoEngine", "PlantReading"]


# ---------------------------------------------------------------------------
# Closed loop: the plant stepped through the hydraulic cylinders


@dataclass(frozen=True, eq=False)
class PlantReading:
    """What the plant reports after a step (all measured from the multibody state).

    Attributes
    ----------
    t : float, s
    state : State
        Pose of {B} (the free platform body), hip angles alpha (sensors).
    twist_b : ndarray, shape (6,)
        [v (m/s); w (rad/s)] of {B}, in {B}.
    alpha_rate : ndarray, shape (4,), rad/s
        Joint rates the cylinders delivered in the last plant step.
    stroke : ndarray, shape (4,), m
        Piston positions ``L(alpha) - closed_length`` at the measured angles.
    flow : ndarray, shape (4,), m^3/s
        Flows delivered in the last plant step (+ extending).
    gap : ndarray, shape (4,), m
        Sprocket centre above its patch's support plane, minus r.
    slip : float, m/s
        Norm of the four patches' slip velocities (as ``residual`` of
        :func:`~quadcrawler.engines.mujoco.run.simulate_mujoco`).
    """

    t: float
    state: State
    twist_b: np.ndarray
    alpha_rate: np.ndarray
    stroke: np.ndarray
    flow: np.ndarray
    gap: np.ndarray
    slip: float


CLOSED_LOOP_MIN_CELL = 0.1
"""``hfield_min_cell`` (m) of the closed-loop plant's default settings (see
:class:`PlantSettings`): with the 5 cm cells the finer bound asks for, the
passive machine sank through the course's field on the cross slope."""


class ClosedLoopPlant:
    """The MuJoCo plant of a scenario, stepped command by command.

    Each hip is a servo on the position of its hydraulic cylinder: the
    cylinder model (:class:`quadcrawler.hydraulics.system.CylinderBank`: valve dead
    time and lag, per-valve and shared pump flow, stroke ends) turns the
    joint-rate command into the rate the oil delivers; the hip servo follows
    the cylinder's position (the integral of that rate, within the stroke and
    joint limits) with that rate as velocity feed-forward, its stiffness
    standing for the oil column's. So the plant has the same limits as the
    controller's model of it.

    With ``drive="oil"`` (issue 14) the hips are instead driven by the
    cylinder forces of the pressure model
    (:class:`~quadcrawler.engines.mujoco.oil_drive.OilDrive`): the joint-rate
    command becomes spool commands through the inverse valve
    model (:func:`quadcrawler.hydraulics.pressure.spool_for_rates`, with the measured
    chamber pressures), and the oil column, not a servo, holds and moves the legs.

    Build, settle (the settling phase of
    :func:`~quadcrawler.engines.mujoco.run.simulate_mujoco`: servos holding the
    initial angles, tracks stopped), then :meth:`step`; with the oil
    drive the chambers then take over the torques the servos held.

    Parameters
    ----------
    scenario : Scenario
        Machine, terrain and initial pose (:func:`quadcrawler.contact.initial_state`).
    settings : PlantSettings, optional
    drive : str
        ``"servo"`` (the cylinder position servo) or ``"oil"``.
    """

    def __init__(self, scenario: Scenario, settings: PlantSettings | None = None,
                 drive: str = "servo") -> None:
        import mujoco

        from ...contact import initial_state
        from ...hydraulics.system import CylinderBank
        from ...machine import machine_hydraulics

        self.scenario = scenario
        self.settings = (PlantSettings(hfield_min_cell=CLOSED_LOOP_MIN_CELL) if settings is None
                         else settings)
        m = scenario.machine
        self.machine = m
        self.hydraulics = machine_hydraulics(m)
        st0 = initial_state(scenario)
        self.initial = st0
        self.plant = build_plant(m, st0, self.settings, scenario.terrain, scenario.soil)
        self.model = self.plant.model
        self.data = mujoco.MjData(self.model)
        self.h = float(self.model.opt.timestep)
        self.contact = self.plant.contact(self.data)
        self.bank = CylinderBank(self.hydraulics, (m.alpha_lower, m.alpha_upper), self.h)
        if drive not in ("servo", "oil"):
            raise ValueError(f"drive must be 'servo' or 'oil', got {drive!r}")
        self.oil = OilDrive(self.plant, self.hydraulics, self.h) if drive == "oil" else None
        self._hip_jnt = np.array([int(np.flatnonzero(self.model.jnt_qposadr == q)[0])
                                  for q in self.plant.hip_qpos])
        self._hip_range = self.model.jnt_range[self._hip_jnt].copy()
        self._locked = np.zeros(4, dtype=bool)
        self._mj = mujoco
        self.injector: FaultSource | None = None  # faults in the plant (MujocoEngine sets it)
        self.sample_period = 0.0  # s between sensor samples (0: no samples)
        self.samples: list[SensorTruth] = []
        self._index_sensors()
        from ._period import SAMPLE_SIZE, available

        self.compiled = drive == "oil" and self.contact is not None and available()
        """Whether the oil-driven periods without faults run as one compiled call."""
        self._acc = np.zeros(13)
        self._model_ptr, self._data_ptr = int(self.model._address), int(self.data._address)
        if drive == "oil":
            from ...hydraulics.pressure import valve_params

            self._BP, self._BG = valve_params(self.hydraulics)
            self._areas = np.ascontiguousarray(np.column_stack(
                [np.broadcast_to(self.hydraulics.cap_area, (4,)),
                 np.broadcast_to(self.hydraulics.rod_area, (4,))]), dtype=float)
            self._spool = np.zeros(4)
        self._rows = np.zeros((16, SAMPLE_SIZE))
        self.reset()

    def _index_sensors(self) -> None:
        """Index arrays into ``data.sensordata`` for :meth:`read` and :meth:`_after_step`
        (one gather each, not a lookup per channel)."""
        sl = self.plant.sensor_slices

        def idx(names: list[str]) -> np.ndarray:
            return np.concatenate([np.arange(sl[k].start, sl[k].stop) for k in names])

        self._i_imu = idx(["imu_gyro", "imu_accel"])
        self._i_alpha = idx([f"alpha{n}" for n in range(1, 5)])
        self._i_pose = idx(["base_pos", "base_quat", "base_linvel", "base_angvel"])
        self._i_patch = idx([f"{k}{n}" for k in ("sprocket_pos", "patch_vel", "track_x",
                                                 "track_z") for n in range(1, 5)])
        if self._i_alpha.size != 4 or self._i_pose.size != 13 or self._i_patch.size != 48:
            raise ValueError("the plant's sensors are not those the closed loop reads")
        self._R9 = np.empty(9)
        self._heads = np.empty((4, 2))
        from ._period import patch_gaps_slip

        kind, tparams = self.plant.terrain.kernel_params()
        self._tkind, self._tparams = int(kind), np.ascontiguousarray(tparams, dtype=float)
        self._patch_kernel = patch_gaps_slip
        """The reading's gaps and slip, compiled (None: the NumPy lines of :meth:`read`)."""

    def reset(self) -> PlantReading:
        """Back to the built pose, settle, and read; time restarts at 0."""
        mujoco = self._mj
        model, data, plant = self.model, self.data, self.plant
        mujoco.mj_resetData(model, data)
        contact = self.contact
        if contact is not None:
            contact.reset()
        self.bank.reset()
        self._lock(np.zeros(4, dtype=bool))
        if self.oil is not None:
            self.oil.release()  # the servos settle the machine
            data.qfrc_applied[:] = 0.0
        self.alpha_target = self.initial.alpha.copy()
        data.ctrl[:] = 0.0
        data.ctrl[plant.act_pos] = self.alpha_target
        self._set_tracks(np.zeros(4))
        friction = model.geom_friction[:, 0].copy()
        frictionless = isinstance(self.scenario.terrain, FlatTerrain)
        n_settle = int(round(self.settings.settle_time / self.h))
        set_friction(model, contact, friction, not frictionless)
        for j in range(n_settle):
            if frictionless and j == n_settle // 2:
                set_friction(model, contact, friction, True)
                data.qvel[:] = 0.0
            self._step()
        set_friction(model, contact, friction, True)
        if contact is not None:
            contact.reset_stats()
        data.time = 0.0
        self._ar = np.zeros(4)
        self.beta = np.zeros(4)
        self._br = np.zeros(4)
        self._next_sample = 0.0
        self._imu_sum = np.zeros(6)
        self._drive_sum = np.zeros(4)
        self._imu_n = 0
        self.samples = []
        mujoco.mj_forward(model, data)
        if self.oil is not None:  # the oil takes over the torques the servos hold now
            self.oil.engage(data, data.qfrc_actuator[plant.hip_dof].copy())
            mujoco.mj_forward(model, data)
        return self.read()

    def _step(self) -> None:
        if self.contact is not None:
            self.contact.step()
        else:
            self._mj.mj_step(self.model, self.data)

    def _set_tracks(self, speed: np.ndarray) -> None:
        plant = self.plant
        self._track_speed = np.asarray(speed, dtype=float).copy()
        if self.contact is not None:
            self.contact.belt[:] = speed
        elif plant.act_roller.size:
            self.data.ctrl[plant.act_roller] = (speed / plant.roller_radius)[:, None]
        else:
            self.model.geom_surfacevel[plant.track_geoms, 0] = -speed + SURFACEVEL_SEED

    def step(self, alpha_rate_cmd: np.ndarray, sprocket_rate_cmd: np.ndarray,
             duration: float) -> PlantReading:
        """Hold the commands for ``duration`` (s, whole plant steps) and read.

        Parameters
        ----------
        alpha_rate_cmd : ndarray, shape (4,), rad/s
            Joint-rate command to the valves.
        sprocket_rate_cmd : ndarray, shape (4,), rad/s
            Track drive command (track speed r_i beta_dot_i).
        duration : float, s
        """
        mujoco = self._mj
        plant, data, m = self.plant, self.data, self.machine
        n = max(1, int(round(duration / self.h)))
        inj = self.injector
        br = np.asarray(sprocket_rate_cmd, dtype=float)
        if inj is not None:  # a stopped track: its surface speed 0 for the whole command
            br = inj.sprocket_rates(float(data.time), br)
        self._br = br.copy()
        self._set_tracks(br * m.sprocket_radii)
        cmd = np.asarray(alpha_rate_cmd, dtype=float)
        lo, hi = m.alpha_lower, m.alpha_upper
        if self.oil is not None:
            return self._step_oil(cmd, n)
        for _ in range(n):
            ar = self.bank.step(self.alpha_target, cmd)
            if inj is not None:  # a stuck or leaking cylinder
                ar = inj.joint_rates(float(data.time), ar, self.bank.flow)
            self.alpha_target = np.clip(self.alpha_target + ar * self.h, lo, hi)
            data.ctrl[plant.act_pos] = self.alpha_target
            data.ctrl[plant.act_vel] = ar
            self._step()
            self._ar = ar
            self._after_step()
        mujoco.mj_forward(self.model, data)
        return self.read()

    def _step_oil(self, cmd: np.ndarray, n: int) -> PlantReading:
        """``n`` plant steps with the hips on oil (the spools set once per command)."""
        from ...hydraulics import _kernels as hk
        from ...hydraulics.pressure import SPOOL_MIN_FLOW_SHARE, spool_for_rates

        plant, data, oil = self.plant, self.data, self.oil
        legs = oil.legs
        inj = self.injector
        contact = self.contact
        if self.compiled:
            spool = self._spool
            hk.spool_commands(self._BP, self._BG, SPOOL_MIN_FLOW_SHARE, self._areas,
                              data.qpos[plant.hip_qpos], np.ascontiguousarray(cmd, dtype=float),
                              legs.p_cap, legs.p_rod, legs.supply_pressure, spool)
        else:  # the valves' inverse model with the pump's supply pressure (as bank_step's)
            spool = spool_for_rates(self.hydraulics, data.qpos[plant.hip_qpos], cmd,
                                    legs.p_cap, legs.p_rod, p_supply=legs.supply_pressure)
        if (self.compiled and inj is None and contact is not None
                and not contact._drawbar_on):
            return self._step_oil_compiled(spool, n)
        for _ in range(n):
            if inj is not None:  # physical faults in the oil
                inj.hydraulics(float(data.time), legs)
                if np.any(legs.jammed != self._locked):
                    self._lock(legs.jammed)
            oil.apply(data, spool)
            self._step()  # the plant's own step (its track contact included)
            self._after_step()
        self._ar = data.qvel[plant.hip_dof].copy()
        self.bank.flow = legs.flow_in
        self._mj.mj_forward(self.model, data)
        return self.read()

    def _step_oil_compiled(self, spool: np.ndarray, n: int) -> PlantReading:
        """:meth:`_step_oil`'s loop in one compiled call
        (:func:`quadcrawler.engines.mujoco._period.oil_period`), the same steps and
        samples, when the plant has no injector and no drawbar."""
        from ._period import STEPS, oil_period

        plant, data, oil, c = self.plant, self.data, self.oil, self.contact
        legs = oil.legs
        acc = self._acc
        acc[:6], acc[6:10] = self._imu_sum, self._drive_sum
        acc[10], acc[11], acc[12] = self._imu_n, self._next_sample, data.time
        rows = self._rows
        if n > rows.shape[0]:
            rows = self._rows = np.zeros((n, rows.shape[1]))
        ns = oil_period(
            STEPS[0], STEPS[1], n, self._model_ptr, self._data_ptr, self.h, legs.PL,
            legs.PG, legs.S, legs.PS, legs.O, legs.queue, legs.head, spool, oil._lin,
            data.qpos, data.qvel, data.qfrc_applied, oil._iq, oil._idof, legs.dt, legs.n_sub,
            self.hydraulics.circuit.viscous_friction, oil._scratch, oil.torque, c.kind,
            c.tparams, c.surface_offset, c._xpos, c._xmat, c._xipos, c._cvel, c._com, c.root,
            c.bodies, c.points, c.seg_len, c.belt, c.modulus, c.width, c.area, c.law,
            c.z_state, c.rc_state, c._xfrc, c.track_out, c.max_sinkage, data.sensordata,
            self._i_imu, self._br, self.beta, self.machine.sprocket_radii,
            float(self.sample_period), acc, rows)
        self._imu_sum[:], self._drive_sum[:] = acc[:6], acc[6:10]
        self._imu_n, self._next_sample = int(acc[10]), float(acc[11])
        if ns:  # the period's samples: views of one copy of their rows
            block = rows[:ns].copy()
            pressure = block[:, 15:23].reshape(ns, 2, 4).transpose(0, 2, 1).copy()
            for i in range(ns):
                r = block[i]
                self.samples.append(SensorTruth(float(r[0]), r[1:4], r[4:7], r[7:11],
                                                r[11:15], r[27:31], pressure[i], r[23:27]))
        self._ar = data.qvel[plant.hip_dof].copy()
        self.bank.flow = legs.flow_in
        self._mj.mj_forward(self.model, data)
        return self.read()

    def start_sampling(self, period: float) -> None:
        """Record a :class:`~quadcrawler.sensors.SensorTruth` every ``period`` s from now."""
        self.sample_period = float(period)
        self._next_sample = float(self.data.time) + self.sample_period
        self._imu_sum[:] = 0.0
        self._drive_sum[:] = 0.0
        self._imu_n = 0
        self.samples = []

    def _after_step(self) -> None:
        """Sprocket angles on; a sensor sample at the plant step nearest each sample time
        (every ``sample_period``: with a 2 ms step and 5 ms samples, 4 or 6 ms apart).

        The IMU's gyro and accelerometer readings are the means of MuJoCo's sensors over
        the plant steps since the last sample (a MEMS IMU integrates delta angles and
        delta velocities internally: instantaneous values would alias the plant's
        contact vibration into the attitude). The drive torques (the sprocket radius times
        the shear on each belt,
        :data:`~quadcrawler.engines.mujoco.track_contact.TRACK_OUT`) are averaged alike
        (the motor's port pressures through their damping orifices); None without the
        shear-law contact."""
        self.beta += self._br * self.h
        if self.sample_period <= 0.0:
            return
        data = self.data
        self._imu_sum += data.sensordata[self._i_imu]
        contact = self.contact
        if contact is not None:
            self._drive_sum += contact.track_out[:, BELT_FORCE]
        self._imu_n += 1
        if data.time >= self._next_sample - 0.5 * self.h:
            self._next_sample += self.sample_period
            mean = self._imu_sum / self._imu_n
            drive = (None if contact is None
                     else self._drive_sum / self._imu_n * self.machine.sprocket_radii)
            self._imu_sum[:] = 0.0
            self._drive_sum[:] = 0.0
            self._imu_n = 0
            alpha = data.qpos[self.plant.hip_qpos]
            oil = self.oil
            p = None if oil is None else np.column_stack([oil.legs.p_cap, oil.legs.p_rod])
            stroke = stroke_length(self.hydraulics, alpha) - self.hydraulics.length_min
            self.samples.append(SensorTruth(float(data.time), mean[:3], mean[3:], alpha,
                                            self.beta.copy(), stroke, p, drive))

    def _lock(self, jammed: np.ndarray) -> None:
        """Jammed pistons: their hips locked at the angle they have now (the joint's
        range shrunk to it, a hard limit constraint of the solver); the others free."""
        model, j = self.model, self._hip_jnt
        alpha = self.data.qpos[self.plant.hip_qpos]
        for i in range(4):
            if jammed[i] and not self._locked[i]:
                model.jnt_range[j[i]] = (alpha[i], alpha[i])
            elif not jammed[i] and self._locked[i]:
                model.jnt_range[j[i]] = self._hip_range[i]
        self._locked = np.array(jammed, dtype=bool)

    def read(self) -> PlantReading:
        """The plant's current reading."""
        plant, data, m = self.plant, self.data, self.machine
        sens = data.sensordata
        pose = sens[self._i_pose]
        pos = pose[0:3]
        R9 = self._R9
        self._mj.mju_quat2Mat(R9, pose[3:7])
        R = R9.reshape(3, 3).copy()
        twist = np.concatenate([pose[7:10] @ R, pose[10:13] @ R])  # R^T v, R^T w
        alpha = sens[self._i_alpha]
        state = State.from_arrays(pos, R, alpha, _NO_SPROCKET, self.initial.outrigger)
        norm = max(math.hypot(R[0, 0], R[1, 0]), 1e-9)
        if self._patch_kernel is not None:
            gap = np.empty(4)
            slip2 = self._patch_kernel(sens, self._i_patch, self._tkind, self._tparams,
                                       R[0, 0] / norm, R[1, 0] / norm, m.crawler_lengths,
                                       m.crawler_widths, m.sprocket_radii, self._track_speed,
                                       gap)
        else:
            patch = sens[self._i_patch].reshape(4, 4, 3)  # sprocket, velocity, x_C, z_C
            sprockets, vp, xc, zc = patch[0], patch[1], patch[2], patch[3]
            heads = self._heads
            heads[:, 0] = R[0, 0] / norm
            heads[:, 1] = R[1, 0] / norm
            ph, pn = plant.terrain.patch(sprockets[:, :2], heads, m.crawler_lengths,
                                         m.crawler_widths)
            gap = (sprockets[:, 2] - ph) * pn[:, 2] - m.sprocket_radii
            # Slip of each patch along its track's x and y (= z x x), as simulate_mujoco.
            rel = vp - self._track_speed[:, None] * xc
            slip2 = float(np.sum(np.sum(rel * xc, axis=1) ** 2)
                          + np.sum(np.sum(rel * cross_rows(zc, xc), axis=1) ** 2))
        stroke = stroke_length(self.hydraulics, alpha) - self.hydraulics.length_min
        return PlantReading(float(data.time), state, twist, self._ar.copy(), stroke,
                            self.bank.flow.copy(), gap, math.sqrt(slip2))


_NO_SPROCKET = np.zeros(4)
"""The reading's sprocket angles (its state's: the plant keeps them apart, ``beta``)."""


# ---------------------------------------------------------------------------
# The plant behind the engine protocol


class MujocoEngine(SampledEngine):
    """The MuJoCo plant of a scenario as an :class:`~quadcrawler.engines.interface.Engine`.

    A :class:`ClosedLoopPlant` (the oil drive with ``hydraulics = "pressure"``, the
    cylinder servos with ``"flow"``) on the scenario's ground with the injector's
    holes, sampling its sensors every ``sample_dt``; opening or resetting it
    settles the plant again (:meth:`ClosedLoopPlant.reset`).

    Parameters
    ----------
    scenario : Scenario
        Machine, terrain, initial pose.
    sensor_model : SensorModel
        Draws the readings (seeded by the caller).
    options : EngineOptions, optional
        ``hydraulics``, ``sample_dt``, ``plant_settings`` (``inner_dt`` is the
        kinematic engine's and not read; the plant steps at its own time step).
    injector : FaultSource, optional
        Faults in the plant and the sensors; a hole in the ground.

    Raises
    ------
    ValueError
        If ``options.initial_state`` is set: the plant settles from its built pose.
    """

    def __init__(self, scenario: Scenario, sensor_model: SensorModel,
                 options: EngineOptions | None = None,
                 injector: FaultSource | None = None) -> None:
        super().__init__(scenario, sensor_model, injector)
        opt = EngineOptions() if options is None else options
        if opt.initial_state is not None:
            raise ValueError("the MuJoCo engine settles from the scenario's rest pose: "
                             "initial_state is the kinematic engine's only")
        sc = (scenario if self.ground is scenario.terrain
              else dataclasses.replace(scenario, terrain=self.ground))
        self.plant = ClosedLoopPlant(sc, opt.plant_settings,
                                     drive="oil" if opt.hydraulics == "pressure" else "servo")
        self.plant.injector = injector
        self.sample_dt = sensor_model.spec.dt if opt.sample_dt is None else float(opt.sample_dt)
        self._reset()

    def _reset(self) -> None:
        self._reading = self.plant.reset()
        self.plant.start_sampling(self.sample_dt)

    @property
    def time(self) -> float:
        return float(self._reading.t)

    @property
    def oil(self) -> HydraulicLegs | None:
        return None if self.plant.oil is None else self.plant.oil.legs

    def truth(self) -> EngineTruth:
        r = self._reading
        return EngineTruth(float(r.t), r.state, np.array(r.gap, dtype=float),
                           np.array(r.twist_b, dtype=float), np.array(r.alpha_rate, dtype=float),
                           np.array(r.flow, dtype=float), float(r.slip), **self._oil_truth())

    def _standing(self) -> tuple[State, np.ndarray, np.ndarray | None]:
        # standing: the drives hold no torque (None without the shear-law contact)
        drive = None if self.plant.contact is None else np.zeros(4)
        return self._reading.state, self.plant.beta, drive

    def _take_samples(self) -> list[SensorTruth]:
        samples, self.plant.samples = self.plant.samples, []
        return samples

    def _advance(self, alpha_rate_cmd: np.ndarray, sprocket_rate_cmd: np.ndarray,
                 dt: float) -> None:
        self._reading = self.plant.step(alpha_rate_cmd, sprocket_rate_cmd, dt)
