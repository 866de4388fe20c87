"""Terrain: ground height and normal as functions of world position.

The kinematic model only ever asks the terrain two things, at world
positions ``xy_a`` (m, in {A}): the height z(x, y) and the unit normal. Any
terrain that answers them can be used, so new kinds (slopes, steps, height
maps) plug in without touching the model or the simulator.

For the compiled simulator a terrain also describes itself as a kind code
and a parameter array (:meth:`Terrain.kernel_params`), evaluated inside the
kernel by :func:`quadcrawler._kernels.terrain_height_normal`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["TERRAIN_FLAT", "FlatTerrain", "Terrain"]

TERRAIN_FLAT = 0
"""Kernel kind code of :class:`FlatTerrain`."""


@runtime_checkable
class Terrain(Protocol):
    """What the model needs to know about the ground."""

    kind: str

    def height(self, xy_a: np.ndarray) -> np.ndarray:
        """Ground height, m, at world positions ``xy_a`` of shape (..., 2) -> (...)."""
        ...

    def normal(self, xy_a: np.ndarray) -> np.ndarray:
        """Unit ground normal in {A} (pointing up), shape (..., 2) -> (..., 3)."""
        ...

    def kernel_params(self) -> tuple[int, np.ndarray]:
        """Kind code and float parameters for the compiled simulator."""
        ...


@dataclass(frozen=True)
class FlatTerrain:
    """A horizontal plane ``z = height`` (m)."""

    height_m: float = 0.0
    kind: str = "flat"

    def height(self, xy_a: np.ndarray) -> np.ndarray:
        xy_a = np.asarray(xy_a, dtype=float)
        return np.full(xy_a.shape[:-1], self.height_m)

    def normal(self, xy_a: np.ndarray) -> np.ndarray:
        xy_a = np.asarray(xy_a, dtype=float)
        out = np.zeros((*xy_a.shape[:-1], 3))
        out[..., 2] = 1.0
        return out

    def kernel_params(self) -> tuple[int, np.ndarray]:
        return TERRAIN_FLAT, np.array([self.height_m])
