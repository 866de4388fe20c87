"""Compiled single-state kernels (numba) for the simulator and the control loop.

Same mathematics as :mod:`quadcrawler.kinematics` and :mod:`quadcrawler.model`
(the reference), written for one state on flat arrays and scalars (no array
views, no tuples of arrays, no allocation in the inner loop), exploiting the
structure of the problem (see ``docs/performance.md``):

* **Forward solve.** Every C_R_B is orthogonal, so ``L^T L`` does not depend
  on the contact frames and the forward solve is the least-squares fit of a
  rigid-body twist to the wanted sprocket-centre velocities
  ``u_i = r_i beta_dot_i x_Ci - J_alpha_i alpha_dot_i`` (in {B}). Centring on
  the mean sprocket centre c splits the 6x6 normal equations into
  ``I_c w = sum (s_i - c) x u_i`` (3x3, ``I_c = sum |s'|^2 I - s' s'^T``, the
  "inertia" of the four points about c) and ``v = mean(u) - w x c``.
* **Coordinated sprocket rates.** Each beta_dot_i appears only in the x_C row
  of leg i, so those rows are met exactly and the other five twist
  components come from the eight (y_C, z_C) rows: a 5x5 system.
* **Inverse and posture inverse.** J* is block diagonal with 3x2 blocks
  ``[a_i, -r_i e_x]`` (``a_i = C_R_B J_alpha_i``); per leg the rates are the
  closed-form least squares of that block (minimum norm where the leg is
  vertical and the block has rank 1). For the posture inverse the joint
  rates are eliminated leg by leg (each full-rank leg leaves one equation
  along ``n_i ~ e_x x a_i``), the free twist components come from that
  reduced system (modified Gram-Schmidt on the augmented matrix, backward
  stable), then the rates leg by leg.

Layouts
-------
``P`` (machine), ``mp`` (masses) and ``x`` (packed state): see
:mod:`quadcrawler._params`, where they are built without numba.
``geo`` (contact geometry of one state), :data:`GEO_SIZE` floats, leg i at
``GS * i``: s_b (3), J_alpha (3), C_R_B row-major (9), plane height (1),
plane normal in {A} (3), |x_B x n| (1), cos alpha (1), sin alpha (1).

Tests hold these kernels to the reference on random machines and states.

The file is long (about 1700 lines) but one coherent unit: the kernels call one
another and numba's on-disk cache notices edits to a function's own file only,
so splitting them across files would let a stale compiled callee survive an edit
(docs/performance.md, "Compiled-code cache").
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.core import cgutils
from numba.extending import intrinsic

from ._params import (  # noqa: F401 (re-exported: the layouts and their packing)
    M_G,
    M_PAY,
    M_PAYB,
    M_PLAT,
    M_TOTAL,
    NM,
    NP,
    P_CLEN,
    P_CWID,
    P_DIR,
    P_HI,
    P_HIP,
    P_LEN,
    P_LO,
    P_MCRAWLER,
    P_MLINK,
    P_OUT,
    P_RAD,
    P_SIDE,
    X_SIZE,
    machine_params,
    mass_params,
    pack_state,
)
from ._terrain_kernels import FLAT, SLOPE, height_normal, patch_plane

JIT = {"cache": True, "boundscheck": False, "fastmath": False, "error_model": "numpy"}
# fastmath stays off: reassociation would move results by more than the
# 1e-12 agreement with the reference that the tests require, for no
# measurable gain (the kernels are latency-, not throughput-bound).

JIT_INLINE = dict(JIT, inline="always")
# inlined into the simulator's step loop at the Numba IR level: a call between compiled
# functions that takes arrays costs atomic reference-count updates (full memory
# barriers) on the critical path

_PIVOT_RTOL = 1e-13  # Cholesky pivots below this (relative) are treated as zero
RANK_RTOL = 1e-10  # as quadcrawler.model.RANK_RTOL

GS = 22  # floats of contact geometry per leg
GEO_SIZE = 4 * GS
G_S, G_J, G_R, G_H, G_N, G_SIN, G_CA, G_SA = 0, 3, 6, 15, 16, 19, 20, 21

WS_SIZE = 128  # scratch floats any kernel here needs

CONTACT_WEIGHT = 100.0  # as quadcrawler.slip.CONTACT_WEIGHT

PROJECTION_TOL = 1e-12
"""Contact gap (m) below which the per-step correction does nothing."""


@intrinsic
def _borrowed(typingctx, arr):
    """The same array without its reference-counted owner (meminfo and parent NULL).

    Reference-count updates of such a view are no-ops (no atomic instructions,
    which are full memory barriers on x86). The caller must keep the owner
    alive while the view is used.
    """
    def codegen(context, builder, sig, args):
        src = context.make_array(sig.args[0])(context, builder, value=args[0])
        dst = context.make_array(sig.return_type)(context, builder)
        dst.meminfo = cgutils.get_null_value(dst.meminfo.type)
        dst.parent = cgutils.get_null_value(dst.parent.type)
        dst.nitems = src.nitems
        dst.itemsize = src.itemsize
        dst.data = src.data
        dst.shape = src.shape
        dst.strides = src.strides
        return dst._getvalue()

    return arr(arr), codegen


# --------------------------------------------------------------------------- geometry


@njit(**JIT)
def heading(R):
    """Unit horizontal heading (hx, hy): x_B projected on the world x-y plane."""
    hx, hy = R[0, 0], R[1, 0]
    n = np.sqrt(hx * hx + hy * hy)
    if n < 1e-9:  # x_B vertical: use -z_B, then y_B
        hx, hy = -R[0, 2], -R[1, 2]
        n = np.sqrt(hx * hx + hy * hy)
        if n < 1e-9:
            hx, hy = R[0, 1], R[1, 1]
            n = np.sqrt(hx * hx + hy * hy)
    return hx / n, hy / n


@njit(**JIT_INLINE)
def rotation_exp(th, out):
    """Rodrigues: out = exp(S(th)), a rotation matrix (series below 0.1 rad)."""
    _rotation_exp3(th[0], th[1], th[2], out)


@njit(**JIT_INLINE)
def _rotation_exp3(x, y, z, out):
    a2 = x * x + y * y + z * z
    if a2 < 1e-2:
        # sin(a)/a and (1 - cos a)/a^2 to O(a^10): below round-off here
        s = 1.0 - a2 / 6.0 * (1.0 - a2 / 20.0 * (1.0 - a2 / 42.0 * (1.0 - a2 / 72.0)))
        c = 0.5 * (1.0 - a2 / 12.0 * (1.0 - a2 / 30.0 * (1.0 - a2 / 56.0 * (1.0 - a2 / 90.0))))
    else:
        a = np.sqrt(a2)
        s = np.sin(a) / a
        c = (1.0 - np.cos(a)) / a2
    out[0, 0] = 1.0 - c * (y * y + z * z)
    out[0, 1] = -s * z + c * x * y
    out[0, 2] = s * y + c * x * z
    out[1, 0] = s * z + c * x * y
    out[1, 1] = 1.0 - c * (x * x + z * z)
    out[1, 2] = -s * x + c * y * z
    out[2, 0] = -s * y + c * x * z
    out[2, 1] = s * x + c * y * z
    out[2, 2] = 1.0 - c * (x * x + y * y)


@njit(**JIT)
def geometry(P, alpha, p, R, tkind, tparams, geo):
    """Contact geometry of one state into ``geo`` (layout in the module notes).

    Sprocket centres and J_alpha in {B} (paper eqs. 1-4), the support plane
    under each patch, and C_R_B (docs/conventions.md section 1).
    """
    for i in range(4):
        geo[GS * i + G_CA] = np.cos(alpha[i])
        geo[GS * i + G_SA] = np.sin(alpha[i])
    _geometry_sc(P, p, R, tkind, tparams, geo)


@njit(**JIT_INLINE)
def _geometry_sc(P, p, R, tkind, tparams, geo):
    """:func:`geometry` with cos and sin of each alpha already in ``geo`` (G_CA, G_SA).

    The simulator carries them through the Runge-Kutta stages by angle
    addition from one libm evaluation per step (see :func:`_sincos_shift`).
    """
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    planar = tkind == FLAT or tkind == SLOPE
    hx, hy = 0.0, 0.0
    nx, ny, nz = 0.0, 0.0, 1.0
    c00 = c01 = c02 = c10 = c11 = c12 = c20 = c21 = c22 = nrm = 0.0
    if planar:
        # one plane orientation for every leg (the normal of a slope does not depend on
        # the point): one contact frame, evaluated once
        if tkind == SLOPE:
            _, nx, ny, nz = height_normal(tkind, tparams, 0.0, 0.0)
        c00, c01, c02, c10, c11, c12, c20, c21, c22, nrm = _contact_frame(
            r00, r01, r02, r10, r11, r12, r20, r21, r22, nx, ny, nz)
    else:  # only the sampled patch plane needs the heading
        hx, hy = heading(R)
    for i in range(4):
        b = GS * i
        ln = P[i, P_LEN]
        dl = P[i, P_DIR] * ln
        ca = geo[b + G_CA]
        sa = geo[b + G_SA]
        sx = P[i, 0] + dl * ca
        sy = P[i, 1] + P[i, P_SIDE] * P[i, P_OUT]
        sz = P[i, 2] - ln * sa
        geo[b] = sx
        geo[b + 1] = sy
        geo[b + 2] = sz
        geo[b + 3] = -dl * sa
        geo[b + 4] = 0.0
        geo[b + 5] = -ln * ca
        wx = p[0] + r00 * sx + r01 * sy + r02 * sz
        wy = p[1] + r10 * sx + r11 * sy + r12 * sz
        if tkind == FLAT:  # inline: patch_plane's sampling branch costs a call here
            h = tparams[0]
        elif tkind == SLOPE:
            h, _, _, _ = height_normal(tkind, tparams, wx, wy)
        else:
            h, mx, my, mz = patch_plane(tkind, tparams, wx, wy, hx, hy, P[i, P_CLEN],
                                        P[i, P_CWID])
            if i == 0 or mx != nx or my != ny or mz != nz:  # else: the previous leg's frame
                nx, ny, nz = mx, my, mz
                c00, c01, c02, c10, c11, c12, c20, c21, c22, nrm = _contact_frame(
                    r00, r01, r02, r10, r11, r12, r20, r21, r22, nx, ny, nz)
        geo[b + G_H] = h
        geo[b + G_N] = nx
        geo[b + G_N + 1] = ny
        geo[b + G_N + 2] = nz
        geo[b + G_SIN] = nrm
        geo[b + 6] = c00
        geo[b + 7] = c01
        geo[b + 8] = c02
        geo[b + 9] = c10
        geo[b + 10] = c11
        geo[b + 11] = c12
        geo[b + 12] = c20
        geo[b + 13] = c21
        geo[b + 14] = c22


@njit(**JIT_INLINE)
def _contact_frame(r00, r01, r02, r10, r11, r12, r20, r21, r22, nx, ny, nz):
    """C_R_B (row-major, 9 scalars) for body attitude R and plane normal n, and |x_B x n|.

    x_C is x_B projected on the plane (in {A}); where x_B is along the normal,
    y_B projected, crossed with n. Row k of C_R_B = R_ac^T R_ab is the k-th
    {C} axis expressed in {B}.
    """
    dot = r00 * nx + r10 * ny + r20 * nz
    xx = r00 - dot * nx
    xy = r10 - dot * ny
    xz = r20 - dot * nz
    nrm = np.sqrt(xx * xx + xy * xy + xz * xz)
    if nrm <= 1e-12:
        # degenerate: x_B along the normal; x_C = y_B projected, crossed with n
        dot = r01 * nx + r11 * ny + r21 * nz
        yx = r01 - dot * nx
        yy = r11 - dot * ny
        yz = r21 - dot * nz
        yn = np.sqrt(yx * yx + yy * yy + yz * yz)
        yx /= yn
        yy /= yn
        yz /= yn
        xx = yy * nz - yz * ny
        xy = yz * nx - yx * nz
        xz = yx * ny - yy * nx
    else:
        inv = 1.0 / nrm
        xx *= inv
        xy *= inv
        xz *= inv
    yx = ny * xz - nz * xy
    yy = nz * xx - nx * xz
    yz = nx * xy - ny * xx
    return (xx * r00 + xy * r10 + xz * r20, xx * r01 + xy * r11 + xz * r21,
            xx * r02 + xy * r12 + xz * r22, yx * r00 + yy * r10 + yz * r20,
            yx * r01 + yy * r11 + yz * r21, yx * r02 + yy * r12 + yz * r22,
            nx * r00 + ny * r10 + nz * r20, nx * r01 + ny * r11 + nz * r21,
            nx * r02 + ny * r12 + nz * r22, nrm)


@njit(**JIT)
def gaps_from_geometry(P, p, R, geo, gaps):
    """Distance of each sprocket centre from its support plane, minus r: gaps (4,)."""
    for i in range(4):
        b = GS * i
        sz = p[2] + R[2, 0] * geo[b] + R[2, 1] * geo[b + 1] + R[2, 2] * geo[b + 2]
        gaps[i] = (sz - geo[b + G_H]) * geo[b + G_N + 2] - P[i, P_RAD]


# --------------------------------------------------------------------------- linear algebra


@njit("float64(float64[::1], int64, int64, int64, int64)", **JIT)
def _chol_solve(ws, a, n, b, x):
    """Solve the SPD n x n system stored row-major at ws[a:], rhs at ws[b:], into ws[x:].

    The matrix is overwritten by its Cholesky factor (reciprocal diagonal). A pivot below
    _PIVOT_RTOL times the largest diagonal entry is treated as zero and its
    unknown set to zero, so no NaN can come out. Returns the ratio of the
    largest to the smallest squared pivot (inf when one was zeroed): the
    condition number of the matrix, to within a modest factor.
    """
    dmax = 0.0
    for k in range(n):
        dmax = max(dmax, ws[a + k * n + k])
    tol = _PIVOT_RTOL * dmax
    pmin = np.inf
    pmax = 0.0
    for k in range(n):
        kk = a + k * n
        s = ws[kk + k]
        for j in range(k):
            s -= ws[kk + j] * ws[kk + j]
        if s <= tol:
            inv = 0.0  # the diagonal keeps 1 / L_kk (0 for a zeroed pivot)
            pmin = 0.0
        else:
            inv = 1.0 / np.sqrt(s)
            pmin = min(pmin, s)
            pmax = max(pmax, s)
        ws[kk + k] = inv
        for i in range(k + 1, n):
            ii = a + i * n
            s = ws[ii + k]
            for j in range(k):
                s -= ws[ii + j] * ws[kk + j]
            ws[ii + k] = s * inv
    for i in range(n):
        ii = a + i * n
        acc = ws[b + i]
        for j in range(i):
            acc -= ws[ii + j] * ws[x + j]
        ws[x + i] = acc * ws[ii + i]
    for i in range(n - 1, -1, -1):
        acc = ws[x + i]
        for j in range(i + 1, n):
            acc -= ws[a + j * n + i] * ws[x + j]
        ws[x + i] = acc * ws[a + i * n + i]
    return pmax / pmin if pmin > 0.0 else np.inf


@njit(**JIT)
def _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2):
    """Symmetric positive (semi-)definite 3x3 solve by Cholesky, in scalars.

    Returns (x0, x1, x2, pivot ratio) as :func:`_chol_solve`.
    """
    tol = _PIVOT_RTOL * max(a00, max(a11, a22))
    pmin = np.inf
    pmax = 0.0
    if a00 > tol:
        l00 = np.sqrt(a00)
        pmin = min(pmin, a00)
        pmax = max(pmax, a00)
        l10 = a01 / l00
        l20 = a02 / l00
    else:
        l00 = l10 = l20 = 0.0
        pmin = 0.0
    d1 = a11 - l10 * l10
    if d1 > tol:
        l11 = np.sqrt(d1)
        pmin = min(pmin, d1)
        pmax = max(pmax, d1)
        l21 = (a12 - l20 * l10) / l11
    else:
        l11 = l21 = 0.0
        pmin = 0.0
    d2 = a22 - l20 * l20 - l21 * l21
    if d2 > tol:
        l22 = np.sqrt(d2)
        pmin = min(pmin, d2)
        pmax = max(pmax, d2)
    else:
        l22 = 0.0
        pmin = 0.0
    y0 = b0 / l00 if l00 > 0.0 else 0.0
    y1 = (b1 - l10 * y0) / l11 if l11 > 0.0 else 0.0
    y2 = (b2 - l20 * y0 - l21 * y1) / l22 if l22 > 0.0 else 0.0
    x2 = y2 / l22 if l22 > 0.0 else 0.0
    x1 = (y1 - l21 * x2) / l11 if l11 > 0.0 else 0.0
    x0 = (y0 - l10 * x1 - l20 * x2) / l00 if l00 > 0.0 else 0.0
    return x0, x1, x2, (pmax / pmin if pmin > 0.0 else np.inf)


@njit(**JIT_INLINE)
def residual_rows(P, geo, arate, brate, twist, residual):
    """No-slip residual L X_dot + J* q_dot (12,), per leg (x_C, y_C, z_C), m/s."""
    v0, v1, v2, w0, w1, w2 = twist[0], twist[1], twist[2], twist[3], twist[4], twist[5]
    for i in range(4):
        b = GS * i
        sx, sy, sz = geo[b], geo[b + 1], geo[b + 2]
        gx = v0 + w1 * sz - w2 * sy + geo[b + 3] * arate[i]
        gy = v1 + w2 * sx - w0 * sz + geo[b + 4] * arate[i]
        gz = v2 + w0 * sy - w1 * sx + geo[b + 5] * arate[i]
        residual[3 * i] = (geo[b + 6] * gx + geo[b + 7] * gy + geo[b + 8] * gz
                           - P[i, P_RAD] * brate[i])
        residual[3 * i + 1] = geo[b + 9] * gx + geo[b + 10] * gy + geo[b + 11] * gz
        residual[3 * i + 2] = geo[b + 12] * gx + geo[b + 13] * gy + geo[b + 14] * gz


# --------------------------------------------------------------------------- solves


@njit(**JIT_INLINE)
def forward_from_geometry(P, geo, arate, brate, twist, residual):
    """Forward model (paper eq. 7, least squares): twist (6,) and residual (12,).

    Closed-form structure (module notes): a 3x3 solve for w about the mean
    sprocket centre, then v. Returns a bound on the condition number of the
    centred 3x3 system I_c (inf if the sprocket centres are collinear).
    """
    cx = 0.0
    cy = 0.0
    cz = 0.0
    for i in range(4):
        cx += geo[GS * i]
        cy += geo[GS * i + 1]
        cz += geo[GS * i + 2]
    cx *= 0.25
    cy *= 0.25
    cz *= 0.25
    mx = 0.0
    my = 0.0
    mz = 0.0
    bx = 0.0
    by = 0.0
    bz = 0.0
    ixx = 0.0
    iyy = 0.0
    izz = 0.0
    ixy = 0.0
    ixz = 0.0
    iyz = 0.0
    for i in range(4):
        b = GS * i
        rb = P[i, P_RAD] * brate[i]
        ux = rb * geo[b + 6] - geo[b + 3] * arate[i]
        uy = rb * geo[b + 7] - geo[b + 4] * arate[i]
        uz = rb * geo[b + 8] - geo[b + 5] * arate[i]
        mx += ux
        my += uy
        mz += uz
        dx = geo[b] - cx
        dy = geo[b + 1] - cy
        dz = geo[b + 2] - cz
        bx += dy * uz - dz * uy
        by += dz * ux - dx * uz
        bz += dx * uy - dy * ux
        xx = dx * dx
        yy = dy * dy
        zz = dz * dz
        ixx += yy + zz
        iyy += xx + zz
        izz += xx + yy
        ixy -= dx * dy
        ixz -= dx * dz
        iyz -= dy * dz
    # adjugate (one division, no serial square roots); Cholesky where near singular
    c00 = iyy * izz - iyz * iyz
    c01 = ixz * iyz - ixy * izz
    c02 = ixy * iyz - ixz * iyy
    det = ixx * c00 + ixy * c01 + ixz * c02
    tr = ixx + iyy + izz
    if det > 1e-6 * tr * tr * tr:
        c11 = ixx * izz - ixz * ixz
        c12 = ixy * ixz - ixx * iyz
        c22 = ixx * iyy - ixy * ixy
        inv = 1.0 / det
        w0 = (c00 * bx + c01 * by + c02 * bz) * inv
        w1 = (c01 * bx + c11 * by + c12 * bz) * inv
        w2 = (c02 * bx + c12 * by + c22 * bz) * inv
        cond = tr * tr * tr * inv  # an upper bound on the condition number of I_c
    else:
        w0, w1, w2, cond = _solve3(ixx, ixy, ixz, iyy, iyz, izz, bx, by, bz)
    twist[0] = 0.25 * mx - (w1 * cz - w2 * cy)
    twist[1] = 0.25 * my - (w2 * cx - w0 * cz)
    twist[2] = 0.25 * mz - (w0 * cy - w1 * cx)
    twist[3] = w0
    twist[4] = w1
    twist[5] = w2
    residual_rows(P, geo, arate, brate, twist, residual)
    return cond


@njit(**JIT)
def weighted_forward_from_geometry(P, geo, arate, brate, weights, track_scale, twist,
                                   residual, ws):
    """Weighted least-squares twist (6,) with the sprocket speeds scaled by
    ``track_scale``, and the unweighted no-slip residual (12,) at the nominal rates."""
    for a in range(42):
        ws[a] = 0.0
    for i in range(4):
        b = GS * i
        sx, sy, sz = geo[b], geo[b + 1], geo[b + 2]
        for k in range(3):
            o = b + 6 + 3 * k
            cx, cy, cz = geo[o], geo[o + 1], geo[o + 2]
            ws[42] = cx
            ws[43] = cy
            ws[44] = cz
            ws[45] = sy * cz - sz * cy
            ws[46] = sz * cx - sx * cz
            ws[47] = sx * cy - sy * cx
            rhs = -(cx * geo[b + 3] + cy * geo[b + 4] + cz * geo[b + 5]) * arate[i]
            if k == 0:
                rhs += P[i, P_RAD] * brate[i] * track_scale
            w = weights[3 * i + k]
            for a in range(6):
                ws[36 + a] += w * ws[42 + a] * rhs
                for c in range(a, 6):
                    ws[6 * a + c] += w * ws[42 + a] * ws[42 + c]
    for a in range(6):
        for c in range(a):
            ws[6 * a + c] = ws[6 * c + a]
    _chol_solve(ws, 0, 6, 36, 48)
    for a in range(6):
        twist[a] = ws[48 + a]
    residual_rows(P, geo, arate, brate, twist, residual)


@njit(**JIT_INLINE)
def _ldl5(a00, a01, a02, a03, a04, a11, a12, a13, a14, a22, a23, a24, a33, a34, a44,
          b0, b1, b2, b3, b4):
    """Symmetric positive (semi-)definite 5x5 solve by LDL^T, in scalars (no square roots).

    Same pivot rule as :func:`_chol_solve` (the LDL^T pivots d_k are the
    squares of the Cholesky pivots): a pivot at or below _PIVOT_RTOL times
    the largest diagonal entry is zeroed, with its unknown. Returns
    (x0, ..., x4, ratio of the largest to the smallest pivot, inf if one was zeroed).
    """
    tol = _PIVOT_RTOL * max(max(max(a00, a11), max(a22, a33)), a44)
    pmin = np.inf
    pmax = 0.0
    # column 0
    d = a00
    if d <= tol:
        i0 = 0.0
        pmin = 0.0
    else:
        i0 = 1.0 / d
        pmin = min(pmin, d)
        pmax = max(pmax, d)
    l10 = a01 * i0
    l20 = a02 * i0
    l30 = a03 * i0
    l40 = a04 * i0
    a11 -= l10 * a01
    a12 -= l20 * a01
    a13 -= l30 * a01
    a14 -= l40 * a01
    a22 -= l20 * a02
    a23 -= l30 * a02
    a24 -= l40 * a02
    a33 -= l30 * a03
    a34 -= l40 * a03
    a44 -= l40 * a04
    # column 1
    d = a11
    if d <= tol:
        i1 = 0.0
        pmin = 0.0
    else:
        i1 = 1.0 / d
        pmin = min(pmin, d)
        pmax = max(pmax, d)
    l21 = a12 * i1
    l31 = a13 * i1
    l41 = a14 * i1
    a22 -= l21 * a12
    a23 -= l31 * a12
    a24 -= l41 * a12
    a33 -= l31 * a13
    a34 -= l41 * a13
    a44 -= l41 * a14
    # column 2
    d = a22
    if d <= tol:
        i2 = 0.0
        pmin = 0.0
    else:
        i2 = 1.0 / d
        pmin = min(pmin, d)
        pmax = max(pmax, d)
    l32 = a23 * i2
    l42 = a24 * i2
    a33 -= l32 * a23
    a34 -= l42 * a23
    a44 -= l42 * a24
    # column 3
    d = a33
    if d <= tol:
        i3 = 0.0
        pmin = 0.0
    else:
        i3 = 1.0 / d
        pmin = min(pmin, d)
        pmax = max(pmax, d)
    l43 = a34 * i3
    a44 -= l43 * a34
    # column 4
    d = a44
    if d <= tol:
        i4 = 0.0
        pmin = 0.0
    else:
        i4 = 1.0 / d
        pmin = min(pmin, d)
        pmax = max(pmax, d)
    # L y = b, then x = L^-T D^-1 y (a zeroed pivot has a zero column in L: its x is 0)
    y1 = b1 - l10 * b0
    y2 = b2 - l20 * b0 - l21 * y1
    y3 = b3 - l30 * b0 - l31 * y1 - l32 * y2
    y4 = b4 - l40 * b0 - l41 * y1 - l42 * y2 - l43 * y3
    x4 = y4 * i4
    x3 = y3 * i3 - l43 * x4
    x2 = y2 * i2 - l32 * x3 - l42 * x4
    x1 = y1 * i1 - l21 * x2 - l31 * x3 - l41 * x4
    x0 = b0 * i0 - l10 * x1 - l20 * x2 - l30 * x3 - l40 * x4
    return x0, x1, x2, x3, x4, (pmax / pmin if pmin > 0.0 else np.inf)


@njit(**JIT_INLINE)
def coordinated_from_geometry(P, geo, arate, vx, brate, twist, ws):
    """Coordinated sprocket rates brate (4,) and the twist (6,) for forward speed vx.

    The eight (y_C, z_C) rows in the five unknowns (vy, vz, wx, wy, wz),
    by their 5x5 normal equations (accumulated in scalars, solved by
    :func:`_ldl5`); then each x_C row gives its beta_dot. Returns the
    condition number of the normal matrix to within a modest factor.
    ``ws`` is not used (kept for the callers' signature).
    """
    a00 = a01 = a02 = a03 = a04 = 0.0
    a11 = a12 = a13 = a14 = 0.0
    a22 = a23 = a24 = 0.0
    a33 = a34 = a44 = 0.0
    b0 = b1 = b2 = b3 = b4 = 0.0
    for i in range(4):
        b = GS * i
        sx, sy, sz = geo[b], geo[b + 1], geo[b + 2]
        ja0, ja1, ja2 = geo[b + 3], geo[b + 4], geo[b + 5]
        ai = arate[i]
        for k in (1, 2):
            o = b + 6 + 3 * k
            cx, cy, cz = geo[o], geo[o + 1], geo[o + 2]
            r1 = cy
            r2 = cz
            r3 = sy * cz - sz * cy
            r4 = sz * cx - sx * cz
            r5 = sx * cy - sy * cx
            rhs = -(cx * vx + (cx * ja0 + cy * ja1 + cz * ja2) * ai)
            b0 += r1 * rhs
            b1 += r2 * rhs
            b2 += r3 * rhs
            b3 += r4 * rhs
            b4 += r5 * rhs
            a00 += r1 * r1
            a01 += r1 * r2
            a02 += r1 * r3
            a03 += r1 * r4
            a04 += r1 * r5
            a11 += r2 * r2
            a12 += r2 * r3
            a13 += r2 * r4
            a14 += r2 * r5
            a22 += r3 * r3
            a23 += r3 * r4
            a24 += r3 * r5
            a33 += r4 * r4
            a34 += r4 * r5
            a44 += r5 * r5
    v1, v2, w0, w1, w2, cond = _ldl5(a00, a01, a02, a03, a04, a11, a12, a13, a14, a22, a23,
                                     a24, a33, a34, a44, b0, b1, b2, b3, b4)
    v0 = vx
    twist[0] = v0
    twist[1] = v1
    twist[2] = v2
    twist[3] = w0
    twist[4] = w1
    twist[5] = w2
    for i in range(4):
        b = GS * i
        sx, sy, sz = geo[b], geo[b + 1], geo[b + 2]
        gx = v0 + w1 * sz - w2 * sy + geo[b + 3] * arate[i]
        gy = v1 + w2 * sx - w0 * sz + geo[b + 4] * arate[i]
        gz = v2 + w0 * sy - w1 * sx + geo[b + 5] * arate[i]
        brate[i] = (geo[b + 6] * gx + geo[b + 7] * gy + geo[b + 8] * gz) / P[i, P_RAD]
    return cond


@njit(**JIT)
def _leg_block(P, geo, i):
    """The 3x2 block [a, -r e_x] of J* for leg i: (a0, a1, a2, r, sigma_1, sigma_2).

    sigma_1 >= sigma_2 are its singular values, exactly: sigma_1 sigma_2 =
    |a x r e_x| = r |a_yz| and sigma_1^2 + sigma_2^2 = |a|^2 + r^2.
    """
    b = GS * i
    j0, j1, j2 = geo[b + 3], geo[b + 4], geo[b + 5]
    a0 = geo[b + 6] * j0 + geo[b + 7] * j1 + geo[b + 8] * j2
    a1 = geo[b + 9] * j0 + geo[b + 10] * j1 + geo[b + 11] * j2
    a2 = geo[b + 12] * j0 + geo[b + 13] * j1 + geo[b + 14] * j2
    r = P[i, P_RAD]
    t = a0 * a0 + a1 * a1 + a2 * a2 + r * r
    d = r * np.sqrt(a1 * a1 + a2 * a2)
    disc = t * t - 4.0 * d * d
    s1 = np.sqrt(0.5 * (t + np.sqrt(disc if disc > 0.0 else 0.0)))
    s2 = d / s1 if s1 > 0.0 else 0.0
    return a0, a1, a2, r, s1, s2


@njit(**JIT)
def _leg_rates(a0, a1, a2, r, full, y0, y1, y2):
    """Least-squares (alpha_dot, beta_dot) of [a, -r e_x] q = y; minimum norm if not ``full``."""
    if full:
        al = (a1 * y1 + a2 * y2) / (a1 * a1 + a2 * a2)
        return al, (a0 * al - y0) / r
    # rank 1: only the e_x component is reachable (a is along e_x)
    den = a0 * a0 + r * r
    return y0 * a0 / den, -y0 * r / den


@njit(**JIT)
def inverse_from_geometry(P, geo, twist, q_dot, residual):
    """Inverse solve: minimum-norm least-squares q_dot (8,) of J* q_dot = -L X_dot.

    Leg by leg in closed form. Returns (rank of J*, its condition number),
    both exact (the singular values of each 3x2 block are known in closed
    form).
    """
    smax = 0.0
    smin = np.inf
    for i in range(4):
        _, _, _, _, s1, s2 = _leg_block(P, geo, i)
        smax = max(smax, s1)
        smin = min(smin, s2)
    tol = RANK_RTOL * smax
    rank = 0
    v0, v1, v2, w0, w1, w2 = twist[0], twist[1], twist[2], twist[3], twist[4], twist[5]
    for i in range(4):
        b = GS * i
        a0, a1, a2, r, s1, s2 = _leg_block(P, geo, i)
        full = s2 > tol
        rank += 2 if full else 1
        sx, sy, sz = geo[b], geo[b + 1], geo[b + 2]
        gx = v0 + w1 * sz - w2 * sy
        gy = v1 + w2 * sx - w0 * sz
        gz = v2 + w0 * sy - w1 * sx
        y0 = -(geo[b + 6] * gx + geo[b + 7] * gy + geo[b + 8] * gz)
        y1 = -(geo[b + 9] * gx + geo[b + 10] * gy + geo[b + 11] * gz)
        y2 = -(geo[b + 12] * gx + geo[b + 13] * gy + geo[b + 14] * gz)
        al, be = _leg_rates(a0, a1, a2, r, full, y0, y1, y2)
        q_dot[2 * i] = al
        q_dot[2 * i + 1] = be
        residual[3 * i] = a0 * al - r * be - y0
        residual[3 * i + 1] = a1 * al - y1
        residual[3 * i + 2] = a2 * al - y2
    cond = smax / smin if smin > 0.0 else np.inf
    return rank, cond


@njit(**JIT)
def _twist_column(geo, b, j, k):
    """Row k (in {C}) of the column of L_i for twist component j: C_R_B c_j."""
    o = b + 6 + 3 * k
    if j < 3:
        return geo[o + j]
    sx, sy, sz = geo[b], geo[b + 1], geo[b + 2]
    # c = e_m x s
    if j == 3:
        cx, cy, cz = 0.0, -sz, sy
    elif j == 4:
        cx, cy, cz = sz, 0.0, -sx
    else:
        cx, cy, cz = -sy, sx, 0.0
    return geo[o] * cx + geo[o + 1] * cy + geo[o + 2] * cz


@njit(**JIT)
def posture_from_geometry(P, geo, task_mask, twist, q_dot, residual, ws):
    """Posture inverse: task twist components met, free ones and q_dot by least squares.

    ``task_mask`` (6,) int: 1 for a task component, whose value is read from
    ``twist``; the free components of ``twist`` are overwritten. Solves
    ``[L_free, J*] [X_free; q_dot] = -L_task X_task`` by eliminating q_dot leg
    by leg (module notes). Returns (full_rank, condition estimate):
    ``full_rank`` is 1 when every leg block and the reduced system have full
    rank (then the answer is the unique least-squares solution, as the
    reference's); otherwise the answer is finite but not necessarily the
    minimum-norm one. ``ws``: at least 64 floats.
    """
    nf = 0
    for j in range(6):
        if task_mask[j] == 0:
            twist[j] = 0.0
            nf += 1
    smax = 0.0
    for i in range(4):
        _, _, _, _, s1, _ = _leg_block(P, geo, i)
        smax = max(smax, s1)
    tol = RANK_RTOL * smax
    full_rank = 1
    sig_lo = np.inf
    # reduced system: rows at ws[8 * row + col], col nf = rhs; at most 8 rows
    m = 0
    v0, v1, v2, w0, w1, w2 = twist[0], twist[1], twist[2], twist[3], twist[4], twist[5]
    for i in range(4):
        b = GS * i
        a0, a1, a2, r, s1, s2 = _leg_block(P, geo, i)
        sx, sy, sz = geo[b], geo[b + 1], geo[b + 2]
        gx = v0 + w1 * sz - w2 * sy
        gy = v1 + w2 * sx - w0 * sz
        gz = v2 + w0 * sy - w1 * sx
        y1 = -(geo[b + 9] * gx + geo[b + 10] * gy + geo[b + 11] * gz)
        y2 = -(geo[b + 12] * gx + geo[b + 13] * gy + geo[b + 14] * gz)
        sig_lo = min(sig_lo, s2)
        if s2 > tol:
            ayz = np.sqrt(a1 * a1 + a2 * a2)
            n1 = -a2 / ayz
            n2 = a1 / ayz
            c = 0
            for j in range(6):
                if task_mask[j] == 0:
                    ws[8 * m + c] = n1 * _twist_column(geo, b, j, 1) + n2 * _twist_column(
                        geo, b, j, 2)
                    c += 1
            ws[8 * m + nf] = n1 * y1 + n2 * y2
            m += 1
        else:
            full_rank = 0
            for k in (1, 2):
                c = 0
                for j in range(6):
                    if task_mask[j] == 0:
                        ws[8 * m + c] = _twist_column(geo, b, j, k)
                        c += 1
                ws[8 * m + nf] = y1 if k == 1 else y2
                m += 1
    # modified Gram-Schmidt on [A | rhs] (m x (nf + 1)); R at ws[64 + 7 * j + k]
    cnorm = 0.0
    for c in range(nf):
        acc = 0.0
        for row in range(m):
            acc += ws[8 * row + c] * ws[8 * row + c]
        cnorm = max(cnorm, np.sqrt(acc))
    rtol = RANK_RTOL * max(cnorm, smax)
    dmin = np.inf
    dmax = 0.0
    for c in range(nf):
        acc = 0.0
        for row in range(m):
            acc += ws[8 * row + c] * ws[8 * row + c]
        rcc = np.sqrt(acc)
        if rcc <= rtol:
            full_rank = 0
            ws[64 + 7 * c + c] = 0.0
            dmin = 0.0
            for k in range(c + 1, nf + 1):
                ws[64 + 7 * c + k] = 0.0
            continue
        dmin = min(dmin, rcc)
        dmax = max(dmax, rcc)
        ws[64 + 7 * c + c] = rcc
        for row in range(m):
            ws[8 * row + c] /= rcc
        for k in range(c + 1, nf + 1):
            acc = 0.0
            for row in range(m):
                acc += ws[8 * row + c] * ws[8 * row + k]
            ws[64 + 7 * c + k] = acc
            for row in range(m):
                ws[8 * row + k] -= acc * ws[8 * row + c]
    # back substitution into the free twist components (in order)
    for c in range(nf - 1, -1, -1):
        rcc = ws[64 + 7 * c + c]
        if rcc > 0.0:
            acc = ws[64 + 7 * c + nf]
            for k in range(c + 1, nf):
                acc -= ws[64 + 7 * c + k] * ws[120 + k]
            ws[120 + c] = acc / rcc
        else:
            ws[120 + c] = 0.0
    c = 0
    for j in range(6):
        if task_mask[j] == 0:
            twist[j] = ws[120 + c]
            c += 1
    # the rates, leg by leg, for the whole twist
    v0, v1, v2, w0, w1, w2 = twist[0], twist[1], twist[2], twist[3], twist[4], twist[5]
    for i in range(4):
        b = GS * i
        a0, a1, a2, r, s1, s2 = _leg_block(P, geo, i)
        sx, sy, sz = geo[b], geo[b + 1], geo[b + 2]
        gx = v0 + w1 * sz - w2 * sy
        gy = v1 + w2 * sx - w0 * sz
        gz = v2 + w0 * sy - w1 * sx
        y0 = -(geo[b + 6] * gx + geo[b + 7] * gy + geo[b + 8] * gz)
        y1 = -(geo[b + 9] * gx + geo[b + 10] * gy + geo[b + 11] * gz)
        y2 = -(geo[b + 12] * gx + geo[b + 13] * gy + geo[b + 14] * gz)
        al, be = _leg_rates(a0, a1, a2, r, s2 > tol, y0, y1, y2)
        q_dot[2 * i] = al
        q_dot[2 * i + 1] = be
        residual[3 * i] = a0 * al - r * be - y0
        residual[3 * i + 1] = a1 * al - y1
        residual[3 * i + 2] = a2 * al - y2
    lo = min(sig_lo, dmin)
    hi = max(smax, dmax)
    est = hi / lo if lo > 0.0 else np.inf
    if full_rank == 1 and nf > 0:
        # |R|_F |R^-1|_F >= cond(R) = cond of the reduced system (R^-1 at ws[8 j + k])
        rf = 0.0
        rinv = 0.0
        for c in range(nf - 1, -1, -1):
            inv = 1.0 / ws[64 + 7 * c + c]
            for k in range(nf):
                ws[8 * c + k] = 0.0
            ws[8 * c + c] = inv
            for k in range(c + 1, nf):
                acc = 0.0
                for j in range(c + 1, k + 1):
                    acc += ws[64 + 7 * c + j] * ws[8 * j + k]
                ws[8 * c + k] = -acc * inv
            for k in range(c, nf):
                rf += ws[64 + 7 * c + k] * ws[64 + 7 * c + k]
                rinv += ws[8 * c + k] * ws[8 * c + k]
        est = max(est, np.sqrt(rf * rinv))
    return full_rank, est


# --------------------------------------------------------------------------- slip models


@njit(**JIT)
def contact_loads(P, mp, p, R, geo, loads, ws):
    """Normal loads (4,) N from the static balance of the weight (see quadcrawler.slip).

    ``mp``: the mass parameters (:func:`mass_params`). Minimum-norm loads of the
    three balance equations; patches with negative load lift off and the
    rest are solved again. ``ws``: at least 40 floats.
    """
    for j in range(3):
        acc = mp[M_PAY] * mp[M_PAYB + j]
        for i in range(4):
            sj = geo[GS * i + j]
            acc += P[i, P_MLINK] * 0.5 * (P[i, j] + sj) + P[i, P_MCRAWLER] * sj
        ws[j] = acc / mp[M_TOTAL]
    cx = p[0] + R[0, 0] * ws[0] + R[0, 1] * ws[1] + R[0, 2] * ws[2]
    cy = p[1] + R[1, 0] * ws[0] + R[1, 1] * ws[1] + R[1, 2] * ws[2]
    for i in range(4):
        b = GS * i
        ax = p[0] + R[0, 0] * geo[b] + R[0, 1] * geo[b + 1] + R[0, 2] * geo[b + 2]
        ay = p[1] + R[1, 0] * geo[b] + R[1, 1] * geo[b + 1] + R[1, 2] * geo[b + 2]
        ws[3 + i] = ax - P[i, P_RAD] * geo[b + G_N] - cx
        ws[7 + i] = ay - P[i, P_RAD] * geo[b + G_N + 1] - cy
        ws[11 + i] = 1.0
    weight = mp[M_TOTAL] * mp[M_G]
    for _ in range(4):
        for a in range(9):
            ws[15 + a] = 0.0
        for i in range(4):
            if ws[11 + i] > 0.0:
                a1, a2 = ws[3 + i], ws[7 + i]
                ws[15] += 1.0
                ws[16] += a1
                ws[17] += a2
                ws[19] += a1 * a1
                ws[20] += a1 * a2
                ws[23] += a2 * a2
        ws[18] = ws[16]
        ws[21] = ws[17]
        ws[22] = ws[20]
        ws[27] = weight
        ws[28] = 0.0
        ws[29] = 0.0
        _chol_solve(ws, 15, 3, 27, 24)
        negative = False
        for i in range(4):
            if ws[11 + i] > 0.0:
                loads[i] = ws[24] + ws[25] * ws[3 + i] + ws[26] * ws[7 + i]
                if loads[i] < 0.0:
                    negative = True
            else:
                loads[i] = 0.0
        if not negative:
            break
        for i in range(4):
            if loads[i] <= 0.0:
                ws[11 + i] = 0.0
    for i in range(4):
        loads[i] = max(loads[i], 0.0)


# --------------------------------------------------------------------------- contact projection


@njit(**JIT_INLINE)
def _matmul3(A, B, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(**JIT)
def project_to_contact(P, alpha, p, R, tkind, tparams, mode, weight_alpha, iterations, tol,
                       geo, ws, E, Rn):
    """Position-level correction: put every sprocket centre at r from its support plane.

    Gauss-Newton on the four gaps g. The correction is the smallest weighted
    change of the pose (height z, and rotations about the world x and y axes
    through the {B} origin; x, y and yaw are kept) and, with ``mode`` 2, of the
    joint angles (weighted ``weight_alpha`` times heavier), that zeroes the
    linearised gaps; with ``mode`` 1 only the pose moves (least squares). A
    joint sitting at one of its limits is not moved. p, R and alpha are
    updated in place; ``geo`` is left holding the final state's geometry.
    Returns the largest |gap| left (m). ``ws``: at least 80 floats; E, Rn:
    3x3 scratch.
    """
    # G (4x7) at ws[0:28], g at ws[28:32], d at ws[32:39], M (4x4) at ws[39:55],
    # y at ws[55:59], rhs at ws[59:63], th at ws[63:66]
    worst = 0.0
    for it in range(iterations + 1):
        geometry(P, alpha, p, R, tkind, tparams, geo)
        worst = 0.0
        for i in range(4):
            b = GS * i
            rz = R[2, 0] * geo[b] + R[2, 1] * geo[b + 1] + R[2, 2] * geo[b + 2]
            gi = (p[2] + rz - geo[b + G_H]) * geo[b + G_N + 2] - P[i, P_RAD]
            ws[28 + i] = gi
            worst = max(worst, abs(gi))
        if worst <= tol or it == iterations:
            break
        for i in range(4):  # the gaps' Jacobian G, only when a correction is made
            b = GS * i
            sx, sy, sz = geo[b], geo[b + 1], geo[b + 2]
            rx = R[0, 0] * sx + R[0, 1] * sy + R[0, 2] * sz
            ry = R[1, 0] * sx + R[1, 1] * sy + R[1, 2] * sz
            rz = R[2, 0] * sx + R[2, 1] * sy + R[2, 2] * sz
            nx, ny, nz = geo[b + G_N], geo[b + G_N + 1], geo[b + G_N + 2]
            g = 7 * i
            ws[g] = nz
            ws[g + 1] = ry * nz - rz * ny  # (r x n)_x
            ws[g + 2] = rz * nx - rx * nz  # (r x n)_y
            jx = R[0, 0] * geo[b + 3] + R[0, 1] * geo[b + 4] + R[0, 2] * geo[b + 5]
            jy = R[1, 0] * geo[b + 3] + R[1, 1] * geo[b + 4] + R[1, 2] * geo[b + 5]
            jz = R[2, 0] * geo[b + 3] + R[2, 1] * geo[b + 4] + R[2, 2] * geo[b + 5]
            for k in range(4):
                ws[g + 3 + k] = 0.0
            if P[i, P_LO] < alpha[i] < P[i, P_HI]:  # a joint at its stop is held rigid
                ws[g + 3 + i] = nx * jx + ny * jy + nz * jz
        for k in range(7):
            ws[32 + k] = 0.0
        if mode == 2:
            # d = -W^-2 G^T (G W^-2 G^T)^-1 g, W = diag(1, 1, 1, w, w, w, w)
            winv2 = 1.0 / (weight_alpha * weight_alpha)
            for a in range(4):
                for c in range(4):
                    acc = ws[7 * a] * ws[7 * c] + ws[7 * a + 1] * ws[7 * c + 1] + ws[
                        7 * a + 2] * ws[7 * c + 2]
                    acc2 = 0.0
                    for k in range(3, 7):
                        acc2 += ws[7 * a + k] * ws[7 * c + k]
                    ws[39 + 4 * a + c] = acc + acc2 * winv2
                ws[39 + 5 * a] += 1e-15
                ws[59 + a] = -ws[28 + a]
            _chol_solve(ws, 39, 4, 59, 55)
            for k in range(7):
                acc = 0.0
                for a in range(4):
                    acc += ws[7 * a + k] * ws[55 + a]
                ws[32 + k] = acc * (1.0 if k < 3 else winv2)
        else:
            for a in range(3):
                acc = 0.0
                for i in range(4):
                    acc -= ws[7 * i + a] * ws[28 + i]
                ws[59 + a] = acc
                for c in range(3):
                    acc = 0.0
                    for i in range(4):
                        acc += ws[7 * i + a] * ws[7 * i + c]
                    ws[39 + 3 * a + c] = acc
                ws[39 + 4 * a] += 1e-15
            _chol_solve(ws, 39, 3, 59, 55)
            for k in range(3):
                ws[32 + k] = ws[55 + k]
        p[2] += ws[32]
        _rotation_exp3(ws[33], ws[34], 0.0, E)
        _matmul3(E, R, Rn)  # world-frame rotation about the {B} origin
        for a in range(3):
            for c in range(3):
                R[a, c] = Rn[a, c]
        for i in range(4):
            alpha[i] = min(max(alpha[i] + ws[35 + i], P[i, P_LO]), P[i, P_HI])
    return worst


# --------------------------------------------------------------------------- simulator


@njit(**JIT_INLINE)
def _segment(times, t):
    """Piecewise-linear interpolation weights: (j, w) with value = (1-w) y[j] + w y[j+1].

    Held constant outside ``times`` (as np.interp)."""
    n = times.size
    if n == 1 or t <= times[0]:
        return 0, 0.0
    if t >= times[n - 1]:
        return n - 2, 1.0
    lo = 0
    hi = n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if times[mid] <= t:
            lo = mid
        else:
            hi = mid
    return lo, (t - times[lo]) / (times[lo + 1] - times[lo])


@njit(**JIT_INLINE)
def _lerp(table, j, w, i):
    if table.shape[0] == 1:
        return table[0, i]
    return (1.0 - w) * table[j, i] + w * table[j + 1, i]


@njit(**JIT_INLINE)
def _lerp1(values, j, w):
    if values.size == 1:
        return values[0]
    return (1.0 - w) * values[j] + w * values[j + 1]


SKIP_RTOL = 1e-13
"""Relative bound on |twist_ls - twist_coordinated| below which the forward solve is skipped."""


@njit(**JIT_INLINE)
def _coordinated_is_least_squares(P, geo, arate, brate, twist, residual):
    """Whether the coordinated twist is the forward model's least-squares twist.

    Fills ``residual`` (12,) with the no-slip residual e of the coordinated
    solution (twist, arate, brate) and returns True when the least-squares
    twist of :func:`forward_from_geometry` for the same rates provably
    differs from ``twist`` by at most ``SKIP_RTOL |twist|``.

    Proof. Let L be the 12x6 constraint matrix, b = J* q_dot and
    e = L X_c + b the residual of the coordinated twist X_c. The forward
    model's twist is X_ls = -M^-1 L^T b with M = L^T L (L has full column
    rank when the bound below is finite), so X_ls - X_c = -M^-1 L^T e and
    ``|X_ls - X_c| <= |e| / sigma_min(L) = |e| / sqrt(lambda_min(M))``.
    Since every C_R_B is orthogonal, M = sum_i [[I, -S_i], [S_i, -S_i^2]]
    (S_i = S(s_i)). With c the mean sprocket centre and d_i = s_i - c
    (sum d_i = 0, so the cross terms cancel), M = T^T diag(4 I, I_c) T with
    T = [[I, -S(c)], [0, I]] and I_c = sum |d_i|^2 I - d_i d_i^T. Hence
    lambda_min(M) >= min(4, lambda_min(I_c)) / |T^-1|^2 and
    |T^-1| = |[[I, S(c)], [0, I]]| <= 1 + |c|. For the 3x3 SPD I_c with
    eigenvalues l1 <= l2 <= l3, l1 = det / (l2 l3) >= 4 det / tr^2. So

        |X_ls - X_c|^2 <= |e|^2 (1 + |c|)^2 / min(4, 4 det(I_c) / tr(I_c)^2),

    and the test below is that bound <= (SKIP_RTOL |X_c|)^2. It holds when
    the coordinated solve meets all twelve equations to round-off (e.g.
    mirrored legs on flat or sloped ground), and then X_c is the least-squares
    twist to well inside the forward solve's own round-off; otherwise the
    caller runs the forward solve. ``residual`` is e, which differs from the
    least-squares residual by at most |L| |X_ls - X_c|.
    """
    residual_rows(P, geo, arate, brate, twist, residual)
    e2 = 0.0
    for j in range(12):
        e2 += residual[j] * residual[j]
    x2 = 0.0
    for j in range(6):
        x2 += twist[j] * twist[j]
    if e2 == 0.0:
        return True  # X_c meets the equations exactly: it is the least-squares twist
    cx = 0.25 * (geo[0] + geo[GS] + geo[2 * GS] + geo[3 * GS])
    cy = 0.25 * (geo[1] + geo[GS + 1] + geo[2 * GS + 1] + geo[3 * GS + 1])
    cz = 0.25 * (geo[2] + geo[GS + 2] + geo[2 * GS + 2] + geo[3 * GS + 2])
    ixx = iyy = izz = ixy = ixz = iyz = 0.0
    for i in range(4):
        b = GS * i
        dx = geo[b] - cx
        dy = geo[b + 1] - cy
        dz = geo[b + 2] - cz
        ixx += dy * dy + dz * dz
        iyy += dx * dx + dz * dz
        izz += dx * dx + dy * dy
        ixy -= dx * dy
        ixz -= dx * dz
        iyz -= dy * dz
    det = (ixx * (iyy * izz - iyz * iyz) + ixy * (ixz * iyz - ixy * izz)
           + ixz * (ixy * iyz - ixz * iyy))
    tr = ixx + iyy + izz
    if not det > 0.0:
        return False
    lam = min(4.0, 4.0 * det / (tr * tr))
    c1 = 1.0 + np.sqrt(cx * cx + cy * cy + cz * cz)
    return e2 * c1 * c1 <= SKIP_RTOL * SKIP_RTOL * x2 * lam


SINCOS_EXACT_EVERY = 50
"""Steps between exact (libm) evaluations of cos and sin of alpha in the simulator.

In between they are carried from step to step by angle addition
(:func:`_sincos_shift`), a few ulp each. Rows with ``k % SINCOS_EXACT_EVERY == 0``
and the first row of each :func:`run_steps` call are exact; the simulator's chunk
length is a multiple, so a run does not depend on its chunking."""

_SIN_SERIES_MAX = 0.05  # |d| (rad) below which sin d, cos d - 1 come from their series


@njit(**JIT_INLINE)
def _sincos_shift(ca, sa, d):
    """cos and sin of (alpha + d) from ca = cos alpha, sa = sin alpha (angle addition).

    For |d| < _SIN_SERIES_MAX, sin d and cos d - 1 by their Taylor series to
    d^9 and d^10 (the next terms are below 1e-22 relative); the result is
    within a few ulp of libm's. Returns (nan, nan) for larger |d| (the caller
    then evaluates libm).
    """
    if not abs(d) < _SIN_SERIES_MAX:
        return np.nan, np.nan
    d2 = d * d
    sd = d * (1.0 - d2 * (1.0 / 6.0) * (1.0 - d2 * (1.0 / 20.0) * (1.0 - d2 * (1.0 / 42.0) * (
        1.0 - d2 * (1.0 / 72.0)))))
    cm = -0.5 * d2 * (1.0 - d2 * (1.0 / 12.0) * (1.0 - d2 * (1.0 / 30.0) * (1.0 - d2 * (
        1.0 / 56.0) * (1.0 - d2 * (1.0 / 90.0)))))
    return ca + (ca * cm - sa * sd), sa + (sa * cm + ca * sd)


@njit(**JIT)  # not inlined: two inlined copies tripled the first compile (65 s -> 23 s)
def _derivative(t, p, R, alpha, P, times, arates, brates, fspeed, mode, tkind, tparams, geo,
                ar, br, twist, residual, ws, geometry_fresh, fcode, slip_ratio, lateral_ratio,
                masses, loads, weights):
    """Rates at (t, state): fills ar, br, twist, residual.

    With ``geometry_fresh`` False, ``geo`` already holds this state's contact
    geometry."""
    j, w = _segment(times, t)
    for i in range(4):
        a = _lerp(arates, j, w, i)
        if alpha[i] >= P[i, P_HI] and a > 0.0:
            a = 0.0
        elif alpha[i] <= P[i, P_LO] and a < 0.0:
            a = 0.0
        ar[i] = a
    if geometry_fresh:
        geometry(P, alpha, p, R, tkind, tparams, geo)
    if mode == 1:
        coordinated_from_geometry(P, geo, ar, _lerp1(fspeed, j, w), br, twist, ws)
        if fcode == 0 and _coordinated_is_least_squares(P, geo, ar, br, twist, residual):
            return  # the forward solve would return this twist (to SKIP_RTOL)
    else:
        for i in range(4):
            br[i] = _lerp(brates, j, w, i)
    if fcode == 0:
        forward_from_geometry(P, geo, ar, br, twist, residual)
    else:
        contact_loads(P, masses, p, R, geo, loads, ws)
        mean = 0.25 * (loads[0] + loads[1] + loads[2] + loads[3])
        for i in range(4):
            wi = loads[i] / mean if mean > 0.0 else 1.0
            if fcode == 1:
                weights[3 * i] = wi
                weights[3 * i + 1] = wi
                weights[3 * i + 2] = wi
            else:
                weights[3 * i] = wi
                weights[3 * i + 1] = wi * lateral_ratio
                weights[3 * i + 2] = wi * CONTACT_WEIGHT
        scale = 1.0 - slip_ratio if fcode == 2 else 1.0
        weighted_forward_from_geometry(P, geo, ar, br, weights, scale, twist, residual, ws)


@njit(**JIT_INLINE)
def _dexpinv(th, w0, w1, w2, out, k):
    """Inverse of the SO(3) exponential's differential for R = R0 exp(S(th)) and a
    body-frame angular velocity w (right trivialisation), to fourth order:
    th_dot = w + th x w / 2 + th x (th x w) / 12; into out[k]."""
    c0 = th[1] * w2 - th[2] * w1
    c1 = th[2] * w0 - th[0] * w2
    c2 = th[0] * w1 - th[1] * w0
    d0 = th[1] * c2 - th[2] * c1
    d1 = th[2] * c0 - th[0] * c2
    d2 = th[0] * c1 - th[1] * c0
    out[k, 0] = w0 + 0.5 * c0 + d0 / 12.0
    out[k, 1] = w1 + 0.5 * c1 + d1 / 12.0
    out[k, 2] = w2 + 0.5 * c2 + d2 / 12.0


@njit(**JIT)
def run_steps(k0, k1, dt, p, R, alpha, beta, P, times, arates, brates, fspeed, ipar, tparams,
              fpar, masses, out_p, out_R, out_alpha, out_beta, out_twist, out_ar, out_br,
              out_res, out_gap, out_cmd):
    """Advance rows k0 -> k1 with RKMK4 (Munthe-Kaas RK4 on SO(3)).

    ``ipar`` = [sprocket mode (1 coordinated), terrain kind, projection
    (0 none, 1 pose, 2 pose and legs), forward-model code];
    ``fpar`` = [alpha weight of the projection, slip ratio, lateral ratio].
    Row k of the outputs holds the state at t = k dt and the rates and twist
    evaluated there (the first stage of the next step). p, R, alpha, beta are
    updated in place. After each step (before its row is recorded), with
    a projection, one Gauss-Newton step of :func:`project_to_contact`
    removes the drift of the contact constraints.
    """
    mode, tkind, projection, fcode = ipar[0], ipar[1], ipar[2], ipar[3]
    weight_alpha, slip_ratio, lateral_ratio = fpar[0], fpar[1], fpar[2]
    # Every array used in the loop is a borrowed view (no owner): the inlined helpers'
    # argument bindings then cost no atomic reference-count updates. The arguments are
    # kept alive by the caller, the scratch by `owners` (used after the loop).
    owners = np.zeros(GEO_SIZE + 16 + 16 + 24 + 12 + 4 + 4 + 6 + 12 + 12 + 3 + 9 + 9 + 3 + 4
                      + WS_SIZE + 4 + 12 + 8 + 8)
    o = 0
    geo = _borrowed(owners[o:o + GEO_SIZE])
    o += GEO_SIZE
    ar = _borrowed(owners[o:o + 16].reshape((4, 4)))
    o += 16
    br = _borrowed(owners[o:o + 16].reshape((4, 4)))
    o += 16
    tw = _borrowed(owners[o:o + 24].reshape((4, 6)))
    o += 24
    res = _borrowed(owners[o:o + 12])
    o += 12
    ar1 = _borrowed(owners[o:o + 4])
    o += 4
    br1 = _borrowed(owners[o:o + 4])
    o += 4
    tw1 = _borrowed(owners[o:o + 6])
    o += 6
    kth = _borrowed(owners[o:o + 12].reshape((4, 3)))
    o += 12
    kp = _borrowed(owners[o:o + 12].reshape((4, 3)))
    o += 12
    th = _borrowed(owners[o:o + 3])
    o += 3
    Rs = _borrowed(owners[o:o + 9].reshape((3, 3)))
    o += 9
    E = _borrowed(owners[o:o + 9].reshape((3, 3)))
    o += 9
    ps = _borrowed(owners[o:o + 3])
    o += 3
    als = _borrowed(owners[o:o + 4])
    o += 4
    ws = _borrowed(owners[o:o + WS_SIZE])
    o += WS_SIZE
    loads = _borrowed(owners[o:o + 4])
    o += 4
    weights = _borrowed(owners[o:o + 12])
    o += 12
    weights[:] = 1.0
    cs0 = _borrowed(owners[o:o + 8])  # cos, sin of alpha at the step's start (stage 1)
    o += 8
    csn = _borrowed(owners[o:o + 8])  # the same at the next step's start
    p = _borrowed(p)
    R = _borrowed(R)
    alpha = _borrowed(alpha)
    beta = _borrowed(beta)
    P = _borrowed(P)
    times = _borrowed(times)
    arates = _borrowed(arates)
    brates = _borrowed(brates)
    fspeed = _borrowed(fspeed)
    tparams = _borrowed(tparams)
    masses = _borrowed(masses)
    out_p = _borrowed(out_p)
    out_R = _borrowed(out_R)
    out_alpha = _borrowed(out_alpha)
    out_beta = _borrowed(out_beta)
    out_twist = _borrowed(out_twist)
    out_ar = _borrowed(out_ar)
    out_br = _borrowed(out_br)
    out_res = _borrowed(out_res)
    out_gap = _borrowed(out_gap)
    out_cmd = _borrowed(out_cmd)
    n_rows = out_p.shape[0]
    for k in range(k0, k1):
        t = k * dt
        if k > k0 and k % SINCOS_EXACT_EVERY != 0:
            for i in range(4):  # carried from the previous step by angle addition
                geo[GS * i + G_CA] = csn[i]
                geo[GS * i + G_SA] = csn[4 + i]
        else:  # periodically exact, so the carried values cannot drift
            for i in range(4):
                geo[GS * i + G_CA] = np.cos(alpha[i])
                geo[GS * i + G_SA] = np.sin(alpha[i])
        _geometry_sc(P, p, R, tkind, tparams, geo)
        if projection > 0 and k > 0:
            # the correction of the previous step: the check of project_to_contact's
            # first iteration, here; where a gap exceeds the tolerance, the projection
            # corrects and leaves the corrected state's geometry behind
            worst = 0.0
            for i in range(4):
                b = GS * i
                rz = R[2, 0] * geo[b] + R[2, 1] * geo[b + 1] + R[2, 2] * geo[b + 2]
                gi = (p[2] + rz - geo[b + G_H]) * geo[b + G_N + 2] - P[i, P_RAD]
                worst = max(worst, abs(gi))
            if worst > PROJECTION_TOL:
                project_to_contact(P, alpha, p, R, tkind, tparams, projection, weight_alpha,
                                   1, PROJECTION_TOL, geo, ws, E, Rs)
        # stage 1 = outputs of row k
        _derivative(t, p, R, alpha, P, times, arates, brates, fspeed, mode, tkind, tparams,
                    geo, ar1, br1, tw1, res, ws, False, fcode, slip_ratio,
                    lateral_ratio, masses, loads, weights)
        for i in range(4):
            ar[0, i] = ar1[i]
            br[0, i] = br1[i]
            cs0[i] = geo[GS * i + G_CA]
            cs0[4 + i] = geo[GS * i + G_SA]
        for j in range(6):
            tw[0, j] = tw1[j]
        for j in range(3):
            out_p[k, j] = p[j]
            for c in range(3):
                out_R[k, j, c] = R[j, c]
        acc = 0.0
        for j in range(12):
            acc += res[j] * res[j]
        out_res[k] = np.sqrt(acc)
        for j in range(6):
            out_twist[k, j] = tw[0, j]
        jc, wc = _segment(times, t)
        for i in range(4):
            out_alpha[k, i] = alpha[i]
            out_beta[k, i] = beta[i]
            out_ar[k, i] = ar[0, i]
            out_br[k, i] = br[0, i]
            out_cmd[k, i] = _lerp(arates, jc, wc, i)
            b = GS * i
            sz = p[2] + R[2, 0] * geo[b] + R[2, 1] * geo[b + 1] + R[2, 2] * geo[b + 2]
            out_gap[k, i] = (sz - geo[b + G_H]) * geo[b + G_N + 2] - P[i, P_RAD]
        if k == n_rows - 1:
            break
        th[0] = 0.0
        th[1] = 0.0
        th[2] = 0.0
        for stage in range(4):
            if stage > 0:
                c = 0.5 * dt if stage < 3 else dt
                for j in range(3):
                    th[j] = c * kth[stage - 1, j]
                    ps[j] = p[j] + c * kp[stage - 1, j]
                for i in range(4):
                    da = c * ar[stage - 1, i]
                    als[i] = alpha[i] + da
                    cn, sn = _sincos_shift(cs0[i], cs0[4 + i], da)
                    if cn != cn:  # a large increment: libm
                        cn, sn = np.cos(als[i]), np.sin(als[i])
                    geo[GS * i + G_CA] = cn
                    geo[GS * i + G_SA] = sn
                rotation_exp(th, E)
                _matmul3(R, E, Rs)
                _geometry_sc(P, ps, Rs, tkind, tparams, geo)
                _derivative(t + c, ps, Rs, als, P, times, arates, brates, fspeed, mode, tkind,
                            tparams, geo, ar1, br1, tw1, res, ws, False,
                            fcode, slip_ratio, lateral_ratio, masses, loads, weights)
                for i in range(4):
                    ar[stage, i] = ar1[i]
                    br[stage, i] = br1[i]
                for j in range(6):
                    tw[stage, j] = tw1[j]
            else:
                for j in range(3):
                    for c2 in range(3):
                        Rs[j, c2] = R[j, c2]
            _dexpinv(th, tw[stage, 3], tw[stage, 4], tw[stage, 5], kth, stage)
            for j in range(3):
                kp[stage, j] = (Rs[j, 0] * tw[stage, 0] + Rs[j, 1] * tw[stage, 1]
                                + Rs[j, 2] * tw[stage, 2])
        h6 = dt / 6.0
        for j in range(3):
            th[j] = h6 * (kth[0, j] + 2.0 * kth[1, j] + 2.0 * kth[2, j] + kth[3, j])
            p[j] += h6 * (kp[0, j] + 2.0 * kp[1, j] + 2.0 * kp[2, j] + kp[3, j])
        rotation_exp(th, E)
        _matmul3(R, E, Rs)
        for j in range(3):
            for c2 in range(3):
                R[j, c2] = Rs[j, c2]
        for i in range(4):
            a0 = alpha[i]
            alpha[i] += h6 * (ar[0, i] + 2.0 * ar[1, i] + 2.0 * ar[2, i] + ar[3, i])
            beta[i] += h6 * (br[0, i] + 2.0 * br[1, i] + 2.0 * br[2, i] + br[3, i])
            alpha[i] = min(max(alpha[i], P[i, P_LO]), P[i, P_HI])
            cn, sn = _sincos_shift(cs0[i], cs0[4 + i], alpha[i] - a0)
            if cn != cn:  # a large increment: libm
                cn, sn = np.cos(alpha[i]), np.sin(alpha[i])
            csn[i] = cn
            csn[4 + i] = sn
    owners[0] = geo[0]  # keeps the scratch's owner alive to here


# --------------------------------------------------------------------------- single-state API
# Python-facing: few, flat arguments (each array argument costs the dispatcher a
# type check), scratch allocated inside (cheap next to the dispatch).


@njit(**JIT)
def _unpack_state(x, p, R, alpha):
    for j in range(3):
        p[j] = x[j]
        for c in range(3):
            R[j, c] = x[3 + 3 * j + c]
    for i in range(4):
        alpha[i] = x[12 + i]


@njit(**JIT)
def forward_state(P, x, q_dot, tkind, tparams, out):
    """Forward model at one state.

    Parameters
    ----------
    P : ndarray, shape (4, NP)
        :func:`machine_params`.
    x : ndarray, shape (16,)
        Packed state: p (3, m, {A}), R_ab row-major (9), alpha (4, rad).
    q_dot : ndarray, shape (8,), rad/s
        in the order of docs/conventions.md section 1.
    tkind, tparams : int, ndarray
        Terrain (:meth:`Terrain.kernel_params`).
    out : ndarray, shape (18,)
        Filled with the twist (6; m/s, rad/s, {B}) and the residual (12, m/s).

    Returns
    -------
    float
        Condition number of L^T L, to within a modest factor.
    """
    p = np.empty(3)
    R = np.empty((3, 3))
    alpha = np.empty(4)
    ar = np.empty(4)
    br = np.empty(4)
    geo = np.empty(GEO_SIZE)
    _unpack_state(x, p, R, alpha)
    for i in range(4):
        ar[i] = q_dot[2 * i]
        br[i] = q_dot[2 * i + 1]
    geometry(P, alpha, p, R, tkind, tparams, geo)
    return forward_from_geometry(P, geo, ar, br, out[0:6], out[6:18])


@njit(**JIT)
def coordinated_state(P, x, alpha_rate, vx, tkind, tparams, out):
    """Coordinated sprocket rates at one state, then the forward model with them.

    ``out`` (22,): sprocket rates (4, rad/s), then the forward model's twist
    (6, {B}) and residual (12, m/s) with those rates (as the simulator uses
    them). Returns the condition estimate of the coordinated solve.
    """
    p = np.empty(3)
    R = np.empty((3, 3))
    alpha = np.empty(4)
    geo = np.empty(GEO_SIZE)
    ws = np.empty(WS_SIZE)
    _unpack_state(x, p, R, alpha)
    geometry(P, alpha, p, R, tkind, tparams, geo)
    cond = coordinated_from_geometry(P, geo, alpha_rate, vx, out[0:4], out[4:10], ws)
    forward_from_geometry(P, geo, alpha_rate, out[0:4], out[4:10], out[10:22])
    return cond


@njit(**JIT)
def inverse_state(P, x, twist, tkind, tparams, out):
    """Inverse solve at one state. ``out`` (20,): q_dot (8, rad/s), residual (12, m/s).

    Returns (rank of J*, its condition number)."""
    p = np.empty(3)
    R = np.empty((3, 3))
    alpha = np.empty(4)
    geo = np.empty(GEO_SIZE)
    _unpack_state(x, p, R, alpha)
    geometry(P, alpha, p, R, tkind, tparams, geo)
    return inverse_from_geometry(P, geo, twist, out[0:8], out[8:20])


@njit(**JIT)
def posture_state(P, x, task_mask, task_twist, tkind, tparams, out):
    """Posture inverse at one state.

    Parameters
    ----------
    task_mask : ndarray of int64, shape (6,)
        1 for the twist components prescribed (order vx, vy, vz, wx, wy, wz).
    task_twist : ndarray, shape (6,)
        Their wanted values (m/s, rad/s, {B}); the free entries are ignored.
    out : ndarray, shape (26,)
        Filled with the full twist (6), q_dot (8, rad/s) and the residual (12, m/s).

    Returns
    -------
    (int, float)
        1 if the system had full rank (then the answer is the reference's
        unique least-squares solution), and a condition estimate.
    """
    p = np.empty(3)
    R = np.empty((3, 3))
    alpha = np.empty(4)
    geo = np.empty(GEO_SIZE)
    ws = np.empty(WS_SIZE)
    _unpack_state(x, p, R, alpha)
    geometry(P, alpha, p, R, tkind, tparams, geo)
    tw = out[0:6]
    for j in range(6):
        tw[j] = task_twist[j]
    return posture_from_geometry(P, geo, task_mask, tw, out[6:14], out[14:26], ws)


@njit(**JIT)
def contact_gaps(P, x, tkind, tparams, gaps):
    """Contact gaps (4,) m at one packed state (see :func:`gaps_from_geometry`)."""
    p = np.empty(3)
    R = np.empty((3, 3))
    alpha = np.empty(4)
    geo = np.empty(GEO_SIZE)
    _unpack_state(x, p, R, alpha)
    geometry(P, alpha, p, R, tkind, tparams, geo)
    gaps_from_geometry(P, p, R, geo, gaps)


@njit(**JIT)
def forward_loop(n, P, x, q_dot, tkind, tparams, out):
    """``n`` forward solves at slightly different states (for benchmarks)."""
    xx = x.copy()
    acc = 0.0
    for k in range(n):
        xx[12] = x[12] + 1e-9 * k
        forward_state(P, xx, q_dot, tkind, tparams, out)
        acc += out[2]
    return acc


# --------------------------------------------------------------------------- no-slip rows
# The rows of the stepped kinematic engine (quadcrawler.no_slip) and of the controller's
# QP (quadcrawler.control._kernels.build_qp inlines leg_rows). Their own decorators, not
# JIT: moved here unchanged from control/_kernels.py, so their results stay bit for bit.


@njit(cache=True, inline="always")
def leg_rows(A, i, R, sb0, sb1, sb2, nx, ny, nz, ja0, ja2):
    """Leg i's three no-slip rows in z = [v, w, alpha_dot]: fills A[i] (3, 10).

    The contact frame {C_i} of the unit support-plane normal n (in {A}): x_C is
    x_B projected on the plane, y_C = n x x_C; each row is an axis e of {C_i} in
    {B}: ``[e, s_i x e, (J_alpha_i . e) at column 6 + i]`` (paper eqs. 5 and 12
    without the sprocket column). ``sb`` is s_i in {B}; ``ja0, ja2`` the x and
    z components of J_alpha_i.
    """
    xb0, xb1, xb2 = R[0, 0], R[1, 0], R[2, 0]
    dot = nx * xb0 + ny * xb1 + nz * xb2
    px, py, pz = xb0 - dot * nx, xb1 - dot * ny, xb2 - dot * nz
    npn = math.sqrt(px * px + py * py + pz * pz)
    px, py, pz = px / npn, py / npn, pz / npn
    qx, qy, qz = ny * pz - nz * py, nz * px - nx * pz, nx * py - ny * px
    axes = ((px, py, pz), (qx, qy, qz), (nx, ny, nz))
    for j in range(3):
        ua, ub, uc = axes[j]
        ex = R[0, 0] * ua + R[1, 0] * ub + R[2, 0] * uc  # R^T u: the axis in {B}
        ey = R[0, 1] * ua + R[1, 1] * ub + R[2, 1] * uc
        ez = R[0, 2] * ua + R[1, 2] * ub + R[2, 2] * uc
        A[i, j, 0] = ex
        A[i, j, 1] = ey
        A[i, j, 2] = ez
        A[i, j, 3] = sb1 * ez - sb2 * ey
        A[i, j, 4] = sb2 * ex - sb0 * ez
        A[i, j, 5] = sb0 * ey - sb1 * ex
        A[i, j, 6 + i] = ja0 * ex + ja2 * ez


@njit(cache=True)
def rows_kernel(R, p, alpha, e, P, kind, params, A):
    """The no-slip rows of one pose on a terrain: fills A (4, 3, 10) in place.

    Compiled :meth:`~quadcrawler.control.reference_step.ReferenceController.rows`;
    ``P``: the machine's parameter array (:func:`quadcrawler._params.machine_params`),
    ``kind, params``: the terrain's kernel parameters.
    """
    hx, hy = R[0, 0], R[1, 0]
    nh = math.sqrt(hx * hx + hy * hy)
    if nh < 1e-12:
        nh = 1e-12
    hx /= nh
    hy /= nh
    A[:] = 0.0
    for i in range(4):
        ca, sa = math.cos(alpha[i]), math.sin(alpha[i])
        sb0 = P[i, P_HIP] + P[i, P_DIR] * P[i, P_LEN] * ca
        sb1 = P[i, P_HIP + 1] + P[i, P_SIDE] * e[i]
        sb2 = P[i, P_HIP + 2] - P[i, P_LEN] * sa
        xa = p[0] + R[0, 0] * sb0 + R[0, 1] * sb1 + R[0, 2] * sb2
        ya = p[1] + R[1, 0] * sb0 + R[1, 1] * sb1 + R[1, 2] * sb2
        _, nx, ny, nz = patch_plane(kind, params, xa, ya, hx, hy, P[i, P_CLEN],
                                    P[i, P_CWID])
        leg_rows(A, i, R, sb0, sb1, sb2, nx, ny, nz, -P[i, P_DIR] * P[i, P_LEN] * sa,
                 -P[i, P_LEN] * ca)
