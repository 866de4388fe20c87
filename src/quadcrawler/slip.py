"""Forward models that account for slip (options next to the paper's least squares).

The paper's forward model (the default, ``"least-squares"``) takes the
platform twist that meets the twelve no-slip equations best in the plain
least-squares sense. Where the inputs need slip, that is a statement about
*where* the slip goes. Read as mechanics, a weighted least-squares solution
is the quasi-static balance of linear creep forces: if each crawler resists
a slip velocity e with a force -K e (K a positive diagonal stiffness in its
contact frame), the twist that balances those forces (no net force or moment
on the machine) minimises sum_i e_i^T K_i e_i. The options:

* ``"least-squares"``: K the same for every crawler and direction (the paper).
* ``"load-weighted"``: K_i proportional to crawler i's normal load N_i (the
  friction a patch can carry grows with its load), the same in all
  directions.
* ``"slip"``: a creep model with two identifiable parameters, fitted to a
  multibody or logged trajectory by ``quadcrawler identify``:
  the track's ground speed is ``(1 - slip_ratio) r beta_dot`` (longitudinal
  slip ratio), and lateral creep is ``lateral_ratio`` times as stiff as
  longitudinal creep (a track resists side slip differently from slip along
  it); both weighted by load. The normal (z_C) rows keep a heavy weight
  (:data:`CONTACT_WEIGHT`): crawlers stay on the ground.

Normal loads (:func:`contact_loads`) come from the static balance of the
machine's weight on its four contact patches. Four contacts are statically
indeterminate; the assumption made here is an elastic foundation of equal
stiffness under each patch with a rigid machine, which gives the loads that
vary linearly with patch position (the minimum-norm solution of the three
balance equations). A patch whose load would be negative lifts off (load 0)
and the others are solved again.
"""

from __future__ import annotations

import numpy as np

from .constants import GRAVITY
from .kinematics import center_of_gravity_b, constraint_jacobians, contact_planes
from .machine import Machine
from .model import TwistSolution, finite_array, lstsq_min_norm, solution_status
from .scenario import FORWARD_MODELS, ForwardModel  # re-exported: the scenario's [model] record
from .state import State
from .terrain import Terrain

__all__ = [
    "CONTACT_WEIGHT",
    "FORWARD_MODELS",
    "GRAVITY",
    "ForwardModel",
    "contact_loads",
    "forward_twist_model",
    "row_weights",
]

CONTACT_WEIGHT = 100.0
"""Weight of the normal (z_C) rows in the ``"slip"`` model, relative to longitudinal."""


def contact_loads(machine: Machine, state: State, terrain: Terrain | None = None) -> np.ndarray:
    """Normal loads of the four crawlers from the static balance of the weight, N.

    See the module notes for the assumption (equal-stiffness elastic
    foundation: minimum-norm loads; patches with negative load lift off).

    Returns
    -------
    ndarray, shape (4,), N, leg order; they sum to the machine's weight.
    """
    s_a, _, normals = contact_planes(machine, state, terrain)
    patches = s_a - machine.sprocket_radii[:, None] * normals
    cog = state.position_a + state.R_ab @ center_of_gravity_b(
        machine, state.alpha, state.outrigger)
    rel = patches[:, :2] - cog[:2]
    weight = machine.total_mass * GRAVITY
    active = np.ones(4, dtype=bool)
    loads = np.zeros(4)
    for _ in range(4):
        A = np.vstack([np.ones(4), rel[:, 0], rel[:, 1]])[:, active]
        sol = np.linalg.lstsq(A, [weight, 0.0, 0.0], rcond=None)[0]
        loads[:] = 0.0
        loads[active] = sol
        if np.all(loads >= 0.0):
            break
        active &= loads > 0.0
    return np.maximum(loads, 0.0)


def row_weights(model: ForwardModel, loads: np.ndarray) -> np.ndarray:
    """Weights of the twelve no-slip rows (x_C, y_C, z_C per leg), shape (12,)."""
    if model.kind == "least-squares":
        return np.ones(12)
    mean = float(np.mean(loads))
    w = loads / mean if mean > 0.0 else np.ones(4)
    if model.kind == "load-weighted":
        return np.repeat(w, 3)
    per_row = np.array([1.0, model.lateral_ratio, CONTACT_WEIGHT])
    return (w[:, None] * per_row[None, :]).ravel()


def forward_twist_model(
    machine: Machine,
    state: State,
    q_dot: np.ndarray,
    model: ForwardModel,
    terrain: Terrain | None = None,
) -> TwistSolution:
    """Platform twist for given rates under a forward model (reference implementation).

    The weighted minimum-norm least-squares solution of
    ``L X_dot = -J* q_dot`` with the row weights of :func:`row_weights`
    (and, for ``"slip"``, the sprocket column scaled by ``1 - slip_ratio``).
    The reported residual is the unweighted no-slip residual with the
    nominal sprocket rates (the slip the answer implies).
    """
    q_dot = finite_array("q_dot", q_dot, (8,))
    jac = constraint_jacobians(machine, state, terrain)
    if model.kind == "least-squares":
        loads = np.ones(4)
    else:
        loads = contact_loads(machine, state, terrain)
    sq = np.sqrt(row_weights(model, loads))
    J = jac.J_star.copy()
    if model.kind == "slip":
        J[:, 1::2] *= 1.0 - model.slip_ratio
    twist, rank, cond = lstsq_min_norm(sq[:, None] * jac.L, -sq * (J @ q_dot))
    residual = jac.L @ twist + jac.J_star @ q_dot
    status, flags = solution_status(machine, state, jac, rank, 6, cond)
    return TwistSolution(residual, float(np.linalg.norm(residual)), rank, cond, status, flags,
                         twist)
