"""quadcrawler: the differential-kinematic model of four-legged crawler machines.

The public API (everything the ``quadcrawler`` command does is callable
from here):

* machine description: :class:`Machine`, :class:`Leg`, :func:`load_machine`,
  :func:`machine_from_dict`;
* state: :class:`State`, :func:`pack_rates`, :func:`unpack_rates`;
* terrain: :class:`Terrain`, :class:`FlatTerrain`;
* kinematics (paper eqs. 1-13): :func:`sprocket_positions`,
  :func:`alpha_jacobians`, :func:`contact_frames`,
  :func:`constraint_jacobians`;
* solutions of the no-slip system: :func:`forward_twist`,
  :func:`inverse_rates`, :func:`posture_inverse`,
  :func:`coordinated_sprocket_rates`;
* scenarios and the kinematic simulator: :class:`Scenario`,
  :func:`load_scenario`, :func:`scenario_from_dict`, :func:`simulate`,
  :class:`SimulationResult`, :class:`Trajectory`;
* errors: :class:`InputError`.

Conventions (frames, signs, leg order) are in ``docs/conventions.md``.
"""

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
from .simulate import (
    ContactWarning,
    JointLimitEvent,
    JointLimitWarning,
    SimulationResult,
    initial_state,
    simulate,
    simulate_reference,
)
from .stability import (
    ExternalForce,
    StabilityMargins,
    StabilityResult,
    format_table,
    stability_analysis,
    stability_margins,
    stability_report,
)
from .state import State, pack_rates, unpack_rates
from .terrain import FlatTerrain, HeightmapTerrain, SlopeTerrain, StepTerrain, Terrain
from .trajectory import CSV_COLUMNS, Trajectory, read_trajectory_csv

__version__ = "0.1.0"

__all__ = [
    "CSV_COLUMNS",
    "DEFAULT_TASK",
    "LEG_NAMES",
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
