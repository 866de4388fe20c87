"""Hips driven by oil: the cylinder force through the linkage, in place of the position servo.

:class:`OilDrive` is the plant's hydraulic actuator (issue 14). Each plant step
it reads the hip angles and rates, advances the pressure model
(:class:`quadcrawler.hydraulics.pressure.HydraulicLegs` with the pistons driven by the
multibody state) with the spool commands, and applies to each hip the
generalised force of its cylinder, ``tau = (p_A A_A - p_B A_B - b xdot) dL/dalpha``
(virtual work on the joint angle), as ``qfrc_applied``. The hip position and
velocity servos of the model are switched off (their gains zeroed) while the
drive is engaged and restored when it is released; the ground and track
contact are not touched.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ...hydraulics import _kernels as hk
from ...hydraulics.pressure import HydraulicLegs
from ...hydraulics.system import HydraulicSystem, stroke_jacobian, stroke_length

__all__ = ["OilDrive"]


class OilDrive:
    """The four hip cylinders of a MuJoCo plant on the pressure model (mutable).

    Parameters
    ----------
    plant : MujocoPlant
        With ``hip_qpos``, ``hip_dof``, ``act_pos``, ``act_vel``.
    hyd : HydraulicSystem
    h : float, s
        Plant step.
    compiled : bool
    """

    def __init__(self, plant: Any, hyd: HydraulicSystem, h: float, *,
                 compiled: bool = True) -> None:
        self.plant = plant
        self.hyd = hyd
        self.legs = HydraulicLegs(hyd, h, compiled=compiled)
        model = plant.model
        acts = np.concatenate([plant.act_pos, plant.act_vel])
        self._acts = acts
        self._gain = model.actuator_gainprm[acts].copy()
        self._bias = model.actuator_biasprm[acts].copy()
        self.engaged = False
        self.torque = np.zeros(4)
        self._lin = np.ascontiguousarray(np.column_stack(
            [hyd.a, hyd.c, hyd.theta0, hyd.length_min]), dtype=float)
        self._iq = np.ascontiguousarray(plant.hip_qpos, dtype=np.int64)
        self._idof = np.ascontiguousarray(plant.hip_dof, dtype=np.int64)
        self._scratch = np.zeros((3, 4))

    def engage(self, data: Any, hold_torque: np.ndarray) -> None:
        """Switch the servos off and hold ``hold_torque`` (N m, the hips' torques now) by oil."""
        model = self.plant.model
        model.actuator_gainprm[self._acts] = 0.0
        model.actuator_biasprm[self._acts] = 0.0
        alpha = data.qpos[self.plant.hip_qpos]
        g = stroke_jacobian(self.hyd, alpha)
        self.legs.reset()
        self.legs.hold(stroke_length(self.hyd, alpha) - self.hyd.length_min,
                       np.asarray(hold_torque, dtype=float) / g)
        self.engaged = True

    def release(self) -> None:
        """Give the hips back to the servos (their gains restored), no oil force."""
        model = self.plant.model
        model.actuator_gainprm[self._acts] = self._gain
        model.actuator_biasprm[self._acts] = self._bias
        self.engaged = False

    def apply(self, data: Any, spool_cmd: np.ndarray) -> np.ndarray:
        """Advance the oil one plant step and set the hips' forces; returns them, N m (4,).

        One compiled call (:func:`quadcrawler.hydraulics._kernels.drive_step`:
        linkage, dead time, the pressure model, the forces), held to
        :meth:`apply_reference` by the tests.

        Parameters
        ----------
        data : MjData
        spool_cmd : ndarray, shape (4,), fraction of spool stroke (+ extends)
        """
        legs = self.legs
        hk.drive_step(legs.PL, legs.PG, legs.S, legs.PS, legs.O, legs.queue, legs.head,
                      np.asarray(spool_cmd, dtype=float), self._lin, data.qpos, data.qvel,
                      data.qfrc_applied, self._iq, self._idof, legs.dt, legs.n_sub,
                      self.hyd.circuit.viscous_friction, self._scratch, self.torque)
        return self.torque

    def apply_reference(self, data: Any, spool_cmd: np.ndarray) -> np.ndarray:
        """:meth:`apply` in plain NumPy on :class:`HydraulicLegs` (for the tests)."""
        plant, hyd = self.plant, self.hyd
        alpha = data.qpos[plant.hip_qpos]
        rate = data.qvel[plant.hip_dof]
        g = stroke_jacobian(hyd, alpha)
        x = stroke_length(hyd, alpha) - hyd.length_min
        v = g * rate
        force = self.legs.step_driven(x, v, spool_cmd) - hyd.circuit.viscous_friction * v
        self.torque = force * g
        data.qfrc_applied[plant.hip_dof] = self.torque
        return self.torque
