"""The paper's model stepped command by command: :class:`KinematicEngine`.

The kinematic engine of the closed loop: the model advanced in fixed inner steps
(``inner_dt`` of :class:`~quadcrawler.engines.interface.EngineOptions`, 2 ms by
default, or the largest shorter one that divides the sensor sample period) with the joint
rates the cylinders deliver (the pressure model
:class:`~quadcrawler.hydraulics.pressure.PressureCylinderBank` or the ideal flow
source :class:`~quadcrawler.hydraulics.system.CylinderBank`) and the commanded
sprocket rates, the twist from the forward model (least squares on the no-slip
rows, paper eq. 7), the attitude integrated on SO(3), and the pose put back on the
ground once per command (:func:`quadcrawler.contact.project_to_contact`, correction
``"pose"``: the legs move only as the cylinders move them).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ..._kernels import machine_params
from ...contact import initial_state, project_to_contact
from ...hydraulics.pressure import (
    SPOOL_MIN_FLOW_SHARE,
    PressureCylinderBank,
    support_weights,
)
from ...hydraulics.system import CylinderBank, stroke_length
from ...kinematics import contact_gaps, contact_planes
from ...machine import machine_hydraulics
from ...no_slip import no_slip_rows
from ...rotations import expm_so3, log_so3
from ...sensors import G_A, SensorModel, SensorTruth
from ...state import State
from ..interface import EngineOptions, EngineTruth, FaultSource, SampledEngine

if TYPE_CHECKING:
    from ...hydraulics.pressure import HydraulicLegs
    from ...scenario import Scenario

__all__ = ["KinematicEngine"]


class KinematicEngine(SampledEngine):
    """The paper's model stepped with the cylinders' rates (see the module docstring).

    An :class:`~quadcrawler.engines.interface.Engine`. Its sensor samples (one
    :class:`~quadcrawler.sensors.SensorTruth` per sample period): the gyro from the
    attitude's change over the sample period (so it holds the contact correction's
    rotation too), the specific force from the change of the model's velocity in {A}
    over it plus gravity, the hip and sprocket angles, strokes and, with the pressure
    model, the chamber pressures (against the legs' static loads with four crawlers
    down: the kinematic engine's pressures carry no warp, so its warp feedback reads
    none; over a hole each crawler's share fades with its contact gap,
    :func:`~quadcrawler.hydraulics.pressure.support_weights`); its drives hold no
    torque (its statics carry no track force).

    Parameters
    ----------
    scenario : Scenario
        Machine, terrain, initial pose.
    sensor_model : SensorModel
        Draws the readings (seeded by the caller).
    options : EngineOptions, optional
        ``hydraulics``, ``inner_dt``, ``sample_dt``, ``initial_state``
        (``plant_settings`` is the MuJoCo plant's and not read).
    injector : FaultSource, optional
        Faults in the plant and the sensors; a hole makes contact one-sided (a crawler
        over it hangs; the machine rests on three).
    compiled : bool
        On the pressure model without an injector, each period is one compiled call
        (:func:`quadcrawler.engines.kinematic._kernels.advance_period`); False, or the
        flow source, or faults: the NumPy steps below (the reference).
    """

    def __init__(self, scenario: Scenario, sensor_model: SensorModel,
                 options: EngineOptions | None = None,
                 injector: FaultSource | None = None, *, compiled: bool = True) -> None:
        super().__init__(scenario, sensor_model, injector)
        opt = EngineOptions() if options is None else options
        self.m = self.machine
        self.terrain = self.ground  # the ground itself
        self._P = machine_params(self.m)  # for the compiled no-slip rows
        self.unilateral = injector is not None and injector.one_sided_contact
        sample_dt = sensor_model.spec.dt if opt.sample_dt is None else float(opt.sample_dt)
        every = math.ceil(sample_dt / opt.inner_dt - 1e-9)  # inner steps per sensor sample
        self.inner_dt = sample_dt / every
        self.sample_every = every
        self.pressure = opt.hydraulics == "pressure"  # "flow": the ideal flow source
        self.initial = initial_state(scenario) if opt.initial_state is None else opt.initial_state
        self.compiled = compiled
        self._reset()

    def _reset(self) -> None:
        state0 = self.initial
        limits = (self.m.alpha_lower, self.m.alpha_upper)
        if self.pressure:  # the pressure model (issue 14)
            self.bank: Any = PressureCylinderBank(self.m, machine_hydraulics(self.m), limits,
                                                  self.inner_dt, state0.alpha)
        else:
            self.bank = CylinderBank(machine_hydraulics(self.m), limits, self.inner_dt)
        self.p = state0.position_a.copy()
        self.R = state0.R_ab.copy()
        self.alpha = state0.alpha.copy()
        self.beta = state0.beta.copy()
        self.e = state0.outrigger.copy()
        self.t = 0.0
        self.twist = np.zeros(6)
        self.residual = 0.0
        self.ar = np.zeros(4)
        self.samples: list[SensorTruth] = []
        self._count = 0
        self._R_s = self.R.copy()  # attitude and velocity at the last sample
        self._v_s = np.zeros(3)
        self._gaps: np.ndarray | None = None  # of the state now, where the kernel gave them
        self._fast = (self.compiled and self.pressure and self.injector is None
                      and self.bank.legs.compiled)
        if self._fast:
            self._setup_kernel()

    def _setup_kernel(self) -> None:
        """The compiled period's arrays (allocated once per reset)."""
        from ..._kernels import GEO_SIZE, WS_SIZE
        from ._kernels import SAMPLE_SIZE, statics_params

        kind, tparams = self.terrain.kernel_params()
        self._tkind = int(kind)
        self._tparams = np.ascontiguousarray(tparams, dtype=float)
        self._Pk = machine_params(self.m, self.e)
        self._sc = np.array([self.t, 0.0, float(self._count)])
        self._rs = np.concatenate([self._R_s.reshape(9), self._v_s])
        self._bank_out = np.zeros((3, 4))
        self._work = np.zeros(GEO_SIZE + WS_SIZE + 60)
        self._gap_buf = np.zeros(4)
        self._rows = np.zeros((64, SAMPLE_SIZE))
        self._SP, self._SG = statics_params(self.m)
        self._load, self._mass = np.zeros(4), np.zeros(4)

    # -- the engine's state ------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.t)

    @property
    def oil(self) -> HydraulicLegs | None:
        return self.bank.legs if self.pressure else None

    def state(self) -> State:
        """The true :class:`~quadcrawler.state.State` now."""
        return State.from_arrays(self.p, self.R, self.alpha, self.beta, self.e)

    def gaps(self) -> np.ndarray:
        """Contact gaps (m, (4,)) of the true state on the ground."""
        if self._gaps is not None:
            return self._gaps.copy()
        return contact_gaps(self.m, self.state(), self.terrain)

    def truth(self) -> EngineTruth:
        return EngineTruth(float(self.t), self.state(), self.gaps(),
                           np.array(self.twist, dtype=float), np.array(self.ar, dtype=float),
                           np.array(self.bank.flow, dtype=float), float(self.residual),
                           **self._oil_truth())

    def _standing(self) -> tuple[State, np.ndarray, np.ndarray | None]:
        st = self.state()
        return st, st.beta, np.zeros(4)

    def _take_samples(self) -> list[SensorTruth]:
        samples, self.samples = self.samples, []
        return samples

    # -- stepping ----------------------------------------------------------------------
    def _sample(self) -> None:
        dt = self.sample_every * self.inner_dt
        v_a = self.R @ self.twist[:3]
        gyro = log_so3(self._R_s.T @ self.R) / dt
        f_b = self.R.T @ ((v_a - self._v_s) / dt - G_A)
        self._R_s, self._v_s = self.R.copy(), v_a
        hyd = self.bank.hyd if self.pressure else machine_hydraulics(self.m)
        stroke = stroke_length(hyd, self.alpha) - hyd.length_min
        p = (np.column_stack([self.bank.legs.p_cap, self.bank.legs.p_rod]) if self.pressure
             else None)
        # the kinematic engine's statics carry no track force: its drives hold no torque
        self.samples.append(SensorTruth(self.t, gyro, f_b, self.alpha.copy(), self.beta.copy(),
                                        stroke, p, np.zeros(4)))

    def _forward(self, ar: np.ndarray, br: np.ndarray) -> tuple[np.ndarray, float]:
        A = no_slip_rows(self.m, self.state(), self.terrain, self._P)
        L = A[:, :, :6].reshape(12, 6)
        rhs = -np.einsum("ijk,k->ij", A[:, :, 6:], ar).reshape(12)
        rhs[0::3] += self.m.sprocket_radii * br
        twist = np.linalg.solve(L.T @ L, L.T @ rhs)
        return twist, float(np.linalg.norm(L @ twist - rhs))

    def _advance(self, alpha_rate_cmd: np.ndarray, sprocket_rate: np.ndarray,
                 duration: float) -> None:
        n = max(1, int(round(duration / self.inner_dt)))
        if self._fast:
            self._advance_compiled(alpha_rate_cmd, sprocket_rate, n)
            return
        self._gaps = None
        h = self.inner_dt
        inj = self.injector
        if self.pressure:  # the legs' static loads, once per command: four crawlers down,
            # or over a hole each crawler's support fading with its gap (support_weights)
            self.bank.set_load(self.alpha, support_weights(self.gaps()) if self.unilateral
                               else None)
        for _ in range(n):
            if self.pressure and inj is not None:  # physical faults in the oil
                inj.hydraulics(self.t, self.bank.legs)
            ar = self.bank.step(self.alpha, alpha_rate_cmd)
            br = sprocket_rate
            if inj is not None:
                t = self.t
                ar = inj.joint_rates(t, ar, self.bank.flow)
                br = inj.sprocket_rates(t, sprocket_rate)
            twist, res = self._forward(ar, br)
            self.p = self.p + self.R @ twist[:3] * h
            self.R = self.R @ expm_so3(twist[3:] * h)
            self.alpha = np.clip(self.alpha + ar * h, self.m.alpha_lower, self.m.alpha_upper)
            self.beta = self.beta + br * h
            self.twist, self.residual, self.ar = twist, res, ar
            self.t = self.t + h
            self._count += 1
            if self.sample_every and self._count % self.sample_every == 0:
                self._sample()
        before = self.state()
        st, _ = project_to_contact(self.m, before, self.terrain, "pose", 1)
        if self.unilateral:
            st = self._rest_on_three(before, st)
        self.p, self.R = st.position_a.copy(), st.R_ab.copy()

    def _advance_compiled(self, alpha_rate_cmd: np.ndarray, sprocket_rate: np.ndarray,
                          n: int) -> None:
        """:meth:`_advance` in one call of the compiled period (same steps and samples)."""
        from ._kernels import advance_period, four_down_loads

        bank, legs = self.bank, self.bank.legs
        # the legs' static loads, once per command, four crawlers down (bank.set_load's)
        four_down_loads(self._SP, self._SG, bank._BP, self.alpha, self._load, self._mass)
        bank.load, bank.mass = self._load.copy(), self._mass.copy()
        if n // self.sample_every + 1 > self._rows.shape[0]:  # sample_every >= 1
            self._rows = np.zeros((n // self.sample_every + 1, self._rows.shape[1]))
        twist, ar = np.empty(6), np.empty(4)
        ns = advance_period(
            n, self.inner_dt, self.sample_every, self._Pk, self._tkind, self._tparams,
            bank._BP, bank._BG, SPOOL_MIN_FLOW_SHARE, bank.alpha_lower, bank.alpha_upper,
            legs.PL, legs.PG, legs.S, legs.PS, legs.queue, legs.head,
            self._load, self._mass, legs.jammed, legs.dt, legs.n_sub,
            legs.O, np.ascontiguousarray(alpha_rate_cmd, dtype=float),
            np.ascontiguousarray(sprocket_rate, dtype=float), self.p, self.R, self.alpha,
            self.beta, twist, ar, self._sc, self._rs, self._bank_out, self._rows,
            self._gap_buf, self._work)
        self.twist, self.ar = twist, ar
        self.t, self.residual, self._count = float(self._sc[0]), float(self._sc[1]), int(
            self._sc[2])
        bank.speed, bank.flow = self._bank_out[1].copy(), self._bank_out[2].copy()
        self._gaps = self._gap_buf.copy()
        if ns:  # the period's samples: views of one copy of their rows
            block = self._rows[:ns].copy()
            pressure = block[:, 19:27].reshape(ns, 2, 4).transpose(0, 2, 1).copy()
            for i in range(ns):  # (its drives hold no torque: its statics carry no track force)
                row = block[i]
                self.samples.append(SensorTruth(float(row[0]), row[1:4], row[4:7], row[7:11],
                                                row[11:15], row[15:19], pressure[i],
                                                np.zeros(4)))

    def _rest_on_three(self, before: State, four: State) -> State:
        """One-sided contact: if the least-squares pose leaves one crawler clearly
        above the ground, put the pose on the other three instead (one Gauss-Newton
        step on their gaps, the pose variables of :func:`project_to_contact`), as
        long as the fourth then stays above ground."""
        from scipy.spatial.transform import Rotation

        g4 = contact_gaps(self.m, four, self.terrain)
        if np.ptp(g4) < 1e-3:
            return four
        s_a, heights, normals = contact_planes(self.m, before, self.terrain)
        g = (s_a[:, 2] - heights) * normals[:, 2] - self.m.sprocket_radii
        j = int(np.argmax(g))  # the crawler whose ground fell away the most
        r_a = s_a - before.position_a
        rxn = np.cross(r_a, normals)
        G = np.column_stack([normals[:, 2], rxn[:, 0], rxn[:, 1]])
        keep = np.arange(4) != j
        try:
            d = np.linalg.solve(G[keep], -g[keep])
        except np.linalg.LinAlgError:
            return four
        p = before.position_a.copy()
        p[2] += d[0]
        R = Rotation.from_rotvec([d[1], d[2], 0.0]).as_matrix() @ before.R_ab
        three = State(p, R, before.alpha, before.beta, before.outrigger)
        if contact_gaps(self.m, three, self.terrain)[j] < 0.0:
            return four
        return three

