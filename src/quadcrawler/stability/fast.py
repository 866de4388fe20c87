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
from .support import COLLINEAR_TOL_M, FLAT_GROUND, TIE_TOL

__all__ = ["StabilityMargins", "stability_margins"]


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
    terrain = FLAT_GROUND if terrain is None else terrain
    acc = _ZERO3 if acceleration_a is None else np.asarray(acceleration_a, dtype=float)
    s_b = sprocket_positions(machine, state.alpha, state.outrigger)
    s_a, _, normals = contact_planes(machine, state, terrain)
    verts = np.empty((16, 3))
    hull_idx = np.empty(16, dtype=np.int64)
    ssm, fasm, nesm, i_s, i_f, i_n, k = _compiled.kernels().margins_kernel(
        ro(state.position_a), ro(state.R_ab), ro(s_b), ro(s_a), ro(normals),
        ro(machine_params(machine, state.outrigger)), ro(mass_params(machine)), ro(acc),
        COLLINEAR_TOL_M, TIE_TOL, verts, hull_idx,
    )
    j = (i_s + 1) % k
    edge = CriticalEdge(int(i_s), verts[i_s], verts[j],
                        (int(hull_idx[i_s]) // 4 + 1, int(hull_idx[j]) // 4 + 1))
    return StabilityMargins(float(ssm), float(fasm), float(nesm), edge, int(i_f), int(i_n), int(k))


_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


