"""Compiled stability margins for control loops: :func:`stability_margins`.

The same mathematics as the plain path (``measures.py``), held to it by the
tests. The kernels are in ``_stability_kernels.py`` (also called from the
controller's compiled step, ``control/_kernels.py``); this module calls them
through :mod:`quadcrawler._compiled`, so it imports numba only when the
install-time build is absent or out of date.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import _compiled
from .._arrays import readonly_view as ro
from .._params import machine_params, mass_params
from ..kinematics import contact_planes, sprocket_positions
from ..machine import Machine
from ..state import State
from ..terrain import Terrain
from .measures import CriticalEdge
from .support import COLLINEAR_TOL_M, FLAT_GROUND, SUPPORTS, TIE_TOL

__all__ = ["StabilityMargins", "margins_along_run", "stability_margins"]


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
    support : str
        The support model the margins were computed on (:data:`.support.SUPPORTS`).
    roll_over_margin_rad : float, rad
        The smallest tilt left before a crawler on its free hinges rolls over its own
        patch edge (atan(W / 2r) across, atan(L / 2r) along, less the tilt of gravity
        from its patch normal; :func:`quadcrawler._stability_kernels.roll_over_kernel`).
        Computed for either support model (it is the crawler's, not the polygon's).
    """

    static_margin_m: float
    fasm: float
    nesm_m: float
    critical_edge: CriticalEdge
    fasm_edge: int
    nesm_edge: int
    n_edges: int
    support: str = "patch"
    roll_over_margin_rad: float = float("nan")


def stability_margins(
    machine: Machine,
    state: State,
    terrain: Terrain | None = None,
    acceleration_a: np.ndarray | None = None,
    support: str = "patch",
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
    support : str
        ``"patch"`` (rigid crawlers: the patch rectangles carry the machine, the
        default, as :func:`stability_analysis`) or ``"axle"`` (crawlers on free pitch
        and roll hinges: each carries the machine at its sprocket centre; what the
        controller's interlock uses, docs/control.md).

    Returns
    -------
    StabilityMargins
    """
    if support not in SUPPORTS:
        raise ValueError(f"support must be one of {SUPPORTS}, got {support!r}")
    terrain = FLAT_GROUND if terrain is None else terrain
    acc = _ZERO3 if acceleration_a is None else np.asarray(acceleration_a, dtype=float)
    s_b = sprocket_positions(machine, state.alpha, state.outrigger)
    s_a, _, normals = contact_planes(machine, state, terrain)
    verts = np.empty((16, 3))
    hull_idx = np.empty(16, dtype=np.int64)
    P = machine_params(machine, state.outrigger)
    ssm, fasm, nesm, i_s, i_f, i_n, k = _compiled.kernels().margins_kernel(
        ro(state.position_a), ro(state.R_ab), ro(s_b), ro(s_a), ro(normals),
        ro(P), ro(mass_params(machine)), ro(acc),
        COLLINEAR_TOL_M, TIE_TOL, 1 if support == "axle" else 0, verts, hull_idx,
    )
    j = (i_s + 1) % k
    edge = CriticalEdge(int(i_s), verts[i_s], verts[j],
                        (int(hull_idx[i_s]) // 4 + 1, int(hull_idx[j]) // 4 + 1))
    return StabilityMargins(float(ssm), float(fasm), float(nesm), edge, int(i_f), int(i_n), int(k),
                            support, float(roll_over_margin(state.R_ab, normals, P)))


def margins_along_run(machine: Machine, position_a: np.ndarray, R_ab: np.ndarray,
                      alpha: np.ndarray, outrigger: np.ndarray, terrain: Terrain | None = None,
                      support: str = "patch") -> tuple[np.ndarray, np.ndarray]:
    """The static margin and the crawlers' roll-over margin of every state of a run, in
    one compiled call (:func:`quadcrawler._stability_kernels.margins_along`).

    What :func:`stability_margins` gives state by state (at rest: no acceleration), for
    a recorded run, e.g. the passive machine's (its margins decide nothing).

    Parameters
    ----------
    machine : Machine
    position_a : ndarray, shape (n, 3), m
    R_ab : ndarray, shape (n, 3, 3)
    alpha : ndarray, shape (n, 4), rad
    outrigger : ndarray, shape (4,), m
        The run's outriggers (held for the whole run).
    terrain : Terrain, optional
        Default flat ground.
    support : str
        ``"patch"`` or ``"axle"`` (:func:`stability_margins`).

    Returns
    -------
    static_margin_m, roll_over_margin_rad : ndarray, shape (n,)
    """
    from .._stability_kernels import margins_along

    if support not in SUPPORTS:
        raise ValueError(f"support must be one of {SUPPORTS}, got {support!r}")
    terrain = FLAT_GROUND if terrain is None else terrain
    p = np.ascontiguousarray(position_a, dtype=float).reshape(-1, 3)
    n = p.shape[0]
    R = np.ascontiguousarray(R_ab, dtype=float).reshape(n, 3, 3)
    a = np.ascontiguousarray(alpha, dtype=float).reshape(n, 4)
    e = np.ascontiguousarray(outrigger, dtype=float).reshape(4)
    tkind, tparams = terrain.kernel_params()
    static, roll = np.empty(n), np.empty(n)
    margins_along(p, R, a, e, machine_params(machine, e), mass_params(machine), tkind,
                  np.ascontiguousarray(tparams, dtype=float), COLLINEAR_TOL_M, TIE_TOL,
                  1 if support == "axle" else 0, static, roll)
    return static, roll


def roll_over_margin(R_ab: np.ndarray, normals_a: np.ndarray, params: np.ndarray) -> float:
    """:func:`quadcrawler._stability_kernels.roll_over_kernel` (rad), plain NumPy.

    Parameters
    ----------
    R_ab : ndarray, shape (3, 3)
    normals_a : ndarray, shape (4, 3)
        Patch normals, in {A}.
    params : ndarray, shape (4, NP)
        The machine's packing (:func:`quadcrawler._params.machine_params`).
    """
    from .._params import P_CLEN, P_CWID, P_RAD
    from ..kinematics import contact_frames

    R_cb, _ = contact_frames(R_ab, normals_a)
    R_ac = R_ab @ np.swapaxes(R_cb, -1, -2)  # columns x_C, y_C, n in {A}
    nz = R_ac[:, 2, 2]
    r = params[:, P_RAD]
    across = np.arctan(0.5 * params[:, P_CWID] / r) - np.arctan2(np.abs(R_ac[:, 2, 1]), nz)
    along = np.arctan(0.5 * params[:, P_CLEN] / r) - np.arctan2(np.abs(R_ac[:, 2, 0]), nz)
    return float(min(across.min(), along.min()))


_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


