"""Posture control: the QP controller, the closed loop on any engine, the course, faults.

* ``controller.py``: :class:`Controller` (one bounded QP per step) and its
  settings, reference and command types; its compiled step in ``_kernels.py``;
  ``ground_inputs.py``: what it makes of the ground (no-slip rows, warp gaps);
* the sensors themselves (:class:`SensorModel` turning truth into
  :class:`SensorFrame` readings) are the model layer's :mod:`quadcrawler.sensors`;
  ``guards.py``: the measurement check (:func:`check_frame`); ``estimator.py``:
  the :class:`Estimator` (attitude EKF, support plane, odometry, contact) and its
  :class:`Estimate`; ``estimator_check.py``: its NEES consistency on a seeded run;
* ``closed_loop.py``: :func:`run_closed_loop` against any engine of the engine
  protocol (:class:`~quadcrawler.engines.interface.Engine`: the kinematic engine,
  the MuJoCo plant, or one the caller opens), and the run's record
  :class:`ControlRun` (``run_record.py``, with its
  :class:`~quadcrawler.control.run_record.RunRecorder`);
* ``metrics.py``: :func:`control_metrics` (controlled against passive);
* ``course.py``: the shipped course's height map (:func:`course_heightmap`);
* ``timing.py``: the controller step's timing for the benchmark;
* ``faults/``: fault specification, injection, detection and outcome.
"""

from ..sensors import CHANNELS, SensorFrame, SensorModel, frames_from_trajectory
from .closed_loop import (
    ENGINES,
    ControlConfig,
    ControlRun,
    control_config,
    operator_command,
    run_closed_loop,
    skid_steer_rates,
)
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
    "check_frame",
    "control_config",
    "control_metrics",
    "course_heightmap",
    "estimator_consistency",
    "frames_from_trajectory",
    "guard_limits",
    "operator_command",
    "run_closed_loop",
    "run_metrics",
    "skid_steer_rates",
    "write_course_heightmap",
]
