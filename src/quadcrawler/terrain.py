"""Terrain: ground height and normal as functions of world position.

The kinematic model asks the terrain three things, at world positions
``xy_a`` (m, in {A}): the height z(x, y), the unit normal at a point, and the
support plane under a crawler's contact patch (:meth:`Terrain.patch`). Any
terrain that answers them can be used. Every shipped kind also describes
itself as a kind code and a parameter array (:meth:`Terrain.kernel_params`)
evaluated by the compiled queries in :mod:`quadcrawler._terrain_kernels`;
the Python methods call the same code, so the reference model, the compiled
simulator and the MuJoCo plant all see the same ground.

Kinds (scenario ``[terrain]`` table, docs/conventions.md section 4):

* ``flat``: ``height`` (m, default 0);
* ``slope``: ``grade_deg``, ``heading_deg`` (uphill direction, from world x
  towards y), through z = 0 at the world origin;
* ``step``: ``x`` (m, where the step starts), ``height`` (m, may be negative),
  ``ramp`` (m, horizontal length of the ramp, 0 for a sharp edge);
* ``heightmap``: ``file`` (``.npy`` or 16-bit PNG, rows along y), ``cell`` (m),
  ``origin`` (m, world x, y of the first cell), ``scale`` (m per unit);
* ``rough``: ``seed``, ``amplitude`` (m, peak height), ``wavelength`` (m,
  shortest wavelength), ``size`` (m x m, centred on ``origin``, default the
  world origin): a seeded random field, flat outside ``size``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ._arrays import frozen
from ._params import FLAT, GRID, SLOPE, STEP
from ._validate import Table
from .constants import MAX_POSITION, MAX_TERRAIN_HEIGHT
from .errors import InputError


def _tk():
    """The compiled terrain queries (:func:`quadcrawler._compiled.kernels`), on first use."""
    from . import _compiled

    return _compiled.kernels()


__all__ = [
    "FlatTerrain",
    "HeightmapTerrain",
    "PlaneTerrain",
    "SlopeTerrain",
    "StepTerrain",
    "Terrain",
    "plane_params",
    "rough_terrain",
    "terrain_from_table",
]

MAX_GRID_CELLS = 4_000_000
"""Largest height map (cells) a scenario may use."""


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

    def patch(
        self, xy_a: np.ndarray, heading_a: np.ndarray, length: np.ndarray, width: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Support plane under contact patches: (height (n,), unit normal (n, 3))."""
        ...

    def kernel_params(self) -> tuple[int, np.ndarray]:
        """Kind code and float parameters for the compiled queries."""
        ...


SCALAR_QUERY_MAX = 8
"""Up to this many points a terrain query calls the compiled single-point kernels
(``height_normal``, ``patch_plane``: the ones the simulator's step compiles and caches
anyway) once per point, instead of their batched loops. A run's start-up and its
metrics ask about four crawlers at a time, so ``simulate`` compiles (cold) or loads
(warm) no batched terrain kernel: 1.5 s less on an empty numba cache."""


class _KernelTerrain:
    """Python queries on top of the compiled ones."""

    kind: str

    def kernel_params(self) -> tuple[int, np.ndarray]:  # pragma: no cover (abstract)
        raise NotImplementedError

    def _hn(self, xy_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = np.asarray(xy_a, dtype=float)
        flat = np.ascontiguousarray(xy.reshape(-1, 2))
        kind, params = self.kernel_params()
        h = np.empty(flat.shape[0])
        n = np.empty((flat.shape[0], 3))
        if flat.shape[0] <= SCALAR_QUERY_MAX:
            for k in range(flat.shape[0]):
                h[k], n[k, 0], n[k, 1], n[k, 2] = _tk().height_normal(
                    kind, params, float(flat[k, 0]), float(flat[k, 1]))
        else:
            _tk().batch_height_normal(kind, params, flat[:, 0].copy(), flat[:, 1].copy(), h, n)
        return h.reshape(xy.shape[:-1]), n.reshape((*xy.shape[:-1], 3))

    def height(self, xy_a: np.ndarray) -> np.ndarray:
        return self._hn(xy_a)[0]

    def normal(self, xy_a: np.ndarray) -> np.ndarray:
        return self._hn(xy_a)[1]

    def patch(
        self, xy_a: np.ndarray, heading_a: np.ndarray, length: np.ndarray, width: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        xy = np.ascontiguousarray(np.asarray(xy_a, dtype=float).reshape(-1, 2))
        hd = np.ascontiguousarray(np.asarray(heading_a, dtype=float).reshape(-1, 2))
        n_pts = xy.shape[0]
        lengths = np.ascontiguousarray(np.broadcast_to(length, (n_pts,)), dtype=float)
        widths = np.ascontiguousarray(np.broadcast_to(width, (n_pts,)), dtype=float)
        kind, params = self.kernel_params()
        h = np.empty(n_pts)
        n = np.empty((n_pts, 3))
        if n_pts <= SCALAR_QUERY_MAX:
            for k in range(n_pts):
                h[k], n[k, 0], n[k, 1], n[k, 2] = _tk().patch_plane(
                    kind, params, float(xy[k, 0]), float(xy[k, 1]), float(hd[k, 0]),
                    float(hd[k, 1]), float(lengths[k]), float(widths[k]))
        else:
            _tk().batch_patch_plane(kind, params, xy[:, 0].copy(), xy[:, 1].copy(),
                                    hd[:, 0].copy(), hd[:, 1].copy(), lengths, widths, h, n)
        return h, n


@dataclass(frozen=True)
class FlatTerrain(_KernelTerrain):
    """A horizontal plane ``z = height_m``."""

    height_m: float = 0.0
    kind: str = "flat"

    def kernel_params(self) -> tuple[int, np.ndarray]:
        return FLAT, np.array([self.height_m])


@dataclass(frozen=True)
class SlopeTerrain(_KernelTerrain):
    """An inclined plane through z = 0 at the world origin.

    Parameters
    ----------
    grade : float, rad
        Inclination from the horizontal.
    heading : float, rad
        Uphill direction, measured from world x towards y.
    """

    grade: float
    heading: float = 0.0
    kind: str = "slope"

    def kernel_params(self) -> tuple[int, np.ndarray]:
        return SLOPE, np.array(
            [math.tan(self.grade), math.cos(self.heading), math.sin(self.heading), 0.0]
        )


@dataclass(frozen=True)
class PlaneTerrain(_KernelTerrain):
    """A plane of any inclination, ``z = z0 + gx x + gy y``: a fitted support plane.

    The controller's ground (:class:`quadcrawler.control.Controller`): the
    estimated plane under the crawlers, in the heading frame {H} of the
    estimator, built from its upward unit normal by :meth:`from_normal`.

    Parameters
    ----------
    gx, gy : float
        Slopes dz/dx and dz/dy.
    z0 : float, m
        Height at x = y = 0.
    """

    gx: float = 0.0
    gy: float = 0.0
    z0: float = 0.0
    kind: str = "plane"

    @classmethod
    def from_normal(cls, normal: np.ndarray, z0: float) -> PlaneTerrain:
        """The plane with upward unit normal ``normal`` (n_z > 0), height ``z0`` at the origin."""
        n = np.asarray(normal, dtype=float)
        return cls(float(-n[0] / n[2]), float(-n[1] / n[2]), float(z0))

    def kernel_params(self) -> tuple[int, np.ndarray]:
        return SLOPE, plane_params(self.gx, self.gy, self.z0)


def plane_params(gx: float, gy: float, z0: float, out: np.ndarray | None = None) -> np.ndarray:
    """The compiled queries' parameters of the plane ``z = z0 + gx x + gy y`` (kind SLOPE).

    ``out`` (4,) is filled in place when given (no allocation).
    """
    out = np.empty(4) if out is None else out
    t = math.hypot(gx, gy)
    out[0] = t
    out[1] = gx / t if t > 0.0 else 1.0
    out[2] = gy / t if t > 0.0 else 0.0
    out[3] = z0
    return out


@dataclass(frozen=True)
class StepTerrain(_KernelTerrain):
    """Flat at z = 0 before ``x0``, then a ramp of length ``ramp`` up to ``height_m``."""

    x0: float
    height_m: float
    ramp: float = 0.0
    kind: str = "step"

    def kernel_params(self) -> tuple[int, np.ndarray]:
        return STEP, np.array([self.x0, self.height_m, self.ramp])


@dataclass(frozen=True, eq=False)
class HeightmapTerrain(_KernelTerrain):
    """Heights on a regular grid, bilinear in between, held at the edges.

    Attributes
    ----------
    heights : ndarray, shape (ny, nx), m
        ``heights[j, i]`` at world (origin[0] + i cell, origin[1] + j cell).
    cell : float, m
    origin : tuple of float, m
    kind : str
        ``"heightmap"`` or ``"rough"`` (a generated one).
    """

    heights: np.ndarray
    cell: float
    origin: tuple[float, float] = (0.0, 0.0)
    kind: str = "heightmap"
    _params: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        z = frozen(self.heights)
        object.__setattr__(self, "heights", z)
        ny, nx = z.shape
        params = np.concatenate([[self.origin[0], self.origin[1], self.cell, nx, ny], z.ravel()])
        object.__setattr__(self, "_params", params)

    def kernel_params(self) -> tuple[int, np.ndarray]:
        return GRID, self._params

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the grid, m."""
        ny, nx = self.heights.shape
        return (self.origin[0], self.origin[0] + (nx - 1) * self.cell,
                self.origin[1], self.origin[1] + (ny - 1) * self.cell)


def rough_terrain(
    seed: int,
    amplitude: float,
    wavelength: float,
    size: tuple[float, float],
    origin: tuple[float, float] = (0.0, 0.0),
) -> HeightmapTerrain:
    """A seeded random field: reproducible, flat (z = 0) outside ``size``.

    White noise on a grid of ``wavelength / 8`` cells is low-pass filtered
    (Gaussian, no wavelengths shorter than ``wavelength``), scaled so that its
    peak is ``amplitude`` and faded to zero over one wavelength at the border.

    Parameters
    ----------
    seed : int
    amplitude : float, m
    wavelength : float, m
    size : (float, float), m
        Extent in x and y, centred on ``origin`` (world x, y).
    """
    rng = np.random.default_rng(seed)
    cell = wavelength / 8.0
    nx = int(math.ceil(size[0] / cell)) + 1
    ny = int(math.ceil(size[1] / cell)) + 1
    noise = rng.standard_normal((ny, nx))
    kx = np.fft.fftfreq(nx, d=cell)
    ky = np.fft.fftfreq(ny, d=cell)
    k2 = kx[None, :] ** 2 + ky[:, None] ** 2
    sigma = 0.5 / wavelength  # the filter's width in cycles per metre
    field_ = np.real(np.fft.ifft2(np.fft.fft2(noise) * np.exp(-0.5 * k2 / sigma**2)))
    x = np.arange(nx) * cell
    y = np.arange(ny) * cell

    def fade(t: np.ndarray, extent: float) -> np.ndarray:
        edge = np.minimum(t, extent - t) / wavelength
        return 0.5 - 0.5 * np.cos(np.pi * np.clip(edge, 0.0, 1.0))

    field_ *= fade(y, y[-1])[:, None] * fade(x, x[-1])[None, :]
    peak = np.max(np.abs(field_))
    heights = field_ * (amplitude / peak) if peak > 0 else field_
    corner = (origin[0] - 0.5 * x[-1], origin[1] - 0.5 * y[-1])
    return HeightmapTerrain(heights, cell, corner, kind="rough")


_KINDS = ("flat", "slope", "step", "heightmap", "rough")
_KEYS = {
    "flat": {"kind", "soil", "height"},
    "slope": {"kind", "soil", "grade_deg", "heading_deg"},
    "step": {"kind", "soil", "x", "height", "ramp"},
    "heightmap": {"kind", "soil", "file", "cell", "origin", "scale"},
    "rough": {"kind", "soil", "seed", "amplitude", "wavelength", "size", "origin"},
}


_WORLD = {"low": -MAX_POSITION, "high": MAX_POSITION}  # m, a world coordinate
_HEIGHT = {"low": -MAX_TERRAIN_HEIGHT, "high": MAX_TERRAIN_HEIGHT}  # m


def terrain_from_table(t: Table, folder: Path | None = None) -> Terrain:
    """Build the terrain of a scenario's ``[terrain]`` table (validated)."""
    kind = t.string("kind", "flat", choices=_KINDS)
    t.check_known(frozenset(_KEYS[kind]))
    if kind == "flat":
        return FlatTerrain(t.number("height", 0.0, **_HEIGHT))
    if kind == "slope":
        grade = t.number("grade_deg", low=-60.0, high=60.0)
        heading = t.number("heading_deg", 0.0, low=-360.0, high=360.0)
        return SlopeTerrain(math.radians(grade), math.radians(heading))
    if kind == "step":
        return StepTerrain(
            t.number("x", **_WORLD), t.number("height", low=-5.0, high=5.0),
            t.number("ramp", 0.0, nonnegative=True, high=1e3),
        )
    if kind == "rough":
        seed = t.raw("seed")
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise t.error("seed", "expected a non-negative integer", seed)
        amplitude = t.number("amplitude", nonnegative=True, high=5.0)
        wavelength = t.number("wavelength", positive=True, high=1e4)
        size = t.vector("size", 2, positive=True, high=1e5)
        if (size[0] / wavelength * 8 + 1) * (size[1] / wavelength * 8 + 1) > MAX_GRID_CELLS:
            raise t.error("size", f"gives more than {MAX_GRID_CELLS} grid cells; "
                          "use a longer wavelength or a smaller size", size.tolist())
        origin = t.vector("origin", 2, [0.0, 0.0], **_WORLD)
        return rough_terrain(seed, amplitude, wavelength, (size[0], size[1]),
                             (origin[0], origin[1]))
    return _heightmap(t, folder)


def _heightmap(t: Table, folder: Path | None) -> HeightmapTerrain:
    name = t.string("file")
    path = Path(name)
    if not path.is_absolute() and folder is not None:
        path = folder / path
    cell = t.number("cell", positive=True, low=1e-3, high=1e3)
    origin = t.vector("origin", 2, [0.0, 0.0], **_WORLD)
    scale = t.number("scale", 1.0, positive=True, high=1e3)
    if not path.is_file():
        raise t.error("file", f"no such height-map file: {path}", name)
    try:
        if path.suffix.lower() == ".npy":
            z = np.load(path, allow_pickle=False)
        elif path.suffix.lower() == ".png":
            from PIL import Image

            with Image.open(path) as img:
                if img.mode not in ("I;16", "I;16B", "I", "L"):
                    raise t.error("file", f"PNG must be 16-bit greyscale, got mode {img.mode}",
                                  name)
                z = np.array(img, dtype=float)
        else:
            raise t.error("file", "height map must be a .npy or a 16-bit .png file", name)
    except InputError:
        raise
    except Exception as exc:  # a corrupt file: numpy and Pillow raise many kinds
        raise t.error("file", f"cannot read height map: {exc}", name) from None
    z = np.asarray(z)
    if z.ndim != 2 or min(z.shape) < 2:
        raise t.error("file", f"height map must be a 2-D array of at least 2 x 2, got shape "
                      f"{z.shape}", name)
    if z.size > MAX_GRID_CELLS:
        raise t.error("file", f"height map has more than {MAX_GRID_CELLS} cells", name)
    if not np.issubdtype(z.dtype, np.number) or np.issubdtype(z.dtype, np.complexfloating):
        raise t.error("file", f"height map must hold real numbers, got {z.dtype}", name)
    z = z.astype(float) * scale
    if not np.all(np.isfinite(z)):
        raise t.error("file", "height map holds NaN or infinite values", name)
    if np.max(np.abs(z)) > MAX_TERRAIN_HEIGHT:
        raise t.error("file", f"height map (times scale) reaches {np.max(np.abs(z)):g} m, "
                      f"beyond +-{MAX_TERRAIN_HEIGHT:g} m", name)
    return HeightmapTerrain(z, cell, (float(origin[0]), float(origin[1])))
