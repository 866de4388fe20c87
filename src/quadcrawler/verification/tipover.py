"""Tip-over angles measured on the MuJoCo plant, against the stability module's prediction.

The ground under the default machine is tilted step by step in each
direction (forward, backward, left, right: nose down, nose up, left side
down, right side down) by turning gravity in the plant, which is the same
thing; at each tilt the machine stands for a while with its servos holding
the joint angles and its tracks stopped, and a tilt counts as *tipped* when
the crawlers on the uphill side carry less than :data:`LIFTOFF_FRACTION` of
the machine's weight (they lift off). The tip-over angle is found by
bisection to :data:`RESOLUTION_DEG`.

The plant's crawlers pivot freely about their axles (passive pitch and roll
hinges, docs/conventions.md section 1), so the ground's reaction on each crawler passes
through its axle: the machine tips about the line through the downhill
sprocket centres, and the prediction to compare with is
:func:`quadcrawler.stability.tipover_angles` with ``support="axle"``. The
rigid-crawler prediction (``support="patch"``, the patch rectangles) is
shown beside it; it applies where the passive joints are locked or at their
stops. The plant's crawler is a box centred on its axle (half height r), so with
a free roll hinge it rolls onto its own edge once the reaction through the axle
leans more than atan(W / 2r) = 33.7 deg (default machine) from the patch normal:
that, not the machine's 43 deg about its axle line, limits the lateral tilt, and
the ``"axle"`` prediction caps the angles accordingly. Friction is raised to
:data:`VALIDATION_FRICTION` so that the machine tips before it slides (with
friction 0.8 it would slide sideways from 38.7 deg).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..machine import Machine
from ..stability.measures import tilted_gravity, tipover_angles
from ..stability.support import DIRECTIONS

__all__ = ["LIFTOFF_FRACTION", "TipoverValidation", "plant_tipover_angles", "validate_tipover"]

LIFTOFF_FRACTION = 0.001
"""Uphill crawlers' share of the weight below which the machine counts as tipped."""

RESOLUTION_DEG = 0.02
"""Bisection resolution, deg."""

VALIDATION_FRICTION = 3.0
"""Track-ground friction of the tilt test (the machine must tip before it slides)."""

SETTLE_S = 1.5
"""How long the machine stands at each tilt before the loads are read, s."""

_UPHILL = {"forward": (2, 3), "backward": (0, 1), "left": (1, 3), "right": (0, 2)}


@dataclass(frozen=True)
class TipoverValidation:
    """Measured and predicted tip-over angles, deg, per direction."""

    measured_deg: dict[str, float]
    predicted_axle_deg: dict[str, float]
    predicted_patch_deg: dict[str, float]
    alpha_deg: float
    friction: float

    @property
    def errors_deg(self) -> dict[str, float]:
        """Measured minus predicted (axle support), deg."""
        return {d: self.measured_deg[d] - self.predicted_axle_deg[d] for d in DIRECTIONS}

    @property
    def agrees(self) -> bool:
        """Within 1 deg in every direction."""
        return all(abs(e) <= 1.0 for e in self.errors_deg.values())

    def as_dict(self) -> dict[str, Any]:
        return {
            "measured_deg": self.measured_deg,
            "predicted_axle_deg": self.predicted_axle_deg,
            "predicted_patch_deg": self.predicted_patch_deg,
            "errors_deg": self.errors_deg,
            "agrees_within_1_deg": self.agrees,
            "alpha_deg": self.alpha_deg,
            "friction": self.friction,
            "liftoff_fraction": LIFTOFF_FRACTION,
            "resolution_deg": RESOLUTION_DEG,
        }


def _uphill_share(plant: Any, state: Any, gravity: np.ndarray, legs: tuple[int, int]) -> float:
    """Share of the weight carried by ``legs`` after standing SETTLE_S at ``gravity``."""
    import mujoco

    model = plant.model
    data = mujoco.MjData(model)
    model.opt.gravity[:] = gravity
    data.ctrl[:] = 0.0
    data.ctrl[plant.act_pos] = state.alpha
    for _ in range(int(round(SETTLE_S / model.opt.timestep))):
        mujoco.mj_step(model, data)
    geoms = {int(plant.track_geoms[i]) for i in legs}
    force = np.zeros(6)
    total = 0.0
    for k in range(data.ncon):
        c = data.contact[k]
        if int(c.geom1) in geoms or int(c.geom2) in geoms:
            mujoco.mj_contactForce(model, data, k, force)
            total += abs(force[0])
    return total / (plant.machine.total_mass * float(np.linalg.norm(gravity)))


def plant_tipover_angles(machine: Machine, alpha_deg: float = 60.0,
                         friction: float = VALIDATION_FRICTION) -> dict[str, float]:
    """Tip-over angle in each direction measured on the plant, deg."""
    from ..constants import GRAVITY
    from ..engines.mujoco.build import build_plant, rest_state
    from ..engines.mujoco.settings import PlantSettings

    state = rest_state(machine, np.radians([alpha_deg] * 4))
    plant = build_plant(machine, state, PlantSettings(friction=friction, contact_model="friction"))
    out = {}
    for direction in DIRECTIONS:
        legs = _UPHILL[direction]

        def tipped(tilt_deg: float, direction: str = direction, legs=legs) -> bool:
            g = GRAVITY * tilted_gravity(state.R_ab, direction, np.radians(tilt_deg))
            return _uphill_share(plant, state, g, legs) < LIFTOFF_FRACTION

        lo, hi = 0.0, 85.0
        while hi - lo > RESOLUTION_DEG:
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if tipped(mid) else (mid, hi)
        out[direction] = 0.5 * (lo + hi)
    return out


def validate_tipover(machine: Machine, alpha_deg: float = 60.0) -> TipoverValidation:
    """Measure on the plant and predict with the stability module, for the same stance."""
    from ..engines.mujoco.build import rest_state

    state = rest_state(machine, np.radians([alpha_deg] * 4))
    pred = {}
    for support in ("axle", "patch"):
        t = tipover_angles(machine, state, support=support)
        pred[support] = {d: float(np.degrees(getattr(t, d))) for d in DIRECTIONS}
    return TipoverValidation(plant_tipover_angles(machine, alpha_deg), pred["axle"],
                             pred["patch"], alpha_deg, VALIDATION_FRICTION)
