"""Design sweeps on Dask: a grid or a seeded random sample of cases, resumable, deterministic.

A sweep file (TOML, ``docs/sweeps.md``) names a base scenario, an engine and
the parameters to vary (machine geometry and masses, terrain seed and
amplitude, the engine). :func:`load_sweep` validates the file and every
case it expands to *before* any cluster starts; :func:`~quadcrawler.sweep.runner.run_sweep` runs the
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

import copy
import dataclasses
import hashlib
import itertools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._files import read_toml, resolve
from .._validate import Table
from ..constants import MAX_MAGNITUDE
from ..errors import InputError, did_you_mean, shorten

__all__ = [
    "FAULT_COLUMNS",
    "METRIC_COLUMNS",
    "PARAMETERS",
    "Case",
    "Sweep",
    "case_scenario",
    "expand_cases",
    "load_sweep",
]

MAX_CASES = 100_000
"""Largest number of cases one sweep may expand to."""

MAX_VALUES = 10_000
"""Largest number of values one grid parameter may list."""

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
:func:`quadcrawler.control.faults.fault_outcome`. In such a sweep ``min_static_margin_m``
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
        The sweep's ``[faults.NAME]`` (:mod:`quadcrawler.control.faults`); a sweep that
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
    description : str
        The file's ``description`` (written into ``summary.json``; a campaign says
        there what it leaves out and why).
    """

    name: str
    file: str
    sha256: str
    base: CaseBase
    cases: tuple[Case, ...]
    parameters: tuple[str, ...]
    description: str = ""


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
    description = top.string("description") if top.has("description") else ""
    engine = top.string("engine", "kinematic", choices=ENGINES)

    scenario_ref = top.string("scenario")
    scenario_path = _resolve_ref(top, "scenario", scenario_ref, folder)
    scenario_dict = read_toml(scenario_path)
    from ..scenario import scenario_from_dict

    base_scenario = scenario_from_dict(scenario_dict, file=scenario_path)
    if top.has("machine"):
        machine_path = _resolve_ref(top, "machine", top.string("machine"), folder)
    else:
        machine_ref = scenario_dict.get("machine", "default")
        machine_path = resolve(machine_ref, "machine", relative_to=scenario_path.parent)
    machine_dict = read_toml(machine_path)
    from ..machine import machine_from_dict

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
    case_scenario(base, {}, build_terrain=True)  # the base scenario with the sweep's machine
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
        description=description,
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
    if abs(x) > MAX_MAGNITUDE:
        raise t.error(key, f"must lie within +-{MAX_MAGNITUDE:g}", value)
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
    """The ``[faults.NAME]`` tables, validated
    (:func:`quadcrawler.control.faults.fault_from_table`)."""
    if not top.has("faults"):
        return {}
    from ..control.faults.spec import fault_from_table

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
    from ..control.faults.injection import check_fault_for_scenario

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
            case_scenario(base, {key: value}, build_terrain=terrain_param)
        except InputError as exc:
            raise InputError(f"gives an invalid case: {_inner(exc)}", file=top.file, key=where,
                             value=value) from None
    machine_keys = {"link_length", "outrigger", "track_width", "hip_height", "mass", "payload"}
    if sum(1 for k in set(grid) | {k for s in samples for k in s} if k in machine_keys) > 1:
        for case in cases:
            try:
                case_scenario(base, case.params, build_terrain=False)
            except InputError as exc:
                raise InputError(f"case {case.case_id} {case.params} is invalid: {_inner(exc)}",
                                 file=top.file, key="grid" if grid else "random") from None


def _inner(exc: InputError) -> str:
    parts = []
    if exc.key is not None:
        parts.append(f"{exc.key}:")
    parts.append(exc.message)
    text = " ".join(parts)
    if exc.value is not InputError.NO_VALUE:
        text += f" (got {shorten(repr(exc.value), 40)})"
    return text


# --------------------------------------------------------------------------- one case's scenario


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
    from ..terrain import terrain_from_table

    return terrain_from_table(Table(ter, base.scenario_file, "terrain"),
                              Path(base.scenario_file).parent)


def case_scenario(base: CaseBase, params: dict[str, Any], *, build_terrain: bool = True):
    """The case's validated scenario: the base one with the case's machine, terrain, outriggers.

    With ``build_terrain`` False, only the case's machine (for validation).
    Reads no file, so a worker needs none of the sweep's files.
    """
    from ..machine import machine_from_dict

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
