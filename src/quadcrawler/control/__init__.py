"""Posture control: the QP controller, the closed loop on either engine, the course, faults.

* ``controller.py``: :class:`Controller` (one bounded QP per step) and its
  settings, measurement, reference and command types; its compiled step in
  ``_kernels.py``;
* ``measurement.py``: the legacy ``[control]`` noise keys (:class:`SensorNoise`);
* ``sensors.py``: seeded sensor models (:class:`SensorModel`) turning truth into
  :class:`SensorFrame` readings; ``guards.py``: the measurement check
  (:func:`check_frame`); ``estimator.py``: the :class:`Estimator` (attitude EKF,
  support plane, odometry, contact) and its :class:`Estimate`;
  ``estimator_check.py``: its NEES consistency on a seeded run;
* ``closed_loop.py``: :func:`run_closed_loop` against the kinematic engine or
  the MuJoCo plant, and the run's record :class:`ControlRun`;
* ``engines/interface.py``: the one stepping interface of both engines
  (``SimulatedEngine``: ``write(JointCommand)``, ``advance(dt)``, ``read()``
  -> sensor frames; the truth apart), which the closed loop and the bus's
  ECU plant step;
* ``metrics.py``: :func:`control_metrics` (controlled against passive);
* ``course.py``: the shipped course's height map (:func:`course_heightmap`);
* ``timing.py``: the controller step's timing for the benchmark;
* ``faults/``: fault specification, injection, detection and outcome.
"""

from ..sensors import CHANNELS, SensorFrame, SensorModel, frames_from_trajectory
from .closed_loop import ENGINES, ControlConfig, ControlRun, control_config, run_closed_loop
from .controller import (
    QP_SOLVERS,
    ControlCommand,
    Controller,
    ControllerSettings,
    Degradation,
    InterlockEvent,
    Reference,
)
from .course import course_heightmap, write_course_heightmap
from .estimator import Estimate, Estimator, EstimatorSettings
from .estimator_check import ConsistencyResult, estimator_consistency
from .guards import GuardLimits, check_frame, guard_limits
from .measurement import SensorNoise
from .metrics import control_metrics, run_metrics

__all__ = [
    "CHANNELS",
    "ENGINES",
    "QP_SOLVERS",
    "ConsistencyResult",
    "ControlCommand",
    "ControlConfig",
    "ControlRun",
    "Controller",
    "ControllerSettings",
    "Degradation",
    "Estimate",
    "Estimator",
    "EstimatorSettings",
    "GuardLimits",
    "InterlockEvent",
    "Reference",
    "SensorFrame",
    "SensorModel",
    "SensorNoise",
    "check_frame",
    "control_config",
    "control_metrics",
    "course_heightmap",
    "estimator_consistency",
    "frames_from_trajectory",
    "guard_limits",
    "run_closed_loop",
    "run_metrics",
    "write_course_heightmap",
]
