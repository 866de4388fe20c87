"""Rotations and the SO(3) tools: the one home of every rotation helper in the package.

Orientation convention (docs/conventions.md section 1): ``R_ab = Rz(yaw) Ry(pitch) Rx(roll)``,
the ZYX roll-pitch-yaw angles in radians. ``R_ab`` maps a vector expressed in
{B} to its expression in {A}.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "axis_angle_matrix",
    "axis_angle_quat",
    "cross3",
    "cross_rows",
    "expm_so3",
    "log_so3",
    "matrix_to_quat",
    "matrix_to_rpy",
    "roll_pitch",
    "rot_z",
    "rpy_to_matrix",
    "skew",
    "vector_quat",
    "wrap_angle",
    "yaw_of",
]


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
    """``R_ab = Rz(yaw) Ry(pitch) Rx(roll)`` from roll, pitch, yaw, rad: (..., 3) -> (..., 3, 3)."""
    rpy = np.asarray(rpy, dtype=float)
    cr, sr = np.cos(rpy[..., 0]), np.sin(rpy[..., 0])
    cp, sp = np.cos(rpy[..., 1]), np.sin(rpy[..., 1])
    cy, sy = np.cos(rpy[..., 2]), np.sin(rpy[..., 2])
    R = np.empty((*rpy.shape[:-1], 3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def matrix_to_rpy(R_ab: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad) of ``R_ab``, shape (..., 3, 3) -> (..., 3).

    Pitch lies in [-pi/2, pi/2]; roll and yaw in (-pi, pi]. At pitch = +-pi/2
    (gimbal lock) roll is set to 0 and yaw carries the whole rotation about z.
    """
    R = np.asarray(R_ab, dtype=float)
    s = np.clip(-R[..., 2, 0], -1.0, 1.0)
    pitch = np.arcsin(s)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    lock = np.abs(s) > 1.0 - 1e-12
    if np.any(lock):
        roll = np.where(lock, 0.0, roll)
        yaw = np.where(lock, np.arctan2(-R[..., 0, 1], R[..., 1, 1]), yaw)
    return np.stack([roll, pitch, yaw], axis=-1)


def roll_pitch(R_ab: np.ndarray) -> tuple[float, float]:
    """Roll and pitch (rad) of one ``R_ab = Rz(yaw) Ry(pitch) Rx(roll)``, shape (3, 3).

    Cheaper than :func:`matrix_to_rpy` for one matrix (a control step's need);
    pitch in [-pi/2, pi/2], roll in (-pi, pi].
    """
    pitch = -math.asin(max(-1.0, min(1.0, float(R_ab[2, 0]))))
    roll = math.atan2(float(R_ab[2, 1]), float(R_ab[2, 2]))
    return roll, pitch


def yaw_of(R_ab: np.ndarray) -> float:
    """Yaw (rad, in (-pi, pi]) of one ``R_ab``: the heading of x_B seen from above."""
    return math.atan2(float(R_ab[1, 0]), float(R_ab[0, 0]))


def wrap_angle(a: float) -> float:
    """An angle (rad) wrapped into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def rot_z(yaw: float) -> np.ndarray:
    """Rz(yaw), shape (3, 3)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def expm_so3(w: np.ndarray) -> np.ndarray:
    """The rotation exp(S(w)) by Rodrigues' formula.

    Parameters
    ----------
    w : ndarray, shape (3,), rad
        Rotation vector.

    Returns
    -------
    ndarray, shape (3, 3)
    """
    th = math.sqrt(float(w @ w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / th**2) * (K @ K)


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about ``axis`` (any length), shape (3, 3)."""
    axis = np.asarray(axis, dtype=float)
    return expm_so3(axis / np.linalg.norm(axis) * angle)


def axis_angle_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation by ``angle`` (rad) about ``axis``."""
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return np.array([math.cos(angle / 2.0), *(math.sin(angle / 2.0) * axis)])


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix, shape (3, 3)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()
    q = np.array([w, x, y, z])
    return -q if w < 0.0 else q


def vector_quat(n: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) of the smallest rotation taking world z to the direction ``n``."""
    n = np.asarray(n, dtype=float) / np.linalg.norm(n)
    axis = np.cross([0.0, 0.0, 1.0], n)
    sa = float(np.linalg.norm(axis))
    if sa < 1e-15:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return axis_angle_quat(axis, math.atan2(sa, float(n[2])))


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (the same products as ``np.cross``, without its axis
    handling: cheaper in a per-sample loop)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of two (n, 3) arrays (cheaper than ``np.cross`` for small n)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of rotation matrices (the inverse of ``expm_so3``), (..., 3, 3) -> (..., 3).

    Valid for angles below pi (the sample-to-sample rotations here are tiny).
    """
    vee = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                          R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = np.linalg.norm(vee, axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    th = np.arctan2(s, c)
    small = s < 1e-8
    scale = np.where(small, 1.0 + th**2 / 6.0, th / np.where(small, 1.0, s))
    return vee * scale[..., None]
