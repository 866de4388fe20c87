"""Measurement guards: is a sensor sample fit to use? (:func:`check_frame`, :class:`GuardLimits`).

Each channel group of a :class:`~quadcrawler.sensors.SensorFrame`
(:data:`~quadcrawler.sensors.CHANNELS`) is accepted only if

* the device marks it valid,
* every value is finite,
* every value lies in its range (IMU below full scale, hip angles within
  the joint limits widened by ``angle_margin``, strokes within the cylinder's
  stroke widened by ``stroke_margin``, pressures within the transducer's
  range, drive torques within theirs, hip angles and sprocket angles moving no faster than
  ``max_joint_rate`` / ``max_sprocket_rate`` since the last accepted sample),
* and the sample is fresh: ``0 <= t_now - frame.t <= max_age`` (two control
  periods by default; a timestamp from the future or a non-finite one fails).

A rejected channel is replaced by the estimator's prediction
(:class:`~quadcrawler.control.estimator.Estimator` counts consecutive rejects).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..machine import Machine
from ..sensors import SensorFrame

__all__ = ["GuardLimits", "check_frame", "guard_limits"]


@dataclass(frozen=True, eq=False)
class GuardLimits:
    """Ranges a sample must meet (SI units).

    Attributes
    ----------
    max_age : float, s
        Oldest accepted sample (two control periods by default).
    gyro_range : float, rad/s
        A gyro reading at or beyond it is saturated: rejected.
    accel_range : float, m/s^2
    alpha_lower, alpha_upper : ndarray, shape (4,), rad
        Joint limits widened by the margin.
    stroke_max : ndarray, shape (4,), m
        Stroke length plus the margin (the lower bound is minus the margin).
    stroke_margin : float, m
    pressure_range : float, Pa
    drive_torque_range : float, N m
    max_joint_rate : float, rad/s
        Fastest believable hip angle change between accepted samples.
    max_sprocket_rate : float, rad/s
        Fastest believable sprocket angle change.
    """

    max_age: float
    gyro_range: float
    accel_range: float
    alpha_lower: np.ndarray
    alpha_upper: np.ndarray
    stroke_max: np.ndarray
    stroke_margin: float
    pressure_range: float
    drive_torque_range: float
    max_joint_rate: float
    max_sprocket_rate: float


def guard_limits(
    machine: Machine,
    control_rate_hz: float = 100.0,
    *,
    angle_margin: float = math.radians(2.0),
    stroke_margin: float = 0.01,
    max_joint_rate: float = 1.0,
    max_sprocket_rate: float = 20.0,
) -> GuardLimits:
    """The guard's limits for ``machine`` (age: two periods of ``control_rate_hz``).

    Parameters
    ----------
    machine : Machine
    control_rate_hz : float, Hz
    angle_margin : float, rad
        Tolerance beyond the joint limits (encoder and mounting error).
    stroke_margin : float, m
    max_joint_rate : float, rad/s
        Default 1 rad/s: several times the fastest the cylinders can swing a leg.
    max_sprocket_rate : float, rad/s
        Default 20 rad/s: 6 m/s of track on a 0.3 m sprocket.
    """
    hyd = machine.hydraulics
    stroke = (np.full(4, np.inf) if hyd is None else hyd.length_max - hyd.length_min)
    return GuardLimits(
        max_age=2.0 / control_rate_hz,
        gyro_range=machine.sensors.gyro_range,
        accel_range=machine.sensors.accel_range,
        alpha_lower=machine.alpha_lower - angle_margin,
        alpha_upper=machine.alpha_upper + angle_margin,
        stroke_max=stroke + stroke_margin,
        stroke_margin=stroke_margin,
        pressure_range=machine.sensors.pressure_range,
        drive_torque_range=machine.sensors.drive_torque_range,
        max_joint_rate=max_joint_rate,
        max_sprocket_rate=max_sprocket_rate,
    )


def _finite(x: np.ndarray) -> bool:
    return bool(np.isfinite(x).all())


def check_frame(
    frame: SensorFrame,
    limits: GuardLimits,
    t_now: float,
    last_alpha: np.ndarray | None = None,
    last_beta: np.ndarray | None = None,
    last_t: float | None = None,
) -> tuple[bool, bool, bool, bool, bool, bool]:
    """Which channels of ``frame`` may be used at ``t_now``.

    Parameters
    ----------
    frame : SensorFrame
    limits : GuardLimits
    t_now : float, s
        The estimator's clock.
    last_alpha, last_beta : ndarray, shape (4,), rad, optional
        Last accepted hip and sprocket angles (for the rate checks).
    last_t : float, s, optional
        Time of those.

    Returns
    -------
    tuple of bool
        Accepted per channel, in the order of
        :data:`~quadcrawler.sensors.CHANNELS`.
    """
    t = frame.t
    fresh = (isinstance(t, float | int) and math.isfinite(t) and math.isfinite(t_now)
             and 0.0 <= t_now - t <= limits.max_age + 1e-9)
    if not fresh:
        return (False, False, False, False, False, False)
    v = frame.valid
    g, a = np.asarray(frame.gyro_b, float), np.asarray(frame.accel_b, float)
    imu = (v[0] and g.shape == (3,) and a.shape == (3,) and _finite(g) and _finite(a)
           and bool(np.abs(g).max() < limits.gyro_range)
           and bool(np.abs(a).max() < limits.accel_range))
    span = None if last_t is None else max(t - last_t, 0.0)
    al = np.asarray(frame.alpha, float)
    hip = (v[1] and al.shape == (4,) and _finite(al)
           and bool(np.all((al >= limits.alpha_lower) & (al <= limits.alpha_upper))))
    if hip and last_alpha is not None and span is not None:
        hip = bool(np.abs(al - last_alpha).max() <= limits.max_joint_rate * span + 1e-3)
    st = np.asarray(frame.stroke, float)
    stroke = (v[2] and st.shape == (4,) and _finite(st)
              and bool(np.all((st >= -limits.stroke_margin) & (st <= limits.stroke_max))))
    be = np.asarray(frame.beta, float)
    sprocket = v[3] and be.shape == (4,) and _finite(be) and bool(np.abs(be).max() < 1e9)
    if sprocket and last_beta is not None and span is not None:
        sprocket = bool(np.abs(be - last_beta).max()
                        <= limits.max_sprocket_rate * span + 1e-2)
    p = np.asarray(frame.pressure, float)
    pressure = (v[4] and p.shape == (4, 2) and _finite(p)
                and bool(np.all((p >= 0.0) & (p <= limits.pressure_range))))
    d = np.asarray(frame.drive_torque, float)
    drive = (len(v) > 5 and v[5] and d.shape == (4,) and _finite(d)
             and bool(np.abs(d).max() <= limits.drive_torque_range))
    return (bool(imu), bool(hip), bool(stroke), bool(sprocket), bool(pressure), bool(drive))
