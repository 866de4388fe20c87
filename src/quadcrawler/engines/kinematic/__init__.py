"""The kinematic simulator: the paper's model integrated under a scenario's inputs.

* :func:`simulate`: the compiled simulator (``engine.py``; its kernels live in
  ``quadcrawler/_kernels.py``);
* :func:`simulate_reference`: the plain NumPy simulator it is tested against
  (``reference.py``).

Both return a :class:`~quadcrawler.engines.result.SimulationResult`, the run-result
type the MuJoCo plant returns too; both start from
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
