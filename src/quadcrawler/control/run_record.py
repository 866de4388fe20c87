"""The record of a closed-loop run: :class:`ControlRun`, :class:`EstimateTrace`, the
CSV's control columns, and :class:`RunRecorder`, the one preallocated structured buffer
:func:`~quadcrawler.control.closed_loop.run_closed_loop` fills row by row."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..engines.interface import EngineTruth, JointCommand
from ..hydraulics.system import stroke_length
from ..machine import machine_hydraulics
from ..scenario import Scenario
from ..trajectory import CSV_COLUMNS, EXTRA_COLUMNS, Trajectory
from .controller import ControlCommand, InterlockEvent

if TYPE_CHECKING:
    from .estimator import Estimate

__all__ = ["CONTROL_COLUMNS", "LIMIT_TOL_M", "ControlRun", "EstimateTrace", "RunRecorder"]

LIMIT_TOL_M = 1e-3
"""A cylinder within this distance (m) of a stroke end counts as at its limit."""

CONTROL_COLUMNS = (
    "stroke1", "stroke2", "stroke3", "stroke4",
    "flow1", "flow2", "flow3", "flow4",
    "alpha_rate_cmd1", "alpha_rate_cmd2", "alpha_rate_cmd3", "alpha_rate_cmd4",
    "height", "height_ref", "static_margin", "interlock", "roll_over_margin",
)
"""Columns after those of docs/conventions.md section 6
and :data:`~quadcrawler.trajectory.EXTRA_COLUMNS`: piston
positions (m), delivered flows (m^3/s, + extending), joint-rate commands
(rad/s), height of {B} above the terrain under it and the reference the controller
tracks (m), static stability margin (m, on the controller's support), interlock
active (0/1), the crawlers' roll-over margin (rad). A value that was not computed
(the estimate initialising: no reference, no margin) is an empty cell."""



@dataclass(frozen=True, eq=False)
class EstimateTrace:
    """The estimator's output at each control step of a run (for scoring and plots).

    Attributes
    ----------
    ready : ndarray of bool, shape (n,)
        The estimate was past its warm-up (status not ``"initialising"``).
    roll, pitch : ndarray, shape (n,), rad
    covariance : ndarray, shape (n, 2, 2), rad^2
        Of (roll, pitch).
    yaw_rate : ndarray, shape (n,), rad/s
        Bias-corrected gyro's yaw rate (what the yaw loop reads).
    height : ndarray, shape (n,), m
        Vertical height of {B} above the estimated support plane.
    crawler_load : ndarray, shape (n, 4), N
    status : tuple of str
    """

    ready: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    covariance: np.ndarray
    yaw_rate: np.ndarray
    height: np.ndarray
    crawler_load: np.ndarray
    status: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class ControlRun:
    """One closed-loop (or passive) run, one row per control step.

    Attributes
    ----------
    trajectory : Trajectory
        docs/conventions.md section 6 rows; ``alpha_rate`` the rates the cylinders delivered.
    stroke : ndarray, shape (n, 4), m
    flow : ndarray, shape (n, 4), m^3/s
    alpha_rate_cmd : ndarray, shape (n, 4), rad/s
        Commands sent to the valves (zero for the passive machine).
    lower, upper : ndarray, shape (n, 4), rad/s
        The QP's bounds at each step.
    pump_excess : ndarray, shape (n,), m^3/s
        ``max(G alpha_rate_cmd) - pump_bound`` (<= 0 when the pump bound holds).
    height, height_ref : ndarray, shape (n,), m
        True height of {B} above the terrain under it, and the height reference the
        controller tracked at that step (NaN before it had one: the estimate
        initialising; the passive machine: its height at t = 0, which it holds
        nothing to).
    static_margin : ndarray, shape (n,), m
        The controller's margin (on its support; NaN where none was computed), or
        for the passive machine the margin of the true state on the same support.
    interlock : ndarray of bool, shape (n,)
    events : tuple of InterlockEvent
    step_time_us : ndarray, shape (n,), us
        Wall time of each controller step (empty for the passive machine).
    status_counts : dict
    passive : bool
    wall_time_s : float
    fault_events : tuple of FaultEvent
        What the fault monitor detected (:mod:`quadcrawler.control.faults`; empty
        without a monitor).
    p_cap, p_rod : ndarray, shape (n, 4), Pa, or None
        Chamber pressures at each step (None without the pressure model).
    relief_flow : ndarray, shape (n, 4), m^3/s, or None
        Flow through the reliefs at each step.
    estimate : EstimateTrace or None
        What the controller believed at each step (None for the passive machine).
    safe_events : tuple of SafeStateEvent
    yaw_rate_ref : ndarray, shape (n,), rad/s
        The operator's yaw rate at each step.
    roll_over_margin : ndarray, shape (n,), rad, or None
        The crawlers' roll-over margin at each step (NaN where none was computed).
    support : str
        The support model of ``static_margin`` (``"axle"`` or ``"patch"``).
    """

    trajectory: Trajectory
    stroke: np.ndarray
    flow: np.ndarray
    alpha_rate_cmd: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    pump_excess: np.ndarray
    height: np.ndarray
    height_ref: np.ndarray
    static_margin: np.ndarray
    interlock: np.ndarray
    events: tuple[InterlockEvent, ...]
    step_time_us: np.ndarray
    status_counts: dict[str, int]
    passive: bool
    wall_time_s: float
    fault_events: tuple = ()
    p_cap: np.ndarray | None = None
    p_rod: np.ndarray | None = None
    relief_flow: np.ndarray | None = None
    estimate: EstimateTrace | None = None
    safe_events: tuple = ()
    yaw_rate_ref: np.ndarray | None = None
    roll_over_margin: np.ndarray | None = None
    support: str = "axle"

    def table(self) -> np.ndarray:
        """All CSV columns, shape (n, 34 + 17) (NaN where a value was not computed)."""
        n = self.height.shape[0]
        roll = np.full(n, np.nan) if self.roll_over_margin is None else self.roll_over_margin
        return np.column_stack([
            self.trajectory.table(), self.stroke, self.flow, self.alpha_rate_cmd, self.height,
            self.height_ref, self.static_margin, self.interlock.astype(float), roll,
        ])

    def write_csv(self, path: str | Path) -> None:
        """``trajectory.csv``: docs/conventions.md section 6 columns, the extra ones, then
        :data:`CONTROL_COLUMNS`; a value not computed (NaN) is an empty cell."""
        header = ",".join(CSV_COLUMNS + EXTRA_COLUMNS + CONTROL_COLUMNS)
        lines = [header]
        for row in self.table():
            lines.append(",".join("" if v != v else f"{v:.10g}" for v in row.tolist()))
        Path(path).write_text("\n".join(lines) + "\n")


_ROW_FIELDS = (
    # the truth at t and the command at t (row)
    ("position_a", (3,)), ("R_ab", (3, 3)), ("alpha", (4,)), ("beta", (4,)), ("gap", (4,)),
    ("alpha_rate_cmd", (4,)), ("sprocket_rate", (4,)), ("static_margin", ()),
    ("yaw_rate_ref", ()), ("p_cap", (4,)), ("p_rod", (4,)), ("relief_flow", (4,)),
    # the rates of the step taken from t (rates)
    ("twist_b", (6,)), ("alpha_rate", (4,)), ("flow", (4,)), ("residual", ()),
    # the controller's step at t (decision)
    ("lower", (4,)), ("upper", (4,)), ("pump_excess", ()), ("interlock", ()),
    ("step_time_us", ()), ("height_ref", ()), ("roll_over_margin", ()),
    ("est_ready", ()), ("est_roll_pitch", (2,)), ("est_covariance", (2, 2)),
    ("est_yaw_rate", ()), ("est_height", ()), ("crawler_load", (4,)),
)
"""A run's row: the fields of :class:`RunRecorder`'s one structured buffer, in order."""

_NAN_FIELDS = ("static_margin", "height_ref", "roll_over_margin")
"""Fields that start empty (NaN: not computed) rather than zero."""


class RunRecorder:
    """A run's rows in one preallocated structured buffer (one row per control step),
    filled as it goes; field views bound once.

    :meth:`row` records the truth and the command at t, :meth:`rates` the rates the
    engine delivered over the step from t, :meth:`decision` the controller's signals
    and estimate at t; :meth:`control_run` makes the :class:`ControlRun` (contiguous
    copies of the fields, and what is computed once for all rows: the heights above the
    terrain and the strokes).
    """

    def __init__(self, n: int, pressures: bool) -> None:
        self.n = n
        self.pressures = pressures
        self.buf = np.zeros(n, dtype=[(name, np.float64, shape) for name, shape in _ROW_FIELDS])
        for name in _NAN_FIELDS:
            self.buf[name] = np.nan
        for name, _shape in _ROW_FIELDS:  # views into the buffer, bound once
            setattr(self, name, self.buf[name])
        self.status_counts: dict[str, int] = {}
        self.est_status: list[str] = []

    def decision(self, k: int, cmd: ControlCommand, est: Estimate, step_time_us: float) -> None:
        """The controller's step at row ``k``: its bounds, interlock, estimate, timing."""
        self.step_time_us[k] = step_time_us
        status = cmd.status
        self.status_counts[status] = self.status_counts.get(status, 0) + 1
        self.lower[k] = cmd.lower
        self.upper[k] = cmd.upper
        self.pump_excess[k] = (cmd.pump_rows @ cmd.alpha_rate).max() - cmd.pump_bound
        self.interlock[k] = cmd.interlock
        self.est_ready[k] = est.status != "initialising"
        self.est_roll_pitch[k] = est.roll, est.pitch
        self.est_covariance[k] = est.covariance[:2, :2]
        self.est_yaw_rate[k] = est.yaw_rate_gyro
        self.est_height[k] = est.height / est.support_normal_h[2]
        self.crawler_load[k] = est.crawler_load
        self.est_status.append(est.status)

    def row(self, k: int, truth: EngineTruth, command: JointCommand, margin: float,
            yaw_rate_ref: float) -> None:
        """Row ``k`` at t: the true state now and the command now."""
        state = truth.state
        self.position_a[k] = state.position_a
        self.R_ab[k] = state.R_ab
        self.alpha[k] = state.alpha
        self.beta[k] = state.beta
        self.gap[k] = truth.gap
        if self.pressures:
            self.p_cap[k] = truth.p_cap
            self.p_rod[k] = truth.p_rod
            self.relief_flow[k] = truth.relief_flow
        self.alpha_rate_cmd[k] = command.alpha_rate
        self.sprocket_rate[k] = command.sprocket_rate
        self.static_margin[k] = margin
        self.yaw_rate_ref[k] = yaw_rate_ref

    def rates(self, k: int, truth: EngineTruth) -> None:
        """Row ``k``'s rates: those of the step taken from it (the last row: of the last
        step taken)."""
        self.twist_b[k] = truth.twist_b
        self.alpha_rate[k] = truth.alpha_rate
        self.flow[k] = truth.flow
        self.residual[k] = truth.residual

    def finish(self, scenario: Scenario, side: Any) -> None:
        """What is computed once over all rows: contiguous copies of the fields, the
        side's whole-run quantities (``side.finish(fields)``: the passive machine's
        margins), the heights above the terrain and the strokes. Part of the run's wall
        time."""
        f = {name: np.ascontiguousarray(self.buf[name]) for name, _shape in _ROW_FIELDS}
        side.finish(f)
        hyd = machine_hydraulics(scenario.machine)
        position = f["position_a"]
        f["height"] = position[:, 2] - np.asarray(
            scenario.terrain.height(position[:, :2]), dtype=float).reshape(self.n)
        f["stroke"] = stroke_length(hyd, f["alpha"]) - hyd.length_min
        self.fields = f

    def control_run(self, period: float, engine: str, side: Any,
                    wall_time_s: float) -> ControlRun:
        """The :class:`ControlRun` of the rows (``side`` the run's controller side), after
        :meth:`finish`."""
        n = self.n
        f = self.fields
        position = f["position_a"]
        traj = Trajectory(
            t=np.arange(n) * period, position_a=position, R_ab=f["R_ab"],
            twist_b=f["twist_b"], alpha=f["alpha"], alpha_rate=f["alpha_rate"],
            sprocket_rate=f["sprocket_rate"], residual=f["residual"], beta=f["beta"],
            gap=f["gap"], engine=engine,
        )
        passive = side.passive
        ready = f["est_ready"] != 0.0
        trace = None if passive else EstimateTrace(
            ready=ready, roll=f["est_roll_pitch"][:, 0],
            pitch=f["est_roll_pitch"][:, 1], covariance=f["est_covariance"],
            yaw_rate=f["est_yaw_rate"], height=f["est_height"],
            crawler_load=f["crawler_load"], status=tuple(self.est_status))
        pressures = self.pressures
        return ControlRun(
            trajectory=traj, stroke=f["stroke"],
            flow=f["flow"], alpha_rate_cmd=f["alpha_rate_cmd"], lower=f["lower"],
            upper=f["upper"], pump_excess=f["pump_excess"], height=f["height"],
            height_ref=f["height_ref"], static_margin=f["static_margin"],
            interlock=f["interlock"] != 0.0, events=side.events(),
            step_time_us=np.zeros(0) if passive else f["step_time_us"],
            status_counts=self.status_counts, passive=passive, wall_time_s=wall_time_s,
            fault_events=side.fault_events(), p_cap=f["p_cap"] if pressures else None,
            p_rod=f["p_rod"] if pressures else None,
            relief_flow=f["relief_flow"] if pressures else None, estimate=trace,
            safe_events=side.safe_events(), yaw_rate_ref=f["yaw_rate_ref"],
            roll_over_margin=f["roll_over_margin"], support=side.support,
        )
