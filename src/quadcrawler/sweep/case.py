"""One case of a sweep: its machine, terrain and scenario, and its run on a worker.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tempfile
import time
import traceback
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from .._validate import Table
from ..errors import InputError
from .spec import GAIN_PARAMETERS, METRIC_COLUMNS, Case, CaseBase

__all__ = ["run_case"]


# --------------------------------------------------------------------------- one case


def _case_machine_dict(base: CaseBase, params: dict[str, Any]) -> dict[str, Any]:
    mdict = copy.deepcopy(base.machine_dict)
    legs = mdict.get("leg") if isinstance(mdict.get("leg"), list) else []
    legs = [leg for leg in legs if isinstance(leg, dict)]
    for key, value in params.items():
        if key in ("link_length", "outrigger"):
            for leg in legs:
                leg[key] = value
        elif key == "track_width":
            for i, leg in enumerate(legs):
                hip = leg.get("hip")
                if isinstance(hip, list) and len(hip) == 3:
                    leg["hip"] = [hip[0], 0.5 * value * (1 if i % 2 == 0 else -1), hip[2]]
        elif key == "hip_height":
            for leg in legs:
                hip = leg.get("hip")
                if isinstance(hip, list) and len(hip) == 3:
                    leg["hip"] = [hip[0], hip[1], value]
        elif key == "mass":
            plat = mdict.setdefault("platform", {})
            old = plat.get("mass")
            if "inertia" in plat and isinstance(old, int | float) and old > 0:
                ratio = value / old
                inertia = plat["inertia"]
                if isinstance(inertia, list):
                    plat["inertia"] = [
                        [x * ratio for x in r] if isinstance(r, list) else r * ratio
                        for r in inertia
                    ]
            plat["mass"] = value
        elif key == "payload":
            payload = mdict.setdefault("payload", {})
            if isinstance(payload, dict):
                payload["mass"] = value
    return mdict


def _case_terrain(base: CaseBase, params: dict[str, Any]):
    """The case's terrain: the base one, or the rough field rebuilt with its seed/amplitude."""
    keys = [k for k in ("terrain_seed", "terrain_amplitude") if k in params]
    if not keys:
        return base.scenario.terrain
    ter = dict(base.terrain_table)
    if ter.get("kind") != "rough":
        raise InputError(f"'{keys[0]}' needs a scenario with a rough terrain "
                         "([terrain] kind = \"rough\")", file=base.scenario_file,
                         key="terrain.kind", value=ter.get("kind", "flat"))
    if "terrain_seed" in params:
        ter["seed"] = params["terrain_seed"]
    if "terrain_amplitude" in params:
        ter["amplitude"] = params["terrain_amplitude"]
    from ..terrain import terrain_from_table

    return terrain_from_table(Table(ter, base.scenario_file, "terrain"),
                              Path(base.scenario_file).parent)


def case_scenario(base: CaseBase, params: dict[str, Any], *, build_terrain: bool = True):
    """The case's validated scenario: the base one with the case's machine, terrain, outriggers.

    With ``build_terrain`` False, only the case's machine (for validation).
    Reads no file, so a worker needs none of the sweep's files.
    """
    from ..machine import machine_from_dict

    machine = machine_from_dict(_case_machine_dict(base, params), file=base.machine_file)
    if not build_terrain:
        return machine
    outrigger = base.scenario.initial_outrigger
    if "outrigger" in params:
        outrigger = np.full(4, float(params["outrigger"]))
    alpha = base.scenario.initial_alpha
    for i, leg in enumerate(machine.legs):
        lo, hi = leg.alpha_limits
        if not lo <= alpha[i] <= hi:
            raise InputError(f"outside leg {i + 1}'s alpha_limits_deg [{math.degrees(lo):g}, "
                             f"{math.degrees(hi):g}] of machine '{machine.name}'",
                             file=base.scenario_file, key=f"initial.alpha_deg[{i}]",
                             value=float(math.degrees(alpha[i])))
        lo, hi = leg.outrigger_limits
        if not lo <= outrigger[i] <= hi:
            raise InputError(f"outside leg {i + 1}'s outrigger_limits [{lo:g}, {hi:g}]",
                             file=base.scenario_file, key=f"initial.outrigger[{i}]",
                             value=float(outrigger[i]))
    scenario = dataclasses.replace(base.scenario, machine=machine,
                                   terrain=_case_terrain(base, params),
                                   initial_outrigger=outrigger)
    gains = {k: float(params[k]) for k in GAIN_PARAMETERS if k in params}
    if gains:
        control = dict(getattr(base.scenario, "control", None) or {})
        control.update(gains)
        scenario = dataclasses.replace(scenario, control=control)
    return scenario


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
    ``hydraulics`` the cylinder model (None: :func:`run_closed_loop`'s choice)."""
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
