"""quadcrawler: the differential-kinematic model of four-legged crawler machines.

The public API (everything the ``quadcrawler`` command does is callable
from here):

* machine description: :class:`Machine`, :class:`Leg`, :func:`load_machine`,
  :func:`machine_from_dict`;
* state: :class:`State`, :func:`pack_rates`, :func:`unpack_rates`;
* terrain: :class:`Terrain`, :class:`FlatTerrain`, ...;
* kinematics (paper eqs. 1-13): :func:`sprocket_positions`,
  :func:`alpha_jacobians`, :func:`contact_frames`,
  :func:`constraint_jacobians`;
* solutions of the no-slip system: :func:`forward_twist`,
  :func:`inverse_rates`, :func:`posture_inverse`,
  :func:`coordinated_sprocket_rates`;
* scenarios and the kinematic simulator: :class:`Scenario`,
  :func:`load_scenario`, :func:`scenario_from_dict`, :func:`simulate`,
  :class:`SimulationResult`, :class:`Trajectory`;
* stability: :func:`stability_analysis`, :func:`stability_margins`, ...;
* errors: :class:`InputError`.

The domains with heavy or optional dependencies are subpackages, loaded on
first use (``import quadcrawler`` imports none of mujoco, dask, distributed,
pyarrow, matplotlib or numba): :mod:`quadcrawler.hydraulics`,
:mod:`quadcrawler.engines` (:mod:`quadcrawler.engines.kinematic`, the kinematic
simulator; :mod:`quadcrawler.engines.mujoco`, the MuJoCo plant),
:mod:`quadcrawler.control` (posture control, the estimator and faults),
:mod:`quadcrawler.stability`, :mod:`quadcrawler.hardware` (the machine on a CAN
bus), :mod:`quadcrawler.sweep`, :mod:`quadcrawler.verification`,
:mod:`quadcrawler.viz` and :mod:`quadcrawler.app` (the command and its reports).

This module is the facade of ``docs/architecture.md``: it imports only the
descriptions and the model (layers 0-4) when it is imported; every other name
(``_LAZY``) and subpackage (``_SUBPACKAGES``) is imported on first access
(PEP 562). Conventions (frames, signs, leg order) are in ``docs/conventions.md``.
"""

from __future__ import annotations

import importlib
from typing import Any

from .errors import InputError
from .kinematics import (
    ContactJacobians,
    alpha_jacobians,
    constraint_jacobians,
    contact_frames,
    sprocket_positions,
    sprocket_positions_world,
)
from .machine import LEG_NAMES, Leg, Machine, load_machine, machine_from_dict
from .model import (
    DEFAULT_TASK,
    TWIST_NAMES,
    PostureSolution,
    RateSolution,
    Solution,
    SprocketSolution,
    TwistSolution,
    coordinated_sprocket_rates,
    forward_twist,
    inverse_rates,
    posture_inverse,
)
from .scenario import InputProfile, Scenario, load_scenario, scenario_from_dict
from .soil import NAMED_SOILS, Soil
from .state import State, pack_rates, unpack_rates
from .terrain import FlatTerrain, HeightmapTerrain, SlopeTerrain, StepTerrain, Terrain
from .trajectory import CSV_COLUMNS, Trajectory, read_trajectory_csv

__version__ = "0.1.0"

_LAZY = {
    # name: module that defines it (imported on first access, PEP 562)
    "ContactWarning": ".engines.result",
    "JointLimitEvent": ".engines.result",
    "JointLimitWarning": ".engines.result",
    "SimulationResult": ".engines.result",
    "initial_state": ".contact",
    "simulate": ".engines.kinematic",
    "simulate_reference": ".engines.kinematic",
    "ExternalForce": ".stability",
    "StabilityMargins": ".stability",
    "StabilityResult": ".stability",
    "format_table": ".app.stability_report",
    "stability_analysis": ".stability",
    "stability_margins": ".stability",
    "stability_report": ".app.stability_report",
}
_SUBPACKAGES = ("app", "control", "engines", "hardware", "hydraulics", "stability", "sweep",
                "verification", "viz")


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    if name in _SUBPACKAGES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'quadcrawler' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY, *_SUBPACKAGES])


__all__ = [
    "CSV_COLUMNS",
    "DEFAULT_TASK",
    "LEG_NAMES",
    "NAMED_SOILS",
    "TWIST_NAMES",
    "ContactJacobians",
    "ContactWarning",
    "ExternalForce",
    "FlatTerrain",
    "HeightmapTerrain",
    "InputError",
    "InputProfile",
    "JointLimitEvent",
    "JointLimitWarning",
    "Leg",
    "Machine",
    "PostureSolution",
    "RateSolution",
    "Scenario",
    "SimulationResult",
    "SlopeTerrain",
    "Soil",
    "Solution",
    "SprocketSolution",
    "StabilityMargins",
    "StabilityResult",
    "State",
    "StepTerrain",
    "Terrain",
    "Trajectory",
    "TwistSolution",
    "alpha_jacobians",
    "constraint_jacobians",
    "contact_frames",
    "coordinated_sprocket_rates",
    "format_table",
    "forward_twist",
    "initial_state",
    "inverse_rates",
    "load_machine",
    "load_scenario",
    "machine_from_dict",
    "pack_rates",
    "posture_inverse",
    "read_trajectory_csv",
    "scenario_from_dict",
    "simulate",
    "simulate_reference",
    "sprocket_positions",
    "sprocket_positions_world",
    "stability_analysis",
    "stability_margins",
    "stability_report",
    "unpack_rates",
]
