"""The machine state, kept apart from the immutable machine description."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._arrays import frozen
from .machine import Machine
from .rotations import matrix_to_rpy, rpy_to_matrix

__all__ = ["State", "pack_rates", "unpack_rates"]




@dataclass(frozen=True, eq=False)
class State:
    """Pose and joint positions of the machine at one instant.

    Attributes
    ----------
    position_a : ndarray, shape (3,), m, in {A}
        Position of the {B} origin (platform centre of gravity).
    R_ab : ndarray, shape (3, 3)
        Attitude of {B} in {A}.
    alpha : ndarray, shape (4,), rad
        Leg joint angles, leg order.
    beta : ndarray, shape (4,), rad
        Sprocket angles, leg order.
    outrigger : ndarray, shape (4,), m
        Outrigger extensions e_i.
    """

    position_a: np.ndarray
    R_ab: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray = field(default_factory=lambda: np.zeros(4))
    outrigger: np.ndarray = field(default_factory=lambda: np.zeros(4))

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "position_a", frozen(self.position_a, (3,)))
        put(self, "R_ab", frozen(self.R_ab, (3, 3)))
        put(self, "alpha", frozen(self.alpha, (4,)))
        put(self, "beta", frozen(self.beta, (4,)))
        put(self, "outrigger", frozen(self.outrigger, (4,)))

    @classmethod
    def from_arrays(cls, position_a: np.ndarray, R_ab: np.ndarray, alpha: np.ndarray,
                    beta: np.ndarray, outrigger: np.ndarray) -> State:
        """A state from float arrays already of the fields' shapes (an engine's own
        state, each step): each copied and made read-only, without the reshapes and
        conversions of the constructor (the caller vouches for shape and dtype)."""
        st = object.__new__(cls)
        put = object.__setattr__
        for name, a in (("position_a", position_a), ("R_ab", R_ab), ("alpha", alpha),
                        ("beta", beta), ("outrigger", outrigger)):
            c = a.copy()
            c.flags.writeable = False
            put(st, name, c)
        return st

    @classmethod
    def from_rpy(
        cls,
        machine: Machine,
        alpha: np.ndarray | list[float],
        rpy: np.ndarray | list[float] = (0.0, 0.0, 0.0),
        position_a: np.ndarray | list[float] = (0.0, 0.0, 0.0),
        beta: np.ndarray | list[float] | None = None,
        outrigger: np.ndarray | list[float] | None = None,
    ) -> State:
        """A state from roll, pitch, yaw (rad); outriggers default to the machine's."""
        return cls(
            position_a=np.asarray(position_a, dtype=float),
            R_ab=rpy_to_matrix(np.asarray(rpy, dtype=float)),
            alpha=np.asarray(alpha, dtype=float),
            beta=np.zeros(4) if beta is None else np.asarray(beta, dtype=float),
            outrigger=machine.outriggers if outrigger is None else np.asarray(outrigger, float),
        )

    @property
    def rpy(self) -> np.ndarray:
        """Roll, pitch, yaw of {B}, rad, shape (3,)."""
        return matrix_to_rpy(self.R_ab)


def pack_rates(alpha_rate: np.ndarray, sprocket_rate: np.ndarray) -> np.ndarray:
    """q_dot = [alpha_dot_1, beta_dot_1, ..., alpha_dot_4, beta_dot_4], shape (..., 8), rad/s."""
    alpha_rate = np.asarray(alpha_rate, dtype=float)
    sprocket_rate = np.asarray(sprocket_rate, dtype=float)
    out = np.empty((*alpha_rate.shape[:-1], 8))
    out[..., 0::2] = alpha_rate
    out[..., 1::2] = sprocket_rate
    return out


def unpack_rates(q_dot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(alpha_dot, beta_dot), each shape (..., 4), from q_dot of shape (..., 8)."""
    q_dot = np.asarray(q_dot, dtype=float)
    return q_dot[..., 0::2], q_dot[..., 1::2]
