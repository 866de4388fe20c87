"""The result of a run, shared by both engines: trajectory, events, metrics.

:class:`SimulationResult` is what the kinematic simulator
(:func:`quadcrawler.engines.kinematic.simulate`) and the MuJoCo plant
(:func:`quadcrawler.engines.mujoco.simulate_mujoco`) both return, so neither engine
imports the other's types.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..machine import Machine
from ..scenario import Scenario
from ..state import State
from ..trajectory import Trajectory

__all__ = ["ContactWarning", "JointLimitEvent", "JointLimitWarning", "SimulationResult"]


class JointLimitWarning(UserWarning):
    """A joint reached its limit during a run and was held there."""


class ContactWarning(UserWarning):
    """The initial pose leaves a crawler off the ground (the model assumes contact)."""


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
            "max_alpha_correction_deg": alpha_correction_deg(tr),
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
    from ..stability.fast import stability_margins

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


def alpha_correction_deg(tr: Trajectory) -> float:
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
