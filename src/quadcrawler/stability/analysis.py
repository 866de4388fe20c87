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

Frames: {A} world (z up), {B} platform (docs/conventions.md section 1). The heading frame
{H} has z up and x along x_B projected on the horizontal.

Two paths compute the margins: the plain one (:func:`stability_analysis` and
the functions it calls; NumPy and ``scipy.spatial.ConvexHull``) and a
compiled one for control loops (:func:`stability_margins`); the tests hold
them together to round-off.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..kinematics import sprocket_positions
from ..machine import Machine
from ..state import State
from ..terrain import FlatTerrain, Terrain
from .measures import (
    CriticalEdge,
    EnergyMargin,
    ExternalForce,
    ForceAngleMargin,
    StaticMargin,
    TipoverAngles,
    fasm_of_polygon,
    heading_frame,
    nesm_of_polygon,
    net_force,
    polygon_margin_2d,
    static_of_polygon,
    tilted_gravity,
    tipover_of_polygon,
    unit_vector,
)
from .support import (
    CONTACT_GAP_TOL_M,
    DIRECTIONS,
    FLAT_GROUND,
    MassModel,
    SupportPolygon,
    hull_2d,
    mass_model,
    patch_corners,
    support_polygon,
)

if TYPE_CHECKING:
    from ..scenario import Scenario

__all__ = [
    "OutriggerSweep",
    "StabilityResult",
    "TiltSweep",
    "outrigger_sweep",
    "rest_on_terrain",
    "stability_analysis",
    "start_state",
    "tilt_sweep",
]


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
    terrain = FLAT_GROUND if terrain is None else terrain
    mm = mass_model(machine, state)
    polygon = support_polygon(machine, state, terrain)
    static = static_of_polygon(polygon, mm.cog_a)
    f_r, n_r = net_force(mm.total_mass, mm.cog_a, acceleration_a, external_force)
    fasm = fasm_of_polygon(polygon, mm.cog_a, f_r, n_r)
    energy = nesm_of_polygon(polygon, mm.cog_a, static.edge_margins_m)
    tip = tipover_of_polygon(polygon, mm.cog_a, state.R_ab, static.inside)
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
    terrain = FLAT_GROUND if terrain is None else terrain
    s_b = sprocket_positions(machine, state.alpha, state.outrigger)
    s_a = state.position_a + s_b @ state.R_ab.T
    dz = float(np.max(terrain.height(s_a[:, :2]) + machine.sprocket_radii - s_a[:, 2]))
    return State(state.position_a + np.array([0.0, 0.0, dz]), state.R_ab, state.alpha,
                 state.beta, state.outrigger)


ARGUMENT = "<argument>"
"""The ``file`` an :class:`InputError` names for a value given on the command line."""


def start_state(
    machine: Machine,
    scenario: Scenario | None = None,
    *,
    alpha_deg: Sequence[float] | None = None,
    rpy_deg: Sequence[float] | None = None,
    outrigger: Sequence[float] | None = None,
) -> tuple[State, Terrain]:
    """The state and terrain a stability analysis starts from, checked.

    Without a scenario: the given angles and attitude (defaults: 60 deg legs
    clipped to their limits, level), the lowest crawler resting on flat
    ground. With one: its terrain and start, settled on the terrain unless
    the angles or the attitude are overridden.

    Parameters
    ----------
    machine : Machine
    scenario : Scenario, optional
        Its ``machine`` is replaced by ``machine``.
    alpha_deg : sequence of 4 floats, deg, optional
        Leg joint angles (default: the scenario's, else 60).
    rpy_deg : sequence of 3 floats, deg, optional
        Roll, pitch, yaw of the platform (default: the scenario's, else 0).
    outrigger : sequence of 4 floats, m, optional
        Outrigger extensions (default: the machine's).

    Returns
    -------
    (State, Terrain)

    Raises
    ------
    InputError
        Non-finite values, angles or outriggers outside the machine's limits,
        pitch beyond +-89 deg (named as command-line arguments).
    """
    import dataclasses

    from ..contact import initial_state

    for name, values in (("--alpha-deg", alpha_deg), ("--rpy-deg", rpy_deg),
                         ("--outrigger", outrigger)):
        if values is not None and not all(math.isfinite(v) for v in values):
            raise InputError("must be finite numbers", file=ARGUMENT, key=name, value=values)
    if scenario is not None:
        scenario = dataclasses.replace(scenario, machine=machine)
    if alpha_deg is not None:
        alpha = np.radians(np.asarray(alpha_deg, dtype=float))
    elif scenario is not None:
        alpha = scenario.initial_alpha
    else:
        alpha = np.clip(np.radians(60.0), machine.alpha_lower, machine.alpha_upper)
    bad = (alpha < machine.alpha_lower) | (alpha > machine.alpha_upper)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        lo, hi = np.degrees(machine.legs[i].alpha_limits)
        raise InputError(f"leg {i + 1} outside its alpha_limits_deg [{lo:g}, {hi:g}]",
                         file=ARGUMENT, key="--alpha-deg", value=alpha_deg)
    ext = machine.outriggers if outrigger is None else np.asarray(outrigger, dtype=float)
    for i, leg in enumerate(machine.legs):
        lo, hi = leg.outrigger_limits
        if not lo <= ext[i] <= hi:
            raise InputError(f"leg {i + 1} outside its outrigger_limits [{lo:g}, {hi:g}]",
                             file=ARGUMENT, key="--outrigger", value=outrigger)
    if rpy_deg is not None:
        rpy = np.radians(np.asarray(rpy_deg, dtype=float))
    else:
        rpy = scenario.initial_rpy if scenario is not None else np.zeros(3)
    if abs(rpy[1]) >= math.radians(89.0):
        raise InputError("pitch must lie within (-89, 89) deg", file=ARGUMENT,
                         key="--rpy-deg", value=rpy_deg)
    if np.any(np.abs(rpy) > math.pi):  # as a scenario's initial.rpy_deg
        raise InputError("roll and yaw must lie within [-180, 180] deg", file=ARGUMENT,
                         key="--rpy-deg", value=rpy_deg)
    if scenario is not None:
        scenario = dataclasses.replace(
            scenario, initial_alpha=alpha, initial_rpy=rpy, initial_outrigger=ext,
            settle=scenario.settle and alpha_deg is None and rpy_deg is None,
        )
        return initial_state(scenario), scenario.terrain
    terrain = FlatTerrain()
    state = rest_on_terrain(machine, State.from_rpy(machine, alpha, rpy, outrigger=ext), terrain)
    return state, terrain


# ------------------------------------------------------------------------------ sweeps


def _margin_along(corners: np.ndarray, cog_a: np.ndarray, g_hat: np.ndarray,
                  x_ref: np.ndarray) -> float:
    """Static margin seen along the gravity direction ``g_hat`` (hull recomputed)."""
    up = -g_hat
    e1 = x_ref - (x_ref @ up) * up
    e1 /= np.linalg.norm(e1)
    basis = np.stack([e1, np.cross(up, e1)], axis=1)  # (3, 2), CCW seen from "up"
    pts = corners.reshape(-1, 3) @ basis
    idx = hull_2d(pts)
    margin, _, _ = polygon_margin_2d(pts[idx], cog_a @ basis)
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
    heading frame (see :func:`~quadcrawler.stability.measures.tipover_angles`).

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
    terrain = FLAT_GROUND if terrain is None else terrain
    mm = mass_model(machine, state)
    corners = patch_corners(machine, state, terrain)[0]
    polygon = support_polygon(machine, state, terrain)
    inside = static_of_polygon(polygon, mm.cog_a).inside
    tip = tipover_of_polygon(polygon, mm.cog_a, state.R_ab, inside)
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
    terrain = FLAT_GROUND if terrain is None else terrain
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
        static = static_of_polygon(polygon, mm.cog_a)
        margin[k] = static.margin_m
        # edges whose outward normal points mostly along +-y_H are the side edges
        a_hat, _ = unit_vector(np.roll(polygon.vertices_a, -1, axis=0) - polygon.vertices_a)
        side = np.abs(a_hat @ heading[:, 0]) > np.abs(a_hat @ heading[:, 1])
        lateral[k] = float(np.min(static.edge_margins_m[side])) if np.any(side) else np.nan
        tip[k] = tipover_of_polygon(polygon, mm.cog_a, st.R_ab, static.inside).as_array()
    return OutriggerSweep(e, track, margin, lateral, tip)
