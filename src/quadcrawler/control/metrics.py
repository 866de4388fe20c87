"""Metrics of closed-loop runs: attitude and height errors, cylinders, margins.

:func:`control_metrics` sets the controlled run beside the passive one.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..machine import Machine, machine_hydraulics
from ..scenario import Scenario
from .closed_loop import ControlConfig
from .run_record import LIMIT_TOL_M, ControlRun

__all__ = ["control_metrics"]


# ---------------------------------------------------------------------------
# Metrics


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def _valid_interval(t: np.ndarray, ok: np.ndarray) -> dict[str, Any]:
    """Over which rows a quantity was computed: ``valid_rows``, ``rows``, ``from_t_s``,
    ``to_t_s`` (None when no row is valid)."""
    idx = np.flatnonzero(ok)
    return {"valid_rows": int(idx.size), "rows": int(ok.size),
            "from_t_s": float(t[idx[0]]) if idx.size else None,
            "to_t_s": float(t[idx[-1]]) if idx.size else None}


def margin_metrics(t: np.ndarray, margin: np.ndarray, name: str, scale: float = 1.0
                   ) -> dict[str, Any]:
    """``min_<name>``, ``min_<name>_t_s`` and ``<name>_valid``: the smallest of the rows
    where the margin was computed (NaN rows, e.g. the estimate initialising, left out),
    its time, and over which rows it holds (:func:`_valid_interval`); ``scale`` converts
    the unit (None throughout when no row is valid)."""
    ok = np.isfinite(margin)
    unit = name.rsplit("_", 1)[-1]
    base = name[: -len(unit) - 1]
    if not ok.any():
        return {f"min_{name}": None, f"min_{base}_t_s": None,
                f"{base}_valid": _valid_interval(t, ok)}
    k = int(np.argmin(np.where(ok, margin, np.inf)))
    return {f"min_{name}": float(margin[k] * scale), f"min_{base}_t_s": float(t[k]),
            f"{base}_valid": _valid_interval(t, ok)}


RELIEF_FLOW_SHARE = 1e-3
"""A relief passing more than this share of the pump's flow counts as open."""


def pressure_metrics(run: ControlRun, machine: Machine, dt: float) -> dict[str, Any]:
    """``max_pressure_bar`` and ``time_at_relief_s`` (None without the pressure model)."""
    if run.p_cap is None or run.p_rod is None or run.relief_flow is None:
        return {"max_pressure_bar": None, "time_at_relief_s": None}
    hyd = machine_hydraulics(machine)
    at_relief = np.any(run.relief_flow > RELIEF_FLOW_SHARE * hyd.pump_flow, axis=1)
    return {
        "max_pressure_bar": float(max(np.max(run.p_cap), np.max(run.p_rod)) / 1e5),
        "time_at_relief_s": float(np.count_nonzero(at_relief) * dt),
    }


def run_metrics(run: ControlRun, machine: Machine) -> dict[str, Any]:
    """Roll/pitch/height statistics of one run (the keys of docs/control.md)."""
    tr = run.trajectory
    rpy = np.degrees(tr.rpy)
    hyd = machine_hydraulics(machine)
    stroke_full = hyd.length_max - hyd.length_min
    at_stroke = (run.stroke <= LIMIT_TOL_M) | (run.stroke >= stroke_full - LIMIT_TOL_M)
    at_joint = (tr.alpha <= machine.alpha_lower + 1e-6) | (tr.alpha >= machine.alpha_upper - 1e-6)
    at_limit = np.any(at_stroke | at_joint, axis=1)
    flow_sat = (np.any(np.abs(run.flow) >= 0.99 * hyd.max_flow, axis=1)
                | (np.sum(np.abs(run.flow), axis=1) >= 0.99 * hyd.pump_flow))
    dt = float(tr.t[1] - tr.t[0]) if tr.t.size > 1 else 0.0
    # the height error only where the controller had a reference (not while the
    # estimate initialises); the margins only where they were computed
    h_ok = np.isfinite(run.height_ref)
    h_err = (run.height - run.height_ref)[h_ok]
    roll = (np.full(tr.t.size, np.nan) if run.roll_over_margin is None
            else run.roll_over_margin)
    return pressure_metrics(run, machine, dt) | {
        "roll_rms_deg": _rms(rpy[:, 0]),
        "roll_max_deg": float(np.max(np.abs(rpy[:, 0]))),
        "pitch_rms_deg": _rms(rpy[:, 1]),
        "pitch_max_deg": float(np.max(np.abs(rpy[:, 1]))),
        "height_rms_m": _rms(h_err) if h_err.size else None,
        "height_ref_valid": _valid_interval(tr.t, h_ok),
        "time_at_limits_s": float(np.count_nonzero(at_limit) * dt),
        "time_at_flow_limits_s": float(np.count_nonzero(flow_sat) * dt),
        "stability_support": run.support,
    } | margin_metrics(tr.t, run.static_margin, "stability_margin_m") | margin_metrics(
        tr.t, roll, "roll_over_margin_deg", 180.0 / np.pi) | {
        "max_abs_contact_gap_m": float(np.max(np.abs(tr.gap))),
        "max_residual_m_s": float(np.max(tr.residual)),
        "stroke_range_m": [float(run.stroke.min()), float(run.stroke.max())],
        "max_flow_lpm": float(np.max(np.abs(run.flow)) / 1.6666666666666667e-05),
        "max_total_flow_lpm": float(np.max(np.sum(np.abs(run.flow), axis=1))
                                    / 1.6666666666666667e-05),
        "final_position_m": tr.position_a[-1].tolist(),
    }


def true_yaw_rate(run: ControlRun) -> np.ndarray:
    """ZYX heading rate of the platform (rad/s) from the true twist, per row."""
    tr = run.trajectory
    roll, pitch = tr.rpy[:, 0], tr.rpy[:, 1]
    w = tr.twist_b[:, 3:]
    return (np.sin(roll) * w[:, 1] + np.cos(roll) * w[:, 2]) / np.cos(pitch)


def estimator_metrics(run: ControlRun) -> dict[str, Any]:
    """The estimator scored against the truth, and the operator's yaw rate against it.

    Over the rows after the estimator's warm-up: roll and pitch error RMS and
    max (deg), the fraction of (roll, pitch) NEES inside the two-sided 95 %
    chi-square band of 2 dof; ``yaw_rate_error_rms_deg_s`` the operator's yaw
    rate minus the true one over the whole run (and over the turn alone, the
    rows where the operator asks for one, ``..._turn_...``; None without a turn).
    """
    from .estimator_check import NEES_BAND_2DOF

    e = run.estimate
    if e is None:
        return {}
    tr = run.trajectory
    ok = e.ready
    d = np.column_stack([e.roll - tr.rpy[:, 0], e.pitch - tr.rpy[:, 1]])[ok]
    cov = e.covariance[ok]
    nees = np.einsum("ni,nij,nj->n", d, np.linalg.inv(cov), d)
    lo, hi = NEES_BAND_2DOF
    err = np.degrees(run.yaw_rate_ref - true_yaw_rate(run))
    turn = np.abs(run.yaw_rate_ref) > 1e-6
    return {
        "estimator_roll_error_rms_deg": _rms(np.degrees(d[:, 0])),
        "estimator_pitch_error_rms_deg": _rms(np.degrees(d[:, 1])),
        "estimator_roll_error_max_deg": float(np.max(np.abs(np.degrees(d[:, 0])))),
        "estimator_pitch_error_max_deg": float(np.max(np.abs(np.degrees(d[:, 1])))),
        "estimator_nees_in_band": float(np.mean((nees >= lo) & (nees <= hi))),
        "estimator_nees_mean": float(np.mean(nees)),
        "yaw_rate_error_rms_deg_s": _rms(err),
        "yaw_rate_error_rms_turn_deg_s": _rms(err[turn]) if turn.any() else None,
        "yaw_total_deg": float(np.degrees(np.trapezoid(true_yaw_rate(run), tr.t))),
    }


def control_metrics(controlled: ControlRun, passive: ControlRun, scenario: Scenario,
                    config: ControlConfig) -> dict[str, Any]:
    """``metrics.json``: the controlled machine's keys, the passive ones under ``passive``."""
    m = scenario.machine
    out: dict[str, Any] = {
        "scenario": scenario.name,
        "machine": m.name,
        "engine": controlled.trajectory.engine,
        "duration_s": float(controlled.trajectory.t[-1]),
        "control_rate_hz": config.settings.rate_hz,
        "qp_solver": config.settings.solver,
    }
    out.update(run_metrics(controlled, m))
    st = controlled.step_time_us
    out["controller_step_median_us"] = float(np.median(st)) if st.size else None
    out["controller_step_p99_us"] = float(np.percentile(st, 99)) if st.size else None
    out["controller_step_max_us"] = float(np.max(st)) if st.size else None
    # the first call pays the process's first dispatch of the compiled step (1.7 ms on the
    # 2-core development machine against 0.5 ms for the slowest later one)
    out["controller_step_max_after_first_us"] = float(np.max(st[1:])) if st.size > 1 else None
    out.update(estimator_metrics(controlled))
    out["safe_state_events"] = len(controlled.safe_events)
    out["safe_state_log"] = [{"t_s": e.t, "reason": e.reason} for e in controlled.safe_events]
    out["qp_status_counts"] = dict(controlled.status_counts)
    out["max_bound_violation_rad_s"] = float(max(
        np.max(controlled.alpha_rate_cmd - controlled.upper),
        np.max(controlled.lower - controlled.alpha_rate_cmd), 0.0))
    out["max_pump_bound_excess_lpm"] = float(max(np.max(controlled.pump_excess), 0.0)
                                             / 1.6666666666666667e-05)
    out["margin_threshold_m"] = m.margin_threshold
    out["interlock_events"] = [
        {"t_s": e.t, "margin_m": e.margin_m, "action": e.action, "cause": e.cause,
         "roll_over_margin_deg": float(np.degrees(e.roll_over_margin_rad))}
        for e in controlled.events
    ]
    out["fault_events"] = [e.as_dict() for e in controlled.fault_events]
    out["passive"] = run_metrics(passive, m)
    out["wall_time_s"] = controlled.wall_time_s + passive.wall_time_s
    return out
