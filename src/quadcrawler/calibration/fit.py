"""The fit: each parameter of the machine file from the segment of the log that excites it.

Segments are found from the logged commands (the plan's pattern, :mod:`.plan`): rest
windows (every valve closed and the drives at rest for at least ``REST_MIN_S``), the
step segment of each leg (its spool open, every open spool at one opening, not all
four: the plan steps the two legs of each end together), the drive (the four sprocket
commands equal and forward, one rate held for at least ``DRIVE_MIN_S``, the valves
closed), the
held-out segment (several legs open at unequal openings).

- **Valve, per leg** (:func:`fit_valve`): the leg's strokes and chamber pressures over
  its step segment (both signs) against the package's own pressure model replayed on
  the logged commands (:func:`valve_replay`: the ECU's mapping, then
  :class:`~quadcrawler.hydraulics.pressure.PressureCylinderBank` with the oil's
  compressibility, the counterbalance valves and the load-sensing pump, against the
  logged static loads): four parameters (``spool_deadband``, ``valve_dead_time``,
  ``valve_time_constant``, ``max_flow_lpm``) by ``scipy.optimize.least_squares``
  within bounds.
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
    "LegLoads",
    "Segments",
    "check_machine_matches",
    "find_segments",
    "fit_imu",
    "fit_sprocket",
    "fit_statics",
    "fit_valve",
    "hac_bandwidth",
    "hac_scores",
    "leg_loads",
    "mass_propagation",
    "valve_replay",
    "with_valve",
]

CORRELATION_LIMIT = 0.95
REST_MIN_S = 0.6
"""Shortest rest window, s (valves closed, drives at rest)."""
SPROCKET_SETTLE_S = 0.3
"""The start of each constant-rate hold of the drive left out of the sprocket fit, s."""
DRIVE_MIN_S = 1.4
"""Shortest constant-rate hold of a straight forward drive taken as the drive segment, s."""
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
    per_leg: tuple[list[float], list[float]] | None = None
    """The legs' own values and standard errors (file units) of a combined valve key."""

    def as_dict(self) -> dict:
        out = {"table": self.table, "key": self.key, "start": self.start, "fitted": self.value,
               "std_error": self.std_error, "bounds": [self.lower, self.upper],
               "bound_hit": self.bound_hit, "identifiable": self.identifiable,
               "segment": self.segment, "unit": self.unit, "note": self.note}
        if self.per_leg is not None:
            out["per_leg"] = {"fitted": self.per_leg[0], "std_error": self.per_leg[1]}
        return out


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


GROUP_GAP_S = 2.0
"""Commands further apart than this, s, belong to different passes of a segment."""


def _first_group(k: np.ndarray, gap: int) -> tuple[int, int]:
    """The first group of the sorted cycles ``k`` (split where they lie ``gap`` apart)."""
    split = np.flatnonzero(np.diff(k) > gap)
    end = int(k[split[0]]) if split.size else int(k[-1])
    return int(k[0]), end


def find_segments(c: MachineCycles) -> Segments:
    """The segments of a log, from its commands (see the module docstring).

    A log of the plan played more than once (a long recording) gives each segment's
    first pass (commands more than :data:`GROUP_GAP_S` apart start a new pass); the
    rest windows of every pass go to the statics.
    """
    P = c.period
    gap = int(GROUP_GAP_S / P)
    tail = int(0.5 / P)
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
    # a step of leg i: its spool open, every open spool at one opening, not all four
    hi = np.where(spool_on, c.spool, -np.inf).max(axis=1)
    same = hi - np.where(spool_on, c.spool, np.inf).min(axis=1) < 1e-6
    for i in range(4):
        only = spool_on[:, i] & (n_on < 4) & same
        if only.any():
            a, b = _first_group(np.flatnonzero(only), gap)
            seg.steps[i] = (a, min(b + tail, c.n))
    # held out: several legs open, not all at one opening (the sweep opens all four equally,
    # a step both legs of one end)
    several = (n_on >= 2) & ~same
    if several.any():
        a, b = _first_group(np.flatnonzero(several), gap)
        seg.held_out = (a, min(b + tail, c.n))
    # the drive: the first run of the four sprockets commanded forward together, the
    # valves closed, that holds one rate for at least DRIVE_MIN_S (not the tracks
    # following the legs, nor the ramped forward-and-back rolls that release a squeeze)
    straight = (~spool_on.any(axis=1) & np.all(c.drive > 1e-6, axis=1)
                & (np.ptp(c.drive, axis=1) < 1e-6))
    held = straight & np.concatenate([[False], np.abs(np.diff(c.drive[:, 0])) < 1e-9])
    for a, b in _runs(straight):
        if any((y - x) * P >= DRIVE_MIN_S for x, y in _runs(held[a:b])):
            seg.drive = (int(a), int(b))
            break
    return seg


def _stat_errors(res, n_params: int, rows: int | None = None
                 ) -> tuple[np.ndarray, np.ndarray, int]:
    """Standard errors, the correlation matrix and the HAC bandwidth of a least_squares fit.

    The residuals are not white (a model error runs through a whole step, the sensor
    noise is filtered), so ``(J^T J)^-1 s^2`` is too small. With ``rows`` (the residual
    vector row-major, a row one cycle or one rest window) the covariance is the
    Newey-West sandwich ``(J^T J)^-1 S (J^T J)^-1`` (:func:`hac_scores`: ``S`` the
    Bartlett-weighted autocovariances of the per-row scores ``g_t = J_t^T r_t``, the
    bandwidth from their lag-1 autocorrelation), each variance at least the white one.
    Bandwidth 0: white.
    """
    J = np.asarray(res.jac, dtype=float)
    r = np.asarray(res.fun, dtype=float)
    dof = max(r.size - n_params, 1)
    s2 = float(r @ r) / dof
    H = np.linalg.pinv(J.T @ J)
    cov = H * s2
    lags = 0
    if rows is not None and rows > 1 and np.isfinite(H).all():
        g = (J * r[:, None]).reshape(rows, -1, n_params).sum(axis=1)
        S, lags = hac_scores(g)
        hac = H @ (S * (r.size / dof)) @ H
        d = np.sqrt(np.maximum(np.diag(hac), np.diag(cov)))
        dh = np.sqrt(np.clip(np.diag(hac), 1e-300, None))
        cov = hac / np.outer(dh, dh) * np.outer(d, d)
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    return se, corr, lags


def hac_bandwidth(g: np.ndarray) -> int:
    """Newey-West bandwidth (lags) of the scores ``g`` (rows: time): Andrews' AR(1)
    plug-in ``1.1447 (4 rho^2 n / ((1 - rho)^2 (1 + rho)^2))^(1/3)``, ``rho`` the
    scores' lag-1 autocorrelation pooled over the parameters, within ``[1, n/4]``."""
    n = g.shape[0]
    x = g - g.mean(axis=0)
    den = float(np.sum(x * x))
    rho = min(max(float(np.sum(x[1:] * x[:-1])) / den, 0.0), 0.995) if den > 0.0 else 0.0
    a = 4.0 * rho * rho / ((1.0 - rho) ** 2 * (1.0 + rho) ** 2)
    return int(min(max(math.ceil(1.1447 * (a * n) ** (1.0 / 3.0)), 1), max(n // 4, 1)))


def hac_scores(g: np.ndarray, lags: int | None = None) -> tuple[np.ndarray, int]:
    """``sum_t g_t g_t^T`` plus the Bartlett-weighted lagged cross terms (Newey-West),
    with ``lags`` (default :func:`hac_bandwidth`); returns it and the lags."""
    g = np.asarray(g, dtype=float)
    L = hac_bandwidth(g) if lags is None else int(lags)
    S = g.T @ g
    for k in range(1, min(L, g.shape[0] - 1) + 1):
        G = g[k:].T @ g[:-k]
        S = S + (1.0 - k / (L + 1.0)) * (G + G.T)
    return S, L


# -- the valve --------------------------------------------------------------------

VALVE_STEP = 0.002
"""The replay's hydraulic step, s (the kinematic engine's ``inner_dt``: five per 10 ms cycle)."""

VALVE_NAMES = ("spool_deadband", "valve_dead_time", "valve_time_constant", "max_flow")

STROKE_SCALE = 1e-4
"""Residual scale of the strokes, m (the stroke sensor's resolution, 0.1 mm)."""
PRESSURE_SCALE = 3e5
"""Residual scale of the chamber pressures, Pa (3 bar: the sensors' noise and the
pressure ripple the replay does not hold)."""


def with_valve(hyd, theta: np.ndarray):
    """``hyd`` with the valve parameters ``theta`` = (deadband fraction, dead time s,
    time constant s, max flow m^3/s); the dead time is set to zero here, as
    :func:`valve_replay` applies it (continuously) to the command."""
    import dataclasses

    d, _td, tau, q = (float(x) for x in theta)
    cyl = tuple(dataclasses.replace(cy, max_flow=q) for cy in hyd.cylinders)
    return dataclasses.replace(hyd, cylinders=cyl, valve_time_constant=tau, valve_dead_time=0.0,
                               circuit=dataclasses.replace(hyd.circuit, spool_deadband=d))


@dataclass(frozen=True, eq=False)
class LegLoads:
    """The static leg loads at the logged hip angles of cycles ``[k0 - 1, k1 - 1)``.

    Attributes
    ----------
    force : ndarray, shape (n, 4), N (opposing extension)
    mass : ndarray, shape (n, 4), kg (effective, at the piston)
    """

    force: np.ndarray
    mass: np.ndarray


def leg_loads(machine, c: MachineCycles, k0: int, k1: int) -> LegLoads:
    """:func:`~quadcrawler.hydraulics.statics.static_loads` (four crawlers down, the
    kinematic engine's once-per-command load) at each logged cycle's hip angles."""
    from ..hydraulics.statics import static_loads

    rows = [static_loads(machine, c.alpha[k - 1], None) for k in range(k0, k1)]
    return LegLoads(np.array([r.cylinder_force for r in rows]),
                    np.array([r.effective_mass for r in rows]))


def valve_replay(machine, theta: np.ndarray, c: MachineCycles, loads: LegLoads, k0: int,
                 k1: int) -> np.ndarray:
    """The package's pressure model replayed on the logged commands of cycles ``[k0, k1)``.

    Per cycle, as the ECU and the kinematic engine do it: the logged spool command
    mapped to a joint-rate command at the logged hip angles
    (:func:`~quadcrawler.hardware.actuators.joint_rate_from_spool`, the valve's
    deadband and flow), then :data:`VALVE_STEP` steps of
    :class:`~quadcrawler.hydraulics.pressure.PressureCylinderBank` (the inverse
    valve, the spool's hysteresis, lag and rate limit, the chambers filling to
    pressure with the oil's bulk modulus and the chamber volumes, the load-sensing
    pump, the counterbalance valves) against the logged static loads, the hip
    angles integrated from its joint rates. The dead time is applied to the joint-rate
    command as each step's mean of the command delayed by it (continuous in it, where
    the engine's queue holds whole steps). Starts from the logged strokes and chamber
    pressures of cycle ``k0 - 1``.

    Parameters
    ----------
    theta : ndarray, shape (4,)
        Deadband (fraction), dead time (s), time constant (s), max flow (m^3/s).

    Returns
    -------
    ndarray, shape (k1 - k0, 3, 4)
        Per cycle's end: strokes (m), cap and rod pressures (Pa) of the four legs.
    """
    from ..hardware.actuators import ValveParams, joint_rate_from_spool
    from ..hydraulics.pressure import PressureCylinderBank
    from ..hydraulics.system import stroke_length
    from ..machine import machine_hydraulics

    hyd = with_valve(machine_hydraulics(machine), theta)
    valve = ValveParams.for_hydraulics(hyd)
    P = c.period
    sub = max(1, int(round(P / VALVE_STEP)))
    h = P / sub
    lower, upper = machine.alpha_lower, machine.alpha_upper
    alpha = c.alpha[k0 - 1].copy()
    bank = PressureCylinderBank(machine, hyd, (lower, upper), h, alpha)
    bank.legs.S[:, 0] = stroke_length(hyd, alpha) - hyd.length_min
    bank.legs.set_pressures(np.nan_to_num(c.p_cap[k0 - 1]), np.nan_to_num(c.p_rod[k0 - 1]))
    n = k1 - k0
    rate = np.array([joint_rate_from_spool(valve, hyd, c.alpha[k - 1], c.spool[k])
                     for k in range(k0, k1)])
    # the dead time: each step's mean of the command delayed by it
    cum = np.vstack([np.zeros(4), np.cumsum(rate, axis=0) * P])
    grid = np.arange(n + 1) * P
    ts = np.arange(n * sub + 1) * h - float(theta[1])
    C = np.column_stack([np.interp(ts, grid, cum[:, i], left=0.0) for i in range(4)])
    cmd = np.diff(C, axis=0) / h
    out = np.empty((n, 3, 4))
    for k in range(n):
        bank.load, bank.mass = loads.force[k], loads.mass[k]
        for j in range(sub):
            ar = bank.step(alpha, cmd[k * sub + j])
            alpha = np.clip(alpha + ar * h, lower, upper)
        out[k, 0] = stroke_length(hyd, alpha) - hyd.length_min
        out[k, 1] = bank.legs.p_cap
        out[k, 2] = bank.legs.p_rod
    return out


def valve_start(machine, leg: int) -> np.ndarray:
    """The machine file's valve parameters of ``leg`` (:func:`valve_replay`'s ``theta``)."""
    from ..machine import machine_hydraulics

    hyd = machine_hydraulics(machine)
    return np.array([hyd.circuit.spool_deadband, hyd.valve_dead_time, hyd.valve_time_constant,
                     float(hyd.max_flow[leg])])


VALVE_DIFF_STEP = 0.05
"""least_squares' relative finite-difference step: 1 ms of a 20 ms dead time. The
kinematic engine's dead time is a queue of whole 2 ms steps, so the residual has kinks
every 2 ms of dead time; a step of 2e-5 s (1e-3) stalled the fit in the dead-time /
time-constant valley (dead time -13 %, time constant +11 % on the round trip of
``tests/test_calibration.py``), 0.05 and 0.02 reach both within 2.1 %."""


def fit_valve(c: MachineCycles, leg: int, k0: int, k1: int, machine) -> dict:
    """Fit one leg's valve on cycles ``[k0, k1)`` (its step segment, both signs).

    The residuals: the leg's strokes over :data:`STROKE_SCALE` and its cap and rod
    pressures over :data:`PRESSURE_SCALE`, replayed by :func:`valve_replay` (the
    machine's mass properties as given: fit the statics first).

    Returns
    -------
    dict
        ``names``, ``theta`` (fitted), ``start``, ``std_error``, ``corr``, ``bounds``,
        ``bound_hit``, ``rms_stroke_m``, ``rms_pressure_pa``, ``model`` and
        ``start_model`` (:func:`valve_replay`'s output), ``measured`` (shape (n, 3)).
    """
    from scipy.optimize import least_squares

    start = valve_start(machine, leg)
    lo = np.array([0.0, 0.0, 0.005, 0.2 * start[3]])
    hi = np.array([0.45, 0.25, 0.5, 5.0 * start[3]])
    x0 = np.clip(start, lo + 1e-9, hi - 1e-9)
    k0 = max(k0, 1)
    meas = np.column_stack([c.stroke[k0:k1, leg], c.p_cap[k0:k1, leg], c.p_rod[k0:k1, leg]])
    if k1 - k0 < 20 or np.isnan(meas).any() or np.isnan(c.alpha[k0 - 1:k1]).any():
        raise InputError("the step segment lacks strokes, hip angles or chamber pressures",
                         key=f"leg {leg + 1}")
    loads = leg_loads(machine, c, k0, k1)
    scale = np.array([STROKE_SCALE, PRESSURE_SCALE, PRESSURE_SCALE])

    def resid(th):
        out = valve_replay(machine, th, c, loads, k0, k1)[:, :, leg]
        return ((out - meas) / scale).ravel()

    res = least_squares(resid, x0, bounds=(lo, hi), diff_step=VALVE_DIFF_STEP,
                        x_scale=np.array([0.01, 0.005, 0.01, 0.1 * start[3]]), method="trf",
                        max_nfev=200)
    se, corr, lags = _stat_errors(res, 4, rows=k1 - k0)
    hit = (np.abs(res.x - lo) < 1e-6 * np.maximum(1.0, np.abs(lo))) | (
        np.abs(res.x - hi) < 1e-6 * np.maximum(1.0, np.abs(hi)))
    r = res.fun.reshape(-1, 3)
    return {"names": VALVE_NAMES, "theta": res.x, "start": start, "std_error": se,
            "corr": corr, "bounds": (lo, hi), "bound_hit": hit,
            "rms_stroke_m": float(np.sqrt(np.mean(r[:, 0] ** 2))) * STROKE_SCALE,
            "rms_pressure_pa": float(np.sqrt(np.mean(r[:, 1:] ** 2))) * PRESSURE_SCALE,
            "model": valve_replay(machine, res.x, c, loads, k0, k1),
            "start_model": valve_replay(machine, x0, c, loads, k0, k1), "measured": meas,
            "k0": k0, "k1": k1, "nfev": int(res.nfev), "hac_lags": lags,
            "jac": res.jac, "fun": res.fun}


MASS_STEPS = (0.01, 0.01, 0.01)
"""Finite-difference steps of :func:`mass_propagation`: platform mass (relative), payload
x and y (m)."""


def mass_propagation(c: MachineCycles, leg: int, r: dict, st: dict) -> np.ndarray:
    """The covariance a leg's valve fit inherits from the fitted masses (4 x 4).

    The valve fit holds the statics' masses fixed; their errors move its loads and so
    its values: ``D = -(J^T J)^-1 J^T dr/dm`` (``dr/dm`` by finite differences of the
    replay's residuals in the mass parameters, ``J`` the valve fit's Jacobian), and the
    valve covariance gains ``D C_m D^T`` (``C_m`` the statics' covariance). On the
    kinematic round trip this is what makes ``max_flow``'s error (-0.3 %, five white
    standard errors) one of its standard errors.
    """
    k0, k1 = r["k0"], r["k1"]
    meas = r["measured"]
    scale = np.array([STROKE_SCALE, PRESSURE_SCALE, PRESSURE_SCALE])
    theta_m = np.asarray(st["theta"], dtype=float)
    cols = []
    for j in range(theta_m.size):
        step = MASS_STEPS[j] * (theta_m[0] if j == 0 else 1.0)
        th = theta_m.copy()
        th[j] += step
        m = st["machine_at"](th)
        out = valve_replay(m, r["theta"], c, leg_loads(m, c, k0, k1), k0, k1)[:, :, leg]
        cols.append((((out - meas) / scale).ravel() - r["fun"]) / step)
    J = np.asarray(r["jac"], dtype=float)
    D = -np.linalg.pinv(J) @ np.column_stack(cols)
    cov_m = np.asarray(st["cov"], dtype=float)
    return D @ cov_m @ D.T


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
    se, corr, lags = _stat_errors(res, start.size, rows=alpha.shape[0])
    hit = (np.abs(res.x - lo) < 1e-9) | (np.abs(res.x - hi) < 1e-9)
    return {"names": names, "theta": res.x, "start": start, "std_error": se, "corr": corr,
            "bounds": (lo, hi), "bound_hit": hit, "windows": int(alpha.shape[0]),
            "rms_N": 1e3 * float(np.sqrt(np.mean(res.fun ** 2))),
            "mean_force_N": float(np.mean(np.abs(force))),
            "payload_mass": payload_mass, "hac_lags": lags,
            "cov": corr * np.outer(se, se), "machine_at": machine_at}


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
    """The effective sprocket radius: ground distance against sprocket angle over the
    drive's constant-rate holds (each with its own offset; not the ramps between)."""
    if seg.drive is None or truth is None:
        return None
    a, b = seg.drive
    beta = np.unwrap(c.beta[a:b], axis=0).mean(axis=1)
    t = c.t[a:b]
    xy = np.column_stack([np.interp(t, truth[:, 0] - truth[0, 0], truth[:, 1]),
                          np.interp(t, truth[:, 0] - truth[0, 0], truth[:, 2])])
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    # the constant-rate holds only (a ramp's acceleration slips the tracks), each its
    # own offset, less its first SPROCKET_SETTLE_S
    cmd = c.drive[a:b, 0]
    held = np.concatenate([[False], np.abs(np.diff(cmd)) < 1e-9])
    skip = int(round(SPROCKET_SETTLE_S / c.period))
    holds = [(x + skip, y) for x, y in _runs(held) if y - x - skip >= 20]
    if not holds:
        holds = [(0, b - a)]
    keep = np.concatenate([np.arange(x, y) for x, y in holds])
    ind = np.zeros((keep.size, len(holds)))
    j = 0
    for h, (x, y) in enumerate(holds):
        ind[j:j + y - x, h] = 1.0
        j += y - x
    A = np.column_stack([beta[keep] - beta[0], ind])
    dist = dist[keep]
    coef, *_ = np.linalg.lstsq(A, dist, rcond=None)
    r = dist - A @ coef
    s2 = float(r @ r) / max(r.size - A.shape[1], 1)
    H = np.linalg.inv(A.T @ A)
    white = H * s2
    S, lags = hac_scores(A * r[:, None])  # the distance's residuals are far from white
    cov = H @ (S * (r.size / max(r.size - A.shape[1], 1))) @ H
    return {"radius": float(coef[0]),
            "se": float(math.sqrt(max(cov[0, 0], white[0, 0]))),
            "se_white": float(math.sqrt(white[0, 0])), "hac_lags": lags,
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
