"""The whole fit of a log: every segment's parameters, the fitted machine file, its validation.

:func:`calibrate_log` decodes the log (:mod:`.log`), checks the machine file against
it (:func:`~quadcrawler.calibration.fit.check_machine_matches`), finds the segments
and fits, in this order (each fit uses the ones before):

1. the mass properties from the rest windows (:func:`~.fit.fit_statics`);
2. each leg's valve from its step segment on the package's pressure model
   (:func:`~.fit.fit_valve`, the machine with the fitted masses); the four legs'
   values go into the machine file's one ``[hydraulics]`` (``spool_deadband``,
   ``valve_dead_time``, ``valve_time_constant``) and ``[hydraulics.cylinder]``
   (``max_flow_lpm``) keys as their inverse-variance weighted mean;
3. the sprocket radius over the drive where a ground-speed reference is given
   (:func:`~.fit.fit_sprocket`);
4. the IMU biases over the stand-still window (:func:`~.fit.fit_imu`; a sensor's
   calibration, reported, not a machine-file key).

A parameter whose segment or frames the log lacks is skipped with the reason; one
correlated beyond :data:`~.fit.CORRELATION_LIMIT` with another of its fit is
reported unidentifiable and keeps its start value. Nothing fitted at all is an
:class:`~quadcrawler.errors.InputError`.

:func:`machine_text` writes the fitted machine file (the input's text with the fitted
keys changed, a comment beside each); :func:`replay_held_out` replays the held-out
segment's logged commands through the package's engine
(:class:`~quadcrawler.hardware.engines.EngineHardware`) with a machine file, and
:func:`validate` scores the start and the fitted machine on it (NRMSE of strokes and
pressures).
"""

from __future__ import annotations

import math
import re
import tempfile
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from . import fit as F
from .log import MachineCycles, decode_log, machine_cycles

__all__ = ["LEGS_DIFFER_P", "PER_LEG_KEYS", "STATICS_MISFIT", "VALVE_MISFIT_M",
           "VALVE_MISFIT_PA", "Calibration", "calibrate_log", "combine_legs", "machine_text",
           "nrmse", "replay_held_out", "statics_misfit", "validate", "valve_misfit"]

LPM = 60_000.0
"""m^3/s -> L/min."""

PER_LEG_KEYS = frozenset({"max_flow_lpm"})
"""The fitted valve keys the machine file takes per leg (a ``[leg.cylinder]`` table under
its ``[[leg]]``); ``spool_deadband``, ``valve_dead_time`` and ``valve_time_constant``
are ``[hydraulics]`` keys of all four legs."""

LEGS_DIFFER_P = 0.01
"""The legs' fits differ when their chi-square of homogeneity is beyond this tail."""


STATICS_MISFIT = 0.05
"""The statics hold when the rest windows' cylinder forces lie within this share (RMS)
of their mean magnitude from the fitted statics (the kinematic round trip: 0.4 %)."""
VALVE_MISFIT_PA = 10e5
"""The valve model holds when its replay is within this RMS of the logged chamber
pressures, Pa (the kinematic round trip: 0.6 to 0.8 bar) ..."""
VALVE_MISFIT_M = 0.002
"""... and within this RMS of the logged strokes, m (the kinematic round trip: 0.07 mm)."""


def statics_misfit(st: dict) -> str:
    """Why the statics do not hold for the log ('' when they do): the rest windows'
    forces further from the fitted statics than :data:`STATICS_MISFIT`."""
    share = st["rms_N"] / max(st["mean_force_N"], 1e-9)
    if share <= STATICS_MISFIT:
        return ""
    return (f"the rest windows' cylinder forces are {st['rms_N'] / 1e3:.3g} kN RMS "
            f"({100 * share:.0f} % of their mean) from the level statics of any mass and "
            f"payload place: the legs carry loads the statics do not hold (on a multibody "
            f"plant or a machine: a squeeze locked in by the ground friction after leg "
            f"motion)")


def valve_misfit(r: dict) -> str:
    """Why a leg's valve fit does not describe the log ('' when it does)."""
    if r["rms_pressure_pa"] <= VALVE_MISFIT_PA and r["rms_stroke_m"] <= VALVE_MISFIT_M:
        return ""
    return (f"the pressure model's replay stays {r['rms_pressure_pa'] / 1e5:.3g} bar / "
            f"{r['rms_stroke_m'] * 1e3:.3g} mm RMS from the logged pressures / strokes "
            f"(limits {VALVE_MISFIT_PA / 1e5:g} bar, {VALVE_MISFIT_M * 1e3:g} mm): its "
            f"static loads do not hold for the log (leg dynamics, ground friction)")


def combine_legs(vals: np.ndarray, ses: np.ndarray) -> dict:
    """The four legs' fits of one parameter as one value, and whether they differ.

    The value is the inverse-variance weighted mean; its standard error is the
    weighted mean of the legs' (the legs' errors are not independent: one model, one
    plan, one oil, so ``1/sqrt(sum w)`` would be up to 2x too small), at least the
    spread's standard error of the mean. The legs differ when
    ``chi2 = sum((x_i - mean)^2 / se_i^2)`` lies beyond the :data:`LEGS_DIFFER_P` tail
    of the chi-square law on ``n - 1`` degrees of freedom.
    """
    from scipy.stats import chi2 as chi2_law

    w = 1.0 / np.square(ses)
    value = float(np.sum(w * vals) / np.sum(w))
    n = vals.size
    spread = float(np.std(vals, ddof=1)) if n > 1 else 0.0
    se = max(float(np.sum(w * ses) / np.sum(w)), spread / math.sqrt(n) if n > 1 else 0.0)
    q = float(np.sum(np.square(vals - value) * w))
    differ = bool(n > 1 and q > chi2_law.ppf(1.0 - LEGS_DIFFER_P, n - 1))
    return {"value": value, "std_error": se, "spread": spread, "chi2": q,
            "legs_differ": differ}


@dataclass
class Calibration:
    """What :func:`calibrate_log` found: parameters, skipped ones, the fits' traces."""

    log: Path
    machine_file: Path
    cycles: MachineCycles
    segments: F.Segments
    parameters: list[F.FitParameter] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)
    valve_fits: dict[int, dict] = field(default_factory=dict)
    statics: dict | None = None
    imu: dict | None = None
    sprocket: dict | None = None
    stroke_mismatch_m: float = 0.0
    fitted_text: str = ""
    validation: dict | None = None

    def as_dict(self) -> dict:
        seg = self.segments
        P = self.cycles.period

        def span(r):
            return None if r is None else [round(r[0] * P, 3), round(r[1] * P, 3)]

        out = {"log": str(self.log), "machine": str(self.machine_file),
               "cycles": self.cycles.n, "period_s": P,
               "stroke_mismatch_m": self.stroke_mismatch_m,
               "segments_s": {"stand_still": span(seg.stand_still),
                              **{f"steps_leg{i + 1}": span(r) for i, r in seg.steps.items()},
                              "drive": span(seg.drive), "held_out": span(seg.held_out),
                              "rest_windows": len(seg.rest)},
               "parameters": {p.name: p.as_dict() for p in self.parameters},
               "skipped": self.skipped}
        for leg, r in self.valve_fits.items():
            out.setdefault("valve_per_leg", {})[f"leg{leg + 1}"] = {
                "names": list(r["names"]), "start": r["start"], "fitted": r["theta"],
                "std_error": r["std_error"],
                "std_error_given_masses": r.get("std_error_given_masses", r["std_error"]),
                "hac_lags": r["hac_lags"], "correlation": r["corr"],
                "rms_stroke_m": r["rms_stroke_m"], "rms_pressure_pa": r["rms_pressure_pa"],
                "function_evaluations": r["nfev"]}
        if self.statics is not None:
            out["statics"] = {"windows": self.statics["windows"],
                              "rms_force_n": self.statics["rms_N"],
                              "correlation": self.statics["corr"],
                              "payload_mass_kg": self.statics["payload_mass"],
                              "hac_lags": self.statics["hac_lags"]}
        if self.imu is not None:
            out["imu"] = {"gyro_bias_rad_s": self.imu["gyro_bias"],
                          "gyro_bias_se": self.imu["gyro_se"],
                          "accel_bias_m_s2": self.imu["accel_bias"],
                          "accel_bias_se": self.imu["accel_se"],
                          "samples": self.imu["samples"], "window_s": self.imu["window_s"],
                          "note": "a sensor calibration (biases of this run), not a "
                                  "machine-file key"}
        return out


def _skip(cal: Calibration, names, reason: str) -> None:
    for n in ([names] if isinstance(names, str) else names):
        cal.skipped.append({"parameter": n, "reason": reason})


def _identifiable(corr: np.ndarray, i: int) -> tuple[bool, str]:
    c = np.nan_to_num(np.abs(corr[i]), nan=1.0)
    c[i] = 0.0
    j = int(np.argmax(c))
    if c[j] > F.CORRELATION_LIMIT:
        return False, f"correlation {c[j]:.3f} with parameter {j} of its fit exceeds " \
                      f"{F.CORRELATION_LIMIT}"
    return True, ""


def calibrate_log(log_path: str | Path, machine_path: str | Path,
                  truth_path: str | Path | None = None, *, validation: bool = True,
                  engine: str = "kinematic") -> Calibration:
    """Fit the machine file ``machine_path`` to the bus log ``log_path`` (module docstring).

    Parameters
    ----------
    truth_path : path, optional
        A ground-speed reference (``t,x,y,...`` CSV: the truth of a simulated run):
        the sprocket radius is fitted only with it.
    validation : bool
        Replay the held-out segment with the start and the fitted machine
        (:func:`validate`).
    engine : str
        The engine of that replay (``"kinematic"`` or ``"mujoco"``: the log's, for a
        simulated run).

    Raises
    ------
    InputError
        An unreadable or foreign log, a machine file that is not the log's machine,
        nothing that can be fitted.
    """
    from .._files import read_toml, resolve
    from ..machine import machine_from_dict

    mfile = resolve(machine_path, "machine")
    raw = read_toml(mfile)
    base = machine_from_dict(raw, file=mfile)
    log = decode_log(log_path)
    c = machine_cycles(log)
    if c.n < 50:
        raise InputError(f"only {c.n} machine cycles: too short to fit", file=log.file)
    truth = F.read_truth(truth_path) if truth_path is not None else None
    cal = Calibration(Path(log_path), mfile, c, F.find_segments(c))
    cal.stroke_mismatch_m = F.check_machine_matches(c, base, mfile)
    seg = cal.segments
    data = F._deep_copy(raw)
    changes: list[tuple[str, str, str, str]] = []

    # 1. statics
    fitted_machine = base
    try:
        st = F.fit_statics(c, seg, raw, mfile)
    except InputError as exc:
        st = None
        _skip(cal, ["platform_mass", "payload_x", "payload_y"], exc.message)
    if st is not None:
        cal.statics = st
        units = {"platform_mass": "kg", "payload_x": "m", "payload_y": "m"}
        for i, name in enumerate(st["names"]):
            ok, why = _identifiable(st["corr"], i)
            misfit = statics_misfit(st)
            if misfit:
                ok, why = False, misfit
            table, key = ("platform", "mass") if i == 0 else ("payload", "position")
            cal.parameters.append(F.FitParameter(
                name, table, key, float(st["start"][i]), float(st["theta"][i]) if ok else None,
                float(st["std_error"][i]), float(st["bounds"][0][i]), float(st["bounds"][1][i]),
                f"rest windows ({st['windows']})", units[name], bool(st["bound_hit"][i]), ok,
                why))
        if not st["payload_mass"] > 0.0:
            _skip(cal, ["payload_x", "payload_y"], "the machine file has no payload mass")
        _skip(cal, "payload_mass", "level statics cannot separate it from the platform's "
              "mass: weigh it and give it in the machine file")
        _skip(cal, "payload_z", "level statics do not see the height of the centre of gravity")
        p = {q.name: q for q in cal.parameters}
        if p["platform_mass"].identifiable:
            data.setdefault("platform", {})["mass"] = p["platform_mass"].value
            changes.append(("platform", "mass", f"{p['platform_mass'].value:.1f}",
                            _note(p["platform_mass"], "kg", "{:.1f}")))
        if "payload_x" in p and (p["payload_x"].identifiable or p["payload_y"].identifiable):
            pos = list(base.payload_position_b)
            for j, n in ((0, "payload_x"), (1, "payload_y")):
                if p[n].identifiable:
                    pos[j] = p[n].value
            data.setdefault("payload", {})["position"] = pos
            changes.append(("payload", "position", "[" + ", ".join(f"{v:.4f}" for v in pos)
                            + "]", "calibrate fit: x " + _note(p["payload_x"], "m", "{:.4f}", "")
                            + "; y " + _note(p["payload_y"], "m", "{:.4f}", "")))
        fitted_machine = machine_from_dict(data, file=mfile)

    # 2. valves
    masses_fitted = st is not None and all(
        q.identifiable for q in cal.parameters if q.name in st["names"])
    for leg in range(4):
        if leg not in seg.steps:
            _skip(cal, [f"{n}[leg{leg + 1}]" for n in F.VALVE_NAMES],
                  f"no step segment of leg {leg + 1} in the log (only its spool open)")
            continue
        try:
            r = F.fit_valve(c, leg, *seg.steps[leg], fitted_machine)
            if masses_fitted:  # the masses' errors move the loads and so the valve values
                cov = r["corr"] * np.outer(r["std_error"], r["std_error"])
                cov = cov + F.mass_propagation(c, leg, r, st)
                se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
                with np.errstate(invalid="ignore", divide="ignore"):
                    r["corr"] = cov / np.outer(se, se)
                r["std_error_given_masses"] = r["std_error"]
                r["std_error"] = se
            cal.valve_fits[leg] = r
        except InputError as exc:
            _skip(cal, [f"{n}[leg{leg + 1}]" for n in F.VALVE_NAMES],
                  f"leg {leg + 1}: {exc.message}")
    if cal.valve_fits:
        specs = (("spool_deadband", "hydraulics", "spool_deadband", "", 1.0, "{:.4f}"),
                 ("valve_dead_time", "hydraulics", "valve_dead_time", "s", 1.0, "{:.4f}"),
                 ("valve_time_constant", "hydraulics", "valve_time_constant", "s", 1.0,
                  "{:.4f}"),
                 ("max_flow", "hydraulics.cylinder", "max_flow_lpm", "L/min", LPM, "{:.2f}"))
        legs = sorted(cal.valve_fits)
        for i, (name, table, key, unit, scale, fmt) in enumerate(specs):
            vals, ses, oks, hits, used = [], [], [], [], []
            for leg in legs:
                r = cal.valve_fits[leg]
                ok, _ = _identifiable(r["corr"], i)
                ok = ok and not valve_misfit(r)
                if ok and math.isfinite(r["std_error"][i]) and r["std_error"][i] > 0.0:
                    used.append(leg)
                    vals.append(r["theta"][i])
                    ses.append(r["std_error"][i])
                oks.append(ok)
                hits.append(bool(r["bound_hit"][i]))
            r0 = cal.valve_fits[legs[0]]
            start = float(r0["start"][i]) * scale
            lo, hi = (float(b[i]) * scale for b in r0["bounds"])
            segname = "steps_leg" + "/".join(str(leg + 1) for leg in legs)
            if not vals:
                why = "; ".join(f"leg {g + 1}: " + (valve_misfit(cal.valve_fits[g]) or
                                                    _identifiable(cal.valve_fits[g]["corr"],
                                                                  i)[1]) for g in legs)
                cal.parameters.append(F.FitParameter(name, table, key, start, None, None, lo,
                                                     hi, segname, unit, any(hits), False, why,
                                                     scale))
                continue
            combined = combine_legs(np.array(vals), np.array(ses))
            value, se = combined["value"], combined["std_error"]
            per_leg = key in PER_LEG_KEYS and combined["legs_differ"] and len(vals) == len(legs)
            what = (f"mean of {len(vals)} legs (spread {combined['spread'] * scale:.3g} {unit}, "
                    f"chi2 {combined['chi2']:.3g} on {len(vals) - 1} dof: the legs "
                    + ("differ" if combined["legs_differ"] else "agree") + ")")
            if per_leg:
                what += "; written per leg ([leg.cylinder])"
            elif combined["legs_differ"]:
                what += "; one key (the machine file has no per-leg key for it)"
            param = F.FitParameter(
                name, table, key, start, value * scale, se * scale, lo, hi, segname, unit,
                any(hits), True, what.replace(" )", ")"), scale)
            param.per_leg = ([float(v) * scale for v in vals], [float(e) * scale for e in ses])
            cal.parameters.append(param)
            if per_leg:
                for j, leg in enumerate(legs):
                    leg_param = F.FitParameter(
                        f"{name}[leg{leg + 1}]", table, key, start, vals[j] * scale,
                        ses[j] * scale, lo, hi, f"steps_leg{leg + 1}", unit, hits[j], True,
                        "", scale)
                    changes.append((f"leg{leg + 1}.cylinder", key, fmt.format(vals[j] * scale),
                                    _note(leg_param, unit, fmt) + " (this leg's own fit: the "
                                    "legs differ beyond their standard errors)"))
            else:
                changes.append((table, key, fmt.format(value * scale),
                                _note(param, unit, fmt) + (
                                    f"; mean of legs {'/'.join(str(g + 1) for g in used)}"
                                    if len(vals) > 1 else "")))
    # 3. the sprocket radius
    if seg.drive is None:
        _skip(cal, "sprocket_radius", "no drive segment in the log")
    elif truth is None:
        _skip(cal, "sprocket_radius", "no ground-speed reference in the log (give --truth: "
              "a t,x,y CSV of the ground position)")
    else:
        sp = F.fit_sprocket(c, seg, truth)
        cal.sprocket = sp
        start = float(np.mean(base.sprocket_radii))
        param = F.FitParameter("sprocket_radius", "crawler", "sprocket_radius", start,
                               sp["radius"], sp["se"], None, None, "drive", "m")
        cal.parameters.append(param)
        changes.append(("crawler", "sprocket_radius", f"{sp['radius']:.5f}",
                        _note(param, "m", "{:.5f}")))
    # 4. IMU
    cal.imu = F.fit_imu(c, seg)
    if cal.imu is None:
        _skip(cal, ["gyro_bias", "accel_bias"], "no stand-still window (2 s at rest) with "
              "IMU frames")
    if not changes:
        raise InputError("nothing could be fitted: " + "; ".join(
            sorted({s["reason"] for s in cal.skipped})), file=cal.log)
    cal.fitted_text = machine_text(mfile.read_text(encoding="utf-8"), changes)
    try:  # the written file must load as the machine it describes
        machine_from_dict(tomllib.loads(cal.fitted_text), file=mfile)
    except (tomllib.TOMLDecodeError, InputError) as exc:
        raise InputError(f"the fitted machine file does not load: {exc}", file=mfile) from None
    if validation:
        cal.validation = validate(cal, engine)
    return cal


def _note(p: F.FitParameter, unit: str, fmt: str, head: str = "calibrate fit: ") -> str:
    """The comment beside a fitted key: value, standard error, start, segment."""
    se = "n/a" if p.std_error is None else f"{p.std_error:.2g}"
    if p.value is None:
        return f"{head}not identifiable ({p.note}); segment {p.segment}"
    return (f"{head}{fmt.format(p.value)} +- {se} {unit}, was "
            f"{fmt.format(p.start)}; segment {p.segment}").replace(" ,", ",")


def machine_text(text: str, changes: list[tuple[str, str, str, str]]) -> str:
    """The machine file ``text`` with ``changes`` = (table, key, value text, comment).

    A key found in its table (``[table]`` up to the next header) has its value
    replaced and the comment put beside it; a missing key is added at the end of its
    table; a missing table is appended.
    """
    lines = text.splitlines()
    for table, key, value, comment in changes:
        leg = re.fullmatch(r"leg(\d)\.cylinder", table)
        if leg is not None:
            _set_leg_key(lines, int(leg.group(1)), key, f"{key} = {value}  # {comment}")
            continue
        header = re.compile(r"^\s*\[\s*" + re.escape(table) + r"\s*\]\s*(#.*)?$")
        start = next((i for i, ln in enumerate(lines) if header.match(ln)), None)
        new = f"{key} = {value}  # {comment}"
        if start is None:
            lines += ["", f"[{table}]", new]
            continue
        end = next((i for i in range(start + 1, len(lines))
                    if re.match(r"^\s*\[", lines[i])), len(lines))
        keyre = re.compile(r"^\s*" + re.escape(key) + r"\s*=")
        hit = next((i for i in range(start + 1, end) if keyre.match(lines[i])), None)
        if hit is not None:
            lines[hit] = new
        else:
            last = max((i for i in range(start, end) if lines[i].strip()), default=start)
            lines.insert(last + 1, new)
    return "\n".join(lines) + "\n"


def _set_leg_key(lines: list[str], n: int, key: str, new: str) -> None:
    """Set ``key`` in the ``[leg.cylinder]`` table of the ``n``-th ``[[leg]]`` (added
    at the end of that leg's tables when missing)."""
    heads = [i for i, ln in enumerate(lines) if re.match(r"^\s*\[\[\s*leg\s*\]\]", ln)]
    if len(heads) < n:
        raise InputError(f"the machine file has no [[leg]] number {n}", key=key)
    start = heads[n - 1]
    end = next((i for i in range(start + 1, len(lines)) if re.match(r"^\s*\[", lines[i])
                and not re.match(r"^\s*\[\s*leg\.", lines[i])), len(lines))
    cyl = next((i for i in range(start + 1, end)
                if re.match(r"^\s*\[\s*leg\.cylinder\s*\]", lines[i])), None)
    keyre = re.compile(r"^\s*" + re.escape(key) + r"\s*=")
    if cyl is not None:
        sub_end = next((i for i in range(cyl + 1, end) if re.match(r"^\s*\[", lines[i])), end)
        hit = next((i for i in range(cyl + 1, sub_end) if keyre.match(lines[i])), None)
        if hit is not None:
            lines[hit] = new
        else:
            lines.insert(cyl + 1, new)
        return
    last = max((i for i in range(start, end) if lines[i].strip()), default=start)
    lines[last + 1:last + 1] = ["[leg.cylinder]", new]


# -- validation -------------------------------------------------------------------

def nrmse(sim: np.ndarray, meas: np.ndarray) -> float:
    """RMS error over the measured range, per column, averaged over the columns."""
    sim = np.asarray(sim, dtype=float)
    meas = np.asarray(meas, dtype=float)
    rng = np.ptp(meas, axis=0)
    rms = np.sqrt(np.mean((sim - meas) ** 2, axis=0))
    return float(np.mean(rms / np.maximum(rng, 1e-12)))


def replay_held_out(c: MachineCycles, k0: int, k1: int, machine_path: str | Path,
                    engine: str = "kinematic") -> np.ndarray:
    """The logged commands of cycles ``[k0, k1)`` replayed through the package's engine.

    A scenario of ``machine_path`` on flat ground with the legs at the logged hip angles
    of cycle ``k0 - 1`` (the machine at rest: the held-out segment follows a rest),
    behind :class:`~quadcrawler.hardware.engines.EngineHardware`, which maps each
    logged spool and drive command as the ECU does; the engine's sensor frame read
    after each cycle.

    Returns
    -------
    ndarray, shape (k1 - k0, 3, 4)
        Strokes (m), cap and rod pressures (Pa).
    """
    from ..hardware.engines import EngineHardware
    from ..hardware.interface import ActuatorCommand
    from .plan import plan_scenario

    P = c.period
    n = k1 - k0
    scenario = plan_scenario(machine_path, np.degrees(c.alpha[k0 - 1]), n * P + 1.0,
                             name="calibration-replay")
    hw = EngineHardware(scenario, engine, trace_cycles=n + 10)
    out = np.empty((n, 3, 4))
    for j, k in enumerate(range(k0, k1)):
        hw.write(ActuatorCommand(c.spool[k], c.drive[k]))
        hw.advance(P)
        f = hw.read()
        out[j, 0] = f.stroke
        out[j, 1] = f.pressure[:, 0]
        out[j, 2] = f.pressure[:, 1]
    return out


def validate(cal: Calibration, engine: str = "kinematic") -> dict:
    """NRMSE of strokes and pressures on the held-out segment: start against fitted.

    Also keeps the replays in ``cal`` (``validation["_traces"]``, not written)."""
    c = cal.cycles
    if cal.segments.held_out is None:
        return {"skipped": "no held-out segment in the log (several legs open at "
                           "unequal openings)"}
    k0, k1 = cal.segments.held_out
    k0 = max(k0, 1)
    meas = np.stack([c.stroke[k0:k1], c.p_cap[k0:k1], c.p_rod[k0:k1]], axis=1)
    if np.isnan(meas).any():
        return {"skipped": "the held-out segment lacks strokes or chamber pressures"}
    with tempfile.TemporaryDirectory(prefix="quadcrawler-calib-") as tmp:
        fitted = Path(tmp) / "machine.toml"
        fitted.write_text(cal.fitted_text, encoding="utf-8")
        before = replay_held_out(c, k0, k1, cal.machine_file, engine)
        after = replay_held_out(c, k0, k1, fitted, engine)
    out: dict = {"segment_s": [round(k0 * c.period, 3), round(k1 * c.period, 3)],
                 "engine": engine,
                 "method": "the held-out segment's logged spool and drive commands replayed "
                           "through EngineHardware with the start and with the fitted "
                           "machine; NRMSE = RMS error / measured range, per leg, averaged",
                 "nrmse": {}}
    for j, name in enumerate(("stroke", "p_cap", "p_rod")):
        b = nrmse(before[:, j], meas[:, j])
        a = nrmse(after[:, j], meas[:, j])
        out["nrmse"][name] = {"start": b, "fitted": a, "ratio": b / a if a > 0 else None}
    b = nrmse(before.reshape(len(before), -1), meas.reshape(len(meas), -1))
    a = nrmse(after.reshape(len(after), -1), meas.reshape(len(meas), -1))
    out["nrmse"]["all"] = {"start": b, "fitted": a, "ratio": b / a if a > 0 else None}
    out["_traces"] = {"measured": meas, "start": before, "fitted": after, "k0": k0, "k1": k1}
    return out
