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

import time as _time
import warnings
from typing import Any

import numpy as np

from ... import _compiled, _params
from ..._progress import progress_bar
from ...contact import ALPHA_WEIGHT, initial_state
from ...scenario import Scenario
from ...trajectory import Trajectory
from ..result import (
    ContactWarning,
    JointLimitWarning,
    SimulationResult,
    alpha_correction_deg,
    limit_events,
)

__all__ = ["simulate"]

_CHUNK = 2000  # steps per compiled call (progress bar granularity)


START_GAP_TOL = 1e-3
"""Initial contact gap (m) above which a run warns that a crawler hangs in the air."""

LEG_FOLLOW_WARN_DEG = 0.5
"""Leg-angle correction (deg) by settling or contact correction above which a run warns."""

_CORRECTION_CODES = {"none": 0, "pose": 1, "pose_and_legs": 2}



def allocate_outputs(n: int) -> dict[str, np.ndarray]:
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
    """Arguments of ``run_steps`` (``quadcrawler._kernels``) after the state: flat arrays."""
    m, inp = scenario.machine, scenario.inputs
    tkind, tparams = scenario.terrain.kernel_params()
    code, slip_ratio, lateral_ratio, masses = _forward_model_args(scenario)
    ipar = np.array([1 if inp.sprocket == "coordinated" else 0, int(tkind),
                     _CORRECTION_CODES[scenario.correction], code], dtype=np.int64)
    fpar = np.array([ALPHA_WEIGHT, slip_ratio, lateral_ratio])
    return (
        _params.machine_params(m, scenario.initial_outrigger),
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
    masses = _params.mass_params(m)
    return fm.code, float(fm.slip_ratio), float(fm.lateral_ratio), masses


def _run_chunk(k0: int, k1: int, dt: float, st: list[np.ndarray], args: tuple, out: dict) -> None:
    p, R, alpha, beta = st
    _compiled.kernels().run_steps(
        k0, k1, dt, p, R, alpha, beta, *args, out["p"], out["R"], out["alpha"], out["beta"],
        out["twist"], out["ar"], out["br"], out["res"], out["gap"], out["cmd"],
    )


def _warm_up(scenario: Scenario) -> None:
    """Compile (or load from cache) the kernels for this argument types, untimed."""
    st0 = initial_state(scenario)
    st = [st0.position_a.copy(), st0.R_ab.copy(), st0.alpha.copy(), st0.beta.copy()]
    _run_chunk(0, 2, scenario.dt, st, _kernel_args(scenario), allocate_outputs(2))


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
    out = allocate_outputs(n)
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
                    bar = progress_bar("simulating", n)
            if bar is not None:
                bar.update(k1 - bar.n)
            k = k1
    finally:
        if bar is not None:
            bar.close()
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
    followed = alpha_correction_deg(traj)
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

