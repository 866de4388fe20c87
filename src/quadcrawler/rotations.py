"""Rotations and the SO(3) tools the model and the integrator need.

Orientation convention (SPEC section 1): ``R_ab = Rz(yaw) Ry(pitch) Rx(roll)``,
the ZYX roll-pitch-yaw angles in radians. ``R_ab`` maps a vector expressed in
{B} to its expression in {A}.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["matrix_to_rpy", "rpy_to_matrix", "skew"]


def skew(p: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix S(p) with ``S(p) @ q == cross(p, q)``.

    Parameters
    ----------
    p : ndarray, shape (..., 3)

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    p = np.asarray(p, dtype=float)
    out = np.zeros((*p.shape[:-1], 3, 3))
    out[..., 0, 1] = -p[..., 2]
    out[..., 0, 2] = p[..., 1]
    out[..., 1, 0] = p[..., 2]
    out[..., 1, 2] = -p[..., 0]
    out[..., 2, 0] = -p[..., 1]
    out[..., 2, 1] = p[..., 0]
    return out


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """``R_ab`` from roll, pitch, yaw (rad), shape (..., 3) -> (..., 3, 3)."""
    rpy = np.asarray(rpy, dtype=float)
    return Rotation.from_euler("ZYX", rpy[..., ::-1]).as_matrix()


def matrix_to_rpy(R_ab: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad) of ``R_ab``, shape (..., 3, 3) -> (..., 3).

    Pitch lies in [-pi/2, pi/2]; roll and yaw in (-pi, pi].
    """
    return Rotation.from_matrix(np.asarray(R_ab, dtype=float)).as_euler("ZYX")[..., ::-1]
