"""Static rollover stability: mass model, support polygon, margins, tip-over angles.

Everything here is static (a rigid machine, the contact patches fixed on the
ground); the force-angle measure also takes the inertial force of a given
linear acceleration and an optional external force. Definitions, formulas
and references are in ``docs/stability.md``; in short, for the support
polygon's edges (tipping axes) i, CCW seen from above:

* static stability margin: signed horizontal distance of the gravity
  projection of the centre of gravity (CoG) from the nearest edge;
* force-angle stability measure (Papadopoulos & Rey, ICRA 1996):
  ``beta = min_i theta_i ||d_i|| ||f_r||``;
* normalised energy stability margin (Hirose et al., ICRA 2001): the height
  the CoG must rise to tip over edge i, minimum over i;
* tip-over angles: how far the ground may tilt forward, backward, left,
  right before the gravity line through the CoG leaves the polygon.

Frames: {A} world (z up), {B} platform (SPEC section 1). The heading frame
{H} has z up and x along x_B projected on the horizontal.

Two paths compute the margins: the plain one (:func:`stability_analysis` and
the functions it calls; NumPy and ``scipy.spatial.ConvexHull``) and a
compiled one for control loops (:func:`stability_margins`); the tests hold
them together to round-off.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit
from scipy.spatial import ConvexHull

from .constants import GRAVITY
from .kinematics import contact_frames, contact_planes, sprocket_positions
from .machine import Machine
from .outputs import atomic_output_dir, check_output_dir, write_json
from .state import State
from .terrain import FlatTerrain, Terrain

__all__ = [
    "DIRECTIONS",
    "GRAVITY",
    "CriticalEdge",
    "EnergyMargin",
    "ExternalForce",
    "ForceAngleMargin",
    "MassModel",
    "OutriggerSweep",
    "StabilityMargins",
    "StabilityResult",
    "StaticMargin",
    "SupportPolygon",
    "TiltSweep",
    "TipoverAngles",
    "center_of_gravity_b",
    "energy_stability_margin",
    "force_angle_stability",
    "format_table",
    "heading_frame",
    "mass_model",
    "outrigger_sweep",
    "plot_outrigger_sweep",
    "plot_support_polygon",
    "plot_tilt_sweep",
    "rest_on_terrain",
    "stability_analysis",
    "stability_margins",
    "stability_report",
    "static_margin",
    "support_polygon",
    "tilt_sweep",
    "tilted_gravity",
    "tipover_angles",
]


DIRECTIONS = ("forward", "backward", "left", "right")
"""Ground-tilt directions, in the order of every per-direction array."""

COLLINEAR_TOL_M = 1e-9
"""A hull vertex closer than this (m) to the line through its neighbours is dropped."""

TIE_TOL = 1e-9
"""Relative tolerance within which edges tie; the first in polygon order is critical."""

CONTACT_GAP_TOL_M = 1e-3
"""Contact gap (m) above which a crawler is flagged as off the ground."""

_FLAT = FlatTerrain()
_EZ = np.array([0.0, 0.0, 1.0])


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


def _leg_array(machine: Machine, attr: str) -> np.ndarray:
    return np.array([getattr(leg, attr) for leg in machine.legs])


def center_of_gravity_b(
    machine: Machine, alpha: np.ndarray, outrigger: np.ndarray | None = None
) -> np.ndarray:
    """Centre of gravity of the whole machine in {B} (see :class:`MassModel`).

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
    m_link = _leg_array(machine, "link_mass")
    m_crawler = _leg_array(machine, "crawler_mass")
    link_b = 0.5 * (machine.hips_b + s_b)
    moment = np.einsum("i,...ij->...j", m_link, link_b)
    moment += np.einsum("i,...ij->...j", m_crawler, s_b)
    moment += machine.payload_mass * machine.payload_position_b
    return moment / machine.total_mass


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
    masses = [machine.platform_mass, *_leg_array(machine, "link_mass"),
              *_leg_array(machine, "crawler_mass")]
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


def _patches(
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
    half = 0.5 * np.stack([_leg_array(machine, "crawler_length"),
                           _leg_array(machine, "crawler_width")], axis=1)  # (4, 2)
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


def _hull_2d(points_2d: np.ndarray) -> np.ndarray:
    """Indices of the convex hull of ``points_2d`` (n, 2), CCW (scipy Qhull)."""
    return _clean_hull(points_2d, ConvexHull(points_2d).vertices)


def support_polygon(
    machine: Machine, state: State, terrain: Terrain | None = None, support: str = "patch"
) -> SupportPolygon:
    """The support polygon of the four contact patches at ``state``.

    Each patch is a rectangle of the crawler's length along x_C (x_B
    projected on the terrain plane) and width along y_C, centred r_i below
    the sprocket centre along the terrain normal (SPEC section 1). The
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
    terrain = _FLAT if terrain is None else terrain
    corners, centres, normals, gaps = _patches(machine, state, terrain, support)
    flat = corners.reshape(16, 3)
    idx = _hull_2d(flat[:, :2])
    return SupportPolygon(
        vertices_a=flat[idx],
        vertex_legs=idx // 4,
        patch_corners_a=corners,
        patch_centres_a=centres,
        normals_a=normals,
        contact_gaps_m=gaps,
    )


# --------------------------------------------------------------------------- measures


@dataclass(frozen=True, eq=False)
class CriticalEdge:
    """The support-polygon edge (tipping axis) that limits a measure.

    Attributes
    ----------
    index : int
        Edge index: from polygon vertex ``index`` to ``(index + 1) % k``.
    start_a, end_a : ndarray, shape (3,), m, in {A}
        The edge's two corner points.
    legs : tuple of int
        Leg numbers (1..4) of the two corners.
    """

    index: int
    start_a: np.ndarray
    end_a: np.ndarray
    legs: tuple[int, int]

    def as_dict(self) -> dict[str, Any]:
        return {"index": self.index, "start": self.start_a.tolist(),
                "end": self.end_a.tolist(), "legs": list(self.legs)}


def _first_min(values: np.ndarray) -> int:
    """Index of the first value within TIE_TOL (relative) of the minimum."""
    lo = float(np.min(values))
    return int(np.argmax(values <= lo + TIE_TOL * max(1.0, abs(lo))))


def _critical(polygon: SupportPolygon, index: int) -> CriticalEdge:
    k = len(polygon.vertices_a)
    j = (index + 1) % k
    return CriticalEdge(
        index=index,
        start_a=polygon.vertices_a[index].copy(),
        end_a=polygon.vertices_a[j].copy(),
        legs=(int(polygon.vertex_legs[index]) + 1, int(polygon.vertex_legs[j]) + 1),
    )


def _polygon_margin_2d(verts: np.ndarray, point: np.ndarray) -> tuple[float, np.ndarray, int]:
    """Signed distance of ``point`` from a CCW polygon (positive inside).

    Returns the margin, the signed distances to the edge lines (k,) and the
    critical edge: the nearest edge (inside: the nearest line; outside: the
    nearest edge segment, so the margin is minus the distance to the polygon).
    """
    a = np.roll(verts, -1, axis=0) - verts
    length = np.linalg.norm(a, axis=1)
    u = a / length[:, None]
    rel = point - verts
    line = u[:, 0] * rel[:, 1] - u[:, 1] * rel[:, 0]
    if np.all(line >= 0.0):
        i = _first_min(line)
        return float(line[i]), line, i
    t = np.clip(np.einsum("ij,ij->i", rel, u), 0.0, length)
    seg = np.linalg.norm(rel - t[:, None] * u, axis=1)
    seg = np.where(line < 0.0, seg, np.inf)  # the nearest point lies on an edge seen from outside
    i = _first_min(seg)
    return -float(seg[i]), line, i


@dataclass(frozen=True, eq=False)
class StaticMargin:
    """Static stability margin.

    Attributes
    ----------
    margin_m : float, m
        Signed horizontal distance from the gravity projection of the CoG to
        the nearest polygon edge; negative outside (then minus the distance
        to the polygon).
    edge_margins_m : ndarray, shape (k,), m
        Signed horizontal distance from the CoG projection to each edge's
        line (positive on the polygon's side).
    inside : bool
        Whether the CoG projection lies in the polygon.
    critical_edge : CriticalEdge
    """

    margin_m: float
    edge_margins_m: np.ndarray
    inside: bool
    critical_edge: CriticalEdge


def _static(polygon: SupportPolygon, cog_a: np.ndarray) -> StaticMargin:
    margin, line, i = _polygon_margin_2d(polygon.vertices_a[:, :2], cog_a[:2])
    return StaticMargin(margin, line, bool(margin >= 0.0), _critical(polygon, i))


def static_margin(machine: Machine, state: State, terrain: Terrain | None = None) -> StaticMargin:
    """Static stability margin of the CoG in the support polygon.

    Parameters
    ----------
    machine : Machine
    state : State
    terrain : Terrain, optional
        Default flat ground.

    Returns
    -------
    StaticMargin
    """
    polygon = support_polygon(machine, state, terrain)
    return _static(polygon, mass_model(machine, state).cog_a)


@dataclass(frozen=True, eq=False)
class ExternalForce:
    """A force on the machine other than gravity and the ground's (a load on a tool).

    Attributes
    ----------
    force_a : ndarray, shape (3,), N, in {A}
    point_a : ndarray, shape (3,), m, in {A}
        Point of application.
    """

    force_a: np.ndarray
    point_a: np.ndarray

    def __post_init__(self) -> None:
        for name in ("force_a", "point_a"):
            v = np.array(getattr(self, name), dtype=float).reshape(-1)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"ExternalForce.{name} must be 3 finite numbers, got {v}")
            v.setflags(write=False)
            object.__setattr__(self, name, v)

    @classmethod
    def at_body_point(cls, state: State, force_a: Any, point_b: Any) -> ExternalForce:
        """A force (in {A}) applied at a point fixed to the platform (in {B})."""
        point_b = np.asarray(point_b, dtype=float)
        return cls(np.asarray(force_a, dtype=float), state.position_a + state.R_ab @ point_b)


@dataclass(frozen=True, eq=False)
class ForceAngleMargin:
    """Force-angle stability measure (Papadopoulos & Rey, ICRA 1996).

    Attributes
    ----------
    beta : float, N m
        ``min_i theta_i ||d_i|| ||f_r||``; negative when tipping over.
    edge_values : ndarray, shape (k,), N m
        ``theta_i ||d_i|| ||f_r||`` per edge.
    angles_rad : ndarray, shape (k,), rad
        theta_i: signed angle between the effective net force f_i* and the
        tipover-axis normal l_i (positive: stable about that axis).
    moment_arms_m : ndarray, shape (k,), m
        ||d_i||, distance from the axis to the line of f_i* through the CoG.
    net_force_a : ndarray, shape (3,), N, in {A}
        f_r: gravity, minus mass times acceleration, plus the external force.
    net_moment_a : ndarray, shape (3,), N m, in {A}
        n_r about the CoG (from the external force).
    critical_edge : CriticalEdge
    """

    beta: float
    edge_values: np.ndarray
    angles_rad: np.ndarray
    moment_arms_m: np.ndarray
    net_force_a: np.ndarray
    net_moment_a: np.ndarray
    critical_edge: CriticalEdge


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=-1)
    safe = np.where(n > 0.0, n, 1.0)
    return v / safe[..., None], n


def _axis_normals(verts: np.ndarray, cog_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit tipping axes a_i (k, 3) and the tipover-axis normals l_i (k, 3), paper eq. 2."""
    a_hat, _ = _unit(np.roll(verts, -1, axis=0) - verts)
    rel = np.roll(verts, -1, axis=0) - cog_a
    l = rel - np.einsum("ij,ij->i", rel, a_hat)[:, None] * a_hat
    return a_hat, l


def _fasm(
    polygon: SupportPolygon, cog_a: np.ndarray, f_r: np.ndarray, n_r: np.ndarray
) -> ForceAngleMargin:
    a_hat, l = _axis_normals(polygon.vertices_a, cog_a)
    l_hat, l_norm = _unit(l)
    f_i = f_r - (a_hat @ f_r)[:, None] * a_hat
    n_i = (a_hat @ n_r)[:, None] * a_hat
    safe = np.where(l_norm > 0.0, l_norm, 1.0)
    f_star = f_i + np.cross(l_hat, n_i) / safe[:, None]
    fs_hat, fs_norm = _unit(f_star)
    cos = np.clip(np.einsum("ij,ij->i", fs_hat, l_hat), -1.0, 1.0)
    sigma = np.where(np.einsum("ij,ij->i", np.cross(fs_hat, l_hat), a_hat) < 0.0, 1.0, -1.0)
    theta = np.where((fs_norm > 0.0) & (l_norm > 0.0), sigma * np.arccos(cos), 0.0)
    d = -l + np.einsum("ij,ij->i", l, fs_hat)[:, None] * fs_hat
    arm = np.linalg.norm(d, axis=1)
    values = theta * arm * float(np.linalg.norm(f_r))
    i = _first_min(values)
    return ForceAngleMargin(float(values[i]), values, theta, arm, f_r, n_r, _critical(polygon, i))


def _net_force(
    total_mass: float,
    cog_a: np.ndarray,
    acceleration_a: np.ndarray | None,
    external_force: ExternalForce | None,
) -> tuple[np.ndarray, np.ndarray]:
    f_r = np.array([0.0, 0.0, -total_mass * GRAVITY])
    if acceleration_a is not None:
        f_r = f_r - total_mass * _check_vector(acceleration_a, "acceleration_a")
    n_r = np.zeros(3)
    if external_force is not None:
        f_r = f_r + external_force.force_a
        n_r = np.cross(external_force.point_a - cog_a, external_force.force_a)
    return f_r, n_r


def _check_vector(v: Any, name: str) -> np.ndarray:
    out = np.asarray(v, dtype=float).reshape(-1)
    if out.shape != (3,) or not np.all(np.isfinite(out)):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    return out


def force_angle_stability(
    machine: Machine,
    state: State,
    terrain: Terrain | None = None,
    *,
    acceleration_a: np.ndarray | None = None,
    external_force: ExternalForce | None = None,
) -> ForceAngleMargin:
    """Force-angle stability measure (Papadopoulos & Rey, ICRA 1996).

    For each tipping axis a_i (polygon edge, CCW from above) with l_i the
    normal from the CoG to the axis, f_i the part of the net force f_r
    normal to the axis and n_i the part of the net moment n_r about the CoG
    along it, the effective force is ``f_i* = f_i + (l_i^ x n_i) / ||l_i||``,
    ``theta_i = sigma_i arccos(f_i*^ . l_i^)`` (sigma_i = +1 when
    ``(f_i*^ x l_i^) . a_i^ < 0``, i.e. the force turns the machine onto the
    polygon), ``d_i = -l_i + (l_i . f_i*^) f_i*^`` and
    ``beta = min_i theta_i ||d_i|| ||f_r||``.

    Parameters
    ----------
    machine : Machine
    state : State
    terrain : Terrain, optional
        Default flat ground.
    acceleration_a : ndarray, shape (3,), m/s^2, in {A}, optional
        Acceleration of the CoG; adds the inertial force ``-m a`` (default 0).
    external_force : ExternalForce, optional
        Adds its force to f_r and its moment about the CoG to n_r.

    Returns
    -------
    ForceAngleMargin
    """
    mm = mass_model(machine, state)
    polygon = support_polygon(machine, state, terrain)
    f_r, n_r = _net_force(mm.total_mass, mm.cog_a, acceleration_a, external_force)
    return _fasm(polygon, mm.cog_a, f_r, n_r)


@dataclass(frozen=True, eq=False)
class EnergyMargin:
    """Normalised energy stability margin (Hirose, Tsukagoshi & Yoneda, ICRA 2001).

    Attributes
    ----------
    nesm_m : float, m
        Minimum over the edges of the height the CoG must rise to tip over
        the edge (negative when the CoG is already beyond an edge).
    edge_values_m : ndarray, shape (k,), m
        ``|R_i| (1 - cos theta_i) cos psi_i`` per edge, signed like the
        edge's static margin.
    critical_edge : CriticalEdge
    """

    nesm_m: float
    edge_values_m: np.ndarray
    critical_edge: CriticalEdge


def _nesm(polygon: SupportPolygon, cog_a: np.ndarray, edge_margins: np.ndarray) -> EnergyMargin:
    a_hat, l = _axis_normals(polygon.vertices_a, cog_a)
    rho = np.linalg.norm(l, axis=1)  # |R_i|: CoG to the axis, normal to it
    cos_psi = np.sqrt(np.maximum(0.0, 1.0 - a_hat[:, 2] ** 2))  # axis inclination
    rise = rho * cos_psi + l[:, 2]  # top of the CoG's circle about the axis, minus now
    values = np.where(edge_margins >= 0.0, rise, -rise)
    i = _first_min(values)
    return EnergyMargin(float(values[i]), values, _critical(polygon, i))


def energy_stability_margin(
    machine: Machine, state: State, terrain: Terrain | None = None
) -> EnergyMargin:
    """Normalised energy stability margin, m (Hirose et al. 2001).

    The CoG turning about edge i (axis through its two corners) moves on a
    circle of radius ``|R_i|``; the height it must rise to come over the axis
    is ``h_i = |R_i| (1 - cos theta_i) cos psi_i`` with theta_i the angle of
    R_i from the vertical plane through the axis and psi_i the axis
    inclination. NESM = min_i h_i. Gravity only (no inertial force).

    Parameters
    ----------
    machine : Machine
    state : State
    terrain : Terrain, optional
        Default flat ground.

    Returns
    -------
    EnergyMargin
    """
    mm = mass_model(machine, state)
    polygon = support_polygon(machine, state, terrain)
    return _nesm(polygon, mm.cog_a, _static(polygon, mm.cog_a).edge_margins_m)


def heading_frame(R_ab: np.ndarray) -> np.ndarray:
    """R_ah of the heading frame {H}: z up, x along x_B projected on the horizontal.

    Parameters
    ----------
    R_ab : ndarray, shape (3, 3)

    Returns
    -------
    ndarray, shape (3, 3)
        Columns x_H, y_H, z_H in {A}. If x_B is vertical, x_H = y_H x z with
        y_H from y_B.
    """
    x = np.array([R_ab[0, 0], R_ab[1, 0], 0.0])
    n = math.hypot(x[0], x[1])
    if n > 1e-12:
        x /= n
    else:
        y = np.array([R_ab[0, 1], R_ab[1, 1], 0.0])
        y /= math.hypot(y[0], y[1])
        x = np.cross(y, _EZ)
    return np.column_stack([x, np.cross(_EZ, x), _EZ])


def _tilt_axes(R_ab: np.ndarray) -> np.ndarray:
    """Rotation axes u (4, 3) in {A} that tilt gravity forward, backward, left, right.

    Gravity tilted by phi about u is ``cos(phi) g0 + sin(phi) u x g0``, the
    gravity a machine on ground tilted by phi in that direction feels (nose
    down for forward, left side down for left).
    """
    H = heading_frame(R_ab)
    x_h, y_h = H[:, 0], H[:, 1]
    return np.stack([-y_h, y_h, x_h, -x_h])


def tilted_gravity(R_ab: np.ndarray, direction: str, tilt: float) -> np.ndarray:
    """Unit gravity direction in {A} for a ground tilt ``tilt`` (rad) in ``direction``."""
    u = _tilt_axes(R_ab)[DIRECTIONS.index(direction)]
    g0 = -_EZ
    return math.cos(tilt) * g0 + math.sin(tilt) * np.cross(u, g0)


@dataclass(frozen=True, eq=False)
class TipoverAngles:
    """Ground tilt, in each direction of the heading frame, at which the machine tips.

    Attributes
    ----------
    forward, backward, left, right : float, rad
        Smallest tilt (nose down, nose up, left side down, right side down)
        that brings the gravity line through the CoG onto the boundary of the
        support polygon seen along the tilted gravity; negative (the tilt
        about the current critical edge, the other way) when the CoG is
        already outside.
    edge_angles_rad : ndarray, shape (4, k), rad
        Per direction (rows in :data:`DIRECTIONS` order) and current polygon
        edge: the tilt at which the CoG crosses that edge's line.
    critical_edges : tuple of int
        Per direction, the current polygon edge the machine tips over, or -1
        when the tipping axis joins corners that are not a current edge
        (contacts not coplanar: the polygon seen along the tilted gravity
        has other vertices).
    axes_a : ndarray, shape (4, 2, 3), m, in {A}
        Per direction, the two patch corners that form the tipping axis.
    """

    forward: float
    backward: float
    left: float
    right: float
    edge_angles_rad: np.ndarray
    critical_edges: tuple[int, int, int, int]
    axes_a: np.ndarray

    def as_array(self) -> np.ndarray:
        """The four angles in :data:`DIRECTIONS` order, shape (4,), rad."""
        return np.array([self.forward, self.backward, self.left, self.right])

    def as_dict_deg(self) -> dict[str, float]:
        return {k: math.degrees(v) for k, v in zip(DIRECTIONS, self.as_array(), strict=True)}


def _crossing_angles(m: np.ndarray, tilt_axes: np.ndarray) -> np.ndarray:
    """Tilt phi where ``g(phi) . m`` turns from + to -, shape (n, 4), in (-pi, pi].

    ``g(phi) . m = A cos(phi) + B sin(phi)`` with ``A = g0 . m`` and
    ``B = (u x g0) . m``; the + to - root is ``atan2(B, A) + pi/2``.
    """
    g0 = -_EZ
    A = m @ g0
    B = m @ np.cross(tilt_axes, g0).T
    phi = np.arctan2(B, A[:, None]) + 0.5 * np.pi
    phi = np.where(phi > np.pi, phi - 2.0 * np.pi, phi)
    return np.where(np.linalg.norm(m, axis=1)[:, None] > 1e-12, phi, 0.0)


_MIN_AXIS_SIN = 1e-6  # |a x g| below which a candidate axis is taken as along gravity
_PAIR_J, _PAIR_K = (a.ravel() for a in np.meshgrid(np.arange(16), np.arange(16), indexing="ij"))
_PAIRS = _PAIR_J != _PAIR_K


def _tipover(polygon: SupportPolygon, cog_a: np.ndarray, R_ab: np.ndarray,
             inside: bool) -> TipoverAngles:
    u = _tilt_axes(R_ab)
    a_hat, l = _axis_normals(polygon.vertices_a, cog_a)
    # about edge i the machine stands while g . m_i > 0, m_i = a_i x l_i
    per_edge = _crossing_angles(np.cross(a_hat, l), u).T  # (4, k)
    verts = polygon.vertices_a
    k = len(verts)
    if not inside:
        crit = tuple(_first_min(row) for row in per_edge)
        best = [float(per_edge[j, c]) for j, c in enumerate(crit)]
        axes = np.array([[verts[c], verts[(c + 1) % k]] for c in crit])
        return TipoverAngles(*best, edge_angles_rad=per_edge,  # type: ignore[arg-type]
                             critical_edges=crit, axes_a=axes)
    # Every ordered pair of corners is a candidate axis; it is the tipping axis at its
    # crossing tilt if, seen along the gravity there, all corners lie on its left.
    P = polygon.patch_corners_a.reshape(16, 3)
    pj, pk = P[_PAIR_J[_PAIRS]], P[_PAIR_K[_PAIRS]]
    a, length = _unit(pk - pj)
    keep = length > COLLINEAR_TOL_M
    pj, pk, a = pj[keep], pk[keep], a[keep]
    phi = _crossing_angles(np.cross(a, pk - cog_a), u)  # (n, 4)
    g0 = -_EZ
    g = (np.cos(phi)[..., None] * g0 + np.sin(phi)[..., None] * np.cross(u, g0)[None])
    m_c = np.cross(a[:, None, :], pk[:, None, :] - P[None, :, :])  # (n, 16, 3)
    side = np.einsum("ndx,ncx->ndc", g, m_c)  # (n, 4, 16)
    scale = np.linalg.norm(np.cross(a[:, None, :], g), axis=-1)  # |a x g|: to metres
    hull_edge = np.all(side >= -COLLINEAR_TOL_M * scale[..., None], axis=-1)
    hull_edge &= scale > _MIN_AXIS_SIN  # an axis along the gravity projects to a point
    cand = np.where(hull_edge & (phi > 0.0), phi, np.inf)  # (n, 4)
    best, crit, axes = [], [], []
    for j in range(4):
        n = int(np.argmin(cand[:, j]))
        angle = float(cand[n, j]) if np.isfinite(cand[n, j]) else math.pi
        best.append(angle)
        axes.append([pj[n], pk[n]])
        # is it a current polygon edge? (the edge's angle then equals this one)
        match = np.flatnonzero(np.abs(per_edge[j] - angle) <= 1e-9)
        crit.append(int(match[0]) if len(match) else -1)
    return TipoverAngles(*best, edge_angles_rad=per_edge,  # type: ignore[arg-type]
                         critical_edges=tuple(crit), axes_a=np.array(axes))


def tipover_angles(machine: Machine, state: State, terrain: Terrain | None = None,
                   support: str = "patch") -> TipoverAngles:
    """Tip-over angles forward, backward, left and right, rad (closed form).

    The machine keeps its configuration relative to the ground while the
    gravity direction turns by phi in the heading frame. About edge i the
    machine is stable while ``g(phi) . m_i > 0`` with ``m_i = a_i x l_i``;
    ``g(phi) . m_i = A_i cos phi + B_i sin phi`` vanishes first at
    ``phi_i = atan2(B_i, A_i) + pi/2``; the tip-over angle is min_i phi_i.
    On level ground and an edge across the tilt this is
    ``atan(margin_i / h_i)``, h_i the CoG height above the edge.

    When the contact corners are not coplanar, a tilt changes which corners
    bound the polygon seen along gravity; so every pair of patch corners is
    a candidate axis, and the tip-over angle is the smallest crossing tilt
    of a pair that bounds the polygon at that tilt (all corners on its
    inner side). With coplanar corners this is the current polygon's edge.

    Parameters
    ----------
    machine : Machine
    state : State
    terrain : Terrain, optional
        Default flat ground.
    support : str
        ``"patch"`` (rigid crawlers, the default) or ``"axle"`` (crawlers
        pivoting freely about their axles: the tipping axis runs through the
        downhill sprocket centres, and a crawler whose reaction line, parallel
        to the tilted gravity through its axle, leaves its patch rolls onto
        its own edge: at atan(W / 2r) across, atan(L / 2r) along, measured
        from the ground normal, so the angle is capped there).

    Returns
    -------
    TipoverAngles
    """
    mm = mass_model(machine, state)
    polygon = support_polygon(machine, state, terrain, support)
    result = _tipover(polygon, mm.cog_a, state.R_ab, _static(polygon, mm.cog_a).inside)
    if support == "patch":
        return result
    # A crawler pivoting about its axle carries a reaction through the axle; tilted by
    # more than atan(half patch size / r) from its patch normal, that line leaves the
    # patch and the crawler itself rolls onto its edge (Notes).
    r = machine.sprocket_radii
    along = float(np.min(np.arctan(0.5 * machine.crawler_lengths / r)))
    across = float(np.min(np.arctan(0.5 * machine.crawler_widths / r)))
    limits = {"forward": along, "backward": along, "left": across, "right": across}
    angles = {d: min(getattr(result, d), limits[d]) for d in DIRECTIONS}
    crit = tuple(c if angles[d] == getattr(result, d) else -1
                 for d, c in zip(DIRECTIONS, result.critical_edges, strict=True))
    return dataclasses.replace(result, **angles, critical_edges=crit)


# -------------------------------------------------------------------- the whole analysis


@dataclass(frozen=True, eq=False)
class StabilityResult:
    """All static stability measures at one state.

    Attributes
    ----------
    mass : MassModel
    polygon : SupportPolygon
    static : StaticMargin
    force_angle : ForceAngleMargin
    energy : EnergyMargin
    tipover : TipoverAngles
    heading_ah : ndarray, shape (3, 3)
        The heading frame {H} of the state (see :func:`heading_frame`).
    margin_threshold_m : float, m
        The machine's interlock threshold on the static margin.
    status : str
        ``"stable"`` (margin at or above the threshold), ``"marginal"``
        (between 0 and the threshold) or ``"unstable"`` (CoG outside).
    flags : tuple of str
        ``legN_off_ground`` where a contact gap exceeds
        :data:`CONTACT_GAP_TOL_M` (the polygon still uses all four patches),
        ``fasm_negative`` when the net force tips the machine.
    """

    mass: MassModel
    polygon: SupportPolygon
    static: StaticMargin
    force_angle: ForceAngleMargin
    energy: EnergyMargin
    tipover: TipoverAngles
    heading_ah: np.ndarray
    margin_threshold_m: float
    status: str
    flags: tuple[str, ...]

    @property
    def static_margin_m(self) -> float:
        return self.static.margin_m

    @property
    def fasm(self) -> float:
        return self.force_angle.beta

    @property
    def nesm_m(self) -> float:
        return self.energy.nesm_m

    @property
    def critical_edge(self) -> CriticalEdge:
        """The static margin's critical edge."""
        return self.static.critical_edge


def stability_analysis(
    machine: Machine,
    state: State,
    terrain: Terrain | None = None,
    *,
    acceleration_a: np.ndarray | None = None,
    external_force: ExternalForce | None = None,
) -> StabilityResult:
    """Mass model, support polygon, static margin, FASM, NESM and tip-over angles.

    Parameters
    ----------
    machine : Machine
    state : State
    terrain : Terrain, optional
        Default flat ground.
    acceleration_a : ndarray, shape (3,), m/s^2, in {A}, optional
        CoG acceleration for the force-angle measure (default 0).
    external_force : ExternalForce, optional
        For the force-angle measure.

    Returns
    -------
    StabilityResult
    """
    terrain = _FLAT if terrain is None else terrain
    mm = mass_model(machine, state)
    polygon = support_polygon(machine, state, terrain)
    static = _static(polygon, mm.cog_a)
    f_r, n_r = _net_force(mm.total_mass, mm.cog_a, acceleration_a, external_force)
    fasm = _fasm(polygon, mm.cog_a, f_r, n_r)
    energy = _nesm(polygon, mm.cog_a, static.edge_margins_m)
    tip = _tipover(polygon, mm.cog_a, state.R_ab, static.inside)
    if static.margin_m < 0.0:
        status = "unstable"
    elif static.margin_m < machine.margin_threshold:
        status = "marginal"
    else:
        status = "stable"
    flags = [f"leg{i + 1}_off_ground" for i in range(4)
             if abs(polygon.contact_gaps_m[i]) > CONTACT_GAP_TOL_M]
    if fasm.beta < 0.0:
        flags.append("fasm_negative")
    return StabilityResult(mm, polygon, static, fasm, energy, tip, heading_frame(state.R_ab),
                           machine.margin_threshold, status, tuple(flags))


def rest_on_terrain(machine: Machine, state: State, terrain: Terrain | None = None) -> State:
    """``state`` moved vertically so that the lowest crawler just touches the terrain.

    The same rule as the simulator's initial pose: the smallest height at
    which no sprocket centre is closer than r_i (vertically) to the ground.
    """
    terrain = _FLAT if terrain is None else terrain
    s_b = sprocket_positions(machine, state.alpha, state.outrigger)
    s_a = state.position_a + s_b @ state.R_ab.T
    dz = float(np.max(terrain.height(s_a[:, :2]) + machine.sprocket_radii - s_a[:, 2]))
    return State(state.position_a + np.array([0.0, 0.0, dz]), state.R_ab, state.alpha,
                 state.beta, state.outrigger)


# ------------------------------------------------------------------------------ sweeps


def _margin_along(corners: np.ndarray, cog_a: np.ndarray, g_hat: np.ndarray,
                  x_ref: np.ndarray) -> float:
    """Static margin seen along the gravity direction ``g_hat`` (hull recomputed)."""
    up = -g_hat
    e1 = x_ref - (x_ref @ up) * up
    e1 /= np.linalg.norm(e1)
    basis = np.stack([e1, np.cross(up, e1)], axis=1)  # (3, 2), CCW seen from "up"
    pts = corners.reshape(-1, 3) @ basis
    idx = _hull_2d(pts)
    margin, _, _ = _polygon_margin_2d(pts[idx], cog_a @ basis)
    return margin


@dataclass(frozen=True, eq=False)
class TiltSweep:
    """Static margin against ground tilt in the four directions.

    Attributes
    ----------
    tilts_rad : ndarray, shape (n,), rad
    margins_m : ndarray, shape (4, n), m
        Static margin seen along the tilted gravity (hull recomputed), rows
        in :data:`DIRECTIONS` order.
    tipover : TipoverAngles
        The closed-form tip-over angles at the untilted state.
    """

    tilts_rad: np.ndarray
    margins_m: np.ndarray
    tipover: TipoverAngles


def tilt_sweep(
    machine: Machine,
    state: State,
    tilts_rad: np.ndarray | None = None,
    terrain: Terrain | None = None,
) -> TiltSweep:
    """Static margin as the ground tilts forward, backward, left, right.

    The machine keeps its configuration on the ground; gravity turns in the
    heading frame (see :func:`tipover_angles`).

    Parameters
    ----------
    machine : Machine
    state : State
    tilts_rad : ndarray, shape (n,), rad, optional
        Default 0 to 10 deg past the largest tip-over angle (at most 89 deg),
        in 0.5 deg steps.
    terrain : Terrain, optional
        Default flat ground.

    Returns
    -------
    TiltSweep
    """
    terrain = _FLAT if terrain is None else terrain
    mm = mass_model(machine, state)
    corners = _patches(machine, state, terrain)[0]
    polygon = support_polygon(machine, state, terrain)
    tip = _tipover(polygon, mm.cog_a, state.R_ab, _static(polygon, mm.cog_a).inside)
    if tilts_rad is None:
        top = min(89.0, max(10.0, math.degrees(float(np.max(tip.as_array()))) + 10.0))
        tilts_rad = np.radians(np.arange(0.0, top + 1e-9, 0.5))
    tilts = np.asarray(tilts_rad, dtype=float)
    x_ref = heading_frame(state.R_ab)[:, 0]
    margins = np.array([
        [_margin_along(corners, mm.cog_a, tilted_gravity(state.R_ab, d, t), x_ref)
         for t in tilts]
        for d in DIRECTIONS
    ])
    return TiltSweep(tilts, margins, tip)


@dataclass(frozen=True, eq=False)
class OutriggerSweep:
    """Static margin and tip-over angles against outrigger extension.

    Attributes
    ----------
    outriggers_m : ndarray, shape (n, 4), m
        Extensions e_i per step, leg order.
    track_width_m : ndarray, shape (n,), m
        Mean lateral distance between left and right sprocket centres in {B}
        (front and rear pair averaged).
    static_margin_m : ndarray, shape (n,), m
    lateral_margin_m : ndarray, shape (n,), m
        Static margin to the left and right edges only (min of the two):
        the margin the outriggers change.
    tipover_rad : ndarray, shape (n, 4), rad
        Tip-over angles, columns in :data:`DIRECTIONS` order.
    """

    outriggers_m: np.ndarray
    track_width_m: np.ndarray
    static_margin_m: np.ndarray
    lateral_margin_m: np.ndarray
    tipover_rad: np.ndarray


def outrigger_sweep(
    machine: Machine,
    state: State,
    outriggers_m: np.ndarray | None = None,
    terrain: Terrain | None = None,
) -> OutriggerSweep:
    """Static margin and tip-over angles as the outriggers extend.

    Each step replaces the state's outriggers, the rest of the state kept.

    Parameters
    ----------
    machine : Machine
    state : State
    outriggers_m : ndarray, shape (n,) or (n, 4), m, optional
        Extensions: one value for all four legs, or one per leg. Default 21
        values across the range all four legs' limits share.
    terrain : Terrain, optional
        Default flat ground.

    Returns
    -------
    OutriggerSweep
    """
    terrain = _FLAT if terrain is None else terrain
    if outriggers_m is None:
        lo = max(leg.outrigger_limits[0] for leg in machine.legs)
        hi = min(leg.outrigger_limits[1] for leg in machine.legs)
        outriggers_m = np.linspace(lo, max(lo, hi), 21)
    e = np.asarray(outriggers_m, dtype=float)
    e = np.repeat(e[:, None], 4, axis=1) if e.ndim == 1 else e.reshape(-1, 4)
    n = len(e)
    track = np.empty(n)
    margin = np.empty(n)
    lateral = np.empty(n)
    tip = np.empty((n, 4))
    heading = heading_frame(state.R_ab)
    for k in range(n):
        st = State(state.position_a, state.R_ab, state.alpha, state.beta, e[k])
        s_b = sprocket_positions(machine, st.alpha, st.outrigger)
        track[k] = 0.5 * (s_b[0, 1] - s_b[1, 1] + s_b[2, 1] - s_b[3, 1])
        mm = mass_model(machine, st)
        polygon = support_polygon(machine, st, terrain)
        static = _static(polygon, mm.cog_a)
        margin[k] = static.margin_m
        # edges whose outward normal points mostly along +-y_H are the side edges
        a_hat, _ = _unit(np.roll(polygon.vertices_a, -1, axis=0) - polygon.vertices_a)
        side = np.abs(a_hat @ heading[:, 0]) > np.abs(a_hat @ heading[:, 1])
        lateral[k] = float(np.min(static.edge_margins_m[side])) if np.any(side) else np.nan
        tip[k] = _tipover(polygon, mm.cog_a, st.R_ab, static.inside).as_array()
    return OutriggerSweep(e, track, margin, lateral, tip)


# --------------------------------------------------------------------------- fast path


@dataclass(frozen=True, eq=False)
class StabilityMargins:
    """The margins a control loop needs, from :func:`stability_margins`.

    Attributes
    ----------
    static_margin_m : float, m
    fasm : float, N m
    nesm_m : float, m
    critical_edge : CriticalEdge
        The static margin's critical edge.
    fasm_edge, nesm_edge : int
        Critical edge indices of the FASM and the NESM.
    n_edges : int
        Number of polygon edges.
    """

    static_margin_m: float
    fasm: float
    nesm_m: float
    critical_edge: CriticalEdge
    fasm_edge: int
    nesm_edge: int
    n_edges: int


@njit(cache=True)
def _hull_chain(px, py, tol, out):
    """Andrew's monotone chain: CCW hull of (px, py) into ``out``, from the smallest (x, y).

    A point closer than ``tol`` to the line through its neighbours is
    dropped. Returns the number of hull vertices.
    """
    n = px.shape[0]
    order = np.empty(n, dtype=np.int64)
    for i in range(n):
        order[i] = i
    for i in range(1, n):  # insertion sort by (x, y)
        j = i
        while j > 0 and (px[order[j]] < px[order[j - 1]] or (
                px[order[j]] == px[order[j - 1]] and py[order[j]] < py[order[j - 1]])):
            t = order[j]
            order[j] = order[j - 1]
            order[j - 1] = t
            j -= 1
    buf = np.empty(2 * n, dtype=np.int64)
    k = 0
    lower = 2
    for jj in range(2 * n - 1):
        i = order[jj] if jj < n else order[2 * n - 2 - jj]
        if jj == n:
            lower = k + 1  # the upper chain must not pop the lower one
        floor = 2 if jj < n else lower
        while k >= floor:
            o = buf[k - 2]
            a = buf[k - 1]
            bx = px[i] - px[o]
            by = py[i] - py[o]
            cross = (px[a] - px[o]) * by - (py[a] - py[o]) * bx
            if cross <= tol * np.sqrt(bx * bx + by * by):
                k -= 1
            else:
                break
        buf[k] = i
        k += 1
    k -= 1  # the last point is the first again
    for i in range(k):
        out[i] = buf[i]
    return k


@njit(cache=True)
def _margins_kernel(p, R, s_b, s_a, normals, hips, radii, clen, cwid, m_link, m_crawler,
                    m_plat, m_pay, pay_b, acc, g, collinear_tol, tie_tol, verts, hull_idx):
    """Static margin, FASM and NESM of one state (the plain path's mathematics)."""
    # centre of gravity and patch corners
    cog_b = np.zeros(3)
    for i in range(4):
        for c in range(3):
            cog_b[c] += m_link[i] * 0.5 * (hips[i, c] + s_b[i, c]) + m_crawler[i] * s_b[i, c]
    mass = m_plat + m_pay
    for i in range(4):
        mass += m_link[i] + m_crawler[i]
    cog = np.empty(3)
    for c in range(3):
        cog_b[c] = (cog_b[c] + m_pay * pay_b[c]) / mass
    for r in range(3):
        cog[r] = p[r] + R[r, 0] * cog_b[0] + R[r, 1] * cog_b[1] + R[r, 2] * cog_b[2]
    corners = np.empty((16, 3))
    for i in range(4):
        sa = s_a[i]
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        dot = R[0, 0] * nx + R[1, 0] * ny + R[2, 0] * nz
        xx = R[0, 0] - dot * nx
        xy = R[1, 0] - dot * ny
        xz = R[2, 0] - dot * nz
        nrm = np.sqrt(xx * xx + xy * xy + xz * xz)
        if nrm > 1e-12:
            xx /= nrm
            xy /= nrm
            xz /= nrm
        else:  # x_B along the normal: x_C = (y_B projected) x n
            dot = R[0, 1] * nx + R[1, 1] * ny + R[2, 1] * nz
            yx = R[0, 1] - dot * nx
            yy = R[1, 1] - dot * ny
            yz = R[2, 1] - dot * nz
            nrm = np.sqrt(yx * yx + yy * yy + yz * yz)
            yx /= nrm
            yy /= nrm
            yz /= nrm
            xx = yy * nz - yz * ny
            xy = yz * nx - yx * nz
            xz = yx * ny - yy * nx
        yx = ny * xz - nz * xy
        yy = nz * xx - nx * xz
        yz = nx * xy - ny * xx
        cx = sa[0] - radii[i] * nx
        cy = sa[1] - radii[i] * ny
        cz = sa[2] - radii[i] * nz
        for j in range(4):
            sx = (-1.0 if j == 0 or j == 3 else 1.0) * 0.5 * clen[i]
            sy = (-1.0 if j < 2 else 1.0) * 0.5 * cwid[i]
            corners[4 * i + j, 0] = cx + sx * xx + sy * yx
            corners[4 * i + j, 1] = cy + sx * xy + sy * yy
            corners[4 * i + j, 2] = cz + sx * xz + sy * yz
    k = _hull_chain(corners[:, 0].copy(), corners[:, 1].copy(), collinear_tol, hull_idx)
    for e in range(k):
        for c in range(3):
            verts[e, c] = corners[hull_idx[e], c]
    # net force (gravity and inertia)
    fr = np.empty(3)
    for c in range(3):
        fr[c] = -mass * acc[c]
    fr[2] -= mass * g
    fr_norm = np.sqrt(fr[0] * fr[0] + fr[1] * fr[1] + fr[2] * fr[2])
    line = np.empty(k)
    seg = np.empty(k)
    fasm = np.empty(k)
    nesm = np.empty(k)
    inside = True
    for e in range(k):
        q = (e + 1) % k
        ax = verts[q, 0] - verts[e, 0]
        ay = verts[q, 1] - verts[e, 1]
        az = verts[q, 2] - verts[e, 2]
        length2 = np.sqrt(ax * ax + ay * ay)
        ux = ax / length2
        uy = ay / length2
        rx = cog[0] - verts[e, 0]
        ry = cog[1] - verts[e, 1]
        line[e] = ux * ry - uy * rx
        if line[e] < 0.0:
            inside = False
            t = min(max(rx * ux + ry * uy, 0.0), length2)
            seg[e] = np.sqrt((rx - t * ux) ** 2 + (ry - t * uy) ** 2)
        else:
            seg[e] = np.inf
        # tipping axis and its normal l from the CoG
        length3 = np.sqrt(ax * ax + ay * ay + az * az)
        ax /= length3
        ay /= length3
        az /= length3
        wx = verts[q, 0] - cog[0]
        wy = verts[q, 1] - cog[1]
        wz = verts[q, 2] - cog[2]
        w_a = wx * ax + wy * ay + wz * az
        lx = wx - w_a * ax
        ly = wy - w_a * ay
        lz = wz - w_a * az
        l_norm = np.sqrt(lx * lx + ly * ly + lz * lz)
        f_a = fr[0] * ax + fr[1] * ay + fr[2] * az
        fx = fr[0] - f_a * ax
        fy = fr[1] - f_a * ay
        fz = fr[2] - f_a * az
        f_norm = np.sqrt(fx * fx + fy * fy + fz * fz)
        if l_norm > 0.0 and f_norm > 0.0:
            cos = (fx * lx + fy * ly + fz * lz) / (f_norm * l_norm)
            cos = min(1.0, max(-1.0, cos))
            # (f x l) . a
            triple = ((fy * lz - fz * ly) * ax + (fz * lx - fx * lz) * ay
                      + (fx * ly - fy * lx) * az)
            theta = np.arccos(cos) if triple < 0.0 else -np.arccos(cos)
            l_f = (lx * fx + ly * fy + lz * fz) / f_norm
            dx = -lx + l_f * fx / f_norm
            dy = -ly + l_f * fy / f_norm
            dz = -lz + l_f * fz / f_norm
            fasm[e] = theta * np.sqrt(dx * dx + dy * dy + dz * dz) * fr_norm
        else:
            fasm[e] = 0.0
        rise = l_norm * np.sqrt(max(0.0, 1.0 - az * az)) + lz
        nesm[e] = rise if line[e] >= 0.0 else -rise
    vals = line if inside else seg
    i_ssm = _kernel_first_min(vals, tie_tol)
    ssm = line[i_ssm] if inside else -seg[i_ssm]
    i_fasm = _kernel_first_min(fasm, tie_tol)
    i_nesm = _kernel_first_min(nesm, tie_tol)
    return ssm, fasm[i_fasm], nesm[i_nesm], i_ssm, i_fasm, i_nesm, k


@njit(cache=True)
def _kernel_first_min(values, tie_tol):
    lo = values[0]
    for v in values:
        lo = min(lo, v)
    tol = tie_tol * max(1.0, abs(lo))
    for i in range(values.shape[0]):
        if values[i] <= lo + tol:
            return i
    return 0


def stability_margins(
    machine: Machine,
    state: State,
    terrain: Terrain | None = None,
    acceleration_a: np.ndarray | None = None,
) -> StabilityMargins:
    """Static margin, FASM and NESM, fast enough for every control step.

    The same mathematics as :func:`stability_analysis` (no external force),
    compiled.

    Parameters
    ----------
    machine : Machine
    state : State
    terrain : Terrain, optional
        Default flat ground.
    acceleration_a : ndarray, shape (3,), m/s^2, in {A}, optional
        CoG acceleration for the FASM (default 0). Trusted (not checked).

    Returns
    -------
    StabilityMargins
    """
    terrain = _FLAT if terrain is None else terrain
    legs = machine.legs
    acc = _ZERO3 if acceleration_a is None else np.asarray(acceleration_a, dtype=float)
    s_b = sprocket_positions(machine, state.alpha, state.outrigger)
    s_a, _, normals = contact_planes(machine, state, terrain)
    verts = np.empty((16, 3))
    hull_idx = np.empty(16, dtype=np.int64)
    ssm, fasm, nesm, i_s, i_f, i_n, k = _margins_kernel(
        state.position_a, state.R_ab, s_b, s_a, normals, machine.hips_b, machine.sprocket_radii,
        np.array([leg.crawler_length for leg in legs]),
        np.array([leg.crawler_width for leg in legs]),
        np.array([leg.link_mass for leg in legs]),
        np.array([leg.crawler_mass for leg in legs]),
        machine.platform_mass, machine.payload_mass, machine.payload_position_b,
        acc, GRAVITY, COLLINEAR_TOL_M, TIE_TOL, verts, hull_idx,
    )
    j = (i_s + 1) % k
    edge = CriticalEdge(int(i_s), verts[i_s], verts[j],
                        (int(hull_idx[i_s]) // 4 + 1, int(hull_idx[j]) // 4 + 1))
    return StabilityMargins(float(ssm), float(fasm), float(nesm), edge, int(i_f), int(i_n), int(k))


_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


# ------------------------------------------------------------------- report and table


def _pyplot():
    from .plots import _pyplot as pyplot

    return pyplot()


_LEG_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple")
_DIRECTION_STYLES = ("-", "--", "-.", ":")  # symmetric machines overlay pairs of curves


def plot_support_polygon(result: StabilityResult, path: str | Path, title: str = "") -> None:
    """Top view of the patches, the support polygon, the CoG and the critical edge."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 6))
    poly = result.polygon
    for i in range(4):
        c = poly.patch_corners_a[i]
        ax.fill(c[:, 0], c[:, 1], color=_LEG_COLOURS[i], alpha=0.35,
                label=f"patch {i + 1}")
        ax.annotate(str(i + 1), poly.patch_centres_a[i, :2], ha="center", va="center")
    v = np.vstack([poly.vertices_a, poly.vertices_a[:1]])
    ax.plot(v[:, 0], v[:, 1], "k-", lw=1.2, label="support polygon")
    ce = result.critical_edge
    ax.plot([ce.start_a[0], ce.end_a[0]], [ce.start_a[1], ce.end_a[1]], "r-", lw=3,
            label=f"critical edge (margin {result.static_margin_m:.3f} m)")
    cog = result.mass.cog_a
    ax.plot(cog[0], cog[1], "k*", ms=14, label="centre of gravity")
    H = result.heading_ah
    span = 0.25 * float(np.ptp(poly.vertices_a[:, 0]) + np.ptp(poly.vertices_a[:, 1]))
    ax.annotate("", xy=cog[:2] + span * H[:2, 0], xytext=cog[:2],
                arrowprops={"arrowstyle": "->", "color": "grey"})
    ax.set_aspect("equal")
    ax.set_xlabel("x_A [m]")
    ax.set_ylabel("y_A [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or f"Support polygon seen from above ({result.status})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_tilt_sweep(sweep: TiltSweep, path: str | Path, title: str = "") -> None:
    """Static margin against ground tilt in the four directions, tip-over angles marked."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    deg = np.degrees(sweep.tilts_rad)
    for j, name in enumerate(DIRECTIONS):
        colour = f"C{j}"
        angle = math.degrees(sweep.tipover.as_array()[j])
        ax.plot(deg, sweep.margins_m[j], _DIRECTION_STYLES[j], color=colour, lw=1.8,
                label=f"{name} (tips at {angle:.1f} deg)")
        if deg[0] <= angle <= deg[-1]:
            ax.axvline(angle, color=colour, ls=":", lw=0.9)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("ground tilt [deg]")
    ax.set_ylabel("static margin along gravity [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "Static margin against ground tilt")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_outrigger_sweep(sweep: OutriggerSweep, path: str | Path, title: str = "") -> None:
    """Margins and tip-over angles against track width (outrigger extension)."""
    plt = _pyplot()
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    w = sweep.track_width_m
    ax0.plot(w, sweep.static_margin_m, "k-", lw=1.6, label="static margin")
    ax0.plot(w, sweep.lateral_margin_m, "C0--", lw=1.4, label="lateral margin (side edges)")
    ax0.set_ylabel("margin [m]")
    ax0.legend(loc="best", fontsize=8)
    for j, name in enumerate(DIRECTIONS):
        ax1.plot(w, np.degrees(sweep.tipover_rad[:, j]), _DIRECTION_STYLES[j], color=f"C{j}",
                 lw=1.8, label=name)
    ax1.set_ylabel("tip-over angle [deg]")
    ax1.set_xlabel("track width [m]")
    ax1.legend(loc="best", fontsize=8)
    for ax in (ax0, ax1):
        ax.grid(True, alpha=0.3)
    e = sweep.outriggers_m.mean(axis=1)
    if np.ptp(w) > 0 and np.ptp(e) > 0:
        slope, offset = np.polyfit(w, e, 1)  # track width is affine in the extensions
        top = ax0.secondary_xaxis("top", functions=(lambda x: slope * x + offset,
                                                    lambda x: (x - offset) / slope))
        top.set_xlabel("outrigger extension (mean) [m]")
    fig.suptitle(title or "Stability against track width")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _summary(result: StabilityResult, machine: Machine, state: State) -> dict[str, Any]:
    tip = result.tipover
    return {
        "machine": machine.name,
        "state": {
            "position_a": state.position_a.tolist(),
            "rpy_deg": np.degrees(state.rpy).tolist(),
            "alpha_deg": np.degrees(state.alpha).tolist(),
            "outrigger_m": state.outrigger.tolist(),
        },
        "mass_kg": result.mass.total_mass,
        "cog": result.mass.cog_a.tolist(),
        "cog_b": result.mass.cog_b.tolist(),
        "support_polygon": result.polygon.vertices_a.tolist(),
        "support_polygon_legs": (result.polygon.vertex_legs + 1).tolist(),
        "static_margin_m": result.static_margin_m,
        "edge_margins_m": result.static.edge_margins_m.tolist(),
        "fasm": result.fasm,
        "fasm_unit": "N m",
        "fasm_angle_deg": math.degrees(float(np.min(result.force_angle.angles_rad))),
        "fasm_critical_edge": result.force_angle.critical_edge.index,
        "net_force_n": result.force_angle.net_force_a.tolist(),
        "nesm_m": result.nesm_m,
        "nesm_critical_edge": result.energy.critical_edge.index,
        "critical_edge": result.critical_edge.as_dict(),
        "tipover_angles_deg": tip.as_dict_deg(),
        "tipover_critical_edges": dict(zip(DIRECTIONS, tip.critical_edges, strict=True)),
        "tipover_axes": {d: tip.axes_a[j].tolist() for j, d in enumerate(DIRECTIONS)},
        "contact_gaps_m": result.polygon.contact_gaps_m.tolist(),
        "margin_threshold_m": result.margin_threshold_m,
        "status": result.status,
        "flags": list(result.flags),
    }


def stability_report(
    machine: Machine,
    state: State,
    terrain: Terrain | None = None,
    *,
    out_dir: str | Path,
    acceleration_a: np.ndarray | None = None,
    external_force: ExternalForce | None = None,
) -> dict[str, Any]:
    """Compute the stability measures and write them with plots into ``out_dir``.

    Writes (atomically: all or nothing) ``stability.json``,
    ``support_polygon.png``, ``margin_tilt.png`` and ``margin_outrigger.png``.

    Parameters
    ----------
    machine : Machine
    state : State
        Used as given; see :func:`rest_on_terrain` to set the crawlers on the
        ground first.
    terrain : Terrain, optional
        Default flat ground.
    out_dir : str or Path
        Output folder (replaced as a whole on success).
    acceleration_a : ndarray, shape (3,), m/s^2, in {A}, optional
    external_force : ExternalForce, optional

    Returns
    -------
    dict
        The content of ``stability.json`` (see ``docs/stability.md``).
    """
    check_output_dir(out_dir)
    result = stability_analysis(machine, state, terrain, acceleration_a=acceleration_a,
                                external_force=external_force)
    tilt = tilt_sweep(machine, state, terrain=terrain)
    outr = outrigger_sweep(machine, state, terrain=terrain)
    data = _summary(result, machine, state)
    axle = tipover_angles(machine, state, terrain, support="axle")
    data["tipover_angles_axle_deg"] = {d: float(np.degrees(getattr(axle, d))) for d in DIRECTIONS}
    data["tipover_angles_axle_note"] = (
        "crawlers pivoting freely about their axles (passive pitch and roll joints): "
        "tipping about the downhill sprocket centres, capped where a crawler rolls onto "
        "its own edge; this is what the MuJoCo plant shows (docs/stability.md)")
    data["acceleration_a"] = (None if acceleration_a is None
                              else _check_vector(acceleration_a, "acceleration_a").tolist())
    data["external_force"] = (None if external_force is None else {
        "force_a": external_force.force_a.tolist(), "point_a": external_force.point_a.tolist()})
    data["tilt_sweep"] = {
        "tilt_deg": np.degrees(tilt.tilts_rad).tolist(),
        "margin_m": {d: tilt.margins_m[j].tolist() for j, d in enumerate(DIRECTIONS)},
    }
    data["outrigger_sweep"] = {
        "outrigger_m": outr.outriggers_m.tolist(),
        "track_width_m": outr.track_width_m.tolist(),
        "static_margin_m": outr.static_margin_m.tolist(),
        "lateral_margin_m": outr.lateral_margin_m.tolist(),
        "tipover_angles_deg": {d: np.degrees(outr.tipover_rad[:, j]).tolist()
                               for j, d in enumerate(DIRECTIONS)},
    }
    files = ["stability.json", "support_polygon.png", "margin_tilt.png", "margin_outrigger.png"]
    data["files"] = files
    with atomic_output_dir(out_dir) as tmp:
        write_json(tmp / files[0], data)
        plot_support_polygon(result, tmp / files[1], f"Support polygon: {machine.name}")
        plot_tilt_sweep(tilt, tmp / files[2], f"Static margin against ground tilt: {machine.name}")
        plot_outrigger_sweep(outr, tmp / files[3], f"Stability against track width: {machine.name}")
    return data


def format_table(result: StabilityResult) -> str:
    """The stability measures as a plain-text terminal table.

    Parameters
    ----------
    result : StabilityResult

    Returns
    -------
    str
    """
    from io import StringIO

    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"Rollover stability: {result.status}", show_lines=False)
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_column("unit")
    table.add_column("critical edge (legs)")

    def legs(edge: CriticalEdge) -> str:
        return f"{edge.index} ({edge.legs[0]}-{edge.legs[1]})"

    def edge_of(index: int) -> str:
        return legs(_critical(result.polygon, index)) if index >= 0 else "(other corners)"

    cog = np.round(result.mass.cog_a, 3) + 0.0  # no "-0.000"
    table.add_row("mass", f"{result.mass.total_mass:.1f}", "kg", "")
    table.add_row("centre of gravity {A}", f"{cog[0]:.3f}, {cog[1]:.3f}, {cog[2]:.3f}", "m", "")
    table.add_row("static margin", f"{result.static_margin_m:.3f}", "m",
                  legs(result.critical_edge))
    table.add_row("force-angle measure", f"{result.fasm:.4g}", "N m",
                  legs(result.force_angle.critical_edge))
    table.add_row("energy margin (NESM)", f"{result.nesm_m:.3f}", "m",
                  legs(result.energy.critical_edge))
    for j, name in enumerate(DIRECTIONS):
        table.add_row(f"tip-over angle {name}",
                      f"{math.degrees(result.tipover.as_array()[j]):.2f}", "deg",
                      edge_of(result.tipover.critical_edges[j]))
    if result.flags:
        table.add_row("flags", ", ".join(result.flags), "", "")
    buf = StringIO()
    Console(file=buf, width=100, color_system=None, force_terminal=False).print(table)
    return buf.getvalue()
