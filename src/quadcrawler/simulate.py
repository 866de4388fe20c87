"""The kinematic simulator: integrate the paper's model under a scenario's inputs.

State: position of {B} in {A}, attitude R_ab on SO(3), joint angles alpha and
sprocket angles beta. Rates: the scenario's joint rates, the given or
coordinated sprocket rates, and the platform twist from the forward model
(paper eq. 7, least squares). Integration: fixed-step fourth-order
Runge-Kutta-Munthe-Kaas (RK4 in the exponential coordinates of the step's
initial attitude, R = R0 exp(S(theta)), with the fourth-order dexp^-1
correction for a body-frame angular velocity), so the
attitude stays a rotation. A joint at a limit is held there while its
command pushes past it; the run records the event.
"""

from __future__ import annotations

import functools
import math
import time as _time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import _kernels
from .constants import GRAVITY
from .contact import ALPHA_WEIGHT, project_to_contact
from .kinematics import contact_gaps, sprocket_positions
from .machine import Machine
from .model import coordinated_sprocket_rates, forward_twist
from .rotations import rpy_to_matrix
from .scenario import Scenario
from .slip import forward_twist_model
from .state import State, pack_rates
from .trajectory import Trajectory

__all__ = [
    "ContactWarning",
    "JointLimitEvent",
    "JointLimitWarning",
    "SimulationResult",
    "initial_state",
    "simulate",
    "simulate_reference",
]

_CHUNK = 2000  # steps per compiled call (progress bar granularity)


class JointLimitWarning(UserWarning):
    """A joint reached its limit during a run and was held there."""


class ContactWarning(UserWarning):
    """The initial pose leaves a crawler off the ground (the model assumes contact)."""


START_GAP_TOL = 1e-3
"""Initial contact gap (m) above which a run warns that a crawler hangs in the air."""

LEG_FOLLOW_WARN_DEG = 0.5
"""Leg-angle correction (deg) by settling or contact correction above which a run warns."""


@dataclass(frozen=True)
class JointLimitEvent:
    """A joint held at a limit while its command pushed past it.

    Attributes
    ----------
    leg : int
        Leg number, 1..4.
    limit : str
        ``"lower"`` or ``"upper"``.
    angle_deg : float
        The limit, deg.
    t_start, t_end : float, s
        When the joint was held (``t_end`` is the last row held).
    """

    leg: int
    limit: str
    angle_deg: float
    t_start: float
    t_end: float

    @property
    def duration(self) -> float:
        return self.t_end - self.t_start


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """A finished run.

    Attributes
    ----------
    scenario : Scenario
    trajectory : Trajectory
    events : tuple of JointLimitEvent
    wall_time_s : float
        Integration time, s (compilation excluded).
    extra_metrics : dict
        Engine-specific metrics (solver convergence for MuJoCo, ...).
    """

    scenario: Scenario
    trajectory: Trajectory
    events: tuple[JointLimitEvent, ...]
    wall_time_s: float
    extra_metrics: dict[str, Any] = field(default_factory=dict)

    def metrics(self) -> dict[str, Any]:
        """The run's metrics, as written to ``metrics.json``."""
        tr = self.trajectory
        rpy = tr.rpy
        sim_time = float(tr.t[-1] - tr.t[0]) if tr.t.size > 1 else 0.0
        out: dict[str, Any] = {
            "scenario": self.scenario.name,
            "machine": self.scenario.machine.name,
            "engine": tr.engine,
            "duration_s": sim_time,
            "dt_s": self.scenario.dt,
            "rows": int(tr.t.size),
            "max_abs_roll_deg": float(np.degrees(np.max(np.abs(rpy[:, 0])))),
            "max_abs_pitch_deg": float(np.degrees(np.max(np.abs(rpy[:, 1])))),
            "max_residual_m_s": float(np.max(tr.residual)),
            "max_abs_contact_gap_m": float(np.max(np.abs(tr.gap))),
            "final_position_m": tr.position_a[-1].tolist(),
            "final_rpy_deg": np.degrees(rpy[-1]).tolist(),
            "wall_time_s": self.wall_time_s,
            "realtime_factor": sim_time / self.wall_time_s if self.wall_time_s > 0 else None,
            "joint_limit_events": [
                {
                    "leg": e.leg,
                    "limit": e.limit,
                    "angle_deg": e.angle_deg,
                    "t_start_s": e.t_start,
                    "t_end_s": e.t_end,
                }
                for e in self.events
            ],
            "time_at_joint_limits_s": float(sum(e.duration for e in self.events)),
            "max_alpha_correction_deg": _alpha_correction_deg(tr),
            "terrain": self.scenario.terrain.kind,
            "contact_correction": self.scenario.correction,
            "forward_model": {
                "kind": self.scenario.forward_model.kind,
                "slip_ratio": self.scenario.forward_model.slip_ratio,
                "lateral_ratio": self.scenario.forward_model.lateral_ratio,
            },
        }
        out.update(self._margins)
        out.update(self.extra_metrics)
        return out

    @functools.cached_property
    def _margins(self) -> dict[str, Any]:
        return margin_metrics(self.scenario, self.trajectory)


MARGIN_RATE_HZ = 50.0
"""Rate at which a run's stability margins are evaluated for its metrics, Hz."""


def margin_metrics(scenario: Scenario, tr: Trajectory) -> dict[str, Any]:
    """The smallest stability margins of a run and when they occurred.

    Static margin, force-angle measure (with the inertial force from the
    platform's acceleration, by central differences of its position) and
    NESM (:func:`quadcrawler.stability.stability_margins`), every
    1 / :data:`MARGIN_RATE_HZ` s; and how long the static margin stayed
    below the machine's ``margin_threshold``.
    """
    from .stability import stability_margins

    m = scenario.machine
    if tr.t.size < 2:
        return {}
    step = max(1, int(round(1.0 / (MARGIN_RATE_HZ * (tr.t[1] - tr.t[0])))))
    idx = np.arange(0, tr.t.size, step)
    t = tr.t[idx]
    acc = np.zeros((idx.size, 3))
    if idx.size >= 3:
        p = tr.position_a[idx]
        h = t[1] - t[0]
        acc[1:-1] = (p[2:] - 2.0 * p[1:-1] + p[:-2]) / (h * h)
    values = np.empty((idx.size, 3))
    for j, k in enumerate(idx):
        state = State(tr.position_a[k], tr.R_ab[k], tr.alpha[k],
                      outrigger=scenario.initial_outrigger)
        sm = stability_margins(m, state, scenario.terrain, acc[j])
        values[j] = (sm.static_margin_m, sm.fasm, sm.nesm_m)
    low = np.argmin(values, axis=0)
    below = values[:, 0] < m.margin_threshold
    return {
        "min_static_margin_m": float(values[low[0], 0]),
        "min_static_margin_t_s": float(t[low[0]]),
        "min_fasm_n_m": float(values[low[1], 1]),
        "min_fasm_t_s": float(t[low[1]]),
        "min_nesm_m": float(values[low[2], 2]),
        "min_nesm_t_s": float(t[low[2]]),
        "margin_threshold_m": m.margin_threshold,
        "time_below_margin_threshold_s": float(np.count_nonzero(below) * step
                                               * (tr.t[1] - tr.t[0])),
    }


def _alpha_correction_deg(tr: Trajectory) -> float:
    """Largest difference between the joint angles and the integral of their rates, deg.

    What the position-level correction changed in the legs (the rates are
    integrated by the trapezoid rule, exact to O(dt^2)).
    """
    if tr.t.size < 2:
        return 0.0
    dt = np.diff(tr.t)[:, None]
    integral = tr.alpha[0] + np.concatenate(
        [np.zeros((1, 4)), np.cumsum(0.5 * dt * (tr.alpha_rate[1:] + tr.alpha_rate[:-1]), axis=0)]
    )
    return float(np.degrees(np.max(np.abs(tr.alpha - integral))))


def initial_state(scenario: Scenario) -> State:
    """The scenario's initial state, resting on the terrain.

    {B} is first raised to the lowest height at which no sprocket centre is
    closer than r_i to the terrain (vertically), so the crawler lowest
    relative to the ground touches it. With ``scenario.settle`` (the
    default), the pose is then settled by :func:`quadcrawler.contact.project_to_contact`
    until all four crawlers rest on their support planes (within 1e-9 m):
    the attitude moves first, the leg angles only where the attitude cannot
    do it. On flat ground with equal legs nothing moves. Without settling,
    crawlers that don't reach the ground hang above it (see the ``gap``
    columns).
    """
    m = scenario.machine
    R = rpy_to_matrix(scenario.initial_rpy)
    s_b = sprocket_positions(m, scenario.initial_alpha, scenario.initial_outrigger)
    rel = s_b @ R.T
    xy = scenario.initial_xy + rel[:, :2]
    ground = scenario.terrain.height(xy)
    z = float(np.max(ground + m.sprocket_radii - rel[:, 2]))
    state = State(
        position_a=np.array([*scenario.initial_xy, z]),
        R_ab=R,
        alpha=scenario.initial_alpha,
        outrigger=scenario.initial_outrigger,
    )
    if scenario.settle:
        # the pose first (least squares), then the legs for what the pose cannot do
        for correction in ("pose", "pose_and_legs"):
            state, _ = project_to_contact(
                m, state, scenario.terrain, correction, SETTLE_ITERATIONS, SETTLE_TOL
            )
    return state


SETTLE_ITERATIONS = 50
"""Gauss-Newton steps at most when settling the initial pose."""

SETTLE_TOL = 1e-9
"""Contact gap (m) to which the initial pose is settled."""

_CORRECTION_CODES = {"none": 0, "pose": 1, "pose_and_legs": 2}


def _machine_arrays(m: Machine, outrigger: np.ndarray) -> np.ndarray:
    """The machine as the kernels' single parameter array P, shape (4, NP)."""
    return _kernels.machine_params(m, outrigger)


def _allocate(n: int) -> dict[str, np.ndarray]:
    return {
        "p": np.zeros((n, 3)),
        "R": np.zeros((n, 3, 3)),
        "alpha": np.zeros((n, 4)),
        "beta": np.zeros((n, 4)),
        "twist": np.zeros((n, 6)),
        "ar": np.zeros((n, 4)),
        "br": np.zeros((n, 4)),
        "res": np.zeros(n),
        "gap": np.zeros((n, 4)),
        "cmd": np.zeros((n, 4)),
    }


def _kernel_args(scenario: Scenario) -> tuple[Any, ...]:
    """Arguments of :func:`quadcrawler._kernels.run_steps` after the state: flat arrays."""
    m, inp = scenario.machine, scenario.inputs
    tkind, tparams = scenario.terrain.kernel_params()
    code, slip_ratio, lateral_ratio, masses = _forward_model_args(scenario)
    ipar = np.array([1 if inp.sprocket == "coordinated" else 0, int(tkind),
                     _CORRECTION_CODES[scenario.correction], code], dtype=np.int64)
    fpar = np.array([ALPHA_WEIGHT, slip_ratio, lateral_ratio])
    return (
        _machine_arrays(m, scenario.initial_outrigger),
        np.ascontiguousarray(inp.time, dtype=float),
        np.ascontiguousarray(inp.alpha_rate, dtype=float),
        np.ascontiguousarray(inp.sprocket_rate, dtype=float),
        np.ascontiguousarray(inp.forward_speed, dtype=float),
        ipar,
        np.ascontiguousarray(tparams, dtype=float),
        fpar,
        masses,
    )


def _forward_model_args(scenario: Scenario) -> tuple[int, float, float, np.ndarray]:
    m, fm = scenario.machine, scenario.forward_model
    masses = np.concatenate([
        [leg.link_mass for leg in m.legs], [leg.crawler_mass for leg in m.legs],
        [m.payload_mass], m.payload_position_b, [m.total_mass, GRAVITY],
    ])
    return fm.code, float(fm.slip_ratio), float(fm.lateral_ratio), masses


def _run_chunk(k0: int, k1: int, dt: float, st: list[np.ndarray], args: tuple, out: dict) -> None:
    p, R, alpha, beta = st
    _kernels.run_steps(
        k0, k1, dt, p, R, alpha, beta, *args, out["p"], out["R"], out["alpha"], out["beta"],
        out["twist"], out["ar"], out["br"], out["res"], out["gap"], out["cmd"],
    )


def _warm_up(scenario: Scenario) -> None:
    """Compile (or load from cache) the kernels for this argument types, untimed."""
    st0 = initial_state(scenario)
    st = [st0.position_a.copy(), st0.R_ab.copy(), st0.alpha.copy(), st0.beta.copy()]
    _run_chunk(0, 2, scenario.dt, st, _kernel_args(scenario), _allocate(2))


def simulate(scenario: Scenario, *, progress: bool = False) -> SimulationResult:
    """Run the kinematic simulator on a scenario.

    Parameters
    ----------
    scenario : Scenario
    progress : bool
        Show a progress bar (on stderr) when the run takes longer than a
        second.

    Returns
    -------
    SimulationResult
        Trajectory with ``n_steps + 1`` rows at ``t = k dt``, joint-limit
        events (each also issued as a :class:`JointLimitWarning`), wall time.
    """
    _warm_up(scenario)
    n = scenario.n_steps + 1
    st0 = initial_state(scenario)
    st = [st0.position_a.copy(), st0.R_ab.copy(), st0.alpha.copy(), st0.beta.copy()]
    args = _kernel_args(scenario)
    out = _allocate(n)
    bar = None
    start = _time.perf_counter()
    try:
        k = 0
        while k < n:
            k1 = min(k + _CHUNK, n)
            _run_chunk(k, k1, scenario.dt, st, args, out)
            if progress and bar is None and k1 < n:
                elapsed = _time.perf_counter() - start
                if elapsed * n / k1 > 1.0:
                    bar = _progress_bar(n)
            if bar is not None:
                bar[0].update(bar[1], completed=k1)
            k = k1
    finally:
        if bar is not None:
            bar[0].stop()
    wall = _time.perf_counter() - start
    traj = Trajectory(
        t=np.arange(n) * scenario.dt,
        position_a=out["p"],
        R_ab=out["R"],
        twist_b=out["twist"],
        alpha=out["alpha"],
        alpha_rate=out["ar"],
        sprocket_rate=out["br"],
        residual=out["res"],
        beta=out["beta"],
        gap=out["gap"],
        engine="kinematic",
    )
    settled = np.degrees(np.max(np.abs(st0.alpha - scenario.initial_alpha)))
    if settled > LEG_FOLLOW_WARN_DEG:
        warnings.warn(
            f"settling the initial pose moved the leg angles by up to {settled:.2f} deg: the "
            "given angles and attitude don't let all four crawlers rest on the terrain",
            ContactWarning,
            stacklevel=2,
        )
    followed = _alpha_correction_deg(traj)
    if followed > LEG_FOLLOW_WARN_DEG:
        warnings.warn(
            f"the legs followed the ground by up to {followed:.2f} deg beyond their commanded "
            "motion (contact correction 'pose_and_legs'): the commanded joint motion is not "
            "consistent with four crawlers on this terrain",
            ContactWarning,
            stacklevel=2,
        )
    hanging = np.flatnonzero(traj.gap[0] > START_GAP_TOL)
    if hanging.size:
        warnings.warn(
            "initial pose leaves crawler(s) "
            + ", ".join(f"{i + 1} ({1e3 * traj.gap[0, i]:.1f} mm)" for i in hanging)
            + " above the ground; the kinematic model assumes all four in contact",
            ContactWarning,
            stacklevel=2,
        )
    events = limit_events(scenario.machine, traj, out["cmd"])
    for e in events:
        warnings.warn(
            f"leg {e.leg} joint held at its {e.limit} limit {e.angle_deg:g} deg "
            f"from t = {e.t_start:g} s to {e.t_end:g} s",
            JointLimitWarning,
            stacklevel=2,
        )
    return SimulationResult(scenario, traj, tuple(events), wall)


def _progress_bar(total: int):
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(
        TextColumn("simulating"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
        TimeRemainingColumn(), transient=True,
    )
    bar.start()
    return bar, bar.add_task("sim", total=total)


def limit_events(
    machine: Machine, traj: Trajectory, commanded: np.ndarray
) -> list[JointLimitEvent]:
    """Contiguous spans where a joint sat at a limit while commanded past it."""
    events = []
    for i in range(4):
        lo, hi = machine.legs[i].alpha_limits
        for limit, angle, pushing in (
            ("upper", hi, commanded[:, i] > 0.0),
            ("lower", lo, commanded[:, i] < 0.0),
        ):
            held = pushing & (np.abs(traj.alpha[:, i] - angle) <= 1e-12) & (
                traj.alpha_rate[:, i] == 0.0
            )
            if not np.any(held):
                continue
            edges = np.flatnonzero(np.diff(np.concatenate([[0], held.astype(int), [0]])))
            for a, b in zip(edges[::2], edges[1::2], strict=True):
                events.append(
                    JointLimitEvent(i + 1, limit, math.degrees(angle), traj.t[a], traj.t[b - 1])
                )
    return sorted(events, key=lambda e: e.t_start)


def simulate_reference(scenario: Scenario, n_steps: int | None = None) -> Trajectory:
    """The same integration in plain Python over the reference model.

    Slow (a few hundred steps per second); it exists so tests can hold the
    compiled simulator to it. Rows, columns and the joint-limit handling are
    as in :func:`simulate`.
    """
    from scipy.spatial.transform import Rotation

    m, inp, dt, terrain = scenario.machine, scenario.inputs, scenario.dt, scenario.terrain
    n = (scenario.n_steps if n_steps is None else n_steps) + 1
    st0 = initial_state(scenario)
    p, R, alpha, beta = st0.position_a.copy(), st0.R_ab.copy(), st0.alpha.copy(), np.zeros(4)
    out = _allocate(n)

    def rates(t: float, p: np.ndarray, R: np.ndarray, alpha: np.ndarray):
        ar = inp.alpha_rate_at(t)
        ar[(alpha >= m.alpha_upper) & (ar > 0.0)] = 0.0
        ar[(alpha <= m.alpha_lower) & (ar < 0.0)] = 0.0
        state = State(p, R, alpha, outrigger=scenario.initial_outrigger)
        if inp.sprocket == "coordinated":
            br = coordinated_sprocket_rates(
                m, state, ar, inp.forward_speed_at(t), terrain
            ).sprocket_rate
        else:
            br = inp.sprocket_rate_at(t)
        if scenario.forward_model.kind == "least-squares":
            sol = forward_twist(m, state, pack_rates(ar, br), terrain)
        else:
            sol = forward_twist_model(m, state, pack_rates(ar, br), scenario.forward_model,
                                      terrain)
        return ar, br, sol

    def dexpinv(th: np.ndarray, w: np.ndarray) -> np.ndarray:
        # R = R0 exp(S(th)), body angular velocity w: th_dot = dexp_{-th}^{-1}(w)
        c = np.cross(th, w)
        return w + 0.5 * c + np.cross(th, c) / 12.0

    for k in range(n):
        t = k * dt
        ar, br, sol = rates(t, p, R, alpha)
        out["p"][k], out["R"][k], out["alpha"][k], out["beta"][k] = p, R, alpha, beta
        out["twist"][k], out["ar"][k], out["br"][k] = sol.twist, ar, br
        out["res"][k] = sol.residual_norm
        out["gap"][k] = contact_gaps(m, State(p, R, alpha, outrigger=scenario.initial_outrigger),
                                     terrain)
        out["cmd"][k] = inp.alpha_rate_at(t)
        if k == n - 1:
            break
        ks_th, ks_p, ks_a, ks_b = [], [], [], []
        th = np.zeros(3)
        for stage, c in enumerate((0.0, 0.5 * dt, 0.5 * dt, dt)):
            if stage == 0:
                Rs, s_ar, s_br, s_sol = R, ar, br, sol
            else:
                th = c * ks_th[-1]
                Rs = R @ Rotation.from_rotvec(th).as_matrix()
                s_ar, s_br, s_sol = rates(t + c, p + c * ks_p[-1], Rs, alpha + c * ks_a[-1])
            ks_th.append(dexpinv(th, s_sol.twist[3:]))
            ks_p.append(Rs @ s_sol.twist[:3])
            ks_a.append(s_ar)
            ks_b.append(s_br)

        def comb(ks: list[np.ndarray]) -> np.ndarray:
            return dt / 6.0 * (ks[0] + 2.0 * ks[1] + 2.0 * ks[2] + ks[3])

        R = R @ Rotation.from_rotvec(comb(ks_th)).as_matrix()
        p = p + comb(ks_p)
        alpha = np.clip(alpha + comb(ks_a), m.alpha_lower, m.alpha_upper)
        beta = beta + comb(ks_b)
        if scenario.correction != "none":
            corrected, _ = project_to_contact(
                m, State(p, R, alpha, outrigger=scenario.initial_outrigger), terrain,
                scenario.correction, 1,
            )
            p, R, alpha = (corrected.position_a.copy(), corrected.R_ab.copy(),
                           corrected.alpha.copy())
    return Trajectory(
        t=np.arange(n) * dt, position_a=out["p"], R_ab=out["R"], twist_b=out["twist"],
        alpha=out["alpha"], alpha_rate=out["ar"], sprocket_rate=out["br"], residual=out["res"],
        beta=out["beta"], gap=out["gap"], engine="kinematic",
    )
