"""The verification's scenarios: the paper's leg motions at one constant sprocket speed.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..scenario import Scenario, scenario_from_dict

__all__ = ["CONSTANT_SPROCKET_RATE", "CREEP_GRADE_DEG", "CREEP_LIMIT", "FRICTION_CONTACT",
           "constant_sprocket_scenario", "creep_speed"]

CONSTANT_SPROCKET_RATE = 0.1
"""rad/s: the sprocket rate of the constant-speed cases (0.03 m/s at r = 0.3 m)."""

FRICTION_CONTACT = {"contact_model": "friction"}
"""Comparison variant: MuJoCo's soft Coulomb friction on the track boxes (the
plant's contact before the shear law)."""

CREEP_GRADE_DEG = 5.74
"""deg: the slope on which creep is measured (tan = 0.1: a tangential load of
10 % of the normal load)."""

CREEP_LIMIT = 0.5e-3
"""m/s: the largest creep speed allowed under that load."""


def constant_sprocket_scenario(base: Scenario, rate: float = CONSTANT_SPROCKET_RATE) -> Scenario:
    """The same leg motions as ``base`` with all sprockets at one constant rate.

    Parameters
    ----------
    base : Scenario
        A scenario (its machine, initial pose, timing and joint rates are kept).
    rate : float, rad/s
        Sprocket rate of all four tracks, from t = 0 (the forward speed
        r * rate an operator would set).
    """
    inp = base.inputs
    data = {
        "name": f"{base.name}_constant_speed",
        "description": f"{base.name} leg motions, all sprockets at {rate:g} rad/s",
        "machine": base.machine.source if base.machine.source != "<dict>" else "default",
        "duration": base.duration,
        "dt": base.dt,
        "initial": {
            "alpha_deg": np.degrees(base.initial_alpha).tolist(),
            "rpy_deg": np.degrees(base.initial_rpy).tolist(),
            "position": base.initial_xy.tolist(),
            "outrigger": base.initial_outrigger.tolist(),
        },
        "terrain": {"kind": "flat", "height": float(getattr(base.terrain, "height_m", 0.0))},
        "inputs": {
            "time": inp.time.tolist(),
            "alpha_rate_deg_s": np.degrees(inp.alpha_rate).tolist(),
            "sprocket_rate": [[rate] * 4 for _ in inp.time],
        },
    }
    return scenario_from_dict(data)


def creep_speed(settings: Any = None, grade_deg: float = CREEP_GRADE_DEG,
                duration: float = 2.0) -> float:
    """Creep speed (m/s) of the default machine standing on a slope, tracks stopped.

    On ``grade_deg`` (default tan = 0.1: a downhill load of 10 % of the normal
    load) the plant settles, then stands for ``duration``; the creep speed is
    the platform's horizontal travel over the last second, per second.

    Parameters
    ----------
    settings : PlantSettings, optional
    grade_deg : float, deg
    duration : float, s
    """
    from ..engines.mujoco import simulate_mujoco

    zero = [0.0, 0.0, 0.0, 0.0]
    sc = scenario_from_dict({
        "name": "creep", "duration": duration, "dt": 0.002,
        "initial": {"alpha_deg": [50.0] * 4},
        "terrain": {"kind": "slope", "grade_deg": grade_deg},
        "inputs": {"time": [0.0, duration], "alpha_rate_deg_s": [zero, zero],
                   "sprocket_rate": [zero, zero]},
    })
    tr = simulate_mujoco(sc, settings=settings).trajectory
    i1 = int(np.searchsorted(tr.t, tr.t[-1] - 1.0))
    travel = np.linalg.norm(tr.position_a[-1, :2] - tr.position_a[i1, :2])
    return float(travel / (tr.t[-1] - tr.t[i1]))
