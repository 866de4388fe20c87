"""The compiled MuJoCo plant and the indices to drive and read it: :class:`MujocoPlant`.

Built by :func:`quadcrawler.engines.mujoco.build.build_plant`; read by the runs
(``run.py``, ``closed_loop.py``) and the ground (``ground.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...constants import GRAVITY
from ...machine import Machine
from ...soil import RIGID, Soil
from ...state import State
from ...terrain import FlatTerrain, Terrain
from .settings import PlantSettings
from .track_contact import ShearContact

__all__ = ["MujocoPlant"]


@dataclass(frozen=True, eq=False)
class MujocoPlant:
    """A compiled plant and the indices to drive and read it.

    The :class:`mujoco.MjModel` is the only mutable part (its belt speeds
    ``geom_surfacevel`` are the track inputs of the ``"surfacevel"`` model).

    Attributes
    ----------
    machine : Machine
    settings : PlantSettings
    model : mujoco.MjModel
    spec : mujoco.MjSpec
        The specification it was compiled from (for MJCF export).
    rest : State
        The state the plant was built in (its ``qpos0``).
    servo_kp, servo_kv, torque_limit : ndarray, shape (4,)
        Hip servo gains (N m/rad, N m s/rad) and torque limits (N m).
    hip_qpos, hip_dof : ndarray of int, shape (4,)
        qpos and dof addresses of the hips.
    act_pos, act_vel : ndarray of int, shape (4,)
        Actuator indices of the hip position and velocity servos.
    act_roller : ndarray of int, shape (4, n_rollers)
        Actuator indices of the rollers (empty for ``"surfacevel"``).
    roller_radius : float, m
    track_geoms : ndarray of int, shape (4,)
        Contact box geoms of the crawlers.
    sensor_slices : dict of str to slice
        Where each recorded quantity lies in ``sensordata``.
    terrain : Terrain
        The ground the plant was built on.
    ground : dict
        How it was built (:func:`~quadcrawler.engines.mujoco.ground.add_ground`).
    soil : Soil
        The ground's soil (the shear-law contact uses it).
    """

    machine: Machine
    settings: PlantSettings
    model: Any
    spec: Any
    rest: State
    servo_kp: np.ndarray
    servo_kv: np.ndarray
    torque_limit: np.ndarray
    hip_qpos: np.ndarray
    hip_dof: np.ndarray
    act_pos: np.ndarray
    act_vel: np.ndarray
    act_roller: np.ndarray
    roller_radius: float
    track_geoms: np.ndarray
    sensor_slices: dict[str, slice] = field(default_factory=dict)
    terrain: Terrain = field(default_factory=FlatTerrain)
    ground: dict[str, Any] = field(default_factory=dict)
    soil: Soil = RIGID

    def contact(self, data: Any) -> ShearContact | None:
        """The shear-law contact bound to ``data`` (None for MuJoCo contacts).

        Create it after the model's timestep is final.
        """
        if self.settings.contact_model != "shear":
            return None
        return ShearContact(self.model, data, self.machine, self.terrain, self.soil,
                            self.settings, gravity=GRAVITY)
