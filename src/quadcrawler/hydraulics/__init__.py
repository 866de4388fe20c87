"""The leg hydraulics: cylinders and circuit, linkage, flow source, statics, pressure model.

The hydraulic components of a machine, described and computed on their own; they
see the machine only as a type (``TYPE_CHECKING``), so the machine file's reader
(:mod:`quadcrawler.machine`) builds on them without a loop.

* ``system.py``: the parameters (:class:`HydraulicSystem`: :class:`Cylinder` per
  leg, :class:`Circuit`, pump) read from a machine file's ``[hydraulics]`` and
  ``[leg.cylinder]`` tables, the cylinder linkage (stroke against the hip angle),
  pump sharing and the ideal flow source (:class:`CylinderBank`);
* ``statics.py``: static loads, holding pressures, the bore rule, whether a
  machine can stand on its reliefs;
* ``pressure.py``: the pressure model (chamber pressures, spool valve,
  load-sensing pump, reliefs, counterbalance valves): the NumPy reference step,
  the state :class:`~quadcrawler.hydraulics.pressure.HydraulicLegs`, the
  kinematic engine's bank; its compiled step in ``_kernels.py`` (numba);
* ``sheet.py``: the sizing sheet's computation
  (:func:`~quadcrawler.hydraulics.sheet.hydraulic_sheet`); its table, plots and
  JSON are written by :mod:`quadcrawler.app.hydraulics_sheet`.

Importing this package loads the parameters, the linkage and the statics only
(NumPy); ``pressure`` and ``sheet`` load numba and are imported by their names.
Equations in ``docs/control.md`` ("Pressure model").
"""

from .statics import StaticLoads, standing_problem, static_loads
from .system import (
    BAR,
    LPM,
    Circuit,
    Cylinder,
    CylinderBank,
    HydraulicSystem,
    hydraulics_from_tables,
    stroke_jacobian,
    stroke_length,
)

__all__ = [
    "BAR",
    "LPM",
    "Circuit",
    "Cylinder",
    "CylinderBank",
    "HydraulicSystem",
    "StaticLoads",
    "hydraulics_from_tables",
    "standing_problem",
    "static_loads",
    "stroke_jacobian",
    "stroke_length",
]
