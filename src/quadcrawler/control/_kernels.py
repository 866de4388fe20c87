"""Compiled (numba) kernels of one controller step: the QP built in place, the command finished.

One call of :func:`build_qp` does what :meth:`.reference_step.ReferenceController.step` does
before the solve (filters, stability margin, interlock, wanted rates, the
no-slip rows, the whole QP), into arrays the controller allocates once;
:func:`finish_qp` does what it does after (command held to its bounds,
sprocket rates, residual). The tests hold them to the plain NumPy step.

The no-slip rows (``leg_rows``, inlined here) live beside the engine kernels in
:mod:`quadcrawler._kernels`. numba's on-disk cache keys a function on its own file
only; an edit of a kernel in another file that these call (``_kernels``,
``_terrain_kernels``, ``_stability_kernels``) clears the cached kernels of all of them
(:func:`quadcrawler._jit_cache.ensure_fresh`, docs/performance.md).
"""

from __future__ import annotations

import math

from numba import njit

from .. import _terrain_kernels as _tk
from .._kernels import P_DIR, P_HI, P_LEN, P_LO, P_RAD, leg_rows
from .._stability_kernels import margins_kernel, roll_over_kernel, support_geometry

# -- the compiled step ----------------------------------------------------------------
#
# One call of :func:`build_qp` does what ReferenceController.step (reference_step.py) does before
# the solve (filters, stability margin, interlock, wanted rates, the no-slip rows, the
# whole QP), into arrays the controller allocates once; :func:`finish_qp` does what it does
# after (command held to its bounds, sprocket rates, residual). The arithmetic follows the
# reference's order of operations; min/max/clip keep NumPy's (NaN propagates) or Python's
# (NaN ignored) semantics where the reference used them.

# The machine is the shared packing ``P`` (4, NP) and ``mp`` (NM,) of quadcrawler._kernels;
# rows of the per-leg hydraulic parameter array ``lp`` (shape (LP_N, 4))
(LP_A, LP_C, LP_THETA0, LP_LMIN, LP_LMAX, LP_CAP, LP_ROD, LP_EXT, LP_RET, LP_N) = range(10)
# entries of the scalar parameter array ``sp``
(SP_KATT, SP_KH, SP_KWARP, SP_KCENTRE, SP_WS, SP_WA, SP_WH, SP_WV, SP_WC, SP_WREG,
 SP_SMARGIN, SP_KDAMP, SP_FF, SP_DA, SP_DV, SP_KFILT, SP_MAXWARP, SP_SLOW,
 SP_RELEASE, SP_THR, SP_PUMP, SP_COLTOL, SP_TIETOL, SP_BIG, SP_KYAW, SP_KYAWI, SP_WYAW,
 SP_YAWIMAX, SP_DYAW, SP_DT, SP_WFADE, SP_KWFILT, SP_AXLE, SP_ROLLBAND, SP_ROLLREL,
 SP_WLOW, SP_QUARTER, SP_WGAP, SP_WLIFT, SP_PMARGIN, SP_PPRESS, SP_PPOWER, SP_PFLOW,
 SP_VDROP, SP_PLAM, SP_N) = range(46)
# SP_WLOW .. SP_WLIFT: warp_kernel's low share, quarter weight (N), gap per quarter (m) and
# lift gap (m); SP_PMARGIN .. SP_PLAM: the circuit of pump_share_kernel (Pa, W, m^3/s)
# entries of the controller memory ``mem``
(MEM_INIT, MEM_STAGE, MEM_FILT, MEM_PREV, MEM_SPEED, MEM_LOCK, MEM_YAW, MEM_YAWI, MEM_GAPF,
 MEM_YAWF, MEM_N) = 0, 1, 4, 7, 11, 12, 13, 14, 15, 19, 20
N_OBJ = 17
"""Objective rows: 8 no-slip (y_C, z_C per leg), roll, pitch, height, speed, 4 stroke
centring, yaw rate."""
# rows of the bounds array ``lim`` (shape (4, 4))
LIM_LB_A, LIM_UB_A, LIM_LB_S, LIM_UB_S = 0, 1, 2, 3
NO_BOUND = 1e30  # DAQP's "no lower bound" (as qpsolvers passes it)

QP_PARTS = (
    ("R", (3, 3)), ("p0", (3,)), ("alpha", (4,)), ("e", (4,)), ("gaps", (4,)),
    ("frozen", (4,)), ("tparams", (4,)), ("mem", (MEM_N,)), ("A", (4, 3, 10)),
    ("M", (N_OBJ, 10)), ("r", (N_OBJ,)), ("ryz", (8,)), ("H", (10, 10)), ("f", (10,)),
    ("C", (16, 10)), ("bu", (26,)), ("bl", (26,)), ("lim", (4, 4)), ("s_b", (4, 3)),
    ("s_a", (4, 3)), ("normals", (4, 3)), ("csa", (2, 4)), ("verts", (16, 3)),
    ("acc", (3,)), ("zz", (10,)), ("out", (22,)), ("pump_rows", (16, 4)),
    ("pump_out", (16, 4)),
)
"""The parts of the controller's one buffer ``qb`` (name, shape; each C-contiguous, in this
order): :func:`build_qp`'s and :func:`finish_qp`'s arrays, so that a call passes a few arrays
(numba's dispatch of an array argument costs about 0.1 us; build_qp takes 29)."""


def _qp_offsets():
    off, k = {}, 0
    for name, shape in QP_PARTS:
        n = 1
        for d in shape:
            n *= d
        off[name] = (k, k + n)
        k += n
    return off, k


QP_OFF, QP_SIZE = _qp_offsets()
"""(start, stop) of each part of ``qb``, and its length."""
(_R0, _R1), (_P00, _P01), (_AL0, _AL1), (_E0, _E1), (_G0, _G1) = (
    QP_OFF["R"], QP_OFF["p0"], QP_OFF["alpha"], QP_OFF["e"], QP_OFF["gaps"])
(_FZ0, _FZ1), (_TP0, _TP1), (_MEM0, _MEM1), (_A0, _A1), (_M0, _M1) = (
    QP_OFF["frozen"], QP_OFF["tparams"], QP_OFF["mem"], QP_OFF["A"], QP_OFF["M"])
(_r0, _r1), (_RYZ0, _RYZ1), (_H0, _H1), (_F0, _F1), (_C0, _C1) = (
    QP_OFF["r"], QP_OFF["ryz"], QP_OFF["H"], QP_OFF["f"], QP_OFF["C"])
(_BU0, _BU1), (_BL0, _BL1), (_LIM0, _LIM1), (_SB0, _SB1), (_SA0, _SA1) = (
    QP_OFF["bu"], QP_OFF["bl"], QP_OFF["lim"], QP_OFF["s_b"], QP_OFF["s_a"])
(_N0, _N1), (_CSA0, _CSA1), (_V0, _V1), (_ACC0, _ACC1), (_ZZ0, _ZZ1) = (
    QP_OFF["normals"], QP_OFF["csa"], QP_OFF["verts"], QP_OFF["acc"], QP_OFF["zz"])
(_OUT0, _OUT1), (_PR0, _PR1), (_PO0, _PO1) = (
    QP_OFF["out"], QP_OFF["pump_rows"], QP_OFF["pump_out"])


@njit(cache=True, inline="always")
def _np_min(a, b):
    """``np.minimum`` of two floats (a NaN wins)."""
    return a if (a <= b or a != a) else b


@njit(cache=True, inline="always")
def _np_max(a, b):
    """``np.maximum`` of two floats (a NaN wins)."""
    return a if (a >= b or a != a) else b


@njit(cache=True, inline="always")
def _py_min(a, b):
    """Python's ``min(a, b)`` (b only when it compares smaller)."""
    return b if b < a else a


@njit(cache=True, inline="always")
def _py_max(a, b):
    """Python's ``max(a, b)``."""
    return b if b > a else a


@njit(cache=True, inline="always")
def _finite(x):
    for v in x.flat:
        if not math.isfinite(v):
            return False
    return True


@njit(cache=True)
def warp_kernel(loads, low_share, quarter, gap_per_quarter, out, lift_gap=0.0):
    """:func:`quadcrawler.control.ground_inputs.warp_gaps` into ``out`` (4,).

    The diagonal law (the warp share of the loads, legs 1 and 4 against 2 and 3,
    read as gaps at ``gap_per_quarter`` per quarter weight), plus, with
    ``low_share`` > 0 and ``lift_gap`` > 0, the one-sided law: a crawler below
    that share of a quarter reads ``(low - N) / quarter * lift_gap`` more.
    Non-finite loads read no gap."""
    w = 0.25 * (loads[0] - loads[1] - loads[2] + loads[3])
    if not math.isfinite(w):
        w = 0.0
    g = w / quarter * gap_per_quarter
    out[0], out[1], out[2], out[3] = -g, g, g, -g
    if low_share > 0.0 and lift_gap > 0.0:
        low = low_share * quarter
        for i in range(4):
            v = loads[i]
            deficit = low - v if v < low else 0.0
            if not math.isfinite(deficit):
                deficit = 0.0
            out[i] += deficit / quarter * lift_gap


@njit(cache=True)
def max_entry(a):
    """The largest entry of ``a`` (NaN if any is NaN; no allocation)."""
    m = -math.inf
    for v in a.flat:
        if v != v:
            return v
        if v > m:
            m = v
    return m


@njit(cache=True)
def all_finite3(a, b, c):
    """Whether every entry of the three arrays is finite (no allocation)."""
    return _finite(a) and _finite(b) and _finite(c)


@njit(cache=True)
def pump_share_kernel(sp, pressure):
    """:func:`quadcrawler.hydraulics.system.pump_share_at` the highest entry of ``pressure``
    (Pa), the circuit in ``sp`` (``SP_PMARGIN`` .. ``SP_PLAM``); 0 for a non-finite one."""
    p_load = max_entry(pressure)
    if not math.isfinite(p_load):
        return 0.0
    p_s = _py_min(p_load + sp[SP_PMARGIN], sp[SP_PPRESS])
    power = sp[SP_PPOWER] / (_py_max(p_s, 1.0) * sp[SP_PFLOW])
    dp = _py_min(_py_max(sp[SP_PPRESS] - p_load, 0.0), sp[SP_VDROP])
    dp_r, p_lam = sp[SP_VDROP], sp[SP_PLAM]
    cutoff = (dp / math.sqrt(dp + p_lam)) / (dp_r / math.sqrt(dp_r + p_lam))
    return _py_min(_py_min(1.0, power), cutoff)


@njit(cache=True)
def build_qp(R, p, alpha, e, gaps, roll_m, pitch_m, height_m, ref_roll, ref_pitch,
             ref_height, ref_speed, ref_roll_rate, ref_pitch_rate, ref_height_rate,
             ref_yaw_rate, yaw_m, stop, frozen, P, mp, lp, tkind, tparams, sp, mem, A, M, r,
             ryz, H, f, C, bu, bl, lim, s_b, s_a, normals, csa, verts, hull_idx, acc):
    """The step up to the solve. Returns (static margin (m), event: 0, 1 stop, 2 release,
    roll-over margin (rad), cause: 1 static margin, 2 crawler roll-over, 3 both).

    ``R``, ``gaps`` and ``sp[SP_PUMP]`` as :func:`prepare_qp` leaves them, ``tparams`` as
    :func:`quadcrawler.terrain.plane_params` does.

    The static margin is on the axle support (``sp[SP_AXLE]`` 1) or the patch polygon
    (0); with the axle support the interlock also acts while a crawler is within
    ``sp[SP_ROLLBAND]`` (rad) of rolling over its own patch edge (released
    ``sp[SP_ROLLREL]`` further off).

    ``s_b, s_a, normals`` (4, 3), ``csa`` (2, 4), ``verts`` (16, 3), ``hull_idx`` (16,)
    and ``acc`` (3,) are work arrays the controller allocates once.
    """
    # -- filters (critically damped, two first-order stages)
    if mem[MEM_INIT] == 0.0:
        mem[MEM_INIT] = 1.0
        mem[MEM_STAGE] = roll_m
        mem[MEM_STAGE + 1] = pitch_m
        mem[MEM_STAGE + 2] = height_m
        mem[MEM_FILT] = roll_m
        mem[MEM_FILT + 1] = pitch_m
        mem[MEM_FILT + 2] = height_m
        for i in range(4):
            mem[MEM_GAPF + i] = gaps[i]
        mem[MEM_YAWF] = yaw_m
    else:
        k = sp[SP_KFILT]
        mem[MEM_STAGE] += k * (roll_m - mem[MEM_STAGE])
        mem[MEM_STAGE + 1] += k * (pitch_m - mem[MEM_STAGE + 1])
        mem[MEM_STAGE + 2] += k * (height_m - mem[MEM_STAGE + 2])
        for c in range(3):
            mem[MEM_FILT + c] += k * (mem[MEM_STAGE + c] - mem[MEM_FILT + c])
        # the warp gaps (from pressures, at warp_filter_hz) and the gyro's yaw rate: one
        # first-order stage each
        kw = sp[SP_KWFILT]
        for i in range(4):
            mem[MEM_GAPF + i] += kw * (gaps[i] - mem[MEM_GAPF + i])
        mem[MEM_YAWF] += k * (yaw_m - mem[MEM_YAWF])
    f_roll, f_pitch, f_height = mem[MEM_FILT], mem[MEM_FILT + 1], mem[MEM_FILT + 2]
    yaw_m = mem[MEM_YAWF]

    # -- sprocket centres, heading, support planes
    ca = csa[0]
    sa = csa[1]
    for i in range(4):
        ca[i] = math.cos(alpha[i])
        sa[i] = math.sin(alpha[i])
    support_geometry(P, alpha, e, p, R, tkind, tparams, s_b, s_a, normals)

    # -- stability: margin scaling of the speed, and the interlock
    acc[:] = 0.0
    axle = 1 if sp[SP_AXLE] != 0.0 else 0
    margin = margins_kernel(p, R, s_b, s_a, normals, P, mp, acc, sp[SP_COLTOL], sp[SP_TIETOL],
                            axle, verts, hull_idx)[0]
    roll_margin = roll_over_kernel(R, normals, P)
    thr = sp[SP_THR]
    rband = sp[SP_ROLLBAND] if axle != 0 else -math.inf
    event = 0
    low_margin = margin < thr
    low_roll = roll_margin < rband
    cause = (1 if low_margin else 0) + (2 if low_roll else 0)
    if mem[MEM_LOCK] == 0.0 and (low_margin or low_roll):
        mem[MEM_LOCK] = 1.0
        event = 1
    elif (mem[MEM_LOCK] != 0.0 and margin >= thr + sp[SP_RELEASE]
          and roll_margin >= rband + sp[SP_ROLLREL]):
        mem[MEM_LOCK] = 0.0
        event = 2
    if mem[MEM_LOCK] != 0.0 or stop:
        speed_ref, roll_ref, pitch_ref, roll_ff, pitch_ff = 0.0, 0.0, 0.0, 0.0, 0.0
        yaw_ref = 0.0
    else:
        band = sp[SP_SLOW]
        scale = 1.0 if band <= 0 else _py_min(1.0, _py_max(0.0, (margin - thr) / band))
        speed_ref = ref_speed * scale
        yaw_ref = ref_yaw_rate * scale
        roll_ref, pitch_ref = ref_roll, ref_pitch
        roll_ff, pitch_ff = ref_roll_rate, ref_pitch_rate
    dv = sp[SP_DV]
    speed = mem[MEM_SPEED]
    speed = _np_min(_np_max(speed_ref, speed - dv), speed + dv)
    mem[MEM_SPEED] = speed
    # -- yaw rate: the slewed operator's rate, a PI on the measured (gyro) yaw rate
    dyaw = sp[SP_DYAW]
    yaw = mem[MEM_YAW]
    yaw = _np_min(_np_max(yaw_ref, yaw - dyaw), yaw + dyaw)
    mem[MEM_YAW] = yaw
    yaw_err = yaw - yaw_m
    imax = sp[SP_YAWIMAX]
    yaw_i = mem[MEM_YAWI] + sp[SP_KYAWI] * yaw_err * sp[SP_DT]
    yaw_i = _np_min(_np_max(yaw_i, -imax), imax)
    mem[MEM_YAWI] = yaw_i
    # the loop's correction is bounded as its integral is: a gyro spike (in range, so not
    # refused by the guard) cannot ask the tracks for more than that much turn
    corr = _np_min(_np_max(sp[SP_KYAW] * yaw_err + yaw_i, -imax), imax)
    yaw_target = yaw + corr

    # -- wanted rates
    k_att = sp[SP_KATT]
    roll_rate = roll_ff - k_att * (f_roll - roll_ref)
    pitch_rate = pitch_ff - k_att * (f_pitch - pitch_ref)
    height_rate = ref_height_rate - sp[SP_KH] * (f_height - ref_height)

    # -- no-slip rows (as quadcrawler._kernels.rows_kernel)
    A[:] = 0.0
    for i in range(4):
        leg_rows(A, i, R, s_b[i, 0], s_b[i, 1], s_b[i, 2], normals[i, 0], normals[i, 1],
                 normals[i, 2], -P[i, P_DIR] * P[i, P_LEN] * sa[i], -P[i, P_LEN] * ca[i])

    # -- attitude and height rows
    pitch = -math.asin(_py_max(-1.0, _py_min(1.0, R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    sr, cr = math.sin(roll), math.cos(roll)
    tp = math.tan(pitch)
    _, n0x, n0y, n0z = _tk.height_normal(tkind, tparams, p[0], p[1])
    vx, vy = -(-n0x / n0z), -(-n0y / n0z)
    cp = _py_max(math.cos(pitch), 1e-6)
    wz_target = yaw_target * cp / _py_max(cr, 1e-6)  # w_z of that yaw rate (w_y = 0)
    # the warp feedback fades out as the tracks skid-steer (their thrust loads the hips)
    fade = _py_max(0.0, 1.0 - abs(wz_target) * sp[SP_WFADE])
    gf = mem[MEM_GAPF:MEM_GAPF + 4]
    gmean = ((gf[0] + gf[1]) + gf[2]) + gf[3]
    gmean = gmean / 4.0
    mw = sp[SP_MAXWARP]

    # -- cylinders: lengths, dL/dalpha, bounds (Controller.alpha_rate_bounds), pump rows
    ws, wa, wh, wv, wc = sp[SP_WS], sp[SP_WA], sp[SP_WH], sp[SP_WV], sp[SP_WC]
    M[:] = 0.0
    for i in range(4):
        for j in range(2):
            for c in range(10):
                M[2 * i + j, c] = ws * A[i, 1 + j, c]
        ryz[2 * i] = A[i, 1, 5] * wz_target  # the lateral slip of a skid-steer turn
        ryz[2 * i + 1] = fade * _np_min(_np_max(-sp[SP_KWARP] * (gf[i] - gmean), -mw), mw)
    for c in range(8):
        r[c] = ws * ryz[c]
    M[8, 3], M[8, 4], M[8, 5] = wa * 1.0, wa * (sr * tp), wa * (cr * tp)
    M[9, 3], M[9, 4], M[9, 5] = wa * 0.0, wa * cr, wa * -sr
    r[8] = wa * roll_rate
    r[9] = wa * pitch_rate
    for c in range(3):
        M[10, c] = wh * (vx * R[0, c] + vy * R[1, c] + 1.0 * R[2, c])
    r[10] = wh * height_rate
    M[11, 0] = wv
    r[11] = wv * speed
    wyw = sp[SP_WYAW]
    M[16, 4], M[16, 5] = wyw * (sr / cp), wyw * (cr / cp)  # ZYX yaw rate from w_b
    r[16] = wyw * yaw_target
    ff, kd, smar = sp[SP_FF], sp[SP_KDAMP], sp[SP_SMARGIN]
    da = sp[SP_DA]
    big = sp[SP_BIG]
    wck = wc * sp[SP_KCENTRE]
    for i in range(4):
        a, c_ = lp[LP_A, i], lp[LP_C, i]
        th = lp[LP_THETA0, i] + alpha[i]
        length = math.sqrt(a * a + c_ * c_ - 2.0 * a * c_ * math.cos(th))
        g = a * c_ * math.sin(th) / length
        lmin, lmax = lp[LP_LMIN, i], lp[LP_LMAX, i]
        M[12 + i, 6 + i] = wc * g
        r[12 + i] = wck * (0.5 * (lmin + lmax) - length)
        ub = ff * lp[LP_EXT, i] / g
        lb = -ff * lp[LP_RET, i] / g
        room_ext = (lmax - smar) - length
        room_ret = length - (lmin + smar)
        ub = _np_min(ub, _np_max(0.0, kd * room_ext) / g)
        lb = _np_max(lb, -_np_max(0.0, kd * room_ret) / g)
        margin_a = smar / g
        ub = _np_min(ub, _np_max(0.0, kd * (P[i, P_HI] - margin_a - alpha[i])))
        lb = _np_max(lb, -_np_max(0.0, kd * (alpha[i] - P[i, P_LO] - margin_a)))
        if frozen[i] != 0.0:
            lb, ub = 0.0, 0.0
        prev = mem[MEM_PREV + i]
        lb_s = _np_min(_np_max(lb, prev - da), ub)
        ub_s = _np_max(_np_min(ub, prev + da), lb)
        lim[LIM_LB_A, i], lim[LIM_UB_A, i] = lb, ub
        lim[LIM_LB_S, i], lim[LIM_UB_S, i] = lb_s, ub_s
        bl[6 + i], bu[6 + i] = lb_s, ub_s
        ext = lp[LP_CAP, i] * g
        ret = -lp[LP_ROD, i] * g
        for kk in range(16):
            C[kk, 6 + i] = ext if (kk >> i) & 1 == 1 else ret
    for c in range(6):
        bl[c], bu[c] = -big, big
    for kk in range(16):
        bl[10 + kk], bu[10 + kk] = -NO_BOUND, sp[SP_PUMP]

    # -- cost: H = M^T M + w_reg I, f = -M^T r
    nrow = M.shape[0]
    for a_ in range(10):
        acc_f = 0.0
        for kk in range(nrow):
            acc_f += M[kk, a_] * r[kk]
        f[a_] = -acc_f
        for b_ in range(a_, 10):
            acc_h = 0.0
            for kk in range(nrow):
                acc_h += M[kk, a_] * M[kk, b_]
            H[a_, b_] = acc_h
            H[b_, a_] = acc_h
        H[a_, a_] += sp[SP_WREG]
    return margin, event, roll_margin, cause


@njit(cache=True)
def prepare_qp(R, gaps, roll, pitch, loads, pressure, sp):
    """The estimate's part of the step before :func:`build_qp`: ``R`` = R_y(pitch) R_x(roll),
    ``gaps`` the warp gaps (:func:`warp_kernel` of ``loads``) and ``sp[SP_PUMP]`` the pump's
    share at the highest of ``pressure`` (:func:`pump_share_kernel`, returned). (The support
    plane's parameters stay with :func:`quadcrawler.terrain.plane_params`: numba's
    ``math.hypot`` is libm's, a last bit off CPython's now and then.)"""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp_ = math.cos(pitch), math.sin(pitch)
    R[0, 0], R[0, 1], R[0, 2] = cp, sp_ * sr, sp_ * cr
    R[1, 0], R[1, 1], R[1, 2] = 0.0, cr, -sr
    R[2, 0], R[2, 1], R[2, 2] = -sp_, cp * sr, cp * cr
    warp_kernel(loads, sp[SP_WLOW], sp[SP_QUARTER], sp[SP_WGAP], gaps, sp[SP_WLIFT])
    share = pump_share_kernel(sp, pressure)
    sp[SP_PUMP] = share
    return share


@njit(cache=True)
def finish_qp(z, found, relaxed, lim, A, ryz, P, mem, out, pump_rows, C, zz, pump_scale=1.0,
              pump_out=None):
    """The step after the solve: fills ``out`` = [alpha_rate, sprocket_rate, twist, lower,
    upper] (22), ``pump_rows`` (16, 4) and, given, ``pump_out`` = ``pump_rows * pump_scale``;
    returns the slip residual, or -1 when an entry of ``out`` is not finite (``pump_out``
    then left as it was). ``zz`` (10,): work."""
    lo = LIM_LB_A if relaxed else LIM_LB_S
    hi = LIM_UB_A if relaxed else LIM_UB_S
    for c in range(6):
        zz[c] = z[c] if found else 0.0
    for i in range(4):
        v = z[6 + i] if found else 0.0
        v = _np_min(_np_max(v, lim[lo, i]), lim[hi, i])
        zz[6 + i] = v
        out[i] = v
        mem[MEM_PREV + i] = v
        out[14 + i] = lim[lo, i]
        out[18 + i] = lim[hi, i]
    for c in range(6):
        out[8 + c] = zz[c]
    ss = 0.0
    for i in range(4):
        acc = 0.0
        for c in range(10):
            acc += A[i, 0, c] * zz[c]
        out[4 + i] = acc / P[i, P_RAD]
        for j in range(2):
            acc = 0.0
            for c in range(10):
                acc += A[i, 1 + j, c] * zz[c]
            d = acc - ryz[2 * i + j]
            ss += d * d
    for kk in range(16):
        for i in range(4):
            pump_rows[kk, i] = C[kk, 6 + i]
    for v in out:
        if not math.isfinite(v):
            return -1.0
    if pump_out is not None:
        for kk in range(16):
            for i in range(4):
                pump_out[kk, i] = pump_rows[kk, i] * pump_scale
    return math.sqrt(ss)


@njit(cache=True)
def step_qp(qb, hull_idx, P, mp, lp, sp, tkind, est_alpha, loads, pressure, roll_m, pitch_m,
            height_m, ref_roll, ref_pitch, ref_height, ref_speed, ref_roll_rate,
            ref_pitch_rate, ref_height_rate, ref_yaw_rate, yaw_m, stop):
    """:func:`prepare_qp` and :func:`build_qp` on the parts of the one buffer ``qb``
    (:data:`QP_PARTS`; ``tparams`` set before, the estimate's hip angles ``est_alpha``
    copied into ``alpha``): one call of a few arrays. Returns build_qp's four values and
    the pump's share."""
    R = qb[_R0:_R1].reshape((3, 3))
    alpha = qb[_AL0:_AL1]
    for i in range(4):
        alpha[i] = est_alpha[i]
    gaps = qb[_G0:_G1]
    share = prepare_qp(R, gaps, roll_m, pitch_m, loads, pressure, sp)
    margin, event, roll_margin, cause = build_qp(
        R, qb[_P00:_P01], alpha, qb[_E0:_E1], gaps, roll_m, pitch_m, height_m,
        ref_roll, ref_pitch, ref_height, ref_speed, ref_roll_rate, ref_pitch_rate,
        ref_height_rate, ref_yaw_rate, yaw_m, stop, qb[_FZ0:_FZ1], P, mp, lp, tkind,
        qb[_TP0:_TP1], sp, qb[_MEM0:_MEM1], qb[_A0:_A1].reshape((4, 3, 10)),
        qb[_M0:_M1].reshape((N_OBJ, 10)), qb[_r0:_r1], qb[_RYZ0:_RYZ1],
        qb[_H0:_H1].reshape((10, 10)), qb[_F0:_F1], qb[_C0:_C1].reshape((16, 10)),
        qb[_BU0:_BU1], qb[_BL0:_BL1], qb[_LIM0:_LIM1].reshape((4, 4)),
        qb[_SB0:_SB1].reshape((4, 3)), qb[_SA0:_SA1].reshape((4, 3)),
        qb[_N0:_N1].reshape((4, 3)), qb[_CSA0:_CSA1].reshape((2, 4)),
        qb[_V0:_V1].reshape((16, 3)), hull_idx, qb[_ACC0:_ACC1])
    return margin, event, roll_margin, cause, share


@njit(cache=True)
def finish_step(qb, z, relaxed, P, pump_scale):
    """:func:`finish_qp` on the parts of ``qb`` (``pump_out`` filled)."""
    return finish_qp(z, True, relaxed, qb[_LIM0:_LIM1].reshape((4, 4)),
                     qb[_A0:_A1].reshape((4, 3, 10)), qb[_RYZ0:_RYZ1], P, qb[_MEM0:_MEM1],
                     qb[_OUT0:_OUT1], qb[_PR0:_PR1].reshape((16, 4)),
                     qb[_C0:_C1].reshape((16, 10)), qb[_ZZ0:_ZZ1], pump_scale,
                     qb[_PO0:_PO1].reshape((16, 4)))
