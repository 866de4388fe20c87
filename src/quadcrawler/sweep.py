"""Design sweeps on Dask: a grid or a seeded random sample of cases, resumable, deterministic.

A sweep file (TOML, ``docs/sweeps.md``) names a base scenario, an engine and
the parameters to vary (machine geometry and masses, terrain seed and
amplitude, the engine). :func:`load_sweep` validates the file and every
case it expands to *before* any cluster starts; :func:`run_sweep` runs the
cases on a Dask distributed client (a local cluster of one single-threaded
worker process per core by default, or an existing cluster by its scheduler
address: the same code path) and writes, into the output folder:

* ``sweep.json``: the manifest (the hash of the sweep file and of the files it
  references, and the case ids); a different sweep into the same folder is
  refused;
* ``cases/<case_id>/``: each case's ``case.json`` (parameters, status, error,
  table row), ``metrics.json`` (the run's metrics without wall times),
  ``timing.json`` and, when asked, ``trajectory.csv``, written atomically
  (a temporary folder renamed) as the case finishes;
* when every case is done: ``results.parquet`` and ``results.csv`` (one row
  per case in sweep order: id, status, error, parameters, metrics; no wall
  times, so two runs give identical bytes), ``timing.csv`` (the wall times),
  ``summary.json`` and ``summary.png``.

A killed sweep restarted with the same command skips the finished cases and
ends with the same table. A case that raises is recorded as ``failed`` with
its error and does not stop the others.

Case ids are the first 12 hex digits of the SHA-256 of the case's parameters
as canonical JSON, so they do not depend on the order of the cases.
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import hashlib
import io
import itertools
import json
import math
import os
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._files import read_toml, resolve
from ._validate import Table
from .errors import InputError, did_you_mean

__all__ = [
    "FAULT_COLUMNS",
    "METRIC_COLUMNS",
    "PARAMETERS",
    "Case",
    "Sweep",
    "SweepCodeWarning",
    "SweepRun",
    "add_sweep_arguments",
    "expand_cases",
    "load_sweep",
    "run_case",
    "run_sweep",
    "run_sweep_command",
]

MAX_CASES = 100_000
"""Largest number of cases one sweep may expand to."""

MAX_VALUES = 10_000
"""Largest number of values one grid parameter may list."""

MANIFEST = "sweep.json"
"""Manifest file in a sweep's output folder."""

ENGINES = ("kinematic", "mujoco")

DEFAULT_MARGIN_STRIDE = 100
"""Trajectory rows between two static-margin samples (the last row is always sampled)."""


@dataclass(frozen=True)
class Parameter:
    """One parameter a sweep may vary.

    Attributes
    ----------
    name : str
    kind : str
        ``"float"``, ``"int"`` or ``"str"``.
    doc : str
        What it sets, with its unit.
    """

    name: str
    kind: str
    doc: str


PARAMETERS: dict[str, Parameter] = {
    p.name: p
    for p in (
        Parameter("link_length", "float", "link length l_i of all four legs, m"),
        Parameter("outrigger", "float",
                  "outrigger extension e_i of all four legs (machine and initial pose), m"),
        Parameter("track_width", "float",
                  "lateral distance between left and right hips (hip y = +-width/2), m"),
        Parameter("hip_height", "float", "hip z of all four legs in {B}, m"),
        Parameter("mass", "float", "platform mass, kg (a given inertia is scaled with it)"),
        Parameter("payload", "float", "payload mass, kg"),
        Parameter("terrain_seed", "int", "seed of the scenario's rough terrain"),
        Parameter("terrain_amplitude", "float", "peak height of the scenario's rough terrain, m"),
        Parameter("engine", "str", "engine: kinematic or mujoco"),
        Parameter("fault", "str", "a [faults.NAME] of the sweep file, or \"none\" (runs the "
                  "posture controller with its fault monitor)"),
        Parameter("k_attitude", "float", "posture controller's attitude gain, 1/s (runs the "
                  "case under the posture controller)"),
        Parameter("k_height", "float", "posture controller's height gain, 1/s (runs the "
                  "case under the posture controller)"),
    )
}
"""The parameters a sweep may vary, by name."""

_RESERVED: dict[str, str] = {}

GAIN_PARAMETERS = ("k_attitude", "k_height")
"""Parameters that set the posture controller's gains (the scenario's ``[control]``
table); a case that varies one runs under the posture controller, like a fault case."""

METRIC_COLUMNS: tuple[tuple[str, str], ...] = (
    ("max_abs_roll_deg", "float"),
    ("max_abs_pitch_deg", "float"),
    ("max_residual_m_s", "float"),
    ("max_abs_contact_gap_m", "float"),
    ("final_x_m", "float"),
    ("final_y_m", "float"),
    ("final_z_m", "float"),
    ("final_roll_deg", "float"),
    ("final_pitch_deg", "float"),
    ("final_yaw_deg", "float"),
    ("joint_limit_events", "int"),
    ("time_at_joint_limits_s", "float"),
    ("max_alpha_correction_deg", "float"),
    ("min_static_margin_m", "float"),
    ("min_static_margin_t_s", "float"),
    ("rolled_over", "bool"),
    ("warnings", "int"),
)
"""Metric columns of the results table (name, type), after the parameters."""

FAULT_COLUMNS: tuple[tuple[str, str], ...] = (
    ("fault_kind", "str"),
    ("upright", "bool"),
    ("margin_above_zero", "bool"),
    ("detected", "bool"),
    ("detection_delay_s", "float"),
    ("false_alarms", "int"),
    ("secondary_detections", "int"),
    ("n_fault_events", "int"),
)
"""Extra columns of a fault campaign (a sweep that varies ``fault``); see
:func:`quadcrawler.faults.fault_outcome`. In such a sweep ``min_static_margin_m``
is the margin over the crawlers actually in contact."""

_TOP_KEYS = frozenset(
    {"name", "description", "scenario", "machine", "engine", "run", "grid", "random", "faults"}
)
_RUN_KEYS = frozenset({"duration", "trajectory", "margin_stride"})
_RANDOM_KEYS = frozenset({"seed", "samples"})
_DISTRIBUTIONS = ("uniform", "loguniform", "integers", "choice")


# --------------------------------------------------------------------------- the sweep


@dataclass(frozen=True)
class Case:
    """One case of a sweep.

    Attributes
    ----------
    case_id : str
        12 hex digits, the hash of ``params`` (:func:`case_id`).
    params : dict
        Parameter name to value (floats, ints or strings), sorted by name.
    """

    case_id: str
    params: dict[str, Any]


@dataclass(frozen=True)
class CaseBase:
    """What a worker needs to build any case of a sweep (plain, picklable data).

    Attributes
    ----------
    scenario : Scenario
        The base scenario, validated (its terrain built, the duration
        override applied); cases replace its machine, terrain and outriggers.
    terrain_table : dict
        The base scenario's ``[terrain]`` table (rebuilt for terrain parameters).
    machine_dict : dict
        The base machine table as read from its file.
    scenario_file, machine_file : str
        Their paths (for relative references and messages).
    engine : str
        Default engine (a case's ``engine`` parameter overrides it).
    duration : float or None, s
        Duration override.
    trajectory : bool
        Whether each case returns its trajectory CSV.
    margin_stride : int
        Rows between static-margin samples.
    faults : tuple of Fault
        The sweep's ``[faults.NAME]`` (:mod:`quadcrawler.faults`); a sweep that
        varies ``fault`` runs every case under the posture controller.
    """

    scenario: Any
    terrain_table: dict[str, Any]
    machine_dict: dict[str, Any]
    scenario_file: str
    machine_file: str
    engine: str
    duration: float | None
    trajectory: bool
    margin_stride: int
    faults: tuple = ()


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file.

    Attributes
    ----------
    name : str
    file : str
        The sweep file.
    sha256 : str
        Hash of the sweep file's bytes and of the scenario and machine files
        it references (the manifest's identity).
    base : CaseBase
    cases : tuple of Case
        In sweep order: the grid's product (last key fastest, keys in file
        order), each crossed with the random samples in draw order.
    parameters : tuple of str
        Names of the varied parameters, sorted (the table's parameter columns).
    """

    name: str
    file: str
    sha256: str
    base: CaseBase
    cases: tuple[Case, ...]
    parameters: tuple[str, ...]


def case_id(params: dict[str, Any]) -> str:
    """Stable id of a case: the first 12 hex digits of SHA-256 of its canonical JSON."""
    text = json.dumps(params, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def load_sweep(path: str | Path) -> Sweep:
    """Load and validate a sweep file and every case it expands to.

    Parameters
    ----------
    path : str or Path
        A sweep file, or the name of a shipped one (``"design"``).

    Returns
    -------
    Sweep

    Raises
    ------
    InputError
        Naming the file (the sweep file, or the scenario or machine file it
        references), the key and the value of the first problem found.
    """
    file = resolve(path, "sweep")
    raw = read_toml(file)
    return sweep_from_dict(raw, file=file, file_bytes=file.read_bytes())


def sweep_from_dict(
    data: dict[str, Any], *, file: str | Path = "<dict>", file_bytes: bytes | None = None
) -> Sweep:
    """Validate a parsed sweep table; see :func:`load_sweep`."""
    top = Table(data, file)
    top.check_known(_TOP_KEYS)
    folder = Path(file).parent if str(file) != "<dict>" else None
    name = top.string("name", Path(str(file)).stem if str(file) != "<dict>" else "sweep")
    if top.has("description"):
        top.string("description")
    engine = top.string("engine", "kinematic", choices=ENGINES)

    scenario_ref = top.string("scenario")
    scenario_path = _resolve_ref(top, "scenario", scenario_ref, folder)
    scenario_dict = read_toml(scenario_path)
    from .scenario import scenario_from_dict

    base_scenario = scenario_from_dict(scenario_dict, file=scenario_path)
    if top.has("machine"):
        machine_path = _resolve_ref(top, "machine", top.string("machine"), folder)
    else:
        machine_ref = scenario_dict.get("machine", "default")
        machine_path = resolve(machine_ref, "machine", relative_to=scenario_path.parent)
    machine_dict = read_toml(machine_path)
    from .machine import machine_from_dict

    machine_from_dict(machine_dict, file=machine_path)

    run = top.table("run")
    run.check_known(_RUN_KEYS)
    duration = None
    if run.has("duration"):
        duration = run.number("duration", positive=True)
        n = duration / base_scenario.dt
        if n > 20_000_000 or abs(n - round(n)) > 1e-6 * max(n, 1.0) or round(n) < 1:
            raise run.error("duration", f"must be a whole number of the scenario's steps "
                            f"dt = {base_scenario.dt:g} s (at most 2e7 steps)", duration)
    trajectory = run.raw("trajectory", False)
    if not isinstance(trajectory, bool):
        raise run.error("trajectory", "expected true or false", trajectory)
    stride = run.raw("margin_stride", DEFAULT_MARGIN_STRIDE)
    if not isinstance(stride, int) or isinstance(stride, bool) or not 1 <= stride <= 10**9:
        raise run.error("margin_stride", "expected a whole number of rows, at least 1", stride)

    faults = _read_faults(top)
    grid, grid_keys = _read_grid(top)
    samples, random_keys = _read_random(top, grid_keys)
    _check_fault_names(top, faults, grid, samples, base_scenario)
    if not grid and not samples:
        raise top.error("grid", "a sweep needs a [grid] or a [random] table that varies "
                        "at least one parameter")
    n_cases = math.prod(len(v) for v in grid.values()) * max(len(samples), 1)
    if n_cases > MAX_CASES:
        raise top.error("grid", f"expands to {n_cases} cases, more than {MAX_CASES}", n_cases)

    base = CaseBase(
        scenario=base_scenario if duration is None
        else dataclasses.replace(base_scenario, duration=duration),
        terrain_table=dict(scenario_dict.get("terrain", {})),
        machine_dict=machine_dict,
        scenario_file=str(scenario_path),
        machine_file=str(machine_path),
        engine=engine,
        duration=duration,
        trajectory=trajectory,
        margin_stride=int(stride),
        faults=tuple(faults.values()),
    )
    _case_scenario(base, {}, build_terrain=True)  # the base scenario with the sweep's machine
    cases = expand_cases(grid, samples)
    _check_cases(top, base, grid, samples, cases)
    digest = hashlib.sha256()
    for part in (file_bytes if file_bytes is not None else json.dumps(data, sort_keys=True,
                                                                     default=str).encode(),
                 scenario_path.read_bytes(), machine_path.read_bytes()):
        digest.update(hashlib.sha256(part).digest())
    return Sweep(
        name=name,
        file=str(file),
        sha256=digest.hexdigest(),
        base=base,
        cases=cases,
        parameters=tuple(sorted(set(grid_keys) | set(random_keys))),
    )


def _resolve_ref(top: Table, key: str, ref: str, folder: Path | None) -> Path:
    try:
        return resolve(ref, key, relative_to=folder)
    except InputError as exc:
        raise top.error(key, exc.message, ref) from None


def _check_value(t: Table, key: str, param: Parameter, value: Any) -> Any:
    """One value of a parameter, type-checked and normalised (ints to floats)."""
    if param.kind == "str":
        if not isinstance(value, str):
            raise t.error(key, "expected a string", value)
        if param.name == "engine" and value not in ENGINES:
            raise t.error(key, f"must be one of {', '.join(ENGINES)}"
                          + did_you_mean(value, ENGINES), value)
        return value
    if param.kind == "int":
        if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < 2**63:
            raise t.error(key, "expected a non-negative integer", value)
        return int(value)
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise t.error(key, "expected a number", value)
    try:
        x = float(value)
    except OverflowError:
        raise t.error(key, "must be a finite number", value) from None
    if not math.isfinite(x):
        raise t.error(key, "must be a finite number", value)
    if param.name in ("link_length", "track_width", "mass") and not x > 0.0:
        raise t.error(key, "must be positive", value)
    if param.name in ("outrigger", "payload", "terrain_amplitude") and x < 0.0:
        raise t.error(key, "must not be negative", value)
    if param.name in GAIN_PARAMETERS and not 0.0 <= x <= 1e3:
        raise t.error(key, "must lie within [0, 1000] 1/s", value)
    return x


def _param_for(t: Table, key: str) -> Parameter:
    if key in _RESERVED:
        raise t.error(key, f"{_RESERVED[key]} are not available in sweeps yet: they need the "
                      "posture controller (quadcrawler.control); see docs/sweeps.md")
    if key not in PARAMETERS:
        raise t.error(key, "unknown parameter" + did_you_mean(key, PARAMETERS)
                      + f" (known: {', '.join(sorted(PARAMETERS))})")
    return PARAMETERS[key]


def _read_grid(top: Table) -> tuple[dict[str, list[Any]], list[str]]:
    grid = top.table("grid")
    out: dict[str, list[Any]] = {}
    for key, values in grid.data.items():
        param = _param_for(grid, key)
        if not isinstance(values, list) or not values:
            raise grid.error(key, "expected a non-empty list of values", values)
        if len(values) > MAX_VALUES:
            raise grid.error(key, f"lists more than {MAX_VALUES} values", len(values))
        checked = [_check_value(grid, f"{key}[{k}]", param, v) for k, v in enumerate(values)]
        if len(set(checked)) != len(checked):
            raise grid.error(key, "lists a value twice", values)
        out[key] = checked
    return out, list(out)


def _read_random(top: Table, grid_keys: list[str]) -> tuple[list[dict[str, Any]], list[str]]:
    """The random sample: ``samples`` draws of every distribution, in sorted key order."""
    if not top.has("random"):
        return [], []
    rnd = top.table("random")
    seed = rnd.raw("seed")
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**63:
        raise rnd.error("seed", "expected a non-negative integer", seed)
    samples = rnd.raw("samples")
    if not isinstance(samples, int) or isinstance(samples, bool) or not 1 <= samples <= MAX_CASES:
        raise rnd.error("samples", f"expected a whole number from 1 to {MAX_CASES}", samples)
    draws: dict[str, Callable[[np.random.Generator], Any]] = {}
    for key in sorted(k for k in rnd.data if k not in _RANDOM_KEYS):
        param = _param_for(rnd, key)
        if key in grid_keys:
            raise rnd.error(key, "is varied by [grid] already; vary it in one table only")
        draws[key] = _distribution(rnd.table(key), param)
    if not draws:
        raise rnd.error("samples", "[random] gives no parameter to draw", samples)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(samples):
        out.append({key: draw(rng) for key, draw in draws.items()})
    return out, list(draws)


def _distribution(t: Table, param: Parameter) -> Callable[[np.random.Generator], Any]:
    keys = [k for k in t.data if k in _DISTRIBUTIONS]
    t.check_known(frozenset(_DISTRIBUTIONS))
    if len(keys) != 1:
        raise InputError(
            f"give exactly one of {', '.join(_DISTRIBUTIONS)}", file=t.file, key=t.prefix,
            value=t.data,
        )
    kind = keys[0]
    if kind == "choice":
        values = t.raw("choice")
        if not isinstance(values, list) or not values or len(values) > MAX_VALUES:
            raise t.error("choice", f"expected a list of 1 to {MAX_VALUES} values", values)
        checked = [_check_value(t, f"choice[{k}]", param, v) for k, v in enumerate(values)]

        def choose(rng: np.random.Generator) -> Any:
            return checked[int(rng.integers(len(checked)))]

        return choose
    if param.kind == "str":
        raise t.error(kind, f"parameter '{param.name}' takes strings: use choice = [...]")
    if kind == "integers":
        if param.kind != "int":
            raise t.error(kind, f"parameter '{param.name}' is a real number: use uniform "
                          "or loguniform")
        bounds = t.raw("integers")
        if (not isinstance(bounds, list) or len(bounds) != 2
                or not all(isinstance(b, int) and not isinstance(b, bool) for b in bounds)
                or not 0 <= bounds[0] <= bounds[1] < 2**62):
            raise t.error("integers", "expected [low, high], non-negative integers with "
                          "low <= high (both included)", bounds)
        lo, hi = int(bounds[0]), int(bounds[1])
        return lambda rng: int(rng.integers(lo, hi, endpoint=True))
    if param.kind == "int":
        raise t.error(kind, f"parameter '{param.name}' is an integer: use integers or choice")
    bounds = t.vector(kind, 2)
    lo = _check_value(t, f"{kind}[0]", param, float(bounds[0]))
    hi = _check_value(t, f"{kind}[1]", param, float(bounds[1]))
    if not lo <= hi:
        raise t.error(kind, "expected [low, high] with low <= high", bounds.tolist())
    lo, hi = lo + 0.0, hi + 0.0  # -0.0 -> 0.0: numpy refuses uniform(0.0, -0.0)
    if kind == "loguniform":
        if not lo > 0.0:
            raise t.error(kind, "loguniform bounds must be positive", bounds.tolist())
        llo, lhi = math.log(lo), math.log(hi)
        return lambda rng: float(min(max(math.exp(rng.uniform(llo, lhi)), lo), hi))
    return lambda rng: float(rng.uniform(lo, hi))


def _read_faults(top: Table) -> dict[str, Any]:
    """The ``[faults.NAME]`` tables, validated (:func:`quadcrawler.faults.fault_from_table`)."""
    if not top.has("faults"):
        return {}
    from .faults import fault_from_table

    faults = top.table("faults")
    out = {}
    for name in faults.data:
        if name == "none":
            raise faults.error(name, "'none' names the fault-free case; choose another name")
        out[name] = fault_from_table(faults.table(name), name)
    return out


def _check_fault_names(top: Table, faults: dict[str, Any], grid: dict[str, list[Any]],
                       samples: list[dict[str, Any]], scenario: Any) -> None:
    """Every ``fault`` value names a ``[faults.NAME]`` (or is "none"); every fault is used."""
    names = ("none", *faults)
    used: set[str] = set()
    for k, v in enumerate(grid.get("fault", [])):
        if v not in names:
            raise top.error(f"grid.fault[{k}]", "names no [faults.NAME] table (known: "
                            f"{', '.join(names)})" + did_you_mean(v, names), v)
        used.add(v)
    for k, sample in enumerate(samples):
        v = sample.get("fault")
        if v is None:
            continue
        if v not in names:
            raise top.error(f"random.fault (sample {k})", "names no [faults.NAME] table "
                            f"(known: {', '.join(names)})" + did_you_mean(v, names), v)
        used.add(v)
    from .faults import check_fault_for_scenario

    for name, fault in faults.items():
        where = Table(top.data["faults"][name], top.file, f"faults.{name}")
        if name not in used:
            raise top.error(f"faults.{name}", "is not used: vary 'fault' in [grid] or "
                            "[random] (a fault campaign runs the posture controller)")
        check_fault_for_scenario(fault, scenario, where)


def expand_cases(
    grid: dict[str, list[Any]], samples: Sequence[dict[str, Any]]
) -> tuple[Case, ...]:
    """The cases of a grid crossed with random samples, in sweep order.

    The grid's product runs with its last key fastest (keys in the given
    order); each grid point is combined with every sample in draw order. A
    combination that repeats an earlier one (a random draw met twice) is the
    same case and appears once.

    Parameters
    ----------
    grid : dict
        Parameter name to its list of values.
    samples : sequence of dict
        Random draws (parameter name to value); empty for none.

    Returns
    -------
    tuple of Case
    """
    keys = list(grid)
    points = [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*grid.values())]
    out: list[Case] = []
    seen: set[str] = set()
    for point in points:
        for sample in (samples or [{}]):
            params = dict(sorted({**point, **sample}.items()))
            cid = case_id(params)
            if cid not in seen:
                seen.add(cid)
                out.append(Case(cid, params))
    return tuple(out)


def _check_cases(
    top: Table, base: CaseBase, grid: dict[str, list[Any]], samples: list[dict[str, Any]],
    cases: tuple[Case, ...],
) -> None:
    """Build every distinct parameter value alone, then every case's machine, before a run."""
    singles: list[tuple[str, str, Any]] = []
    for key, values in grid.items():
        singles.extend((f"grid.{key}[{k}]", key, v) for k, v in enumerate(values))
    seen = set()
    for k, sample in enumerate(samples):
        for key, v in sample.items():
            if (key, v) not in seen:
                seen.add((key, v))
                singles.append((f"random.{key} (sample {k})", key, v))
    built_terrain: set[tuple[str, Any]] = set()
    for where, key, value in singles:
        terrain_param = key in ("terrain_seed", "terrain_amplitude")
        if terrain_param and (key, value) in built_terrain:
            continue
        built_terrain.add((key, value))
        try:
            _case_scenario(base, {key: value}, build_terrain=terrain_param)
        except InputError as exc:
            raise InputError(f"gives an invalid case: {_inner(exc)}", file=top.file, key=where,
                             value=value) from None
    machine_keys = {"link_length", "outrigger", "track_width", "hip_height", "mass", "payload"}
    if sum(1 for k in set(grid) | {k for s in samples for k in s} if k in machine_keys) > 1:
        for case in cases:
            try:
                _case_scenario(base, case.params, build_terrain=False)
            except InputError as exc:
                raise InputError(f"case {case.case_id} {case.params} is invalid: {_inner(exc)}",
                                 file=top.file, key="grid" if grid else "random") from None


def _inner(exc: InputError) -> str:
    parts = []
    if exc.key is not None:
        parts.append(f"{exc.key}:")
    parts.append(exc.message)
    text = " ".join(parts)
    if exc.value is not InputError._MISSING:
        shown = repr(exc.value)
        text += f" (got {shown[:40] + '...' if len(shown) > 40 else shown})"
    return text


# --------------------------------------------------------------------------- one case


def _case_machine_dict(base: CaseBase, params: dict[str, Any]) -> dict[str, Any]:
    mdict = copy.deepcopy(base.machine_dict)
    legs = mdict.get("leg") if isinstance(mdict.get("leg"), list) else []
    legs = [leg for leg in legs if isinstance(leg, dict)]
    for key, value in params.items():
        if key in ("link_length", "outrigger"):
            for leg in legs:
                leg[key] = value
        elif key == "track_width":
            for i, leg in enumerate(legs):
                hip = leg.get("hip")
                if isinstance(hip, list) and len(hip) == 3:
                    leg["hip"] = [hip[0], 0.5 * value * (1 if i % 2 == 0 else -1), hip[2]]
        elif key == "hip_height":
            for leg in legs:
                hip = leg.get("hip")
                if isinstance(hip, list) and len(hip) == 3:
                    leg["hip"] = [hip[0], hip[1], value]
        elif key == "mass":
            plat = mdict.setdefault("platform", {})
            old = plat.get("mass")
            if "inertia" in plat and isinstance(old, int | float) and old > 0:
                ratio = value / old
                inertia = plat["inertia"]
                if isinstance(inertia, list):
                    plat["inertia"] = [
                        [x * ratio for x in r] if isinstance(r, list) else r * ratio
                        for r in inertia
                    ]
            plat["mass"] = value
        elif key == "payload":
            payload = mdict.setdefault("payload", {})
            if isinstance(payload, dict):
                payload["mass"] = value
    return mdict


def _case_terrain(base: CaseBase, params: dict[str, Any]):
    """The case's terrain: the base one, or the rough field rebuilt with its seed/amplitude."""
    keys = [k for k in ("terrain_seed", "terrain_amplitude") if k in params]
    if not keys:
        return base.scenario.terrain
    ter = dict(base.terrain_table)
    if ter.get("kind") != "rough":
        raise InputError(f"'{keys[0]}' needs a scenario with a rough terrain "
                         "([terrain] kind = \"rough\")", file=base.scenario_file,
                         key="terrain.kind", value=ter.get("kind", "flat"))
    if "terrain_seed" in params:
        ter["seed"] = params["terrain_seed"]
    if "terrain_amplitude" in params:
        ter["amplitude"] = params["terrain_amplitude"]
    from .terrain import terrain_from_table

    return terrain_from_table(Table(ter, base.scenario_file, "terrain"),
                              Path(base.scenario_file).parent)


def _case_scenario(base: CaseBase, params: dict[str, Any], *, build_terrain: bool = True):
    """The case's validated scenario: the base one with the case's machine, terrain, outriggers.

    With ``build_terrain`` False, only the case's machine (for validation).
    Reads no file, so a worker needs none of the sweep's files.
    """
    from .machine import machine_from_dict

    machine = machine_from_dict(_case_machine_dict(base, params), file=base.machine_file)
    if not build_terrain:
        return machine
    outrigger = base.scenario.initial_outrigger
    if "outrigger" in params:
        outrigger = np.full(4, float(params["outrigger"]))
    alpha = base.scenario.initial_alpha
    for i, leg in enumerate(machine.legs):
        lo, hi = leg.alpha_limits
        if not lo <= alpha[i] <= hi:
            raise InputError(f"outside leg {i + 1}'s alpha_limits_deg [{math.degrees(lo):g}, "
                             f"{math.degrees(hi):g}] of machine '{machine.name}'",
                             file=base.scenario_file, key=f"initial.alpha_deg[{i}]",
                             value=float(math.degrees(alpha[i])))
        lo, hi = leg.outrigger_limits
        if not lo <= outrigger[i] <= hi:
            raise InputError(f"outside leg {i + 1}'s outrigger_limits [{lo:g}, {hi:g}]",
                             file=base.scenario_file, key=f"initial.outrigger[{i}]",
                             value=float(outrigger[i]))
    scenario = dataclasses.replace(base.scenario, machine=machine,
                                   terrain=_case_terrain(base, params),
                                   initial_outrigger=outrigger)
    gains = {k: float(params[k]) for k in GAIN_PARAMETERS if k in params}
    if gains:
        control = dict(getattr(base.scenario, "control", None) or {})
        control.update(gains)
        scenario = dataclasses.replace(scenario, control=control)
    return scenario


def _simulate(scenario, engine: str):
    """Run one scenario on one engine (a seam the tests replace)."""
    if engine == "mujoco":
        from .mujoco_plant import simulate_mujoco

        return simulate_mujoco(scenario)
    from .simulate import simulate

    return simulate(scenario)


def min_static_margin(scenario, trajectory, stride: int) -> tuple[float, float]:
    """Smallest static stability margin over a subsample of the trajectory's rows.

    Parameters
    ----------
    scenario : Scenario
        Machine, terrain and outriggers of the run.
    trajectory : Trajectory
    stride : int
        Rows between samples; the last row is always sampled.

    Returns
    -------
    margin : float, m
        :func:`quadcrawler.stability.stability_margins` static margin, the
        minimum over the sampled rows (<= 0: the centre of gravity left the
        support polygon, the case "rolls over").
    t : float, s
        When it was met.
    """
    from .stability import stability_margins
    from .state import State

    n = trajectory.t.size
    rows = sorted(set(range(0, n, stride)) | {n - 1})
    best, when = math.inf, 0.0
    for k in rows:
        state = State(trajectory.position_a[k], trajectory.R_ab[k], trajectory.alpha[k],
                      outrigger=scenario.initial_outrigger)
        m = stability_margins(scenario.machine, state, scenario.terrain).static_margin_m
        if m < best:
            best, when = m, float(trajectory.t[k])
    return float(best), when


def run_case(base: CaseBase, case: Case) -> dict[str, Any]:
    """Run one case and return its record; never raises for a failing case.

    Returns
    -------
    dict
        ``case_id``, ``params``, ``status`` (``"ok"`` or ``"failed"``),
        ``error`` (None or ``"Type: message"``), ``row`` (the table's metric
        columns), ``metrics`` (the run's metrics without wall times),
        ``timing`` (wall times, s), ``trajectory_csv`` (str or None).
    """
    start = time.perf_counter()
    record: dict[str, Any] = {"case_id": case.case_id, "params": case.params, "status": "ok",
                              "error": None, "row": dict.fromkeys(n for n, _ in METRIC_COLUMNS),
                              "metrics": None, "timing": {}, "trajectory_csv": None}
    try:
        engine = case.params.get("engine", base.engine)
        scenario = _case_scenario(base, case.params)
        if "fault" in case.params or any(k in case.params for k in GAIN_PARAMETERS):
            _run_fault_case(base, case, scenario, engine, record)
            record["timing"]["case_time_s"] = time.perf_counter() - start
            return record
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = _simulate(scenario, engine)
        margin, t_margin = min_static_margin(scenario, result.trajectory, base.margin_stride)
        metrics = result.metrics()
        timing = {"wall_time_s": metrics.pop("wall_time_s", None),
                  "realtime_factor": metrics.pop("realtime_factor", None)}
        texts = sorted({str(w.message) for w in caught})
        metrics.update({"min_static_margin_m": margin, "min_static_margin_t_s": t_margin,
                        "rolled_over": margin <= 0.0, "warnings": texts,
                        "case_id": case.case_id, "params": case.params})
        fp, fr = metrics["final_position_m"], metrics["final_rpy_deg"]
        record["row"] = {
            "max_abs_roll_deg": metrics["max_abs_roll_deg"],
            "max_abs_pitch_deg": metrics["max_abs_pitch_deg"],
            "max_residual_m_s": metrics["max_residual_m_s"],
            "max_abs_contact_gap_m": metrics["max_abs_contact_gap_m"],
            "final_x_m": fp[0], "final_y_m": fp[1], "final_z_m": fp[2],
            "final_roll_deg": fr[0], "final_pitch_deg": fr[1], "final_yaw_deg": fr[2],
            "joint_limit_events": len(metrics["joint_limit_events"]),
            "time_at_joint_limits_s": metrics["time_at_joint_limits_s"],
            "max_alpha_correction_deg": metrics["max_alpha_correction_deg"],
            "min_static_margin_m": margin,
            "min_static_margin_t_s": t_margin,
            "rolled_over": bool(margin <= 0.0),
            "warnings": len(texts),
        }
        record["metrics"] = metrics
        record["timing"] = timing
        if base.trajectory:
            with tempfile.TemporaryDirectory() as tmp:
                result.trajectory.write_csv(Path(tmp) / "trajectory.csv")
                record["trajectory_csv"] = (Path(tmp) / "trajectory.csv").read_text()
    except Exception as exc:  # a failing case is recorded, it does not stop the sweep
        record["status"] = "failed"
        record["error"] = _error_text(exc)
        record["traceback"] = traceback.format_exc()
        record["metrics"] = None
        record["row"] = dict.fromkeys(n for n, _ in METRIC_COLUMNS)
    record["timing"]["case_time_s"] = time.perf_counter() - start
    return record


def _control(scenario, engine: str, faults: tuple):
    """One closed-loop run with the fault monitor (a seam the tests may replace)."""
    from .control import run_closed_loop

    return run_closed_loop(scenario, engine, faults=faults, monitor=True)


def _run_fault_case(base: CaseBase, case: Case, scenario, engine: str,
                    record: dict[str, Any]) -> None:
    """A fault-campaign case: the posture controller, the fault, the monitor; fills ``record``."""
    from .control import run_metrics
    from .faults import FaultInjector, fault_outcome

    name = case.params.get("fault", "none")
    fault = next((f for f in base.faults if f.name == name), None)
    faults = (fault,) if fault is not None else ()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = _control(scenario, engine, faults)
    ground = FaultInjector(faults).plant_terrain(scenario.terrain)
    outcome = fault_outcome(fault, run, scenario, ground, base.margin_stride)
    metrics = run_metrics(run, scenario.machine)
    texts = sorted({str(w.message) for w in caught})
    metrics.update(outcome)
    metrics.update({"engine": engine, "qp_status_counts": dict(run.status_counts),
                    "interlock_events": [{"t_s": e.t, "margin_m": e.margin_m,
                                          "action": e.action} for e in run.events],
                    "warnings": texts, "case_id": case.case_id, "params": case.params})
    tr = run.trajectory
    fp = tr.position_a[-1]
    fr = np.degrees(tr.rpy[-1])
    margin = outcome["min_contact_margin_m"]
    record["row"] = {
        "max_abs_roll_deg": metrics["roll_max_deg"],
        "max_abs_pitch_deg": metrics["pitch_max_deg"],
        "max_residual_m_s": metrics["max_residual_m_s"],
        "max_abs_contact_gap_m": metrics["max_abs_contact_gap_m"],
        "final_x_m": float(fp[0]), "final_y_m": float(fp[1]), "final_z_m": float(fp[2]),
        "final_roll_deg": float(fr[0]), "final_pitch_deg": float(fr[1]),
        "final_yaw_deg": float(fr[2]),
        "joint_limit_events": None,
        "time_at_joint_limits_s": metrics["time_at_limits_s"],
        "max_alpha_correction_deg": None,
        "min_static_margin_m": margin if math.isfinite(margin) else None,
        "min_static_margin_t_s": outcome["min_contact_margin_t_s"],
        "rolled_over": bool(not margin > 0.0),
        "warnings": len(texts),
        "fault_kind": outcome["fault_kind"],
        "upright": outcome["upright"],
        "margin_above_zero": outcome["margin_above_zero"],
        "detected": outcome["detected"],
        "detection_delay_s": outcome["detection_delay_s"],
        "false_alarms": outcome["false_alarms"],
        "secondary_detections": outcome["secondary_detections"],
        "n_fault_events": len(outcome["fault_events"]),
    }
    record["metrics"] = metrics
    record["timing"] = {"wall_time_s": run.wall_time_s}
    if base.trajectory:
        with tempfile.TemporaryDirectory() as tmp:
            run.write_csv(Path(tmp) / "trajectory.csv")
            record["trajectory_csv"] = (Path(tmp) / "trajectory.csv").read_text()


def _error_text(exc: BaseException) -> str:
    text = " ".join(f"{type(exc).__name__}: {exc}".splitlines())
    return text if len(text) <= 500 else text[:497] + "..."


# --------------------------------------------------------------------------- output folder


def check_sweep_dir(out: str | Path, sweep: Sweep) -> tuple[Path, dict[str, Any] | None]:
    """Refuse an output folder that cannot hold this sweep, before any work.

    Returns the folder and its manifest (None when it is new or empty).

    Raises
    ------
    InputError
        If the path is a file, a non-empty folder without a manifest, or a
        folder holding a different sweep (another hash).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", file=str(out))
    manifest = None
    if out.is_dir():
        here = Path.cwd().resolve()
        if out.resolve() == here or out.resolve() in here.parents:
            raise InputError("is (or holds) the working folder; choose a new output folder",
                             file=str(out))
        mpath = out / MANIFEST
        if mpath.is_file():
            try:
                manifest = json.loads(mpath.read_text())
                old = manifest["sweep_sha256"]
            except (OSError, ValueError, KeyError, TypeError):
                raise InputError("holds a broken sweep manifest; remove the folder or choose "
                                 "another", file=str(mpath)) from None
            if old != sweep.sha256:
                raise InputError(
                    f"holds the results of a different sweep ({manifest.get('sweep_file')!s}, "
                    "or its scenario or machine file changed since); choose another folder",
                    file=str(out), key="sweep_sha256", value=old[:12] if isinstance(old, str)
                    else old,
                )
        elif any(out.iterdir()):
            raise InputError("exists, is not empty and holds no sweep manifest; remove it or "
                             "choose another output folder", file=str(out))
    ancestor = out.absolute() if out.exists() else out.absolute().parent
    while not ancestor.exists():  # missing parents are created with the folder
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(f"cannot create the folder: {ancestor} is not a folder", file=str(out))
    if not os.access(ancestor, os.W_OK):
        raise InputError("folder is not writable", file=str(out))
    return out, manifest


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _json_bytes(data: Any) -> bytes:
    from .outputs import to_jsonable

    return (json.dumps(to_jsonable(data), indent=2, allow_nan=False) + "\n").encode()


def code_sha256() -> str:
    """Hash of the installed quadcrawler sources (``*.py``), recorded in the manifest."""
    digest = hashlib.sha256()
    package = Path(__file__).parent
    for path in sorted(package.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


class SweepCodeWarning(UserWarning):
    """A sweep resumed with other quadcrawler sources than the ones that began it."""


def _write_manifest(out: Path, sweep: Sweep, previous: dict[str, Any] | None) -> None:
    code = code_sha256()
    if previous is not None and previous.get("code_sha256") not in (None, code):
        warnings.warn(
            f"{out}: resuming a sweep begun with other quadcrawler sources (code hash "
            f"{str(previous.get('code_sha256'))[:12]}, now {code[:12]}): cases run now may "
            "differ from the finished ones; use a new folder for a clean table",
            SweepCodeWarning, stacklevel=3,
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / "cases").mkdir(exist_ok=True)
    manifest = {
        "sweep": sweep.name,
        "sweep_file": sweep.file,
        "sweep_sha256": sweep.sha256,
        "scenario_file": sweep.base.scenario_file,
        "machine_file": sweep.base.machine_file,
        "engine": sweep.base.engine,
        "parameters": list(sweep.parameters),
        "code_sha256": code if previous is None or not previous.get("code_sha256")
        else previous["code_sha256"],
        "n_cases": len(sweep.cases),
        "case_ids": [c.case_id for c in sweep.cases],
    }
    _atomic_write(out / MANIFEST, _json_bytes(manifest))


def _write_case(out: Path, record: dict[str, Any]) -> None:
    """Write one finished case atomically: a temporary folder renamed to cases/<id>."""
    cases = out / "cases"
    final = cases / record["case_id"]
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{record['case_id']}-", dir=cases))
    try:
        case = {k: record[k] for k in ("case_id", "params", "status", "error", "row")}
        if record.get("traceback"):
            (tmp / "error.txt").write_text(record["traceback"])
        if record["metrics"] is not None:
            (tmp / "metrics.json").write_bytes(_json_bytes(record["metrics"]))
        (tmp / "timing.json").write_bytes(_json_bytes(record["timing"]))
        if record.get("trajectory_csv"):
            (tmp / "trajectory.csv").write_text(record["trajectory_csv"])
        (tmp / "case.json").write_bytes(_json_bytes(case))
        if final.exists():  # a failed case being retried
            old = Path(tempfile.mkdtemp(prefix=f".old-{record['case_id']}-", dir=cases))
            os.rename(final, old / "previous")
            os.rename(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _read_case(out: Path, cid: str) -> dict[str, Any] | None:
    """A finished case's record, or None when it is missing or unreadable (to be rerun)."""
    path = out / "cases" / cid / "case.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("case_id") != cid or "row" not in data:
        return None
    return data


# --------------------------------------------------------------------------- tables


def _is_campaign(sweep: Sweep) -> bool:
    return "fault" in sweep.parameters


def _columns(sweep: Sweep) -> list[tuple[str, str]]:
    params = [(p, PARAMETERS[p].kind) for p in sweep.parameters]
    extra = FAULT_COLUMNS if _is_campaign(sweep) else ()
    return [("case_id", "str"), ("status", "str"), ("error", "str"), *params,
            *METRIC_COLUMNS, *extra]


def _rows(sweep: Sweep, records: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for case in sweep.cases:
        rec = records[case.case_id]
        row = {"case_id": case.case_id, "status": rec["status"], "error": rec["error"]}
        row.update({p: case.params.get(p) for p in sweep.parameters})
        row.update({n: rec["row"].get(n) for n, _ in METRIC_COLUMNS})
        if _is_campaign(sweep):
            row.update({n: rec["row"].get(n) for n, _ in FAULT_COLUMNS})
        rows.append(row)
    return rows


def _csv_cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def _csv_bytes(columns: list[str], rows: list[dict[str, Any]]) -> bytes:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for row in rows:
        w.writerow([_csv_cell(row.get(c)) for c in columns])
    return buf.getvalue().encode()


def _parquet_bytes(columns: list[tuple[str, str]], rows: list[dict[str, Any]]) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {"str": pa.string(), "float": pa.float64(), "int": pa.int64(), "bool": pa.bool_()}
    arrays = {}
    for name, kind in columns:
        values = [r.get(name) for r in rows]
        if kind == "float":
            values = [None if v is None or not math.isfinite(v) else float(v) for v in values]
        arrays[name] = pa.array(values, type=types[kind])
    table = pa.table(arrays)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    return sink.getvalue().to_pybytes()


def _summary(sweep: Sweep, rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r["status"] == "ok"]
    rolled = [r for r in ok if r["rolled_over"]]
    roll = [r["max_abs_roll_deg"] for r in ok]
    margin = [r["min_static_margin_m"] for r in ok]
    return {
        "sweep": sweep.name,
        "sweep_sha256": sweep.sha256,
        "engine": sweep.base.engine,
        "parameters": list(sweep.parameters),
        "n_cases": len(rows),
        "n_ok": len(ok),
        "n_failed": len(rows) - len(ok),
        "failed_cases": [r["case_id"] for r in rows if r["status"] != "ok"],
        "n_rolled_over": len(rolled),
        "rollover_rate": len(rolled) / len(ok) if ok else None,
        "rolled_over_cases": [r["case_id"] for r in rolled],
        "max_abs_roll_deg": max(roll) if roll else None,
        "min_static_margin_m": min(margin) if margin else None,
        **_fault_summary(sweep, rows),
    }


def _fault_summary(sweep: Sweep, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """``faults_tried`` (fault cases run), ``faults_survived`` (upright: contact-aware
    margin > 0 and attitude bounded), ``faults_detected``; null without a campaign."""
    if not _is_campaign(sweep):
        return {"faults_tried": None, "faults_survived": None, "faults_detected": None,
                "faults_note": "not a fault campaign (vary 'fault'; docs/sweeps.md)"}
    ok = [r for r in rows if r["status"] == "ok"]
    faulty = [r for r in ok if r["fault"] != "none"]
    base = [r for r in ok if r["fault"] == "none"]
    return {
        "faults_tried": len(faulty),
        "faults_survived": sum(1 for r in faulty if r["upright"]),
        "faults_detected": sum(1 for r in faulty if r["detected"]),
        "baseline_cases": len(base),
        "baseline_upright": sum(1 for r in base if r["upright"]),
        "baseline_false_alarms": sum(int(r["false_alarms"] or 0) for r in base),
        "fault_cases": [
            {"case_id": r["case_id"], "fault": r["fault"], "kind": r["fault_kind"],
             "upright": r["upright"], "margin_above_zero": r["margin_above_zero"],
             "detected": r["detected"], "detection_delay_s": r["detection_delay_s"],
             "min_static_margin_m": r["min_static_margin_m"]}
            for r in ok
        ],
    }


def _plot_summary(sweep: Sweep, rows: list[dict[str, Any]], path: Path) -> None:
    """Max roll over the first two numeric parameters (mean over the others), rollover rate."""
    from .plots import _pyplot

    plt = _pyplot()
    numeric = [p for p in sweep.parameters if PARAMETERS[p].kind != "str"]
    prefer = [p for p in ("link_length", "track_width", "outrigger") if p in numeric]
    axes_params = (prefer + [p for p in numeric if p not in prefer])[:2]
    ok = [r for r in rows if r["status"] == "ok"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    if axes_params and ok:
        px = axes_params[0]
        py = axes_params[1] if len(axes_params) > 1 else None
        groups: dict[tuple, list[dict[str, Any]]] = {}
        for r in ok:
            groups.setdefault((r[px], r[py] if py else 0.0), []).append(r)
        keys = sorted(groups)
        xs = np.array([k[0] for k in keys], dtype=float)
        ys = np.array([k[1] for k in keys], dtype=float)
        roll = np.array([np.mean([r["max_abs_roll_deg"] for r in groups[k]]) for k in keys])
        rate = np.array([np.mean([bool(r["rolled_over"]) for r in groups[k]]) for k in keys])
        sc = ax1.scatter(xs, ys, c=roll, s=160, cmap="viridis", marker="s")
        fig.colorbar(sc, ax=ax1, label="max |roll|, deg (mean over other parameters)")
        for x, y, r in zip(xs, ys, rate, strict=True):
            if r > 0:
                ax1.annotate(f"{100 * r:.0f}%", (x, y), ha="center", va="center", fontsize=7,
                             color="red")
        ax1.set_xlabel(px)
        ax1.set_ylabel(py or "")
        ax1.set_title("max |roll| (red: rollover rate)")
        by_x: dict[float, list[bool]] = {}
        for r in ok:
            by_x.setdefault(r[px], []).append(bool(r["rolled_over"]))
        bx = sorted(by_x)
        ax2.plot(bx, [100 * np.mean(by_x[x]) for x in bx], "o-")
        ax2.set_xlabel(px)
        ax2.set_ylabel("rollover rate, % (min static margin <= 0)")
        ax2.set_ylim(-5, 105)
        ax2.set_title(f"{len(ok)} cases ok, {len(rows) - len(ok)} failed")
    else:
        ax1.text(0.5, 0.5, "no numeric parameter or no finished case", ha="center")
    fig.suptitle(f"sweep {sweep.name}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _write_tables(out: Path, sweep: Sweep, records: dict[str, dict[str, Any]]) -> dict:
    columns = _columns(sweep)
    rows = _rows(sweep, records)
    names = [c for c, _ in columns]
    _atomic_write(out / "results.parquet", _parquet_bytes(columns, rows))
    _atomic_write(out / "results.csv", _csv_bytes(names, rows))
    timing_rows = []
    for case in sweep.cases:
        try:
            t = json.loads((out / "cases" / case.case_id / "timing.json").read_text())
        except (OSError, ValueError):
            t = {}
        timing_rows.append({"case_id": case.case_id, **{k: t.get(k) for k in (
            "wall_time_s", "realtime_factor", "case_time_s")}})
    _atomic_write(out / "timing.csv", _csv_bytes(
        ["case_id", "wall_time_s", "realtime_factor", "case_time_s"], timing_rows))
    summary = _summary(sweep, rows)
    _atomic_write(out / "summary.json", _json_bytes(summary))
    tmp = out / ".summary.tmp.png"
    _plot_summary(sweep, rows, tmp)
    os.replace(tmp, out / "summary.png")
    return summary


# --------------------------------------------------------------------------- running


@dataclass(frozen=True)
class SweepRun:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    complete : bool
        Every case is done and the tables are written.
    n_cases, n_skipped, n_run, n_failed : int
        Cases in the sweep; already finished before (skipped); run now;
        failed (over the whole sweep).
    summary : dict or None
        ``summary.json`` when complete.
    elapsed_s : float
        Wall time of the run phase (cluster start excluded), s.
    """

    complete: bool
    n_cases: int
    n_skipped: int
    n_run: int
    n_failed: int
    summary: dict[str, Any] | None
    elapsed_s: float


def local_client(n_workers: int | None = None):
    """A Dask client on a new local cluster: single-threaded worker processes, on loopback.

    Parameters
    ----------
    n_workers : int, optional
        Default one per core.
    """
    import logging

    from distributed import Client, LocalCluster

    cluster = LocalCluster(
        n_workers=n_workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
        host="127.0.0.1", dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR,
    )
    return Client(cluster)


def connect(address: str, timeout_s: float = 10.0):
    """A Dask client on an existing cluster, by its scheduler address.

    Raises
    ------
    InputError
        If the address is malformed or the scheduler does not answer.
    """
    from distributed import Client

    if not address or any(c.isspace() for c in address):
        raise InputError("malformed scheduler address", file="<argument>", key="--scheduler",
                         value=address)
    try:
        return Client(address, timeout=timeout_s)
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(f"cannot connect to the scheduler: {' '.join(str(exc).split())[:120]}",
                         file="<argument>", key="--scheduler", value=address) from None


def run_sweep(
    sweep: Sweep,
    out: str | Path,
    *,
    client: Any = None,
    n_workers: int | None = None,
    retry_failed: bool = False,
    progress: bool = False,
    stop_after: int | None = None,
) -> SweepRun:
    """Run a validated sweep into ``out``, resuming what an earlier run left.

    Parameters
    ----------
    sweep : Sweep
        From :func:`load_sweep`.
    out : str or Path
        Output folder (created; an existing one must hold this sweep's
        manifest, or be empty).
    client : distributed.Client, optional
        Where to run. Default: a new local cluster (:func:`local_client`),
        closed at the end.
    n_workers : int, optional
        Workers of the local cluster (default one per core).
    retry_failed : bool
        Run again the cases recorded as failed.
    progress : bool
        Show a progress bar on stderr.
    stop_after : int, optional
        Stop after writing this many cases, without the tables, as a killed
        run would (for tests).

    Returns
    -------
    SweepRun
    """
    out, previous = check_sweep_dir(out, sweep)
    done: dict[str, dict[str, Any]] = {}
    if (out / "cases").is_dir():
        for stale in (out / "cases").glob(".tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)
        for stale in (out / "cases").glob(".old-*"):
            shutil.rmtree(stale, ignore_errors=True)
        for case in sweep.cases:
            rec = _read_case(out, case.case_id)
            if rec is not None and (rec["status"] == "ok" or not retry_failed):
                done[case.case_id] = rec
    todo = [c for c in sweep.cases if c.case_id not in done]
    own = client is None and bool(todo)
    if own:
        client = local_client(n_workers)
    _write_manifest(out, sweep, previous)
    n_run = 0
    start = time.perf_counter()
    try:
        if todo:
            n_run = _run_cases(client, sweep, todo, out, done, progress, stop_after)
    finally:
        if own:
            cluster = client.cluster
            client.close()
            cluster.close()
    elapsed = time.perf_counter() - start
    complete = len(done) == len(sweep.cases)
    summary = _write_tables(out, sweep, done) if complete else None
    n_failed = sum(1 for r in done.values() if r["status"] != "ok")
    return SweepRun(complete, len(sweep.cases), len(sweep.cases) - len(todo), n_run, n_failed,
                    summary, elapsed)


def _run_cases(client, sweep: Sweep, todo: list[Case], out: Path,
               done: dict[str, dict[str, Any]], progress: bool, stop_after: int | None) -> int:
    from distributed import as_completed

    base = client.scatter(sweep.base, broadcast=True, hash=False)
    futures = {
        client.submit(run_case, base, case, key=f"quadcrawler-case-{case.case_id}-"
                      f"{sweep.sha256[:8]}", pure=False, retries=0): case
        for case in todo
    }
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(sweep.cases), initial=len(sweep.cases) - len(todo), unit="case",
                   desc=f"sweep {sweep.name}", file=sys.stderr, dynamic_ncols=True)
    n = 0
    try:
        for future in as_completed(futures):
            case = futures[future]
            if future.status == "finished":
                record = future.result()
            else:  # the worker died or the task was lost: record it like a failing case
                exc = future.exception()
                record = {"case_id": case.case_id, "params": case.params, "status": "failed",
                          "error": _error_text(exc), "metrics": None, "timing": {},
                          "row": dict.fromkeys(c for c, _ in METRIC_COLUMNS + FAULT_COLUMNS)}
            future.release()
            _write_case(out, record)
            done[case.case_id] = {k: record[k] for k in ("case_id", "params", "status",
                                                         "error", "row")}
            n += 1
            if bar is not None:
                bar.update(1)
                if record["status"] != "ok":
                    bar.write(f"case {case.case_id} failed: {record['error']}")
            if stop_after is not None and n >= stop_after:
                for f in futures:
                    f.cancel()
                break
    finally:
        if bar is not None:
            bar.close()
    return n


# --------------------------------------------------------------------------- command


def add_sweep_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``quadcrawler sweep`` arguments to ``parser``."""
    parser.add_argument("sweep", help="sweep file, or a shipped name (design)")
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder (created; a rerun resumes into it)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on an existing Dask cluster (tcp://host:port); default a "
                        "local cluster, one worker process per core")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="workers of the local cluster (default: one per core)")
    parser.add_argument("--retry-failed", action="store_true",
                        help="run again the cases recorded as failed")
    parser.add_argument("--quiet", action="store_true", help="no progress bar or summary")


def run_sweep_command(args: argparse.Namespace) -> int:
    """The ``quadcrawler sweep`` verb: validate everything, then run.

    Returns 0 when the sweep is complete (failed cases are recorded in the
    table and ``summary.json``), 130 when interrupted (rerun to resume).

    Raises
    ------
    InputError
        On bad input, before any cluster starts and before anything is written.
    """
    if args.workers is not None and not 1 <= args.workers <= 4096:
        raise InputError("must be from 1 to 4096", file="<argument>", key="--workers",
                         value=args.workers)
    if args.scheduler is not None and args.workers is not None:
        raise InputError("--workers is for the local cluster; not with --scheduler",
                         file="<argument>", key="--workers", value=args.workers)
    sweep = load_sweep(args.sweep)
    check_sweep_dir(args.out, sweep)
    client = connect(args.scheduler) if args.scheduler is not None else None
    try:
        result = run_sweep(sweep, args.out, client=client, n_workers=args.workers,
                           retry_failed=args.retry_failed, progress=not args.quiet)
    except KeyboardInterrupt:
        print("quadcrawler: interrupted; finished cases are kept, rerun the same command to "
              "resume", file=sys.stderr)
        return 130
    finally:
        if client is not None:
            client.close()
    if not args.quiet:
        s = result.summary or {}
        rate = s.get("rollover_rate")
        faults = ""
        if s.get("faults_tried") is not None:
            faults = (f"; faults tried {s['faults_tried']}, survived {s['faults_survived']}, "
                      f"detected {s['faults_detected']}")
        print(f"sweep {sweep.name}: {result.n_cases} cases ({result.n_skipped} already done, "
              f"{result.n_run} run, {result.n_failed} failed); rollover rate "
              f"{'n/a' if rate is None else f'{100 * rate:.1f}%'}{faults} -> {args.out}")
    return 0
