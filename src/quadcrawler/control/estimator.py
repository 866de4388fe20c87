"""State estimation from the sensors alone: an :class:`Estimate` per sample (:class:`Estimator`).

**Attitude and gyro bias: an error-state Kalman filter on SO(3)** (Sola,
*Quaternion kinematics for the error-state Kalman filter*, 2017, sections 5-7;
here with rotation matrices). Nominal state: ``R_ab`` (yaw included, but
unobservable without a heading sensor), gyro bias ``b_g`` and accelerometer
bias ``b_a`` in {B}; error state ``dx = [dtheta, db_g, db_a]`` (9) with the
attitude error local: ``R_true = R_hat exp(S(dtheta))``.

* Propagation with the bias-corrected gyro ``w = gyro - b_g`` over ``dt``:
  ``R <- R expm(S(w dt))`` (on the manifold, never by adding rates to
  angles), ``P <- F P F^T + Q`` with ``F = [[expm(-S(w dt)), -I dt, 0], [0, I, 0],
  [0, 0, I]]`` and ``Q = diag(N_g^2 dt, q_bg, q_ba)``: ``N_g`` the gyro noise
  density, ``q = sigma^2 (1 - exp(-2 dt / tau))`` the Gauss-Markov bias
  increment (for runs much shorter than ``tau`` the filter's random walk and
  the sensor's Gauss-Markov bias have the same law).
* Accelerometer update: ``f = a_b + R^T (0, 0, g) + b_a + n``, with ``a_b``
  the platform's own acceleration in {B} taken from the no-slip odometry
  (``a_b = dv_b/dt + w x v_b``, the velocity differenced over
  ``accel_window``). That acceleration is the one of ``(rate_window +
  accel_window) / 2`` ago, so the accelerometer sample of then is used, with
  the attitude of then: ``R_then = R_now dR^T``, local errors
  ``dtheta_then = dR dtheta_now``, ``dR = R_then^T R_now`` from the gyro;
  ``H = [S(R_then^T (0, 0, g)) dR, 0, I]``; noise
  ``N_a^2 rate + dynamic_accel_std^2`` per axis (the second term: what the
  odometry's acceleration misses). An innovation with NIS above ``gate_nis``
  (chi-square, 3 dof, 99.9 %) is not used; after ``gate_max_rejects`` in a row
  one is used with its noise scaled to pass the gate (re-levelling). No
  update is made before the odometry's windows have filled once.
  Joseph-form covariance update.
* Roll and pitch follow from the gravity direction in {B},
  ``g_b = R^T e_z = (-sin p, sin r cos p, cos r cos p)``: ``roll = atan2(g_y, g_z)``,
  ``pitch = -asin(g_x)``; with ``dg_b = S(g_b) dtheta`` their covariance is
  ``J P_thth J^T``, ``J = [d(roll, pitch)/dg_b] S(g_b)`` (a rotation about the
  vertical, the unobservable yaw, changes neither).

Why an own EKF and not a library filter: ``imufusion.Ahrs`` (x-io's revised
Madgwick/complementary filter) and ``ahrs.filters.Mahony`` estimate a gyro
offset but report no covariance; ``ahrs.filters.EKF`` has no bias state and
keeps the covariance of quaternion components. The estimator must report a
covariance of roll, pitch and bias that NEES can test, so it is written here
(about 80 lines of NumPy); ``imufusion`` (a test dependency, C, z-up NWU like {A})
is the independent check of its frames and signs in the tests.

**Support plane and height** (no terrain map): the sprocket centres
``s_i`` (:func:`quadcrawler.kinematics.sprocket_positions` of the hip
encoders) are rotated into the heading frame {H} (z up, x along the
heading: ``R_hb = Ry(pitch) Rx(roll)``); the least-squares plane
``z = a x + b y + c`` through them (all four, or the three in contact when
one has lifted off) has the unit normal ``n_h ~ (-a, -b, 1)``. The ground
lies ``r`` below the sprocket centres along ``n`` (equal radii: the mean
``r``), so the height of the {B} origin above it, along the normal, is
``h = mean(r_i) - mean(n . p_i)``.

**Body velocity and yaw rate**: the paper's forward model
(:func:`quadcrawler.model.forward_twist`: minimum-norm least squares of
``L X_dot = -J* q_dot``) at the estimated attitude, the hip encoder angles,
contact normals ``n_h`` and ``q_dot`` from the hip and sprocket encoders
(differenced over ``rate_window``). The yaw rate is the ZYX heading rate
``(sin r w_y + cos r w_z) / cos p`` of that twist (``yaw_rate``) and of the
bias-corrected gyro (``yaw_rate_gyro``).

**Contact** per crawler from the chamber pressures: the load pressure
``p_L = p_cap - (A_rod / A_cap) p_rod`` (the cylinder force over the piston
area) above ``contact_on_pressure`` sets contact, below
``contact_off_pressure`` clears it (hysteresis); unknown (held) while the
pressures are invalid, all four in contact at start. The crawler loads
(:func:`crawler_loads`) take the track thrust's share of the hip torque out
with the drive torques, while those are fresh (``thrust_compensated``; at
most ``drive_max_age`` samples since the last accepted one).

**Guards**: every sample passes :func:`quadcrawler.control.guards.check_frame`;
a rejected channel is replaced by the prediction (the last accepted gyro
rate, no accelerometer update; hip and sprocket angles extrapolated with
their last rates; contact held) and its consecutive rejects are counted.

**Compiled step**: :class:`Estimator` runs all of the above for one sample in one call of
the compiled :func:`._estimator_kernels.step_packed` (the reference SVD odometry, where
the compiled forward model hands over, in between); :class:`ReferenceEstimator` is the
same step in NumPy, the reference the tests hold it to (1e-10). The file is long (about
1050 lines) but one coherent unit: both estimators share the settings, the
:class:`Estimate`, the loads and the equations written once in this docstring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .._kernels import X_SIZE, forward_state, machine_params
from .._terrain_kernels import SLOPE
from ..batch import FALLBACK_COND
from ..constants import GRAVITY
from ..hydraulics.system import stroke_jacobian
from ..kinematics import (
    ContactJacobians,
    alpha_jacobians,
    contact_frames,
    sprocket_positions,
)
from ..machine import Machine, machine_hydraulics
from ..model import LEG_SINGULARITY_TOL, forward_twist, leg_flags
from ..rotations import cross3, expm_so3, rpy_to_matrix, skew
from ..sensor_spec import SensorSpec
from ..sensors import CHANNELS, SensorFrame
from ..state import State, pack_rates
from ..terrain import plane_params
from . import _estimator_kernels as ek
from .guards import GuardLimits, check_frame, guard_limits

__all__ = [
    "Estimate",
    "Estimator",
    "EstimatorSettings",
    "ReferenceEstimator",
    "crawler_loads",
    "estimate_from",
    "roll_pitch_jacobian",
]

E_Z = np.array([0.0, 0.0, 1.0])
_EYE3 = np.eye(3)
_EYE9 = np.eye(9)


@dataclass(frozen=True)
class EstimatorSettings:
    """Tuning of the :class:`Estimator` (SI units).

    Attributes
    ----------
    dynamic_accel_std : float, m/s^2
        Per-axis allowance for platform acceleration the odometry misses.
    gate_nis : float
        Chi-square gate of the accelerometer innovation (3 dof; 16.27 is 99.9 %).
    gate_max_rejects : int
        Gated updates in a row after which one is forced through.
    rate_window : float, s
        Window over which encoder angles are differenced into rates.
    accel_window : float, s
        Window over which the odometry velocity is differenced into an acceleration.
    compensate_acceleration : bool
        Subtract the odometry's acceleration from the accelerometer.
    initial_attitude_std : float, rad
        Floor of the initial roll and pitch 1-sigma (levelled from one sample
        of a machine that may already be accelerating: 0.05 m/s^2 is 0.3 deg).
    initial_yaw_std : float, rad
    contact_on_pressure, contact_off_pressure : float, Pa
        Load-pressure hysteresis of the contact flags.
    drive_max_age : int
        Samples after the last accepted drive torque that it is still used to take
        the thrust out of the crawler loads (20: 0.1 s at 200 Hz).
    fast_odometry : bool
        Solve the odometry's forward model with the compiled single-state kernel
        (:func:`quadcrawler._kernels.forward_state`, within 1e-12 of the reference on
        well-conditioned states) and fall back to the reference SVD
        (:func:`quadcrawler.model.forward_twist`) where its condition estimate exceeds
        :data:`quadcrawler.batch.FALLBACK_COND` or a leg is near singular; False: the
        reference always.
    control_rate_hz : float, Hz
        The guard rejects samples older than two of its periods.
    max_dt : float, s
        Longest propagation step (a longer gap is propagated as this).
    """

    dynamic_accel_std: float = 0.02
    gate_nis: float = 16.27
    gate_max_rejects: int = 200
    rate_window: float = 0.1
    accel_window: float = 0.2
    compensate_acceleration: bool = True
    initial_attitude_std: float = math.radians(0.5)
    initial_yaw_std: float = math.radians(1.0)
    contact_on_pressure: float = 8e5
    contact_off_pressure: float = 4e5
    drive_max_age: int = 20
    fast_odometry: bool = True
    control_rate_hz: float = 100.0
    max_dt: float = 0.05


@dataclass(frozen=True, eq=False)
class Estimate:
    """What the estimator knows at one instant.

    Attributes
    ----------
    t : float, s
    roll, pitch : float, rad
        ZYX attitude (docs/conventions.md section 1).
    yaw_rate : float, rad/s
        ZYX heading rate of the no-slip model's twist.
    yaw_rate_gyro : float, rad/s
        ZYX heading rate of the bias-corrected gyro.
    height : float, m
        {B} origin above the support plane, along its normal.
    support_normal_h : ndarray, shape (3,)
        Unit upward normal of the support plane in {H} (z up, x along the heading).
    support_normal_b : ndarray, shape (3,)
        The same normal in {B}.
    plane_residual : float, m
        RMS distance of the sprocket centres used from the fitted plane.
    twist_b : ndarray, shape (6,)
        [v (m/s); w (rad/s)] in {B} from the no-slip model.
    angular_velocity_b : ndarray, shape (3,), rad/s, in {B}
        Bias-corrected gyro.
    gyro_bias_b : ndarray, shape (3,), rad/s
    accel_bias_b : ndarray, shape (3,), m/s^2
    alpha, alpha_rate : ndarray, shape (4,), rad and rad/s
        Hip angles and their rates (measured, or predicted where rejected).
    sprocket_rate : ndarray, shape (4,), rad/s
    contact : tuple of bool
        Per crawler, leg order.
    pressure : ndarray, shape (4, 2), Pa
        Last accepted chamber pressures (cap, rod) per cylinder (zeros before any).
    crawler_load : ndarray, shape (4,), N
        Ground load on each crawler from its cylinder's force by virtual work
        (:func:`crawler_loads`; zeros before any pressure sample).
    drive_torque : ndarray, shape (4,), N m
        Last accepted track drive torques (zeros before any).
    thrust_compensated : bool
        The loads had the track thrust taken out with fresh drive torques (else
        they hold it: a skid-steer turn's thrusts then read as warp loads).
    covariance : ndarray, shape (5, 5)
        Of (roll, pitch, b_gx, b_gy, b_gz): rad^2, rad^2/s, rad^2/s^2.
    accepted : tuple of bool
        Channels accepted this step (:data:`~quadcrawler.sensors.CHANNELS`).
    consecutive_rejects : tuple of int
        Per channel.
    accel_gated : int
        Accelerometer updates refused by the NIS gate in a row.
    status : str
        ``"initialising"`` (until accepted IMU, hip and sprocket samples have
        come and the first accelerometer update, after the odometry's
        windows filled, has levelled the filter: 0.3 s by default),
        ``"ok"``, or ``"degraded"`` (the IMU, hip or sprocket channel rejected
        this step; stroke and pressure rejects show in ``accepted`` and
        ``consecutive_rejects`` only, since a machine may lack those sources).
    model_status : str
        The forward model's status (``"ok"``, ``"near_singular"``, ...).
    """

    t: float
    roll: float
    pitch: float
    yaw_rate: float
    yaw_rate_gyro: float
    height: float
    support_normal_h: np.ndarray
    support_normal_b: np.ndarray
    plane_residual: float
    twist_b: np.ndarray
    angular_velocity_b: np.ndarray
    gyro_bias_b: np.ndarray
    accel_bias_b: np.ndarray
    alpha: np.ndarray
    alpha_rate: np.ndarray
    sprocket_rate: np.ndarray
    contact: tuple[bool, bool, bool, bool]
    pressure: np.ndarray
    crawler_load: np.ndarray
    covariance: np.ndarray
    accepted: tuple[bool, ...]
    consecutive_rejects: tuple[int, ...]
    accel_gated: int
    status: str
    model_status: str
    drive_torque: np.ndarray = field(default_factory=lambda: np.zeros(4))
    thrust_compensated: bool = False


def estimate_from(
    t: float, roll: float, pitch: float, height: float, alpha: np.ndarray, *,
    support_normal_h: np.ndarray | None = None, yaw_rate: float = 0.0,
    crawler_load: np.ndarray | None = None, pressure: np.ndarray | None = None,
    consecutive_rejects: tuple[int, ...] = (0, 0, 0, 0, 0, 0), status: str = "ok",
    thrust_compensated: bool = False,
) -> Estimate:
    """An :class:`Estimate` made from given values (another estimator's, or a test's).

    Unset fields are those of a machine standing still on level ground: zero
    rates and biases, covariance of 0.1 deg and 1 mrad/s, four crawlers down.
    """
    n = np.array([0.0, 0.0, 1.0]) if support_normal_h is None else np.asarray(
        support_normal_h, dtype=float)
    R_hb = rpy_to_matrix(np.array([roll, pitch, 0.0]))
    cov = np.diag([math.radians(0.1) ** 2] * 2 + [1e-6] * 3)
    w = np.array([0.0, 0.0, yaw_rate])
    return Estimate(
        t=float(t), roll=float(roll), pitch=float(pitch), yaw_rate=float(yaw_rate),
        yaw_rate_gyro=float(yaw_rate), height=float(height), support_normal_h=n,
        support_normal_b=R_hb.T @ n, plane_residual=0.0, twist_b=np.zeros(6),
        angular_velocity_b=w, gyro_bias_b=np.zeros(3), accel_bias_b=np.zeros(3),
        alpha=np.asarray(alpha, dtype=float), alpha_rate=np.zeros(4), sprocket_rate=np.zeros(4),
        contact=(True, True, True, True),
        pressure=np.zeros((4, 2)) if pressure is None else np.asarray(pressure, dtype=float),
        crawler_load=np.zeros(4) if crawler_load is None else np.asarray(crawler_load, float),
        covariance=cov, accepted=(True,) * 6, consecutive_rejects=tuple(consecutive_rejects),
        accel_gated=0, status=status, model_status="ok", thrust_compensated=thrust_compensated)


def crawler_loads(machine: Machine, alpha: np.ndarray, pressure: np.ndarray,
                  drive_torque: np.ndarray | None = None) -> np.ndarray:
    """Ground load on each crawler (N) from its cylinder's chamber pressures.

    The cylinder force ``F = p_A A_A - p_B A_B`` holds the leg against the
    ground's force on the crawler, which reaches the link at the axle (the
    crawler's pitch hinge): the load N along z_B and the track's thrust
    ``T = tau / r`` along x_B (``tau`` the drive torque). By virtual work on the
    joint angle (as :func:`quadcrawler.hydraulics.statics.static_loads`; the axle
    at ``(d l cos alpha, -l sin alpha)`` from the hip, d = +1 forward, -1 backward),
    ``F dL/dalpha = l cos alpha N + d l sin alpha T``, so
    ``N = (F dL/dalpha - d l sin alpha T) / (l cos alpha) + m_crawler g + m_link g / 2``.
    Without the thrust term a skid-steer turn (left tracks pushing, right ones
    braking) reads as a warp of the loads (legs 1 and 4 against 2 and 3).

    Parameters
    ----------
    machine : Machine
    alpha : ndarray, shape (4,), rad
    pressure : ndarray, shape (4, 2), Pa
        Cap and rod chamber pressures per leg.
    drive_torque : ndarray, shape (4,), N m, optional
        Track drive torques (+ driving forward); None: no thrust term.
    """
    hyd = machine_hydraulics(machine)
    force = pressure[:, 0] * hyd.cap_area - pressure[:, 1] * hyd.rod_area
    lc = machine.link_lengths * np.cos(alpha)
    lc = np.where(np.abs(lc) < 1e-3, np.copysign(1e-3, lc), lc)
    m_c = np.array([leg.crawler_mass for leg in machine.legs])
    m_l = np.array([leg.link_mass for leg in machine.legs])
    moment = force * stroke_jacobian(hyd, alpha)
    if drive_torque is not None:
        thrust = np.asarray(drive_torque, dtype=float) / machine.sprocket_radii
        moment = moment - machine.directions * machine.link_lengths * np.sin(alpha) * thrust
    return moment / lc + (m_c + 0.5 * m_l) * GRAVITY


def roll_pitch_jacobian(R_ab: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Roll, pitch and their Jacobian with respect to a local attitude error.

    Parameters
    ----------
    R_ab : ndarray, shape (3, 3)

    Returns
    -------
    roll, pitch : float, rad
    J : ndarray, shape (2, 3)
        d(roll, pitch) / d dtheta for ``R = R_ab expm(S(dtheta))``.
    """
    g = R_ab[2]  # R^T e_z: the world's up in {B}
    gx, gy, gz = float(g[0]), float(g[1]), float(g[2])
    roll = math.atan2(gy, gz)
    pitch = -math.asin(max(-1.0, min(1.0, gx)))
    q = max(gy * gy + gz * gz, 1e-12)
    d = np.array([[0.0, gz / q, -gy / q], [-1.0 / math.sqrt(q), 0.0, 0.0]])
    return roll, pitch, d @ skew(g)


def _reference_odometry(machine: Machine, R_hb: np.ndarray, n_h: np.ndarray,
                        alpha: np.ndarray, alpha_rate: np.ndarray,
                        beta_rate: np.ndarray) -> tuple[np.ndarray, str]:
    """The odometry's twist and status by the reference forward model (minimum-norm SVD,
    :func:`quadcrawler.model.forward_twist`) at the pose {B} in {H}, the support normal
    ``n_h`` under every crawler."""
    m = machine
    state = State(np.zeros(3), R_hb, alpha, outrigger=m.outriggers)
    s_b = sprocket_positions(m, alpha)
    j_b = alpha_jacobians(m, alpha)
    R_cb, frame_sin = contact_frames(R_hb, np.tile(n_h, (4, 1)))
    L = np.concatenate([R_cb, -R_cb @ skew(s_b)], axis=2).reshape(12, 6)
    J = np.zeros((12, 8))
    rows = np.arange(12).reshape(4, 3)
    J[rows, 2 * np.arange(4)[:, None]] = np.einsum("ijk,ik->ij", R_cb, j_b)
    J[3 * np.arange(4), 2 * np.arange(4) + 1] = -m.sprocket_radii
    jac = ContactJacobians(L, J, s_b, j_b, R_cb, frame_sin)
    sol = forward_twist(m, state, pack_rates(alpha_rate, beta_rate), jacobians=jac)
    return sol.twist, sol.status


class _Window:
    """The last n samples of a vector signal, for differencing over a window."""

    def __init__(self, n: int, width: int) -> None:
        self.t = np.full(n, np.nan)
        self.x = np.zeros((n, width))
        self.k = 0
        self.count = 0

    def push(self, t: float, x: np.ndarray) -> np.ndarray:
        """Store a sample; return the rate over the window (zero until two samples)."""
        n = self.t.shape[0]
        self.t[self.k] = t
        self.x[self.k] = x
        self.count = min(self.count + 1, n)
        oldest = (self.k + 1) % n if self.count == n else 0
        self.k = (self.k + 1) % n
        span = t - self.t[oldest]
        if self.count < 2 or not span > 0.0:
            return np.zeros(self.x.shape[1])
        return (x - self.x[oldest]) / span


class ReferenceEstimator:
    """The plain NumPy :class:`Estimator`: the reference its compiled step is held to.

    Attitude, gyro bias, support plane, height, velocity and contact from a :class:`SensorFrame`.

    Parameters
    ----------
    machine : Machine
    settings : EstimatorSettings, optional
    spec : SensorSpec, optional
        The sensors the filter assumes (default ``machine.sensors``).

    Notes
    -----
    One :meth:`step` per sensor sample (``spec.imu_rate_hz``); :meth:`reset`
    starts again. See the module docstring for the equations.
    """

    def __init__(
        self, machine: Machine, settings: EstimatorSettings | None = None,
        spec: SensorSpec | None = None,
    ) -> None:
        self.machine = machine
        self.settings = EstimatorSettings() if settings is None else settings
        self.spec = machine.sensors if spec is None else spec
        self.limits: GuardLimits = guard_limits(machine, self.settings.control_rate_hz)
        hyd = machine.hydraulics
        self._area_ratio = np.ones(4) if hyd is None else hyd.rod_area / hyd.cap_area
        s = self.spec
        self._sigma_bg0 = math.hypot(s.gyro_bias, s.gyro_bias_instability)
        self._sigma_ba0 = math.hypot(s.accel_bias, s.accel_bias_instability)
        self._r_accel = (s.accel_noise_density**2 * s.imu_rate_hz
                         + self.settings.dynamic_accel_std**2)
        # the compiled forward model's inputs, allocated once
        self._kP = machine_params(machine)
        self._kx = np.zeros(X_SIZE)
        self._kq = np.zeros(8)
        self._ktp = np.zeros(4)
        self._kout = np.zeros(18)
        # the covariance caps of _bound: attitude, gyro bias, accelerometer bias
        self._caps = np.r_[np.full(3, (math.pi / 2) ** 2), np.full(3, s.gyro_range**2),
                           np.full(3, s.accel_range**2)]
        self._caps.setflags(write=False)
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next accepted sample starts the filter again."""
        st, sp = self.settings, self.spec
        self.initialised = False
        self.t = -math.inf
        self.R_ab = np.eye(3)
        self.b_g = np.zeros(3)
        self.b_a = np.zeros(3)
        self.P = np.zeros((9, 9))
        self.gyro = np.zeros(3)
        self.alpha = 0.5 * (self.machine.alpha_lower + self.machine.alpha_upper)
        self.alpha_rate = np.zeros(4)
        self.beta = np.zeros(4)
        self.beta_rate = np.zeros(4)
        self.t_enc: float | None = None
        self.contact = [True, True, True, True]
        self.pressure = np.zeros((4, 2))
        self.load = np.zeros(4)
        self.drive_torque = np.zeros(4)
        self._drive_age = math.inf  # samples since the last accepted drive torque
        self.rejects = [0] * len(CHANNELS)
        self.gated = 0
        self._have = [False, False, False]  # imu, hip, sprocket seen
        n_rate = max(2, round(st.rate_window * sp.imu_rate_hz) + 1)
        n_acc = max(2, round(st.accel_window * sp.imu_rate_hz) + 1)
        self._alpha_win = _Window(n_rate, 4)
        self._beta_win = _Window(n_rate, 4)
        self._vel_win = _Window(n_acc, 3)
        # the odometry's acceleration is that of half the two windows ago: the
        # accelerometer sample (and the attitude) of then is held until it is used
        n_lag = round(0.5 * (st.rate_window + st.accel_window) * sp.imu_rate_hz)
        n_lag = n_lag if st.compensate_acceleration else 0
        self._lag_f = np.zeros((n_lag + 1, 3))
        self._lag_R = np.tile(np.eye(3), (n_lag + 1, 1, 1))
        self._lag_ok = np.zeros(n_lag + 1, dtype=bool)
        self._lag_k = 0
        # no accelerometer update before the odometry's windows are full
        self._warmup = (n_rate + n_acc - 1) if st.compensate_acceleration else 0
        self._since_start = 0
        self._steps = 0
        self._levelled = False
        self._twist = np.zeros(6)
        self._model_status = "ok"
        self._plane = (E_Z.copy(), 0.0, 0.0)

    # ------------------------------------------------------------------ filter
    def _start(self, accel_b: np.ndarray) -> None:
        fx, fy, fz = (float(v) for v in accel_b)
        roll, pitch = math.atan2(fy, fz), math.atan2(-fx, math.hypot(fy, fz))
        self.R_ab = rpy_to_matrix(np.array([roll, pitch, 0.0]))
        st = self.settings
        # one sample levels the platform: its error is the noise and bias over g
        s_lvl = math.sqrt(self._r_accel + self._sigma_ba0**2) / GRAVITY
        s0 = max(st.initial_attitude_std, s_lvl)
        self.P = np.diag(np.r_[s0**2, s0**2, st.initial_yaw_std**2,
                               np.full(3, self._sigma_bg0**2), np.full(3, self._sigma_ba0**2)])
        self.initialised = True

    def _propagate(self, gyro: np.ndarray, dt: float) -> None:
        if dt <= 0.0:
            return
        sp = self.spec
        w = gyro - self.b_g
        self.R_ab = self.R_ab @ expm_so3(w * dt)
        F = _EYE9.copy()
        F[:3, :3] = expm_so3(-w * dt)
        F[:3, 3:6] = -dt * _EYE3
        P = F @ self.P @ F.T
        idx = np.arange(3)
        P[idx, idx] += sp.gyro_noise_density**2 * dt
        P[idx + 3, idx + 3] += sp.gyro_bias_instability**2 * (
            1.0 - math.exp(-2.0 * dt / sp.gyro_bias_time_constant))
        P[idx + 6, idx + 6] += sp.accel_bias_instability**2 * (
            1.0 - math.exp(-2.0 * dt / sp.accel_bias_time_constant))
        self.P = P

    def _update_accel(self, accel_b: np.ndarray, a_b: np.ndarray, R_then: np.ndarray) -> None:
        """Accelerometer update with a sample taken at attitude ``R_then`` (a lag ago)."""
        g_b = GRAVITY * R_then[2]
        y = accel_b - (a_b + g_b + self.b_a)
        H = np.zeros((3, 9))
        # local error then = (R_then^T R_now) times the local error now
        H[:, :3] = skew(g_b) @ (R_then.T @ self.R_ab)
        H[:, 6:9] = _EYE3
        Rm = self._r_accel * _EYE3
        S = H @ self.P @ H.T + Rm
        nis = float(y @ np.linalg.solve(S, y))
        st = self.settings
        if not math.isfinite(nis):
            return
        if nis > st.gate_nis:
            self.gated += 1
            if self.gated <= st.gate_max_rejects:
                return
            Rm = Rm * (nis / st.gate_nis)
            S = H @ self.P @ H.T + Rm
        self.gated = 0
        K = np.linalg.solve(S, H @ self.P).T
        dx = K @ y
        IKH = _EYE9 - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ Rm @ K.T
        R_old = self.R_ab
        self.R_ab = R_old @ expm_so3(dx[:3])
        # the held attitudes keep their rotation relative to now: R_k <- C R_k
        C = self.R_ab @ R_old.T
        np.matmul(C, self._lag_R, out=self._lag_R)
        self.b_g = self.b_g + dx[3:6]
        self.b_a = self.b_a + dx[6:9]

    def _bound(self) -> None:
        """Keep the filter finite and bounded whatever it was fed (symmetric P, capped)."""
        P = 0.5 * (self.P + self.P.T)
        caps = self._caps
        d = np.diag(P)
        if np.any(d > caps) or not np.isfinite(P).all():
            if not np.isfinite(P).all():
                P = np.diag(caps)
            else:
                scale = np.sqrt(np.minimum(1.0, caps / np.maximum(d, 1e-300)))
                P = P * np.outer(scale, scale)
        self.P = P
        lim_g = 10.0 * self._sigma_bg0 + 1e-3
        lim_a = 10.0 * self._sigma_ba0 + 1e-2
        np.clip(self.b_g, -lim_g, lim_g, out=self.b_g)
        np.clip(self.b_a, -lim_a, lim_a, out=self.b_a)
        # re-orthonormalise the attitude now and then (the exponential keeps it to round-off)
        self._steps += 1
        if self._steps % 64 == 0:
            u, _, vt = np.linalg.svd(self.R_ab)
            self.R_ab = u @ vt

    # ------------------------------------------------------------ kinematics
    def _support_plane(self, R_hb: np.ndarray) -> tuple[np.ndarray, float, float]:
        m = self.machine
        p = sprocket_positions(m, self.alpha) @ R_hb.T  # (4, 3) in {H}, from the {B} origin
        use = np.array(self.contact)
        if use.sum() != 3:
            use[:] = True
        A = np.column_stack([p[use, 0], p[use, 1], np.ones(int(use.sum()))])
        coef = np.linalg.solve(A.T @ A, A.T @ p[use, 2])  # 3 or 4 points, never collinear
        n_h = np.array([-coef[0], -coef[1], 1.0])
        n_h /= np.linalg.norm(n_h)
        resid = p[use, 2] - A @ coef
        rms = float(np.sqrt(np.mean(resid**2)) * n_h[2])
        height = float(np.mean(m.sprocket_radii[use]) - np.mean(p[use] @ n_h))
        return n_h, height, rms

    def _odometry(self, R_hb: np.ndarray, n_h: np.ndarray) -> None:
        if self.settings.fast_odometry and self._odometry_fast(R_hb, n_h):
            return
        self._twist, self._model_status = _reference_odometry(
            self.machine, R_hb, n_h, self.alpha, self.alpha_rate, self.beta_rate)

    def _odometry_fast(self, R_hb: np.ndarray, n_h: np.ndarray) -> bool:
        """The forward model by the compiled kernel: the pose {B} in {H} at the origin, the
        support plane's normal under every crawler (its offset does not enter the model).
        False (nothing set) where the reference must answer."""
        nz = float(n_h[2])
        x_along_n = abs(float(R_hb[0, 0] * n_h[0] + R_hb[1, 0] * n_h[1] + R_hb[2, 0] * nz))
        if nz < 0.05 or x_along_n > 0.9 or leg_flags(self.machine, self.alpha):
            return False
        x, q, out = self._kx, self._kq, self._kout
        x[3:12] = R_hb.reshape(9)
        x[12:16] = self.alpha
        q[0::2] = self.alpha_rate
        q[1::2] = self.beta_rate
        plane_params(-float(n_h[0]) / nz, -float(n_h[1]) / nz, 0.0, self._ktp)
        cond = forward_state(self._kP, x, q, SLOPE, self._ktp, out)
        if not (cond <= FALLBACK_COND and np.isfinite(out[:6]).all()):
            return False
        self._twist = out[:6].copy()
        self._model_status = "ok"
        return True

    @property
    def thrust_compensated(self) -> bool:
        """Whether the loads take the track thrust out (a drive torque at most
        ``drive_max_age`` samples old)."""
        return self._drive_age <= self.settings.drive_max_age

    def _contact_update(self, pressure: np.ndarray) -> None:
        st = self.settings
        self.pressure = pressure.copy()
        self.load = crawler_loads(self.machine, self.alpha, pressure,
                                  self.drive_torque if self.thrust_compensated else None)
        p_load = pressure[:, 0] - self._area_ratio * pressure[:, 1]
        for i in range(4):
            if p_load[i] > st.contact_on_pressure:
                self.contact[i] = True
            elif p_load[i] < st.contact_off_pressure:
                self.contact[i] = False

    # ------------------------------------------------------------------ step
    def step(self, frame: SensorFrame, t_now: float | None = None) -> Estimate:
        """Fold one sensor sample in and return the estimate at ``t_now``.

        Parameters
        ----------
        frame : SensorFrame
        t_now : float, s, optional
            The estimator's clock (default ``frame.t``); the guard rejects a
            sample older than two control periods at this time.

        Returns
        -------
        Estimate
        """
        if t_now is None:
            t_now = float(frame.t) if math.isfinite(frame.t) else self.t
        if not math.isfinite(t_now):
            t_now = 0.0 if not math.isfinite(self.t) else self.t
        last_t = self.t_enc
        acc = check_frame(frame, self.limits, t_now,
                          self.alpha if self._have[1] else None,
                          self.beta if self._have[2] else None, last_t)
        for c, ok in enumerate(acc):
            self.rejects[c] = 0 if ok else self.rejects[c] + 1
        dt = min(max(t_now - self.t, 0.0), self.settings.max_dt) if math.isfinite(self.t) else 0.0
        self.t = t_now
        # encoders: measured, or predicted from the last rates
        if acc[1]:
            self.alpha = np.array(frame.alpha, dtype=float)
            self._have[1] = True
        else:
            self.alpha = np.clip(self.alpha + self.alpha_rate * dt,
                                 self.limits.alpha_lower, self.limits.alpha_upper)
        if acc[3]:
            if not self._have[2]:
                self._beta_win = _Window(self._beta_win.t.shape[0], 4)
            self.beta = np.array(frame.beta, dtype=float)
            self._have[2] = True
        else:
            self.beta = self.beta + self.beta_rate * dt
        self.t_enc = t_now
        self.alpha_rate = self._alpha_win.push(t_now, self.alpha)
        self.beta_rate = self._beta_win.push(t_now, self.beta)
        np.clip(self.alpha_rate, -self.limits.max_joint_rate, self.limits.max_joint_rate,
                out=self.alpha_rate)
        np.clip(self.beta_rate, -self.limits.max_sprocket_rate, self.limits.max_sprocket_rate,
                out=self.beta_rate)
        if acc[5]:
            self.drive_torque = np.array(frame.drive_torque, dtype=float)
            self._drive_age = 0
        else:
            self._drive_age += 1
        if acc[4]:
            self._contact_update(np.asarray(frame.pressure, dtype=float))
        # attitude
        if acc[0]:
            self.gyro = np.array(frame.gyro_b, dtype=float)
            if not self.initialised:
                self._start(np.asarray(frame.accel_b, dtype=float))
                dt = 0.0
        if self.initialised:
            self._propagate(self.gyro, dt)
        roll, pitch, _ = roll_pitch_jacobian(self.R_ab)
        R_hb = rpy_to_matrix(np.array([roll, pitch, 0.0]))
        n_h, height, rms = self._support_plane(R_hb)
        self._plane = (n_h, height, rms)
        self._odometry(R_hb, n_h)
        w_b = self.gyro - self.b_g
        v_b = self._twist[:3]
        dv = self._vel_win.push(t_now, v_b)
        if self.initialised:
            k, n = self._lag_k, self._lag_ok.shape[0]
            self._lag_ok[k] = acc[0]
            if acc[0]:
                self._lag_f[k] = frame.accel_b
            self._lag_R[k] = self.R_ab
            old = (k + 1) % n  # the oldest entry: n - 1 samples ago
            self._lag_k = old
            self._since_start += 1
            if self._lag_ok[old] and self._since_start >= self._warmup:
                a_b = dv + cross3(w_b, v_b) if self.settings.compensate_acceleration else 0 * dv
                self._update_accel(self._lag_f[old], a_b, self._lag_R[old])
                self._levelled = True
        if self.initialised:
            self._bound()
        if acc[0] and acc[1] and acc[3]:
            self._have[0] = True
        return self._estimate(acc, n_h, height, rms, R_hb)

    def _estimate(self, acc, n_h, height, rms, R_hb) -> Estimate:
        roll, pitch, Jrp = roll_pitch_jacobian(self.R_ab)
        T = np.zeros((5, 6))
        T[:2, :3] = Jrp
        T[2:, 3:] = _EYE3
        cov = T @ self.P[:6, :6] @ T.T
        w_b = self.gyro - self.b_g
        cr, sr, cp = math.cos(roll), math.sin(roll), max(math.cos(pitch), 1e-6)
        tw = self._twist
        ready = self.initialised and all(self._have) and self._levelled
        status = "initialising" if not ready else ("ok" if all(acc) or self._only_absent(acc)
                                                   else "degraded")
        return Estimate(
            t=self.t, roll=roll, pitch=pitch,
            yaw_rate=float((sr * tw[4] + cr * tw[5]) / cp),
            yaw_rate_gyro=float((sr * w_b[1] + cr * w_b[2]) / cp),
            height=height, support_normal_h=n_h, support_normal_b=R_hb.T @ n_h,
            plane_residual=rms, twist_b=tw.copy(), angular_velocity_b=w_b,
            gyro_bias_b=self.b_g.copy(), accel_bias_b=self.b_a.copy(),
            alpha=self.alpha.copy(), alpha_rate=self.alpha_rate.copy(),
            sprocket_rate=self.beta_rate.copy(), contact=tuple(self.contact),  # type: ignore[arg-type]
            pressure=self.pressure.copy(), crawler_load=self.load.copy(),
            covariance=cov, accepted=tuple(acc), consecutive_rejects=tuple(self.rejects),
            accel_gated=self.gated, status=status, model_status=self._model_status,
            drive_torque=self.drive_torque.copy(), thrust_compensated=self.thrust_compensated,
        )

    def _only_absent(self, acc: tuple[bool, ...]) -> bool:
        """True when the channels the estimate rests on (IMU, hip, sprocket) were accepted."""
        return bool(acc[0] and acc[1] and acc[3])


_ACCEPTED = tuple(tuple(bool((k >> c) & 1) for c in range(6)) for k in range(64))
_CONTACTS = tuple(tuple(bool((k >> c) & 1) for c in range(4)) for k in range(16))
_S3, _S4, _S42 = (3,), (4,), (4, 2)
_VALID_ROWS = {a: np.array(a, dtype=float) for a in _ACCEPTED}
_F8 = np.dtype(float)
"""A frame's six valid flags (a tuple of bools, or of anything equal to them) as the packed
frame's floats."""


class Estimator:
    """Attitude, gyro bias, support plane, height, velocity and contact from a :class:`SensorFrame`.

    The per-sample update is compiled (:func:`._estimator_kernels.estimator_step`, one call per
    sample on arrays allocated here once); :class:`ReferenceEstimator` is the plain NumPy
    implementation it is held to (agreement to 1e-10 in the tests).

    Parameters
    ----------
    machine : Machine
    settings : EstimatorSettings, optional
    spec : SensorSpec, optional
        The sensors the filter assumes (default ``machine.sensors``).
    compiled : bool
        False: every step by :class:`ReferenceEstimator`.

    Notes
    -----
    One :meth:`step` per sensor sample (``spec.imu_rate_hz``); :meth:`reset`
    starts again; :meth:`step_into` fills a flat array instead of building an
    :class:`Estimate`. See the module docstring for the equations.
    """

    def __init__(
        self, machine: Machine, settings: EstimatorSettings | None = None,
        spec: SensorSpec | None = None, *, compiled: bool = True,
    ) -> None:
        self.machine = machine
        self.settings = EstimatorSettings() if settings is None else settings
        self.spec = machine.sensors if spec is None else spec
        self.compiled = bool(compiled)
        self._ref = None if self.compiled else ReferenceEstimator(machine, self.settings,
                                                                  self.spec)
        self.limits: GuardLimits = guard_limits(machine, self.settings.control_rate_hz)
        if not self.compiled:
            return
        st, s, lim = self.settings, self.spec, self.limits
        hyd = machine.hydraulics
        lp = np.zeros((ek.LP_N, 4))
        lp[ek.LP_ALO], lp[ek.LP_AHI] = lim.alpha_lower, lim.alpha_upper
        lp[ek.LP_SMAX] = lim.stroke_max
        lp[ek.LP_AREA] = 1.0 if hyd is None else hyd.rod_area / hyd.cap_area
        self._loads_error: Exception | None = None
        try:  # the loads' hydraulics (the shipped defaults where the machine has none)
            h = machine_hydraulics(machine)
            lp[ek.LP_CAP], lp[ek.LP_ROD] = h.cap_area, h.rod_area
            lp[ek.LP_HA], lp[ek.LP_HC], lp[ek.LP_TH0] = h.a, h.c, h.theta0
        except Exception as exc:  # raised (as the reference does) at the first pressure sample
            self._loads_error = exc
            lp[ek.LP_CAP:ek.LP_TH0 + 1] = np.nan
        lp[ek.LP_MC] = [leg.crawler_mass for leg in machine.legs]
        lp[ek.LP_ML] = [leg.link_mass for leg in machine.legs]
        sp = np.zeros(ek.SP_N)
        sp[ek.SP_MAXAGE], sp[ek.SP_GRANGE], sp[ek.SP_ARANGE] = (
            lim.max_age, lim.gyro_range, lim.accel_range)
        sp[ek.SP_SMARGIN], sp[ek.SP_PRANGE], sp[ek.SP_DRANGE] = (
            lim.stroke_margin, lim.pressure_range, lim.drive_torque_range)
        sp[ek.SP_MAXJR], sp[ek.SP_MAXSR] = lim.max_joint_rate, lim.max_sprocket_rate
        sp[ek.SP_MAXDT], sp[ek.SP_GATE] = st.max_dt, st.gate_nis
        sp[ek.SP_GMAX] = st.gate_max_rejects
        sp[ek.SP_COMP] = 1.0 if st.compensate_acceleration else 0.0
        sp[ek.SP_ATT0], sp[ek.SP_YAW0] = st.initial_attitude_std, st.initial_yaw_std
        sp[ek.SP_CON], sp[ek.SP_COFF] = st.contact_on_pressure, st.contact_off_pressure
        sp[ek.SP_DMAXAGE] = st.drive_max_age
        sp[ek.SP_FAST] = 1.0 if st.fast_odometry else 0.0
        sp[ek.SP_NG], sp[ek.SP_BGI], sp[ek.SP_BGTAU] = (
            s.gyro_noise_density, s.gyro_bias_instability, s.gyro_bias_time_constant)
        sp[ek.SP_BAI], sp[ek.SP_BATAU] = s.accel_bias_instability, s.accel_bias_time_constant
        sp[ek.SP_RACC] = s.accel_noise_density**2 * s.imu_rate_hz + st.dynamic_accel_std**2
        sp[ek.SP_SBG0] = math.hypot(s.gyro_bias, s.gyro_bias_instability)
        sp[ek.SP_SBA0] = math.hypot(s.accel_bias, s.accel_bias_instability)
        n_rate = max(2, round(st.rate_window * s.imu_rate_hz) + 1)
        n_acc = max(2, round(st.accel_window * s.imu_rate_hz) + 1)
        n_lag = round(0.5 * (st.rate_window + st.accel_window) * s.imu_rate_hz)
        n_lag = n_lag if st.compensate_acceleration else 0
        sp[ek.SP_WARMUP] = (n_rate + n_acc - 1) if st.compensate_acceleration else 0
        sp[ek.SP_SINTOL] = math.sin(LEG_SINGULARITY_TOL)
        sp[ek.SP_FBCOND], sp[ek.SP_G] = FALLBACK_COND, GRAVITY
        sp[ek.SP_CAPS:ek.SP_CAPS + 9] = np.r_[
            np.full(3, (math.pi / 2) ** 2), np.full(3, s.gyro_range**2),
            np.full(3, s.accel_range**2)]
        sp[ek.SP_NRATE], sp[ek.SP_NACC], sp[ek.SP_NLAG] = n_rate, n_acc, n_lag + 1
        # one buffer for the state, the windows, the frame, the work and the output (views
        # of it here; the kernel makes the same views from the offsets in sp)
        shapes = ek.buffer_shapes(n_rate, n_acc, n_lag + 1)
        sizes = [math.prod(shapes[name]) for name in ek.BUF_PARTS]
        offsets = np.r_[0, np.cumsum(sizes)]
        sp[ek.SP_OFF:ek.SP_OFF + len(offsets)] = offsets
        self._buf = np.zeros(int(offsets[-1]))
        self._P, self._lp, self._sp = machine_params(machine), lp, sp
        self._bind_views()
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next accepted sample starts the filter again."""
        if self._ref is not None:
            self._ref.reset()
            return
        mem = self._mem
        mem[:] = 0.0
        mem[ek.MEM_T] = -math.inf
        mem[ek.MEM_TENC] = math.nan
        mem[ek.MEM_ALPHA:ek.MEM_ALPHA + 4] = 0.5 * (self.machine.alpha_lower
                                                    + self.machine.alpha_upper)
        mem[ek.MEM_CONTACT:ek.MEM_CONTACT + 4] = 1.0
        mem[ek.MEM_DAGE] = math.inf
        self._R[:] = np.eye(3)
        self._Pc[:] = 0.0
        for t, x in ((self._aw_t, self._aw_x), (self._bw_t, self._bw_x),
                     (self._vw_t, self._vw_x)):
            t[:] = np.nan
            x[:] = 0.0
        self._lag_f[:] = 0.0
        self._lag_R[:] = np.eye(3)
        self._lag_ok[:] = 0.0
        self._model_status = "ok"

    def _bind_views(self) -> None:
        """The parts of the one buffer as attributes (``_mem``, ``_R``, ... views of it)."""
        sp, off = self._sp, ek.SP_OFF
        shapes = ek.buffer_shapes(int(sp[ek.SP_NRATE]), int(sp[ek.SP_NACC]),
                                  int(sp[ek.SP_NLAG]))
        for k, name in enumerate(ek.BUF_PARTS):
            a, b = int(sp[off + k]), int(sp[off + k + 1])
            setattr(self, "_" + name, self._buf[a:b].reshape(shapes[name]))

    def __getstate__(self) -> dict:
        views = {"_" + name for name in ek.BUF_PARTS}
        return {k: v for k, v in self.__dict__.items() if k not in views}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if state.get("_ref") is None:
            self._bind_views()

    # ------------------------------------------------------------------ state
    @property
    def R_ab(self) -> np.ndarray:
        """The attitude estimate, shape (3, 3) (a copy)."""
        return self._ref.R_ab.copy() if self._ref is not None else self._R.copy()

    @property
    def P(self) -> np.ndarray:
        """The error-state covariance of (dtheta, b_g, b_a), shape (9, 9) (a copy)."""
        return self._ref.P.copy() if self._ref is not None else self._Pc.copy()

    @property
    def t(self) -> float:
        """The estimator's clock: the time of the last sample it took, s (-inf before one)."""
        return self._ref.t if self._ref is not None else float(self._mem[ek.MEM_T])

    @property
    def initialised(self) -> bool:
        """Whether an accepted IMU sample has started the filter."""
        return (self._ref.initialised if self._ref is not None
                else bool(self._mem[ek.MEM_INIT]))

    @property
    def thrust_compensated(self) -> bool:
        """Whether the loads take the track thrust out (a drive torque at most
        ``drive_max_age`` samples old)."""
        if self._ref is not None:
            return self._ref.thrust_compensated
        return bool(self._mem[ek.MEM_DAGE] <= self.settings.drive_max_age)

    # ------------------------------------------------------------------ step
    def _pack(self, frame: SensorFrame) -> None:
        """``frame`` into the buffer's packed frame, whatever its fields hold (a wrong shape
        rejects its channel, as :func:`.guards.check_frame` does)."""
        fr = self._fr
        t = frame.t
        fr[ek.FR_T] = t if isinstance(t, float | int) else math.nan
        v = frame.valid
        for c in range(5):
            fr[ek.FR_V + c] = 1.0 if v[c] else 0.0
        fr[ek.FR_V + 5] = 1.0 if (len(v) > 5 and v[5]) else 0.0
        arrays = (frame.gyro_b, frame.accel_b, frame.alpha, frame.stroke, frame.beta,
                  frame.pressure, frame.drive_torque)
        for x, (name, off, shape) in zip(arrays, _FRAME_FIELDS, strict=True):
            x = np.asarray(x, dtype=float)
            if x.shape == shape:
                fr[off:off + x.size] = x.reshape(-1)
            else:  # a wrong shape rejects its channel (as check_frame does)
                fr[off:off + math.prod(shape)] = 0.0
                fr[ek.FR_V + _FIELD_CHANNEL[name]] = 0.0

    def _step_frame(self, frame: SensorFrame, t_now: float) -> int:
        """The usual frame (six flags, float arrays of the right shapes) packed and stepped
        in one compiled call (:func:`._estimator_kernels.step_frame`); -1 for any other."""
        v = frame.valid
        g, a, al, st, be, p, d = (frame.gyro_b, frame.accel_b, frame.alpha, frame.stroke,
                                  frame.beta, frame.pressure, frame.drive_torque)
        try:
            row = _VALID_ROWS.get(v)
            if (row is None or g.dtype != _F8 or a.dtype != _F8 or al.dtype != _F8
                    or st.dtype != _F8 or be.dtype != _F8 or p.dtype != _F8
                    or d.dtype != _F8 or g.shape != _S3 or a.shape != _S3
                    or al.shape != _S4 or st.shape != _S4 or be.shape != _S4
                    or p.shape != _S42 or d.shape != _S4):
                return -1
        except (AttributeError, TypeError):
            return -1
        t = frame.t
        t = float(t) if isinstance(t, float | int) else math.nan
        return ek.step_frame(t_now, self._P, self._lp, self._sp, self._buf, t, g, a, al, st,
                             be, p, d, row)

    def step_into(self, frame: SensorFrame, t_now: float | None = None) -> np.ndarray:
        """Fold one sensor sample in; return the estimator's flat output array (the
        layout ``O_*`` of :mod:`._estimator_kernels`; overwritten by the next step)."""
        mem = self._mem
        t_prev = mem[ek.MEM_T]
        if t_now is None:
            t_now = float(frame.t) if math.isfinite(frame.t) else t_prev
        if not math.isfinite(t_now):
            t_now = 0.0 if not math.isfinite(t_prev) else t_prev
        t_now = float(t_now)
        args = (t_now, self._P, self._lp, self._sp, self._buf)
        code = self._step_frame(frame, t_now)
        if code < 0:  # an unusual frame: packed field by field
            self._pack(frame)
            code = ek.step_packed(*args)
        if code == ek.NEED_ODOMETRY:
            wk = self._wk
            m = ek.MEM_ALPHA
            twist, self._model_status = _reference_odometry(
                self.machine, wk[ek.WK_RHB:ek.WK_RHB + 9].reshape(3, 3).copy(),
                wk[ek.WK_NH:ek.WK_NH + 3].copy(), mem[m:m + 4].copy(),
                mem[ek.MEM_AR:ek.MEM_AR + 4].copy(), mem[ek.MEM_BR:ek.MEM_BR + 4].copy())
            mem[ek.MEM_TWIST:ek.MEM_TWIST + 6] = twist
            ek.finish_packed(*args)
        else:
            self._model_status = "ok"
        if self._loads_error is not None and self._out[ek.O_ACC + 4]:
            raise self._loads_error
        return self._out

    def step(self, frame: SensorFrame, t_now: float | None = None) -> Estimate:
        """Fold one sensor sample in and return the estimate at ``t_now``.

        Parameters
        ----------
        frame : SensorFrame
        t_now : float, s, optional
            The estimator's clock (default ``frame.t``); the guard rejects a
            sample older than two control periods at this time.

        Returns
        -------
        Estimate
        """
        if self._ref is not None:
            return self._ref.step(frame, t_now)
        o = self.step_into(frame, t_now).copy()
        # the scalars as Python numbers, from the two runs of the layout that hold them
        # (a tolist of all 103 entries was a fifth of the step)
        t, roll, pitch, yaw, yaw_g, h = o[ek.O_T:ek.O_H + 1].tolist()
        r0, r1, r2, r3, r4, r5, gated, thrust, ready, _, accbits, cbits = o[
            ek.O_REJ:ek.O_CONTACTBITS + 1].tolist()
        acc = _ACCEPTED[int(accbits)]
        if not ready:
            status = "initialising"
        else:
            status = "ok" if (acc[0] and acc[1] and acc[3]) else "degraded"
        e = object.__new__(_PackedEstimate)
        e.__dict__.update({
            "_o": o, "t": t, "roll": roll, "pitch": pitch, "yaw_rate": yaw,
            "yaw_rate_gyro": yaw_g, "height": h, "plane_residual": float(o[ek.O_RMS]),
            "contact": _CONTACTS[int(cbits)], "accepted": acc,
            "consecutive_rejects": (int(r0), int(r1), int(r2), int(r3), int(r4), int(r5)),
            "accel_gated": int(gated), "status": status, "model_status": self._model_status,
            "thrust_compensated": thrust != 0.0,
        })
        return e


if ((ek.O_T, ek.O_ROLL, ek.O_PITCH, ek.O_YAW, ek.O_YAWG, ek.O_H) != tuple(range(6))
        or (ek.O_GATED, ek.O_THRUST, ek.O_READY, ek.O_DAGE, ek.O_ACCBITS, ek.O_CONTACTBITS)
        != tuple(range(ek.O_REJ + 6, ek.O_REJ + 12))):  # Estimator.step reads them as runs
    raise ImportError("the estimator's output layout has changed: update Estimator.step")

_LAZY_FIELDS = {
    "support_normal_h": (ek.O_NH, 3, None), "support_normal_b": (ek.O_NB, 3, None),
    "twist_b": (ek.O_TW, 6, None), "angular_velocity_b": (ek.O_W, 3, None),
    "gyro_bias_b": (ek.O_BG, 3, None), "accel_bias_b": (ek.O_BA, 3, None),
    "alpha": (ek.O_AL, 4, None), "alpha_rate": (ek.O_AR, 4, None),
    "sprocket_rate": (ek.O_BR, 4, None), "pressure": (ek.O_PR, 8, (4, 2)),
    "crawler_load": (ek.O_LOAD, 4, None), "covariance": (ek.O_COV, 25, (5, 5)),
    "drive_torque": (ek.O_DR, 4, None),
}
"""The array fields of a :class:`_PackedEstimate`: (offset in the output layout ``O_*``,
size, shape)."""


class _PackedEstimate(Estimate):
    """An :class:`Estimate` of the compiled :class:`Estimator`: its scalar fields set, its
    array fields views of ``_o`` (the estimator's flat output of that step, copied: the
    estimate's own, not overwritten by the next step), each made on its first read
    (:data:`_LAZY_FIELDS`; building fifteen views per sample was half the step's time, and
    most samples' estimates are read in part or not at all). It reads, copies, pickles and
    :func:`dataclasses.replace`-s as an :class:`Estimate` does; :meth:`Controller.step
    <quadcrawler.control.controller.Controller.step>` reads ``_o`` at once."""

    def __getattr__(self, name: str):  # only for names not yet in __dict__
        spec = _LAZY_FIELDS.get(name)
        if spec is None:
            raise AttributeError(name)
        a, k, shape = spec
        o = self.__dict__["_o"]
        v = o[a:a + k] if shape is None else o[a:a + k].reshape(shape)
        self.__dict__[name] = v
        return v


_FRAME_FIELDS = (
    ("gyro_b", ek.FR_G, (3,)), ("accel_b", ek.FR_A, (3,)), ("alpha", ek.FR_AL, (4,)),
    ("stroke", ek.FR_ST, (4,)), ("beta", ek.FR_BE, (4,)), ("pressure", ek.FR_PR, (4, 2)),
    ("drive_torque", ek.FR_DR, (4,)),
)
_FIELD_CHANNEL = {"gyro_b": 0, "accel_b": 0, "alpha": 1, "stroke": 2, "beta": 3,
                  "pressure": 4, "drive_torque": 5}
