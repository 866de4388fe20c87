"""Compiled terrain queries shared by the Python terrain objects and the simulator.

A terrain is a kind code and a float parameter array:

* 0 flat:      [height]
* 1 slope:     [tan(grade), cos(heading), sin(heading), z0]; z = z0 + tan(g) (x cos h + y sin h)
* 2 step:      [x0, height, ramp]; z = 0 before x0, rises linearly over ``ramp`` (m) to ``height``
* 3 grid:      [x_origin, y_origin, cell, nx, ny, z_00, z_01, ...] heights on a regular grid,
               row j along y, column i along x, bilinear in between, held at the edges.

The support plane under a crawler (:func:`patch_plane`) is exact for flat and
sloped ground; otherwise it is the least-squares plane through the heights at
5 x 3 points over the crawler's contact patch (its length along the heading,
its width across), raised until no sample lies above it, so the track rests
on the highest points.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._jit_cache import ensure_fresh
from ._notice import install as _install_compile_notice
from ._params import FLAT, GRID, SLOPE, STEP  # noqa: F401 (re-exported)

ensure_fresh()  # numba's cache as fresh as every kernel source (every compiled module
_install_compile_notice()  # imports this one, or calls ensure_fresh itself)

PATCH_U = (-0.5, -0.25, 0.0, 0.25, 0.5)  # sample positions along the patch, fraction of length
PATCH_V = (-0.5, 0.0, 0.5)  # across the patch, fraction of width


@njit(cache=True)
def _grid_height_grad(params, x, y):
    ox, oy, cell = params[0], params[1], params[2]
    nx, ny = int(params[3]), int(params[4])
    fx = (x - ox) / cell
    fy = (y - oy) / cell
    dzdx_ok = 1.0
    dzdy_ok = 1.0
    if fx <= 0.0:
        fx = 0.0
        dzdx_ok = 0.0
    elif fx >= nx - 1:
        fx = nx - 1.0
        dzdx_ok = 0.0
    if fy <= 0.0:
        fy = 0.0
        dzdy_ok = 0.0
    elif fy >= ny - 1:
        fy = ny - 1.0
        dzdy_ok = 0.0
    i = min(int(fx), nx - 2) if nx > 1 else 0
    j = min(int(fy), ny - 2) if ny > 1 else 0
    tx = fx - i
    ty = fy - j
    base = 5
    i1 = min(i + 1, nx - 1)
    j1 = min(j + 1, ny - 1)
    z00 = params[base + j * nx + i]
    z01 = params[base + j * nx + i1]
    z10 = params[base + j1 * nx + i]
    z11 = params[base + j1 * nx + i1]
    z = (z00 * (1 - tx) + z01 * tx) * (1 - ty) + (z10 * (1 - tx) + z11 * tx) * ty
    gx = ((z01 - z00) * (1 - ty) + (z11 - z10) * ty) / cell * dzdx_ok
    gy = ((z10 - z00) * (1 - tx) + (z11 - z01) * tx) / cell * dzdy_ok
    return z, gx, gy


@njit(cache=True)
def height_grad(kind, params, x, y):
    """Terrain height z (m) and its gradient (dz/dx, dz/dy) at world (x, y)."""
    if kind == FLAT:
        return params[0], 0.0, 0.0
    if kind == SLOPE:
        t, c, s = params[0], params[1], params[2]
        return params[3] + t * (x * c + y * s), t * c, t * s
    if kind == STEP:
        x0, h, ramp = params[0], params[1], params[2]
        if x < x0:
            return 0.0, 0.0, 0.0
        if ramp > 0.0 and x < x0 + ramp:
            return h * (x - x0) / ramp, h / ramp, 0.0
        return h, 0.0, 0.0
    return _grid_height_grad(params, x, y)


@njit(cache=True)
def height_normal(kind, params, x, y):
    """Height (m) and unit upward normal (nx, ny, nz) at one world point."""
    z, gx, gy = height_grad(kind, params, x, y)
    inv = 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)
    return z, -gx * inv, -gy * inv, inv


@njit(cache=True)
def patch_plane(kind, params, x, y, hx, hy, length, width):
    """Support plane under a contact patch centred at (x, y), heading (hx, hy) (unit).

    Returns the plane's height at (x, y) and its unit upward normal.
    """
    if kind == FLAT or kind == SLOPE:
        return height_normal(kind, params, x, y)
    nu = len(PATCH_U)
    nv = len(PATCH_V)
    zs = np.empty((nu, nv))
    mean = 0.0
    for a in range(nu):
        for b in range(nv):
            u = PATCH_U[a] * length
            v = PATCH_V[b] * width
            z, _, _ = height_grad(kind, params, x + u * hx - v * hy, y + u * hy + v * hx)
            zs[a, b] = z
            mean += z
    mean /= nu * nv
    su = 0.0
    suu = 0.0
    sv = 0.0
    svv = 0.0
    for a in range(nu):
        for b in range(nv):
            u = PATCH_U[a] * length
            v = PATCH_V[b] * width
            su += u * (zs[a, b] - mean)
            suu += u * u
            sv += v * (zs[a, b] - mean)
            svv += v * v
    bu = su / suu
    bv = sv / svv
    lift = 0.0
    for a in range(nu):
        for b in range(nv):
            r = zs[a, b] - (mean + bu * PATCH_U[a] * length + bv * PATCH_V[b] * width)
            lift = max(lift, r)
    gx = bu * hx - bv * hy
    gy = bu * hy + bv * hx
    inv = 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)
    return mean + lift, -gx * inv, -gy * inv, inv


@njit(cache=True)
def batch_height_normal(kind, params, xs, ys, out_h, out_n):
    for k in range(xs.size):
        h, nx, ny, nz = height_normal(kind, params, xs[k], ys[k])
        out_h[k] = h
        out_n[k, 0] = nx
        out_n[k, 1] = ny
        out_n[k, 2] = nz


@njit(cache=True)
def batch_patch_plane(kind, params, xs, ys, hxs, hys, lengths, widths, out_h, out_n):
    for k in range(xs.size):
        h, nx, ny, nz = patch_plane(kind, params, xs[k], ys[k], hxs[k], hys[k], lengths[k],
                                    widths[k])
        out_h[k] = h
        out_n[k, 0] = nx
        out_n[k, 1] = ny
        out_n[k, 2] = nz
