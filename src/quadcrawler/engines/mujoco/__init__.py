"""The MuJoCo plant: an independent multibody model of the machine.

* ``settings.py``: :class:`PlantSettings` (time step, contact, servos, tracks);
* ``build.py``: the MJCF model of a machine (:func:`build_plant`,
  :func:`export_mjcf`) and rest poses;
* ``plant.py``: the compiled plant and its indices (:class:`MujocoPlant`);
* ``ground.py``: the scenario's terrain as MuJoCo geoms (planes, boxes, height fields);
* ``run.py``: open-loop runs under a scenario's inputs (:func:`simulate_mujoco`);
* ``closed_loop.py``: the plant stepped by a controller (:class:`ClosedLoopPlant`);
* ``track_contact.py``: the track-ground shear law (:class:`ShearContact`), the
  default contact: Bekker / Janosi-Hanamoto per track segment, forces applied
  between ``mj_step1`` and ``mj_step2``;
* ``render.py``: headless video and stills
(:func:`~quadcrawler.engines.mujoco.render.render_video`).

``mujoco`` is imported when a plant is first built, not when this package is.
"""

from .build import build_plant, export_mjcf, rest_state, terrain_rest_state
from .closed_loop import ClosedLoopPlant, PlantReading
from .ground import add_ground, ground_heights
from .plant import MujocoPlant
from .run import plant_realtime_factor, simulate_mujoco
from .settings import CONTACT_MODELS, TRACK_MODELS, PlantSettings, ShearLawSettings
from .track_contact import ShearContact

__all__ = [
    "CONTACT_MODELS",
    "TRACK_MODELS",
    "ClosedLoopPlant",
    "MujocoPlant",
    "PlantReading",
    "PlantSettings",
    "ShearContact",
    "ShearLawSettings",
    "add_ground",
    "build_plant",
    "export_mjcf",
    "ground_heights",
    "plant_realtime_factor",
    "rest_state",
    "simulate_mujoco",
    "terrain_rest_state",
]
