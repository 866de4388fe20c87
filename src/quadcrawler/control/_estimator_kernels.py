"""Compiled (numba) per-sample update of the estimator: guards, windows, EKF, plane, odometry.

One call of :func:`estimator_step` does what
:meth:`quadcrawler.control.estimator.ReferenceEstimator.step` does for one
:class:`~quadcrawler.sensors.SensorFrame` (the guard of
:func:`quadcrawler.control.guards.check_frame`, the encoder windows, contact and
crawler loads, the error-state Kalman filter's start, propagation, accelerometer
update and bounds, the support plane, the no-slip odometry by the compiled forward
model), on arrays the :class:`~quadcrawler.control.estimator.Estimator` allocates
once, and writes the estimate into a flat output array. Where the compiled forward
model must hand over to the reference SVD (a leg near singular, a condition
estimate above :data:`quadcrawler.batch.FALLBACK_COND`, or ``fast_odometry``
off) it returns :data:`NEED_ODOMETRY` with the state up to the odometry
written; the caller sets the twist and calls :func:`estimator_finish` for the rest.

The arithmetic follows the reference's order of operations; the 3x3 solves are
LU with partial pivoting as ``numpy.linalg.solve``; the attitude's re-orthonormalisation
every 64 steps is the polar factor by Newton's iteration (``u @ vt`` of the SVD in the
reference; both are the polar factor, to round-off, of a matrix orthonormal to
round-off). Python's ``min``/``max`` (NaN ignored) and NumPy's (NaN wins) keep their
semantics where the reference used them. The tests hold the two to 1e-10 on recorded
closed-loop frames, the guard and fallback paths included.

Layouts (index constants below): ``P`` the machine (:func:`quadcrawler._params.machine_params`),
``lp`` (LP_N, 4) per-leg limits and hydraulics, ``sp`` (SP_N,) scalars, ``mem`` (MEM_N,)
the filter's scalars and small vectors, ``R`` (3, 3) the attitude ``R_ab``, ``Pc`` (9, 9)
the error covariance, the windows ``aw_t, aw_x, bw_t, bw_x, vw_t, vw_x`` (times (n,) and
samples (n, width)), the accelerometer lag ``lag_f`` (n, 3), ``lag_R`` (n, 3, 3),
``lag_ok`` (n,), the frame ``fr`` (FR_N,), work ``wk`` (WK_N,), ``wm`` (4, 9, 9),
``geo`` (GEO_SIZE,), and the output ``out`` (O_N,), all parts of one buffer ``buf``
(:data:`BUF_PARTS`, offsets in ``sp``) so that a call passes four arrays.

The file is long (about 950 lines) but one coherent unit: the pieces call one another and
are inlined into the two entry points, and numba's on-disk cache notices edits to a
function's own file only (as ``quadcrawler._kernels``; docs/performance.md).
"""

from __future__ import annotations

import math

from numba import njit

from .._jit_cache import ensure_fresh
from .._kernels import GEO_SIZE, JIT, JIT_INLINE, forward_from_geometry, geometry
from .._params import P_DIR, P_HIP, P_LEN, P_OUT, P_RAD, P_SIDE, SLOPE

ensure_fresh()  # numba's cache as fresh as every kernel source (quadcrawler._jit_cache)

NEED_ODOMETRY = 1
"""Return code of :func:`estimator_step`: the reference odometry must answer."""

# rows of the per-leg array ``lp`` (LP_N, 4)
(LP_ALO, LP_AHI, LP_SMAX, LP_AREA, LP_CAP, LP_ROD, LP_HA, LP_HC, LP_TH0, LP_MC, LP_ML,
 LP_N) = range(12)
# entries of the scalar array ``sp``
(SP_MAXAGE, SP_GRANGE, SP_ARANGE, SP_SMARGIN, SP_PRANGE, SP_DRANGE, SP_MAXJR, SP_MAXSR,
 SP_MAXDT, SP_GATE, SP_GMAX, SP_COMP, SP_ATT0, SP_YAW0, SP_CON, SP_COFF, SP_DMAXAGE,
 SP_FAST, SP_NG, SP_BGI, SP_BGTAU, SP_BAI, SP_BATAU, SP_RACC, SP_SBG0, SP_SBA0,
 SP_WARMUP, SP_SINTOL, SP_FBCOND, SP_G) = range(30)
SP_CAPS = 30  # 9 covariance caps
SP_NRATE, SP_NACC, SP_NLAG = 39, 40, 41  # window lengths, lag entries (lag + 1)
SP_OFF = 42  # offsets into ``buf`` of BUF_N parts, in the order of BUF_PARTS
BUF_PARTS = ("mem", "R", "Pc", "aw_t", "aw_x", "bw_t", "bw_x", "vw_t", "vw_x", "lag_f",
             "lag_R", "lag_ok", "fr", "wk", "wm", "geo", "out")
"""The parts of the estimator's one buffer ``buf`` (each C-contiguous, offsets in ``sp``)."""
SP_N = SP_OFF + len(BUF_PARTS) + 1
# entries of the filter memory ``mem``
MEM_INIT, MEM_T, MEM_TENC, MEM_BG, MEM_BA, MEM_GYRO = 0, 1, 2, 3, 6, 9
MEM_ALPHA, MEM_AR, MEM_BETA, MEM_BR, MEM_CONTACT = 12, 16, 20, 24, 28
MEM_PRES, MEM_LOAD, MEM_DRIVE, MEM_DAGE, MEM_REJ, MEM_GATED = 32, 40, 44, 48, 49, 55
MEM_HAVE, MEM_LAGK, MEM_SINCE, MEM_STEPS, MEM_LEVEL, MEM_TWIST = 56, 59, 60, 61, 62, 63
MEM_AW, MEM_BW, MEM_VW = 69, 71, 73  # (k, count) of each window
MEM_N = 75
# entries of the packed frame ``fr``
FR_T, FR_G, FR_A, FR_AL, FR_ST, FR_BE, FR_PR, FR_DR, FR_V = 0, 1, 4, 7, 11, 15, 19, 27, 31
FR_N = 37
# entries of the work array ``wk``
WK_RHB, WK_NH, WK_H, WK_RMS, WK_ACC, WK_TP, WK_RES, WK_TW = 0, 9, 12, 13, 14, 20, 24, 36
WK_DV, WK_AB, WK_DX = 42, 45, 48
WK_N = 57
# entries of the output ``out``
(O_T, O_ROLL, O_PITCH, O_YAW, O_YAWG, O_H) = range(6)
O_NH, O_NB, O_RMS, O_TW, O_W, O_BG, O_BA = 6, 9, 12, 13, 19, 22, 25
O_AL, O_AR, O_BR, O_PR, O_LOAD, O_DR, O_COV = 28, 32, 36, 40, 48, 52, 56
O_CONTACT, O_ACC, O_REJ, O_GATED, O_THRUST, O_READY, O_DAGE = 81, 85, 91, 97, 98, 99, 100
O_ACCBITS, O_CONTACTBITS = 101, 102  # the accepted channels and the contacts as bit masks
O_N = 103


@njit(**JIT_INLINE)
def _np_min(a, b):
    """``np.minimum`` of two floats (a NaN wins)."""
    return a if (a <= b or a != a) else b


@njit(**JIT_INLINE)
def _np_max(a, b):
    """``np.maximum`` of two floats (a NaN wins)."""
    return a if (a >= b or a != a) else b


@njit(**JIT_INLINE)
def _py_min(a, b):
    """Python's ``min(a, b)``."""
    return b if b < a else a


@njit(**JIT_INLINE)
def _py_max(a, b):
    """Python's ``max(a, b)``."""
    return b if b > a else a


@njit(**JIT_INLINE)
def _finite_range(x, a, b):
    for k in range(a, b):
        if not math.isfinite(x[k]):
            return False
    return True


@njit(**JIT_INLINE)
def _abs_max(x, a, b):
    m = -math.inf
    for k in range(a, b):
        v = abs(x[k])
        if v > m:
            m = v
    return m


# ------------------------------------------------------------------ small linear algebra


@njit(**JIT_INLINE)
def _expm_so3(w0, w1, w2, out):
    """:func:`quadcrawler.rotations.expm_so3` into ``out`` (3, 3)."""
    th = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    out[0, 0] = 1.0
    out[0, 1] = -w2
    out[0, 2] = w1
    out[1, 0] = w2
    out[1, 1] = 1.0
    out[1, 2] = -w0
    out[2, 0] = -w1
    out[2, 1] = w0
    out[2, 2] = 1.0
    if th < 1e-12:
        return
    a = math.sin(th) / th
    b = (1.0 - math.cos(th)) / th**2
    # K @ K (K the skew matrix of w)
    k00, k11, k22 = -(w2 * w2 + w1 * w1), -(w2 * w2 + w0 * w0), -(w1 * w1 + w0 * w0)
    k01, k02, k12 = w1 * w0, w2 * w0, w2 * w1
    out[0, 0] = 1.0 + b * k00
    out[1, 1] = 1.0 + b * k11
    out[2, 2] = 1.0 + b * k22
    out[0, 1] = a * -w2 + b * k01
    out[1, 0] = a * w2 + b * k01
    out[0, 2] = a * w1 + b * k02
    out[2, 0] = a * -w1 + b * k02
    out[1, 2] = a * -w0 + b * k12
    out[2, 1] = a * w0 + b * k12


@njit(**JIT_INLINE)
def _matmul3_into(A, B, out):
    """out = A @ B (3x3; out may not alias A or B)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(**JIT)
def _lu3_solve(S, B, X, nrhs):
    """X[:, :nrhs] = S^-1 B[:, :nrhs] for a 3x3 ``S`` (LU with partial pivoting, as LAPACK's
    ``dgesv``). ``S`` and ``B`` are overwritten. Returns False where a pivot is exactly zero."""
    for k in range(3):
        p = k
        big = abs(S[k, k])
        for i in range(k + 1, 3):
            if abs(S[i, k]) > big:
                big = abs(S[i, k])
                p = i
        if S[p, k] == 0.0:
            return False
        if p != k:
            for j in range(3):
                S[k, j], S[p, j] = S[p, j], S[k, j]
            for j in range(nrhs):
                B[k, j], B[p, j] = B[p, j], B[k, j]
        inv = 1.0 / S[k, k]
        for i in range(k + 1, 3):
            f = S[i, k] * inv
            S[i, k] = f
            for j in range(k + 1, 3):
                S[i, j] -= f * S[k, j]
            for j in range(nrhs):
                B[i, j] -= f * B[k, j]
    for j in range(nrhs):
        for i in range(2, -1, -1):
            acc = B[i, j]
            for c in range(i + 1, 3):
                acc -= S[i, c] * X[c, j]
            X[i, j] = acc / S[i, i]
    return True


@njit(**JIT)
def _polar3(R, T, U):
    """R <- its orthogonal polar factor (Newton's iteration X <- (X + X^-T) / 2, at most 8).

    ``T``, ``U`` (3, 3): work."""
    for _ in range(8):
        c00 = R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1]
        c01 = R[1, 2] * R[2, 0] - R[1, 0] * R[2, 2]
        c02 = R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]
        c10 = R[0, 2] * R[2, 1] - R[0, 1] * R[2, 2]
        c11 = R[0, 0] * R[2, 2] - R[0, 2] * R[2, 0]
        c12 = R[0, 1] * R[2, 0] - R[0, 0] * R[2, 1]
        c20 = R[0, 1] * R[1, 2] - R[0, 2] * R[1, 1]
        c21 = R[0, 2] * R[1, 0] - R[0, 0] * R[1, 2]
        c22 = R[0, 0] * R[1, 1] - R[0, 1] * R[1, 0]
        det = R[0, 0] * c00 + R[0, 1] * c01 + R[0, 2] * c02
        if not (det != 0.0 and math.isfinite(det)):
            return
        inv = 1.0 / det
        # X^-T = cofactor matrix / det
        T[0, 0], T[0, 1], T[0, 2] = c00 * inv, c01 * inv, c02 * inv
        T[1, 0], T[1, 1], T[1, 2] = c10 * inv, c11 * inv, c12 * inv
        T[2, 0], T[2, 1], T[2, 2] = c20 * inv, c21 * inv, c22 * inv
        change = 0.0
        for i in range(3):
            for j in range(3):
                v = 0.5 * (R[i, j] + T[i, j])
                change = max(change, abs(v - R[i, j]))
                R[i, j] = v
        if change <= 1e-16:
            return


# ------------------------------------------------------------------ pieces of the step


@njit(**JIT)
def check_frame_kernel(fr, t_now, lp, sp, mem, have_alpha, have_beta, acc):
    """:func:`quadcrawler.control.guards.check_frame` on the packed frame into ``acc`` (6,).

    The last accepted hip and sprocket angles are ``mem``'s (used where ``have_alpha``,
    ``have_beta``); their time ``mem[MEM_TENC]`` (NaN: none). A channel whose array had
    the wrong shape arrives with its valid flag cleared."""
    for c in range(6):
        acc[c] = 0.0
    t = fr[FR_T]
    if not (math.isfinite(t) and math.isfinite(t_now)):
        return
    age = t_now - t
    if not (0.0 <= age and age <= sp[SP_MAXAGE] + 1e-9):
        return
    last_t = mem[MEM_TENC]
    has_span = last_t == last_t
    span = _py_max(t - last_t, 0.0) if has_span else 0.0
    imu = (fr[FR_V] != 0.0 and _finite_range(fr, FR_G, FR_G + 3)
           and _finite_range(fr, FR_A, FR_A + 3)
           and _abs_max(fr, FR_G, FR_G + 3) < sp[SP_GRANGE]
           and _abs_max(fr, FR_A, FR_A + 3) < sp[SP_ARANGE])
    hip = fr[FR_V + 1] != 0.0 and _finite_range(fr, FR_AL, FR_AL + 4)
    if hip:
        for i in range(4):
            a = fr[FR_AL + i]
            if not (a >= lp[LP_ALO, i] and a <= lp[LP_AHI, i]):
                hip = False
    if hip and have_alpha and has_span:
        m = -math.inf
        for i in range(4):
            m = max(m, abs(fr[FR_AL + i] - mem[MEM_ALPHA + i]))
        hip = m <= sp[SP_MAXJR] * span + 1e-3
    stroke = fr[FR_V + 2] != 0.0 and _finite_range(fr, FR_ST, FR_ST + 4)
    if stroke:
        for i in range(4):
            s = fr[FR_ST + i]
            if not (s >= -sp[SP_SMARGIN] and s <= lp[LP_SMAX, i]):
                stroke = False
    sprocket = (fr[FR_V + 3] != 0.0 and _finite_range(fr, FR_BE, FR_BE + 4)
                and _abs_max(fr, FR_BE, FR_BE + 4) < 1e9)
    if sprocket and have_beta and has_span:
        m = -math.inf
        for i in range(4):
            m = max(m, abs(fr[FR_BE + i] - mem[MEM_BETA + i]))
        sprocket = m <= sp[SP_MAXSR] * span + 1e-2
    pressure = fr[FR_V + 4] != 0.0 and _finite_range(fr, FR_PR, FR_PR + 8)
    if pressure:
        for k in range(8):
            p = fr[FR_PR + k]
            if not (p >= 0.0 and p <= sp[SP_PRANGE]):
                pressure = False
    drive = (fr[FR_V + 5] != 0.0 and _finite_range(fr, FR_DR, FR_DR + 4)
             and _abs_max(fr, FR_DR, FR_DR + 4) <= sp[SP_DRANGE])
    acc[0] = 1.0 if imu else 0.0
    acc[1] = 1.0 if hip else 0.0
    acc[2] = 1.0 if stroke else 0.0
    acc[3] = 1.0 if sprocket else 0.0
    acc[4] = 1.0 if pressure else 0.0
    acc[5] = 1.0 if drive else 0.0


@njit(**JIT_INLINE)
def _push(wt, wx, mem, ik, x, xoff, t, rate, roff):
    """:meth:`quadcrawler.control.estimator._Window.push` of ``x[xoff:xoff + width]`` at ``t``:
    the rate over the window into ``rate[roff:roff + width]`` (zero until two samples)."""
    n = wt.shape[0]
    width = wx.shape[1]
    k = int(mem[ik])
    count = int(mem[ik + 1])
    wt[k] = t
    for c in range(width):
        wx[k, c] = x[xoff + c]
    count = min(count + 1, n)
    oldest = (k + 1) % n if count == n else 0
    mem[ik] = (k + 1) % n
    mem[ik + 1] = count
    span = t - wt[oldest]
    if count < 2 or not span > 0.0:
        for c in range(width):
            rate[roff + c] = 0.0
    else:
        for c in range(width):
            rate[roff + c] = (x[xoff + c] - wx[oldest, c]) / span


@njit(**JIT)
def crawler_loads_kernel(P, lp, alpha, aoff, pres, poff, drive, doff, with_thrust, g, out, ooff):
    """:func:`quadcrawler.control.estimator.crawler_loads` into ``out[ooff:ooff + 4]``."""
    for i in range(4):
        a = alpha[aoff + i]
        force = pres[poff + 2 * i] * lp[LP_CAP, i] - pres[poff + 2 * i + 1] * lp[LP_ROD, i]
        ln = P[i, P_LEN]
        lc = ln * math.cos(a)
        if abs(lc) < 1e-3:
            lc = math.copysign(1e-3, lc)
        ha, hc = lp[LP_HA, i], lp[LP_HC, i]
        th = lp[LP_TH0, i] + a
        length = math.sqrt(ha**2 + hc**2 - 2.0 * ha * hc * math.cos(th))
        moment = force * (ha * hc * math.sin(th) / length)
        if with_thrust:
            thrust = drive[doff + i] / P[i, P_RAD]
            moment = moment - P[i, P_DIR] * ln * math.sin(a) * thrust
        out[ooff + i] = moment / lc + (lp[LP_MC, i] + 0.5 * lp[LP_ML, i]) * g


@njit(**JIT_INLINE)
def _roll_pitch(R):
    gx, gy, gz = R[2, 0], R[2, 1], R[2, 2]
    roll = math.atan2(gy, gz)
    pitch = -math.asin(_py_max(-1.0, _py_min(1.0, gx)))
    return roll, pitch


@njit(**JIT_INLINE)
def _rpy0(roll, pitch, out, off):
    """rpy_to_matrix([roll, pitch, 0]) row-major into ``out[off:off + 9]``."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, spp = math.cos(pitch), math.sin(pitch)
    cy, sy = 1.0, 0.0
    out[off + 0] = cy * cp
    out[off + 1] = cy * spp * sr - sy * cr
    out[off + 2] = cy * spp * cr + sy * sr
    out[off + 3] = sy * cp
    out[off + 4] = sy * spp * sr + cy * cr
    out[off + 5] = sy * spp * cr - cy * sr
    out[off + 6] = -spp
    out[off + 7] = cp * sr
    out[off + 8] = cp * cr


@njit(**JIT)
def _propagate(sp, mem, R, Pc, dt, wm):
    if dt <= 0.0:
        return
    w0 = mem[MEM_GYRO] - mem[MEM_BG]
    w1 = mem[MEM_GYRO + 1] - mem[MEM_BG + 1]
    w2 = mem[MEM_GYRO + 2] - mem[MEM_BG + 2]
    E = wm[0, 0:3, 0:3]
    T = wm[0, 3:6, 0:3]
    _expm_so3(w0 * dt, w1 * dt, w2 * dt, E)
    _matmul3_into(R, E, T)
    for i in range(3):
        for j in range(3):
            R[i, j] = T[i, j]
    _expm_so3(-w0 * dt, -w1 * dt, -w2 * dt, E)
    # P <- F P F^T, F = [[E, -dt I, 0], [0, I, 0], [0, 0, I]]
    FP = wm[1]
    for j in range(9):
        for i in range(3):
            FP[i, j] = (E[i, 0] * Pc[0, j] + E[i, 1] * Pc[1, j] + E[i, 2] * Pc[2, j]
                        + -dt * Pc[3 + i, j])
        for i in range(3, 9):
            FP[i, j] = Pc[i, j]
    for i in range(9):
        for j in range(3):
            Pc[i, j] = (FP[i, 0] * E[j, 0] + FP[i, 1] * E[j, 1] + FP[i, 2] * E[j, 2]
                        + FP[i, 3 + j] * -dt)
        for j in range(3, 9):
            Pc[i, j] = FP[i, j]
    q_g = sp[SP_NG] ** 2 * dt
    q_bg = sp[SP_BGI] ** 2 * (1.0 - math.exp(-2.0 * dt / sp[SP_BGTAU]))
    q_ba = sp[SP_BAI] ** 2 * (1.0 - math.exp(-2.0 * dt / sp[SP_BATAU]))
    for i in range(3):
        Pc[i, i] += q_g
        Pc[3 + i, 3 + i] += q_bg
        Pc[6 + i, 6 + i] += q_ba


@njit(**JIT)
def _update_accel(sp, mem, R, Pc, f, foff, a_b, R_then, lag_R, wm, wk):
    """The accelerometer update with the sample ``f[foff:foff + 3]`` taken at ``R_then``."""
    g = sp[SP_G]
    gb0, gb1, gb2 = g * R_then[2, 0], g * R_then[2, 1], g * R_then[2, 2]
    y0 = f[foff] - (a_b[0] + gb0 + mem[MEM_BA])
    y1 = f[foff + 1] - (a_b[1] + gb1 + mem[MEM_BA + 1])
    y2 = f[foff + 2] - (a_b[2] + gb2 + mem[MEM_BA + 2])
    # Hth = skew(g_b) @ (R_then^T R_now)
    D = wm[0, 0:3, 0:3]
    Hth = wm[0, 3:6, 0:3]
    for i in range(3):
        for j in range(3):
            D[i, j] = R_then[0, i] * R[0, j] + R_then[1, i] * R[1, j] + R_then[2, i] * R[2, j]
    for j in range(3):
        Hth[0, j] = -gb2 * D[1, j] + gb1 * D[2, j]
        Hth[1, j] = gb2 * D[0, j] - gb0 * D[2, j]
        Hth[2, j] = -gb1 * D[0, j] + gb0 * D[1, j]
    # HP = H P (3, 9), H = [Hth, 0, I]
    HP = wm[0, 6:9, :]
    for i in range(3):
        for j in range(9):
            HP[i, j] = (Hth[i, 0] * Pc[0, j] + Hth[i, 1] * Pc[1, j] + Hth[i, 2] * Pc[2, j]
                        + Pc[6 + i, j])
    r = sp[SP_RACC]
    S = wm[1, 0:3, 0:3]
    B = wm[1, 3:6, :]
    X = wm[1, 6:9, :]
    for i in range(3):
        for j in range(3):
            S[i, j] = (HP[i, 0] * Hth[j, 0] + HP[i, 1] * Hth[j, 1] + HP[i, 2] * Hth[j, 2]
                       + HP[i, 6 + j])
        S[i, i] += r
    # nis = y . S^-1 y
    S2 = wm[1, 0:3, 3:6]
    for i in range(3):
        for j in range(3):
            S2[i, j] = S[i, j]
    B[0, 0], B[1, 0], B[2, 0] = y0, y1, y2
    ok = _lu3_solve(S2, B, X, 1)
    nis = y0 * X[0, 0] + y1 * X[1, 0] + y2 * X[2, 0] if ok else math.nan
    if not math.isfinite(nis):
        return
    if nis > sp[SP_GATE]:
        mem[MEM_GATED] += 1.0
        if mem[MEM_GATED] <= sp[SP_GMAX]:
            return
        r_new = r * (nis / sp[SP_GATE])
        for i in range(3):
            for j in range(3):
                S[i, j] = (HP[i, 0] * Hth[j, 0] + HP[i, 1] * Hth[j, 1] + HP[i, 2] * Hth[j, 2]
                           + HP[i, 6 + j])
            S[i, i] += r_new
        r = r_new
    mem[MEM_GATED] = 0.0
    # K^T = S^-1 (H P)  (3, 9)
    for i in range(3):
        for j in range(9):
            B[i, j] = HP[i, j]
    if not _lu3_solve(S, B, X, 9):
        return  # numpy.linalg.solve would raise on an exactly singular S
    dx = wk[WK_DX:WK_DX + 9]  # K y: dtheta, db_g, db_a
    for k in range(9):
        dx[k] = X[0, k] * y0 + X[1, k] * y1 + X[2, k] * y2
    # Joseph form: P <- (I - K H) P (I - K H)^T + r K K^T
    IKH = wm[2]
    for i in range(9):
        for j in range(9):
            hkj = 0.0
            # (K H)[i, j] = sum_m K[i, m] H[m, j]
            if j < 3:
                hkj = X[0, i] * Hth[0, j] + X[1, i] * Hth[1, j] + X[2, i] * Hth[2, j]
            elif j >= 6:
                hkj = X[j - 6, i]
            IKH[i, j] = (1.0 if i == j else 0.0) - hkj
    T1 = wm[3]
    for i in range(9):
        for j in range(9):
            acc = 0.0
            for k in range(9):
                acc += IKH[i, k] * Pc[k, j]
            T1[i, j] = acc
    for i in range(9):
        for j in range(9):
            acc = 0.0
            for k in range(9):
                acc += T1[i, k] * IKH[j, k]
            kk = X[0, i] * X[0, j] + X[1, i] * X[1, j] + X[2, i] * X[2, j]
            Pc[i, j] = acc + r * kk
    E = wm[0, 0:3, 0:3]
    Rold = wm[0, 3:6, 0:3]
    Rn = wm[1, 0:3, 0:3]
    for i in range(3):
        for j in range(3):
            Rold[i, j] = R[i, j]
    _expm_so3(dx[0], dx[1], dx[2], E)
    _matmul3_into(Rold, E, Rn)
    # the held attitudes keep their rotation relative to now: R_k <- C R_k, C = R_new R_old^T
    C = wm[1, 3:6, 0:3]
    for i in range(3):
        for j in range(3):
            R[i, j] = Rn[i, j]
            C[i, j] = Rn[i, 0] * Rold[j, 0] + Rn[i, 1] * Rold[j, 1] + Rn[i, 2] * Rold[j, 2]
    T = wm[1, 6:9, 0:3]
    for m in range(lag_R.shape[0]):
        _matmul3_into(C, lag_R[m], T)
        for i in range(3):
            for j in range(3):
                lag_R[m, i, j] = T[i, j]
    for c in range(3):
        mem[MEM_BG + c] = mem[MEM_BG + c] + dx[3 + c]
        mem[MEM_BA + c] = mem[MEM_BA + c] + dx[6 + c]


@njit(**JIT)
def _bound(sp, mem, R, Pc, wm):
    finite = True
    for i in range(9):
        for j in range(i, 9):
            v = 0.5 * (Pc[i, j] + Pc[j, i])
            Pc[i, j] = v
            Pc[j, i] = v
            if not math.isfinite(v):
                finite = False
    over = False
    for i in range(9):
        if Pc[i, i] > sp[SP_CAPS + i]:
            over = True
    if not finite:
        for i in range(9):
            for j in range(9):
                Pc[i, j] = sp[SP_CAPS + i] if i == j else 0.0
    elif over:
        s = wm[0, 0]
        for i in range(9):
            s[i] = math.sqrt(_np_min(1.0, sp[SP_CAPS + i] / _np_max(Pc[i, i], 1e-300)))
        for i in range(9):
            for j in range(9):
                Pc[i, j] = Pc[i, j] * (s[i] * s[j])
    lim_g = 10.0 * sp[SP_SBG0] + 1e-3
    lim_a = 10.0 * sp[SP_SBA0] + 1e-2
    for c in range(3):
        mem[MEM_BG + c] = _np_min(_np_max(mem[MEM_BG + c], -lim_g), lim_g)
        mem[MEM_BA + c] = _np_min(_np_max(mem[MEM_BA + c], -lim_a), lim_a)
    mem[MEM_STEPS] += 1.0
    if int(mem[MEM_STEPS]) % 64 == 0:
        _polar3(R, wm[1, 0:3, 0:3], wm[1, 3:6, 0:3])


@njit(**JIT)
def _support_plane(P, mem, wk, wm):
    """Support plane through the sprocket centres in {H}: n_h, height, rms into ``wk``."""
    Rh = wk[WK_RHB:WK_RHB + 9]
    ph = wm[0, 0:4, 0:3]
    n_contact = 0
    for i in range(4):
        if mem[MEM_CONTACT + i] != 0.0:
            n_contact += 1
    use_all = n_contact != 3
    ln = 0
    sx = sy = sz = sxx = sxy = syy = sxz = syz = 0.0
    for i in range(4):
        a = mem[MEM_ALPHA + i]
        dl = P[i, P_DIR] * P[i, P_LEN]
        s0 = P[i, P_HIP] + dl * math.cos(a)
        s1 = P[i, P_HIP + 1] + P[i, P_SIDE] * P[i, P_OUT]
        s2 = P[i, P_HIP + 2] - P[i, P_LEN] * math.sin(a)
        for r in range(3):
            ph[i, r] = s0 * Rh[3 * r] + s1 * Rh[3 * r + 1] + s2 * Rh[3 * r + 2]
    for i in range(4):
        if use_all or mem[MEM_CONTACT + i] != 0.0:
            x, y, z = ph[i, 0], ph[i, 1], ph[i, 2]
            ln += 1
            sxx += x * x
            sxy += x * y
            sx += x
            syy += y * y
            sy += y
            sxz += x * z
            syz += y * z
            sz += z
    S = wm[1, 0:3, 0:3]
    B = wm[1, 3:6, 0:3]
    X = wm[1, 6:9, 0:3]
    S[0, 0], S[0, 1], S[0, 2] = sxx, sxy, sx
    S[1, 0], S[1, 1], S[1, 2] = sxy, syy, sy
    S[2, 0], S[2, 1], S[2, 2] = sx, sy, float(ln)
    B[0, 0], B[1, 0], B[2, 0] = sxz, syz, sz
    if not _lu3_solve(S, B, X, 1):
        X[0, 0] = X[1, 0] = X[2, 0] = math.nan
    ca, cb, cc = X[0, 0], X[1, 0], X[2, 0]
    nrm = math.sqrt(ca * ca + cb * cb + 1.0)
    n0, n1, n2 = -ca / nrm, -cb / nrm, 1.0 / nrm
    ss = 0.0
    rs = 0.0
    pn = 0.0
    for i in range(4):
        if use_all or mem[MEM_CONTACT + i] != 0.0:
            res = ph[i, 2] - (ca * ph[i, 0] + cb * ph[i, 1] + cc)
            ss += res * res
            rs += P[i, P_RAD]
            pn += ph[i, 0] * n0 + ph[i, 1] * n1 + ph[i, 2] * n2
    wk[WK_NH], wk[WK_NH + 1], wk[WK_NH + 2] = n0, n1, n2
    wk[WK_RMS] = math.sqrt(ss / ln) * n2
    wk[WK_H] = rs / ln - pn / ln


@njit(**JIT)
def _odometry_fast(P, sp, mem, wk, geo, wm):
    """The compiled forward model at the estimated attitude; False where the reference must
    answer (nothing set)."""
    Rh = wk[WK_RHB:WK_RHB + 9]
    n0, n1, nz = wk[WK_NH], wk[WK_NH + 1], wk[WK_NH + 2]
    x_along_n = abs(Rh[0] * n0 + Rh[3] * n1 + Rh[6] * nz)
    if nz < 0.05 or x_along_n > 0.9:
        return False
    stol = sp[SP_SINTOL]
    for i in range(4):
        a = mem[MEM_ALPHA + i]
        if abs(math.cos(a)) < stol or abs(math.sin(a)) < stol:
            return False
    gx, gy = -n0 / nz, -n1 / nz
    tp = wk[WK_TP:WK_TP + 4]
    t = math.hypot(gx, gy)
    tp[0] = t
    tp[1] = gx / t if t > 0.0 else 1.0
    tp[2] = gy / t if t > 0.0 else 0.0
    tp[3] = 0.0
    R = wm[0, 0:3, 0:3]
    p = wm[0, 3, 0:3]
    for i in range(3):
        p[i] = 0.0
        for j in range(3):
            R[i, j] = Rh[3 * i + j]
    geometry(P, mem[MEM_ALPHA:MEM_ALPHA + 4], p, R, SLOPE, tp, geo)
    tw = wk[WK_TW:WK_TW + 6]
    cond = forward_from_geometry(P, geo, mem[MEM_AR:MEM_AR + 4], mem[MEM_BR:MEM_BR + 4], tw,
                                 wk[WK_RES:WK_RES + 12])
    if not (cond <= sp[SP_FBCOND] and _finite_range(tw, 0, 6)):
        return False
    for c in range(6):
        mem[MEM_TWIST + c] = tw[c]
    return True


# ------------------------------------------------------------------ the step


@njit(**JIT)
def estimator_step(fr, t_now, P, lp, sp, mem, R, Pc, aw_t, aw_x, bw_t, bw_x, vw_t, vw_x,
                   lag_f, lag_R, lag_ok, wk, wm, geo, out):
    """One sample folded in (the reference's ``step``); fills ``out`` and returns 0, or
    :data:`NEED_ODOMETRY` with the step done up to the odometry (then set ``mem``'s twist
    and call :func:`estimator_finish`)."""
    acc = wk[WK_ACC:WK_ACC + 6]
    check_frame_kernel(fr, t_now, lp, sp, mem, mem[MEM_HAVE + 1] != 0.0,
                       mem[MEM_HAVE + 2] != 0.0, acc)
    for c in range(6):
        mem[MEM_REJ + c] = 0.0 if acc[c] != 0.0 else mem[MEM_REJ + c] + 1.0
    t_prev = mem[MEM_T]
    dt = _py_min(_py_max(t_now - t_prev, 0.0), sp[SP_MAXDT]) if math.isfinite(t_prev) else 0.0
    mem[MEM_T] = t_now
    # encoders: measured, or predicted from the last rates
    if acc[1] != 0.0:
        for i in range(4):
            mem[MEM_ALPHA + i] = fr[FR_AL + i]
        mem[MEM_HAVE + 1] = 1.0
    else:
        for i in range(4):
            v = mem[MEM_ALPHA + i] + mem[MEM_AR + i] * dt
            mem[MEM_ALPHA + i] = _np_min(_np_max(v, lp[LP_ALO, i]), lp[LP_AHI, i])
    if acc[3] != 0.0:
        if mem[MEM_HAVE + 2] == 0.0:
            for k in range(bw_t.shape[0]):
                bw_t[k] = math.nan
                for c in range(4):
                    bw_x[k, c] = 0.0
            mem[MEM_BW] = 0.0
            mem[MEM_BW + 1] = 0.0
        for i in range(4):
            mem[MEM_BETA + i] = fr[FR_BE + i]
        mem[MEM_HAVE + 2] = 1.0
    else:
        for i in range(4):
            mem[MEM_BETA + i] = mem[MEM_BETA + i] + mem[MEM_BR + i] * dt
    mem[MEM_TENC] = t_now
    _push(aw_t, aw_x, mem, MEM_AW, mem, MEM_ALPHA, t_now, mem, MEM_AR)
    _push(bw_t, bw_x, mem, MEM_BW, mem, MEM_BETA, t_now, mem, MEM_BR)
    mj, ms = sp[SP_MAXJR], sp[SP_MAXSR]
    for i in range(4):
        mem[MEM_AR + i] = _np_min(_np_max(mem[MEM_AR + i], -mj), mj)
        mem[MEM_BR + i] = _np_min(_np_max(mem[MEM_BR + i], -ms), ms)
    if acc[5] != 0.0:
        for i in range(4):
            mem[MEM_DRIVE + i] = fr[FR_DR + i]
        mem[MEM_DAGE] = 0.0
    else:
        mem[MEM_DAGE] += 1.0
    if acc[4] != 0.0:
        for k in range(8):
            mem[MEM_PRES + k] = fr[FR_PR + k]
        crawler_loads_kernel(P, lp, mem, MEM_ALPHA, mem, MEM_PRES, mem, MEM_DRIVE,
                             mem[MEM_DAGE] <= sp[SP_DMAXAGE], sp[SP_G], mem, MEM_LOAD)
        for i in range(4):
            p_load = mem[MEM_PRES + 2 * i] - lp[LP_AREA, i] * mem[MEM_PRES + 2 * i + 1]
            if p_load > sp[SP_CON]:
                mem[MEM_CONTACT + i] = 1.0
            elif p_load < sp[SP_COFF]:
                mem[MEM_CONTACT + i] = 0.0
    # attitude
    if acc[0] != 0.0:
        for c in range(3):
            mem[MEM_GYRO + c] = fr[FR_G + c]
        if mem[MEM_INIT] == 0.0:
            _start(sp, mem, R, Pc, fr[FR_A], fr[FR_A + 1], fr[FR_A + 2])
            dt = 0.0
    if mem[MEM_INIT] != 0.0:
        _propagate(sp, mem, R, Pc, dt, wm)
    roll, pitch = _roll_pitch(R)
    _rpy0(roll, pitch, wk, WK_RHB)
    _support_plane(P, mem, wk, wm)
    if sp[SP_FAST] != 0.0 and _odometry_fast(P, sp, mem, wk, geo, wm):
        estimator_finish(fr, t_now, P, lp, sp, mem, R, Pc, vw_t, vw_x, lag_f, lag_R,
                         lag_ok, wk, wm, out)
        return 0
    return NEED_ODOMETRY


def buffer_shapes(n_rate, n_acc, n_lag1):
    """The shapes of :data:`BUF_PARTS` for windows of ``n_rate``, ``n_acc`` samples and
    ``n_lag1`` lag entries (no numba)."""
    return {"mem": (MEM_N,), "R": (3, 3), "Pc": (9, 9), "aw_t": (n_rate,), "aw_x": (n_rate, 4),
            "bw_t": (n_rate,), "bw_x": (n_rate, 4), "vw_t": (n_acc,), "vw_x": (n_acc, 3),
            "lag_f": (n_lag1, 3), "lag_R": (n_lag1, 3, 3), "lag_ok": (n_lag1,),
            "fr": (FR_N,), "wk": (WK_N,), "wm": (4, 9, 9), "geo": (GEO_SIZE,), "out": (O_N,)}


@njit(**JIT_INLINE)
def _views(sp, buf):
    """The parts of ``buf`` as arrays (views: no allocation)."""
    o = SP_OFF
    nr, na, nl = int(sp[SP_NRATE]), int(sp[SP_NACC]), int(sp[SP_NLAG])

    def at(k):
        return int(sp[o + k])

    mem = buf[at(0):at(1)]
    R = buf[at(1):at(2)].reshape((3, 3))
    Pc = buf[at(2):at(3)].reshape((9, 9))
    aw_t = buf[at(3):at(4)]
    aw_x = buf[at(4):at(5)].reshape((nr, 4))
    bw_t = buf[at(5):at(6)]
    bw_x = buf[at(6):at(7)].reshape((nr, 4))
    vw_t = buf[at(7):at(8)]
    vw_x = buf[at(8):at(9)].reshape((na, 3))
    lag_f = buf[at(9):at(10)].reshape((nl, 3))
    lag_R = buf[at(10):at(11)].reshape((nl, 3, 3))
    lag_ok = buf[at(11):at(12)]
    fr = buf[at(12):at(13)]
    wk = buf[at(13):at(14)]
    wm = buf[at(14):at(15)].reshape((4, 9, 9))
    geo = buf[at(15):at(16)]
    out = buf[at(16):at(17)]
    return (mem, R, Pc, aw_t, aw_x, bw_t, bw_x, vw_t, vw_x, lag_f, lag_R, lag_ok, fr, wk, wm,
            geo, out)


@njit(**JIT)
def step_packed(t_now, P, lp, sp, buf):
    """:func:`estimator_step` on the one buffer ``buf`` (four array arguments: numba's
    dispatcher wraps each in a reference-counted handle, the only allocation of a call)."""
    (mem, R, Pc, aw_t, aw_x, bw_t, bw_x, vw_t, vw_x, lag_f, lag_R, lag_ok, fr, wk, wm, geo,
     out) = _views(sp, buf)
    return estimator_step(fr, t_now, P, lp, sp, mem, R, Pc, aw_t, aw_x, bw_t, bw_x, vw_t,
                          vw_x, lag_f, lag_R, lag_ok, wk, wm, geo, out)


@njit(**JIT)
def step_frame(t_now, P, lp, sp, buf, t_frame, g, a, al, st, be, pr, dr, valid):
    """:func:`step_packed` with the sample packed into the buffer's frame first: its time,
    gyro and accelerometer (3), hip angles, strokes, sprocket angles (4), pressures (4, 2),
    drive torques (4) and the six valid flags as floats (one call instead of two: numba's
    dispatch of an array argument costs about 0.1 us, as much as its copy)."""
    (mem, R, Pc, aw_t, aw_x, bw_t, bw_x, vw_t, vw_x, lag_f, lag_R, lag_ok, fr, wk, wm, geo,
     out) = _views(sp, buf)
    fr[FR_T] = t_frame
    for i in range(3):
        fr[FR_G + i] = g[i]
        fr[FR_A + i] = a[i]
    for i in range(4):
        fr[FR_AL + i] = al[i]
        fr[FR_ST + i] = st[i]
        fr[FR_BE + i] = be[i]
        fr[FR_PR + 2 * i] = pr[i, 0]
        fr[FR_PR + 2 * i + 1] = pr[i, 1]
        fr[FR_DR + i] = dr[i]
    for c in range(6):
        fr[FR_V + c] = valid[c]
    return estimator_step(fr, t_now, P, lp, sp, mem, R, Pc, aw_t, aw_x, bw_t, bw_x, vw_t,
                          vw_x, lag_f, lag_R, lag_ok, wk, wm, geo, out)


@njit(**JIT)
def finish_packed(t_now, P, lp, sp, buf):
    """:func:`estimator_finish` on the one buffer ``buf``."""
    (mem, R, Pc, _, _, _, _, vw_t, vw_x, lag_f, lag_R, lag_ok, fr, wk, wm, _,
     out) = _views(sp, buf)
    estimator_finish(fr, t_now, P, lp, sp, mem, R, Pc, vw_t, vw_x, lag_f, lag_R, lag_ok, wk,
                     wm, out)


@njit(**JIT)
def _start(sp, mem, R, Pc, fx, fy, fz):
    roll, pitch = math.atan2(fy, fz), math.atan2(-fx, math.hypot(fy, fz))
    cr, sr = math.cos(roll), math.sin(roll)
    cp, spp = math.cos(pitch), math.sin(pitch)
    R[0, 0], R[0, 1], R[0, 2] = 1.0 * cp, 1.0 * spp * sr - 0.0 * cr, 1.0 * spp * cr + 0.0 * sr
    R[1, 0], R[1, 1], R[1, 2] = 0.0 * cp, 0.0 * spp * sr + 1.0 * cr, 0.0 * spp * cr - 1.0 * sr
    R[2, 0], R[2, 1], R[2, 2] = -spp, cp * sr, cp * cr
    s_lvl = math.sqrt(sp[SP_RACC] + sp[SP_SBA0] ** 2) / sp[SP_G]
    s0 = _py_max(sp[SP_ATT0], s_lvl)
    for i in range(9):
        for j in range(9):
            Pc[i, j] = 0.0
    Pc[0, 0] = s0**2
    Pc[1, 1] = s0**2
    Pc[2, 2] = sp[SP_YAW0] ** 2
    for c in range(3):
        Pc[3 + c, 3 + c] = sp[SP_SBG0] ** 2
        Pc[6 + c, 6 + c] = sp[SP_SBA0] ** 2
    mem[MEM_INIT] = 1.0


@njit(**JIT)
def estimator_finish(fr, t_now, P, lp, sp, mem, R, Pc, vw_t, vw_x, lag_f, lag_R, lag_ok,
                     wk, wm, out):
    """The step after the odometry (``mem``'s twist set): the accelerometer lag and update,
    the bounds, and the estimate into ``out``."""
    acc = wk[WK_ACC:WK_ACC + 6]
    w0 = mem[MEM_GYRO] - mem[MEM_BG]
    w1 = mem[MEM_GYRO + 1] - mem[MEM_BG + 1]
    w2 = mem[MEM_GYRO + 2] - mem[MEM_BG + 2]
    dv = wk[WK_DV:WK_DV + 3]
    _push(vw_t, vw_x, mem, MEM_VW, mem, MEM_TWIST, t_now, wk, WK_DV)
    if mem[MEM_INIT] != 0.0:
        n = lag_ok.shape[0]
        k = int(mem[MEM_LAGK])
        lag_ok[k] = acc[0]
        if acc[0] != 0.0:
            for c in range(3):
                lag_f[k, c] = fr[FR_A + c]
        for i in range(3):
            for j in range(3):
                lag_R[k, i, j] = R[i, j]
        old = (k + 1) % n
        mem[MEM_LAGK] = old
        mem[MEM_SINCE] += 1.0
        if lag_ok[old] != 0.0 and mem[MEM_SINCE] >= sp[SP_WARMUP]:
            a_b = wk[WK_AB:WK_AB + 3]
            v0, v1, v2 = mem[MEM_TWIST], mem[MEM_TWIST + 1], mem[MEM_TWIST + 2]
            if sp[SP_COMP] != 0.0:
                a_b[0] = dv[0] + (w1 * v2 - w2 * v1)
                a_b[1] = dv[1] + (w2 * v0 - w0 * v2)
                a_b[2] = dv[2] + (w0 * v1 - w1 * v0)
            else:
                for c in range(3):
                    a_b[c] = 0.0 * dv[c]
            _update_accel(sp, mem, R, Pc, lag_f[old], 0, a_b, lag_R[old], lag_R, wm, wk)
            mem[MEM_LEVEL] = 1.0
    if mem[MEM_INIT] != 0.0:
        _bound(sp, mem, R, Pc, wm)
    if acc[0] != 0.0 and acc[1] != 0.0 and acc[3] != 0.0:
        mem[MEM_HAVE] = 1.0
    _output(sp, mem, R, Pc, wk, out)


@njit(**JIT)
def _output(sp, mem, R, Pc, wk, out):
    """The estimate of the reference's ``_estimate`` into ``out``."""
    gx, gy, gz = R[2, 0], R[2, 1], R[2, 2]
    roll, pitch = _roll_pitch(R)
    q = _py_max(gy * gy + gz * gz, 1e-12)
    # J = d @ skew(g), d = [[0, gz/q, -gy/q], [-1/sqrt(q), 0, 0]]
    d01, d02, d10 = gz / q, -gy / q, -1.0 / math.sqrt(q)
    j00 = d01 * gz + d02 * -gy
    j01 = d02 * gx
    j02 = d01 * -gx
    j10 = 0.0
    j11 = d10 * -gz
    j12 = d10 * gy
    # T = [[J, 0], [0, I]] (5, 6); cov = (T P[:6, :6]) T^T
    TP = wk[WK_RES:WK_RES + 12]  # rows 0 and 1 of T P (the others are rows of P)
    for m in range(6):
        TP[m] = j00 * Pc[0, m] + j01 * Pc[1, m] + j02 * Pc[2, m]
        TP[6 + m] = j10 * Pc[0, m] + j11 * Pc[1, m] + j12 * Pc[2, m]
    cov = out[O_COV:O_COV + 25]
    for r_ in range(2):
        b = 6 * r_
        cov[5 * r_] = TP[b] * j00 + TP[b + 1] * j01 + TP[b + 2] * j02
        cov[5 * r_ + 1] = TP[b] * j10 + TP[b + 1] * j11 + TP[b + 2] * j12
        for c_ in range(3):
            cov[5 * r_ + 2 + c_] = TP[b + 3 + c_]
    for r_ in range(3):
        k = 3 + r_
        cov[5 * (2 + r_)] = Pc[k, 0] * j00 + Pc[k, 1] * j01 + Pc[k, 2] * j02
        cov[5 * (2 + r_) + 1] = Pc[k, 0] * j10 + Pc[k, 1] * j11 + Pc[k, 2] * j12
        for c_ in range(3):
            cov[5 * (2 + r_) + 2 + c_] = Pc[k, 3 + c_]
    w0 = mem[MEM_GYRO] - mem[MEM_BG]
    w1 = mem[MEM_GYRO + 1] - mem[MEM_BG + 1]
    w2 = mem[MEM_GYRO + 2] - mem[MEM_BG + 2]
    cr, sr, cp = math.cos(roll), math.sin(roll), _py_max(math.cos(pitch), 1e-6)
    tw = mem[MEM_TWIST:MEM_TWIST + 6]
    out[O_T] = mem[MEM_T]
    out[O_ROLL] = roll
    out[O_PITCH] = pitch
    out[O_YAW] = (sr * tw[4] + cr * tw[5]) / cp
    out[O_YAWG] = (sr * w1 + cr * w2) / cp
    out[O_H] = wk[WK_H]
    Rh = wk[WK_RHB:WK_RHB + 9]
    n0, n1, n2 = wk[WK_NH], wk[WK_NH + 1], wk[WK_NH + 2]
    for c in range(3):
        out[O_NH + c] = wk[WK_NH + c]
        out[O_NB + c] = Rh[c] * n0 + Rh[3 + c] * n1 + Rh[6 + c] * n2
    out[O_RMS] = wk[WK_RMS]
    for c in range(6):
        out[O_TW + c] = tw[c]
    out[O_W], out[O_W + 1], out[O_W + 2] = w0, w1, w2
    for c in range(3):
        out[O_BG + c] = mem[MEM_BG + c]
        out[O_BA + c] = mem[MEM_BA + c]
    for i in range(4):
        out[O_AL + i] = mem[MEM_ALPHA + i]
        out[O_AR + i] = mem[MEM_AR + i]
        out[O_BR + i] = mem[MEM_BR + i]
        out[O_LOAD + i] = mem[MEM_LOAD + i]
        out[O_DR + i] = mem[MEM_DRIVE + i]
        out[O_CONTACT + i] = mem[MEM_CONTACT + i]
    for k in range(8):
        out[O_PR + k] = mem[MEM_PRES + k]
    acc = wk[WK_ACC:WK_ACC + 6]
    for c in range(6):
        out[O_ACC + c] = acc[c]
        out[O_REJ + c] = mem[MEM_REJ + c]
    bits = 0
    for c in range(6):
        if acc[c] != 0.0:
            bits += 1 << c
    out[O_ACCBITS] = bits
    bits = 0
    for i in range(4):
        if mem[MEM_CONTACT + i] != 0.0:
            bits += 1 << i
    out[O_CONTACTBITS] = bits
    out[O_GATED] = mem[MEM_GATED]
    out[O_THRUST] = 1.0 if mem[MEM_DAGE] <= sp[SP_DMAXAGE] else 0.0
    ready = (mem[MEM_INIT] != 0.0 and mem[MEM_HAVE] != 0.0 and mem[MEM_HAVE + 1] != 0.0
             and mem[MEM_HAVE + 2] != 0.0 and mem[MEM_LEVEL] != 0.0)
    out[O_READY] = 1.0 if ready else 0.0
    out[O_DAGE] = mem[MEM_DAGE]
