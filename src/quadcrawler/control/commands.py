"""What one controller step answers and what it reports: the operator's
:class:`Reference`, the :class:`ControlCommand`, :class:`Degradation` (faults to work
around), :class:`InterlockEvent` and :class:`SafeStateEvent`.

Plain data, kept apart from :mod:`.controller` (which re-exports them) so that the
controller module holds the settings and the step.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ControlCommand",
    "Degradation",
    "InterlockEvent",
    "Reference",
    "SafeStateEvent",
    "interlock_cause",
]


@dataclass(frozen=True)
class Reference:
    """The operator's command (forward speed, yaw rate) and the wanted posture at one step.

    Attributes
    ----------
    roll, pitch : float, rad
    height : float, m
        Of the {B} origin above the estimated support plane, vertically.
    forward_speed : float, m/s
        Along x_B.
    yaw_rate : float, rad/s
        ZYX heading rate (+ turns left, towards y_A); the tracks skid-steer.
    roll_rate, pitch_rate, height_rate : float
        Feed-forward of a tracked profile (rad/s, m/s; zero to hold).
    """

    roll: float = 0.0
    pitch: float = 0.0
    height: float = 0.0
    forward_speed: float = 0.0
    yaw_rate: float = 0.0
    roll_rate: float = 0.0
    pitch_rate: float = 0.0
    height_rate: float = 0.0


@dataclass(eq=False)
class ControlCommand:
    """One step's answer.

    :meth:`.controller.Controller.step` fills the same object every step (its arrays in
    place: the step allocates nothing); :meth:`copy` what is to be kept.

    Attributes
    ----------
    alpha_rate : ndarray, shape (4,), rad/s
        Joint-rate command for the valves.
    sprocket_rate : ndarray, shape (4,), rad/s
        Coordinated sprocket rates (x_C rows of the no-slip system met).
    twist_b : ndarray, shape (6,)
        The platform twist the solve predicts, [v (m/s); w (rad/s)] in {B}.
    lower, upper : ndarray, shape (4,), rad/s
        The QP's bounds on ``alpha_rate``.
    pump_rows : ndarray, shape (16, 4)
        Rows G of ``G alpha_rate <= pump_bound``.
    pump_bound : float, m^3/s
    slip_residual : float, m/s
        Norm of the y_C and z_C rows' residual at the solution.
    static_margin : float, m
        On the settings' support; NaN where the step computed none (the estimate
        initialising, the safe state).
    forward_speed_ref : float, m/s
        The speed asked for after margin scaling and interlock.
    interlock : bool
    status : str
        ``"ok"``, ``"relaxed_slew"`` (solved without the slew bound),
        ``"failed"`` (no solution: valves closed, tracks ramping down),
        ``"initialising"`` (the estimate is not ready: valves closed) or
        ``"safe_state"`` (latched: valves closed, tracks ramped to zero at
        ``safe_decel``, until :meth:`.controller.Controller.reset`).
    fault_stop : bool
        A detected fault stopped the machine (:class:`Degradation`).
    yaw_rate_ref : float, rad/s
        The yaw rate asked for after slew, margin scaling and interlock.
    qp_iterations : int
        DAQP's iterations this step (0 with another solver or no solve).
    roll_over_margin : float, rad
        The smallest tilt left before a crawler rolls over its own patch edge (NaN
        where the step computed none).
    """

    alpha_rate: np.ndarray
    sprocket_rate: np.ndarray
    twist_b: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    pump_rows: np.ndarray
    pump_bound: float
    slip_residual: float
    static_margin: float
    forward_speed_ref: float
    interlock: bool
    status: str
    fault_stop: bool = False
    yaw_rate_ref: float = 0.0
    qp_iterations: int = 0
    roll_over_margin: float = math.nan

    def copy(self) -> ControlCommand:
        """A copy whose arrays are its own."""
        return dataclasses.replace(self, alpha_rate=self.alpha_rate.copy(),
                       sprocket_rate=self.sprocket_rate.copy(), twist_b=self.twist_b.copy(),
                       lower=self.lower.copy(), upper=self.upper.copy(),
                       pump_rows=self.pump_rows.copy())


@dataclass(frozen=True)
class SafeStateEvent:
    """The controller latched its safe state.

    Attributes
    ----------
    t : float, s
    reason : str
        ``"sensor_rejects"``, ``"qp_failed"``, ``"non_finite_estimate"`` or
        ``"non_finite_command"`` (:meth:`.controller.Controller.step`).
    """

    t: float
    reason: str


@dataclass(frozen=True)
class Degradation:
    """How the controller works around detected faults
    (:class:`quadcrawler.control.faults.FaultMonitor`).

    Attributes
    ----------
    stop : bool
        A fault stop: as the interlock does, the wanted forward speed ramps to
        zero (``max_accel``) and the attitude reference is level, for the rest
        of the run.
    frozen_legs : tuple of 4 bool
        Legs whose cylinder no longer follows its valve: their joint rate is
        held at zero in the QP (lb = ub = 0), so the posture tasks fall to the
        other legs.
    """

    stop: bool = False
    frozen_legs: tuple[bool, bool, bool, bool] = (False, False, False, False)


@dataclass(frozen=True)
class InterlockEvent:
    """A change of the stability interlock.

    Attributes
    ----------
    t : float, s
    margin_m : float, m
        Static margin at that step.
    action : str
        ``"stop_and_level"`` (margin fell below the threshold, or a crawler came
        within ``roll_over_band`` of rolling over) or ``"release"`` (both recovered
        by their release bands).
    roll_over_margin_rad : float, rad
        The crawlers' roll-over margin at that step.
    cause : str
        What set the interlock: ``"static_margin"``, ``"crawler_roll_over"``, or
        both joined by ``"+"`` (empty for a release).
    """

    t: float
    margin_m: float
    action: str
    roll_over_margin_rad: float = math.nan
    cause: str = ""


def interlock_cause(cause: int) -> str:
    """:attr:`InterlockEvent.cause` of the compiled step's code (1 static margin, 2 crawler
    roll-over, 3 both)."""
    names = [n for bit, n in ((1, "static_margin"), (2, "crawler_roll_over")) if cause & bit]
    return "+".join(names)
