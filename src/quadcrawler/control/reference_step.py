"""The plain NumPy form of the controller step: :class:`ReferenceController`, for tests.

:meth:`quadcrawler.control.Controller.step` builds its QP in one compiled call
(:mod:`._kernels`); this is the same step written out in NumPy (the former
implementation), with its own filter, slew and interlock state. The tests hold
the compiled step, and :func:`~quadcrawler.control.controller.no_slip_rows`, to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import _terrain_kernels as _tk
from ..hydraulics.system import available_pump_share, pump_flow_rows, stroke_jacobian, stroke_length
from ..machine import Machine, machine_hydraulics
from ..rotations import cross_rows, roll_pitch, rpy_to_matrix
from ..state import State
from ..terrain import PlaneTerrain, Terrain
from ._kernels import N_OBJ
from .controller import (
    ControlCommand,
    Controller,
    ControllerSettings,
    Degradation,
    InterlockEvent,
    Reference,
)
from .estimator import Estimate
from .ground_inputs import warp_fade, warp_gaps

__all__ = ["ReferenceController", "controller_inputs"]


@dataclass
class _Filters:
    """The filtered estimate: roll and pitch (rad), height over the ground (m)."""

    roll: float
    pitch: float
    height: float


@dataclass(frozen=True)
class _Targets:
    """The rates one step asks for.

    Attributes
    ----------
    roll_rate, pitch_rate : float, rad/s
    height_rate : float, m/s
    yaw_rate : float, rad/s
        Slewed and closed by the PI on the gyro's yaw rate.
    """

    roll_rate: float
    pitch_rate: float
    height_rate: float
    yaw_rate: float


def controller_inputs(machine: Machine, est: Estimate, settings: ControllerSettings | None = None
                      ) -> tuple[State, PlaneTerrain, np.ndarray]:
    """What the controller makes of an estimate: pose, ground and warp gaps.

    Returns
    -------
    state : State
        In the heading frame {H} of the estimate: {B} at the origin, rotated by
        the estimated roll and pitch (yaw zero), the measured hip angles.
    ground : PlaneTerrain
        The estimated support plane, at the estimated height under {B}.
    gaps : ndarray, shape (4,), m
        Warp gaps from the crawler loads (:func:`warp_gaps`).
    """
    n = np.asarray(est.support_normal_h, dtype=float)
    R = rpy_to_matrix(np.array([est.roll, est.pitch, 0.0]))
    state = State(np.zeros(3), R, np.asarray(est.alpha, dtype=float),
                  outrigger=machine.outriggers)
    ground = PlaneTerrain.from_normal(n, -float(est.height) / float(n[2]))
    s = ControllerSettings() if settings is None else settings
    return state, ground, warp_gaps(machine, est.crawler_load, s.warp_load_gap,
                                    low_share=s.warp_low_share, lift_gap=s.warp_lift_gap)


class ReferenceController:
    """The controller step in plain NumPy (see the module docstring).

    Parameters
    ----------
    machine : Machine
    settings : ControllerSettings, optional
    """

    def __init__(self, machine: Machine, settings: ControllerSettings | None = None) -> None:
        self.machine = machine
        self.settings = ControllerSettings() if settings is None else settings
        self.hyd = machine_hydraulics(machine)
        self.events: list[InterlockEvent] = []
        self._leg_idx = np.arange(4)
        self._lengths = np.ascontiguousarray(machine.crawler_lengths, dtype=float)
        self._widths = np.ascontiguousarray(machine.crawler_widths, dtype=float)
        self._heights = np.empty(4)
        self._normals = np.empty((4, 3))
        self._G = np.zeros((16, 10))
        self._big = np.full(6, 1e3)
        self._filters: _Filters | None = None
        self._prev = np.zeros(4)
        self._speed = 0.0
        self._yaw = 0.0
        self._yaw_i = 0.0
        self._interlock = False

    def _filter(self, roll: float, pitch: float, height: float, gaps: np.ndarray,
                yaw_rate: float) -> _Filters:
        """Critically damped second-order low-pass (two first-order stages at ``filter_hz``)
        of roll, pitch and height; one stage on the warp gaps and the gyro's yaw rate."""
        s = self.settings
        x = np.array([roll, pitch, height])
        if self._filters is None:
            self._stage = x.copy()
            self._filters = _Filters(*x)
            self._gaps = np.array(gaps, dtype=float)
            self._yaw_rate = float(yaw_rate)
            return self._filters
        k = 1.0 - math.exp(-2.0 * math.pi * s.filter_hz * s.period)
        self._stage += k * (x - self._stage)
        f = self._filters
        f.roll += k * (self._stage[0] - f.roll)
        f.pitch += k * (self._stage[1] - f.pitch)
        f.height += k * (self._stage[2] - f.height)
        kw = 1.0 - math.exp(-2.0 * math.pi * s.warp_filter_hz * s.period)
        self._gaps += kw * (gaps - self._gaps)
        self._yaw_rate += k * (yaw_rate - self._yaw_rate)
        return f

    def rows(self, state: State, terrain: Terrain) -> tuple[np.ndarray, np.ndarray]:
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
        kind, params = terrain.kernel_params()
        _tk.batch_patch_plane(kind, params, s_a[:, 0].copy(), s_a[:, 1].copy(),
                              np.full(4, hx[0]), np.full(4, hx[1]), self._lengths, self._widths,
                              self._heights, n_a)
        xp = x_a[None, :] - (n_a @ x_a)[:, None] * n_a
        xp /= np.sqrt(np.einsum("ij,ij->i", xp, xp))[:, None]
        yp = cross_rows(n_a, xp)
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

    def step(self, est: Estimate, ref: Reference,
             degradation: Degradation | None = None) -> ControlCommand:
        """Plain NumPy form of :meth:`Controller.step` (its own filter and interlock state).

        Only the solving step (a usable, initialised estimate; no safe state).

        Parameters
        ----------
        est : Estimate
        ref : Reference
        degradation : Degradation, optional
            Detected faults to work around (none by default).

        Returns
        -------
        ControlCommand

        Notes
        -----
        The steps: the estimate read as pose, ground and warp gaps
        (:func:`controller_inputs`) and filtered (:meth:`_filter`); the static margin
        and the interlock (:meth:`_update_interlock`); the references, scaled by the
        margin and slewed (:meth:`_targets`); the weighted objective rows
        (:meth:`_objective`); the joint-rate bounds (:meth:`_bounds`); the QP
        (:meth:`_solve`); the command from its solution.
        """
        from ..stability.fast import stability_margins

        s, m, hyd = self.settings, self.machine, self.hyd
        state, ground, gaps_in = controller_inputs(m, est, s)
        n_est = np.asarray(est.support_normal_h, dtype=float)
        f = self._filter(est.roll, est.pitch, est.height / n_est[2], gaps_in,
                         est.yaw_rate_gyro)
        sm = stability_margins(m, state, ground, support=s.support)
        margin, roll_margin = float(sm.static_margin_m), float(sm.roll_over_margin_rad)
        self._update_interlock(est.t, margin, roll_margin)
        fault_stop = degradation is not None and degradation.stop
        targets = self._targets(f, ref, margin, fault_stop)

        A, _ = self.rows(state, ground)
        g = stroke_jacobian(hyd, state.alpha)
        length = stroke_length(hyd, state.alpha)
        M, r, A_yz, r_yz = self._objective(state, ground, A, targets, est.thrust_compensated,
                                           g, length)
        P = M.T @ M
        P.flat[::11] += s.w_reg
        q = -(M.T @ r)

        lb_a, ub_a, lb_s, ub_s = self._bounds(state.alpha, g, length, degradation)
        G4 = pump_flow_rows(hyd, g)
        pump = s.flow_fraction * hyd.pump_flow
        share = available_pump_share(hyd, est.pressure)
        z, status, lb_s, ub_s = self._solve(P, q, G4 / pump, share, (lb_a, ub_a, lb_s, ub_s))
        # the command sent is the solution held to its bounds (solver round-off)
        ar = np.minimum(np.maximum(z[6:], lb_s), ub_s)
        z = np.concatenate([z[:6], ar])
        E_x = A[:, 0, :]  # x_C rows: r beta_dot = x_C . (v + w x s + J alpha_dot)
        br = (E_x @ z) / m.sprocket_radii
        res = float(np.linalg.norm(A_yz @ z - r_yz))
        self._prev = ar.copy()
        return ControlCommand(
            alpha_rate=ar, sprocket_rate=br, twist_b=z[:6].copy(), lower=lb_s.copy(),
            upper=ub_s.copy(), pump_rows=G4, pump_bound=pump * share, slip_residual=res,
            static_margin=margin, forward_speed_ref=self._speed, interlock=self._interlock,
            status=status, fault_stop=fault_stop, yaw_rate_ref=self._yaw,
            roll_over_margin=roll_margin,
        )

    def _update_interlock(self, t: float, margin: float, roll_margin: float) -> None:
        """Latch the interlock below the machine's margin threshold (or, on the axle
        support, with a crawler within ``roll_over_band`` of rolling over), release it
        ``margin_release_band`` (and ``roll_over_release_band``) above; each change an
        :class:`InterlockEvent` at ``t`` (s).

        ``margin`` is the static stability margin, m; ``roll_margin`` the crawlers'
        roll-over margin, rad.
        """
        s = self.settings
        thr = self.machine.margin_threshold
        band = s.roll_over_band if s.support == "axle" else -math.inf
        low = [margin < thr, roll_margin < band]
        if not self._interlock and any(low):
            self._interlock = True
            cause = "+".join(n for n, b in zip(("static_margin", "crawler_roll_over"), low,
                                               strict=True) if b)
            self.events.append(InterlockEvent(t, margin, "stop_and_level", roll_margin, cause))
        elif (self._interlock and margin >= thr + s.margin_release_band
              and roll_margin >= band + s.roll_over_release_band):
            self._interlock = False
            self.events.append(InterlockEvent(t, margin, "release", roll_margin))

    def _targets(self, f: _Filters, ref: Reference, margin: float,
                 fault_stop: bool) -> _Targets:
        """The rates the QP asks for: references zeroed (interlock, fault stop) or scaled
        down in the ``margin_slow_band``; speed and yaw rate slewed, the yaw rate closed
        by a PI on the gyro's; attitude and height by proportional feedback on the
        filtered estimate ``f``."""
        s = self.settings
        thr = self.machine.margin_threshold
        if self._interlock or fault_stop:
            speed_ref, roll_ref, pitch_ref, roll_ff, pitch_ff = 0.0, 0.0, 0.0, 0.0, 0.0
            yaw_ref = 0.0
        else:
            scale = 1.0 if s.margin_slow_band <= 0 else min(
                1.0, max(0.0, (margin - thr) / s.margin_slow_band))
            speed_ref = ref.forward_speed * scale
            yaw_ref = ref.yaw_rate * scale
            roll_ref, pitch_ref = ref.roll, ref.pitch
            roll_ff, pitch_ff = ref.roll_rate, ref.pitch_rate
        dv = s.max_accel * s.period
        self._speed = float(np.clip(speed_ref, self._speed - dv, self._speed + dv))
        # yaw rate: slewed, then a PI on the gyro's yaw rate
        dy = s.max_yaw_accel * s.period
        self._yaw = float(np.clip(yaw_ref, self._yaw - dy, self._yaw + dy))
        yaw_err = self._yaw - self._yaw_rate
        self._yaw_i = float(np.clip(self._yaw_i + s.k_yaw_i * yaw_err * s.period,
                                    -s.yaw_integral_max, s.yaw_integral_max))
        yaw_target = self._yaw + float(np.clip(s.k_yaw * yaw_err + self._yaw_i,
                                               -s.yaw_integral_max, s.yaw_integral_max))
        return _Targets(
            roll_rate=roll_ff - s.k_attitude * (f.roll - roll_ref),
            pitch_rate=pitch_ff - s.k_attitude * (f.pitch - pitch_ref),
            height_rate=ref.height_rate - s.k_height * (f.height - ref.height),
            yaw_rate=yaw_target,
        )

    def _objective(self, state: State, ground: PlaneTerrain, A: np.ndarray, t: _Targets,
                   thrust_compensated: bool, g: np.ndarray, length: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """All objective rows at once, each scaled by the square root of its weight.

        The rows, in z = [v, w, alpha_dot]: no slip across and into the ground (y_C,
        z_C of each leg; the lateral slip of a skid-steer turn and the warp rate
        asked), roll and pitch rate (ZYX), height rate over the ground, forward speed,
        stroke centring (cylinder speeds, m/s) and yaw rate.

        Parameters
        ----------
        A : ndarray, shape (4, 3, 10)
            :meth:`rows` at ``state`` on ``ground``.
        g, length : ndarray, shape (4,)
            dL/dalpha (m/rad) and the cylinder lengths (m) at ``state.alpha``.

        Returns
        -------
        M : ndarray, shape (N_OBJ, 10)
        r : ndarray, shape (N_OBJ,)
        A_yz : ndarray, shape (8, 10)
            The unweighted no-slip rows (y_C, z_C per leg).
        r_yz : ndarray, shape (8,), m/s
            Their right-hand side.
        """
        s, m, hyd = self.settings, self.machine, self.hyd
        R = state.R_ab
        roll, pitch = roll_pitch(R)
        sr, cr = math.sin(roll), math.cos(roll)
        tp = math.tan(pitch)
        cp = max(math.cos(pitch), 1e-6)
        a_att = np.zeros((2, 10))
        a_att[0, 3:6] = (1.0, sr * tp, cr * tp)  # roll rate from w_b (ZYX)
        a_att[1, 3:6] = (0.0, cr, -sr)  # pitch rate
        a_yaw = np.zeros(10)
        a_yaw[4:6] = (sr / cp, cr / cp)  # yaw rate
        wz_target = t.yaw_rate * cp / max(cr, 1e-6)
        n0 = ground.normal(state.position_a[:2])
        grad = -n0[:2] / n0[2]
        a_h = np.zeros(10)
        a_h[0:3] = (np.array([-grad[0], -grad[1], 1.0])) @ R  # d/dt (z - terrain(x, y))
        gaps = self._gaps - np.mean(self._gaps)
        warp = np.clip(-s.k_warp * gaps, -s.max_warp_rate, s.max_warp_rate)
        if not thrust_compensated:  # the loads hold the tracks' thrust: fade in a turn
            warp = warp * max(0.0, 1.0 - abs(wz_target) * warp_fade(m, s.warp_fade_dv))

        A_yz = A[:, 1:, :].reshape(8, 10)
        r_yz = np.zeros(8)
        r_yz[0::2] = A[:, 1, 5] * wz_target  # the lateral slip of a skid-steer turn
        r_yz[1::2] = warp
        mid = 0.5 * (hyd.length_min + hyd.length_max)

        M = np.zeros((N_OBJ, 10))
        r = np.empty(N_OBJ)
        ws, wa, wh = math.sqrt(s.w_slip), math.sqrt(s.w_attitude), math.sqrt(s.w_height)
        M[:8] = ws * A_yz
        r[:8] = ws * r_yz
        M[8:10] = wa * a_att
        r[8] = wa * t.roll_rate
        r[9] = wa * t.pitch_rate
        M[10] = wh * a_h
        r[10] = wh * t.height_rate
        wv = math.sqrt(s.w_speed)
        M[11, 0] = wv
        r[11] = wv * self._speed
        wc = math.sqrt(s.w_centre)
        M[12 + self._leg_idx, 6 + self._leg_idx] = wc * g
        r[12:16] = wc * s.k_centre * (mid - length)  # wanted cylinder speeds, m/s
        wy = math.sqrt(s.w_yaw)
        M[16] = wy * a_yaw
        r[16] = wy * t.yaw_rate
        return M, r, A_yz, r_yz

    def _bounds(self, alpha: np.ndarray, g: np.ndarray, length: np.ndarray,
                degradation: Degradation | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Joint-rate bounds (rad/s): flow, stroke ends and joint limits
        (:meth:`Controller.alpha_rate_bounds`; frozen legs held at zero), and those
        with the slew limit about the previous command.

        Returns
        -------
        lb_a, ub_a, lb_s, ub_s : ndarray, shape (4,), rad/s
            Without and with the slew limit.
        """
        s = self.settings
        lb_a, ub_a = Controller.alpha_rate_bounds(self, alpha, g, length)
        if degradation is not None and any(degradation.frozen_legs):
            frozen = np.asarray(degradation.frozen_legs, dtype=bool)
            lb_a = np.where(frozen, 0.0, lb_a)
            ub_a = np.where(frozen, 0.0, ub_a)
        da = s.max_alpha_accel * s.period
        lb_s = np.minimum(np.maximum(lb_a, self._prev - da), ub_a)
        ub_s = np.maximum(np.minimum(ub_a, self._prev + da), lb_a)
        return lb_a, ub_a, lb_s, ub_s

    def _solve(self, P: np.ndarray, q: np.ndarray, pump_rows: np.ndarray, share: float,
               bounds: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
               ) -> tuple[np.ndarray, str, np.ndarray, np.ndarray]:
        """Minimise 1/2 z'Pz + q'z under the pump rows and the joint-rate bounds.

        ``pump_rows`` (shape (16, 4)) are the pump-flow rows over the pump's flow (a
        unit bound, as ``build_qp``'s: the solver's feasibility tolerance is then
        relative), bounded by ``share``; ``bounds`` is :meth:`_bounds`'s. If the slewed
        QP is infeasible it is solved again without the slew limit
        (``"relaxed_slew"``); if that fails too, z = 0 (``"failed"``).

        Returns
        -------
        z : ndarray, shape (10,)
        status : str
        lb_s, ub_s : ndarray, shape (4,), rad/s
            The joint-rate bounds the solution was found under.
        """
        import qpsolvers

        s = self.settings
        lb_a, ub_a, lb_s, ub_s = bounds
        G = self._G
        G[:, 6:] = pump_rows
        h = np.full(16, share)
        lb = np.concatenate([-self._big, lb_s])
        ub = np.concatenate([self._big, ub_s])
        status = "ok"
        opts = {"iter_limit": int(s.qp_iter_limit)} if s.solver == "daqp" else {}
        z = qpsolvers.solve_qp(P, q, G, h, lb=lb, ub=ub, solver=s.solver, **opts)
        if z is None:
            lb[6:], ub[6:] = lb_a, ub_a
            lb_s, ub_s = lb_a, ub_a
            z = qpsolvers.solve_qp(P, q, G, h, lb=lb, ub=ub, solver=s.solver, **opts)
            status = "relaxed_slew"
        if z is None:
            z = np.zeros(10)
            status = "failed"
        return z, status, lb_s, ub_s
