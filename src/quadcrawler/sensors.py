"""Sensor models: ground truth in, seeded readings out (:class:`SensorModel`, :class:`SensorFrame`).

The machine carries (parameters in :class:`quadcrawler.sensor_spec.SensorSpec`,
the machine file's ``[sensors]`` table):

* an IMU at the {B} origin (the platform's centre of gravity), axes along {B}:
  a gyro measuring the angular velocity of {B} in {B}, rad/s, and an
  accelerometer measuring the specific force in {B}, m/s^2,

      gyro  = w_b + b_g + n_g,        f = R_ab^T (a_a - g_a) + b_a + n_a,

  with ``g_a = (0, 0, -GRAVITY)`` (so a platform at rest reads ``+g`` along
  the world's up), white noise ``n`` of standard deviation
  ``noise_density * sqrt(rate)`` per sample, and a bias ``b = c + m``: a
  constant ``c`` drawn once per run (1-sigma ``gyro_bias``/``accel_bias``) plus
  a first-order Gauss-Markov ``m_{k+1} = phi m_k + w_k``, ``phi = exp(-dt / tau)``,
  ``std(w) = sigma sqrt(1 - phi^2)`` (stationary 1-sigma ``sigma`` = the bias
  instability). Readings saturate at the range;
* hip angle encoders: ``alpha`` rounded to the resolution;
* cylinder stroke sensors: stroke plus white noise, rounded to the resolution;
* sprocket encoders (incremental): the count ``floor(beta / step)``,
  ``step = 2 pi / counts_per_rev``, reported as the angle ``count * step``;
* chamber pressures (cap, rod) per cylinder: plus white noise, clipped to the
  transducer's range;
* track drive torques (from each drive motor's port pressures): plus white
  noise, clipped to the range.

Two sources of truth: per step (:meth:`SensorModel.sample`, what the MuJoCo
plant's ``gyro``/``accelerometer`` sensors and chamber states will give), and a
kinematic :class:`~quadcrawler.trajectory.Trajectory`
(:func:`imu_truth_from_trajectory`, :func:`frames_from_trajectory`). Ground
truth is kept apart (:class:`ImuTruth`) and used only for scoring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .constants import GRAVITY
from .hydraulics.system import stroke_length
from .machine import Machine
from .rotations import log_so3
from .sensor_spec import SensorSpec
from .trajectory import Trajectory

__all__ = [
    "CHANNELS",
    "ImuTruth",
    "SensorFrame",
    "SensorModel",
    "SensorTruth",
    "frames_from_trajectory",
    "imu_truth_from_trajectory",
    "quantize",
]

CHANNELS = ("imu", "hip", "stroke", "sprocket", "pressure", "drive")
"""Channel groups of a :class:`SensorFrame`, in the order of its ``valid`` flags."""

G_A = np.array([0.0, 0.0, -GRAVITY])
"""Gravitational acceleration in {A}, m/s^2."""


@dataclass(frozen=True, eq=False)
class SensorTruth:
    """The true values the machine's sensors see at one sample instant.

    Attributes
    ----------
    t : float, s
    gyro_b : ndarray, shape (3,), rad/s
        Angular velocity of {B} in {B} (MuJoCo's ``gyro`` at the {B} origin).
    specific_force_b : ndarray, shape (3,), m/s^2
        Specific force ``R_ab^T (a_a - g_a)`` there (MuJoCo's ``accelerometer``; +g up at rest).
    alpha : ndarray, shape (4,), rad
        Hip joint angles.
    beta : ndarray, shape (4,), rad
        Sprocket angles: the integral of the drive's rate (the track's belt).
    stroke : ndarray, shape (4,), m
    pressure : ndarray, shape (4, 2), Pa, or None
        Chamber pressures (cap, rod) of the pressure model (None without one).
    drive_torque : ndarray, shape (4,), N m, or None
        Torque each track drive applies to its sprocket (+ driving the machine
        forward): the sprocket radius times the track's longitudinal ground force
        (None where the engine has no such force).
    """

    t: float
    gyro_b: np.ndarray
    specific_force_b: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    stroke: np.ndarray
    pressure: np.ndarray | None
    drive_torque: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class SensorFrame:
    """One sample of every sensor (the readings, never ground truth).

    Attributes
    ----------
    t : float, s
        Timestamp of the sample.
    gyro_b : ndarray, shape (3,), rad/s, in {B}
        Angular velocity reading.
    accel_b : ndarray, shape (3,), m/s^2, in {B}
        Specific force reading (``+g`` up at rest).
    alpha : ndarray, shape (4,), rad
        Hip encoder readings, leg order.
    stroke : ndarray, shape (4,), m
        Cylinder stroke readings (piston position from the closed length).
    beta : ndarray, shape (4,), rad
        Sprocket encoder angles (count times the angle step).
    pressure : ndarray, shape (4, 2), Pa
        Chamber pressures (cap side, rod side) per cylinder.
    valid : tuple of bool
        The device's own status per channel (:data:`CHANNELS`): False where
        a channel has no source (no chamber model) or reports a fault.
    drive_torque : ndarray, shape (4,), N m
        Track drive torque readings (+ driving forward; zeros where invalid).
    """

    t: float
    gyro_b: np.ndarray
    accel_b: np.ndarray
    alpha: np.ndarray
    stroke: np.ndarray
    beta: np.ndarray
    pressure: np.ndarray
    valid: tuple[bool, ...] = (True, True, True, True, True, True)
    drive_torque: np.ndarray = field(default_factory=lambda: np.zeros(4))


def quantize(x: np.ndarray, step: float) -> np.ndarray:
    """``x`` rounded to the nearest multiple of ``step`` (same unit)."""
    return np.round(np.asarray(x, dtype=float) / step) * step


class _GaussMarkov:
    """A first-order Gauss-Markov process per axis, started from its stationary law."""

    def __init__(self, sigma: float, tau: float, dt: float, n: int, rng: np.random.Generator):
        self.phi = math.exp(-dt / tau)
        self.w_std = sigma * math.sqrt(1.0 - self.phi**2)
        self.x = sigma * rng.standard_normal(n)

    def step(self, rng: np.random.Generator) -> np.ndarray:
        self.x = self.phi * self.x + self.w_std * rng.standard_normal(self.x.shape[0])
        return self.x


class SensorModel:
    """Seeded sensors of one machine; :meth:`sample` turns truth into a :class:`SensorFrame`.

    Parameters
    ----------
    spec : SensorSpec
        Sensor parameters (``machine.sensors``).
    rng : numpy.random.Generator
        The only source of randomness: constant biases are drawn here, in a
        fixed order, then each sample draws its noise. The drive torques draw from
        a child stream of it (``rng.spawn``), so that the other channels' draws do
        not depend on whether a machine reads its drives.

    Attributes
    ----------
    gyro_bias_constant, accel_bias_constant : ndarray, shape (3,)
        The constant biases of this run, rad/s and m/s^2 (truth, for scoring).
    """

    def __init__(self, spec: SensorSpec, rng: np.random.Generator) -> None:
        self.spec = spec
        self.rng = rng
        try:
            self._rng_drive = rng.spawn(1)[0]
        except (AttributeError, TypeError, ValueError):  # a bit generator without a seed sequence
            self._rng_drive = rng
        dt = spec.dt
        self.gyro_bias_constant = spec.gyro_bias * rng.standard_normal(3)
        self.accel_bias_constant = spec.accel_bias * rng.standard_normal(3)
        self._gyro_gm = _GaussMarkov(
            spec.gyro_bias_instability, spec.gyro_bias_time_constant, dt, 3, rng)
        self._accel_gm = _GaussMarkov(
            spec.accel_bias_instability, spec.accel_bias_time_constant, dt, 3, rng)
        self._gyro_std = spec.gyro_noise_density * math.sqrt(spec.imu_rate_hz)
        self._accel_std = spec.accel_noise_density * math.sqrt(spec.imu_rate_hz)
        self._beta_step = 2.0 * math.pi / spec.sprocket_counts_per_rev
        self._kernel: Any = None  # the compiled arithmetic, loaded on the first sample
        self._P = np.array([
            spec.gyro_range, spec.accel_range, spec.hip_encoder_resolution, self._beta_step,
            spec.stroke_noise, spec.stroke_resolution, spec.pressure_noise,
            spec.pressure_range, spec.drive_torque_noise, spec.drive_torque_range,
            self._gyro_std, self._accel_std, self._gyro_gm.phi, self._gyro_gm.w_std,
            self._accel_gm.phi, self._accel_gm.w_std, *self.gyro_bias_constant,
            *self.accel_bias_constant], dtype=float)
        self._S = np.zeros(6)  # the two Gauss-Markov biases, the kernel's state
        self._out = np.zeros(30)
        self._has = np.zeros(3, dtype=np.bool_)
        self._zero4 = np.zeros(4)
        self._zero42 = np.zeros((4, 2))

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_kernel"] = None  # loaded again on the next sample
        return state

    @property
    def gyro_bias(self) -> np.ndarray:
        """The gyro's whole bias now (constant plus Gauss-Markov), rad/s, in {B}."""
        return self.gyro_bias_constant + self._gyro_gm.x

    def sample(
        self,
        t: float,
        gyro_b: np.ndarray,
        specific_force_b: np.ndarray,
        alpha: np.ndarray,
        beta: np.ndarray,
        stroke: np.ndarray | None = None,
        pressure: np.ndarray | None = None,
        drive_torque: np.ndarray | None = None,
    ) -> SensorFrame:
        """Readings of one sample from the true values (see :meth:`sample_reference`).

        The normals are drawn as the reference draws them (one array per sample, the
        drive's from its own stream); the arithmetic is one compiled call
        (:func:`quadcrawler._sensor_kernels.sample_readings`), to the bit the
        reference's on one machine.
        """
        k = self._kernel
        if k is None:
            from ._sensor_kernels import sample_readings

            k = self._kernel = sample_readings
        S, gg, ga = self._S, self._gyro_gm, self._accel_gm
        if gg.x.base is not S or ga.x.base is not S:  # the reference stepped them last
            S[:3], S[3:] = gg.x, ga.x
            gg.x, ga.x = S[:3], S[3:]
        z = self.rng.standard_normal(24)
        zd = self._rng_drive.standard_normal(4)
        has = self._has
        ok_s, ok_p, ok_d = stroke is not None, pressure is not None, drive_torque is not None
        has[0], has[1], has[2] = ok_s, ok_p, ok_d
        out = self._out
        k(self._P, S, z, zd, np.asarray(gyro_b, dtype=float),
          np.asarray(specific_force_b, dtype=float), np.asarray(alpha, dtype=float),
          np.asarray(beta, dtype=float),
          self._zero4 if stroke is None else np.asarray(stroke, dtype=float),
          self._zero42 if pressure is None else np.asarray(pressure, dtype=float),
          self._zero4 if drive_torque is None else np.asarray(drive_torque, dtype=float),
          has, out)
        r = out.copy()
        # the frozen dataclass's __init__ (an object.__setattr__ per field) skipped: every
        # field set here, as SensorFrame(...) would
        frame = object.__new__(SensorFrame)
        frame.__dict__.update({
            "t": float(t), "gyro_b": r[0:3], "accel_b": r[3:6], "alpha": r[6:10],
            "stroke": r[14:18], "beta": r[10:14], "pressure": r[18:26].reshape(4, 2),
            "valid": (True, True, ok_s, True, ok_p, ok_d), "drive_torque": r[26:30]})
        return frame

    def sample_reference(
        self,
        t: float,
        gyro_b: np.ndarray,
        specific_force_b: np.ndarray,
        alpha: np.ndarray,
        beta: np.ndarray,
        stroke: np.ndarray | None = None,
        pressure: np.ndarray | None = None,
        drive_torque: np.ndarray | None = None,
    ) -> SensorFrame:
        """Readings of one sample from the true values, in plain NumPy (the reference of
        :meth:`sample`).

        Parameters
        ----------
        t : float, s
        gyro_b : ndarray, shape (3,), rad/s, in {B}
            True angular velocity of {B}.
        specific_force_b : ndarray, shape (3,), m/s^2, in {B}
            True ``R_ab^T (a_a - g_a)`` at the IMU.
        alpha, beta : ndarray, shape (4,), rad
            True hip and sprocket angles.
        stroke : ndarray, shape (4,), m, optional
            True strokes (None: the channel is invalid, readings zero).
        pressure : ndarray, shape (4, 2), Pa, optional
            True chamber pressures (None: invalid, readings zero).
        drive_torque : ndarray, shape (4,), N m, optional
            True track drive torques (None: invalid, readings zero).

        Returns
        -------
        SensorFrame
        """
        s, rng = self.spec, self.rng
        bg = self.gyro_bias_constant + self._gyro_gm.step(rng)
        ba = self.accel_bias_constant + self._accel_gm.step(rng)
        gyro = np.clip(np.asarray(gyro_b, float) + bg + self._gyro_std * rng.standard_normal(3),
                       -s.gyro_range, s.gyro_range)
        accel = np.clip(
            np.asarray(specific_force_b, float) + ba + self._accel_std * rng.standard_normal(3),
            -s.accel_range, s.accel_range)
        alpha_m = quantize(alpha, s.hip_encoder_resolution)
        beta_m = np.floor(np.asarray(beta, float) / self._beta_step) * self._beta_step
        noise_stroke = rng.standard_normal(4)
        noise_p = rng.standard_normal((4, 2))
        if stroke is None:
            stroke_m, ok_stroke = np.zeros(4), False
        else:
            stroke_m = quantize(np.asarray(stroke, float) + s.stroke_noise * noise_stroke,
                                s.stroke_resolution)
            ok_stroke = True
        if pressure is None:
            p_m, ok_p = np.zeros((4, 2)), False
        else:
            p_m = np.clip(np.asarray(pressure, float) + s.pressure_noise * noise_p,
                          0.0, s.pressure_range)
            ok_p = True
        noise_d = self._rng_drive.standard_normal(4)
        if drive_torque is None:
            d_m, ok_d = np.zeros(4), False
        else:
            d_m = np.clip(np.asarray(drive_torque, float) + s.drive_torque_noise * noise_d,
                          -s.drive_torque_range, s.drive_torque_range)
            ok_d = True
        return SensorFrame(float(t), gyro, accel, alpha_m, stroke_m, beta_m, p_m,
                           (True, True, ok_stroke, True, ok_p, ok_d), d_m)


@dataclass(frozen=True, eq=False)
class ImuTruth:
    """Ground truth at the sensor sample times of a trajectory (for scoring only).

    Attributes
    ----------
    t : ndarray, shape (n,), s
    rows : ndarray, shape (n,), int
        Trajectory rows of the samples.
    gyro_b : ndarray, shape (n, 3), rad/s, in {B}
    specific_force_b : ndarray, shape (n, 3), m/s^2, in {B}
    accel_a : ndarray, shape (n, 3), m/s^2, in {A}
        Acceleration of the {B} origin.
    R_ab : ndarray, shape (n, 3, 3)
    twist_b : ndarray, shape (n, 6)
    alpha, beta : ndarray, shape (n, 4), rad
    gyro_bias_constant_b, accel_bias_constant_b : ndarray, shape (3,), optional
        The run's constant biases (rad/s, m/s^2), when the readings were made
        by :func:`frames_from_trajectory`.
    """

    t: np.ndarray
    rows: np.ndarray
    gyro_b: np.ndarray
    specific_force_b: np.ndarray
    accel_a: np.ndarray
    R_ab: np.ndarray
    twist_b: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    gyro_bias_constant_b: np.ndarray | None = None
    accel_bias_constant_b: np.ndarray | None = None


def _attitude_rates(R_ab: np.ndarray, dt: float) -> np.ndarray:
    """Angular velocity in {B} from consecutive attitudes, rad/s, shape (n, 3)."""
    n = R_ab.shape[0]
    out = np.empty((n, 3))
    if n < 2:
        out[:] = 0.0
        return out
    Rt = np.swapaxes(R_ab, -1, -2)
    if n > 2:
        out[1:-1] = log_so3(Rt[:-2] @ R_ab[2:]) / (2.0 * dt)
    out[0] = log_so3(Rt[0] @ R_ab[1]) / dt
    out[-1] = log_so3(Rt[-2] @ R_ab[-1]) / dt
    return out


def imu_truth_from_trajectory(traj: Trajectory, rate_hz: float) -> ImuTruth:
    """True IMU signals of a kinematic trajectory, sampled at ``rate_hz``.

    The gyro is the platform's angular velocity in {B} differenced from the
    attitude itself, ``w_k = log(R_{k-1}^T R_{k+1}) / (2 dt)`` (central; one-sided
    at the ends): where the kinematic engine's contact correction does not act
    this equals ``twist_b[:, 3:]`` to the integration's round-off (tested), and
    on uneven ground it also holds the rotation that correction applies to the
    pose, so the gyro agrees with the attitude it is scored against. The
    acceleration of the {B} origin is differentiated from the position twice
    with second-order central differences on the trajectory's own step
    (``numpy.gradient``, one-sided at the ends):
    ``a_a(t_k) ~ (p_{k+1} - 2 p_k + p_{k-1}) / dt^2`` in the interior (the
    two gradients span 2 dt each), then ``f_b = R_ab^T (a_a - g_a)``.

    Parameters
    ----------
    traj : Trajectory
        Its step must divide the sample period (1 ms and 200 Hz: every 5th row).
    rate_hz : float, Hz

    Returns
    -------
    ImuTruth
    """
    dt = float(traj.t[1] - traj.t[0])
    every = round(1.0 / (rate_hz * dt))
    if every < 1 or abs(every * dt * rate_hz - 1.0) > 1e-6:
        raise ValueError(f"trajectory step {dt:g} s does not divide the sample period "
                         f"1/{rate_hz:g} s")
    w_b = _attitude_rates(traj.R_ab, dt)
    vel = np.gradient(traj.position_a, traj.t, axis=0)
    acc = np.gradient(vel, traj.t, axis=0)
    rows = np.arange(0, len(traj.t), every)
    R = traj.R_ab[rows]
    f_b = np.einsum("nji,nj->ni", R, acc[rows] - G_A)
    return ImuTruth(traj.t[rows], rows, w_b[rows], f_b, acc[rows], R,
                    traj.twist_b[rows], traj.alpha[rows], traj.beta[rows])


def frames_from_trajectory(
    machine: Machine, traj: Trajectory, rng: np.random.Generator, spec: SensorSpec | None = None
) -> tuple[list[SensorFrame], ImuTruth]:
    """Sensor readings along a kinematic trajectory, and the truth at their times.

    Strokes come from the hip angles through the cylinder linkage
    (:func:`quadcrawler.hydraulics.system.stroke_length`) when the machine has
    hydraulics; the kinematic engine has no chamber pressures, so that
    channel is invalid.

    Parameters
    ----------
    machine : Machine
    traj : Trajectory
    rng : numpy.random.Generator
    spec : SensorSpec, optional
        Default ``machine.sensors``.

    Returns
    -------
    frames : list of SensorFrame
    truth : ImuTruth
    """
    spec = machine.sensors if spec is None else spec
    truth = imu_truth_from_trajectory(traj, spec.imu_rate_hz)
    model = SensorModel(spec, rng)
    hyd = machine.hydraulics
    strokes = None if hyd is None else stroke_length(hyd, truth.alpha) - hyd.length_min
    frames = [
        model.sample(truth.t[k], truth.gyro_b[k], truth.specific_force_b[k], truth.alpha[k],
                     truth.beta[k], None if strokes is None else strokes[k])
        for k in range(len(truth.t))
    ]
    truth = replace(truth, gyro_bias_constant_b=model.gyro_bias_constant,
                    accel_bias_constant_b=model.accel_bias_constant)
    return frames, truth
