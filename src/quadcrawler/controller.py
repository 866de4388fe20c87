"""Closed-loop posture control through the hydraulic cylinders (one bounded QP per step).

Each control step (100 Hz by default) turns measured roll, pitch and height
above the terrain into wanted posture rates by a proportional law on the
errors, then finds the joint rates, the coordinated sprocket rates and the
platform twist they give from one small quadratic program:

    variables   z = [v_b (3), w_b (3), alpha_dot (4)]                (10)
    minimise    W_slip   |A_yz z - r_yz|^2        no slip (y_C rows) and contact (z_C rows)
              + W_att    |A_att z - r_att|^2      roll and pitch rates (first task)
              + W_height (a_h z - r_h)^2          height rate      (second tier)
              + W_speed  (v_x - v_ref)^2          forward speed    (second tier)
              + W_centre |g * alpha_dot - k_c (L_mid - L)|^2        strokes to mid-range
              + W_reg    |z|^2
    subject to  lb <= alpha_dot <= ub             flow, stroke-end, joint-limit, slew bounds
                G alpha_dot <= pump_flow          shared pump (16 rows, exact)

The no-slip rows are those of the paper's eq. 7 (``L X_dot + J* q_dot = 0``)
without the sprocket column: the x_C row of each leg is met exactly by its
sprocket rate, computed from the solution (the coordinated sprocket rates of
the same solve). The z_C rows ask each sprocket centre to move along its
terrain normal at ``-k_warp (gap_i - mean gap)``: zero on ground the
crawlers already rest on, and it presses a hanging crawler down (the warp
mode that four legs on uneven ground need). The priorities (no slip, then
attitude, then height and speed, then stroke centring) come from weights
decades apart (:class:`ControllerSettings`); the QP is solved by a maintained
dense solver through ``qpsolvers`` (DAQP by default).

Stability: each step computes the static stability margin
(:func:`quadcrawler.stability.stability_margins`). Within
``margin_slow_band`` above ``machine.margin_threshold`` the wanted forward
speed is scaled down linearly (a margin constraint on the speed); below the
threshold the **interlock** acts: the forward speed ramps to zero and the
attitude reference is forced level, until the margin has recovered by
``margin_release_band``. Each change is an :class:`InterlockEvent`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from . import _terrain_kernels as _tk
from .hydraulics import HydraulicSystem, pump_flow_rows, stroke_jacobian, stroke_length
from .machine import Machine, machine_hydraulics
from .state import State
from .terrain import Terrain

__all__ = [
    "ControlCommand",
    "Controller",
    "ControllerSettings",
    "Degradation",
    "InterlockEvent",
    "Measurement",
    "Reference",
    "SensorNoise",
    "measure",
]

QP_SOLVERS = ("daqp", "quadprog", "osqp")
"""Backends the controller may use through ``qpsolvers``."""


@dataclass(frozen=True)
class ControllerSettings:
    """Gains, weights and bounds of the controller.

    Attributes
    ----------
    rate_hz : float, Hz
        Control rate.
    k_attitude : float, 1/s
        Roll and pitch error to wanted roll and pitch rate.
    k_height : float, 1/s
        Height error to wanted height rate.
    k_warp : float, 1/s
        Contact-gap (warp) feedback: gap rate asked of each crawler per m of
        gap above the mean.
    k_centre : float, 1/s
        Stroke-centring rate per m off mid-stroke (the null-space task).
    w_slip, w_attitude, w_height, w_speed, w_centre, w_reg : float
        Objective weights (units: per (m/s)^2 or (rad/s)^2).
    stroke_margin : float, m
        Keep-out band at each stroke end: the command never drives a cylinder
        into it faster than ``stroke_damper_gain`` times the distance left.
    stroke_damper_gain : float, 1/s
    flow_fraction : float
        Fraction of each valve's flow (and of the pump's) the command may ask
        for, leaving headroom for the valve lag.
    max_alpha_accel : float, rad/s^2
        Slew bound on the joint-rate command between steps (keeps the command
        within the valve's bandwidth).
    max_accel : float, m/s^2
        Slew bound on the wanted forward speed (how the interlock slows down).
    filter_hz : float, Hz
        Corner frequency of each of the two first-order stages of the
        low-pass on the measured roll, pitch and height.
    max_warp_rate : float, m/s
        Bound on the gap-rate the warp feedback may ask for.
    margin_slow_band : float, m
        Above the threshold, the band over which the forward speed is scaled
        down linearly to zero.
    margin_release_band : float, m
        The interlock releases once the margin is this far above the threshold.
    solver : str
        One of :data:`QP_SOLVERS`.
    """

    rate_hz: float = 100.0
    k_attitude: float = 4.0
    k_height: float = 1.0
    k_warp: float = 4.0
    k_centre: float = 0.5
    w_slip: float = 1e6
    w_attitude: float = 1e4
    w_height: float = 1e2
    w_speed: float = 1e2
    w_centre: float = 1e-1
    w_reg: float = 1e-4
    stroke_margin: float = 0.02
    stroke_damper_gain: float = 4.0
    flow_fraction: float = 0.95
    max_alpha_accel: float = 3.0
    max_accel: float = 0.3
    filter_hz: float = 2.0
    max_warp_rate: float = 0.05
    margin_slow_band: float = 0.1
    margin_release_band: float = 0.05
    solver: str = "daqp"

    def __post_init__(self) -> None:
        if self.solver not in QP_SOLVERS:
            raise ValueError(f"solver must be one of {QP_SOLVERS}, got {self.solver!r}")
        for name in ("rate_hz", "filter_hz", "max_alpha_accel", "max_accel", "w_slip",
                     "w_attitude", "w_reg", "stroke_damper_gain"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive")
        if not 0.0 < self.flow_fraction <= 1.0:
            raise ValueError("flow_fraction must lie in (0, 1]")

    @property
    def period(self) -> float:
        """Control period, s."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class SensorNoise:
    """Gaussian sensor noise and constant bias on the controller's inputs.

    Attributes
    ----------
    roll_std, pitch_std : float, rad
    height_std : float, m
    roll_bias, pitch_bias : float, rad
    height_bias : float, m
    """

    roll_std: float = 0.0
    pitch_std: float = 0.0
    height_std: float = 0.0
    roll_bias: float = 0.0
    pitch_bias: float = 0.0
    height_bias: float = 0.0


@dataclass(frozen=True, eq=False)
class Measurement:
    """What the controller reads at one step.

    Attributes
    ----------
    t : float, s
    roll, pitch : float, rad
        Measured attitude (ZYX, SPEC section 1), noise and bias included.
    height : float, m
        Measured height of the {B} origin above the terrain directly below it
        (world z of {B} minus the terrain height at its x, y).
    state : State
        Pose and joint angles (joint angles from the hip sensors; the pose is
        used for the Jacobians).
    gaps : ndarray, shape (4,), m
        Contact gaps of the crawlers (sprocket centre above its support
        plane, minus r; the mean is removed before use).
    """

    t: float
    roll: float
    pitch: float
    height: float
    state: State
    gaps: np.ndarray


@dataclass(frozen=True)
class Reference:
    """Wanted attitude, height and forward speed at one step.

    Attributes
    ----------
    roll, pitch : float, rad
    height : float, m
        Above the terrain under the {B} origin.
    forward_speed : float, m/s
        Along x_B.
    roll_rate, pitch_rate, height_rate : float
        Feed-forward of a tracked profile (rad/s, m/s; zero to hold).
    """

    roll: float = 0.0
    pitch: float = 0.0
    height: float = 0.0
    forward_speed: float = 0.0
    roll_rate: float = 0.0
    pitch_rate: float = 0.0
    height_rate: float = 0.0


@dataclass(frozen=True, eq=False)
class ControlCommand:
    """One step's answer.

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
    forward_speed_ref : float, m/s
        The speed asked for after margin scaling and interlock.
    interlock : bool
    status : str
        ``"ok"``, ``"relaxed_slew"`` (solved without the slew bound) or
        ``"failed"`` (no solution: valves closed, zero command).
    fault_stop : bool
        A detected fault stopped the machine (:class:`Degradation`).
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


@dataclass(frozen=True)
class Degradation:
    """How the controller works around detected faults (:class:`quadcrawler.faults.FaultMonitor`).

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
        ``"stop_and_level"`` (margin fell below the threshold) or
        ``"release"`` (it recovered by ``margin_release_band``).
    """

    t: float
    margin_m: float
    action: str


def measure(
    machine: Machine,
    state: State,
    terrain: Terrain,
    t: float,
    gaps: np.ndarray,
    noise: SensorNoise | None = None,
    rng: np.random.Generator | None = None,
) -> Measurement:
    """The controller's measurement of ``state``: true values plus noise and bias.

    ``rng`` is needed only when ``noise`` has a non-zero standard deviation.
    """
    p = state.position_a
    height = float(p[2] - terrain.height(p[:2]))
    roll, pitch = _roll_pitch(state.R_ab)
    if noise is not None:
        roll += noise.roll_bias
        pitch += noise.pitch_bias
        height += noise.height_bias
        if noise.roll_std or noise.pitch_std or noise.height_std:
            if rng is None:
                raise ValueError("sensor noise needs an rng (np.random.Generator)")
            e = rng.standard_normal(3)
            roll += noise.roll_std * e[0]
            pitch += noise.pitch_std * e[1]
            height += noise.height_std * e[2]
    return Measurement(float(t), roll, pitch, height, state, np.asarray(gaps, dtype=float))


@njit(cache=True)
def _rows_kernel(R, p, alpha, e, hips, l, d, sides, lengths, widths, kind, params, A):
    """Compiled :meth:`Controller._rows_reference`: fills A (4, 3, 10) in place."""
    hx, hy = R[0, 0], R[1, 0]
    nh = math.sqrt(hx * hx + hy * hy)
    if nh < 1e-12:
        nh = 1e-12
    hx /= nh
    hy /= nh
    A[:] = 0.0
    for i in range(4):
        ca, sa = math.cos(alpha[i]), math.sin(alpha[i])
        sb0 = hips[i, 0] + d[i] * l[i] * ca
        sb1 = hips[i, 1] + sides[i] * e[i]
        sb2 = hips[i, 2] - l[i] * sa
        xa = p[0] + R[0, 0] * sb0 + R[0, 1] * sb1 + R[0, 2] * sb2
        ya = p[1] + R[1, 0] * sb0 + R[1, 1] * sb1 + R[1, 2] * sb2
        _, nx, ny, nz = _tk.patch_plane(kind, params, xa, ya, hx, hy, lengths[i], widths[i])
        xb0, xb1, xb2 = R[0, 0], R[1, 0], R[2, 0]
        dot = nx * xb0 + ny * xb1 + nz * xb2
        px, py, pz = xb0 - dot * nx, xb1 - dot * ny, xb2 - dot * nz
        npn = math.sqrt(px * px + py * py + pz * pz)
        px, py, pz = px / npn, py / npn, pz / npn
        qx, qy, qz = ny * pz - nz * py, nz * px - nx * pz, nx * py - ny * px
        axes = ((px, py, pz), (qx, qy, qz), (nx, ny, nz))
        ja0, ja2 = -d[i] * l[i] * sa, -l[i] * ca
        for j in range(3):
            ua, ub, uc = axes[j]
            ex = R[0, 0] * ua + R[1, 0] * ub + R[2, 0] * uc  # R^T u: the axis in {B}
            ey = R[0, 1] * ua + R[1, 1] * ub + R[2, 1] * uc
            ez = R[0, 2] * ua + R[1, 2] * ub + R[2, 2] * uc
            A[i, j, 0] = ex
            A[i, j, 1] = ey
            A[i, j, 2] = ez
            A[i, j, 3] = sb1 * ez - sb2 * ey
            A[i, j, 4] = sb2 * ex - sb0 * ez
            A[i, j, 5] = sb0 * ey - sb1 * ex
            A[i, j, 6 + i] = ja0 * ex + ja2 * ez


def _roll_pitch(R_ab: np.ndarray) -> tuple[float, float]:
    """Roll and pitch (rad) of ``R_ab = Rz(yaw) Ry(pitch) Rx(roll)``."""
    pitch = -math.asin(max(-1.0, min(1.0, float(R_ab[2, 0]))))
    roll = math.atan2(float(R_ab[2, 1]), float(R_ab[2, 2]))
    return roll, pitch


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (n, 3) arrays."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


@dataclass
class _Filters:
    roll: float
    pitch: float
    height: float


@dataclass
class Controller:
    """The posture controller of one machine on one terrain (mutable: filters, history).

    Parameters
    ----------
    machine : Machine
    terrain : Terrain
        The ground map (contact normals under the crawlers, slope under {B}).
    settings : ControllerSettings, optional

    Attributes
    ----------
    events : list of InterlockEvent
    """

    machine: Machine
    terrain: Terrain
    settings: ControllerSettings = field(default_factory=ControllerSettings)
    events: list[InterlockEvent] = field(default_factory=list)

    def __post_init__(self) -> None:
        import qpsolvers  # noqa: F401  (fail early when missing)

        self.hyd: HydraulicSystem = machine_hydraulics(self.machine)
        self._leg_idx = np.arange(4)
        kind, params = self.terrain.kernel_params()
        self._tkind, self._tparams = int(kind), np.ascontiguousarray(params, dtype=float)
        self._lengths = np.ascontiguousarray(self.machine.crawler_lengths, dtype=float)
        self._widths = np.ascontiguousarray(self.machine.crawler_widths, dtype=float)
        self._heights = np.empty(4)
        self._hips = np.ascontiguousarray(self.machine.hips_b, dtype=float)
        self._l = np.ascontiguousarray(self.machine.link_lengths, dtype=float)
        self._d = np.ascontiguousarray(self.machine.directions, dtype=float)
        self._sides = np.ascontiguousarray(self.machine.sides, dtype=float)
        self._normals = np.empty((4, 3))
        self._G = np.zeros((16, 10))
        self._big = np.full(6, 1e3)
        self.reset()

    def reset(self) -> None:
        """Forget the filters, the previous command and the interlock."""
        self._filters: _Filters | None = None
        self._prev = np.zeros(4)
        self._speed = 0.0
        self._interlock = False
        self.events = []

    # -- the pieces of one step ------------------------------------------------

    def _filter(self, meas: Measurement) -> _Filters:
        """Critically damped second-order low-pass (two first-order stages at ``filter_hz``)."""
        s = self.settings
        x = np.array([meas.roll, meas.pitch, meas.height])
        if self._filters is None:
            self._stage = x.copy()
            self._filters = _Filters(*x)
            return self._filters
        k = 1.0 - math.exp(-2.0 * math.pi * s.filter_hz * s.period)
        self._stage += k * (x - self._stage)
        f = self._filters
        f.roll += k * (self._stage[0] - f.roll)
        f.pitch += k * (self._stage[1] - f.pitch)
        f.height += k * (self._stage[2] - f.height)
        return f

    def alpha_rate_bounds(self, alpha: np.ndarray, g: np.ndarray | None = None,
                          length: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Flow, stroke-end and joint-limit bounds on the joint rates (rad/s), no slew.

        ``g`` (dL/dalpha, m/rad) and ``length`` (m) at ``alpha`` may be passed in.
        """
        s, hyd, m = self.settings, self.hyd, self.machine
        g = stroke_jacobian(hyd, alpha) if g is None else g
        length = stroke_length(hyd, alpha) if length is None else length
        ub = s.flow_fraction * hyd.extend_speed / g
        lb = -s.flow_fraction * hyd.retract_speed / g
        # velocity dampers at the stroke ends (cylinder speed, m/s) and joint limits (rad/s)
        k = s.stroke_damper_gain
        room_ext = (hyd.length_max - s.stroke_margin) - length
        room_ret = length - (hyd.length_min + s.stroke_margin)
        ub = np.minimum(ub, np.maximum(0.0, k * room_ext) / g)
        lb = np.maximum(lb, -np.maximum(0.0, k * room_ret) / g)
        margin_a = s.stroke_margin / g  # the same keep-out, in joint angle
        ub = np.minimum(ub, np.maximum(0.0, k * (m.alpha_upper - margin_a - alpha)))
        lb = np.maximum(lb, -np.maximum(0.0, k * (alpha - m.alpha_lower - margin_a)))
        return lb, ub

    def _rows(self, state: State):
        """No-slip rows (compiled; see :meth:`_rows_reference`)."""
        m = self.machine
        A = np.empty((4, 3, 10))
        _rows_kernel(state.R_ab, state.position_a, state.alpha, state.outrigger, self._hips,
                     self._l, self._d, self._sides, self._lengths, self._widths, self._tkind,
                     self._tparams, A)
        del m
        return A, None

    def _rows_reference(self, state: State):
        """No-slip rows (x_C, y_C, z_C per leg) in terms of z = [v, w, alpha_dot].

        Returns ``A`` of shape (4, 3, 10): row ``A[i, j]`` is ``e_j . (v + w x s_i +
        J_alpha_i alpha_dot_i)`` with ``e_j`` the j-th axis of {C_i} in {B}
        (paper eqs. 5 and 12 without the sprocket column).
        """
        m = self.machine
        R = state.R_ab
        alpha = state.alpha
        l, d = m.link_lengths, m.directions
        ca, sa = np.cos(alpha), np.sin(alpha)
        s_b = m.hips_b.copy()
        s_b[:, 0] += d * l * ca
        s_b[:, 1] += m.sides * state.outrigger
        s_b[:, 2] -= l * sa
        s_a = state.position_a + s_b @ R.T
        x_a = R[:, 0]
        hx = x_a[:2] / max(math.hypot(x_a[0], x_a[1]), 1e-12)
        n_a = self._normals
        _tk.batch_patch_plane(self._tkind, self._tparams, s_a[:, 0].copy(), s_a[:, 1].copy(),
                              np.full(4, hx[0]), np.full(4, hx[1]), self._lengths, self._widths,
                              self._heights, n_a)
        xp = x_a[None, :] - (n_a @ x_a)[:, None] * n_a
        xp /= np.sqrt(np.einsum("ij,ij->i", xp, xp))[:, None]
        yp = _cross(n_a, xp)
        E = np.empty((4, 3, 3))  # axes x_C, y_C, z_C of each leg, in {B}
        E[:, 0] = xp @ R
        E[:, 1] = yp @ R
        E[:, 2] = n_a @ R
        A = np.zeros((4, 3, 10))
        A[:, :, 0:3] = E
        sx, sy, sz = s_b[:, 0:1], s_b[:, 1:2], s_b[:, 2:3]
        ex, ey, ez = E[:, :, 0], E[:, :, 1], E[:, :, 2]
        A[:, :, 3] = sy * ez - sz * ey  # e . (w x s) = w . (s x e)
        A[:, :, 4] = sz * ex - sx * ez
        A[:, :, 5] = sx * ey - sy * ex
        # J_alpha = (-d l sin alpha, 0, -l cos alpha)
        ja = (-d * l * sa)[:, None] * ex + (-l * ca)[:, None] * ez
        A[self._leg_idx, :, 6 + self._leg_idx] = ja
        return A, s_b

    # -- one step ----------------------------------------------------------------

    def step(self, meas: Measurement, ref: Reference,
             degradation: Degradation | None = None) -> ControlCommand:
        """Solve one control step.

        Parameters
        ----------
        meas : Measurement
        ref : Reference
        degradation : Degradation, optional
            Detected faults to work around (none by default).

        Returns
        -------
        ControlCommand
        """
        import qpsolvers

        from .stability import stability_margins

        s, m, hyd = self.settings, self.machine, self.hyd
        state = meas.state
        f = self._filter(meas)

        # stability: margin scaling of the speed, and the interlock
        margin = float(stability_margins(m, state, self.terrain).static_margin_m)
        thr = m.margin_threshold
        if not self._interlock and margin < thr:
            self._interlock = True
            self.events.append(InterlockEvent(meas.t, margin, "stop_and_level"))
        elif self._interlock and margin >= thr + s.margin_release_band:
            self._interlock = False
            self.events.append(InterlockEvent(meas.t, margin, "release"))
        fault_stop = degradation is not None and degradation.stop
        if self._interlock or fault_stop:
            speed_ref, roll_ref, pitch_ref, roll_ff, pitch_ff = 0.0, 0.0, 0.0, 0.0, 0.0
        else:
            scale = 1.0 if s.margin_slow_band <= 0 else min(
                1.0, max(0.0, (margin - thr) / s.margin_slow_band))
            speed_ref = ref.forward_speed * scale
            roll_ref, pitch_ref = ref.roll, ref.pitch
            roll_ff, pitch_ff = ref.roll_rate, ref.pitch_rate
        dv = s.max_accel * s.period
        self._speed = float(np.clip(speed_ref, self._speed - dv, self._speed + dv))

        # wanted rates
        roll_rate = roll_ff - s.k_attitude * (f.roll - roll_ref)
        pitch_rate = pitch_ff - s.k_attitude * (f.pitch - pitch_ref)
        height_rate = ref.height_rate - s.k_height * (f.height - ref.height)

        A, _ = self._rows(state)
        R = state.R_ab
        roll, pitch = _roll_pitch(R)
        sr, cr = math.sin(roll), math.cos(roll)
        tp = math.tan(pitch)
        a_att = np.zeros((2, 10))
        a_att[0, 3:6] = (1.0, sr * tp, cr * tp)  # roll rate from w_b (ZYX)
        a_att[1, 3:6] = (0.0, cr, -sr)  # pitch rate
        n0 = self.terrain.normal(state.position_a[:2])
        grad = -n0[:2] / n0[2]
        a_h = np.zeros(10)
        a_h[0:3] = (np.array([-grad[0], -grad[1], 1.0])) @ R  # d/dt (z - terrain(x, y))
        gaps = meas.gaps - np.mean(meas.gaps)
        warp = np.clip(-s.k_warp * gaps, -s.max_warp_rate, s.max_warp_rate)

        A_yz = A[:, 1:, :].reshape(8, 10)
        r_yz = np.zeros(8)
        r_yz[1::2] = warp
        g = stroke_jacobian(hyd, state.alpha)
        length = stroke_length(hyd, state.alpha)
        mid = 0.5 * (hyd.length_min + hyd.length_max)

        # all objective rows at once, each scaled by the square root of its weight
        M = np.zeros((16, 10))
        r = np.empty(16)
        ws, wa, wh = math.sqrt(s.w_slip), math.sqrt(s.w_attitude), math.sqrt(s.w_height)
        M[:8] = ws * A_yz
        r[:8] = ws * r_yz
        M[8:10] = wa * a_att
        r[8] = wa * roll_rate
        r[9] = wa * pitch_rate
        M[10] = wh * a_h
        r[10] = wh * height_rate
        wv = math.sqrt(s.w_speed)
        M[11, 0] = wv
        r[11] = wv * self._speed
        wc = math.sqrt(s.w_centre)
        M[12 + self._leg_idx, 6 + self._leg_idx] = wc * g
        r[12:] = wc * s.k_centre * (mid - length)  # wanted cylinder speeds, m/s
        P = M.T @ M
        P.flat[::11] += s.w_reg
        q = -(M.T @ r)

        lb_a, ub_a = self.alpha_rate_bounds(state.alpha, g, length)
        if degradation is not None and any(degradation.frozen_legs):
            frozen = np.asarray(degradation.frozen_legs, dtype=bool)
            lb_a = np.where(frozen, 0.0, lb_a)
            ub_a = np.where(frozen, 0.0, ub_a)
        da = s.max_alpha_accel * s.period
        lb_s = np.minimum(np.maximum(lb_a, self._prev - da), ub_a)
        ub_s = np.maximum(np.minimum(ub_a, self._prev + da), lb_a)
        G4 = pump_flow_rows(hyd, g)
        pump = s.flow_fraction * hyd.pump_flow
        G = self._G
        G[:, 6:] = G4
        h = np.full(16, pump)
        lb = np.concatenate([-self._big, lb_s])
        ub = np.concatenate([self._big, ub_s])
        status = "ok"
        z = qpsolvers.solve_qp(P, q, G, h, lb=lb, ub=ub, solver=s.solver)
        if z is None:
            lb[6:], ub[6:] = lb_a, ub_a
            lb_s, ub_s = lb_a, ub_a
            z = qpsolvers.solve_qp(P, q, G, h, lb=lb, ub=ub, solver=s.solver)
            status = "relaxed_slew"
        if z is None:
            z = np.zeros(10)
            status = "failed"
        # the command sent is the solution held to its bounds (solver round-off)
        ar = np.minimum(np.maximum(z[6:], lb_s), ub_s)
        z = np.concatenate([z[:6], ar])
        E_x = A[:, 0, :]  # x_C rows: r beta_dot = x_C . (v + w x s + J alpha_dot)
        br = (E_x @ z) / m.sprocket_radii
        res = float(np.linalg.norm(A_yz @ z - r_yz))
        self._prev = ar.copy()
        return ControlCommand(
            alpha_rate=ar, sprocket_rate=br, twist_b=z[:6].copy(), lower=lb_s.copy(),
            upper=ub_s.copy(), pump_rows=G4, pump_bound=pump, slip_residual=res,
            static_margin=margin, forward_speed_ref=self._speed, interlock=self._interlock,
            status=status, fault_stop=fault_stop,
        )
