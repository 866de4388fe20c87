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
dense solver: DAQP (the default) called directly, quadprog or OSQP through
``qpsolvers``. The whole QP is built by one compiled call into the parts of one buffer
allocated once per controller (:func:`._kernels.step_qp`, around
:func:`._kernels.build_qp`); :class:`.reference_step.ReferenceController` is the plain
NumPy form of the same step, which the tests hold it to.

Stability: each step computes the static stability margin
(:func:`quadcrawler.stability.stability_margins`) on the support the machine
stands on: the crawlers hang on free pitch and roll hinges, so by default
(``support="axle"``) the polygon is that of the four sprocket centres, and
each crawler's own roll-over limit (atan(W / 2r) across its patch) is watched
too; ``support="patch"`` (rigid crawlers) keeps the patch polygon. Within
``margin_slow_band`` above ``machine.margin_threshold`` the wanted forward
speed is scaled down linearly (a margin constraint on the speed); below the
threshold, or with a crawler within ``roll_over_band`` of rolling over, the
**interlock** acts: the forward speed ramps to zero and the attitude
reference is forced level, until the margin has recovered by
``margin_release_band`` (and the crawlers by ``roll_over_release_band``).
Each change is an :class:`InterlockEvent`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import _terrain_kernels as _tk
from .._kernels import machine_params, mass_params
from ..constants import GRAVITY
from ..hydraulics.system import (
    HydraulicSystem,
    stroke_jacobian,
    stroke_length,
)
from ..machine import Machine, machine_hydraulics
from ..stability.support import COLLINEAR_TOL_M, SUPPORTS, TIE_TOL
from ..state import State
from ..terrain import Terrain, plane_params
from ._kernels import (
    LIM_LB_A,
    LIM_UB_A,
    LP_A,
    LP_C,
    LP_CAP,
    LP_EXT,
    LP_LMAX,
    LP_LMIN,
    LP_N,
    LP_RET,
    LP_ROD,
    LP_THETA0,
    MEM_LOCK,
    MEM_PREV,
    MEM_SPEED,
    MEM_YAW,
    MEM_YAWI,
    QP_OFF,
    QP_PARTS,
    QP_SIZE,
    SP_AXLE,
    SP_BIG,
    SP_COLTOL,
    SP_DA,
    SP_DT,
    SP_DV,
    SP_DYAW,
    SP_FF,
    SP_KATT,
    SP_KCENTRE,
    SP_KDAMP,
    SP_KFILT,
    SP_KH,
    SP_KWARP,
    SP_KWFILT,
    SP_KYAW,
    SP_KYAWI,
    SP_MAXWARP,
    SP_N,
    SP_PFLOW,
    SP_PLAM,
    SP_PMARGIN,
    SP_PPOWER,
    SP_PPRESS,
    SP_PUMP,
    SP_QUARTER,
    SP_RELEASE,
    SP_ROLLBAND,
    SP_ROLLREL,
    SP_SLOW,
    SP_SMARGIN,
    SP_THR,
    SP_TIETOL,
    SP_VDROP,
    SP_WA,
    SP_WC,
    SP_WFADE,
    SP_WGAP,
    SP_WH,
    SP_WLIFT,
    SP_WLOW,
    SP_WREG,
    SP_WS,
    SP_WV,
    SP_WYAW,
    SP_YAWIMAX,
    all_finite3,
    finish_step,
    step_qp,
)
from .commands import (
    ControlCommand,
    Degradation,
    InterlockEvent,
    Reference,
    SafeStateEvent,
    interlock_cause,
)
from .estimator import Estimate
from .ground_inputs import no_slip_rows, warp_fade

__all__ = [
    "ControlCommand",
    "Controller",
    "ControllerSettings",
    "Degradation",
    "InterlockEvent",
    "Reference",
    "SafeStateEvent",
]

QP_SOLVERS = ("daqp", "quadprog", "osqp")
"""Backends the controller may use (DAQP directly, the others through ``qpsolvers``)."""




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
    support : str
        The support the margin and the interlock act on (:data:`SUPPORTS`):
        ``"axle"`` (the default: the crawlers hang on free pitch and roll hinges,
        docs/conventions.md section 1, so the ground's reaction passes through the
        axles; the polygon of the four sprocket centres, and the crawlers' own
        roll-over limit) or ``"patch"`` (rigid crawlers: the patch polygon, which on
        the default machine overstates the lateral margin by W / 2 = 0.2 m).
    roll_over_band : float, rad
        With ``support="axle"``: the interlock acts while a crawler is within this
        tilt of rolling over its own patch edge (atan(W / 2r) = 33.7 deg across for
        the default crawler; :func:`quadcrawler._stability_kernels.roll_over_kernel`).
    roll_over_release_band : float, rad
        ... and releases once every crawler is this much further off.
    solver : str
        One of :data:`QP_SOLVERS`.
    k_yaw : float
        Proportional gain of the yaw-rate loop (per rad/s of error, on the
        bias-corrected gyro).
    k_yaw_i : float, 1/s
        Its integral gain (skid steering slips: the integral finds the extra turn).
    yaw_integral_max : float, rad/s
        Bound on the integral term (anti-windup) and on the loop's whole correction.
    max_yaw_accel : float, rad/s^2
        Slew bound on the wanted yaw rate.
    w_yaw : float
        Weight of the yaw-rate task (second tier, as the forward speed).
    qp_iter_limit : int
        DAQP's iteration cap (a capped solve is a failed one).
    max_rejects : int
        Consecutive rejected samples of the IMU, hip or sprocket encoders (at the
        sensor rate) after which the controller latches its safe state.
    max_qp_failures : int
        QP failures in a row that latch the safe state.
    safe_decel : float, m/s^2
        Deceleration of the tracks in the safe state (valves closed at once).
    warp_load_gap : float, m
        Gap the warp feedback reads per quarter of the machine's weight (crawler
        loads from the pressures, :func:`.ground_inputs.warp_gaps`). With
        ``k_warp`` it is a load-to-rate gain (4 x 0.01 m / 27.5 kN = 1.5e-6 m/s per N):
        against the warp stiffness of the crawlers on their soil and oil (some
        1e6 N/m) that is a loop of a few rad/s, below the lag of the valves and
        the load filter. At 0.1 m it was ten times that, and the legs swung in a
        3 Hz limit cycle, square waves at the warp rate bound, along the whole MuJoCo
        course (loads 0-55 kN); 0.01 m: roll max 0.76-0.93 deg over seeds 0-2, 1.08-1.13
        with the sensor noise doubled (0.02 m: 0.84-0.96 and 1.46-1.71).
    warp_low_share, warp_lift_gap : float, -, m
        :func:`.ground_inputs.warp_gaps`' one-sided law on top of the diagonal one: a
        crawler carrying less than ``warp_low_share`` of a quarter weight reads a gap of
        ``warp_lift_gap`` per quarter of its deficit (0 for either: the diagonal law
        alone).
    warp_filter_hz : float, Hz
        Corner of the first-order low-pass on the warp gaps (pressure noise); at
        0.5 Hz its lag made the warp feedback ring at 1 Hz on MuJoCo (diagonal load
        swing 23 kN RMS against 16 kN at 2 Hz, first 12 s of the course).
    warp_fade_dv : float, m/s
        The warp feedback fades out linearly as the skid-steer track-speed
        difference grows to this (:func:`.ground_inputs.warp_fade`), while the
        estimate's loads still hold the track thrust (no fresh drive torques:
        ``Estimate.thrust_compensated`` False).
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
    support: str = "axle"
    roll_over_band: float = math.radians(5.0)
    roll_over_release_band: float = math.radians(1.0)
    solver: str = "daqp"
    k_yaw: float = 1.0
    k_yaw_i: float = 6.0
    yaw_integral_max: float = 0.15
    max_yaw_accel: float = 0.1
    w_yaw: float = 1e2
    qp_iter_limit: int = 200
    max_rejects: int = 20
    max_qp_failures: int = 2
    safe_decel: float = 0.5
    warp_load_gap: float = 0.01
    warp_low_share: float = 0.25
    warp_lift_gap: float = 0.0
    warp_fade_dv: float = 0.1
    warp_filter_hz: float = 2.0

    def __post_init__(self) -> None:
        if self.solver not in QP_SOLVERS:
            raise ValueError(f"solver must be one of {QP_SOLVERS}, got {self.solver!r}")
        if self.support not in SUPPORTS:
            raise ValueError(f"support must be one of {SUPPORTS}, got {self.support!r}")
        for name in ("roll_over_band", "roll_over_release_band"):
            if not 0.0 <= getattr(self, name) < 0.5 * math.pi:
                raise ValueError(f"{name} must lie in [0, pi/2) rad")
        for name in ("rate_hz", "filter_hz", "max_alpha_accel", "max_accel", "w_slip",
                     "w_attitude", "w_reg", "stroke_damper_gain", "max_yaw_accel",
                     "safe_decel"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive")
        if not 0.0 < self.flow_fraction <= 1.0:
            raise ValueError("flow_fraction must lie in (0, 1]")
        for name in ("qp_iter_limit", "max_rejects", "max_qp_failures"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1")

    @property
    def period(self) -> float:
        """Control period, s."""
        return 1.0 / self.rate_hz


_STATUS_INIT = "initialising"
_STATUS_SAFE = "safe_state"


@dataclass
class Controller:
    """The posture controller of one machine (mutable: filters, history, safe state).

    It reads only an :class:`~quadcrawler.control.estimator.Estimate` (made
    from sensors) and the operator's :class:`Reference`: no simulator state, no
    terrain map. The ground is the estimated support plane; the pose is the
    estimated roll and pitch in the estimate's heading frame; the legs are the
    hip encoders; the warp feedback reads the crawler loads from the chamber
    pressures (:func:`.ground_inputs.warp_gaps`).

    Parameters
    ----------
    machine : Machine
    settings : ControllerSettings, optional

    Attributes
    ----------
    events : list of InterlockEvent
    safe_events : list of SafeStateEvent
    """

    machine: Machine
    settings: ControllerSettings = field(default_factory=ControllerSettings)
    events: list[InterlockEvent] = field(default_factory=list)
    safe_events: list[SafeStateEvent] = field(default_factory=list)

    def __post_init__(self) -> None:
        import qpsolvers  # noqa: F401  (fail early when missing)

        self.hyd: HydraulicSystem = machine_hydraulics(self.machine)
        self._leg_idx = np.arange(4)
        self._tkind = int(_tk.SLOPE)
        self._tparams = np.zeros(4)
        self._lengths = np.ascontiguousarray(self.machine.crawler_lengths, dtype=float)
        self._widths = np.ascontiguousarray(self.machine.crawler_widths, dtype=float)
        self._heights = np.empty(4)
        self._normals = np.empty((4, 3))
        self._G = np.zeros((16, 10))
        self._big = np.full(6, 1e3)
        self._setup_compiled()
        self.reset()

    def _setup_compiled(self) -> None:
        """Parameter arrays and the QP's arrays for the compiled step, allocated once."""
        s, m, hyd = self.settings, self.machine, self.hyd
        lp = np.empty((LP_N, 4))
        lp[LP_A], lp[LP_C], lp[LP_THETA0] = hyd.a, hyd.c, hyd.theta0
        lp[LP_LMIN], lp[LP_LMAX] = hyd.length_min, hyd.length_max
        self._pump = s.flow_fraction * hyd.pump_flow
        # pump rows scaled to a unit bound: DAQP's feasibility tolerance is absolute, and
        # the rows in m^3/s of a realistic (small) bore sit near it
        lp[LP_CAP], lp[LP_ROD] = hyd.cap_area / self._pump, hyd.rod_area / self._pump
        lp[LP_EXT], lp[LP_RET] = hyd.extend_speed, hyd.retract_speed
        sp = np.empty(SP_N)
        sp[SP_KATT], sp[SP_KH], sp[SP_KWARP] = s.k_attitude, s.k_height, s.k_warp
        sp[SP_KCENTRE] = s.k_centre
        sp[SP_WS], sp[SP_WA] = math.sqrt(s.w_slip), math.sqrt(s.w_attitude)
        sp[SP_WH], sp[SP_WV] = math.sqrt(s.w_height), math.sqrt(s.w_speed)
        sp[SP_WC], sp[SP_WREG] = math.sqrt(s.w_centre), s.w_reg
        sp[SP_SMARGIN], sp[SP_KDAMP] = s.stroke_margin, s.stroke_damper_gain
        sp[SP_FF] = s.flow_fraction
        sp[SP_DA] = s.max_alpha_accel * s.period
        sp[SP_DV] = s.max_accel * s.period
        sp[SP_KFILT] = 1.0 - math.exp(-2.0 * math.pi * s.filter_hz * s.period)
        sp[SP_MAXWARP] = s.max_warp_rate
        sp[SP_SLOW], sp[SP_RELEASE] = s.margin_slow_band, s.margin_release_band
        sp[SP_THR] = m.margin_threshold
        sp[SP_PUMP] = 1.0
        sp[SP_COLTOL], sp[SP_TIETOL] = COLLINEAR_TOL_M, TIE_TOL
        sp[SP_BIG] = 1e3
        sp[SP_KYAW], sp[SP_KYAWI] = s.k_yaw, s.k_yaw_i
        sp[SP_WYAW] = math.sqrt(s.w_yaw)
        sp[SP_YAWIMAX] = s.yaw_integral_max
        sp[SP_DYAW] = s.max_yaw_accel * s.period
        sp[SP_DT] = s.period
        self._wfade = warp_fade(m, s.warp_fade_dv)
        sp[SP_WFADE] = self._wfade
        sp[SP_KWFILT] = 1.0 - math.exp(-2.0 * math.pi * s.warp_filter_hz * s.period)
        sp[SP_AXLE] = 1.0 if s.support == "axle" else 0.0
        sp[SP_ROLLBAND], sp[SP_ROLLREL] = s.roll_over_band, s.roll_over_release_band
        sp[SP_WLOW], sp[SP_WGAP], sp[SP_WLIFT] = (s.warp_low_share, s.warp_load_gap,
                                                  s.warp_lift_gap)
        sp[SP_QUARTER] = 0.25 * m.total_mass * GRAVITY
        c = hyd.circuit  # pump_share_at's, for the compiled pump_share_kernel
        sp[SP_PMARGIN], sp[SP_PPRESS], sp[SP_PPOWER] = (c.pump_margin, c.pump_pressure,
                                                        c.pump_power)
        sp[SP_PFLOW], sp[SP_VDROP], sp[SP_PLAM] = (hyd.pump_flow, c.valve_pressure_drop,
                                                   c.laminar_pressure)
        self._lp, self._sp = lp, sp
        # the shared packing of the machine for compiled code (quadcrawler._kernels)
        self._P = machine_params(m)
        self._mp = mass_params(m)
        # the compiled step's arrays: parts of one buffer (QP_PARTS), bound as attributes
        # (``_mem``, ``_H``, ... views of it) by _bind_views
        self._qb = np.zeros(QP_SIZE)
        self._hull_idx = np.empty(16, dtype=np.int64)  # work of the margin's hull
        self._sense = np.zeros(26, dtype=np.intc)
        self._bind_views()
        self._R[:] = np.eye(3)
        self._e[:] = np.ascontiguousarray(m.outriggers, dtype=float)
        self._any_frozen = False
        self._radii = np.ascontiguousarray(m.sprocket_radii, dtype=float)
        self._daqp = None
        self._daqp_opts = {"iter_limit": int(s.qp_iter_limit)}
        if s.solver == "daqp":
            import daqp

            self._daqp = daqp.solve

    def _bind_views(self) -> None:
        """The parts of the one buffer ``_qb`` as attributes (``_R``, ``_mem``, ``_H``, ...),
        and the command whose arrays are views of ``_out`` and ``_pump_out``."""
        for name, shape in QP_PARTS:
            a, b = QP_OFF[name]
            setattr(self, "_" + name, self._qb[a:b].reshape(shape))
        out = self._out
        self._cmd = ControlCommand(
            alpha_rate=out[0:4], sprocket_rate=out[4:8], twist_b=out[8:14],
            lower=out[14:18], upper=out[18:22], pump_rows=self._pump_out,
            pump_bound=0.0, slip_residual=0.0, static_margin=math.nan, forward_speed_ref=0.0,
            interlock=False, status=_STATUS_INIT)

    def __getstate__(self) -> dict:
        views = {"_" + name for name, _ in QP_PARTS}
        return {k: v for k, v in self.__dict__.items() if k not in views}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        old = state["_cmd"]
        self._bind_views()
        for k, v in vars(old).items():  # the last command's scalars
            if not isinstance(v, np.ndarray):
                setattr(self._cmd, k, v)

    def reset(self) -> None:
        """Forget the filters, the previous command, the interlock and the safe state."""
        self._mem[:] = 0.0
        self._out[:] = 0.0
        self.events = []
        self.safe_events = []
        self.safe = False
        self._fails = 0
        self._iterations = 0

    # -- the pieces of one step ------------------------------------------------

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

    def no_slip_rows(self, state: State, terrain: Terrain) -> np.ndarray:
        """:func:`no_slip_rows` of ``state`` on ``terrain`` with this machine's packing."""
        return no_slip_rows(self.machine, state, terrain, self._P)

    # -- one step ----------------------------------------------------------------


    # -- one step ----------------------------------------------------------------

    def _usable(self, est: Estimate) -> str | None:
        """Why ``est`` cannot be used (a latch reason), or None."""
        if not (math.isfinite(est.roll) and math.isfinite(est.pitch)
                and math.isfinite(est.height) and math.isfinite(est.yaw_rate_gyro)
                and abs(est.roll) < 1.5 and abs(est.pitch) < 1.5):
            return "non_finite_estimate"
        if not all_finite3(est.alpha, est.support_normal_h, est.crawler_load):
            return "non_finite_estimate"
        if not float(est.support_normal_h[2]) > 0.1:
            return "non_finite_estimate"
        rej = est.consecutive_rejects
        lim = self.settings.max_rejects
        if rej[0] >= lim or rej[1] >= lim or rej[3] >= lim:
            return "sensor_rejects"
        return None

    def latch(self, t: float, reason: str) -> None:
        """Latch the safe state now (released only by :meth:`reset`)."""
        if not self.safe:
            self.safe = True
            self.safe_events.append(SafeStateEvent(float(t), reason))

    def _hold(self, status: str, margin: float = math.nan,
              roll_margin: float = math.nan) -> ControlCommand:
        """Valves closed; tracks ramped down at ``safe_decel`` from the last command."""
        s, out, r = self.settings, self._out, self._radii
        dv = s.safe_decel * s.period
        for i in range(4):
            v = out[4 + i] * r[i]
            v = math.copysign(max(abs(v) - dv, 0.0), v) if math.isfinite(v) else 0.0
            out[4 + i] = v / r[i]
            out[i] = out[14 + i] = out[18 + i] = self._mem[MEM_PREV + i] = 0.0
        out[8:14] = 0.0
        self._mem[MEM_SPEED] = self._mem[MEM_YAW] = self._mem[MEM_YAWI] = 0.0
        c = self._cmd
        c.pump_bound, c.slip_residual, c.static_margin = 0.0, 0.0, margin
        c.roll_over_margin = roll_margin
        c.forward_speed_ref, c.yaw_rate_ref, c.status = 0.0, 0.0, status
        c.interlock, c.qp_iterations = bool(self._mem[MEM_LOCK]), 0
        return c

    def step(self, est: Estimate, ref: Reference,
             degradation: Degradation | None = None) -> ControlCommand:
        """Solve one control step from an estimate and the operator's reference.

        Parameters
        ----------
        est : Estimate
        ref : Reference
        degradation : Degradation, optional
            Detected faults to work around (none by default).

        Returns
        -------
        ControlCommand
            The controller's own command object, filled in place (copy to keep).

        Notes
        -----
        Until the estimate is ready (``status == "initialising"``) and in the
        safe state the valves stay closed. A non-finite or out-of-range
        estimate, ``max_rejects`` consecutive sensor rejects, ``max_qp_failures``
        failed solves in a row, or a non-finite solution latch the safe state
        (:class:`SafeStateEvent`). The QP is built by one compiled call
        (:func:`._kernels.step_qp`: the rotation, warp gaps and pump share of
        :func:`._kernels.prepare_qp`, then :func:`._kernels.build_qp`) into the parts of
        one buffer allocated once (:data:`._kernels.QP_PARTS`), solved by ``daqp.solve``
        directly (iterations capped at ``qp_iter_limit``) or through ``qpsolvers``
        for the other solvers, and finished by :func:`._kernels.finish_step` (which also
        refuses a non-finite command). :class:`.reference_step.ReferenceController` is the
        plain NumPy form of it. The returned command's arrays are views of that buffer,
        overwritten by the next step (the callers copy what they keep).
        """
        if self.safe:
            return self._hold(_STATUS_SAFE)
        why = self._usable(est)
        if why is not None:
            self.latch(est.t, why)
            return self._hold(_STATUS_SAFE)
        if est.status == _STATUS_INIT:
            return self._hold(_STATUS_INIT)
        stop = False
        frozen = self._frozen
        if degradation is not None:
            stop = bool(degradation.stop)
            if any(degradation.frozen_legs):
                self._any_frozen = True
                for i in range(4):
                    frozen[i] = 1.0 if degradation.frozen_legs[i] else 0.0
            elif self._any_frozen:
                frozen[:] = 0.0
                self._any_frozen = False
        elif self._any_frozen:
            frozen[:] = 0.0
            self._any_frozen = False
        # loads with the track thrust taken out need no fade in a turn
        self._sp[SP_WFADE] = 0.0 if est.thrust_compensated else self._wfade
        n = est.support_normal_h
        nz = float(n[2])
        height_v = float(est.height) / nz  # vertical height above the plane
        plane_params(-float(n[0]) / nz, -float(n[1]) / nz, -height_v, self._tparams)
        # R_y(pitch) R_x(roll), the warp gaps, the pump's share at these pressures, the QP
        margin, event, roll_margin, cause, share = step_qp(
            self._qb, self._hull_idx, self._P, self._mp, self._lp, self._sp, self._tkind,
            est.alpha, est.crawler_load, est.pressure, float(est.roll), float(est.pitch),
            height_v, float(ref.roll), float(ref.pitch), float(ref.height),
            float(ref.forward_speed), float(ref.roll_rate), float(ref.pitch_rate),
            float(ref.height_rate), float(ref.yaw_rate), float(est.yaw_rate_gyro), stop)
        bu, bl, lim = self._bu, self._bl, self._lim
        if event:
            self.events.append(InterlockEvent(
                est.t, margin, "stop_and_level" if event == 1 else "release", roll_margin,
                interlock_cause(cause) if event == 1 else ""))
        status = "ok"
        relaxed = False
        z = self._solve()
        if z is None:
            bl[6:10], bu[6:10] = lim[LIM_LB_A], lim[LIM_UB_A]
            relaxed = True
            z = self._solve()
            status = "relaxed_slew"
        if z is None:
            self._fails += 1
            if self._fails >= self.settings.max_qp_failures:
                self.latch(est.t, "qp_failed")
                return self._hold(_STATUS_SAFE, margin, roll_margin)
            return self._hold("failed", margin, roll_margin)
        self._fails = 0
        out = self._out
        res = finish_step(self._qb, z, relaxed, self._P, self._pump)
        if res < 0.0:  # an entry of the command is not finite
            out[:] = 0.0
            self.latch(est.t, "non_finite_command")
            return self._hold(_STATUS_SAFE, margin, roll_margin)
        mem, c = self._mem, self._cmd
        c.pump_bound, c.slip_residual, c.static_margin = self._pump * share, res, margin
        c.roll_over_margin = roll_margin
        c.forward_speed_ref, c.yaw_rate_ref = float(mem[MEM_SPEED]), float(mem[MEM_YAW])
        c.interlock, c.status, c.fault_stop = bool(mem[MEM_LOCK]), status, stop
        c.qp_iterations = self._iterations
        return c

    def _solve(self) -> np.ndarray | None:
        """Solve the QP in the controller's arrays; None when no solution was found."""
        if self._daqp is not None:
            x, _, exitflag, info = self._daqp(self._H, self._f, self._C, self._bu, self._bl,
                                              self._sense, **self._daqp_opts)
            self._iterations = int(info["iterations"])
            return x if exitflag > 0 else None
        import qpsolvers

        # the cost as the reference forms it: quadprog, given an equality bound (a frozen
        # leg), can tell feasible from infeasible by the last bits of P
        M, s = self._M, self.settings
        P = M.T @ M
        P.flat[::11] += s.w_reg
        q = -(M.T @ self._r)
        bu, bl = self._bu, self._bl
        self._iterations = 0
        return qpsolvers.solve_qp(P, q, self._C, bu[10:].copy(), lb=bl[:10].copy(),
                                  ub=bu[:10].copy(), solver=s.solver)
