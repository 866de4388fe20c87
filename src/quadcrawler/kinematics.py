"""Position- and velocity-level kinematics of the legs (paper eqs. 1-13).

Reference implementation in plain NumPy: clear rather than fast. The
compiled kernels in :mod:`quadcrawler._kernels` must agree with it.

For leg i (docs/conventions.md section 1), with the joint angle alpha_i measured downward
from the horizontal in the leg's pointing direction,

    s_i = h_i + (d_i l_i cos alpha_i, sigma_i e_i, -l_i sin alpha_i)      in {B}
    J_alpha_i = d s_i / d alpha_i = (-d_i l_i sin alpha_i, 0, -l_i cos alpha_i)

and the no-slip condition at the sprocket centre, expressed in {C_i}, is

    C_R_B (v + w x s_i + J_alpha_i alpha_dot_i) - (r_i beta_dot_i, 0, 0) = 0
    <=>  L_i X_dot + J*_i q_dot_i = 0                                      (paper eq. 6)
    L_i  = [C_R_B, -C_R_B S(s_i)]                                          (paper eq. 5)
    J*_i = [C_R_B J_alpha_i, (-r_i, 0, 0)^T]                               (paper eq. 12)

with X_dot = [v; w] the platform twist in {B}.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .machine import Machine
from .rotations import cross_rows, skew
from .state import State
from .terrain import FlatTerrain, Terrain

__all__ = [
    "ContactJacobians",
    "alpha_jacobians",
    "center_of_gravity_b",
    "constraint_jacobians",
    "contact_frames",
    "contact_gaps",
    "contact_planes",
    "heading_a",
    "leg_array",
    "leg_constraint",
    "sprocket_positions",
    "sprocket_positions_world",
]

FLAT_GROUND = FlatTerrain()


def sprocket_positions(
    machine: Machine, alpha: np.ndarray, outrigger: np.ndarray | None = None
) -> np.ndarray:
    """Sprocket centres s_i in {B}.

    Parameters
    ----------
    machine : Machine
    alpha : ndarray, shape (..., 4), rad
        Leg joint angles.
    outrigger : ndarray, shape (..., 4), m, optional
        Outrigger extensions e_i (default: the machine's).

    Returns
    -------
    ndarray, shape (..., 4, 3), m, in {B}
    """
    alpha = np.asarray(alpha, dtype=float)
    e = machine.outriggers if outrigger is None else np.asarray(outrigger, dtype=float)
    e = np.broadcast_to(e, alpha.shape)
    l, d = machine.link_lengths, machine.directions
    out = np.broadcast_to(machine.hips_b, (*alpha.shape, 3)).copy()
    out[..., 0] += d * l * np.cos(alpha)
    out[..., 1] += machine.sides * e
    out[..., 2] -= l * np.sin(alpha)
    return out


def alpha_jacobians(machine: Machine, alpha: np.ndarray) -> np.ndarray:
    """J_alpha_i = d s_i / d alpha_i in {B}, shape (..., 4, 3), m/rad."""
    alpha = np.asarray(alpha, dtype=float)
    l, d = machine.link_lengths, machine.directions
    out = np.zeros((*alpha.shape, 3))
    out[..., 0] = -d * l * np.sin(alpha)
    out[..., 2] = -l * np.cos(alpha)
    return out


def sprocket_positions_world(machine: Machine, state: State) -> np.ndarray:
    """Sprocket centres in {A}, shape (4, 3), m."""
    s_b = sprocket_positions(machine, state.alpha, state.outrigger)
    return state.position_a + s_b @ state.R_ab.T


def heading_a(R_ab: np.ndarray) -> np.ndarray:
    """Unit horizontal heading of the platform: x_B projected on the world x-y plane.

    Falls back to the projection of -z_B (then y_B) when x_B is vertical.
    """
    for col, sign in ((0, 1.0), (2, -1.0), (1, 1.0)):
        h = sign * R_ab[:2, col]
        n = float(np.hypot(h[0], h[1]))
        if n > 1e-9:
            return h / n
    return np.array([1.0, 0.0])  # pragma: no cover (a rotation has a non-vertical column)


def contact_planes(
    machine: Machine, state: State, terrain: Terrain | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The terrain support plane under each crawler's contact patch.

    The patch (the crawler's length along the platform heading, its width
    across) is centred below the sprocket centre.

    Returns
    -------
    sprockets_a : ndarray, shape (4, 3), m, in {A}
    heights : ndarray, shape (4,), m
        Height of each plane below its sprocket centre.
    normals_a : ndarray, shape (4, 3)
        Unit upward plane normals in {A}.
    """
    terrain = FLAT_GROUND if terrain is None else terrain
    s_b = sprocket_positions(machine, state.alpha, state.outrigger)
    s_a = state.position_a + s_b @ state.R_ab.T
    heading = np.broadcast_to(heading_a(state.R_ab), (4, 2))
    heights, normals = terrain.patch(
        s_a[:, :2], heading, machine.crawler_lengths, machine.crawler_widths
    )
    return s_a, heights, normals


def contact_gaps(machine: Machine, state: State, terrain: Terrain | None = None) -> np.ndarray:
    """Distance of each sprocket centre from its support plane, minus r (m, shape (4,)).

    Zero when the crawler rests on the ground; positive when it hangs above.
    """
    s_a, heights, normals = contact_planes(machine, state, terrain)
    return (s_a[:, 2] - heights) * normals[:, 2] - machine.sprocket_radii




def contact_frames(R_ab: np.ndarray, normals_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations C_R_B from {B} to each contact frame {C_i} (docs/conventions.md section 1).

    {C_i} has z along the terrain normal, x along x_B projected onto the
    terrain plane (normalised), y = z x x.

    Parameters
    ----------
    R_ab : ndarray, shape (3, 3)
        Attitude of {B} in {A}.
    normals_a : ndarray, shape (n, 3)
        Unit terrain normals under the crawlers, in {A}.

    Returns
    -------
    R_cb : ndarray, shape (n, 3, 3)
        C_R_B for each contact.
    sin_tilt : ndarray, shape (n,)
        |x_B x n|: how far x_B is from the normal (0 means the frame is
        undefined: the platform points straight into the ground).
    """
    x_b = R_ab[:, 0]
    n = np.asarray(normals_a, dtype=float)
    x_proj = x_b - (n @ x_b)[:, None] * n
    norm = np.linalg.norm(x_proj, axis=1)
    safe = np.where(norm > 1e-12, norm, 1.0)
    x_c = x_proj / safe[:, None]
    # Degenerate (x_B along the normal): fall back to a frame from y_B.
    bad = norm <= 1e-12
    if np.any(bad):
        y_proj = R_ab[:, 1] - (n[bad] @ R_ab[:, 1])[:, None] * n[bad]
        x_c[bad] = cross_rows(y_proj / np.linalg.norm(y_proj, axis=1)[:, None], n[bad])
    y_c = cross_rows(n, x_c)
    R_ac = np.stack([x_c, y_c, n], axis=-1)  # columns are the {C} axes in {A}
    R_cb = np.swapaxes(R_ac, -1, -2) @ R_ab
    return R_cb, norm


def leg_constraint(
    R_cb: np.ndarray, sprocket_b: np.ndarray, j_alpha_b: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """L_i (3x6) and J*_i (3x2) of one leg (paper eqs. 5 and 12)."""
    L_i = np.hstack([R_cb, -R_cb @ skew(sprocket_b)])
    J_i = np.column_stack([R_cb @ j_alpha_b, [-radius, 0.0, 0.0]])
    return L_i, J_i


@dataclass(frozen=True, eq=False)
class ContactJacobians:
    """The stacked no-slip system ``L X_dot + J* q_dot = 0`` at one state.

    Attributes
    ----------
    L : ndarray, shape (12, 6)
        Platform-twist Jacobian, rows grouped per leg as (x_C, y_C, z_C).
    J_star : ndarray, shape (12, 8)
        Joint-rate Jacobian, block diagonal with 3x2 blocks.
    sprockets_b : ndarray, shape (4, 3), m, in {B}
    j_alpha_b : ndarray, shape (4, 3), m/rad, in {B}
    R_cb : ndarray, shape (4, 3, 3)
        C_R_B per leg.
    frame_sin : ndarray, shape (4,)
        |x_B x n| per leg (see :func:`contact_frames`).
    """

    L: np.ndarray
    J_star: np.ndarray
    sprockets_b: np.ndarray
    j_alpha_b: np.ndarray
    R_cb: np.ndarray
    frame_sin: np.ndarray


def constraint_jacobians(
    machine: Machine, state: State, terrain: Terrain | None = None
) -> ContactJacobians:
    """Build L (12x6) and J* (12x8) of paper eq. 7 at ``state``.

    The contact normal of leg i is the normal of the terrain's support plane
    under its contact patch (:func:`contact_planes`).
    """
    s_b = sprocket_positions(machine, state.alpha, state.outrigger)
    j_b = alpha_jacobians(machine, state.alpha)
    _, _, normals = contact_planes(machine, state, terrain)
    R_cb, frame_sin = contact_frames(state.R_ab, normals)
    # the four blocks of eqs. 5 and 12 at once (leg_constraint does one leg)
    L = np.concatenate([R_cb, -R_cb @ skew(s_b)], axis=2).reshape(12, 6)
    J = np.zeros((12, 8))
    rows = np.arange(12).reshape(4, 3)
    J[rows, 2 * np.arange(4)[:, None]] = np.einsum("ijk,ik->ij", R_cb, j_b)
    J[3 * np.arange(4), 2 * np.arange(4) + 1] = -machine.sprocket_radii
    return ContactJacobians(L, J, s_b, j_b, R_cb, frame_sin)

def leg_array(machine: Machine, attr: str) -> np.ndarray:
    """One per-leg attribute of the machine (``"link_mass"``, ...) as an array, shape (4,)."""
    return np.array([getattr(leg, attr) for leg in machine.legs])


def center_of_gravity_b(
    machine: Machine, alpha: np.ndarray, outrigger: np.ndarray | None = None
) -> np.ndarray:
    """Centre of gravity of the whole machine in {B} (see
    :class:`~quadcrawler.stability.support.MassModel`).

    Parameters
    ----------
    machine : Machine
    alpha : ndarray, shape (..., 4), rad
        Leg joint angles.
    outrigger : ndarray, shape (..., 4), m, optional
        Outrigger extensions (default: the machine's).

    Returns
    -------
    ndarray, shape (..., 3), m, in {B}
    """
    s_b = sprocket_positions(machine, alpha, outrigger)
    m_link = leg_array(machine, "link_mass")
    m_crawler = leg_array(machine, "crawler_mass")
    link_b = 0.5 * (machine.hips_b + s_b)
    moment = np.einsum("i,...ij->...j", m_link, link_b)
    moment += np.einsum("i,...ij->...j", m_crawler, s_b)
    moment += machine.payload_mass * machine.payload_position_b
    return moment / machine.total_mass
