"""Mass model and support polygon (patch rectangles or axle points) of a machine in a state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..kinematics import (
    center_of_gravity_b,
    contact_frames,
    contact_planes,
    leg_array,
    sprocket_positions,
)
from ..machine import Machine
from ..state import State
from ..terrain import FlatTerrain, Terrain

__all__ = [
    "DIRECTIONS",
    "MassModel",
    "SupportPolygon",
    "center_of_gravity_b",
    "mass_model",
    "support_polygon",
]


DIRECTIONS = ("forward", "backward", "left", "right")
"""Ground-tilt directions, in the order of every per-direction array."""

COLLINEAR_TOL_M = 1e-9
"""A hull vertex closer than this (m) to the line through its neighbours is dropped."""

TIE_TOL = 1e-9
"""Relative tolerance within which edges tie; the first in polygon order is critical."""

CONTACT_GAP_TOL_M = 1e-3
"""Contact gap (m) above which a crawler is flagged as off the ground."""

FLAT_GROUND = FlatTerrain()
EZ = np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------- mass model


@dataclass(frozen=True, eq=False)
class MassModel:
    """The machine's rigid bodies as point masses, and its centre of gravity.

    Attributes
    ----------
    names : tuple of str
        Body names: ``platform``, ``link1..4``, ``crawler1..4``, and
        ``payload`` when the machine carries one.
    masses : ndarray, shape (n,), kg
    positions_b : ndarray, shape (n, 3), m, in {B}
        Each body's centre of gravity: the platform at the {B} origin, a leg
        link at the midpoint of hip and sprocket centre, a crawler at its
        sprocket centre, the payload at ``machine.payload_position_b``.
    total_mass : float, kg
    cog_b : ndarray, shape (3,), m, in {B}
        Centre of gravity of the whole machine.
    cog_a : ndarray, shape (3,), m, in {A}
    """

    names: tuple[str, ...]
    masses: np.ndarray
    positions_b: np.ndarray
    total_mass: float
    cog_b: np.ndarray
    cog_a: np.ndarray




def mass_model(machine: Machine, state: State) -> MassModel:
    """Point masses of the bodies and the centre of gravity at ``state``.

    Parameters
    ----------
    machine : Machine
    state : State

    Returns
    -------
    MassModel
    """
    s_b = sprocket_positions(machine, state.alpha, state.outrigger)
    names = ["platform", *(f"link{i + 1}" for i in range(4)),
             *(f"crawler{i + 1}" for i in range(4))]
    masses = [machine.platform_mass, *leg_array(machine, "link_mass"),
              *leg_array(machine, "crawler_mass")]
    positions = [np.zeros(3), *(0.5 * (machine.hips_b + s_b)), *s_b]
    if machine.payload_mass > 0.0:
        names.append("payload")
        masses.append(machine.payload_mass)
        positions.append(machine.payload_position_b)
    m = np.array(masses)
    pos = np.array(positions)
    cog_b = m @ pos / m.sum()
    return MassModel(
        names=tuple(names),
        masses=m,
        positions_b=pos,
        total_mass=float(m.sum()),
        cog_b=cog_b,
        cog_a=state.position_a + state.R_ab @ cog_b,
    )


# --------------------------------------------------------------------- support polygon


@dataclass(frozen=True, eq=False)
class SupportPolygon:
    """The support polygon: convex hull of the four contact patches.

    Attributes
    ----------
    vertices_a : ndarray, shape (k, 3), m, in {A}
        Hull vertices (3D patch corners), counter-clockwise seen from above,
        starting at the one with the smallest (x, y). Edge i (tipping axis)
        runs from vertex i to vertex (i + 1) % k.
    vertex_legs : ndarray, shape (k,), int
        Leg index (0..3) each vertex belongs to.
    patch_corners_a : ndarray, shape (4, 4, 3), m, in {A}
        Corners of each patch, leg order, at (x_C, y_C) = (-L/2, -W/2),
        (L/2, -W/2), (L/2, W/2), (-L/2, W/2) about the patch centre.
    patch_centres_a : ndarray, shape (4, 3), m, in {A}
        r_i below the sprocket centres along the terrain normal.
    normals_a : ndarray, shape (4, 3)
        Terrain normals under the sprocket centres, in {A}.
    contact_gaps_m : ndarray, shape (4,), m
        Height of each sprocket centre above the terrain along the normal,
        minus r_i (0 when the crawler rests on the ground; as the trajectory's
        ``gap`` columns).
    """

    vertices_a: np.ndarray
    vertex_legs: np.ndarray
    patch_corners_a: np.ndarray
    patch_centres_a: np.ndarray
    normals_a: np.ndarray
    contact_gaps_m: np.ndarray

    @property
    def edges_a(self) -> np.ndarray:
        """Edges as (start, end) pairs, shape (k, 2, 3), m, in {A}."""
        return np.stack([self.vertices_a, np.roll(self.vertices_a, -1, axis=0)], axis=1)


_CORNER_SIGNS = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


SUPPORTS = ("patch", "axle")
"""Support models: ``"patch"`` (rigid crawlers: the patch rectangles carry the machine;
the default), ``"axle"`` (crawlers pivot freely about their axles, as their passive
pitch and roll joints let them: each carries the machine at its sprocket centre)."""


def patch_corners(
    machine: Machine, state: State, terrain: Terrain, support: str = "patch"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Patch corners (4, 4, 3), centres (4, 3), normals (4, 3), gaps (4,), all in {A}.

    With ``support="axle"`` every crawler's four "corners" are its sprocket centre.
    """
    s_a, ground, normals = contact_planes(machine, state, terrain)  # patch support planes
    R_cb, _ = contact_frames(state.R_ab, normals)
    R_ac = state.R_ab @ np.swapaxes(R_cb, -1, -2)  # columns x_C, y_C, n in {A}
    r = machine.sprocket_radii
    centres = s_a - r[:, None] * normals
    half = 0.5 * np.stack([leg_array(machine, "crawler_length"),
                           leg_array(machine, "crawler_width")], axis=1)  # (4, 2)
    offsets = _CORNER_SIGNS[None, :, :] * half[:, None, :]  # (4, 4, 2)
    corners = (centres[:, None, :] + offsets[..., 0:1] * R_ac[:, None, :, 0]
               + offsets[..., 1:2] * R_ac[:, None, :, 1])
    gaps = (s_a[:, 2] - ground) * normals[:, 2] - r
    if support == "axle":
        return np.repeat(s_a[:, None, :], 4, axis=1), s_a, normals, gaps
    if support != "patch":
        raise ValueError(f"support must be one of {SUPPORTS}, got {support!r}")
    return corners, centres, normals, gaps


def _clean_hull(points_2d: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Drop near-collinear vertices of a CCW hull and start at the smallest (x, y)."""
    order = list(order)
    changed = True
    while changed and len(order) > 3:
        changed = False
        for j in range(len(order)):
            o = points_2d[order[j - 1]]
            a = points_2d[order[j]]
            b = points_2d[order[(j + 1) % len(order)]]
            base = b - o
            cross = (a - o)[0] * base[1] - (a - o)[1] * base[0]
            if cross <= COLLINEAR_TOL_M * math.hypot(*base):
                del order[j]
                changed = True
                break
    idx = np.array(order)
    pts = points_2d[idx]
    start = int(np.lexsort((pts[:, 1], pts[:, 0]))[0])
    return np.roll(idx, -start)


def hull_2d(points_2d: np.ndarray) -> np.ndarray:
    """Indices of the convex hull of ``points_2d`` (n, 2), CCW (scipy Qhull)."""
    from scipy.spatial import ConvexHull  # here: ~60 ms of import a simulate's metrics skip

    return _clean_hull(points_2d, ConvexHull(points_2d).vertices)


def support_polygon(
    machine: Machine, state: State, terrain: Terrain | None = None, support: str = "patch"
) -> SupportPolygon:
    """The support polygon of the four contact patches at ``state``.

    Each patch is a rectangle of the crawler's length along x_C (x_B
    projected on the terrain plane) and width along y_C, centred r_i below
    the sprocket centre along the terrain normal (docs/conventions.md section 1). The
    polygon is the convex hull of the 16 corners projected on the horizontal
    plane; its vertices keep their 3D positions.

    Parameters
    ----------
    machine : Machine
    state : State
    terrain : Terrain, optional
        Default :class:`~quadcrawler.terrain.FlatTerrain` at height 0.
    support : str
        ``"patch"`` or ``"axle"`` (:data:`SUPPORTS`).

    Returns
    -------
    SupportPolygon
    """
    terrain = FLAT_GROUND if terrain is None else terrain
    corners, centres, normals, gaps = patch_corners(machine, state, terrain, support)
    flat = corners.reshape(16, 3)
    idx = hull_2d(flat[:, :2])
    return SupportPolygon(
        vertices_a=flat[idx],
        vertex_legs=idx // 4,
        patch_corners_a=corners,
        patch_centres_a=centres,
        normals_a=normals,
        contact_gaps_m=gaps,
    )
