"""One case of a sweep run on a worker (its scenario is built by
:func:`~quadcrawler.sweep.spec.case_scenario`, re-exported here).
"""

from __future__ import annotations

import math
import tempfile
import time
import traceback
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from .spec import GAIN_PARAMETERS, METRIC_COLUMNS, Case, CaseBase, case_scenario

__all__ = ["case_scenario", "run_case"]


# --------------------------------------------------------------------------- one case


def _simulate(scenario, engine: str):
    """Run one scenario on one engine (a seam the tests replace)."""
    from ..engines.factory import simulate_engine

    return simulate_engine(engine, scenario)


def min_static_margin(scenario, trajectory, stride: int) -> tuple[float, float]:
    """Smallest static stability margin over a subsample of the trajectory's rows.

    Parameters
    ----------
    scenario : Scenario
        Machine, terrain and outriggers of the run.
    trajectory : Trajectory
    stride : int
        Rows between samples; the last row is always sampled.

    Returns
    -------
    margin : float, m
        :func:`quadcrawler.stability.stability_margins` static margin, the
        minimum over the sampled rows (<= 0: the centre of gravity left the
        support polygon, the case "rolls over").
    t : float, s
        When it was met.
    """
    from ..stability.fast import stability_margins
    from ..state import State

    n = trajectory.t.size
    rows = sorted(set(range(0, n, stride)) | {n - 1})
    best, when = math.inf, 0.0
    for k in rows:
        state = State(trajectory.position_a[k], trajectory.R_ab[k], trajectory.alpha[k],
                      outrigger=scenario.initial_outrigger)
        m = stability_margins(scenario.machine, state, scenario.terrain).static_margin_m
        if m < best:
            best, when = m, float(trajectory.t[k])
    return float(best), when


def run_case(base: CaseBase, case: Case) -> dict[str, Any]:
    """Run one case and return its record; never raises for a failing case.

    Returns
    -------
    dict
        ``case_id``, ``params``, ``status`` (``"ok"`` or ``"failed"``),
        ``error`` (None or ``"Type: message"``), ``row`` (the table's metric
        columns), ``metrics`` (the run's metrics without wall times),
        ``timing`` (wall times, s), ``trajectory_csv`` (str or None).
    """
    start = time.perf_counter()
    record: dict[str, Any] = {"case_id": case.case_id, "params": case.params, "status": "ok",
                              "error": None, "row": dict.fromkeys(n for n, _ in METRIC_COLUMNS),
                              "metrics": None, "timing": {}, "trajectory_csv": None}
    try:
        engine = case.params.get("engine", base.engine)
        scenario = case_scenario(base, case.params)
        if "fault" in case.params or any(k in case.params for k in GAIN_PARAMETERS):
            _run_fault_case(base, case, scenario, engine, record)
            record["timing"]["case_time_s"] = time.perf_counter() - start
            return record
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = _simulate(scenario, engine)
        margin, t_margin = min_static_margin(scenario, result.trajectory, base.margin_stride)
        metrics = result.metrics()
        timing = {"wall_time_s": metrics.pop("wall_time_s", None),
                  "realtime_factor": metrics.pop("realtime_factor", None)}
        texts = sorted({str(w.message) for w in caught})
        metrics.update({"min_static_margin_m": margin, "min_static_margin_t_s": t_margin,
                        "rolled_over": margin <= 0.0, "warnings": texts,
                        "case_id": case.case_id, "params": case.params})
        fp, fr = metrics["final_position_m"], metrics["final_rpy_deg"]
        record["row"] = {
            "max_abs_roll_deg": metrics["max_abs_roll_deg"],
            "max_abs_pitch_deg": metrics["max_abs_pitch_deg"],
            "max_residual_m_s": metrics["max_residual_m_s"],
            "max_abs_contact_gap_m": metrics["max_abs_contact_gap_m"],
            "final_x_m": fp[0], "final_y_m": fp[1], "final_z_m": fp[2],
            "final_roll_deg": fr[0], "final_pitch_deg": fr[1], "final_yaw_deg": fr[2],
            "joint_limit_events": len(metrics["joint_limit_events"]),
            "time_at_joint_limits_s": metrics["time_at_joint_limits_s"],
            "max_alpha_correction_deg": metrics["max_alpha_correction_deg"],
            "min_static_margin_m": margin,
            "min_static_margin_t_s": t_margin,
            "rolled_over": bool(margin <= 0.0),
            "warnings": len(texts),
        }
        record["metrics"] = metrics
        record["timing"] = timing
        if base.trajectory:
            with tempfile.TemporaryDirectory() as tmp:
                result.trajectory.write_csv(Path(tmp) / "trajectory.csv")
                record["trajectory_csv"] = (Path(tmp) / "trajectory.csv").read_text()
    except Exception as exc:  # a failing case is recorded, it does not stop the sweep
        record["status"] = "failed"
        record["error"] = error_text(exc)
        record["traceback"] = traceback.format_exc()
        record["metrics"] = None
        record["row"] = dict.fromkeys(n for n, _ in METRIC_COLUMNS)
    record["timing"]["case_time_s"] = time.perf_counter() - start
    return record


def _control(scenario, engine: str, faults: tuple, hydraulics: str | None = None):
    """One closed-loop run with the fault monitor (a seam the tests may replace);
    ``hydraulics`` the cylinder model (None:
    :func:`~quadcrawler.control.closed_loop.run_closed_loop`'s choice)."""
    from ..control.closed_loop import run_closed_loop

    return run_closed_loop(scenario, engine, faults=faults, monitor=True, hydraulics=hydraulics)


def _run_fault_case(base: CaseBase, case: Case, scenario, engine: str,
                    record: dict[str, Any]) -> None:
    """A fault-campaign case: the posture controller, the fault, the monitor; fills ``record``."""
    from ..control.faults.injection import FaultInjector
    from ..control.faults.outcome import fault_outcome
    from ..control.faults.spec import HYDRAULIC_FAULTS
    from ..control.metrics import run_metrics

    name = case.params.get("fault", "none")
    fault = next((f for f in base.faults if f.name == name), None)
    faults = (fault,) if fault is not None else ()
    # a campaign of physical faults runs every case, its baseline too, on the pressure model
    hydraulic = any(isinstance(f, HYDRAULIC_FAULTS) for f in base.faults)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = _control(scenario, engine, faults, "pressure" if hydraulic else None)
    ground = FaultInjector(faults).plant_terrain(scenario.terrain)
    outcome = fault_outcome(fault, run, scenario, ground, base.margin_stride)
    metrics = run_metrics(run, scenario.machine)
    texts = sorted({str(w.message) for w in caught})
    metrics.update(outcome)
    metrics.update({"engine": engine, "qp_status_counts": dict(run.status_counts),
                    "interlock_events": [{"t_s": e.t, "margin_m": e.margin_m,
                                          "action": e.action} for e in run.events],
                    "warnings": texts, "case_id": case.case_id, "params": case.params})
    tr = run.trajectory
    fp = tr.position_a[-1]
    fr = np.degrees(tr.rpy[-1])
    margin = outcome["min_contact_margin_m"]
    record["row"] = {
        "max_abs_roll_deg": metrics["roll_max_deg"],
        "max_abs_pitch_deg": metrics["pitch_max_deg"],
        "max_residual_m_s": metrics["max_residual_m_s"],
        "max_abs_contact_gap_m": metrics["max_abs_contact_gap_m"],
        "final_x_m": float(fp[0]), "final_y_m": float(fp[1]), "final_z_m": float(fp[2]),
        "final_roll_deg": float(fr[0]), "final_pitch_deg": float(fr[1]),
        "final_yaw_deg": float(fr[2]),
        "joint_limit_events": None,
        "time_at_joint_limits_s": metrics["time_at_limits_s"],
        "max_alpha_correction_deg": None,
        "min_static_margin_m": margin if math.isfinite(margin) else None,
        "min_static_margin_t_s": outcome["min_contact_margin_t_s"],
        "rolled_over": bool(not margin > 0.0),
        "warnings": len(texts),
        "fault_kind": outcome["fault_kind"],
        "upright": outcome["upright"],
        "margin_above_zero": outcome["margin_above_zero"],
        "detected": outcome["detected"],
        "detection_delay_s": outcome["detection_delay_s"],
        "false_alarms": outcome["false_alarms"],
        "secondary_detections": outcome["secondary_detections"],
        "n_fault_events": len(outcome["fault_events"]),
    }
    record["metrics"] = metrics
    record["timing"] = {"wall_time_s": run.wall_time_s}
    if base.trajectory:
        with tempfile.TemporaryDirectory() as tmp:
            run.write_csv(Path(tmp) / "trajectory.csv")
            record["trajectory_csv"] = (Path(tmp) / "trajectory.csv").read_text()


def error_text(exc: BaseException) -> str:
    text = " ".join(f"{type(exc).__name__}: {exc}".splitlines())
    return text if len(text) <= 500 else text[:497] + "..."
