"""The ground of the MuJoCo plant, from the shared :class:`~quadcrawler.terrain.Terrain`.

Planes and boxes where those are exact (flat, slope, step), a height field
for height maps and rough terrain.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ...rotations import vector_quat
from ...terrain import FlatTerrain, HeightmapTerrain, SlopeTerrain, StepTerrain, Terrain
from .settings import PlantSettings

if TYPE_CHECKING:
    from .plant import MujocoPlant

__all__ = ["ground_heights"]


# ---------------------------------------------------------------------------
# The ground


_GROUND_RGBA = [0.55, 0.6, 0.5, 1.0]
_BOX_DEPTH = 1.0
"""m: how far the ground boxes reach below the lowest ground height."""


def _ground_geom(spec: Any, s: PlantSettings, name: str, **kw: Any) -> Any:
    g = spec.worldbody.add_geom(name=name, rgba=list(_GROUND_RGBA), **kw)
    g.friction = [s.friction, 0.005, 0.0001]
    g.condim = 3
    g.solref = list(s.contact_solref)
    g.solimp = list(s.contact_solimp)
    return g


def _ground_box(spec: Any, s: PlantSettings, name: str, x: tuple[float, float],
                y: tuple[float, float], top: float, bottom: float) -> Any:
    """An axis-aligned ground box spanning x, y (m) from ``bottom`` to ``top``."""
    import mujoco

    return _ground_geom(
        spec, s, name, type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.5 * (x[1] - x[0]), 0.5 * (y[1] - y[0]), 0.5 * (top - bottom)],
        pos=[0.5 * (x[0] + x[1]), 0.5 * (y[0] + y[1]), 0.5 * (top + bottom)],
    )


def add_ground(spec: Any, terrain: Terrain, settings: PlantSettings | None = None
               ) -> dict[str, Any]:
    """Build ``terrain`` as world geoms of ``spec`` (all named ``ground*``).

    - flat: a plane at the height (exact);
    - slope: a plane through the origin, normal ``terrain.normal`` (exact);
    - step: a plane at the lower level, an axis-aligned box for the upper
      level and, for ``ramp > 0``, a box tilted to the ramp's grade whose top
      face joins the two levels (exact: the corners lie on the terrain's
      edges);
    - heightmap, rough: a MuJoCo ``hfield`` on the terrain's grid, each cell
      split k x k with heights from ``terrain.height`` (bilinear), so that
      MuJoCo's two triangles per cell stay within
      ``settings.hfield_max_error`` of the bilinear surface; a field whose
      border is not level gets a band of ``settings.hfield_margin`` with the
      edge heights held; around it, four boxes with their top at the border
      height (0 for rough terrain) reach ``settings.ground_extent``.

    Returns
    -------
    dict
        ``kind``, ``representation``, ``geoms`` (names) and, for a height
        field, ``hfield_shape`` (nrow, ncol), ``refinement`` k and
        ``max_interpolation_error_m`` (the bound above).
    """
    import mujoco

    s = PlantSettings() if settings is None else settings
    F = s.ground_extent
    geom_t = mujoco.mjtGeom
    info: dict[str, Any] = {"kind": terrain.kind}
    if isinstance(terrain, FlatTerrain):
        _ground_geom(spec, s, "ground", type=geom_t.mjGEOM_PLANE, size=[F, F, 0.1],
                     pos=[0.0, 0.0, terrain.height_m])
        info.update(representation="plane", geoms=["ground"])
    elif isinstance(terrain, SlopeTerrain):
        n = terrain.normal(np.zeros(2))
        _ground_geom(spec, s, "ground", type=geom_t.mjGEOM_PLANE, size=[F, F, 0.1],
                     pos=[0.0, 0.0, float(terrain.height(np.zeros(2)))],
                     quat=vector_quat(n).tolist())
        info.update(representation="tilted plane", geoms=["ground"])
    elif isinstance(terrain, StepTerrain):
        x0, h, ramp = float(terrain.x0), float(terrain.height_m), float(terrain.ramp)
        lo, hi = min(0.0, h), max(0.0, h)
        _ground_geom(spec, s, "ground", type=geom_t.mjGEOM_PLANE, size=[F, F, 0.1],
                     pos=[0.0, 0.0, lo])
        geoms = ["ground"]
        if h != 0.0:
            xs = (x0 + ramp, x0 + ramp + 2.0 * F) if h > 0.0 else (x0 - 2.0 * F, x0)
            _ground_box(spec, s, "ground_upper", xs, (-F, F), hi, lo - _BOX_DEPTH)
            geoms.append("ground_upper")
            if ramp > 0.0:
                theta = math.atan2(h, ramp)
                n = np.array([-math.sin(theta), 0.0, math.cos(theta)])
                mid = np.array([x0 + 0.5 * ramp, 0.0, 0.5 * h]) - 0.5 * _BOX_DEPTH * n
                _ground_geom(spec, s, "ground_ramp", type=geom_t.mjGEOM_BOX,
                             size=[0.5 * math.hypot(ramp, h), F, 0.5 * _BOX_DEPTH],
                             pos=mid.tolist(), quat=vector_quat(n).tolist())
                geoms.append("ground_ramp")
        info.update(representation="plane and boxes", geoms=geoms)
    elif isinstance(terrain, HeightmapTerrain):
        info.update(_add_hfield(spec, terrain, s))
    else:
        raise NotImplementedError(f"the MuJoCo plant cannot build terrain {terrain.kind!r}")
    return info


def _add_hfield(spec: Any, terrain: HeightmapTerrain, s: PlantSettings) -> dict[str, Any]:
    import mujoco

    F = s.ground_extent
    z = np.asarray(terrain.heights, dtype=float)
    cell = float(terrain.cell)
    ox, oy = float(terrain.origin[0]), float(terrain.origin[1])
    edge = np.concatenate([z[0], z[-1], z[:, 0], z[:, -1]])
    pad = 0
    if np.ptp(edge) > 1e-12:  # not level: hold the edge heights over a margin
        pad = int(math.ceil(s.hfield_margin / cell))
    ny, nx = z.shape[0] + 2 * pad, z.shape[1] + 2 * pad
    ox, oy = ox - pad * cell, oy - pad * cell
    zp = np.pad(z, pad, mode="edge") if pad else z
    twist = np.abs(zp[1:, 1:] + zp[:-1, :-1] - zp[1:, :-1] - zp[:-1, 1:])
    w = float(twist.max()) if twist.size else 0.0
    k = max(1, int(math.ceil(math.sqrt(w / (4.0 * s.hfield_max_error))))) if w > 0 else 1
    while k > 1 and ((nx - 1) * k + 1) * ((ny - 1) * k + 1) > s.hfield_max_cells:
        k -= 1
    if s.hfield_min_cell > 0.0:
        k = max(1, min(k, int(cell / s.hfield_min_cell + 1e-9)))
    ncol, nrow = (nx - 1) * k + 1, (ny - 1) * k + 1
    xs = ox + np.arange(ncol) * (cell / k)
    ys = oy + np.arange(nrow) * (cell / k)
    X, Y = np.meshgrid(xs, ys)  # rows along y (MuJoCo's first row is at y = -size[1])
    zf = terrain.height(np.stack([X, Y], axis=-1))
    zmin, zmax = float(zf.min()), float(zf.max())
    zrange = max(zmax - zmin, 1e-9)
    rx, ry = 0.5 * (ncol - 1) * cell / k, 0.5 * (nrow - 1) * cell / k
    spec.add_hfield(name="terrain", nrow=nrow, ncol=ncol,
                    size=[rx, ry, zrange, _BOX_DEPTH],
                    userdata=((zf - zmin) / zrange).ravel().tolist())
    _ground_geom(spec, s, "ground", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="terrain",
                 pos=[ox + rx, oy + ry, zmin])
    # The level frame around the field, its top at the (lowest) border height.
    border = float(np.concatenate([zf[0], zf[-1], zf[:, 0], zf[:, -1]]).min())
    x0, x1, y0, y1 = ox, ox + 2.0 * rx, oy, oy + 2.0 * ry
    bottom = min(zmin, border) - _BOX_DEPTH
    frame = {
        "ground_frame_xlo": ((x0 - F, x0), (y0 - F, y1 + F)),
        "ground_frame_xhi": ((x1, x1 + F), (y0 - F, y1 + F)),
        "ground_frame_ylo": ((x0, x1), (y0 - F, y0)),
        "ground_frame_yhi": ((x0, x1), (y1, y1 + F)),
    }
    for name, (bx, by) in frame.items():
        _ground_box(spec, s, name, bx, by, border, bottom)
    if w > 0 and k > 1:
        err = w / (4.0 * k * k)
    else:
        err = w / 4.0
    return {
        "representation": "hfield and level frame",
        "geoms": ["ground", *frame],
        "hfield_shape": [nrow, ncol],
        "refinement": k,
        "border_margin_m": pad * cell,
        "border_height_m": border,
        "max_interpolation_error_m": err,
    }


def ground_heights(plant: MujocoPlant, xy_a: np.ndarray) -> np.ndarray:
    """Height of the plant's ground under world points, by vertical rays (``mj_ray``).

    The machine is lifted out of the way (1 km up) before casting.

    Parameters
    ----------
    plant : MujocoPlant
    xy_a : ndarray, shape (n, 2), m, in {A}

    Returns
    -------
    ndarray, shape (n,), m
        The first surface hit from 100 m above (NaN where none is).
    """
    import mujoco

    model = plant.model
    data = mujoco.MjData(model)
    data.qpos[2] = 1000.0
    mujoco.mj_forward(model, data)
    xy = np.asarray(xy_a, dtype=float).reshape(-1, 2)
    top = 100.0
    out = np.full(xy.shape[0], np.nan)
    gid = np.zeros(1, dtype=np.int32)
    down = np.array([0.0, 0.0, -1.0])
    for k, (x, y) in enumerate(xy):
        d = mujoco.mj_ray(model, data, np.array([x, y, top]), down, None, 1, -1, gid)
        if d >= 0:
            out[k] = top - d
    return out
