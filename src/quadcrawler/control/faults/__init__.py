"""Faults of the machine in the closed loop: what they are, how injected, detected, judged.

* ``spec.py``: the fault kinds (six, and four physical faults of the oil) as frozen
  records and their sweep-file tables;
* ``injection.py``: :class:`FaultInjector` (both engines), :func:`terrain_with_hole`,
  :func:`check_fault_for_scenario`;
* ``detection.py``: :class:`FaultMonitor`, detectors on measurements only;
* ``outcome.py``: :func:`fault_outcome` (survived, detected, margin kept).
"""

from .detection import FaultEvent, FaultMonitor
from .injection import FaultInjector, check_fault_for_scenario, terrain_with_hole
from .outcome import contact_static_margin, fault_outcome
from .spec import (
    DETECTED_AS,
    FAULT_KINDS,
    HYDRAULIC_FAULTS,
    Fault,
    Hole,
    HydraulicLeak,
    ImuBias,
    PressureLoss,
    PumpPressureLoss,
    ReliefStuckOpen,
    SensorDropout,
    SpoolStuck,
    StuckCylinder,
    TrackStopped,
    fault_from_dict,
    fault_from_table,
)

__all__ = [
    "DETECTED_AS",
    "FAULT_KINDS",
    "HYDRAULIC_FAULTS",
    "Fault",
    "FaultEvent",
    "FaultInjector",
    "FaultMonitor",
    "Hole",
    "HydraulicLeak",
    "ImuBias",
    "PressureLoss",
    "PumpPressureLoss",
    "ReliefStuckOpen",
    "SensorDropout",
    "SpoolStuck",
    "StuckCylinder",
    "TrackStopped",
    "check_fault_for_scenario",
    "contact_static_margin",
    "fault_from_dict",
    "fault_from_table",
    "fault_outcome",
    "terrain_with_hole",
]
