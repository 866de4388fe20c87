"""Compiled single-state kernels (numba) for the simulator's inner loop.

Same mathematics as :mod:`quadcrawler.kinematics` and :mod:`quadcrawler.model`
(the reference), written for one state with scalar loops and exploiting the
structure of the problem:

* Since every C_R_B is orthogonal, ``L^T L = sum_i [[I, -S_i], [S_i, -S_i^2]]``
  does not depend on the contact frames, and the forward solve is the
  least-squares fit of a rigid-body twist to the wanted sprocket-centre
  velocities ``u_i = r_i beta_dot_i x_Ci - J_alpha_i alpha_dot_i`` (in {B}):
  a 6x6 symmetric positive definite system, solved by Cholesky.
* In the coordinated-sprocket solve each beta_dot_i appears only in the
  x_C row of leg i, so those four rows are met exactly and the other five
  twist components come from the eight (y_C, z_C) rows: a 5x5 system.

Tests hold these kernels to the reference (to round-off) on random machines
and states.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._terrain_kernels import patch_plane

_PIVOT_RTOL = 1e-13  # Cholesky pivots below this (relative) are treated as zero

WS_FORWARD = 42  # scratch floats of forward_solve
WS_COORDINATED = 41  # of coordinated_solve
WS_PROJECT = 84  # of project_to_contact
WS_SIZE = 84  # enough for each of them (they run one at a time)

CONTACT_WEIGHT = 100.0  # as quadcrawler.slip.CONTACT_WEIGHT

PROJECTION_TOL = 1e-12
"""Contact gap (m) below which the per-step correction does nothing."""


@njit(cache=True)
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


@njit(cache=True)
def rotation_exp(th, out):
    """Rodrigues: out = exp(S(th)), a rotation matrix."""
    a2 = th[0] * th[0] + th[1] * th[1] + th[2] * th[2]
    if a2 < 1e-12:
        s = 1.0 - a2 / 6.0
        c = 0.5 - a2 / 24.0
    else:
        a = np.sqrt(a2)
        s = np.sin(a) / a
        c = (1.0 - np.cos(a)) / a2
    x, y, z = th[0], th[1], th[2]
    out[0, 0] = 1.0 - c * (y * y + z * z)
    out[0, 1] = -s * z + c * x * y
    out[0, 2] = s * y + c * x * z
    out[1, 0] = s * z + c * x * y
    out[1, 1] = 1.0 - c * (x * x + z * z)
    out[1, 2] = -s * x + c * y * z
    out[2, 0] = -s * y + c * x * z
    out[2, 1] = s * x + c * y * z
    out[2, 2] = 1.0 - c * (x * x + y * y)


@njit(cache=True)
def contact_geometry(mach, alpha, p, R, tkind, tparams, s_b, ja, Rcb, gh, gn):
    """Sprocket centres s_b (4,3), J_alpha ja (4,3), C_R_B Rcb (4,3,3), and the
    support plane under each patch: height gh (4,) and unit normal gn (4,3) in {A}.

    ``mach`` = (hips, lengths, dirs, sides, outriggers, radii, crawler lengths,
    crawler widths).
    """
    hips, lengths, dirs, sides, outr, _, clen, cwid = mach
    hx, hy = heading(R)
    for i in range(4):
        ca = np.cos(alpha[i])
        sa = np.sin(alpha[i])
        s_b[i, 0] = hips[i, 0] + dirs[i] * lengths[i] * ca
        s_b[i, 1] = hips[i, 1] + sides[i] * outr[i]
        s_b[i, 2] = hips[i, 2] - lengths[i] * sa
        ja[i, 0] = -dirs[i] * lengths[i] * sa
        ja[i, 1] = 0.0
        ja[i, 2] = -lengths[i] * ca
        wx = p[0] + R[0, 0] * s_b[i, 0] + R[0, 1] * s_b[i, 1] + R[0, 2] * s_b[i, 2]
        wy = p[1] + R[1, 0] * s_b[i, 0] + R[1, 1] * s_b[i, 1] + R[1, 2] * s_b[i, 2]
        h, nx, ny, nz = patch_plane(tkind, tparams, wx, wy, hx, hy, clen[i], cwid[i])
        gh[i] = h
        gn[i, 0] = nx
        gn[i, 1] = ny
        gn[i, 2] = nz
        # x_C: x_B projected on the terrain plane (in {A})
        dot = R[0, 0] * nx + R[1, 0] * ny + R[2, 0] * nz
        xx = R[0, 0] - dot * nx
        xy = R[1, 0] - dot * ny
        xz = R[2, 0] - dot * nz
        nrm = np.sqrt(xx * xx + xy * xy + xz * xz)
        if nrm < 1e-12:
            # degenerate: x_B along the normal; build x_C from y_B instead
            dot = R[0, 1] * nx + R[1, 1] * ny + R[2, 1] * nz
            yx = R[0, 1] - dot * nx
            yy = R[1, 1] - dot * ny
            yz = R[2, 1] - dot * nz
            xx = yy * nz - yz * ny
            xy = yz * nx - yx * nz
            xz = yx * ny - yy * nx
            nrm = np.sqrt(xx * xx + xy * xy + xz * xz)
        xx /= nrm
        xy /= nrm
        xz /= nrm
        yx = ny * xz - nz * xy
        yy = nz * xx - nx * xz
        yz = nx * xy - ny * xx
        # C_R_B = R_ac^T R_ab: row k is the k-th {C} axis expressed in {B}
        for j in range(3):
            Rcb[i, 0, j] = xx * R[0, j] + xy * R[1, j] + xz * R[2, j]
            Rcb[i, 1, j] = yx * R[0, j] + yy * R[1, j] + yz * R[2, j]
            Rcb[i, 2, j] = nx * R[0, j] + ny * R[1, j] + nz * R[2, j]


@njit(cache=True)
def contact_gaps(mach, alpha, p, R, tkind, tparams, gaps):
    """Distance of each sprocket centre from its support plane, minus r: gaps (4,).

    Allocates; not for inner loops."""
    s_b = np.empty((4, 3))
    ja = np.empty((4, 3))
    Rcb = np.empty((4, 3, 3))
    gh = np.empty(4)
    gn = np.empty((4, 3))
    contact_geometry(mach, alpha, p, R, tkind, tparams, s_b, ja, Rcb, gh, gn)
    for i in range(4):
        sz = p[2] + R[2, 0] * s_b[i, 0] + R[2, 1] * s_b[i, 1] + R[2, 2] * s_b[i, 2]
        gaps[i] = (sz - gh[i]) * gn[i, 2] - mach[5][i]


@njit(cache=True)
def project_to_contact(mach, alpha, p, R, lim_lo, lim_hi, tkind, tparams, mode, weight_alpha,
                       iterations, tol, geo, ws):
    """Position-level correction: put every sprocket centre at r from its support plane.

    Gauss-Newton on the four gaps g. The correction is the smallest weighted
    change of the pose (height z, and rotations about the world x and y axes
    through the {B} origin; x, y and yaw are kept) and, with ``mode`` 2, of the
    joint angles (weighted ``weight_alpha`` times heavier), that zeroes the
    linearised gaps; with ``mode`` 1 only the pose moves (least squares). A
    joint sitting at one of its limits is not moved.
    p, R and alpha are updated in place. Returns the largest |gap| left (m).
    ``geo`` = (s_b, ja, Rcb, gh, gn) and ``ws`` (:data:`WS_PROJECT` floats) are
    scratch space.
    """
    s_b, ja, Rcb, gh, gn = geo
    G = ws[0:28].reshape((4, 7))
    g = ws[28:32]
    d = ws[32:39]
    M = ws[39:55].reshape((4, 4))
    y = ws[55:59]
    rhs = ws[59:63]
    th = ws[63:66]
    E = ws[66:75].reshape((3, 3))
    Rn = ws[75:84].reshape((3, 3))
    radii = mach[5]
    worst = 0.0
    for it in range(iterations + 1):
        contact_geometry(mach, alpha, p, R, tkind, tparams, s_b, ja, Rcb, gh, gn)
        worst = 0.0
        for i in range(4):
            rx = R[0, 0] * s_b[i, 0] + R[0, 1] * s_b[i, 1] + R[0, 2] * s_b[i, 2]
            ry = R[1, 0] * s_b[i, 0] + R[1, 1] * s_b[i, 1] + R[1, 2] * s_b[i, 2]
            rz = R[2, 0] * s_b[i, 0] + R[2, 1] * s_b[i, 1] + R[2, 2] * s_b[i, 2]
            nx, ny, nz = gn[i, 0], gn[i, 1], gn[i, 2]
            g[i] = (p[2] + rz - gh[i]) * nz - radii[i]
            worst = max(worst, abs(g[i]))
            G[i, 0] = nz
            G[i, 1] = ry * nz - rz * ny  # (r x n)_x
            G[i, 2] = rz * nx - rx * nz  # (r x n)_y
            jx = R[0, 0] * ja[i, 0] + R[0, 1] * ja[i, 1] + R[0, 2] * ja[i, 2]
            jy = R[1, 0] * ja[i, 0] + R[1, 1] * ja[i, 1] + R[1, 2] * ja[i, 2]
            jz = R[2, 0] * ja[i, 0] + R[2, 1] * ja[i, 1] + R[2, 2] * ja[i, 2]
            for k in range(4):
                G[i, 3 + k] = 0.0
            if lim_lo[i] < alpha[i] < lim_hi[i]:  # a joint at its stop is held rigid
                G[i, 3 + i] = nx * jx + ny * jy + nz * jz
        if worst <= tol or it == iterations:
            break
        d[:] = 0.0
        if mode == 2:
            # d = -W^-2 G^T (G W^-2 G^T)^-1 g, W = diag(1, 1, 1, w, w, w, w)
            winv2 = 1.0 / (weight_alpha * weight_alpha)
            for a in range(4):
                for b in range(4):
                    acc = 0.0
                    for k in range(7):
                        acc += G[a, k] * G[b, k] * (1.0 if k < 3 else winv2)
                    M[a, b] = acc
                M[a, a] += 1e-15
            for a in range(4):
                rhs[a] = -g[a]
            _cholesky_solve(M, rhs, 4, y)
            for k in range(7):
                acc = 0.0
                for a in range(4):
                    acc += G[a, k] * y[a]
                d[k] = acc * (1.0 if k < 3 else winv2)
        else:
            N = M[:3, :3]
            N[:] = 0.0
            rhs[:] = 0.0
            for a in range(3):
                for i in range(4):
                    rhs[a] -= G[i, a] * g[i]
                for b in range(3):
                    for i in range(4):
                        N[a, b] += G[i, a] * G[i, b]
                N[a, a] += 1e-15
            _cholesky_solve(N, rhs, 3, y)
            for k in range(3):
                d[k] = y[k]
        p[2] += d[0]
        th[0] = d[1]
        th[1] = d[2]
        th[2] = 0.0
        rotation_exp(th, E)
        _matmul3(E, R, Rn)  # world-frame rotation about the {B} origin
        R[:] = Rn
        for i in range(4):
            alpha[i] = min(max(alpha[i] + d[3 + i], lim_lo[i]), lim_hi[i])
    return worst


@njit(cache=True)
def _cholesky_solve(A, b, n, x):
    """Solve the SPD n x n system A x = b in place (A, b overwritten).

    A pivot below _PIVOT_RTOL times the largest diagonal entry is treated
    as zero and its unknown set to zero, so no NaN can come out.
    """
    dmax = 0.0
    for k in range(n):
        dmax = max(dmax, A[k, k])
    tol = _PIVOT_RTOL * dmax
    for k in range(n):
        for j in range(k):
            A[k, k] -= A[k, j] * A[k, j]
        if A[k, k] <= tol:
            A[k, k] = 0.0
        else:
            A[k, k] = np.sqrt(A[k, k])
        for i in range(k + 1, n):
            for j in range(k):
                A[i, k] -= A[i, j] * A[k, j]
            A[i, k] = A[i, k] / A[k, k] if A[k, k] > 0.0 else 0.0
    for i in range(n):
        acc = b[i]
        for j in range(i):
            acc -= A[i, j] * x[j]
        x[i] = acc / A[i, i] if A[i, i] > 0.0 else 0.0
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for j in range(i + 1, n):
            acc -= A[j, i] * x[j]
        x[i] = acc / A[i, i] if A[i, i] > 0.0 else 0.0


@njit(cache=True)
def forward_solve(s_b, ja, Rcb, radii, arate, brate, twist, residual, ws):
    """Forward model: least-squares twist (6,) and no-slip residual (12,).

    ``ws``: scratch space of at least :data:`WS_FORWARD` floats.
    """
    M = ws[0:36].reshape((6, 6))
    b = ws[36:42]
    M[:] = 0.0
    b[:] = 0.0
    for i in range(4):
        sx, sy, sz = s_b[i, 0], s_b[i, 1], s_b[i, 2]
        rb = radii[i] * brate[i]
        ux = rb * Rcb[i, 0, 0] - ja[i, 0] * arate[i]
        uy = rb * Rcb[i, 0, 1] - ja[i, 1] * arate[i]
        uz = rb * Rcb[i, 0, 2] - ja[i, 2] * arate[i]
        b[0] += ux
        b[1] += uy
        b[2] += uz
        b[3] += sy * uz - sz * uy
        b[4] += sz * ux - sx * uz
        b[5] += sx * uy - sy * ux
        # upper-right block -S(s), lower-right -S(s)^2 = |s|^2 I - s s^T
        M[0, 4] += sz
        M[0, 5] -= sy
        M[1, 3] -= sz
        M[1, 5] += sx
        M[2, 3] += sy
        M[2, 4] -= sx
        ss = sx * sx + sy * sy + sz * sz
        M[3, 3] += ss - sx * sx
        M[4, 4] += ss - sy * sy
        M[5, 5] += ss - sz * sz
        M[3, 4] -= sx * sy
        M[3, 5] -= sx * sz
        M[4, 5] -= sy * sz
    M[0, 0] = 4.0
    M[1, 1] = 4.0
    M[2, 2] = 4.0
    for i in range(6):
        for j in range(i):
            M[i, j] = M[j, i]
    _cholesky_solve(M, b, 6, twist)
    _residual(s_b, ja, Rcb, radii, arate, brate, twist, residual)


@njit(cache=True)
def _residual(s_b, ja, Rcb, radii, arate, brate, twist, residual):
    v0, v1, v2, w0, w1, w2 = twist[0], twist[1], twist[2], twist[3], twist[4], twist[5]
    for i in range(4):
        sx, sy, sz = s_b[i, 0], s_b[i, 1], s_b[i, 2]
        gx = v0 + w1 * sz - w2 * sy + ja[i, 0] * arate[i]
        gy = v1 + w2 * sx - w0 * sz + ja[i, 1] * arate[i]
        gz = v2 + w0 * sy - w1 * sx + ja[i, 2] * arate[i]
        for k in range(3):
            residual[3 * i + k] = Rcb[i, k, 0] * gx + Rcb[i, k, 1] * gy + Rcb[i, k, 2] * gz
        residual[3 * i] -= radii[i] * brate[i]


@njit(cache=True)
def contact_loads(mach, masses, alpha, p, R, s_b, gn, loads, ws):
    """Normal loads (4,) N from the static balance of the weight (see quadcrawler.slip).

    ``masses`` = [link masses (4), crawler masses (4), payload mass, payload
    position in {B} (3), total mass, gravity]; s_b and gn: this state's
    contact geometry. Minimum-norm loads of the three balance equations;
    patches with negative load lift off and the rest are solved again.
    """
    hips, radii = mach[0], mach[5]
    cog = ws[0:3]
    for j in range(3):
        acc = masses[8] * masses[9 + j]
        for i in range(4):
            acc += masses[i] * 0.5 * (hips[i, j] + s_b[i, j]) + masses[4 + i] * s_b[i, j]
        cog[j] = acc / masses[12]
    cx = p[0] + R[0, 0] * cog[0] + R[0, 1] * cog[1] + R[0, 2] * cog[2]
    cy = p[1] + R[1, 0] * cog[0] + R[1, 1] * cog[1] + R[1, 2] * cog[2]
    rx = ws[3:7]
    ry = ws[7:11]
    for i in range(4):
        ax = p[0] + R[0, 0] * s_b[i, 0] + R[0, 1] * s_b[i, 1] + R[0, 2] * s_b[i, 2]
        ay = p[1] + R[1, 0] * s_b[i, 0] + R[1, 1] * s_b[i, 1] + R[1, 2] * s_b[i, 2]
        rx[i] = ax - radii[i] * gn[i, 0] - cx
        ry[i] = ay - radii[i] * gn[i, 1] - cy
    weight = masses[12] * masses[13]
    active = ws[11:15]
    active[:] = 1.0
    M = ws[15:24].reshape((3, 3))
    lam = ws[24:27]
    rhs = ws[27:30]
    for _ in range(4):
        M[:] = 0.0
        for i in range(4):
            if active[i] > 0.0:
                a0, a1, a2 = 1.0, rx[i], ry[i]
                M[0, 0] += a0 * a0
                M[0, 1] += a0 * a1
                M[0, 2] += a0 * a2
                M[1, 1] += a1 * a1
                M[1, 2] += a1 * a2
                M[2, 2] += a2 * a2
        M[1, 0] = M[0, 1]
        M[2, 0] = M[0, 2]
        M[2, 1] = M[1, 2]
        rhs[0] = weight
        rhs[1] = 0.0
        rhs[2] = 0.0
        _cholesky_solve(M, rhs, 3, lam)
        negative = False
        for i in range(4):
            if active[i] > 0.0:
                loads[i] = lam[0] + lam[1] * rx[i] + lam[2] * ry[i]
                if loads[i] < 0.0:
                    negative = True
            else:
                loads[i] = 0.0
        if not negative:
            break
        for i in range(4):
            if loads[i] <= 0.0:
                active[i] = 0.0
    for i in range(4):
        loads[i] = max(loads[i], 0.0)


@njit(cache=True)
def weighted_forward_solve(s_b, ja, Rcb, radii, arate, brate, weights, track_scale, twist,
                           residual, ws):
    """Weighted least-squares twist (6,) with the sprocket speeds scaled by
    ``track_scale``, and the unweighted no-slip residual (12,) at the nominal rates."""
    M = ws[0:36].reshape((6, 6))
    b = ws[36:42]
    row = ws[42:48]
    M[:] = 0.0
    b[:] = 0.0
    for i in range(4):
        sx, sy, sz = s_b[i, 0], s_b[i, 1], s_b[i, 2]
        for k in range(3):
            cx, cy, cz = Rcb[i, k, 0], Rcb[i, k, 1], Rcb[i, k, 2]
            row[0] = cx
            row[1] = cy
            row[2] = cz
            row[3] = sy * cz - sz * cy
            row[4] = sz * cx - sx * cz
            row[5] = sx * cy - sy * cx
            rhs = -(cx * ja[i, 0] + cy * ja[i, 1] + cz * ja[i, 2]) * arate[i]
            if k == 0:
                rhs += radii[i] * brate[i] * track_scale
            w = weights[3 * i + k]
            for a in range(6):
                b[a] += w * row[a] * rhs
                for c in range(a, 6):
                    M[a, c] += w * row[a] * row[c]
    for a in range(6):
        for c in range(a):
            M[a, c] = M[c, a]
    _cholesky_solve(M, b, 6, twist)
    _residual(s_b, ja, Rcb, radii, arate, brate, twist, residual)


@njit(cache=True)
def coordinated_solve(s_b, ja, Rcb, radii, arate, vx, brate, twist, ws):
    """Coordinated sprocket rates brate (4,) and the twist (6,) for forward speed vx.

    ``ws``: scratch space of at least :data:`WS_COORDINATED` floats.
    """
    N = ws[0:25].reshape((5, 5))
    b = ws[25:30]
    row = ws[30:36]
    z = ws[36:41]
    N[:] = 0.0
    b[:] = 0.0
    for i in range(4):
        sx, sy, sz = s_b[i, 0], s_b[i, 1], s_b[i, 2]
        for k in (1, 2):
            cx, cy, cz = Rcb[i, k, 0], Rcb[i, k, 1], Rcb[i, k, 2]
            row[0] = cx
            row[1] = cy
            row[2] = cz
            row[3] = sy * cz - sz * cy
            row[4] = sz * cx - sx * cz
            row[5] = sx * cy - sy * cx
            rhs = -(cx * vx + (cx * ja[i, 0] + cy * ja[i, 1] + cz * ja[i, 2]) * arate[i])
            for a in range(5):
                b[a] += row[a + 1] * rhs
                for c in range(a, 5):
                    N[a, c] += row[a + 1] * row[c + 1]
    for a in range(5):
        for c in range(a):
            N[a, c] = N[c, a]
    _cholesky_solve(N, b, 5, z)
    twist[0] = vx
    for a in range(5):
        twist[a + 1] = z[a]
    v0, v1, v2, w0, w1, w2 = twist[0], twist[1], twist[2], twist[3], twist[4], twist[5]
    for i in range(4):
        sx, sy, sz = s_b[i, 0], s_b[i, 1], s_b[i, 2]
        gx = v0 + w1 * sz - w2 * sy + ja[i, 0] * arate[i]
        gy = v1 + w2 * sx - w0 * sz + ja[i, 1] * arate[i]
        gz = v2 + w0 * sy - w1 * sx + ja[i, 2] * arate[i]
        brate[i] = (Rcb[i, 0, 0] * gx + Rcb[i, 0, 1] * gy + Rcb[i, 0, 2] * gz) / radii[i]


@njit(cache=True)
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


@njit(cache=True)
def _lerp(table, j, w, i):
    if table.shape[0] == 1:
        return table[0, i]
    return (1.0 - w) * table[j, i] + w * table[j + 1, i]


@njit(cache=True)
def _lerp1(values, j, w):
    if values.size == 1:
        return values[0]
    return (1.0 - w) * values[j] + w * values[j + 1]


@njit(cache=True)
def _derivative(t, p, R, alpha, mach, lim_lo, lim_hi, times, arates, brates, fspeed, mode,
                tkind, tparams, s_b, ja, Rcb, gh, gn, ar, br, twist, residual, ws, geometry,
                fmodel):
    """Rates at (t, state): fills ar, br, twist, residual; returns nothing.

    With ``geometry`` False, s_b, ja, Rcb, gh, gn already hold this state's
    contact geometry."""
    radii = mach[5]
    j, w = _segment(times, t)
    for i in range(4):
        ar[i] = _lerp(arates, j, w, i)
        if alpha[i] >= lim_hi[i] and ar[i] > 0.0:
            ar[i] = 0.0
        elif alpha[i] <= lim_lo[i] and ar[i] < 0.0:
            ar[i] = 0.0
    if geometry:
        contact_geometry(mach, alpha, p, R, tkind, tparams, s_b, ja, Rcb, gh, gn)
    if mode == 1:
        coordinated_solve(s_b, ja, Rcb, radii, ar, _lerp1(fspeed, j, w), br, twist, ws)
    else:
        for i in range(4):
            br[i] = _lerp(brates, j, w, i)
    fcode, slip_ratio, lateral_ratio, masses, loads, weights = fmodel
    if fcode == 0:
        forward_solve(s_b, ja, Rcb, radii, ar, br, twist, residual, ws)
    else:
        contact_loads(mach, masses, alpha, p, R, s_b, gn, loads, ws)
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
        weighted_forward_solve(s_b, ja, Rcb, radii, ar, br, weights, scale, twist, residual, ws)


@njit(cache=True)
def _matmul3(A, B, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(cache=True)
def _dexpinv(th, w, out):
    """Inverse of the SO(3) exponential's differential for R = R0 exp(S(th)) and a
    body-frame angular velocity w (right trivialisation), to fourth order:
    th_dot = w + th x w / 2 + th x (th x w) / 12."""
    c0 = th[1] * w[2] - th[2] * w[1]
    c1 = th[2] * w[0] - th[0] * w[2]
    c2 = th[0] * w[1] - th[1] * w[0]
    d0 = th[1] * c2 - th[2] * c1
    d1 = th[2] * c0 - th[0] * c2
    d2 = th[0] * c1 - th[1] * c0
    out[0] = w[0] + 0.5 * c0 + d0 / 12.0
    out[1] = w[1] + 0.5 * c1 + d1 / 12.0
    out[2] = w[2] + 0.5 * c2 + d2 / 12.0


@njit(cache=True)
def run_steps(k0, k1, dt, p, R, alpha, beta, mach, lim_lo, lim_hi, times, arates, brates,
              fspeed, mode, tkind, tparams, projection, weight_alpha, fmodel, out_p, out_R,
              out_alpha, out_beta, out_twist, out_ar, out_br, out_res, out_gap, out_cmd):
    """Advance rows k0 -> k1 with RKMK4 (Munthe-Kaas RK4 on SO(3)).

    Row k of the outputs holds the state at t = k dt and the rates and twist
    evaluated there (the first stage of the next step). p, R, alpha, beta are
    updated in place. After each step (before its row is recorded), with
    ``projection`` 1 (pose) or 2 (pose and legs), one Gauss-Newton step of
    :func:`project_to_contact` removes the drift of the contact constraints.
    """
    radii = mach[5]
    s_b = np.zeros((4, 3))
    ja = np.zeros((4, 3))
    Rcb = np.zeros((4, 3, 3))
    gh = np.zeros(4)
    gn = np.zeros((4, 3))
    ar = np.zeros((4, 4))
    br = np.zeros((4, 4))
    tw = np.zeros((4, 6))
    res = np.zeros(12)
    kth = np.zeros((4, 3))
    kp = np.zeros((4, 3))
    th = np.zeros(3)
    Rs = np.zeros((3, 3))
    E = np.zeros((3, 3))
    ps = np.zeros(3)
    als = np.zeros(4)
    w = np.zeros(3)
    ws = np.zeros(WS_SIZE)
    geo = (s_b, ja, Rcb, gh, gn)
    n_rows = out_p.shape[0]
    for k in range(k0, k1):
        t = k * dt
        fresh = True
        if projection > 0 and k > 0:
            # the correction of the previous step; it leaves this state's geometry behind
            project_to_contact(mach, alpha, p, R, lim_lo, lim_hi, tkind, tparams, projection,
                               weight_alpha, 1, PROJECTION_TOL, geo, ws)
            fresh = False
        # stage 1 = outputs of row k
        _derivative(t, p, R, alpha, mach, lim_lo, lim_hi, times, arates, brates, fspeed, mode,
                    tkind, tparams, s_b, ja, Rcb, gh, gn, ar[0], br[0], tw[0], res, ws, fresh,
                    fmodel)
        out_p[k] = p
        out_R[k] = R
        out_alpha[k] = alpha
        out_beta[k] = beta
        out_twist[k] = tw[0]
        out_ar[k] = ar[0]
        out_br[k] = br[0]
        out_res[k] = np.sqrt(np.sum(res * res))
        jc, wc = _segment(times, t)
        for i in range(4):
            out_cmd[k, i] = _lerp(arates, jc, wc, i)
            sz = p[2] + R[2, 0] * s_b[i, 0] + R[2, 1] * s_b[i, 1] + R[2, 2] * s_b[i, 2]
            out_gap[k, i] = (sz - gh[i]) * gn[i, 2] - radii[i]
        if k == n_rows - 1:
            return
        th[:] = 0.0
        for stage in range(4):
            if stage > 0:
                c = 0.5 * dt if stage < 3 else dt
                for j in range(3):
                    th[j] = c * kth[stage - 1, j]
                    ps[j] = p[j] + c * kp[stage - 1, j]
                for i in range(4):
                    als[i] = alpha[i] + c * ar[stage - 1, i]
                rotation_exp(th, E)
                _matmul3(R, E, Rs)
                ts = t + c
                _derivative(ts, ps, Rs, als, mach, lim_lo, lim_hi, times, arates, brates,
                            fspeed, mode, tkind, tparams, s_b, ja, Rcb, gh, gn, ar[stage],
                            br[stage], tw[stage], res, ws, True, fmodel)
            else:
                Rs[:] = R
            w[0] = tw[stage, 3]
            w[1] = tw[stage, 4]
            w[2] = tw[stage, 5]
            _dexpinv(th, w, kth[stage])
            for j in range(3):
                kp[stage, j] = (Rs[j, 0] * tw[stage, 0] + Rs[j, 1] * tw[stage, 1]
                                + Rs[j, 2] * tw[stage, 2])
        for j in range(3):
            th[j] = dt / 6.0 * (kth[0, j] + 2.0 * kth[1, j] + 2.0 * kth[2, j] + kth[3, j])
            p[j] += dt / 6.0 * (kp[0, j] + 2.0 * kp[1, j] + 2.0 * kp[2, j] + kp[3, j])
        rotation_exp(th, E)
        _matmul3(R, E, Rs)
        R[:] = Rs
        for i in range(4):
            alpha[i] += dt / 6.0 * (ar[0, i] + 2.0 * ar[1, i] + 2.0 * ar[2, i] + ar[3, i])
            beta[i] += dt / 6.0 * (br[0, i] + 2.0 * br[1, i] + 2.0 * br[2, i] + br[3, i])
            alpha[i] = min(max(alpha[i], lim_lo[i]), lim_hi[i])


@njit(cache=True)
def forward_state(mach, alpha, p, R, tkind, tparams, arate, brate, twist, residual):
    """Forward model at one state: geometry, then the least-squares twist."""
    s_b = np.empty((4, 3))
    ja = np.empty((4, 3))
    Rcb = np.empty((4, 3, 3))
    gh = np.empty(4)
    gn = np.empty((4, 3))
    ws = np.empty(WS_FORWARD)
    contact_geometry(mach, alpha, p, R, tkind, tparams, s_b, ja, Rcb, gh, gn)
    forward_solve(s_b, ja, Rcb, mach[5], arate, brate, twist, residual, ws)


@njit(cache=True)
def forward_loop(n, mach, alpha, p, R, tkind, tparams, arate, brate, twist, residual):
    """``n`` forward solves at slightly different states (for benchmarks)."""
    a = alpha.copy()
    acc = 0.0
    for k in range(n):
        a[0] = alpha[0] + 1e-9 * k
        forward_state(mach, a, p, R, tkind, tparams, arate, brate, twist, residual)
        acc += twist[2]
    return acc
