"""The kinematic simulator: the paper's model integrated under a scenario's inputs.

* :func:`simulate`: the compiled simulator (``simulator.py``; its kernels live in
  ``quadcrawler/_kernels.py``);
* :func:`simulate_reference`: the plain NumPy simulator it is tested against
  (``reference.py``);
* ``stepped.py``: the same model stepped command by command behind the engine
  protocol (:class:`~quadcrawler.engines.kinematic.stepped.KinematicEngine`, the
  closed loop's kinematic engine; not imported here: it loads numba).

The two simulators return a :class:`~quadcrawler.engines.result.SimulationResult`,
the run-result type the MuJoCo plant returns too; all three start from
:func:`~quadcrawler.contact.initial_state`.
"""

from ...contact import initial_state
from ..result import (
    ContactWarning,
    JointLimitEvent,
    JointLimitWarning,
    SimulationResult,
)
from .reference import simulate_reference
from .simulator import simulate

__all__ = [
    "ContactWarning",
    "JointLimitEvent",
    "JointLimitWarning",
    "SimulationResult",
    "initial_state",
    "simulate",
    "simulate_reference",
]
