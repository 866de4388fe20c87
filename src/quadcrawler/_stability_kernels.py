"""Compiled stability margins (numba): :func:`margins_kernel` and its helpers.

The Python API is :func:`quadcrawler.stability.fast.stability_margins`, which
calls these kernels as compiled at install (``quadcrawler._aot``) where that
build is present and current, else as numba compiles them
(:mod:`quadcrawler._compiled`). The controller's compiled step
(``control/_kernels.py``) calls :func:`margins_kernel` from compiled code.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._jit_cache import ensure_fresh
from ._params import (
    M_G,
    M_PAY,
    M_PAYB,
    M_PLAT,
    P_CLEN,
    P_CWID,
    P_DIR,
    P_HIP,
    P_LEN,
    P_MCRAWLER,
    P_MLINK,
    P_RAD,
    P_SIDE,
)
from ._terrain_kernels import patch_plane

ensure_fresh()  # numba's cache as fresh as every kernel source (quadcrawler._jit_cache)

__all__ = ["hull_chain", "kernel_first_min", "margins_along", "margins_kernel", "roll_over_kernel",
           "support_geometry"]


@njit(cache=True)
def hull_chain(px, py, tol, out):
    """Andrew's monotone chain: CCW hull of (px, py) into ``out``, from the smallest (x, y).

    A point closer than ``tol`` to the line through its neighbours is
    dropped. Returns the number of hull vertices.
    """
    n = px.shape[0]
    order = np.empty(n, dtype=np.int64)
    for i in range(n):
        order[i] = i
    for i in range(1, n):  # insertion sort by (x, y)
        j = i
        while j > 0 and (px[order[j]] < px[order[j - 1]] or (
                px[order[j]] == px[order[j - 1]] and py[order[j]] < py[order[j - 1]])):
            t = order[j]
            order[j] = order[j - 1]
            order[j - 1] = t
            j -= 1
    buf = np.empty(2 * n, dtype=np.int64)
    k = 0
    lower = 2
    for jj in range(2 * n - 1):
        i = order[jj] if jj < n else order[2 * n - 2 - jj]
        if jj == n:
            lower = k + 1  # the upper chain must not pop the lower one
        floor = 2 if jj < n else lower
        while k >= floor:
            o = buf[k - 2]
            a = buf[k - 1]
            bx = px[i] - px[o]
            by = py[i] - py[o]
            cross = (px[a] - px[o]) * by - (py[a] - py[o]) * bx
            if cross <= tol * np.sqrt(bx * bx + by * by):
                k -= 1
            else:
                break
        buf[k] = i
        k += 1
    k -= 1  # the last point is the first again
    for i in range(k):
        out[i] = buf[i]
    return k


@njit(cache=True)
def patch_axes(R, nx, ny, nz):
    """x_C and y_C of a patch of normal n (x_B projected on the patch plane), in {A}.

    Returns (xx, xy, xz, yx, yy, yz) as ``kinematics.contact_frames``."""
    dot = R[0, 0] * nx + R[1, 0] * ny + R[2, 0] * nz
    xx = R[0, 0] - dot * nx
    xy = R[1, 0] - dot * ny
    xz = R[2, 0] - dot * nz
    nrm = np.sqrt(xx * xx + xy * xy + xz * xz)
    if nrm > 1e-12:
        xx /= nrm
        xy /= nrm
        xz /= nrm
    else:  # x_B along the normal: x_C = (y_B projected) x n
        dot = R[0, 1] * nx + R[1, 1] * ny + R[2, 1] * nz
        yx = R[0, 1] - dot * nx
        yy = R[1, 1] - dot * ny
        yz = R[2, 1] - dot * nz
        nrm = np.sqrt(yx * yx + yy * yy + yz * yz)
        yx /= nrm
        yy /= nrm
        yz /= nrm
        xx = yy * nz - yz * ny
        xy = yz * nx - yx * nz
        xz = yx * ny - yy * nx
    yx = ny * xz - nz * xy
    yy = nz * xx - nx * xz
    yz = nx * xy - ny * xx
    return xx, xy, xz, yx, yy, yz


@njit(cache=True)
def roll_over_kernel(R, normals, P):
    """The smallest angle (rad) left before a crawler rolls over its own patch edge.

    A crawler on free pitch and roll hinges takes the ground's reaction through its
    axle, r above its patch along the normal n. With the reaction along gravity (up,
    z_A) its line meets the patch plane at r (z.x_C, z.y_C) / (z.n) from the patch
    centre; the crawler stays on its patch while that point lies inside the L x W
    rectangle: tilts atan(|z.y_C| / z.n) across and atan(|z.x_C| / z.n) along below
    atan(W / 2r) and atan(L / 2r) (docs/stability.md, "Rigid patches or pivoting
    crawlers"). Returns the smallest of the eight differences (negative: past it)."""
    best = np.inf
    for i in range(4):
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        _xx, _xy, xz, _yx, _yy, yz = patch_axes(R, nx, ny, nz)
        r_i = P[i, P_RAD]
        across = np.arctan(0.5 * P[i, P_CWID] / r_i) - np.arctan2(abs(yz), nz)
        along = np.arctan(0.5 * P[i, P_CLEN] / r_i) - np.arctan2(abs(xz), nz)
        best = min(best, across, along)
    return best


@njit(cache=True)
def margins_kernel(p, R, s_b, s_a, normals, P, mp, acc, collinear_tol, tie_tol, axle, verts,
                   hull_idx):
    """Static margin, FASM and NESM of one state (the plain path's mathematics).

    ``axle`` 0: the patch rectangles carry the machine (``support="patch"``); 1: each
    crawler carries it at its sprocket centre (``support="axle"``, free hinges)."""
    # centre of gravity and patch corners
    cog_b = np.zeros(3)
    for i in range(4):
        for c in range(3):
            cog_b[c] += (P[i, P_MLINK] * 0.5 * (P[i, P_HIP + c] + s_b[i, c])
                         + P[i, P_MCRAWLER] * s_b[i, c])
    m_pay = mp[M_PAY]
    mass = mp[M_PLAT] + m_pay
    for i in range(4):
        mass += P[i, P_MLINK] + P[i, P_MCRAWLER]
    cog = np.empty(3)
    for c in range(3):
        cog_b[c] = (cog_b[c] + m_pay * mp[M_PAYB + c]) / mass
    for r in range(3):
        cog[r] = p[r] + R[r, 0] * cog_b[0] + R[r, 1] * cog_b[1] + R[r, 2] * cog_b[2]
    corners = np.empty((16, 3))
    for i in range(4):
        sa = s_a[i]
        if axle != 0:  # the crawler carries the machine at its axle (its four "corners")
            for j in range(4):
                for c in range(3):
                    corners[4 * i + j, c] = sa[c]
            continue
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        xx, xy, xz, yx, yy, yz = patch_axes(R, nx, ny, nz)
        r_i = P[i, P_RAD]
        cx = sa[0] - r_i * nx
        cy = sa[1] - r_i * ny
        cz = sa[2] - r_i * nz
        for j in range(4):
            sx = (-1.0 if j == 0 or j == 3 else 1.0) * 0.5 * P[i, P_CLEN]
            sy = (-1.0 if j < 2 else 1.0) * 0.5 * P[i, P_CWID]
            corners[4 * i + j, 0] = cx + sx * xx + sy * yx
            corners[4 * i + j, 1] = cy + sx * xy + sy * yy
            corners[4 * i + j, 2] = cz + sx * xz + sy * yz
    k = hull_chain(corners[:, 0].copy(), corners[:, 1].copy(), collinear_tol, hull_idx)
    for e in range(k):
        for c in range(3):
            verts[e, c] = corners[hull_idx[e], c]
    # net force (gravity and inertia)
    fr = np.empty(3)
    for c in range(3):
        fr[c] = -mass * acc[c]
    fr[2] -= mass * mp[M_G]
    fr_norm = np.sqrt(fr[0] * fr[0] + fr[1] * fr[1] + fr[2] * fr[2])
    line = np.empty(k)
    seg = np.empty(k)
    fasm = np.empty(k)
    nesm = np.empty(k)
    inside = True
    for e in range(k):
        q = (e + 1) % k
        ax = verts[q, 0] - verts[e, 0]
        ay = verts[q, 1] - verts[e, 1]
        az = verts[q, 2] - verts[e, 2]
        length2 = np.sqrt(ax * ax + ay * ay)
        ux = ax / length2
        uy = ay / length2
        rx = cog[0] - verts[e, 0]
        ry = cog[1] - verts[e, 1]
        line[e] = ux * ry - uy * rx
        if line[e] < 0.0:
            inside = False
            t = min(max(rx * ux + ry * uy, 0.0), length2)
            seg[e] = np.sqrt((rx - t * ux) ** 2 + (ry - t * uy) ** 2)
        else:
            seg[e] = np.inf
        # tipping axis and its normal l from the CoG
        length3 = np.sqrt(ax * ax + ay * ay + az * az)
        ax /= length3
        ay /= length3
        az /= length3
        wx = verts[q, 0] - cog[0]
        wy = verts[q, 1] - cog[1]
        wz = verts[q, 2] - cog[2]
        w_a = wx * ax + wy * ay + wz * az
        lx = wx - w_a * ax
        ly = wy - w_a * ay
        lz = wz - w_a * az
        l_norm = np.sqrt(lx * lx + ly * ly + lz * lz)
        f_a = fr[0] * ax + fr[1] * ay + fr[2] * az
        fx = fr[0] - f_a * ax
        fy = fr[1] - f_a * ay
        fz = fr[2] - f_a * az
        f_norm = np.sqrt(fx * fx + fy * fy + fz * fz)
        if l_norm > 0.0 and f_norm > 0.0:
            cos = (fx * lx + fy * ly + fz * lz) / (f_norm * l_norm)
            cos = min(1.0, max(-1.0, cos))
            # (f x l) . a
            triple = ((fy * lz - fz * ly) * ax + (fz * lx - fx * lz) * ay
                      + (fx * ly - fy * lx) * az)
            theta = np.arccos(cos) if triple < 0.0 else -np.arccos(cos)
            l_f = (lx * fx + ly * fy + lz * fz) / f_norm
            dx = -lx + l_f * fx / f_norm
            dy = -ly + l_f * fy / f_norm
            dz = -lz + l_f * fz / f_norm
            fasm[e] = theta * np.sqrt(dx * dx + dy * dy + dz * dz) * fr_norm
        else:
            fasm[e] = 0.0
        rise = l_norm * np.sqrt(max(0.0, 1.0 - az * az)) + lz
        nesm[e] = rise if line[e] >= 0.0 else -rise
    vals = line if inside else seg
    i_ssm = kernel_first_min(vals, tie_tol)
    ssm = line[i_ssm] if inside else -seg[i_ssm]
    i_fasm = kernel_first_min(fasm, tie_tol)
    i_nesm = kernel_first_min(nesm, tie_tol)
    return ssm, fasm[i_fasm], nesm[i_nesm], i_ssm, i_fasm, i_nesm, k


@njit(cache=True)
def kernel_first_min(values, tie_tol):
    lo = values[0]
    for v in values:
        lo = min(lo, v)
    tol = tie_tol * max(1.0, abs(lo))
    for i in range(values.shape[0]):
        if values[i] <= lo + tol:
            return i
    return 0


@njit(cache=True, inline="always")
def support_geometry(P, alpha, e, p, R, tkind, tparams, s_b, s_a, normals):
    """Sprocket centres in {B} and {A} and the ground's patch normals under them.

    What :func:`quadcrawler.kinematics.sprocket_positions` and
    :func:`quadcrawler.kinematics.contact_planes` give (the heading as
    :func:`quadcrawler.kinematics.heading_a`: x_B projected; -z_B, then y_B when x_B is
    vertical), into ``s_b``, ``s_a`` and ``normals`` (4, 3)."""
    for i in range(4):
        ca = math.cos(alpha[i])
        sa = math.sin(alpha[i])
        s_b[i, 0] = P[i, P_HIP] + P[i, P_DIR] * P[i, P_LEN] * ca
        s_b[i, 1] = P[i, P_HIP + 1] + P[i, P_SIDE] * e[i]
        s_b[i, 2] = P[i, P_HIP + 2] - P[i, P_LEN] * sa
        for c in range(3):
            s_a[i, c] = p[c] + (R[c, 0] * s_b[i, 0] + R[c, 1] * s_b[i, 1] + R[c, 2] * s_b[i, 2])
    hx, hy = 1.0, 0.0
    for col, sign in ((0, 1.0), (2, -1.0), (1, 1.0)):
        ux, uy = sign * R[0, col], sign * R[1, col]
        nh = math.hypot(ux, uy)
        if nh > 1e-9:
            hx, hy = ux / nh, uy / nh
            break
    for i in range(4):
        _, nx, ny, nz = patch_plane(tkind, tparams, s_a[i, 0], s_a[i, 1], hx, hy,
                                    P[i, P_CLEN], P[i, P_CWID])
        normals[i, 0], normals[i, 1], normals[i, 2] = nx, ny, nz


@njit(cache=True)
def margins_along(ps, Rs, alphas, e, P, mp, tkind, tparams, collinear_tol, tie_tol, axle,
                  static_out, roll_out):
    """The static margin (m) and the crawlers' roll-over margin (rad) of each of ``n``
    states at rest (no acceleration): a recorded run's margins in one call.

    ``ps`` (n, 3), ``Rs`` (n, 3, 3), ``alphas`` (n, 4), outriggers ``e`` (4,); results
    into ``static_out`` and ``roll_out`` (n,). :func:`margins_kernel` and
    :func:`roll_over_kernel` on :func:`support_geometry`, state by state."""
    s_b = np.empty((4, 3))
    s_a = np.empty((4, 3))
    normals = np.empty((4, 3))
    verts = np.empty((16, 3))
    hull_idx = np.empty(16, dtype=np.int64)
    acc = np.zeros(3)
    for k in range(ps.shape[0]):
        p, R = ps[k], Rs[k]
        support_geometry(P, alphas[k], e, p, R, tkind, tparams, s_b, s_a, normals)
        static_out[k] = margins_kernel(p, R, s_b, s_a, normals, P, mp, acc, collinear_tol,
                                       tie_tol, axle, verts, hull_idx)[0]
        roll_out[k] = roll_over_kernel(R, normals, P)
