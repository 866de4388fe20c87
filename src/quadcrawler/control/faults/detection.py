"""Fault detection from the machine's own signals: :class:`FaultMonitor` and its events.

The monitor reads, once per control step, what a machine has: the sensor
samples of the step (:class:`~quadcrawler.sensors.SensorFrame`: IMU,
hip encoders, strokes, sprocket encoders, chamber pressures), the estimator's
:class:`~quadcrawler.control.estimator.Estimate` (attitude, gyro bias, support
plane, no-slip twist, contact flags and crawler loads from the pressures, the
guards' rejects) and the commands the controller sent. It never reads the
engine's state, the terrain map or the injected faults.

Each threshold below comes with its reason.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...rotations import cross_rows, expm_so3, rpy_to_matrix, wrap_angle
from ..ground_inputs import track_gauge
from .spec import STOP_KINDS

__all__ = ["FaultEvent", "FaultMonitor"]

# --------------------------------------------------------------------------- thresholds

TRACKING_WINDOW_S = 1.0
"""Sliding window of the cylinder-tracking residual, s. Long enough to average the
valve model's small discretisation error, short enough to catch a leak of
0.5 deg/s within about a second."""

STUCK_MIN_MOTION_RAD = math.radians(0.3)
"""The valve model must predict at least this much joint travel over the window
(rad) before a still joint may be called stuck: below it the command is too small
to tell a stuck cylinder from one holding position."""

STUCK_STILL_FRACTION = 0.1
"""A joint that moved less than this fraction of the predicted travel is stuck."""

LEAK_DRIFT_RAD = math.radians(0.2)
"""Downward drift of a joint against the valve model over the window (rad) that
is called a pressure loss: detects sag rates above about 0.2 deg/s. The fault-free
course leaves a residual under 0.01 deg over the window (kinematic engine)."""

LEAK_PERSIST_S = 0.2
"""How long the leak condition must hold, s. On the MuJoCo plant the hip servo
(the oil column's stiffness) deflects with the load, so a joint moves against the
valve model by up to 0.16-0.19 deg over the window in the fault-free course
(kinematic engine: under 0.01 deg); a transient deflection crosses
:data:`LEAK_DRIFT_RAD` only briefly, a leak keeps growing."""

OIL_LEAK_RAD = math.radians(0.2)
"""Pressure model: oil missing from a cap chamber over the tracking window, expressed as
the joint travel it would give (``volume / (A_A dL/dalpha)``, rad), that is called a
pressure loss (a leak to tank, a relief open). The oil balance of each chamber,
``(V/beta) dp = Q_valve dt - A dx``, closes on the measured pressures and strokes with
the valve model's flow; on the fault-free shipped course it stays under 0.005 deg
(MuJoCo) over the window: the oil column's compression under a changing load is in
``dp``, so it does not read as a leak. A sag rate of 0.2 deg/s is found."""

OIL_ROD_FRACTION = 0.25
"""... and only if the rod chamber's balance is at most this fraction of the cap's: a
leak from the cap (or its relief open to tank) leaves the rod side's balance closed, a
valve that does not pass what it should upsets both (its meter-out edge passes the rod
oil the modelled motion needs, or not, together with the meter-in edge; a pump that
cannot reach the load pressure lets the piston stand while the model's meter-out edge
drains the rod side). Measured on the MuJoCo plant with the frames' pressures (0.5 bar
noise): a leak of 5 L/min and an open relief leave the rod side within 0.005 deg while
the cap is 0.3-0.7 deg short; a spool stuck closed puts 1.7 deg, a pump cut-off at
30 bar 0.75 deg on the rod side; the fault-free course keeps every rod balance under
0.06 deg. (An earlier split, the shortfall a valve delivering nothing could not
explain, step by step, did not survive the noise: the positive parts of a noise of a
few 0.001 deg per step add up to 0.1 deg over the window, and once the controller
compensates a leak the valve's inflow covers each step's shortfall.)"""

OIL_VALVE_RAD = math.radians(0.2)
"""Pressure model: imbalance of a rod chamber over the window (as joint travel, rad,
``volume / (A_B dL/dalpha)``) that says the valve did not pass the flow its spool
command should: a spool stuck closed (the predicted flow missing), one stuck open (a
flow nobody commanded), a pump that cannot reach the load pressure. Called a stuck
cylinder (the valve does not follow its command)."""

RUNAWAY_RAD = math.radians(0.3)
"""A leg diagnosed stuck by its oil balance and then frozen (commanded still) that
moves further than this from where it was diagnosed (rad) is running away on a valve
stuck open: the monitor unloads the pump (:attr:`FaultMonitor.unload_pump`), after
which the leg's counterbalance valve, its pilot pressure gone, holds it. The same
0.3 deg as :data:`STUCK_MIN_MOTION_RAD`: well above the oil column's give under the
load changes of a stopped machine."""

OIL_PERSIST_S = 0.1
"""How long an oil-balance condition must hold, s."""

TILT_LEAK_S = 3.0
"""Time constant of the monitor's gyro attitude, s: each control step it is pulled
toward the estimate's roll and pitch by ``period / TILT_LEAK_S`` of their difference,
so the residual holds the accelerometer's corrections of the last few seconds (an IMU
bias step, which the filter follows within seconds) while the gyro's residual bias
(after the estimator's warm-up, a few 0.01 deg/s) adds at most
``bias * TILT_LEAK_S`` (0.1 deg)."""

TILT_THRESHOLD_RAD = math.radians(0.5)
"""Residual (roll or pitch, rad) between the estimate's attitude and the gyro's own
(:data:`TILT_LEAK_S`) that is called an IMU bias: the gravity direction the
accelerometer gives turned the estimate by this much while the gyro did not turn (an
IMU tilted on its mount, a biased accelerometer). On the fault-free course the residual
stays under 0.1 deg (kinematic engine); on the MuJoCo plant the platform acceleration
the odometry misses moves it by up to 0.54 deg for instants. (The raw accelerometer's
tilt, low-passed at 1 Hz, reacts within 0.1 s but swings by 2.5 to 5.6 deg on the MuJoCo
plant: not used.)"""

TILT_PERSIST_S = 0.3
"""How long the residual must stay above :data:`TILT_THRESHOLD_RAD`, s (the MuJoCo
plant's excursions above it last less)."""

STALE_SAMPLES = 20
"""Bit-identical consecutive readings (0.1 s at 200 Hz) before a sensor is called
stale. A live MEMS IMU's readings carry white noise (the spec's noise densities): two
equal samples in a row are already improbable; a frozen device repeats forever. A hip
encoder repeats legitimately while its leg stands, so it is called stale only if its
cylinder's stroke sensor moved meanwhile (:data:`STALE_MOTION_RAD`)."""

STALE_MOTION_RAD = math.radians(0.1)
"""Joint travel (rad), from the stroke sensor through the linkage, while a hip encoder
repeated its reading, that calls the encoder stale: 18 encoder counts (16 bits per
turn), 40 times the stroke sensor's noise (as an angle)."""

MISSING_REJECTS = 4
"""Consecutive samples (20 ms at 200 Hz, two control periods) that the estimator's
guards rejected (or that read NaN) before a sensor is reported missing: a single
outlier is the guard's business, not a fault."""

CONTACT_FILTER_S = 0.5
"""The crawler loads (the estimate's, from the chamber pressures by virtual work) are
averaged over this sliding window, s: on the MuJoCo plant the oil columns and the track
contacts ring at about 2 Hz, so single samples swing through zero (the estimator's
per-sample contact flags toggle all along the fault-free course) while the 0.5 s mean
of every crawler stays within 23 to 26 kN."""

LOST_LOAD_FRACTION = 0.25
"""A crawler whose mean load falls below this fraction of the four crawlers' mean has
lost its support: a crawler over a hole carries only what its leg pushes it down with
(its own weight hangs on the cylinder), the fault-free course keeps each within 10 %
of the mean."""

CONTACT_PERSIST_S = 0.1
"""How long the lost-support condition must hold, s."""

HANG_M = 0.08
"""Distance (m) of a leg's sprocket centre below the plane through the other three (from
the hip encoders, in {B}) that says the ground under its crawler fell away (a hole the
leg reaches down into, or hangs over at full extension): the warp of the course under
the four crawlers reaches 4 cm on the MuJoCo plant (legs 1 and 4 against 2 and 3), the
kinematic engine's 3 mm. While a leg reaches down more than half of this, a crawler
that unloads is taken for the machine rocking on the diagonal, not a hole of its own."""

TRACK_SPEED_RESIDUAL = 0.03
"""Commanded track surface speed (m/s, ``r |beta_dot_cmd|``, mean over
:data:`TRACK_FILTER_S`) above which a sprocket whose encoder turned less than
:data:`TRACK_STALL_FRACTION` of it has stalled: 10 % of the course speed, 15 encoder
counts per window at 0.3 m/s. (On the MuJoCo plant the yaw loop swings a stopped rear
track's command around zero, by up to 0.1 m/s: hence magnitudes, not a signed mean.)"""

TRACK_STALL_FRACTION = 0.1
"""... the encoder's mean speed as a fraction of the commanded one below which it
stands still."""

TRACK_YAW_RESIDUAL = math.radians(0.5)
"""RMS yaw rate (rad/s, over :data:`TRACK_FILTER_S`) by which the commanded track rates'
no-slip yaw rate must miss the gyro for a stall to be confirmed as a stopped track: the
gyro against the measured rates stays under 0.5 deg/s at every instant of the
fault-free MuJoCo course, a stopped track at 0.3 m/s turns the machine by up to
4 deg/s before the yaw loop answers."""

TRACK_SLIP_YAW = math.radians(1.0)
"""Mean yaw rate (rad/s) between the gyro and the no-slip model of the measured track
rates, every encoder following its command, above which an unexplained slip is
reported (twice the fault-free course's worst instant)."""

TRACK_PERSIST_S = 0.1
"""How long the track conditions must last, s (short: they are already means over
:data:`TRACK_FILTER_S`)."""

TRACK_FILTER_S = 0.25
"""The track residuals are averaged over this sliding window, s (the gyro's noise and
the plant's contact vibration average out; the encoder rates are differenced over the
estimator's 0.1 s window)."""

TRACK_EXPLAINED_FRACTION = 0.5
"""The measured track rates must leave at most this fraction of the commanded rates'
RMS yaw residual for the stop to be confirmed: the gyro lies nearer the encoders'
no-slip yaw rate than the commands', so the track stopped, not its encoder (a
stopped track that skids leaves the truth between the two)."""

UPRIGHT_ATTITUDE_DEG = 20.0
"""A run counts as upright only if |roll| and |pitch| stayed under this, deg (the
default crawler itself rolls onto its edge at 33.7 deg; docs/stability.md)."""

_OTHERS = np.array([[j for j in range(4) if j != i] for i in range(4)])
"""Row ``i``: the three legs other than ``i`` (the plane each sprocket is held to)."""

MODEL_SUBSTEPS = 5
"""Substeps per control period of the monitor's valve model (2 ms at 100 Hz)."""

LOST_CONTACT_GAP_M = 0.03
"""Scoring only (:func:`~quadcrawler.control.faults.contact_static_margin`): a crawler
whose true contact gap exceeds this (m) does not support the machine."""


# --------------------------------------------------------------------------- detection


@dataclass(frozen=True)
class FaultEvent:
    """A fault the monitor detected (or a sensor that recovered).

    Attributes
    ----------
    t : float, s
    kind : str
        ``stuck_cylinder``, ``pressure_loss``, ``imu_bias``, ``sensor_dropout``,
        ``sensor_recovered``, ``lost_contact``, ``track_stopped`` or ``track_slip``
        (the gyro's yaw rate disagrees with the track encoders, no stopped track
        explains it); ``pump_unloaded`` is a reaction (a frozen leg ran away on a
        valve stuck open), not a detection.
    leg : int or None
        1..4 where the fault belongs to a leg.
    evidence : dict
        The numbers that crossed their thresholds (SI units, or ``_deg`` keys).
    """

    t: float
    kind: str
    leg: int | None
    evidence: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"t_s": self.t, "kind": self.kind, "leg": self.leg, "evidence": self.evidence}


class _Persist:
    """Counts consecutive steps a condition holds."""

    def __init__(self, steps: int) -> None:
        self.need = max(1, steps)
        self.count = 0

    def update(self, cond: bool) -> bool:
        self.count = self.count + 1 if cond else 0
        return self.count >= self.need


def alpha_beta_gains(resolution: float, accel: float, dt: float) -> tuple[float, float]:
    """Steady-state gains ``(g, h)`` of the alpha-beta tracker of a quantised angle.

    The Kalman filter of a constant-velocity joint driven by white acceleration of
    1-sigma ``accel`` (rad/s^2), measured every ``dt`` s with the quantisation error of
    a step ``resolution`` (rad; uniform, 1-sigma ``resolution / sqrt(12)``), in its steady
    state: with the tracking index ``lam = accel dt^2 / sigma``,
    ``r = (4 + lam - sqrt(8 lam + lam^2)) / 4``, ``g = 1 - r^2``,
    ``h = 2 (2 - g) - 4 sqrt(1 - g)`` (Kalata 1984), for ``x += g e``, ``v += h e / dt``.
    """
    sigma = resolution / math.sqrt(12.0)
    lam = accel * dt * dt / sigma
    r = (4.0 + lam - math.sqrt(8.0 * lam + lam * lam)) / 4.0
    g = 1.0 - r * r
    return g, 2.0 * (2.0 - g) - 4.0 * math.sqrt(max(1.0 - g, 0.0))


def _roll_pitch(R: np.ndarray) -> np.ndarray:
    """ZYX roll and pitch (rad) of a rotation matrix."""
    return np.array([math.atan2(R[2, 1], R[2, 2]), -math.asin(max(-1.0, min(1.0, R[2, 0])))])


class FaultMonitor:
    """Fault detectors on the machine's sensors, its estimate and its commands.

    Parameters
    ----------
    machine : Machine
    settings : ControllerSettings
        For the control period.
    hydraulics : str
        The cylinder model the monitor predicts with: ``"pressure"`` (the
        pressure model: cylinder tracking and the oil balance) or ``"flow"``.
    resolution : float, rad, optional
        The hip angles' quantisation step (default the machine's encoder, with which the
        thresholds were measured). A coarser one (a bus signal's scale) is filtered out
        of the piston motion driving the oil balance (:func:`alpha_beta_gains`, with
        ``max_alpha_accel``): the valve's orifices are nonlinear in the flow, so the
        velocity noise of a differenced quantised angle biases the window's sum.

    Attributes
    ----------
    events : list of FaultEvent
    stop : bool
        A detection that calls for a fault stop (:data:`~.spec.STOP_KINDS`).
    frozen : ndarray of bool, shape (4,)
        Legs diagnosed stuck (their joint rates to be held at zero).
    unload_pump : bool
        A frozen leg ran away on a valve stuck open: unload the pump.
    residuals : dict
        The latest residual of each detector (``tilt_rad``, ``track``,
        ``below_plane_m``), for diagnostics.

    Notes
    -----
    One :meth:`update` per control step, after the estimator has folded in the
    step's samples; see the module docstring for what it reads.
    """

    def __init__(self, machine: Any, settings: Any, hydraulics: str = "pressure",
                 resolution: float | None = None) -> None:
        from ...hydraulics.pressure import PressureCylinderBank
        from ...hydraulics.system import CylinderBank
        from ...machine import machine_hydraulics

        self.m = machine
        self.period = settings.period
        self.spec = machine.sensors
        self.hyd = machine_hydraulics(machine)
        limits = (machine.alpha_lower, machine.alpha_upper)
        self.pressure = hydraulics == "pressure"  # the plant's cylinder model, predicted
        if self.pressure:
            self.bank: Any = PressureCylinderBank(
                machine, self.hyd, limits, self.period / MODEL_SUBSTEPS,
                0.5 * (machine.alpha_lower + machine.alpha_upper))
        else:
            self.bank = CylinderBank(self.hyd, limits, self.period / MODEL_SUBSTEPS)

        def steps(seconds: float) -> int:
            return max(1, int(round(seconds / self.period)))

        n_win = steps(TRACKING_WINDOW_S)
        self._win: deque = deque(maxlen=n_win)
        self._leak_p = [_Persist(steps(LEAK_PERSIST_S)) for _ in range(4)]
        self._oil_p = [_Persist(steps(OIL_PERSIST_S)) for _ in range(8)]
        self._oil_win: deque = deque(maxlen=n_win)
        self._tilt_p = _Persist(steps(TILT_PERSIST_S))
        self._contact_p = [_Persist(steps(CONTACT_PERSIST_S)) for _ in range(4)]
        self._track_p = _Persist(steps(TRACK_PERSIST_S))
        self._slip_p = _Persist(steps(TRACK_PERSIST_S))
        self._track_win: deque = deque(maxlen=steps(TRACK_FILTER_S))
        self._load_win: deque = deque(maxlen=steps(CONTACT_FILTER_S))
        self._k_tilt = min(1.0, self.period / TILT_LEAK_S)
        # the oil balance: the valves and chambers of the pressure model, driven each
        # step by the measured strokes from the measured pressures
        self.oil = None
        if self.pressure:
            from ...hydraulics.pressure import HydraulicLegs

            self.oil = HydraulicLegs(self.hyd, self.period)
        self.unload_pump = False  # the reaction to a valve stuck open (RUNAWAY_RAD)
        self._held_at: dict[int, float] = {}  # legs frozen by the oil balance: their angle
        self._oil_blind = False  # a valve found passing the wrong flow: the pump's sharing
        # among the others is then unknown to the model, their valves no longer judged
        self.events: list[FaultEvent] = []
        self.residuals: dict[str, Any] = {}
        """The latest value of each detector's residual (diagnostics)."""
        self._flagged: set[tuple[str, int | None]] = set()
        self._prev: dict[str, Any] | None = None
        self._R_gyro: np.ndarray | None = None  # the monitor's gyro-only attitude
        self._acc_res: np.ndarray | None = None
        self._v_prev = np.zeros(3)
        self._k_acc = 1.0 - math.exp(-2.0 * math.pi * 1.0 * self.spec.dt)
        self._t_frame = -math.inf
        self._stale: dict[str, dict[str, Any]] = {}
        self.stop = False
        self.frozen = np.zeros(4, dtype=bool)
        self._cylinder_flagged = np.zeros(4, dtype=bool)
        left = machine.sides > 0
        gauge = track_gauge(machine)
        # yaw rate of a machine that does not slip per unit of each track's speed (skid
        # steer: right tracks' mean speed minus the left ones' over the gauge), 1/m
        self._yaw_per_speed = np.where(left, -1.0 / (left.sum() * gauge),
                                       1.0 / ((~left).sum() * gauge))
        self.live_imu = self.spec.gyro_noise_density > 0.0 and \
            self.spec.accel_noise_density > 0.0
        q = self.resolution = (self.spec.hip_encoder_resolution if resolution is None
                               else float(resolution))  # rad
        if not (math.isfinite(q) and q > 0.0):
            raise ValueError(f"resolution must be a positive angle (rad), got {resolution!r}")
        self._track_gains = None  # the alpha-beta tracker of coarse hip readings
        if q > self.spec.hip_encoder_resolution * (1.0 + 1e-9):
            self._track_gains = alpha_beta_gains(q, settings.max_alpha_accel, self.period)
        self._a_f: np.ndarray | None = None  # the tracker's angles and rates
        self._v_f = np.zeros(4)

    # -- helpers ----------------------------------------------------------------

    def _report(self, t: float, kind: str, leg: int | None, **evidence: Any) -> None:
        key = (kind, leg)
        if key in self._flagged:
            return
        self._flagged.add(key)
        self.events.append(FaultEvent(float(t), kind, leg, {k: float(v) if isinstance(
            v, float | np.floating) else v for k, v in evidence.items()}))
        if kind in STOP_KINDS:
            self.stop = True
        if kind == "stuck_cylinder" and leg is not None:
            self.frozen[leg - 1] = True

    # -- one step -----------------------------------------------------------------

    def update(self, frames: Sequence[Any], estimate: Any, alpha_rate_cmd: np.ndarray,
               sprocket_rate_cmd: np.ndarray) -> None:
        """Check one control step.

        Parameters
        ----------
        frames : sequence of SensorFrame
            The (possibly faulty) sensor samples of the step, oldest first
            (at least one).
        estimate : Estimate
            The estimator's output after the last of them.
        alpha_rate_cmd, sprocket_rate_cmd : ndarray, shape (4,), rad/s
            The commands sent at the previous step (zero at the first), which
            acted over the step.
        """
        est = estimate
        frame = frames[-1]
        t = float(est.t)
        alpha = np.array(frame.alpha, dtype=float)
        if not frame.valid[1]:
            alpha[:] = math.nan
        pressures = None
        if frame.valid[4]:
            # a copy: kept as the next step's starting pressures, and a bus node's frame
            # arrays are views of its decoder's buffers, refilled in place each cycle
            p = np.array(frame.pressure, dtype=float).T  # (2, 4): cap, rod
            pressures = p if np.all(np.isfinite(p)) else None
        stroke_alpha = None
        if frame.valid[2]:
            from ...hydraulics.system import alpha_of_length

            st = np.asarray(frame.stroke, dtype=float)
            if np.all(np.isfinite(st)):
                stroke_alpha = alpha_of_length(self.hyd, st + self.hyd.length_min)
        a_oil = self._track(alpha)
        self._check_sensors(t, frames, est, stroke_alpha)
        imu_fresh = not self._stale.get("imu", {}).get("bad", False)
        self._check_tilt(t, frames, est, imu_fresh)

        if self._prev is not None:
            self._check_tracking(t, alpha, alpha_rate_cmd)
            if self.oil is not None:
                self._check_oil(t, pressures, a_oil, alpha_rate_cmd, float(frame.t))
            self._check_tracks(t, frame, est, sprocket_rate_cmd, imu_fresh)
        else:
            if self.pressure and np.all(np.isfinite(alpha)):
                self.bank.alpha0 = alpha.copy()  # the legs hold their loads where they are
            self.bank.reset()
        self._check_contact(t, est, alpha)
        a_prev = est.alpha if self._prev is None else self._prev["alpha"]
        self._prev = {"alpha": np.where(np.isfinite(alpha), alpha, a_prev), "t": float(frame.t),
                      "ok": np.isfinite(alpha), "pressures": pressures,
                      "alpha_oil": np.where(np.isfinite(a_oil), a_oil, a_prev),
                      "beta": np.array(frame.beta, dtype=float), "beta_ok": bool(
                          frame.valid[3] and np.all(np.isfinite(frame.beta)))}

    # -- cylinders ------------------------------------------------------------------

    def _track(self, alpha: np.ndarray) -> np.ndarray:
        """The hip angles driving the oil balance: the readings, or the alpha-beta tracker's
        for readings coarser than the encoder (a missing reading coasts on its rate)."""
        if self._track_gains is None:
            return alpha
        ok = np.isfinite(alpha)
        if self._a_f is None:
            if not np.all(ok):
                return alpha
            self._a_f = alpha.copy()
            return self._a_f.copy()
        g, h = self._track_gains
        pred = self._a_f + self._v_f * self.period
        e = np.where(ok, alpha - pred, 0.0)
        self._a_f = pred + g * e
        self._v_f = self._v_f + h * e / self.period
        return np.where(ok, self._a_f, math.nan)

    def _check_tracking(self, t: float, alpha: np.ndarray, alpha_rate_cmd: np.ndarray
                        ) -> None:
        """Each joint (hip encoder) against the valve model fed with the commands."""
        a0 = self._prev["alpha"]
        a_model = a0.copy()
        if self.pressure:
            self.bank.set_load(a0)
        for _ in range(MODEL_SUBSTEPS):
            ar = self.bank.step(a_model, alpha_rate_cmd)
            a_model = np.clip(a_model + ar * self.bank.dt, self.m.alpha_lower,
                              self.m.alpha_upper)
        d_meas = alpha - a0
        d_model = a_model - a0
        ok = np.isfinite(d_meas)
        self._win.append((np.where(ok, d_meas, 0.0), np.where(ok, d_model, 0.0)))
        if len(self._win) < self._win.maxlen:
            return
        dm = np.array([w[0] for w in self._win])
        dp = np.array([w[1] for w in self._win])
        moved = np.sum(np.abs(dm), axis=0)
        predicted = np.sum(np.abs(dp), axis=0)
        drift = np.sum(dm - dp, axis=0)
        net = np.sum(dm, axis=0)
        for i in range(4):
            if self._cylinder_flagged[i]:
                continue  # one diagnosis per cylinder
            if predicted[i] > STUCK_MIN_MOTION_RAD and \
                    moved[i] < STUCK_STILL_FRACTION * predicted[i]:
                self._cylinder_flagged[i] = True
                self._report(t, "stuck_cylinder", i + 1,
                             predicted_travel_deg=math.degrees(predicted[i]),
                             measured_travel_deg=math.degrees(moved[i]))
            elif not self.pressure and self._leak_p[i].update(bool(
                    drift[i] < -LEAK_DRIFT_RAD and net[i] < -0.5 * LEAK_DRIFT_RAD)):
                # the joint itself went down, further than the valves moved it
                self._cylinder_flagged[i] = True
                self._report(t, "pressure_loss", i + 1, drift_deg=math.degrees(drift[i]),
                             net_travel_deg=math.degrees(net[i]), window_s=TRACKING_WINDOW_S)

    def _check_oil(self, t: float, p1: np.ndarray | None, alpha: np.ndarray,
                   alpha_rate_cmd: np.ndarray, t_frame: float) -> None:
        """The oil balance of each chamber over the last step, from the sensors only.

        The valve model (:class:`~quadcrawler.hydraulics.pressure.HydraulicLegs`: spool
        dead time, lag, hysteresis, orifices, pump, counterbalance and relief
        valves, the monitor's own copy, its spools fed with the commands) starts
        from the chamber pressures read at the last step and is driven by the
        pistons' measured motion (strokes from the hip angles through the linkage);
        where it ends up differs from the pressures measured now by the oil the
        valve did not deliver as modelled: ``dV = V / beta (p_model - p_meas)``
        (m^3, positive: oil missing from the chamber). A leak to tank drains the
        cap chamber only; a valve that passes the wrong flow upsets both chambers.

        The model is stepped over the time between the two frames' samples
        (``t_frame`` and the last step's), not the control period: a plant samples
        at its own steps, up to half a plant step off the control instant (1 ms of
        10 on the MuJoCo plant), and a valve passing 10 % longer than modelled
        reads as 10 % of its flow missing.
        """
        from ...hydraulics.pressure import SPOOL_SUBSTEP, chamber_volumes, spool_for_rates
        from ...hydraulics.system import stroke_jacobian, stroke_length

        prev = self._prev
        p0 = prev["pressures"]
        if p0 is None or p1 is None:
            self._oil_win.clear()
            return
        hyd, oil = self.hyd, self.oil
        p1 = np.asarray(p1, dtype=float)
        ok = prev["ok"] & np.isfinite(alpha) & np.all(np.isfinite(p1), axis=0) \
            & np.all(np.isfinite(p0), axis=0)
        a0 = prev["alpha_oil"]
        a1 = np.where(ok, alpha, a0)
        x0 = stroke_length(hyd, a0) - hyd.length_min
        x1 = stroke_length(hyd, a1) - hyd.length_min
        # what the valve got: the inverse valve model with the supply pressure of the
        # monitor's own pump (an orifice lowering meter-in meters with its drop)
        spool = spool_for_rates(hyd, a0, alpha_rate_cmd, p0[0], p0[1],
                                p_supply=oil.supply_pressure)
        dt = min(max(t_frame - prev["t"], 0.5 * self.period), 2.0 * self.period)
        oil.dt = dt  # the queue of the valve dead time stays in control steps
        oil.n_sub = max(1, int(math.ceil(dt / SPOOL_SUBSTEP - 1e-9)))
        oil.set_pressures(np.where(ok, p0[0], 0.0), np.where(ok, p0[1], 0.0))
        oil.step_driven(0.5 * (x0 + x1), (x1 - x0) / dt, spool)
        va, vb = chamber_volumes(hyd, x1)
        beta = hyd.circuit.bulk_modulus
        g = stroke_jacobian(hyd, a1)
        to_a = 1.0 / (hyd.cap_area * g)  # a volume as the joint travel it gives, rad/m^3
        cap = np.where(ok, va / beta * (oil.p_cap - p1[0]) * to_a, 0.0)
        rod = np.where(ok, vb / beta * (oil.p_rod - p1[1]) / (hyd.rod_area * g), 0.0)
        # what the model's valve delivered into the cap chamber (its own oil balance)
        inflow = np.where(ok, (hyd.cap_area * (x1 - x0)
                               + va / beta * (oil.p_cap - p0[0])) * to_a, 0.0)
        self._oil_win.append((cap, rod, inflow))
        for i, a_held in self._held_at.items():  # a frozen leg that still moves
            if not self.unload_pump and ok[i] and abs(a1[i] - a_held) > RUNAWAY_RAD:
                self.unload_pump = True
                self._unload()
                self.events.append(FaultEvent(float(t), "pump_unloaded", i + 1, {
                    "travel_since_frozen_deg": math.degrees(a1[i] - a_held)}))
        if len(self._oil_win) < self._oil_win.maxlen:
            return
        cap_sum, rod_sum, in_sum = (np.sum([w[j] for w in self._oil_win], axis=0)
                                    for j in range(3))
        for i in range(4):
            # a leak drains the cap whatever the valve does, the rod side stays closed
            leak = bool(cap_sum[i] > OIL_LEAK_RAD
                        and abs(rod_sum[i]) < OIL_ROD_FRACTION * cap_sum[i])
            # the valve (or the pump behind it) passed what it should not, or not what it
            # should: the rod side upset (the cap short with the rod side upset too)
            valve = bool(abs(rod_sum[i]) > OIL_VALVE_RAD
                         or (cap_sum[i] > OIL_LEAK_RAD and not leak)) and not self._oil_blind
            leak_now = self._oil_p[i].update(leak)
            valve_now = self._oil_p[4 + i].update(valve)
            if self._cylinder_flagged[i]:
                continue  # one diagnosis per cylinder
            evidence = {"cap_oil_missing_deg": math.degrees(cap_sum[i]),
                        "cap_modelled_inflow_deg": math.degrees(in_sum[i]),
                        "rod_oil_missing_deg": math.degrees(rod_sum[i]),
                        "window_s": TRACKING_WINDOW_S}
            if leak_now:
                self._cylinder_flagged[i] = True
                self._report(t, "pressure_loss", i + 1, **evidence)
            elif valve_now:
                self._cylinder_flagged[i] = True
                self._oil_blind = True
                self._held_at[i] = float(a1[i])
                self._report(t, "stuck_cylinder", i + 1, check="oil_balance",
                                     **evidence)

    def _unload(self) -> None:
        """The monitor's own valve models learn that the pump is unloaded."""
        self.oil.set_unloaded(True)
        legs = getattr(self.bank, "legs", None)
        if legs is not None:
            legs.set_unloaded(True)

    # -- sensors ---------------------------------------------------------------------

    def _check_sensors(self, t: float, frames: Sequence[Any], est: Any,
                       stroke_alpha: np.ndarray | None) -> None:
        """Missing, rejected and frozen sensors (the IMU, each hip encoder) and recoveries."""
        s = self._stale.setdefault("imu", {"last": None, "count": 0, "missing": 0,
                                           "bad": False})
        for f in frames:
            g, a = np.asarray(f.gyro_b, dtype=float), np.asarray(f.accel_b, dtype=float)
            if not f.valid[0] or not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
                s["missing"] += 1
                s["last"], s["count"] = None, 0
                continue
            s["missing"] = 0
            v = (*g.tolist(), *a.tolist())
            s["count"] = s["count"] + 1 if v == s["last"] else 0
            s["last"] = v
        rejected = int(est.consecutive_rejects[0]) >= MISSING_REJECTS
        how = ("missing" if s["missing"] >= MISSING_REJECTS else "rejected" if rejected
               else "frozen" if self.live_imu and s["count"] >= STALE_SAMPLES else None)
        self._sensor_state(t, "imu", None, s, how, stale_s=s["count"] * self.spec.dt,
                           rejects=int(est.consecutive_rejects[0]))
        for i in range(4):
            s = self._stale.setdefault(f"alpha{i + 1}", {"last": None, "count": 0,
                                                         "missing": 0, "bad": False,
                                                         "ref": None})
            for f in frames:
                v = float(f.alpha[i]) if f.valid[1] else math.nan
                if not math.isfinite(v):
                    s["missing"] += 1
                    s["last"], s["count"] = None, 0
                    continue
                s["missing"] = 0
                if v == s["last"]:
                    s["count"] += 1
                else:
                    s["last"], s["count"] = v, 0
                    s["ref"] = None if stroke_alpha is None else float(stroke_alpha[i])
            moved = 0.0
            if stroke_alpha is not None and s["ref"] is not None:
                moved = abs(float(stroke_alpha[i]) - s["ref"])
            how = ("missing" if s["missing"] >= MISSING_REJECTS else "frozen"
                   if s["count"] >= STALE_SAMPLES and moved > STALE_MOTION_RAD else None)
            self._sensor_state(t, "alpha", i + 1, s, how, stale_s=s["count"] * self.spec.dt,
                               stroke_travel_deg=math.degrees(moved))

    def _sensor_state(self, t: float, sensor: str, leg: int | None, s: dict[str, Any],
                      how: str | None, **evidence: Any) -> None:
        if how is not None and not s["bad"]:
            s["bad"] = True
            self._flagged.discard(("sensor_dropout", leg))
            self._report(t, "sensor_dropout", leg, sensor=sensor, reading=how, **evidence)
        elif how is None and s["bad"] and s["missing"] == 0 and s["count"] == 0:
            s["bad"] = False  # a fresh reading again
            self.events.append(FaultEvent(float(t), "sensor_recovered", leg,
                                          {"sensor": sensor}))
            self._flagged.discard(("sensor_dropout", leg))

    # -- attitude ---------------------------------------------------------------------

    def _check_tilt(self, t: float, frames: Sequence[Any], est: Any, imu_fresh: bool
                    ) -> None:
        """The estimate's roll and pitch against the monitor's own gyro attitude.

        The monitor turns its attitude with the bias-corrected gyro samples (on
        SO(3)) and pulls it toward the estimate by ``period / TILT_LEAK_S`` each
        step: the residual is what the accelerometer turned the estimate by in the
        last seconds that the gyro did not see.
        """
        from ...rotations import log_so3

        ok = imu_fresh and est.status == "ok"
        if not ok or self._R_gyro is None:
            self._tilt_p.update(False)
            if ok:
                self._R_gyro = rpy_to_matrix(np.array([est.roll, est.pitch, 0.0]))
                self._t_frame = float(frames[-1].t)
            else:
                self._R_gyro = None
            return
        R = self._R_gyro
        for f in frames:
            dt = min(max(float(f.t) - self._t_frame, 0.0), 2.0 * self.period)
            self._t_frame = float(f.t)
            w = np.asarray(f.gyro_b, dtype=float) - est.gyro_bias_b
            R = R @ expm_so3(w * dt)
        d = np.array([wrap_angle(est.roll - math.atan2(R[2, 1], R[2, 2])),
                      wrap_angle(est.pitch + math.asin(max(-1.0, min(1.0, R[2, 0]))))])
        yaw = math.atan2(R[1, 0], R[0, 0])
        R_est = rpy_to_matrix(np.array([est.roll, est.pitch, yaw]))
        self._R_gyro = R @ expm_so3(self._k_tilt * log_so3(R.T @ R_est))
        self.residuals["tilt_rad"] = d
        if self._tilt_p.update(bool(np.max(np.abs(d)) > TILT_THRESHOLD_RAD)):
            n = est.support_normal_h
            self._report(t, "imu_bias", None, roll_diff_deg=math.degrees(d[0]),
                         pitch_diff_deg=math.degrees(d[1]),
                         support_roll_deg=math.degrees(math.atan2(n[1], n[2])),
                         support_pitch_deg=math.degrees(math.atan2(-n[0], n[2])),
                         window_s=TILT_LEAK_S)

    # -- contact and tracks -----------------------------------------------------------

    def _check_contact(self, t: float, est: Any, alpha: np.ndarray) -> None:
        """A crawler unloaded (its mean load, from the pressures), or a leg reaching down."""
        from ...kinematics import sprocket_positions

        a = np.where(np.isfinite(alpha), alpha, est.alpha)
        p = sprocket_positions(self.m, a)  # (4, 3) in {B}
        below_all = self.residuals.setdefault("below_plane_m", np.zeros(4))
        fresh = est.accepted[4] and np.any(est.crawler_load != 0.0)
        if fresh:
            self._load_win.append(np.asarray(est.crawler_load, dtype=float).copy())
        full = len(self._load_win) == self._load_win.maxlen and fresh
        load = np.mean(np.array(self._load_win), axis=0) if full else np.zeros(4)
        self.residuals["crawler_load_mean_n"] = load
        # each sprocket against the plane of the other three (all four at once)
        o = p[_OTHERS]  # (4, 3, 3): the others of each sprocket
        u, v = o[:, 1] - o[:, 0], o[:, 2] - o[:, 0]
        n = cross_rows(u, v)
        scale = np.maximum(np.sqrt(np.einsum("ij,ij->i", n, n)), 1e-12)
        scale = np.where(n[:, 2] >= 0.0, scale, -scale)
        below_all[:] = np.einsum("ij,ij->i", n, o[:, 0] - p) / scale  # below the others' plane, m
        for i in range(4):
            below = float(below_all[i])
            reaching = bool(below > HANG_M)
            rocking = bool(max(below_all[j] for j in range(4) if j != i) > 0.5 * HANG_M)
            unloaded = bool(full and not rocking
                            and load[i] < LOST_LOAD_FRACTION * float(np.mean(load)))
            if self._contact_p[i].update(reaching or unloaded):
                self._report(t, "lost_contact", i + 1, mean_load_n=float(load[i]),
                             mean_load_all_n=float(np.mean(load)),
                             below_plane_of_others_m=below,
                             alpha_deg=math.degrees(float(a[i])))

    def _check_tracks(self, t: float, frame: Any, est: Any, sprocket_rate_cmd: np.ndarray,
                      imu_fresh: bool) -> None:
        """Each sprocket encoder against its command; the gyro's yaw rate decides.

        A sprocket commanded to turn whose encoder stands still (it alone), while
        the gyro's yaw rate agrees with the no-slip yaw rate of the measured track
        rates (the estimate's) rather than with that of the commanded ones, has
        stopped. The gyro against the measured rates alone,
        with every encoder following its command, is a slip (reported only).
        """
        prev = self._prev
        beta_ok = bool(frame.valid[3] and np.all(np.isfinite(frame.beta)))
        if not (beta_ok and prev["beta_ok"] and imu_fresh and est.status == "ok"):
            self._track_win.clear()
            self._track_p.update(False)
            self._slip_p.update(False)
            return
        rate = (np.asarray(frame.beta, dtype=float) - prev["beta"]) / self.period
        short = self.m.sprocket_radii * (np.asarray(sprocket_rate_cmd, dtype=float) - rate)
        e_enc = est.yaw_rate_gyro - est.yaw_rate
        e_cmd = e_enc - float(self._yaw_per_speed @ short)
        r = self.m.sprocket_radii
        self._track_win.append(np.r_[r * np.abs(sprocket_rate_cmd), r * np.abs(rate),
                                     e_enc, e_cmd])
        if len(self._track_win) < self._track_win.maxlen:
            return
        win = np.array(self._track_win)
        cmd, enc = np.mean(win[:, :4], axis=0), np.mean(win[:, 4:8], axis=0)
        e_mean = float(np.mean(win[:, 8]))
        e_enc, e_cmd = (float(np.sqrt(np.mean(win[:, c] ** 2))) for c in (8, 9))
        self.residuals["track"] = np.r_[cmd, enc, e_enc, e_cmd]
        stalled = (cmd > TRACK_SPEED_RESIDUAL) & (enc < TRACK_STALL_FRACTION * cmd)
        j = int(np.argmax(np.where(stalled, cmd - enc, -np.inf)))
        stopped = bool(stalled.sum() == 1 and e_cmd > TRACK_YAW_RESIDUAL
                       and e_enc <= TRACK_EXPLAINED_FRACTION * e_cmd)
        if self._track_p.update(stopped):
            self._report(t, "track_stopped", j + 1, commanded_speed_m_s=float(cmd[j]),
                         encoder_speed_m_s=float(enc[j]),
                         yaw_rms_commanded_deg_s=math.degrees(e_cmd),
                         yaw_rms_measured_deg_s=math.degrees(e_enc))
        slip = bool(not stalled.any() and abs(e_mean) > TRACK_SLIP_YAW)
        if self._slip_p.update(slip):
            self._report(t, "track_slip", None, yaw_residual_measured_deg_s=math.degrees(e_mean))
