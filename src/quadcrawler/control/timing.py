"""Timing of the controller step (for ``quadcrawler bench``).
"""

from __future__ import annotations

import time as _time

import numpy as np

from ..rotations import roll_pitch
from .closed_loop import height_above_terrain
from .controller import (
    Controller,
    ControllerSettings,
    Reference,
)
from .estimator import estimate_from

__all__ = ["controller_step_timing"]


# ---------------------------------------------------------------------------
# Benchmark


def controller_step_timing(repeat: int = 2000, *, solver: str = "daqp") -> dict[str, float]:
    """Wall time of one controller step on the shipped ``slope`` scenario, us.

    The machine starts settled (tilted) on the 6 deg slope; each timed step
    is a full :meth:`Controller.step` (filters, stability margin, QP build
    and solve, sprocket rates) at a slightly varied estimate. (The course
    metrics give median, p99 and max over a whole closed-loop run.)

    Returns
    -------
    dict
        ``median_us``, ``p99_us``, ``mean_us``, ``steps``, ``solver``.
    """
    from ..contact import initial_state
    from ..scenario import load_scenario

    sc = load_scenario("slope")
    st0 = initial_state(sc)
    ctrl = Controller(sc.machine, ControllerSettings(solver=solver))
    rng = np.random.default_rng(0)
    h0 = height_above_terrain(sc, st0)
    ref = Reference(height=h0, forward_speed=0.2)
    roll, pitch = roll_pitch(st0.R_ab)
    n = sc.terrain.normal(st0.position_a[:2])
    metas = [estimate_from(0.01 * k, roll, pitch, h0 * n[2],
                           st0.alpha + np.radians(rng.uniform(-2.0, 2.0, 4)),
                           support_normal_h=n) for k in range(16)]
    for meas in metas:  # warm up
        ctrl.step(meas, ref)
    times = np.empty(repeat)
    for k in range(repeat):
        meas = metas[k % len(metas)]
        t0 = _time.perf_counter()
        ctrl.step(meas, ref)
        times[k] = (_time.perf_counter() - t0) * 1e6
    return {"median_us": float(np.median(times)), "p99_us": float(np.percentile(times, 99)),
            "mean_us": float(np.mean(times)), "steps": int(repeat), "solver": solver}
