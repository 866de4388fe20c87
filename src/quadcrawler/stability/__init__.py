"""Static rollover stability: mass model, support polygon, margins, tip-over angles.

* ``support.py``: :func:`mass_model`, :func:`support_polygon` (patch or axle support);
* ``measures.py``: static margin, force-angle measure, NESM, tip-over angles;
* ``analysis.py``: :func:`stability_analysis` (all of them for one state),
  sweeps over tilt and outrigger, :func:`rest_on_terrain`, :func:`start_state`;
* ``fast.py``: :func:`stability_margins`, compiled for control loops;

Definitions and references are in ``docs/stability.md``.
"""

from .analysis import (
    OutriggerSweep,
    StabilityResult,
    TiltSweep,
    outrigger_sweep,
    rest_on_terrain,
    stability_analysis,
    start_state,
    tilt_sweep,
)
from .fast import StabilityMargins, stability_margins
from .measures import (
    CriticalEdge,
    EnergyMargin,
    ExternalForce,
    ForceAngleMargin,
    StaticMargin,
    TipoverAngles,
    energy_stability_margin,
    force_angle_stability,
    heading_frame,
    static_margin,
    tilted_gravity,
    tipover_angles,
)
from .support import (
    DIRECTIONS,
    SUPPORTS,
    MassModel,
    SupportPolygon,
    center_of_gravity_b,
    mass_model,
    support_polygon,
)

__all__ = [
    "DIRECTIONS",
    "SUPPORTS",
    "CriticalEdge",
    "EnergyMargin",
    "ExternalForce",
    "ForceAngleMargin",
    "MassModel",
    "OutriggerSweep",
    "StabilityMargins",
    "StabilityResult",
    "StaticMargin",
    "SupportPolygon",
    "TiltSweep",
    "TipoverAngles",
    "center_of_gravity_b",
    "energy_stability_margin",
    "force_angle_stability",
    "heading_frame",
    "mass_model",
    "outrigger_sweep",
    "rest_on_terrain",
    "stability_analysis",
    "stability_margins",
    "start_state",
    "static_margin",
    "support_polygon",
    "tilt_sweep",
    "tilted_gravity",
    "tipover_angles",
]
