"""The fit: each parameter of the machine file from the segment of the log that excites it.

Segments are found from the logged commands (the plan's pattern, :mod:`.plan`): rest
windows (every valve closed and the drives at rest for at least ``REST_MIN_S``), the
step segment of each leg (only that leg's spool open), the drive (sprocket commands
not zero), the held-out segment (several legs open at unequal openings).

- **Valve, per leg** (:func:`fit_valve`): the strokes of the leg's extending steps
  against the package's valve model on the logged spool commands -- the bus mapping
  (:func:`~quadcrawler.hardware.actuators.flow_from_spool`'s deadband and flow),
  the inverse valve (:func:`~quadcrawler.hydraulics.pressure.spool_command`: the
  overlap jumped, the flow-gain curve inverted, half the hysteresis added), the dead
  time, the spool's hysteresis, first-order lag and rate limit, the metering edge's
  opening (:func:`~quadcrawler.hydraulics.pressure.spool_opening`) at the valve's
  compensated flow, the piston speed over the cap or rod area: four parameters
  (``spool_deadband``, ``valve_dead_time``, ``valve_time_constant``,
  ``max_flow_lpm``) by ``scipy.optimize.least_squares`` within bounds.
- **Mass properties** (:func:`fit_statics`): the cylinder forces ``p_cap A_cap -
  p_rod A_rod`` of every rest window against
  :func:`~quadcrawler.hydraulics.statics.static_loads` at the logged hip angles:
  the platform mass and the payload's ``x``, ``y`` (its mass as the machine file
  gives it: weighed; level statics cannot separate it from the platform's, nor see
  its height).
- **IMU** (:func:`fit_imu`): gyro and accelerometer means over the stand-still window
  (the machine level: the accelerometer's expected ``(0, 0, g)``).
- **Track speed gain** (:func:`fit_sprocket`): ground distance against sprocket angle
  over the drive, where a ground-speed reference (a truth CSV) is given; else not
  identifiable.

Standard errors: ``sqrt(diag((J^T J)^-1) s^2)`` with ``s^2`` the residual variance;
a pair of parameters correlated beyond ``CORRELATION_LIMIT`` is reported
unidentifiable (both keep their start values).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..constants import GRAVITY
from ..errors import InputError
from .log import MachineCycles

__all__ = [
    "CORRELATION_LIMIT",
    "REST_MIN_S",
    "FitParameter",
    "Segments",
    "check_machine_matches",
    "find_segments",
    "fit_imu",
    "fit_sprocket",
    "fit_statics",
    "fit_valve",
    "leg_stroke_model",
]

CORRELATION_LIMIT = 0.95
REST_MIN_S = 0.6
"""Shortest rest window, s (valves closed, drives at rest)."""
REST_TAIL_S = 0.3
"""The end of each rest window averaged for the statics, s (the oil settled)."""
LPM = 1e-3 / 60.0


@dataclass
class FitParameter:
    """One fitted (or skipped) parameter: where it goes, its start, value and error."""

    name: str
    table: str
    key: str
    start: float
    value: float | None
    std_error: float | None
    lower: float | None
    upper: float | None
    segment: str
    unit: str = ""
    bound_hit: bool = False
    identifiable: bool = True
    note: str = ""
    scale: float = 1.0
    """Machine-file value = ``value * scale`` (e.g. a fraction written as is, m^3/s as L/min)."""

    def as_dict(self) -> dict:
        return {"table": self.table, "key": self.key, "start": self.start, "fitted": self.value,
                "std_error": self.std_error, "bounds": [self.lower, self.upper],
                "bound_hit": self.bound_hit, "identifiable": self.identifiable,
                "segment": self.segment, "unit": self.unit, "note": self.note}


@dataclass
class Segments:
    """Cycle ranges of the log's segments (``[k0, k1)``)."""

    rest: list[tuple[int, int]] = field(default_factory=list)
    steps: dict[int, tuple[int, int]] = field(default_factory=dict)
    drive: tuple[int, int] | None = None
    held_out: tuple[int, int] | None = None
    stand_still: tuple[int, int] | None = None


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    m = np.concatenate([[False], mask, [False]]).astype(int)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def find_segments(c: MachineCycles) -> Segments:
    """The segments of a log, from its commands (see the module docstring)."""
    P = c.period
    spool_on = np.abs(c.spool) > 1e-6
    drive_on = np.any(np.abs(c.drive) > 1e-6, axis=1)
    rest = ~spool_on.any(axis=1) & ~drive_on & ~c.safe
    seg = Segments()
    seg.rest = [(a, b) for a, b in _runs(rest) if (b - a) * P >= REST_MIN_S]
    first_still = [(a, b) for a, b in seg.rest if (b - a) * P >= 2.0]
    if first_still:
        a, b = first_still[0]
        seg.stand_still = (a + int(0.5 / P), b)
    n_on = spool_on.sum(axis=1)
    for i in range(4):
        only = spool_on[:, i] & (n_on == 1)
        if only.any():
            k = np.flatnonzero(only)
            seg.steps[i] = (int(k[0]), min(int(k[-1]) + int(0.5 / P), c.n))
    unequal = (n_on >= 2) & (np.ptp(np.where(spool_on, c.spool, np.nan), axis=1,
                                      ) > 1e-6 if False else (n_on >= 2))
    if unequal.any():
        vals = c.spool
        diff = (n_on >= 2) & (np.max(vals, axis=1) - np.min(vals, axis=1) > 1e-6) & ~(
            np.all(spool_on, axis=1) & (np.ptp(vals, axis=1) < 1e-6))
        if diff.any():
            k = np.flatnonzero(diff)
            seg.held_out = (int(k[0]), min(int(k[-1]) + int(0.5 / P), c.n))
    if drive_on.any():
        k = np.flatnonzero(drive_on)
        seg.drive = (int(k[0]), int(k[-1]) + 1)
    return seg


def _stat_errors(res, n_params: int) -> tuple[np.ndarray, np.ndarray]:
    """Standard errors and the correlation matrix from a least_squares result."""
    J = res.jac
    r = res.fun
    dof = max(r.size - n_params, 1)
    s2 = float(r @ r) / dof
    try:
        cov = np.linalg.pinv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        cov = np.full((n_params, n_params), np.nan)
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    return se, corr


# -- the valve --------------------------------------------------------------------

VALVE_SUBSTEPS = 5
"""Substeps of the valve model per cycle (2 ms at 100 Hz, the kinematic engine's step)."""


def leg_stroke_model(theta: np.ndarray, spool_pct: np.ndarray, stroke0: float, period: float,
                     const: dict, p_load: float = 0.0) -> np.ndarray:
    """The stroke of one leg at each cycle's end under the logged spool commands.

    Parameters
    ----------
    theta : (deadband fraction, dead time s, time constant s, max flow m^3/s)
    spool_pct : ndarray, shape (n,), %
        The command applied in each cycle.
    stroke0 : float, m
        The stroke at the start of the first cycle.
    p_load : float, Pa
        The cap pressure the leg holds (an extension's meter-in works against it: the
        load-sensing pump rises from its standby margin to it with its pressure lag,
        and its displacement follows the demand with the swash lag).
    const : dict
        ``cap_area``, ``rod_area`` (m^2), ``exponent``, ``hysteresis``, ``rate``
        (strokes/s), ``lowering_share`` (a retracting valve's compensated flow over
        its ``max_flow``).
    """
    d, td, tau, qmax = (float(x) for x in theta)
    u = np.clip(np.asarray(spool_pct, dtype=float) / 100.0, -1.0, 1.0)
    # the bus mapping: flow past the deadband, linear in the opening
    qw = np.sign(u) * qmax * np.maximum(np.abs(u) - d, 0.0) / (1.0 - d)
    # the inverse valve of the plant's cylinders (spool_command, compensated)
    n_exp, hy = const["exponent"], const["hysteresis"]
    qref = np.where(qw >= 0.0, qmax, qmax * const["lowering_share"])
    share = np.clip(np.abs(qw) / qref, 0.0, 1.0)
    x = np.where(np.abs(qw) > 1e-4 * qmax,
                 np.sign(qw) * np.minimum(d + (1.0 - d) * share ** (1.0 / n_exp) + 0.5 * hy,
                                          1.0), 0.0)
    # hysteresis (backlash) on the command
    y = np.empty_like(x)
    prev = 0.0
    half = 0.5 * hy
    for k, xk in enumerate(x.tolist()):
        prev = min(max(prev, xk - half), xk + half)
        y[k] = prev
    # the dead time: each substep's mean delayed command (continuous in td)
    m = VALVE_SUBSTEPS
    h = period / m
    n = y.size
    cum = np.concatenate([[0.0], np.cumsum(y) * period])
    grid = np.arange(n + 1) * period
    ts = np.arange(n * m + 1) * h - td
    C = np.interp(ts, grid, cum, left=0.0, right=cum[-1])
    cmd = np.diff(C) / h
    # first-order lag with the spool's rate limit; the pump's pressure and displacement lags
    a = 1.0 - math.exp(-h / max(tau, 1e-6))
    lim = const["rate"] * h
    margin, dpc, plam = const["margin"], const["dpc"], const["plam"]
    a_ps = 1.0 - math.exp(-h / const["tau_ps"]) if const["tau_ps"] > 0.0 else 1.0
    a_sw = 1.0 - math.exp(-h / const["tau_sw"])
    qpump = const["pump_flow"]
    f_rated = dpc / math.sqrt(dpc + plam)
    lshare = const["lowering_share"]
    s = 0.0
    ps = margin
    eps = 0.0
    v = np.empty(cmd.size)
    for j, cj in enumerate(cmd.tolist()):
        mv = a * (cj - s)
        s += lim if mv > lim else (-lim if mv < -lim else mv)
        mag = min(abs(s), 1.0)
        op = ((mag - d) / (1.0 - d)) ** n_exp if mag > d else 0.0
        if s > 0.0:
            ps += a_ps * (min(p_load + margin, const["pmax"]) - ps) if op > 0.0 else \
                a_ps * (margin - ps)
            dp = min(max(ps - p_load, 0.0), dpc)
            qd = qmax * op * (dp / math.sqrt(dp + plam)) / f_rated
        else:
            ps += a_ps * (margin - ps)
            qd = qmax * lshare * op
        q = min(qd, eps * qpump) if qd > eps * qpump else qd
        eps += a_sw * (min(qd / qpump, 1.0) - eps)
        v[j] = q / const["cap_area"] if s >= 0.0 else -q / const["rod_area"]
    stroke = stroke0 + np.cumsum(v) * h
    return stroke[m - 1::m]


def valve_constants(machine, leg: int) -> dict:
    """The fixed constants of :func:`leg_stroke_model` from the machine file."""
    from ..hydraulics.pressure import lowering_flow
    from ..machine import machine_hydraulics

    hyd = machine_hydraulics(machine)
    c = hyd.circuit
    return {"cap_area": float(np.atleast_1d(hyd.cap_area)[leg]) if np.ndim(hyd.cap_area)
            else float(hyd.cap_area),
            "rod_area": float(np.atleast_1d(hyd.rod_area)[leg]) if np.ndim(hyd.rod_area)
            else float(hyd.rod_area),
            "exponent": float(c.flow_gain_exponent), "hysteresis": float(c.spool_hysteresis),
            "rate": float(c.spool_rate),
            "lowering_share": float(lowering_flow(hyd)[leg] / hyd.max_flow[leg]),
            "max_flow": float(hyd.max_flow[leg]), "deadband": float(c.spool_deadband),
            "dead_time": float(hyd.valve_dead_time),
            "time_constant": float(hyd.valve_time_constant),
            "margin": float(c.pump_margin), "dpc": float(c.valve_pressure_drop),
            "plam": float(c.laminar_pressure), "pmax": float(c.pump_pressure),
            "tau_ps": float(c.pump_pressure_time_constant),
            "tau_sw": float(c.swash_time_constant), "pump_flow": float(hyd.pump_flow)}


def fit_valve(c: MachineCycles, leg: int, k0: int, k1: int, machine) -> dict:
    """Fit one leg's valve on cycles ``[k0, k1)`` (its step segment).

    Returns
    -------
    dict
        ``theta`` (fitted), ``start``, ``std_error``, ``corr``, ``names``, ``bounds``,
        ``rms_m`` (residual), ``model`` (the fitted strokes), ``measured``, ``start_model``.
    """
    from scipy.optimize import least_squares

    const = valve_constants(machine, leg)
    names = ("spool_deadband", "valve_dead_time", "valve_time_constant", "max_flow")
    start = np.array([const["deadband"], const["dead_time"], const["time_constant"],
                      const["max_flow"]])
    lo = np.array([0.0, 0.0, 0.005, 0.2 * start[3]])
    hi = np.array([0.45, 0.25, 0.5, 5.0 * start[3]])
    x0 = np.clip(start, lo + 1e-9, hi - 1e-9)
    if np.isnan(c.stroke[k0:k1, leg]).any() or k1 - k0 < 20:
        raise InputError("the step segment lacks stroke feedback", key=f"leg {leg + 1}")
    P = c.period
    windows = extension_windows(c.spool[:, leg], k0, k1)
    if not windows:
        raise InputError("the step segment holds no extending step", key=f"leg {leg + 1}")
    meas = np.concatenate([c.stroke[a:b, leg] for a, b in windows])

    def simulate(th):
        return np.concatenate([leg_stroke_model(th, c.spool[a:b, leg],
                                                float(c.stroke[a - 1, leg]), P, const,
                                                _finite(c.p_cap[a - 1, leg]))
                               for a, b in windows])

    def resid(th):
        return simulate(th) - meas

    scale = np.array([0.01, 0.005, 0.01, 0.1 * start[3]])
    res = least_squares(resid, x0, bounds=(lo, hi), x_scale=scale, diff_step=1e-3,
                        method="trf", max_nfev=200)
    se, corr = _stat_errors(res, 4)
    hit = (np.abs(res.x - lo) < 1e-6 * np.maximum(1.0, np.abs(lo))) | (
        np.abs(res.x - hi) < 1e-6 * np.maximum(1.0, np.abs(hi)))
    return {"names": names, "theta": res.x, "start": start, "std_error": se, "corr": corr,
            "bounds": (lo, hi), "bound_hit": hit, "rms_m": float(np.sqrt(np.mean(res.fun ** 2))),
            "model": simulate(res.x), "start_model": simulate(x0), "measured": meas,
            "windows": windows, "k0": k0, "k1": k1}


def _finite(x: float) -> float:
    return float(x) if math.isfinite(float(x)) else 0.0


def extension_windows(spool: np.ndarray, k0: int, k1: int) -> list[tuple[int, int]]:
    """The extending steps of ``[k0, k1)``: from each positive command's first cycle to
    the next negative command (or ``k1``). Retraction lowers the leg through the
    counterbalance valve (its pilot and opening lag), which this valve model does not
    hold, so only extensions are fitted."""
    out = []
    k = max(k0, 1)
    while k < k1:
        if spool[k] > 0.0 and spool[k - 1] <= 0.0:
            e = k
            while e < k1 and spool[e] >= 0.0:
                e += 1
            out.append((k, e))
            k = e
        else:
            k += 1
    return out


# -- statics ----------------------------------------------------------------------

def rest_samples(c: MachineCycles, seg: Segments) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per rest window (its last ``REST_TAIL_S``): mean hip angles and chamber pressures."""
    P = c.period
    tail = max(1, int(REST_TAIL_S / P))
    al, pa, pb = [], [], []
    for a, b in seg.rest:
        sl = slice(max(a, b - tail), b)
        x = np.hstack([c.alpha[sl], c.p_cap[sl], c.p_rod[sl]])
        if np.isnan(x).any():
            continue
        al.append(c.alpha[sl].mean(0))
        pa.append(c.p_cap[sl].mean(0))
        pb.append(c.p_rod[sl].mean(0))
    return np.array(al).reshape(-1, 4), np.array(pa).reshape(-1, 4), np.array(pb).reshape(-1, 4)


def fit_statics(c: MachineCycles, seg: Segments, raw: dict, file: Path) -> dict:
    """Platform mass and payload x, y from the rest windows' cylinder forces."""
    from scipy.optimize import least_squares

    from ..hydraulics.statics import static_loads
    from ..machine import machine_from_dict, machine_hydraulics

    alpha, pa, pb = rest_samples(c, seg)
    if alpha.shape[0] < 2:
        raise InputError("fewer than two rest windows with hip angles and pressures", file=file)
    base = machine_from_dict(raw, file=file)
    hyd = machine_hydraulics(base)
    force = pa * hyd.cap_area - pb * hyd.rod_area
    payload_mass = float(base.payload_mass)
    with_payload = payload_mass > 0.0
    names = ("platform_mass", "payload_x", "payload_y") if with_payload else ("platform_mass",)
    start = np.array([base.platform_mass, *base.payload_position_b[:2]]) if with_payload else \
        np.array([base.platform_mass])

    def machine_at(th):
        data = _deep_copy(raw)
        data.setdefault("platform", {})["mass"] = float(th[0])
        if with_payload:
            pos = list(base.payload_position_b)
            pos[0], pos[1] = float(th[1]), float(th[2])
            data.setdefault("payload", {})["position"] = pos
        return machine_from_dict(data, file=file)

    def resid(th):
        m = machine_at(th)
        out = [static_loads(m, a, None, hyd).cylinder_force for a in alpha]
        return (np.array(out) - force).ravel() / 1e3

    lo = np.array([0.2 * start[0]] + ([-3.0, -3.0] if with_payload else []))
    hi = np.array([5.0 * start[0]] + ([3.0, 3.0] if with_payload else []))
    res = least_squares(resid, start, bounds=(lo, hi), x_scale=np.array(
        [0.05 * start[0]] + ([0.1, 0.1] if with_payload else [])), method="trf")
    se, corr = _stat_errors(res, start.size)
    hit = (np.abs(res.x - lo) < 1e-9) | (np.abs(res.x - hi) < 1e-9)
    return {"names": names, "theta": res.x, "start": start, "std_error": se, "corr": corr,
            "bounds": (lo, hi), "bound_hit": hit, "windows": int(alpha.shape[0]),
            "rms_N": 1e3 * float(np.sqrt(np.mean(res.fun ** 2))),
            "payload_mass": payload_mass}


def _deep_copy(d):
    if isinstance(d, dict):
        return {k: _deep_copy(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_deep_copy(v) for v in d]
    return d


# -- IMU, sprocket ------------------------------------------------------------------

def fit_imu(c: MachineCycles, seg: Segments) -> dict | None:
    """Gyro and accelerometer biases over the stand-still window (None without one)."""
    if seg.stand_still is None:
        return None
    a, b = seg.stand_still
    g = c.gyro[a:b]
    f = c.accel[a:b]
    if np.isnan(g).any() or np.isnan(f).any() or b - a < 10:
        return None
    n = b - a
    return {"gyro_bias": g.mean(0), "gyro_se": g.std(0, ddof=1) / math.sqrt(n),
            "accel_bias": f.mean(0) - np.array([0.0, 0.0, GRAVITY]),
            "accel_se": f.std(0, ddof=1) / math.sqrt(n), "samples": n,
            "window_s": [float(c.t[a]), float(c.t[b - 1])]}


def read_truth(path: str | Path) -> np.ndarray:
    """A ground-truth CSV (``t,x,y,...`` with a header): columns t, x, y."""
    file = Path(path)
    try:
        data = np.genfromtxt(file, delimiter=",", names=True)
    except (OSError, ValueError) as exc:
        raise InputError(f"not a readable truth CSV: {exc}", file=file) from None
    names = data.dtype.names or ()
    for need in ("t", "x", "y"):
        if need not in names:
            raise InputError("truth CSV lacks a column", file=file, key=need)
    return np.column_stack([data["t"], data["x"], data["y"]])


def fit_sprocket(c: MachineCycles, seg: Segments, truth: np.ndarray | None) -> dict | None:
    """The effective sprocket radius: ground distance against sprocket angle over the drive."""
    if seg.drive is None or truth is None:
        return None
    a, b = seg.drive
    beta = np.unwrap(c.beta[a:b], axis=0).mean(axis=1)
    t = c.t[a:b]
    xy = np.column_stack([np.interp(t, truth[:, 0] - truth[0, 0], truth[:, 1]),
                          np.interp(t, truth[:, 0] - truth[0, 0], truth[:, 2])])
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    A = np.column_stack([beta - beta[0], np.ones_like(beta)])
    coef, *_ = np.linalg.lstsq(A, dist, rcond=None)
    r = dist - A @ coef
    s2 = float(r @ r) / max(r.size - 2, 1)
    cov = np.linalg.inv(A.T @ A) * s2
    return {"radius": float(coef[0]), "se": float(math.sqrt(cov[0, 0])),
            "distance_m": float(dist[-1])}


def check_machine_matches(c: MachineCycles, machine, file: Path) -> float:
    """RMS (m) of the logged strokes against the machine's linkage at the logged hip angles;
    over ``STROKE_MISMATCH_M``: InputError (the machine file is not the log's machine)."""
    from ..hydraulics.system import stroke_length
    from ..machine import machine_hydraulics

    hyd = machine_hydraulics(machine)
    ok = ~(np.isnan(c.alpha).any(axis=1) | np.isnan(c.stroke).any(axis=1))
    if not ok.any():
        raise InputError("the log holds no hip angles with strokes (HIP_ENC, STROKE)",
                         file=file)
    pred = np.array([stroke_length(hyd, a) - hyd.length_min for a in c.alpha[ok][::10]])
    rms = float(np.sqrt(np.mean((pred - c.stroke[ok][::10]) ** 2)))
    if rms > STROKE_MISMATCH_M:
        raise InputError(f"does not match the log's machine: the logged strokes are "
                         f"{rms * 1e3:.0f} mm RMS from its linkage at the logged hip angles",
                         file=file)
    return rms


STROKE_MISMATCH_M = 0.005
