"""The no-slip rows of a pose on a terrain, compiled: :func:`no_slip_rows`.

The rows the stepped kinematic engine
(:class:`~quadcrawler.engines.kinematic.stepped.KinematicEngine`) fits its twist to
and the controller builds its QP on (:mod:`quadcrawler.control.ground_inputs`, with
the estimated support plane for the terrain). The kernel is
:func:`quadcrawler._kernels.rows_kernel`; numba is imported with this module, not
with ``import quadcrawler``.
"""

from __future__ import annotations

import numpy as np

from ._kernels import machine_params, rows_kernel
from .machine import Machine
from .state import State
from .terrain import Terrain

__all__ = ["no_slip_rows"]


def no_slip_rows(machine: Machine, state: State, terrain: Terrain,
                 params: np.ndarray | None = None) -> np.ndarray:
    """The no-slip rows (x_C, y_C, z_C per leg) of ``state`` on ``terrain``.

    In terms of z = [v_b (3), w_b (3), alpha_dot (4)]: ``A[i, j]`` is
    ``e_j . (v + w x s_i + J_alpha_i alpha_dot_i)`` with ``e_j`` the j-th axis of
    {C_i} in {B} (paper eqs. 5 and 12 without the sprocket column).

    Parameters
    ----------
    machine : Machine
    state : State
        Pose of {B} in {A}, hip angles, outriggers.
    terrain : Terrain
        The ground the contact frames sit on.
    params : ndarray, optional
        :func:`quadcrawler._params.machine_params` of ``machine``, when the caller
        holds it (computed otherwise).

    Returns
    -------
    ndarray, shape (4, 3, 10)
    """
    P = machine_params(machine) if params is None else params
    kind, tparams = terrain.kernel_params()
    A = np.empty((4, 3, 10))
    rows_kernel(state.R_ab, state.position_a, state.alpha, state.outrigger, P, int(kind),
                np.ascontiguousarray(tparams, dtype=float), A)
    return A
